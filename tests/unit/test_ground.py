"""Cones on the floor (avapp.pipeline.ground): the study's formula, the r2g rig, the covariance."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from avapp.camera import CameraModel, load_rig, mount_pose, rvec_tvec
from avapp.pipeline.detector import ConeBoxes, ImageBox, ImageBoxes, cone_boxes_topic
from avapp.pipeline.ground import (
    ConeShape,
    FloorConesNode,
    FloorNoise,
    cones_from_boxes,
    floor_points,
    reference_pixels,
    to_odom,
)
from avapp.runtime import Inputs
from avapp.topics import CONES, Bus

CONE_HEIGHT_M = 0.07
CONE_BASE_RADIUS_M = 0.025
CONE_TOP_RADIUS_M = 0.006


def _camera(
    *, z_m: float = 0.15, yaw_rad: float = 0.0, pitch_rad: float = 0.0, roll_rad: float = 0.0, dist: bool = False
) -> CameraModel:
    k = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    d = np.array([-0.2, 0.03, 0.0004, -0.0003, -0.002]) if dist else np.zeros(5)
    pose = mount_pose(x_m=0.1, y_m=0.02, z_m=z_m, yaw_rad=yaw_rad, pitch_down_rad=pitch_rad, roll_rad=roll_rad)
    return CameraModel("test", 640, 480, k, d, pose)


def _study_level_camera(
    u: npt.NDArray[np.float64], v: npt.NDArray[np.float64], *, f_px: float, cx: float, cy: float, camera_height_m: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The study's inverse perspective projection (seed-method.md), written out.

    Image axes of the study: x to the left and y up from the principal point,
    so that ``x = -f X / Z`` and ``y = -f Y / Z`` with the camera frame's X to
    the right and Y down; the cone centre's Y is the camera height minus half
    the cone's height (level camera). Then ``X = Y x / y`` and ``Z = -Y f / y``.
    """
    x = cx - u
    y = cy - v
    big_y = camera_height_m - CONE_HEIGHT_M / 2.0
    return big_y * x / y, -big_y * f_px / y  # X (right), Z (forward)


def _boxes_around(
    pixels: npt.NDArray[np.float64], half_w: float = 12.0, half_h: float = 18.0
) -> npt.NDArray[np.float64]:
    return np.column_stack([pixels[:, 0] - half_w, pixels[:, 1] - half_h, pixels[:, 0] + half_w, pixels[:, 1] + half_h])


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -150.0])
def test_a_level_camera_reduces_to_the_study_formula(yaw_deg: float) -> None:
    camera = _camera(yaw_rad=math.radians(yaw_deg))
    rng = np.random.default_rng(3)
    # Below the horizon (v > cy) across the image.
    pixels = np.column_stack([rng.uniform(20.0, 620.0, 50), rng.uniform(250.0, 470.0, 50)])
    cones = cones_from_boxes(camera, _boxes_around(pixels), cone_height_m=CONE_HEIGHT_M)
    assert cones.valid.all()
    big_x, big_z = _study_level_camera(pixels[:, 0], pixels[:, 1], f_px=500.0, cx=319.5, cy=239.5, camera_height_m=0.15)
    # Camera frame (X right, Z forward) of a level camera -> base_link: forward Z, left -X, turned by yaw.
    yaw = math.radians(yaw_deg)
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-math.sin(yaw), math.cos(yaw)])
    expected = np.array([0.1, 0.02]) + big_z[:, None] * fwd - big_x[:, None] * left
    np.testing.assert_allclose(cones.position_m, expected, rtol=0.0, atol=1e-9)


def test_a_level_camera_with_distortion_is_the_formula_on_the_undistorted_point() -> None:
    camera = _camera(dist=True)
    pixels = np.array([[100.0, 400.0], [320.0, 300.0], [600.0, 460.0]])
    cones = cones_from_boxes(camera, _boxes_around(pixels), cone_height_m=CONE_HEIGHT_M)
    xy = camera.undistort_pixels(pixels)  # normalized: the undistorted pixel is f * xy + c
    big_x, big_z = _study_level_camera(
        500.0 * xy[:, 0] + 319.5, 500.0 * xy[:, 1] + 239.5, f_px=500.0, cx=319.5, cy=239.5, camera_height_m=0.15
    )
    np.testing.assert_allclose(cones.position_m, np.column_stack([0.1 + big_z, 0.02 - big_x]), atol=1e-9)
    # Without undistortion the study's formula would be centimetres off in the corner.
    raw_x, raw_z = _study_level_camera(pixels[:, 0], pixels[:, 1], f_px=500.0, cx=319.5, cy=239.5, camera_height_m=0.15)
    raw = np.column_stack([0.1 + raw_z, 0.02 - raw_x])
    assert np.hypot(*(raw[0] - cones.position_m[0])) > 0.02


def test_pitch_and_roll_are_used_where_the_level_formula_fails() -> None:
    camera = _camera(pitch_rad=math.radians(25.0), roll_rad=math.radians(6.0))
    truth = np.array([[0.6, 0.1], [0.9, -0.25], [0.45, 0.2], [1.3, 0.3]])
    centres = np.column_stack([truth, np.full(len(truth), CONE_HEIGHT_M / 2.0)])
    rvec, tvec = rvec_tvec(camera.camera_from_base)
    px, _ = cv2.projectPoints(centres.reshape(-1, 1, 3), rvec, tvec, camera.camera_matrix, camera.dist_coeffs)
    pixels = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    assert camera.project(centres).visible.all()
    cones = cones_from_boxes(camera, _boxes_around(pixels), cone_height_m=CONE_HEIGHT_M)
    np.testing.assert_allclose(cones.position_m, truth, atol=1e-6)
    big_x, big_z = _study_level_camera(pixels[:, 0], pixels[:, 1], f_px=500.0, cx=319.5, cy=239.5, camera_height_m=0.15)
    level = np.column_stack([0.1 + big_z, 0.02 - big_x])
    assert np.max(np.hypot(*(level - truth).T)) > 0.2  # what ignoring the pitch would cost


def _r2g_cases(seed: int = 11) -> list[tuple[CameraModel, npt.NDArray[np.float64]]]:
    """Per r2g eye, cone positions (N, 2) within 2 m whose whole cone is in the eye's valid view."""
    rng = np.random.default_rng(seed)
    ring = np.linspace(0.0, 2.0 * math.pi, 48, endpoint=False)
    out = []
    for camera in load_rig("r2g").eyes:
        kept = []
        for p in rng.uniform(-2.0, 2.0, (200, 2)):
            if not 0.3 <= math.hypot(*p) <= 2.0:
                continue
            if camera.project(_cone_points(p, ring)).visible.all():
                kept.append(p)
        out.append((camera, np.array(kept)))
    return out


def _cone_points(p: npt.NDArray[np.float64], ring: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    base = np.column_stack([p[0] + CONE_BASE_RADIUS_M * np.cos(ring), p[1] + CONE_BASE_RADIUS_M * np.sin(ring)])
    top = np.column_stack([p[0] + CONE_TOP_RADIUS_M * np.cos(ring), p[1] + CONE_TOP_RADIUS_M * np.sin(ring)])
    return np.vstack(
        [np.column_stack([base, np.zeros(len(ring))]), np.column_stack([top, np.full(len(ring), CONE_HEIGHT_M)])]
    )


def test_cone_centres_rendered_through_the_r2g_eyes_come_back_where_they_were() -> None:
    total = 0
    for camera, truth in _r2g_cases():
        assert len(truth) >= 5, camera.name
        centres = np.column_stack([truth, np.full(len(truth), CONE_HEIGHT_M / 2.0)])
        rvec, tvec = rvec_tvec(camera.camera_from_base)
        px, _ = cv2.projectPoints(centres.reshape(-1, 1, 3), rvec, tvec, camera.camera_matrix, camera.dist_coeffs)
        cones = cones_from_boxes(
            camera, _boxes_around(np.asarray(px, dtype=np.float64).reshape(-1, 2)), cone_height_m=CONE_HEIGHT_M
        )
        assert cones.valid.all()
        np.testing.assert_allclose(cones.position_m, truth, atol=1e-6, err_msg=camera.name)
        total += len(truth)
    assert total >= 100


def _silhouette_box(
    camera: CameraModel, p: npt.NDArray[np.float64], ring: npt.NDArray[np.float64]
) -> list[list[float]]:
    """The box a detector draws round a rendered cone at ``p``: its silhouette's extremes through ``camera``."""
    rvec, tvec = rvec_tvec(camera.camera_from_base)
    pts = _cone_points(p, ring)
    px, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, camera.camera_matrix, camera.dist_coeffs)
    px = px.reshape(-1, 2)
    return [[float(px[:, 0].min()), float(px[:, 1].min()), float(px[:, 0].max()), float(px[:, 1].max())]]


def test_boxes_of_whole_cones_through_the_r2g_eyes_place_them_within_centimetres() -> None:
    """The box of a rendered cone (its silhouette's extremes), both reference points."""
    ring = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
    errors: dict[str, list[float]] = {"centre": [], "base": []}
    for camera, truth in _r2g_cases():
        for p in truth:
            box = _silhouette_box(camera, p, ring)
            for reference, found in errors.items():
                cone = cones_from_boxes(
                    camera, box, cone_height_m=CONE_HEIGHT_M, reference=reference, base_radius_m=CONE_BASE_RADIUS_M
                )
                found.append(float(np.hypot(*(cone.position_m[0] - p))))
    centre, base = np.array(errors["centre"]), np.array(errors["base"])
    # Measured: centre median 1.6 cm (max 3.5 cm), base median 0.4 cm (max 2.5 cm) over 8 eyes.
    assert np.median(centre) < 0.025 and np.max(centre) < 0.05
    assert np.median(base) < 0.01 and np.max(base) < 0.04


def test_the_covariance_grows_with_range_and_stretches_along_the_bearing() -> None:
    camera = _camera(pitch_rad=math.radians(10.0))
    pixels = np.array([[320.0, 420.0], [320.0, 260.0], [320.0, 190.0], [60.0, 240.0], [580.0, 240.0]])
    cones = cones_from_boxes(camera, _boxes_around(pixels), cone_height_m=CONE_HEIGHT_M, noise=FloorNoise())
    assert cones.valid.all()
    cov = cones.covariance_m2
    np.testing.assert_allclose(cov, np.transpose(cov, (0, 2, 1)))
    eigen = np.linalg.eigvalsh(cov)
    assert np.all(eigen > 0.0)
    # Straight ahead, three ranges: both the largest and the smallest sigma grow with range.
    order = np.argsort(cones.range_m[:3])
    assert np.all(np.diff(eigen[:3][order], axis=0) > 0.0)
    # The major axis points along the viewing direction from the camera.
    for i in range(len(pixels)):
        values, vectors = np.linalg.eigh(cov[i])
        major = vectors[:, 1]
        sight = cones.position_m[i] - camera.position_m[:2]
        assert abs(float(major @ sight)) / np.linalg.norm(sight) > 0.95
        if cones.range_m[i] > 0.6:
            assert values[1] > 4.0 * values[0]
    assert cones.bearing_rad[3] > 0.0 > cones.bearing_rad[4]


def test_rays_at_or_above_the_horizon_give_no_cone() -> None:
    camera = _camera()
    boxes = _boxes_around(np.array([[320.0, 239.5], [320.0, 100.0], [320.0, 400.0]]), half_h=0.0)
    cones = cones_from_boxes(camera, boxes, cone_height_m=CONE_HEIGHT_M, reference="base")
    assert cones.valid.tolist() == [False, False, True]
    assert np.isnan(cones.position_m[:2]).all() and np.isfinite(cones.covariance_m2[2]).all()
    assert np.isnan(floor_points(camera, [[320.0, 100.0]])).all()


def test_reference_pixels_and_odom() -> None:
    boxes = [[10.0, 20.0, 30.0, 60.0]]
    np.testing.assert_allclose(reference_pixels(boxes, "centre"), [[20.0, 40.0]])
    np.testing.assert_allclose(reference_pixels(boxes, "base"), [[20.0, 60.0]])
    with pytest.raises(ValueError, match="reference"):
        reference_pixels(boxes, "top")
    camera = _camera()
    cones = cones_from_boxes(camera, _boxes_around(np.array([[400.0, 400.0]])), cone_height_m=CONE_HEIGHT_M)
    position, covariance = to_odom(cones, 1.0, 2.0, math.pi / 2.0)
    x, y = cones.position_m[0]
    np.testing.assert_allclose(position[0], [1.0 - y, 2.0 + x], atol=1e-12)
    np.testing.assert_allclose(np.linalg.eigvalsh(covariance[0]), np.linalg.eigvalsh(cones.covariance_m2[0]))


def test_a_fisheye_eye_places_cones_through_its_own_lens() -> None:
    k = np.array([[420.0, 0.0, 639.5], [0.0, 420.0, 359.5], [0.0, 0.0, 1.0]])
    pose = mount_pose(x_m=0.2, y_m=0.0, z_m=0.15, yaw_rad=0.0, pitch_down_rad=math.radians(12.0), roll_rad=0.03)
    camera = CameraModel("fish", 1280, 720, k, np.array([0.02, -0.005, 0.001, 0.0]), pose, "fisheye")
    truth = np.array([[0.5, 0.0], [0.8, 0.6], [1.5, -0.9], [0.4, -0.5]])
    centres = np.column_stack([truth, np.full(len(truth), CONE_HEIGHT_M / 2.0)])
    rvec, tvec = rvec_tvec(camera.camera_from_base)
    fisheye: Any = cv2.fisheye
    px, _ = fisheye.projectPoints(centres.reshape(-1, 1, 3), rvec, tvec, camera.camera_matrix, camera.dist_coeffs)
    cones = cones_from_boxes(camera, _boxes_around(px.reshape(-1, 2)), cone_height_m=CONE_HEIGHT_M)
    np.testing.assert_allclose(cones.position_m, truth, atol=1e-6)


def test_the_box_corrected_for_the_cones_body_places_it_where_it_stands() -> None:
    """The same silhouette boxes as above: the correction takes the lens's stretch of the body off the box."""
    ring = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
    shape = ConeShape(CONE_BASE_RADIUS_M, CONE_TOP_RADIUS_M, CONE_HEIGHT_M)
    assert ConeShape.scaled(CONE_HEIGHT_M) == shape
    plain: list[float] = []
    corrected: list[float] = []
    for camera, truth in _r2g_cases():
        for p in truth:
            box = _silhouette_box(camera, p, ring)
            for found, cone_shape in ((plain, None), (corrected, shape)):
                cone = cones_from_boxes(camera, box, cone_height_m=CONE_HEIGHT_M, shape=cone_shape)
                found.append(float(np.hypot(*(cone.position_m[0] - p))))
    # Measured: 1.7 cm median (3.6 cm max) plain; corrected 0.4 mm median, 1.7 mm max (one pass).
    assert np.median(plain) > 0.01
    assert np.median(corrected) < 0.001 and np.max(corrected) < 0.005


def test_the_node_takes_the_detectors_horizontal_bias_off_its_boxes() -> None:
    """Boxes 1 px right of the cones (the shipped model's bias at 640 px) land where unbiased boxes do."""
    rig = load_rig("r2g")
    camera = rig.pair("front").left.scaled(640, 360)
    ring = np.linspace(0.0, 2.0 * math.pi, 48, endpoint=False)
    spots = [np.array([0.8, 0.2]), np.array([1.5, -0.4])]
    boxes = [_silhouette_box(camera, p, ring)[0] for p in spots]
    topic = cone_boxes_topic(15.0)

    def placed(offset_px: float, box_offset_x: float) -> npt.NDArray[np.float64]:
        node = FloorConesNode(rig, topic, cone_height_m=CONE_HEIGHT_M, box_offset_x=box_offset_x)
        # The silhouettes' boxes are in the camera model's pixel-centre convention; a detector's
        # are in YOLO's pixel-edge one, half a pixel more on both axes.
        h = 0.5
        image = ImageBoxes(
            "camera_front",
            0.0,
            0,
            640,
            360,
            tuple(ImageBox(x0 + offset_px + h, y0 + h, x1 + offset_px + h, y1 + h, 0.9, 0) for x0, y0, x1, y1 in boxes),
        )
        bus = Bus((topic, CONES))
        bus.publish(topic, ConeBoxes(0.0, (image,), "test", 0.0), 0.0)
        out = node.step(Inputs(bus, node), 0.0)[CONES]
        return np.array([(c.x_m, c.y_m) for c in out.cones])

    truth = placed(0.0, 0.0)
    shape = ConeShape.scaled(CONE_HEIGHT_M)
    direct = cones_from_boxes(camera, np.array(boxes), cone_height_m=CONE_HEIGHT_M, shape=shape).position_m
    np.testing.assert_allclose(truth, direct, atol=1e-9)  # edge-convention boxes land as the model's own do
    biased = placed(1.0, 0.0)
    corrected = placed(1.0, -1.0 / 640.0)
    assert np.hypot(*(truth - np.array(spots)).T).max() < 0.01
    lateral_m = np.hypot(*(biased - truth).T)
    assert lateral_m.min() > 0.001  # 1 px is millimetres of bearing error at these ranges
    assert np.hypot(*(corrected - truth).T).max() < 1e-9
