"""Camera model and rig: pinhole projection by hand, distortion round trips, files, the shipped rigs."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from avapp.camera import (
    CameraModel,
    Rig,
    StereoPair,
    load_rig,
    mount_pose,
    read_camera_file,
    read_rig,
    shipped_rigs,
    split_side_by_side,
    write_camera_file,
    write_rig,
)
from avapp.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
K = np.array([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
NO_DISTORTION = np.zeros(5)
LENS_120 = np.array([-0.19, 0.031, 3e-4, -2e-4, -0.0019])


def pinhole(**pose: float) -> CameraModel:
    return CameraModel("eye", 640, 480, K, NO_DISTORTION, mount_pose(**pose))


def test_mount_pose_axes_follow_rep_103() -> None:
    # Looking forward, pitched 10 degrees down: the optical axis dips, image right is the car's right.
    pose = mount_pose(x_m=0.2, y_m=0.0, z_m=0.15, yaw_rad=0.0, pitch_down_rad=math.radians(10.0))
    np.testing.assert_allclose(pose[:3, 2], [math.cos(math.radians(10)), 0.0, -math.sin(math.radians(10))])
    np.testing.assert_allclose(pose[:3, 0], [0.0, -1.0, 0.0], atol=1e-15)
    assert pose[2, 1] < 0.0  # image down is mostly world down
    # Looking left: image right points forward.
    left = mount_pose(x_m=0.0, y_m=0.1, z_m=0.1, yaw_rad=math.pi / 2)
    np.testing.assert_allclose(left[:3, 2], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(left[:3, 0], [1.0, 0.0, 0.0], atol=1e-15)


def test_projection_without_distortion_is_the_pinhole_by_hand() -> None:
    # Camera at (0.1, 0.2, 0.3) looking along +x: a point 2 m ahead, 0.5 m to its
    # right and 0.25 m below is at X = 0.5, Y = 0.25, Z = 2 in the optical frame.
    camera = pinhole(x_m=0.1, y_m=0.2, z_m=0.3, yaw_rad=0.0)
    result = camera.project([[2.1, 0.2 - 0.5, 0.3 - 0.25], [1.1, 0.2, 0.3]])
    np.testing.assert_allclose(result.pixels[0], [500.0 * 0.5 / 2.0 + 320.0, 400.0 * 0.25 / 2.0 + 240.0], atol=1e-9)
    np.testing.assert_allclose(result.pixels[1], [320.0, 240.0], atol=1e-9)  # on the optical axis
    np.testing.assert_allclose(result.depth_m, [2.0, 1.0], atol=1e-12)
    assert result.visible.tolist() == [True, True]


def test_projection_of_a_yawed_and_pitched_camera_by_hand() -> None:
    # Yawed 90 degrees (looking left, +y) and pitched 30 degrees down from 1 m up:
    # the floor point where the optical axis lands is the image centre.
    camera = pinhole(x_m=0.0, y_m=0.0, z_m=1.0, yaw_rad=math.pi / 2, pitch_down_rad=math.radians(30.0))
    ahead_m = 1.0 / math.tan(math.radians(30.0))
    result = camera.project([[0.0, ahead_m, 0.0], [0.5, ahead_m, 0.0]])
    np.testing.assert_allclose(result.pixels[0], [320.0, 240.0], atol=1e-9)
    # Half a metre forward of the car is to the image's right, at depth = distance along the axis.
    depth = math.hypot(ahead_m, 1.0)
    np.testing.assert_allclose(result.pixels[1], [320.0 + 500.0 * 0.5 / depth, 240.0], atol=1e-9)


def test_points_behind_the_camera_or_outside_the_image_are_not_visible() -> None:
    camera = pinhole(x_m=0.0, y_m=0.0, z_m=0.5, yaw_rad=0.0)
    result = camera.project(
        [
            [-1.0, 0.0, 0.5],  # behind
            [0.0, 0.3, 0.5],  # in the image plane's plane (z = 0)
            [1.0, 0.0, 0.5],  # ahead, centre
            [1.0, -2.0, 0.5],  # ahead, far outside the image to the right
        ]
    )
    assert result.visible.tolist() == [False, False, True, False]
    assert np.all(np.isnan(result.pixels[:2]))
    assert result.depth_m[0] == pytest.approx(-1.0)


def test_a_point_beyond_the_lens_models_valid_field_is_not_visible() -> None:
    # The radial polynomial of a strong lens folds back beyond some angle, where
    # cv2.projectPoints would put a point far off-axis back inside the image.
    camera = CameraModel(
        "eye", 1280, 720, np.array([[560, 0, 640], [0, 560, 360], [0, 0, 1]], dtype=float), LENS_120, np.eye(4)
    )
    limit = camera.max_field_radius
    assert 2.3 < limit < 3.0
    outside = np.array([[limit * 1.6, 0.0, 1.0]])
    result = camera.project_camera(outside)
    assert not result.visible[0]
    inside = camera.project_camera([[1.0, 0.0, 1.0]])
    assert inside.visible[0]


def test_pixel_rays_are_unit_rays_that_project_back_onto_their_pixels() -> None:
    camera = CameraModel(
        "eye", 160, 90, np.array([[70, 0, 80.3], [0, 70.2, 44.6], [0, 0, 1]], dtype=float), LENS_120, np.eye(4)
    )
    rays = camera.pixel_rays()
    assert rays.shape == (90, 160, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=2), 1.0, atol=1e-12)
    back = camera.project_camera(rays.reshape(-1, 3)).pixels.reshape(90, 160, 2)
    u, v = np.meshgrid(np.arange(160), np.arange(90))
    np.testing.assert_allclose(back[:, :, 0], u, atol=1e-6)
    np.testing.assert_allclose(back[:, :, 1], v, atol=1e-6)
    assert camera.pixel_rays() is rays  # computed once


def test_a_folding_lens_model_is_refused_by_pixel_rays() -> None:
    folding = np.array([-0.6, 0.0, 0.0, 0.0, 0.0])  # r (1 - 0.6 r^2) peaks at r = 0.75
    camera = CameraModel(
        "eye", 64, 48, np.array([[20, 0, 32], [0, 20, 24], [0, 0, 1]], dtype=float), folding, np.eye(4)
    )
    with pytest.raises(ValueError, match="folds"):
        camera.pixel_rays()


def test_scaled_model_images_the_same_ray_at_the_scaled_pixel() -> None:
    camera = CameraModel(
        "eye", 1280, 720, np.array([[560, 0, 641.2], [0, 561, 357.9], [0, 0, 1]], dtype=float), LENS_120, np.eye(4)
    )
    half = camera.scaled(640, 360)
    points = np.array([[0.3, -0.2, 1.0], [-0.9, 0.4, 1.0], [0.0, 0.0, 2.0]])
    full_px = camera.project_camera(points).pixels
    half_px = half.project_camera(points).pixels
    np.testing.assert_allclose(half_px, (full_px + 0.5) * 0.5 - 0.5, atol=1e-9)
    assert camera.scaled(1280, 720) is camera


def test_camera_file_round_trip_is_exact(tmp_path: Path) -> None:
    pose = mount_pose(x_m=0.2, y_m=0.03, z_m=0.15, yaw_rad=0.1, pitch_down_rad=0.17, roll_rad=0.002)
    camera = CameraModel(
        "front_left",
        1280,
        720,
        np.array([[558.59, 0, 640.62], [0, 558.14, 355.11], [0, 0, 1]], dtype=float),
        LENS_120,
        pose,
    )
    path = tmp_path / "front_left.yaml"
    write_camera_file(camera, path)
    text = path.read_text()
    for key in ("image_width", "image_height", "camera_matrix", "distortion_coefficients", "T_base_camera"):
        assert f"{key}:" in text
    again = read_camera_file(path)
    assert again.same_as(camera, tolerance=0.0)


def test_rig_round_trip_is_exact(tmp_path: Path) -> None:
    rig = load_rig("r2g")
    rig_file = write_rig(rig, tmp_path / "copy")
    again = read_rig(rig_file)
    assert again.name == rig.name
    assert [p.name for p in again.pairs] == [p.name for p in rig.pairs]
    for a, b in zip(again.eyes, rig.eyes, strict=True):
        assert a.same_as(b, tolerance=0.0)
    assert load_rig(tmp_path / "copy").eyes[0].same_as(rig.eyes[0], tolerance=0.0)  # a folder works too


@pytest.mark.parametrize(
    ("name", "baseline_m", "height_m", "width_px", "height_px"),
    [("r2g", 0.060, 0.15, 1280, 720), ("model3", 0.30, None, 1280, 720)],
)
def test_shipped_rigs_are_four_stereo_cameras_as_documented(
    name: str, baseline_m: float, height_m: float | None, width_px: int, height_px: int
) -> None:
    assert name in shipped_rigs()
    rig = load_rig(name)
    assert [p.name for p in rig.pairs] == ["front", "rear", "left", "right"]
    directions = {"front": (1.0, 0.0), "rear": (-1.0, 0.0), "left": (0.0, 1.0), "right": (0.0, -1.0)}
    for pair in rig.pairs:
        assert pair.baseline_m == pytest.approx(baseline_m, abs=1e-6)
        # The left eye is on the left of the camera's own view: smaller optical x.
        right_in_left = pair.left.camera_from_base @ np.append(pair.right.position_m, 1.0)
        assert right_in_left[0] == pytest.approx(baseline_m, abs=1e-3)
        for eye in pair.eyes:
            assert (eye.width_px, eye.height_px) == (width_px, height_px)
            if height_m is not None:
                assert eye.position_m[2] == pytest.approx(height_m)
            axis = eye.optical_axis
            np.testing.assert_allclose(axis[:2] / np.hypot(*axis[:2]), directions[pair.name], atol=0.01)
            pitch_deg = math.degrees(math.asin(-axis[2]))
            assert 9.0 < pitch_deg < 11.0  # pitched down about 10 degrees
            horizontal_deg, vertical_deg = eye.field_of_view_deg()
            assert 117.0 < horizontal_deg < 123.0  # a 120-degree lens
            assert 65.0 < vertical_deg < 75.0
    rear = rig.pair("rear")
    assert rear.left.position_m[1] < rear.right.position_m[1]  # rear camera's left is the car's right


def test_split_side_by_side() -> None:
    frame = np.arange(2 * 6 * 3).reshape(2, 6, 3)
    left, right = split_side_by_side(frame)
    np.testing.assert_array_equal(left, frame[:, :3])
    np.testing.assert_array_equal(right, frame[:, 3:])
    with pytest.raises(ValueError):
        split_side_by_side(np.zeros((2, 5, 3)))


def test_rig_and_pair_checks() -> None:
    eye = pinhole(x_m=0.0, y_m=0.0, z_m=0.1, yaw_rad=0.0)
    other = CameraModel("other", 320, 240, K, NO_DISTORTION, np.eye(4))
    with pytest.raises(ValueError, match="image sizes"):
        StereoPair("p", eye, other)
    with pytest.raises(ValueError, match="unique"):
        Rig("r", (StereoPair("p", eye, eye),))
    with pytest.raises(ValueError, match="focal"):
        CameraModel("bad", 10, 10, np.array([[0, 0, 5], [0, 1, 5], [0, 0, 1]], dtype=float), NO_DISTORTION, np.eye(4))
    rig = Rig("r", (StereoPair("p", eye, CameraModel("eye2", 640, 480, K, NO_DISTORTION, np.eye(4))),))
    with pytest.raises(KeyError, match="no pair"):
        rig.pair("front")


# --- loading errors: one line naming the file and the key ---------------------------------


def _write_eye(path: Path, **replace: str) -> None:
    camera = pinhole(x_m=0.0, y_m=0.0, z_m=0.1, yaw_rad=0.0)
    write_camera_file(camera, path)
    text = path.read_text()
    for old, new in replace.items():
        text = text.replace(old, new)
    path.write_text(text)


def _one_line_error(path: Path, key: str | None) -> str:
    with pytest.raises(ConfigError) as info:
        read_camera_file(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(path))
    if key is not None:
        assert f"key '{key}'" in message
    return message


def test_missing_file_is_one_line(tmp_path: Path) -> None:
    assert "no such file" in _one_line_error(tmp_path / "nope.yaml", None)


def test_missing_key_names_it(tmp_path: Path) -> None:
    path = tmp_path / "eye.yaml"
    _write_eye(path, **{"image_height:": "image_h:"})
    assert "missing" in _one_line_error(path, "image_height")


def test_wrong_matrix_shape_names_the_key(tmp_path: Path) -> None:
    path = tmp_path / "eye.yaml"
    _write_eye(path, **{"rows: 4\n   cols: 4": "rows: 2\n   cols: 8"})
    assert "4x4" in _one_line_error(path, "T_base_camera")


def test_not_a_rotation_names_the_key(tmp_path: Path) -> None:
    camera = pinhole(x_m=0.0, y_m=0.0, z_m=0.1, yaw_rad=0.0)
    path = tmp_path / "eye.yaml"
    write_camera_file(camera, path)
    text = path.read_text().replace("T_base_camera", "T_original")
    path.write_text(
        text + "T_base_camera: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n"
        "   data: [ 2., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1. ]\n"
    )
    assert "rotation" in _one_line_error(path, "T_base_camera")


def test_wrong_type_names_the_key(tmp_path: Path) -> None:
    path = tmp_path / "eye.yaml"
    _write_eye(path, **{"image_width: 640": 'image_width: "wide"'})
    assert "integer" in _one_line_error(path, "image_width")
    _write_eye(path, **{"image_width: 640": "image_width: 0"})
    _one_line_error(path, "image_width")


def test_distortion_needs_five_coefficients(tmp_path: Path) -> None:
    path = tmp_path / "eye.yaml"
    _write_eye(path, **{"cols: 5": "cols: 4", "0., 0., 0., 0., 0. ]": "0., 0., 0., 0. ]"})
    assert "5 values" in _one_line_error(path, "distortion_coefficients")


def test_malformed_yaml_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "eye.yaml"
    path.write_text("%YAML:1.0\n---\ncamera_matrix: [1, 2\nimage_width: {\n")
    message = _one_line_error(path, None)
    assert "YAML" in message


def test_rig_file_errors_name_file_and_key(tmp_path: Path) -> None:
    rig_file = write_rig(load_rig("r2g"), tmp_path / "rig")
    (tmp_path / "rig" / "rear_right.yaml").unlink()
    with pytest.raises(ConfigError, match=r"rear_right\.yaml: no such file"):
        read_rig(rig_file)
    bad = tmp_path / "rig" / "rig.yaml"
    bad.write_text(bad.read_text().replace("name: left", "nom: left"))
    with pytest.raises(ConfigError, match=r"key 'pairs\[2\]\.name': missing"):
        read_rig(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("%YAML:1.0\n---\nrig_name: x\npairs: []\n")
    with pytest.raises(ConfigError, match="key 'pairs'"):
        read_rig(empty)
    with pytest.raises(ConfigError, match="no such file"):
        load_rig("no-such-rig")


def test_the_camera_module_does_not_import_the_simulator() -> None:
    tree = ast.parse((REPO / "avapp" / "camera.py").read_text(encoding="utf-8"))
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not [m for m in imported if m.startswith(("avapp.sim", "pymunk"))]
