"""The top view: cones where they stand, both homography constructions agree, the overlays, the calibration tool."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from avapp.camera import CameraModel, Rig, load_rig
from avapp.main import SUBCOMMANDS
from avapp.messages import CollisionVerdict, Cone, ConeDetections
from avapp.pipeline.ground import floor_points
from avapp.profiles import PROFILES
from avapp.sim.render import IDEAL_SENSOR, R2G_STYLE, SceneRenderer, with_plain_floor
from avapp.sim.scenario import Pose2D, Scenario
from avapp.view import calibrate
from avapp.view.topview import (
    Overlays,
    TopView,
    TopViewFrame,
    default_square,
    draw_overlays,
    normalized,
    pose_homography,
    predicted_path,
    source_pixels,
    square_homography,
    stop_zone,
)

Image = npt.NDArray[np.uint8]
WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
# White cones on a black floor and sky: the top view's bright pixels are the cones.
MEASURE_STYLE = replace(
    with_plain_floor(R2G_STYLE),
    cone_bgr=WHITE,
    cone_band_bgr=WHITE,
    ambient=1.0,
    diffuse=0.0,
    horizon_bgr=BLACK,
    zenith_bgr=BLACK,
)
VEHICLE = PROFILES["r2g"]
FRAME = TopViewFrame.covering(2.4, 480)  # the [view] defaults: 100 px/m
# Cones in front of, behind and beside the car, near and far, each where one camera alone sees it.
CONES = {
    "front": [(0.7, 0.0), (1.3, 0.35), (1.9, -0.45)],
    "rear": [(-0.8, 0.1), (-1.5, -0.4)],
    "left": [(0.05, 0.8), (-0.3, 1.6)],
    "right": [(0.1, -0.7), (0.4, -1.5)],
}


@cache
def rig() -> Rig:
    return load_rig("r2g")


def scenario(cones: list[tuple[float, float]]) -> Scenario:
    return Scenario(
        name="test",
        description="test",
        vehicle="r2g",
        top_speed_mps=1.0,
        start=Pose2D(0.0, 0.0, 0.0),
        route_xy=np.array([[0.0, 0.0], [1.0, 0.0]]),
        cones_xy=np.array(cones, dtype=np.float64).reshape(-1, 2),
        obstacles=(),
        walls=(),
        max_duration_s=10.0,
        goal_tolerance_m=0.1,
        route_spacing_m=0.05,
    )


@cache
def rendered_top_view() -> tuple[TopView, Image]:
    """The top view of the calibrated r2g rig (1280 x 720 eyes) over the rendered cones."""
    renderer = SceneRenderer(
        scenario([c for cs in CONES.values() for c in cs]), seed=0, style=MEASURE_STYLE, sensor=IDEAL_SENSOR
    )
    images = {pair.name: renderer.render(renderer.eye(pair.left), Pose2D(0.0, 0.0, 0.0)) for pair in rig().pairs}
    view = TopView(rig(), FRAME)
    return view, view.compose(images)


def _relative(angle: npt.NDArray[np.float64], middle: float) -> npt.NDArray[np.float64]:
    out: npt.NDArray[np.float64] = np.remainder(angle - middle + math.pi, 2.0 * math.pi) - math.pi
    return out


@pytest.mark.parametrize(("pair", "xy"), [(p, c) for p, cs in CONES.items() for c in cs])
def test_cones_in_the_top_view_lie_where_they_stand(pair: str, xy: tuple[float, float]) -> None:
    """A cone stands on its 50 mm base; everything above the floor is drawn farther out along the
    camera's rays, so its image in the top view starts at the base's nearest edge and is as wide as
    the base seen from the camera. Both are within 2 px of the true base (measured: < 0.3 px)."""
    view, top = rendered_top_view()
    x, y = xy
    s = FRAME.px_per_m
    centre_px = np.rint(FRAME.pixels([xy])[0]).astype(int)
    assert view.weight(pair)[centre_px[1], centre_px[0]] == pytest.approx(1.0)  # one camera sees it
    gray = cv2.cvtColor(top, cv2.COLOR_BGR2GRAY)
    _, labels = cv2.connectedComponents((gray > 127).astype(np.uint8))
    label = labels[centre_px[1], centre_px[0]]
    assert label != 0, "no cone drawn where it stands"
    rows, cols = np.nonzero(labels == label)
    nadir = view.cameras[pair].position_m[:2]
    seen = FRAME.floor(np.column_stack([cols, rows])) - nadir
    half = MEASURE_STYLE.cone_base_m / 2.0
    corners = np.array([[x + a, y + b] for a in (-half, half) for b in (-half, half)]) - nadir
    middle = math.atan2(y - nadir[1], x - nadir[0])
    nearest = np.clip(nadir, [x - half, y - half], [x + half, y + half]) - nadir
    near_error_px = (np.hypot(seen[:, 0], seen[:, 1]).min() - np.hypot(*nearest)) * s
    seen_angles = _relative(np.arctan2(seen[:, 1], seen[:, 0]), middle)
    base_angles = _relative(np.arctan2(corners[:, 1], corners[:, 0]), middle)
    range_m = float(np.hypot(x - nadir[0], y - nadir[1]))
    side_errors_px = (
        np.array([seen_angles.min() - base_angles.min(), seen_angles.max() - base_angles.max()]) * range_m * s
    )
    assert abs(near_error_px) <= 2.0
    assert np.all(np.abs(side_errors_px) <= 2.0)


@pytest.mark.parametrize("pair", ["front", "rear", "left", "right"])
def test_the_study_square_and_the_pose_give_the_same_homography(pair: str) -> None:
    """Four floor points A, B, C, D forming a square, projected with P = K [R | t] and fitted with
    cv2.findHomography, give the homography of the calibration and the pose, and the same remap table."""
    eye = rig().pair(pair).left
    square = default_square(eye)
    side = np.linalg.norm(np.diff(np.vstack([square, square[:1]]), axis=0), axis=1)
    assert np.allclose(side, side[0]) and np.isclose(np.dot(square[1] - square[0], square[3] - square[0]), 0.0)
    assert np.all(eye.project(np.column_stack([square, np.zeros(4)])).visible)
    study = square_homography(eye, FRAME, square)
    pose = pose_homography(eye) @ FRAME.floor_from_top
    assert np.allclose(normalized(study), normalized(pose), atol=1e-9)
    a = source_pixels(eye, study, FRAME)
    b = source_pixels(eye, pose, FRAME)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    seen = np.isfinite(a)
    assert seen.mean() > 0.1
    # Far below the table's fixed-point step (1/32 px); the far field extrapolates beyond the square.
    assert float(np.max(np.abs(a[seen] - b[seen]))) < 0.01


def test_the_remap_table_is_the_camera_projection_of_the_floor() -> None:
    """Undistortion and warp fused: each table entry is cv2.projectPoints of the pixel's floor point."""
    view = TopView(rig(), FRAME, image_size_px=(640, 360))
    eye = view.cameras["front"]
    table = source_pixels(eye, view.image_from_top["front"], FRAME)
    rows, cols = np.nonzero(np.all(np.isfinite(table), axis=2))
    pick = np.linspace(0, len(rows) - 1, 200).astype(int)
    floor = FRAME.floor(np.column_stack([cols[pick], rows[pick]]))
    expected = eye.project(np.column_stack([floor, np.zeros(len(floor))])).pixels
    assert np.max(np.abs(table[rows[pick], cols[pick]] - expected)) < 1e-3


def test_blend_weights_add_up_to_one_and_fade_at_the_seams() -> None:
    view = TopView(rig(), FRAME, image_size_px=(640, 360))
    total = np.sum([view.weight(p.name) for p in rig().pairs], axis=0)
    seen = ~view.unseen
    assert np.allclose(total[seen], 1.0, atol=1e-5)
    assert np.all(total[view.unseen] == 0.0)
    # Ahead-left at 45 degrees, front and left cameras share the floor.
    c, r = np.rint(FRAME.pixels([(1.2, 1.2)])[0]).astype(int)
    front, left = view.weight("front")[r, c], view.weight("left")[r, c]
    assert 0.1 < front < 0.9 and front + left == pytest.approx(1.0, abs=1e-5)


def test_compose_refuses_an_image_of_another_size() -> None:
    view = TopView(rig(), FRAME, image_size_px=(640, 360))
    with pytest.raises(ValueError, match="front"):
        view.compose({"front": np.zeros((100, 100, 3), np.uint8)})


def test_frame_pixels_and_floor_are_inverse_and_oriented() -> None:
    xy = np.array([[1.0, 0.0], [0.0, 1.0], [-0.5, -0.25]])
    px = FRAME.pixels(xy)
    assert np.allclose(FRAME.floor(px), xy)
    centre = FRAME.centre_px
    assert px[0, 1] < centre and px[0, 0] == pytest.approx(centre)  # ahead is up
    assert px[1, 0] < centre and px[1, 1] == pytest.approx(centre)  # left is left
    homog = np.column_stack([xy, np.ones(3)]) @ FRAME.top_from_floor.T
    assert np.allclose(homog[:, :2], px)


def test_the_predicted_path_is_the_kinematic_arc() -> None:
    """Straight for a straight wheel; for delta the rear axle turns on radius wheelbase / tan(delta)."""
    centre, left, right = predicted_path(0.0, VEHICLE, 1.0)
    assert np.allclose(centre[:, 1], 0.0) and centre[-1, 0] == pytest.approx(1.0)
    assert np.allclose(left[:, 1], VEHICLE.body_width_m / 2.0) and np.allclose(right[:, 1], -VEHICLE.body_width_m / 2)
    delta = 0.3
    radius = VEHICLE.wheelbase_m / math.tan(delta)
    centre, _, _ = predicted_path(delta, VEHICLE, 1.0)
    turn_centre = np.array([-VEHICLE.cg_to_rear_m, radius])
    # The centre of gravity stays on its circle around the turning centre, to the left.
    distances = np.hypot(*(centre - turn_centre).T)
    assert np.allclose(distances, math.hypot(VEHICLE.cg_to_rear_m, radius))
    assert centre[-1, 1] > 0.0
    reverse, _, _ = predicted_path(delta, VEHICLE, 1.0, direction=-1)
    assert reverse[-1, 0] < 0.0 and reverse[-1, 1] > 0.0  # backwards, still round the same centre
    assert np.allclose(np.hypot(*(reverse - turn_centre).T), math.hypot(VEHICLE.cg_to_rear_m, radius))


def verdict(**kwargs: float | bool | int) -> CollisionVerdict:
    fields: dict[str, float | bool | int] = {
        "stamp_s": 0.0,
        "speed_mps": 1.0,
        "curvature_1pm": 0.0,
        "direction": 1,
        "stopping_distance_m": 0.5,
        "contact_distance_m": math.inf,
        "allowed_speed_mps": 1.0,
        "brake": False,
        "warn": False,
    }
    fields.update(kwargs)
    return CollisionVerdict(**fields)  # type: ignore[arg-type]


def test_the_stop_zone_is_the_footprint_swept_over_the_stopping_distance() -> None:
    zone = stop_zone(verdict(stopping_distance_m=0.5), VEHICLE)
    lead = max(float(f[:, 0].max()) for f in zone)
    assert lead == pytest.approx(0.5 + VEHICLE.body_length_m / 2.0)
    back = stop_zone(verdict(stopping_distance_m=0.5, direction=-1), VEHICLE)
    assert min(float(f[:, 0].min()) for f in back) == pytest.approx(-0.5 - VEHICLE.body_length_m / 2.0)
    assert stop_zone(verdict(stopping_distance_m=0.0), VEHICLE) == []


def _blank() -> Image:
    return np.full((FRAME.size_px, FRAME.size_px, 3), 128, np.uint8)


def test_the_overlays_draw_cones_path_zone_and_car_where_they_are() -> None:
    plain = draw_overlays(_blank(), FRAME, VEHICLE, Overlays(), path_length_m=1.5)
    c0 = int(FRAME.centre_px)
    assert not np.array_equal(plain[c0, c0], [128, 128, 128])  # the car in the middle
    assert np.array_equal(plain[40, 40], [128, 128, 128])

    cone = ConeDetections(0.0, (Cone(1.0, -0.5),), "camera")
    drawn = draw_overlays(_blank(), FRAME, VEHICLE, Overlays(cones=cone), path_length_m=1.5)
    c, r = FRAME.pixels([(1.0, -0.5)])[0]
    ring = drawn[int(r) - 8 : int(r) + 9, int(c) - 8 : int(c) + 9]
    assert np.any(np.all(ring == [0, 140, 255], axis=2) | (np.abs(ring.astype(int) - [0, 140, 255]).sum(2) < 60))

    path = draw_overlays(_blank(), FRAME, VEHICLE, Overlays(steer_angle_rad=0.0), path_length_m=1.5)
    c, r = np.rint(FRAME.pixels([(1.2, VEHICLE.body_width_m / 2.0)])[0]).astype(int)
    assert np.any(path[r, c - 2 : c + 3] != 128)  # the left edge line ahead of the car

    zone = draw_overlays(_blank(), FRAME, VEHICLE, Overlays(verdict=verdict(brake=True)), path_length_m=1.5)
    c, r = np.rint(FRAME.pixels([(0.4, 0.0)])[0]).astype(int)
    b, g, red = (int(v) for v in zone[r, c])
    assert red > 128 and b < 128 and g < 128  # red: the car brakes for what is there
    nothing = draw_overlays(_blank(), FRAME, VEHICLE, Overlays(verdict=None), path_length_m=1.5)
    assert np.array_equal(nothing[r, c], [128, 128, 128])


# --- topview-calibrate ---------------------------------------------------------------------------

MARKERS_M = {0: (0.5, 0.25), 1: (0.5, -0.25), 2: (0.9, -0.3), 3: (0.9, 0.3)}
MARKER_SIDE_M = 0.16
TEXEL_M = 0.002


def floor_with_markers() -> tuple[Image, float, float]:
    """A white floor (x 0.2..1.4 m, y -0.7..0.7 m, 2 mm texels) with four ArUco markers; its corner."""
    x0, y1 = 0.2, 0.7
    floor = np.full((700, 600), 255, np.uint8)  # rows: y from +0.7 down, cols: x from 0.2
    aruco = cv2.aruco
    dictionary = aruco.getPredefinedDictionary(calibrate.MARKER_DICTIONARY)
    side = round(MARKER_SIDE_M / TEXEL_M)
    for marker_id, (x, y) in MARKERS_M.items():
        tile = aruco.generateImageMarker(dictionary, marker_id, side)
        half = MARKER_SIDE_M / 2.0
        col, row = round((x - half - x0) / TEXEL_M), round((y1 - y - half) / TEXEL_M)
        floor[row : row + side, col : col + side] = tile
    return floor, x0, y1


def camera_image_of_floor(camera: CameraModel) -> Image:
    """What ``camera`` sees of the marked floor: each pixel's ray to the floor, sampled from it."""
    floor, x0, y1 = floor_with_markers()
    u, v = np.meshgrid(np.arange(camera.width_px, dtype=np.float64), np.arange(camera.height_px, dtype=np.float64))
    points = floor_points(camera, np.column_stack([u.ravel(), v.ravel()]))
    # Texel (col, row) covers x0 + [col, col + 1) texels, y1 - [row, row + 1): its centre is at + 0.5.
    cols = ((points[:, 0] - x0) / TEXEL_M - 0.5).reshape(u.shape).astype(np.float32)
    rows = ((y1 - points[:, 1]) / TEXEL_M - 0.5).reshape(u.shape).astype(np.float32)
    cols = np.nan_to_num(cols, nan=-1.0)
    rows = np.nan_to_num(rows, nan=-1.0)
    gray = cv2.remap(floor, cols, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(200, 200, 200))
    return np.asarray(cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), dtype=np.uint8)


def test_calibration_from_floor_markers_recovers_the_homography_and_the_pose(tmp_path: Path) -> None:
    eye = rig().pair("front").left
    image_path = tmp_path / "front.png"
    cv2.imwrite(str(image_path), camera_image_of_floor(eye))
    out = tmp_path / "front_h.yaml"
    args = ["--camera", "front", "--image", str(image_path), "--out", str(out)]
    for marker_id, (x, y) in MARKERS_M.items():
        args += ["--marker", f"{marker_id}={x},{y}"]
    assert calibrate.main(args) == 0
    fitted = calibrate.read_homography(out, eye)
    # The fitted homography maps the floor between the markers where the pose does, within 2 px (the
    # markers' corners are found within about a pixel in this rendering of a far, foreshortened floor).
    floor = np.array([[x, y] for x in np.linspace(0.5, 0.9, 5) for y in np.linspace(-0.3, 0.3, 5)])
    homog = np.column_stack([floor, np.ones(len(floor))])
    a, b = homog @ fitted.T, homog @ pose_homography(eye).T
    assert np.max(np.abs(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:])) < 2.0
    storage = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    pose = storage.getNode("T_base_camera").mat()
    storage.release()
    assert np.allclose(pose[:3, 3], eye.position_m, atol=0.01)
    assert math.degrees(math.acos(np.clip(pose[:3, 2] @ eye.optical_axis, -1, 1))) < 0.5
    # The top view takes it in place of the pose.
    view = TopView(rig(), FRAME, homographies={"front": fitted})
    reference = TopView(rig(), FRAME)
    cols, rows = np.rint(FRAME.pixels(floor)).astype(int).T
    shift = view.warps[0].source_px[rows, cols] - reference.warps[0].source_px[rows, cols]
    assert view.warps[0].name == "front" and np.max(np.abs(shift)) < 2.0


def test_calibration_from_clicked_points(tmp_path: Path) -> None:
    eye = rig().pair("left").left.scaled(640, 360)
    square = default_square(eye)
    pixels = eye.project(np.column_stack([square, np.zeros(4)])).pixels
    out = tmp_path / "left.yaml"
    args = ["--camera", "left", "--size", "640x360", "--out", str(out)]
    for (u, v), (x, y) in zip(pixels, square, strict=True):
        args += ["--point", f"{float(u)!r},{float(v)!r}={float(x)!r},{float(y)!r}"]
    assert calibrate.main(args) == 0
    fitted = calibrate.read_homography(out, rig().pair("left").left)
    assert np.allclose(normalized(fitted), normalized(pose_homography(rig().pair("left").left)), atol=1e-6)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--point", "1,2=3,4"], "at least 4"),
        (["--marker", "0=1,1"], "--marker needs --image"),
        (["--point", "1,2"], "U,V=X,Y"),
        ([], "either four or more"),
        (["--image", "/nonexistent.png", "--marker", "0=1,1"], "not a readable image"),
    ],
)
def test_calibration_refuses_bad_input_with_one_line(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert calibrate.main(args) == 2
    text = capsys.readouterr()
    said = (text.out + text.err).strip()
    assert message in said and len(said.splitlines()) <= 3


def test_topview_calibrate_is_a_subcommand() -> None:
    assert SUBCOMMANDS["topview-calibrate"] == "avapp.view.calibrate:main"


def test_the_renderer_decodes_wide_frames_at_half_size_and_encodes_the_view() -> None:
    """From side-by-side JPEG frames (as the camera topics carry them) to the top view's JPEG."""
    from avapp.messages import CompressedImage
    from avapp.view.nodes import TopViewRenderer

    renderer = SceneRenderer(scenario([(0.7, 0.0)]), seed=0, style=MEASURE_STYLE, sensor=IDEAL_SENSOR)
    frames: dict[str, CompressedImage | None] = {}
    for pair in rig().pairs:
        eyes = [renderer.render(renderer.eye(eye), Pose2D(0.0, 0.0, 0.0)) for eye in pair.eyes]
        _, data = cv2.imencode(".jpg", np.hstack(eyes), [cv2.IMWRITE_JPEG_QUALITY, 95])
        frames[pair.name] = CompressedImage(0.0, f"camera_{pair.name}", "jpeg", data.tobytes(), 1)
    frames["rear"] = None  # a camera gone: its part of the floor stays dark
    top = TopViewRenderer(rig(), FRAME, VEHICLE, path_length_m=1.0, jpeg_quality=90)
    image = cv2.imdecode(np.frombuffer(top.render(frames, Overlays()), np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    assert image.shape == (FRAME.size_px, FRAME.size_px, 3)
    assert list(top._views) == [(640, 360)]  # 1280 x 720 eyes, decoded at half size
    c, r = np.rint(FRAME.pixels([(0.7, 0.0)])[0]).astype(int)
    assert image[r, c].mean() > 200  # the cone, white on the black floor
    c, r = np.rint(FRAME.pixels([(-1.0, 0.0)])[0]).astype(int)
    assert image[r, c].mean() < 60
    second = top.render(frames, Overlays())
    assert len(second) > 1000 and list(top._views) == [(640, 360)]  # the tables are made once


def test_compose_is_the_weighted_sum_of_the_warped_eyes() -> None:
    """Solo pixels copied and seams blended give sum_i w_i remap(eye_i), to the nearest level."""
    view = TopView(rig(), FRAME, image_size_px=(320, 180))
    rng = np.random.default_rng(3)
    images = {p.name: rng.integers(0, 256, (180, 320, 3), dtype=np.uint8) for p in rig().pairs}
    reference = np.zeros((FRAME.size_px, FRAME.size_px, 3))
    for warp in view.warps:
        r0, r1, c0, c1 = warp.roi
        table = np.nan_to_num(warp.source_px[r0:r1, c0:c1], nan=-10.0)
        map1, map2 = cv2.convertMaps(table, np.empty((0, 0), np.float32), cv2.CV_16SC2)  # the same fixed point
        patch = cv2.remap(images[warp.name], map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        reference[r0:r1, c0:c1] += patch * warp.weight
    out = view.compose(images)
    seen = ~view.unseen
    assert np.max(np.abs(out[seen].astype(float) - reference[seen])) <= 1.0
    assert view.unseen.any() and np.all(out[view.unseen] == 40)  # unseen: dark grey
