"""Rendered images: what is drawn where the camera model says, occlusion, clipping, determinism, the sim cameras."""

from __future__ import annotations

import asyncio
import math
import multiprocessing
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from functools import cache
from multiprocessing import shared_memory
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from avapp.camera import CameraModel, Rig, load_rig, split_side_by_side
from avapp.errors import DriverOperationError
from avapp.sim.cameras import RenderWorkers, RigRenderer, SimStereoCamera, make_sim_cameras, render_rig
from avapp.sim.render import (
    IDEAL_SENSOR,
    R2G_STYLE,
    ConeLayout,
    SceneRenderer,
    SceneStyle,
    SensorStyle,
    cone_solids,
    render_eye,
    visibility_order,
    with_plain_floor,
)
from avapp.sim.scenario import Box, Pose2D, Scenario, Wall, load_scenario

ORIGIN = Pose2D(0.0, 0.0, 0.0)
WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
# Flat white cones on a black world: a pixel's brightness is the share of it the cone covers.
MEASURE_STYLE = replace(
    with_plain_floor(R2G_STYLE),
    cone_bgr=WHITE,
    cone_band_bgr=WHITE,
    ambient=1.0,
    diffuse=0.0,
    horizon_bgr=BLACK,
    zenith_bgr=BLACK,
)
Image = npt.NDArray[np.uint8]


@cache
def r2g_rig() -> Rig:
    return load_rig("r2g")


def eye_names() -> list[str]:
    return [eye.name for eye in r2g_rig().eyes]


def make_scenario(
    *,
    cones: list[tuple[float, float]] | tuple[()] = (),
    obstacles: tuple[Box, ...] = (),
    walls: tuple[Wall, ...] = (),
) -> Scenario:
    return Scenario(
        name="test",
        description="test",
        vehicle="r2g",
        top_speed_mps=1.0,
        start=ORIGIN,
        route_xy=np.array([[0.0, 0.0], [1.0, 0.0]]),
        cones_xy=np.array(cones, dtype=np.float64).reshape(-1, 2),
        obstacles=obstacles,
        walls=walls,
        max_duration_s=10.0,
        goal_tolerance_m=0.1,
        route_spacing_m=0.05,
    )


def floor_point(camera: CameraModel, u: float, v: float) -> tuple[float, float]:
    """Where the ray through pixel (u, v) meets the floor, base_link (the car at the origin)."""
    ray = camera.base_from_camera[:3, :3] @ np.append(camera.undistort_pixels([[u, v]])[0], 1.0)
    centre = camera.position_m
    t = -centre[2] / ray[2]
    return float(centre[0] + t * ray[0]), float(centre[1] + t * ray[1])


def cone_corners(x: float, y: float, style: SceneStyle = R2G_STYLE) -> npt.NDArray[np.float64]:
    """The 8 corners of a cone: base square (counter-clockwise) then top square."""
    b, t, h = style.cone_base_m / 2, style.cone_top_m / 2, style.cone_height_m
    square = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    base = np.column_stack([x + b * square[:, 0], y + b * square[:, 1], np.zeros(4)])
    top = np.column_stack([x + t * square[:, 0], y + t * square[:, 1], np.full(4, h)])
    return np.vstack([base, top])


def projected_silhouette(camera: CameraModel, corners: npt.NDArray[np.float64]) -> tuple[float, float, float]:
    """Area and centroid of the cone's image, from cv2.projectPoints of points along the edges of its
    faces that face the camera (which do not overlap, so their moments add up)."""
    centre = corners.mean(axis=0)
    faces = [(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7)]
    area = mx = my = 0.0
    f = np.linspace(0.0, 1.0, 200, endpoint=False)[:, None]
    for face in faces:
        quad = corners[list(face)]
        normal = np.cross(quad[1] - quad[0], quad[3] - quad[0])
        if normal @ (quad.mean(axis=0) - centre) < 0.0:
            normal = -normal
        if normal @ (camera.position_m - quad.mean(axis=0)) <= 0.0:
            continue
        outline = np.vstack([quad[i] * (1 - f) + quad[(i + 1) % 4] * f for i in range(4)])
        px = camera.project(outline).pixels
        x, y = px[:, 0], px[:, 1]
        x2, y2 = np.roll(x, -1), np.roll(y, -1)
        cross = x * y2 - x2 * y
        a = cross.sum() / 2.0
        area += abs(a)
        mx += abs(a) * ((x + x2) * cross).sum() / (6.0 * a)
        my += abs(a) * ((y + y2) * cross).sum() / (6.0 * a)
    return area, mx / area, my / area


# --- the required check: drawn where cv2.projectPoints says, in every eye -----------------


@pytest.mark.parametrize("eye_name", eye_names())
def test_cone_corners_are_drawn_where_the_camera_model_projects_them(eye_name: str) -> None:
    """In every eye of the r2g rig at its calibrated resolution (distortion included), a cone placed
    in the world is drawn with its silhouette corners within 1 px, and its coverage centroid within
    0.25 px, of where cv2.projectPoints puts the same 3D points; a far cone of a few pixels (drawn
    with OpenCV's own anti-aliasing) within 0.6 px."""
    camera = next(e for e in r2g_rig().eyes if e.name == eye_name)
    w, h = camera.width_px, camera.height_px
    # Near the centre, near the left edge (strong distortion), lower right, and far away.
    targets = [(0.5 * w, 0.72 * h), (0.12 * w, 0.62 * h), (0.86 * w, 0.78 * h), (0.5 * w, 0.385 * h)]
    spots = [floor_point(camera, u, v) for u, v in targets]
    renderer = SceneRenderer(make_scenario(cones=spots), seed=0, style=MEASURE_STYLE, sensor=IDEAL_SENSOR)
    image = renderer.render(renderer.eye(camera), ORIGIN)
    coverage = image.max(axis=2).astype(np.float64) / 255.0
    gray = image.max(axis=2).astype(np.float32)
    for index, (x, y) in enumerate(spots):
        corners = cone_corners(x, y)
        area, cx, cy = projected_silhouette(camera, corners)
        px = camera.project(corners).pixels
        x0, y0 = np.floor(px.min(axis=0)).astype(int) - 3
        x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 4
        assert x0 >= 0 and y0 >= 0 and x1 <= w and y1 <= h, "the cone must lie inside the image"
        window = coverage[y0:y1, x0:x1]
        rows, cols = np.mgrid[y0:y1, x0:x1]
        drawn = window.sum()
        centroid_error = math.hypot((window * cols).sum() / drawn - cx, (window * rows).sum() / drawn - cy)
        far = index == 3
        assert centroid_error < (0.6 if far else 0.25), f"cone {index}: centroid {centroid_error:.3f} px off"
        assert drawn == pytest.approx(area, rel=0.35 if far else 0.02)
        if far:
            continue
        # Corners of the silhouette (the convex hull of the projected corners) that are sharp
        # enough to locate, refined on the rendered image from a guess 1.4 px away.
        hull = cv2.convexHull(px.astype(np.float32), returnPoints=False).ravel()
        checked = 0
        for j, i in enumerate(hull):
            a = px[hull[j - 1]] - px[i]
            b = px[hull[(j + 1) % len(hull)]] - px[i]
            angle = math.degrees(math.acos(float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))))
            if angle > 140.0:
                continue
            guess = (px[i] + [1.2, -0.8]).astype(np.float32).reshape(1, 1, 2)
            criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
            found = cv2.cornerSubPix(gray, guess, (3, 3), (-1, -1), criteria).reshape(2)
            error = float(np.linalg.norm(found - px[i]))
            assert error < 1.0, f"cone {index}, corner {i}: found {error:.2f} px from its projection"
            checked += 1
        assert checked >= 3


def test_a_large_solid_drawn_directly_is_within_half_a_pixel() -> None:
    # A big cone filling a large part of the model3 front eye: OpenCV's anti-aliased fill.
    rig = load_rig("model3")
    camera = rig.eyes[0]
    style = replace(
        with_plain_floor(replace(R2G_STYLE, cone_base_m=1.2, cone_top_m=0.3, cone_height_m=1.5)),
        cone_bgr=WHITE,
        cone_band_bgr=WHITE,
        ambient=1.0,
        diffuse=0.0,
        horizon_bgr=BLACK,
        zenith_bgr=BLACK,
    )
    x, y = floor_point(camera, 0.5 * camera.width_px, 0.8 * camera.height_px)
    renderer = SceneRenderer(make_scenario(cones=[(x, y)]), seed=0, style=style, sensor=IDEAL_SENSOR)
    image = renderer.render(renderer.eye(camera), ORIGIN)
    coverage = image.max(axis=2).astype(np.float64) / 255.0
    corners = cone_corners(x, y, style)
    area, cx, cy = projected_silhouette(camera, corners)
    extent = np.ptp(camera.project(corners).pixels, axis=0)
    assert extent[0] * extent[1] > 256 * 256  # past the supersampled size
    rows, cols = np.mgrid[: camera.height_px, : camera.width_px]
    drawn = coverage.sum()
    assert math.hypot((coverage * cols).sum() / drawn - cx, (coverage * rows).sum() / drawn - cy) < 0.5
    assert drawn == pytest.approx(area, rel=0.01)


# --- floor ---------------------------------------------------------------------------------


@cache
def cone_track_rig_views() -> tuple[SceneRenderer, RigRenderer, Scenario]:
    scenario = load_scenario("cone-track")
    bare = replace(scenario, cones_xy=np.zeros((0, 2)))  # the tape unobstructed
    renderer = SceneRenderer(bare, seed=0, sensor=IDEAL_SENSOR)
    return renderer, RigRenderer(renderer, r2g_rig(), render_size=(640, 360)), scenario


@pytest.mark.parametrize("eye_name", eye_names())
def test_tape_lines_appear_where_the_route_edges_project(eye_name: str) -> None:
    _, rig_renderer, scenario = cone_track_rig_views()
    camera = rig_renderer.views[eye_name].model
    pose = Pose2D(3.0, 0.0, 0.0)  # halfway along the first straight: tape on every side
    image = rig_renderer.render_eye(eye_name, pose).astype(np.int32).sum(axis=2) / 3.0
    route = np.asarray(scenario.route_xy)
    tangent = np.gradient(route, axis=0)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]]) / np.hypot(*tangent.T)[:, None]
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)

    def pixels_of(points_map: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        d = points_map - (pose.x_m, pose.y_m)
        base = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], np.zeros(len(d))])
        result = camera.project(base)
        near = np.hypot(base[:, 0] - camera.position_m[0], base[:, 1] - camera.position_m[1]) < 1.5
        inside = result.visible & near
        inside &= (result.pixels[:, 0] > 2) & (result.pixels[:, 0] < camera.width_px - 3)
        inside &= (result.pixels[:, 1] > 2) & (result.pixels[:, 1] < camera.height_px - 3)
        return result.pixels, inside

    checked = 0
    for offset in R2G_STYLE.floor.line_offsets_m:
        on_px, on_ok = pixels_of(route + offset * normal)
        beside_px, beside_ok = pixels_of(route + (offset + 0.06) * normal)
        ok = on_ok & beside_ok
        for (u, v), (bu, bv) in zip(on_px[ok], beside_px[ok], strict=True):
            # Black tape (~40) on light concrete (~170); foreshortened to a few pixels at 1.5 m.
            on, beside = image[round(v), round(u)], image[round(bv), round(bu)]
            assert on < 100, f"no tape at ({u:.1f}, {v:.1f})"
            assert beside > 130, f"tape beside the line at ({bu:.1f}, {bv:.1f})"
            checked += 1
    assert checked >= 10, f"only {checked} tape points in view"


def test_floor_texture_is_the_scenario_floor_under_the_pose() -> None:
    # Moving the car moves the floor in the image; the texture's affine maps base_link to texels.
    renderer, rig_renderer, scenario = cone_track_rig_views()
    a = rig_renderer.render_eye("front_left", scenario.start)
    b = rig_renderer.render_eye("front_left", replace(scenario.start, x_m=scenario.start.x_m + 0.5))
    assert np.mean(np.abs(a.astype(np.int16) - b.astype(np.int16))) > 2.0
    texture = renderer.texture
    affine = texture.affine(scenario.start, 1)
    col, row = affine @ np.array([0.0, 0.0, 1.0])
    expected = (np.array([scenario.start.x_m, scenario.start.y_m]) - texture.origin_xy_m) / texture.texel_m - 0.5
    np.testing.assert_allclose([col, row], expected / 2.0)


# --- occlusion and clipping ----------------------------------------------------------------


def orange_pixels(image: Image) -> int:
    b, g, r = (image[:, :, i].astype(np.int32) for i in range(3))
    return int(np.count_nonzero((r > 150) & (r - b > 90) & (r - g > 40)))


def front_eye() -> CameraModel:
    return r2g_rig().eyes[0].scaled(640, 360)


def test_a_cone_behind_a_box_is_hidden_and_one_in_front_is_seen() -> None:
    camera = front_eye()
    style = with_plain_floor(R2G_STYLE, (128, 128, 128))
    box = Box(center_x_m=0.9, center_y_m=0.03, length_m=0.2, width_m=0.4, yaw_rad=0.0)

    def render(cones: list[tuple[float, float]], obstacles: tuple[Box, ...]) -> Image:
        scenario = make_scenario(cones=cones, obstacles=obstacles)
        return render_eye(SceneRenderer(scenario, seed=0, style=style, sensor=IDEAL_SENSOR), camera, ORIGIN)

    assert orange_pixels(render([(1.5, 0.03)], ())) > 50
    assert orange_pixels(render([(1.5, 0.03)], (box,))) == 0
    assert orange_pixels(render([(0.6, 0.03)], (box,))) > 50


def test_visibility_order_is_right_where_nearest_point_order_is_wrong() -> None:
    # A long wall at x = 1 and a cone in front of its far part: the wall's nearest point (1, 0) is
    # nearer than the cone (0.9, 3), yet the cone hides the wall, so the wall is drawn first.
    wall = np.array([[1.05, 5.0], [0.95, 5.0], [0.95, -5.0], [1.05, -5.0]])
    cone = np.array([[0.925, 3.025], [0.875, 3.025], [0.875, 2.975], [0.925, 2.975]])
    assert visibility_order(np.stack([cone, wall]), np.zeros(2)) == [1, 0]
    assert visibility_order(np.stack([wall, cone]), np.zeros(2)) == [0, 1]
    # Side by side (no overlap in angle): farthest first.
    farther = cone + np.array([3.0, -6.0])
    assert visibility_order(np.stack([cone, farther]), np.zeros(2)) == [1, 0]


def test_the_long_wall_case_renders_the_cone_in_front() -> None:
    camera = front_eye()
    style = with_plain_floor(R2G_STYLE, (128, 128, 128))
    wall = Wall(x1_m=1.5, y1_m=-3.0, x2_m=1.5, y2_m=3.0, thickness_m=0.02)
    # A cone left of the axis, in front of the wall's part it hides.
    scenario = make_scenario(cones=[(1.2, 0.6)], walls=(wall,))
    image = render_eye(SceneRenderer(scenario, seed=0, style=style, sensor=IDEAL_SENSOR), camera, ORIGIN)
    assert orange_pixels(image) > 50


def test_a_cone_behind_the_camera_is_not_drawn() -> None:
    camera = front_eye()
    style = with_plain_floor(R2G_STYLE, (128, 128, 128))
    empty = render_eye(SceneRenderer(make_scenario(), seed=0, style=style, sensor=IDEAL_SENSOR), camera, ORIGIN)
    # Behind the front camera (the car's rear), beside it (90 degrees off-axis) and just under the lens.
    for spot in [(-0.5, 0.0), (0.0, 0.0), (0.2, 0.3), (0.2, -0.3), (0.22, 0.03)]:
        scenario = make_scenario(cones=[spot])
        image = render_eye(SceneRenderer(scenario, seed=0, style=style, sensor=IDEAL_SENSOR), camera, ORIGIN)
        changed = np.count_nonzero(np.any(image != empty, axis=2))
        assert changed == 0, f"cone at {spot} changed {changed} pixels"


def test_a_wall_from_behind_the_camera_to_ahead_is_clipped_at_the_near_plane() -> None:
    camera = front_eye()
    style = replace(with_plain_floor(R2G_STYLE, (128, 128, 128)), wall_bgr=(0, 200, 0), ambient=1.0, diffuse=0.0)
    # A wall beside the car's left, from 3 m behind to 3 m ahead: only the left of the front image.
    wall = Wall(x1_m=-3.0, y1_m=0.4, x2_m=3.0, y2_m=0.4, thickness_m=0.02)
    scenario = make_scenario(walls=(wall,))
    image = render_eye(SceneRenderer(scenario, seed=0, style=style, sensor=IDEAL_SENSOR), camera, ORIGIN)
    green = (image[:, :, 1] > 150) & (image[:, :, 0] < 60) & (image[:, :, 2] < 60)
    columns = np.flatnonzero(green.any(axis=0))
    assert len(columns) > 100
    principal = camera.camera_matrix[0, 2]
    assert columns.max() < principal, "the wall leaked into the right half (mirrored from behind the camera)"
    assert columns.min() == 0  # it reaches the image's left border


# --- determinism and the sensor --------------------------------------------------------------


@cache
def small_rig() -> Rig:
    return r2g_rig().scaled(320, 180)


def test_same_seed_same_bytes_other_seed_differs() -> None:
    scenario = load_scenario("cone-track")
    camera = small_rig().eyes[0]

    def frame(seed: int, sequence: int) -> bytes:
        renderer = SceneRenderer(scenario, seed=seed)
        return renderer.render(renderer.eye(camera), scenario.start, sequence=sequence).tobytes()

    first = frame(0, 5)
    assert frame(0, 5) == first
    assert frame(1, 5) != first
    assert frame(0, 6) != first


def test_the_floor_atlas_holds_what_the_eyes_read_and_out_takes_the_image() -> None:
    # The atlas is warped only as far as the prepared eyes read it; rendered from a
    # whole one, and into a given array, every eye's image is the same bytes.
    rig_renderer, scenario = cone_track_small()
    renderer = rig_renderer.renderer
    pose = Pose2D(scenario.start.x_m + 0.4, scenario.start.y_m - 0.1, scenario.start.yaw_rad + 0.3)
    tile = renderer.atlas.size_px + 2 * renderer.atlas.pad_px
    rows, cols = renderer._atlas_reach[-1]
    assert rows < tile and cols < tile  # the coarsest level is read only near its middle
    whole = renderer.atlas.build(renderer.texture, pose)
    for name, view in rig_renderer.views.items():
        image = renderer.render(view, pose, sequence=4)
        assert np.array_equal(renderer.render(view, pose, sequence=4, atlas=whole), image), name
        out = np.zeros_like(image)
        assert renderer.render(view, pose, sequence=4, out=out) is out
        assert np.array_equal(out, image), name
    with pytest.raises(ValueError, match="not a contiguous"):
        renderer.render(view, pose, out=np.zeros((90, 161, 3), dtype=np.uint8))


def test_the_sensor_varies_exposure_per_frame_and_an_ideal_one_does_not() -> None:
    scenario = load_scenario("cone-track")
    camera = small_rig().eyes[0]
    noisy = SceneRenderer(scenario, seed=0, sensor=SensorStyle(exposure_sigma=0.1, noise_std_dn=0.0))
    view = noisy.eye(camera)
    means = [float(noisy.render(view, scenario.start, sequence=i).mean()) for i in range(6)]
    assert max(means) - min(means) > 3.0
    ideal = SceneRenderer(scenario, seed=0, sensor=IDEAL_SENSOR)
    ideal_view = ideal.eye(camera)
    frames = [ideal.render(ideal_view, scenario.start, sequence=i) for i in range(3)]
    assert all(np.array_equal(frames[0], f) for f in frames[1:])
    # Read noise: neighbouring frames differ pixel by pixel by about sqrt(2) sigma.
    grainy = SceneRenderer(scenario, seed=0, sensor=replace(IDEAL_SENSOR, noise_std_dn=3.0))
    grainy_view = grainy.eye(camera)
    a = grainy.render(grainy_view, scenario.start, sequence=0).astype(np.float64)
    b = grainy.render(grainy_view, scenario.start, sequence=1).astype(np.float64)
    assert np.std(a - b) == pytest.approx(3.0 * math.sqrt(2.0), rel=0.25)


def test_motion_blur_averages_the_exposure() -> None:
    scenario = load_scenario("cone-track")
    camera = small_rig().eyes[0]
    renderer = SceneRenderer(scenario, seed=0, sensor=replace(IDEAL_SENSOR, motion_blur_subframes=5))
    view = renderer.eye(camera)
    pose = scenario.start
    sharp = renderer.render(view, pose)
    assert np.array_equal(renderer.render(view, pose, blur_from=pose), sharp)
    moved = replace(pose, x_m=pose.x_m - 0.05, yaw_rad=pose.yaw_rad - 0.05)
    blurred = renderer.render(view, pose, blur_from=moved)
    assert not np.array_equal(blurred, sharp)
    # Blur lowers local contrast.
    assert cv2.Laplacian(blurred, cv2.CV_64F).var() < cv2.Laplacian(sharp, cv2.CV_64F).var()


def test_output_is_bgr_uint8_of_the_render_size() -> None:
    scenario = load_scenario("town02")
    rig = load_rig("model3").scaled(320, 180)
    renderer = SceneRenderer(scenario, seed=0)
    image = render_eye(renderer, rig.eyes[0], scenario.start)
    assert image.dtype == np.uint8 and image.shape == (180, 320, 3)
    # town02's parked cars and buildings are in view somewhere around the route.
    assert renderer.solids.kinds.count("obstacle") == len(scenario.obstacles)
    assert renderer.solids.kinds.count("wall") == len(scenario.walls)


# --- the sim cameras ----------------------------------------------------------------------------


@cache
def cone_track_small() -> tuple[RigRenderer, Scenario]:
    scenario = load_scenario("cone-track")
    return RigRenderer(SceneRenderer(scenario, seed=3), r2g_rig(), render_size=(160, 90)), scenario


def test_render_rig_gives_all_eight_eyes_the_same_with_threads() -> None:
    rig_renderer, scenario = cone_track_small()
    sequential = render_rig(rig_renderer, scenario.start, sequence=2)
    assert list(sequential) == eye_names()
    assert all(img.shape == (90, 160, 3) and img.dtype == np.uint8 for img in sequential.values())
    with ThreadPoolExecutor(max_workers=2) as pool:
        threaded = render_rig(rig_renderer, scenario.start, sequence=2, executor=pool)
    assert all(np.array_equal(sequential[k], threaded[k]) for k in sequential)


def test_stereo_camera_reads_side_by_side_frames_rendered_off_the_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    rig_renderer, scenario = cone_track_small()
    clock = [10.0]

    def pose_source() -> tuple[Pose2D, float]:
        clock[0] += 0.1
        return scenario.start, clock[0]

    threads: list[int] = []
    original = rig_renderer.render_pair

    def spy(*args: Any, **kwargs: Any) -> Image:
        threads.append(threading.get_ident())
        return original(*args, **kwargs)

    monkeypatch.setattr(rig_renderer, "render_pair", spy)
    camera = SimStereoCamera(rig_renderer, "front", pose_source)

    async def two_frames() -> tuple[Any, Any, int]:
        first = await camera.read()
        second = await camera.read()
        return first, second, threading.get_ident()

    first, second, loop_thread = asyncio.run(two_frames())
    assert (first.camera, first.sequence, first.stamp_s) == ("front", 0, pytest.approx(10.1))
    assert (second.sequence, second.stamp_s) == (1, pytest.approx(10.2))
    assert first.image.shape == (90, 320, 3)
    left, right = split_side_by_side(first.image)
    np.testing.assert_array_equal(left, rig_renderer.render_eye("front_left", scenario.start, sequence=0))
    np.testing.assert_array_equal(right, rig_renderer.render_eye("front_right", scenario.start, sequence=0))
    assert threads and all(t != loop_thread for t in threads)
    camera.close()
    with pytest.raises(DriverOperationError):
        asyncio.run(camera.read())


def test_make_sim_cameras_gives_one_camera_per_pair_and_motion_blur_from_the_last_poses() -> None:
    rig_renderer, scenario = cone_track_small()
    poses = iter([(scenario.start, 0.0), (replace(scenario.start, x_m=scenario.start.x_m + 0.05), 0.05)])
    cameras = make_sim_cameras(rig_renderer, lambda: next(poses), exposure_time_s=0.01)
    assert list(cameras) == ["front", "rear", "left", "right"]
    front = cameras["front"]
    assert isinstance(front, SimStereoCamera)
    assert front._exposure_start(scenario.start, 0.0) is None  # no earlier pose yet
    front.grab()
    start = front._exposure_start(replace(scenario.start, x_m=scenario.start.x_m + 0.05), 0.05)
    assert start is not None and start.x_m == pytest.approx(scenario.start.x_m + 0.04)


def _shared_block_exists(name: str) -> bool:
    try:
        block = shared_memory.SharedMemory(name=name)
    except FileNotFoundError:
        return False
    block.close()
    return True


def test_cameras_rendering_in_worker_processes_give_the_same_bytes_and_leave_nothing_running() -> None:
    rig_renderer, scenario = cone_track_small()
    cones = np.asarray(scenario.cones_xy, dtype=np.float64)
    knocked = ConeLayout.of(cones + 0.02, knocked=np.arange(len(cones)) % 4 == 0, yaw_rad=0.3 * np.ones(len(cones)))
    layouts = iter([ConeLayout.of(cones)] * 4 + [knocked] * 4)
    poses = iter([(scenario.start, 0.0)] * 4 + [(replace(scenario.start, x_m=scenario.start.x_m + 0.3), 0.1)] * 4)
    cameras = make_sim_cameras(rig_renderer, lambda: next(poses), cone_source=lambda: next(layouts), render_workers=2)
    front = cameras["front"]
    assert isinstance(front, SimStereoCamera) and front.workers is not None
    workers = front.workers
    assert all(isinstance(c, SimStereoCamera) and c.workers is workers for c in cameras.values())
    assert workers.processes == []  # started by the first frame, not before

    async def two_rounds() -> list[Any]:
        first = await asyncio.gather(*(camera.read() for camera in cameras.values()))
        return [*first, *await asyncio.gather(*(camera.read() for camera in cameras.values()))]

    frames = asyncio.run(two_rounds())
    processes = workers.processes
    assert len(processes) == 2 and all(p.is_alive() for p in processes)
    blocks = [w.block.name for w in workers._workers] + [b.name for b in workers._atlases]
    assert len(blocks) == 3
    # Byte for byte what the app's process renders (pose, cones and frame number alike).
    moved = replace(scenario.start, x_m=scenario.start.x_m + 0.3)
    for k, frame in enumerate(frames):
        pose, layout = (scenario.start, ConeLayout.of(cones)) if k < 4 else (moved, knocked)
        expected = rig_renderer.render_pair(frame.camera, pose, sequence=frame.sequence, cones=layout)
        assert frame.sequence == k // 4
        assert frame.image.shape == (90, 320, 3) and np.array_equal(frame.image, expected), frame.camera
    names = [eye.name for eye in rig_renderer.rig.eyes]
    everything = workers.render_eyes(names, moved, sequence=7, cones=knocked)
    in_process = render_rig(rig_renderer, moved, sequence=7, cones=knocked)
    assert list(everything) == names and all(np.array_equal(everything[n], in_process[n]) for n in names)
    # The workers stay while any camera uses them and end with the last one.
    for name in ("front", "rear", "left"):
        cameras[name].close()
    assert all(p.is_alive() for p in processes)
    cameras["right"].close()
    assert workers.processes == []
    assert all(not p.is_alive() and p.exitcode == 0 for p in processes)
    assert not any(_shared_block_exists(name) for name in blocks)
    assert not multiprocessing.active_children()
    with pytest.raises(DriverOperationError):
        asyncio.run(front.read())
    with pytest.raises(DriverOperationError, match="after close"):
        workers.render_eyes(names[:1], moved)


def test_motion_blurred_frames_from_the_workers_are_those_of_the_process() -> None:
    scenario = load_scenario("cone-track")
    renderer = SceneRenderer(scenario, seed=5, sensor=SensorStyle(motion_blur_subframes=3))
    rig_renderer = RigRenderer(renderer, r2g_rig(), render_size=(160, 90))
    moved = replace(scenario.start, x_m=scenario.start.x_m + 0.1, yaw_rad=scenario.start.yaw_rad + 0.05)
    poses = iter([(scenario.start, 0.0), (moved, 0.05)])
    cameras = make_sim_cameras(
        rig_renderer, lambda: next(poses), pairs=["left"], exposure_time_s=0.02, render_workers=2
    )
    camera = cameras["left"]
    assert isinstance(camera, SimStereoCamera)
    try:
        camera.grab()
        start = camera._exposure_start(moved, 0.05)
        blurred = camera.grab()  # the sub-frames' floor atlases built in the workers
    finally:
        camera.close()
    assert start is not None
    expected = rig_renderer.render_pair("left", moved, sequence=1, blur_from=start)
    assert np.array_equal(blurred.image, expected)
    assert not np.array_equal(blurred.image, rig_renderer.render_pair("left", moved, sequence=1))


def test_a_render_worker_that_dies_fails_the_frame_in_one_line_and_close_still_ends_the_rest() -> None:
    rig_renderer, scenario = cone_track_small()
    workers = RenderWorkers(rig_renderer, 2)
    camera = SimStereoCamera(rig_renderer, "rear", lambda: (scenario.start, 0.0), workers=workers)
    first = camera.grab()
    assert np.array_equal(first.image, rig_renderer.render_pair("rear", scenario.start, sequence=0))
    processes = workers.processes
    processes[1].kill()
    processes[1].join()
    with pytest.raises(DriverOperationError, match="render worker render-1 exited") as failure:
        camera.grab()
    assert "\n" not in str(failure.value)
    with pytest.raises(DriverOperationError, match="render worker"):  # no frame from half a pool
        camera.grab()
    with pytest.raises(ValueError, match="unknown or out of shape"):
        workers.render_into(["no_such_eye"], [np.empty((90, 160, 3), np.uint8)], scenario.start)
    camera.close()
    assert workers.processes == [] and not any(p.is_alive() for p in processes)
    assert not multiprocessing.active_children()


# --- cones where the world has them ---------------------------------------------------------------


def cone_mask(camera: CameraModel, layout: ConeLayout | None, cones: list[tuple[float, float]]) -> Image:
    """Pixels a cone changes in ``camera``'s image of a plain grey floor, with the cones at ``layout``."""
    style = with_plain_floor(R2G_STYLE, (128, 128, 128))
    renderer = SceneRenderer(make_scenario(cones=cones), seed=0, style=style, sensor=IDEAL_SENSOR)
    empty = render_eye(SceneRenderer(make_scenario(), seed=0, style=style, sensor=IDEAL_SENSOR), camera, ORIGIN)
    image = renderer.render(renderer.eye(camera), ORIGIN, cones=layout)
    changed: Image = (np.abs(image.astype(np.int16) - empty.astype(np.int16)).max(axis=2) > 8).astype(np.uint8)
    return changed


def test_the_scenario_layout_renders_as_without_one_and_a_moved_cone_moves() -> None:
    camera = front_eye()
    spots = [(0.6, 0.03), (0.9, -0.15)]
    standing = cone_mask(camera, None, spots)
    assert np.array_equal(cone_mask(camera, ConeLayout.of(spots), spots), standing)
    moved = cone_mask(camera, ConeLayout.of([(0.6, 0.03), (0.9, 0.15)]), spots)
    old = camera.project(np.array([[0.9, -0.15, 0.03]])).pixels[0]
    new = camera.project(np.array([[0.9, 0.15, 0.03]])).pixels[0]
    assert standing[round(old[1]), round(old[0])] and not moved[round(old[1]), round(old[0])]
    assert moved[round(new[1]), round(new[0])] and not standing[round(new[1]), round(new[0])]


def test_a_knocked_cone_lies_on_its_side_where_the_world_has_it() -> None:
    camera = front_eye()
    spot = [(0.6, 0.0)]
    up = cone_mask(camera, None, spot)
    # Knocked over with its tip to the car's left: lower and wider in the image than standing.
    down = cone_mask(camera, ConeLayout.of(spot, knocked=[True], yaw_rad=[math.pi / 2]), spot)
    up_rows, up_cols = np.nonzero(up)
    down_rows, down_cols = np.nonzero(down)
    assert down_rows.min() > up_rows.min() + 3
    assert np.ptp(down_cols) > np.ptp(up_cols) + 5
    # Inside the projection of its box: the footprint (70 mm along the tip) up to its top.
    solids = cone_solids(R2G_STYLE, ConeLayout.of(spot, knocked=[True], yaw_rad=[math.pi / 2]))
    top = float(solids.heights[0])
    assert R2G_STYLE.cone_base_m * 0.9 < top < R2G_STYLE.cone_height_m
    corners = np.array([[x, y, z] for x, y in solids.footprints[0] for z in (0.0, top)])
    px = camera.project(corners).pixels
    assert down_cols.min() >= px[:, 0].min() - 1.0 and down_cols.max() <= px[:, 0].max() + 1.0
    assert down_rows.min() >= px[:, 1].min() - 1.0 and down_rows.max() <= px[:, 1].max() + 1.0
    # Still a cone: orange with the white band, on its side.
    style = with_plain_floor(R2G_STYLE, (128, 128, 128))
    renderer = SceneRenderer(make_scenario(cones=spot), seed=0, style=style, sensor=IDEAL_SENSOR)
    image = renderer.render(
        renderer.eye(camera), ORIGIN, cones=ConeLayout.of(spot, knocked=[True], yaw_rad=[math.pi / 2])
    )
    white = (image.min(axis=2) > 190).sum()
    assert orange_pixels(image) > 50 and white > 10


def test_a_cone_layout_with_mismatched_flags_is_refused() -> None:
    with pytest.raises(ValueError, match="2 positions but 2 yaws and 1 knocked"):
        ConeLayout.of([(0.0, 0.0), (1.0, 0.0)], knocked=[True], yaw_rad=[0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        ConeLayout.of([(math.nan, 0.0)])


def test_the_stereo_camera_reads_the_cone_source_with_each_frame() -> None:
    rig_renderer, scenario = cone_track_small()
    here = ConeLayout.of(scenario.cones_xy)
    gone = ConeLayout.of(np.asarray(scenario.cones_xy) + 100.0)
    layouts = iter([here, gone])
    camera = SimStereoCamera(rig_renderer, "front", lambda: (scenario.start, 0.0), cone_source=lambda: next(layouts))
    first, second = camera.grab(), camera.grab()
    np.testing.assert_array_equal(first.image, rig_renderer.render_pair("front", scenario.start, sequence=0))
    np.testing.assert_array_equal(
        second.image, rig_renderer.render_pair("front", scenario.start, sequence=1, cones=gone)
    )
    assert not np.array_equal(second.image, rig_renderer.render_pair("front", scenario.start, sequence=1))
