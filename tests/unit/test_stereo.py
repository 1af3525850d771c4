"""Stereo obstacles: the pair files, rectification of OpenCV's samples, the matcher's parameters,
the floor fit, clustering, tracks, and depth and footprints measured on rendered pairs."""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest

from avapp.calibration import Board, find_board, main
from avapp.camera import CameraModel, load_rig
from avapp.errors import ConfigError
from avapp.messages import CompressedImage, VehicleState
from avapp.pipeline.stereo import (
    Cluster,
    FloorPlane,
    ObstacleMemory,
    ObstacleTracker,
    StereoConfig,
    StereoObstacles,
    decode_factor,
    decode_pair,
    drop_cones,
    fit_floor,
    sgbm_parameters,
)
from avapp.pipeline.stereo_rectify import (
    Rectifier,
    load_pair_calibration,
    pair_calibration_from_eyes,
    pair_file_path,
    read_pair_file,
    write_pair_file,
)
from avapp.sim.cameras import RigRenderer
from avapp.sim.render import SceneRenderer
from avapp.sim.scenario import Box, Pose2D, Scenario

DATA = Path(__file__).resolve().parents[1] / "data" / "calib"
LEFT = sorted(str(p) for p in DATA.glob("left[0-9]*.jpg"))
RIGHT = sorted(str(p) for p in DATA.glob("right[0-9]*.jpg"))
BOARD = Board(9, 6, 0.025)


# --- files and rectification ---------------------------------------------------------------------


def test_the_shipped_rig_names_a_stereo_file_per_pair_that_matches_its_eyes() -> None:
    rig = load_rig("r2g")
    for pair in rig.pairs:
        assert pair_file_path("r2g", pair.name).name == f"{pair.name}_stereo.yaml"
        calibration = load_pair_calibration("r2g", pair)
        assert calibration.baseline_m == pytest.approx(pair.baseline_m, abs=1e-4)
        assert np.allclose(calibration.M1, pair.left.camera_matrix)
        assert np.allclose(calibration.D2, pair.right.dist_coeffs)


def test_a_pair_file_round_trips_and_a_broken_one_is_one_line(tmp_path: Path) -> None:
    pair = load_rig("r2g").pair("front")
    written = pair_calibration_from_eyes(pair)
    write_pair_file(written, tmp_path / "p.yaml")
    read = read_pair_file(tmp_path / "p.yaml")
    for name in ("M1", "D1", "M2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q"):
        assert np.allclose(getattr(read, name), getattr(written, name)), name
    text = (tmp_path / "p.yaml").read_text().replace("P2:", "P9:")
    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(ConfigError, match=r"bad.yaml: key 'P2': missing"):
        read_pair_file(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="no such file"):
        read_pair_file(tmp_path / "none.yaml")


@pytest.mark.skipif(len(LEFT) != 13 or len(RIGHT) != 13, reason="OpenCV's stereo samples are not in tests/data/calib")
def test_opencvs_samples_rectified_put_matched_corners_on_the_same_rows(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pair.yaml"
    assert main(["--pattern", "9x6", "--square", "0.025", "--out", str(out), "--stereo", *LEFT, "--right", *RIGHT]) == 0
    capsys.readouterr()
    calibration = read_pair_file(out)
    eye = CameraModel("left", 640, 480, calibration.M1, calibration.D1, np.eye(4))
    # The images themselves through the maps (at the samples' size and about their field).
    rect = Rectifier.build(calibration, eye, (640, 480), (640, 480), 75.0, "sample")
    gaps: list[float] = []
    for left_path, right_path in zip(LEFT, RIGHT, strict=True):
        left, right = (np.asarray(cv2.imread(p, cv2.IMREAD_GRAYSCALE), dtype=np.uint8) for p in (left_path, right_path))
        lr, rr = rect.rectify(left, right)
        a, b = find_board(lr, BOARD), find_board(rr, BOARD)
        if a is None or b is None:
            continue
        if float((a[-1] - a[0]) @ (b[-1] - b[0])) < 0.0:
            b = b[::-1]
        gaps.extend(np.abs(a[:, 1] - b[:, 1]).tolist())
    mean_dy = float(np.mean(gaps))
    print(f"OpenCV stereo samples: mean |y_left - y_right| {mean_dy:.3f} px over {len(gaps) // 54} pairs")
    assert len(gaps) >= 10 * 54
    assert mean_dy < 0.5


# --- the matcher's parameters, the floor, clusters, tracks ---------------------------------------


def test_sgbm_parameters_follow_from_focal_length_baseline_and_depth_range() -> None:
    config = StereoConfig()
    p = sgbm_parameters(160.0, 0.06, config)
    assert p.num_disparities == 64  # 16 ceil(160 x 0.06 / 0.15 / 16)
    assert p.num_disparities % 16 == 0 and p.num_disparities * 0.15 >= 160.0 * 0.06
    assert (p.block_size, p.p1, p.p2) == (5, 8 * 25, 32 * 25)
    assert p.min_disparity_px == pytest.approx(160.0 * 0.06 / 2.5)
    assert sgbm_parameters(160.0, 0.06, StereoConfig(min_depth_m=0.3)).num_disparities == 32


def test_the_floor_is_fitted_with_the_cars_pitch_and_roll_despite_obstacles() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1.0, 1.0, size=(5000, 2))
    pitch, roll = math.radians(2.0), math.radians(-1.0)
    z = xy[:, 0] * math.tan(pitch) + xy[:, 1] * math.tan(roll) + 0.01 + rng.normal(0.0, 0.002, 5000)
    box = np.column_stack([rng.uniform(0.5, 0.6, 800), rng.uniform(-0.1, 0.1, 800), rng.uniform(0.0, 0.05, 800)])
    points = np.vstack([np.column_stack([xy, z]), box]).astype(np.float32)
    plane = fit_floor(points, np.random.default_rng(0), StereoConfig())
    assert plane is not None
    expected = np.array([-math.tan(pitch), -math.tan(roll), 1.0])
    expected /= np.linalg.norm(expected)
    assert float(plane.normal @ expected) > math.cos(math.radians(0.3))
    assert float(plane.height_m(np.array([[0.0, 0.0, 0.01]], np.float32))[0]) == pytest.approx(0.0, abs=0.002)
    # Only a wall's foot in the near field: no floor plane (it would be tilted 90 degrees).
    wall = np.column_stack([np.full(800, 0.5), rng.uniform(-0.5, 0.5, 800), rng.uniform(0.0, 0.05, 800)])
    assert fit_floor(wall.astype(np.float32), np.random.default_rng(0), StereoConfig()) is None


def test_cones_already_detected_are_dropped_and_boxes_kept() -> None:
    config = StereoConfig()
    cone = Cluster(1.02, 0.3, 0.08, 0.07, 50)
    box = Cluster(1.2, 0.0, 0.15, 0.15, 400)
    assert drop_cones([cone, box], np.array([[1.0, 0.3]]), config) == [box]
    assert drop_cones([cone, box], np.zeros((0, 2)), config) == [cone, box]


def test_tracks_keep_their_ids_as_the_car_drives_past() -> None:
    tracker = ObstacleTracker(0.2, 0.5, confirm=2)
    motion = VehicleState(0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)
    assert tracker.update([Cluster(1.0, 0.0, 0.1, 0.1, 50)], 0.0, motion) == []  # not confirmed yet
    ids = []
    for k in range(1, 6):
        # A still box 1 m ahead, the car at 1 m/s: 0.1 m nearer each cycle (beyond a fixed gate's reach).
        seen = tracker.update(
            [Cluster(1.0 - 0.1 * k, 0.0, 0.1, 0.1, 50), Cluster(0.5, 0.8, 0.1, 0.1, 50)], 0.1 * k, motion
        )
        ids.append(seen[0].track_id)
    assert len(set(ids)) == 1
    assert tracker.update([], 2.0, motion) == [] and tracker.tracks == []


def test_tracks_follow_the_pose_estimate_between_cycles() -> None:
    tracker = ObstacleTracker(0.2, 0.5, confirm=1)
    # The car at (1, 2) heading north; a box 1 m ahead is at (1, 3) in the map.
    tracker.update([Cluster(1.0, 0.0, 0.1, 0.1, 50)], 0.0, VehicleState(0.0, 1.0, 2.0, math.pi / 2, 0.0, 0.0, 0.0))
    # 0.1 s later the estimate, stamped 0.05 s after the frames, has the car at (1, 2.35) heading west at 0.5 m/s.
    later = VehicleState(0.15, 1.0, 2.35, math.pi, 0.5, 0.0, 0.0)
    tracker.update([], 0.1, later)
    (track,) = tracker.tracks
    # At the capture stamp it was 2.5 cm further east: the box is 2.5 cm ahead and 0.65 m to its right.
    assert track.x_m == pytest.approx(0.025, abs=1e-9) and track.y_m == pytest.approx(-0.65, abs=1e-9)


def _members(xy: list[tuple[float, float]], height_m: float = 0.2) -> np.ndarray:
    return np.array([(x, y, height_m) for x, y in xy], dtype=np.float32).reshape(-1, 3)


def test_the_memory_keeps_a_confirmed_box_the_car_no_longer_sees() -> None:
    config = StereoConfig()
    memory = ObstacleMemory(config)
    face = [(0.9, y) for y in np.linspace(-0.1, 0.1, 9)]
    assert memory.update(_members(face), 0.0, (0.0, 0.0, 0.0), []) == []  # seen once: not yet
    listed = memory.update(_members(face), 0.1, (0.0, 0.0, 0.0), [])
    assert len(listed) >= 4 and all(o.track_id == -1 for o in listed)
    assert all(abs(o.x_m - 0.9) <= 0.05 and abs(o.y_m) <= 0.15 for o in listed)
    assert all(o.height_m == pytest.approx(0.2) and o.radius_m == pytest.approx(0.05 / math.sqrt(2)) for o in listed)
    # The car drives 0.6 m on and stops: the box is nearer than the matcher sees, and nothing is reported.
    for k in range(1, 30):
        kept = memory.update(_members([]), 0.1 + 0.1 * k, (0.6, 0.0, 0.0), [])
    assert len(kept) == len(listed)
    assert all(abs(o.x_m - 0.3) <= 0.05 for o in kept)  # the same cells, 0.6 m nearer
    # A one-frame mismatch is dropped, never published.
    memory.update(_members([(0.5, 0.5)]), 3.1, (0.6, 0.0, 0.0), [])
    assert len(memory.update(_members([]), 3.2, (0.6, 0.0, 0.0), [])) == len(listed)
    assert not any(
        math.hypot(o.x_m - 0.5, o.y_m - 0.5) < 0.1 for o in memory.update(_members([]), 4.0, (0.6, 0.0, 0.0), [])
    )
    # Out of sight for memory_s, it is forgotten.
    assert memory.update(_members([]), 0.1 + config.memory_s + 0.05, (0.6, 0.0, 0.0), []) == []


def test_the_memory_begins_no_cell_next_to_an_eye_but_keeps_the_ones_the_car_came_to() -> None:
    config = StereoConfig()
    memory = ObstacleMemory(config, np.array([[FRONT_X_M, 0.0]]))
    near = _members([(FRONT_X_M + 0.1, 0.0)])  # nearer than clear_near_m: a mismatch, if it first shows up there
    for k in range(3):
        assert memory.update(near, 0.1 * k, (0.0, 0.0, 0.0), []) == []
    far = _members([(FRONT_X_M + 0.6, 0.0)])
    for k in range(2):
        memory.update(far, 1.0 + 0.1 * k, (0.0, 0.0, 0.0), [])
    # The car drives 0.5 m on: the cell is 0.1 m from the eye now, seen there still, and kept.
    (kept,) = memory.update(_members([(FRONT_X_M + 0.1, 0.0)]), 1.5, (0.5, 0.0, 0.0), [])
    assert kept.x_m == pytest.approx(FRONT_X_M + 0.1, abs=0.05)


def test_the_memory_forgets_a_cell_the_front_pair_sees_through_but_not_one_too_near_to_see() -> None:
    config = StereoConfig()
    work = StereoObstacles.for_rig(load_rig("r2g"), "r2g", (640, 360), config, pairs=["front"])
    front = work.processors["front"]
    rect = front.rect
    memory = ObstacleMemory(config)
    far_cell = [(FRONT_X_M + 0.8, 0.0)]
    near_cell = [(FRONT_X_M + 0.1, 0.0)]
    for k in range(2):
        memory.update(_members(far_cell + near_cell), 0.1 * k, (0.0, 0.0, 0.0), [])
    # The front pair measures the floor 2 m ahead everywhere: the space at 0.8 m is free.
    front.disparity = np.full((rect.height_px, rect.width_px), rect.focal_px * rect.baseline_m / 2.0, np.float32)
    left = [memory.update(_members([]), 0.2 + 0.1 * k, (0.0, 0.0, 0.0), [front]) for k in range(config.clear_misses)]
    assert len(left[0]) == 2  # one miss is not enough
    (kept,) = left[-1]
    assert kept.x_m == pytest.approx(FRONT_X_M + 0.1, abs=0.05) and memory.cleared == 1
    # Measured nearer than the cell (something in front of it hides it): not seen free.
    memory = ObstacleMemory(config)
    for k in range(2):
        memory.update(_members(far_cell), 0.1 * k, (0.0, 0.0, 0.0), [])
    front.disparity[:] = rect.focal_px * rect.baseline_m / 0.5
    for k in range(5):
        assert len(memory.update(_members([]), 0.2 + 0.1 * k, (0.0, 0.0, 0.0), [front])) == 1
    # No depth there (untextured, unmatched): not seen free either.
    front.disparity[:] = np.nan
    assert len(memory.update(_members([]), 0.8, (0.0, 0.0, 0.0), [front])) == 1


def test_the_decoder_reduces_large_eyes_only() -> None:
    assert decode_factor(640, 320) == 1
    assert decode_factor(1280, 320) == 2
    frame = np.zeros((8, 32, 3), np.uint8)
    frame[:, 16:] = 200
    _, data = cv2.imencode(".jpg", frame)
    left, right = decode_pair(CompressedImage(0.0, "camera_front", "jpeg", bytes(data), 0))
    assert left.shape == right.shape == (8, 16) and left.mean() < 20 < 180 < right.mean()
    with pytest.raises(ValueError, match="does not decode"):
        decode_pair(CompressedImage(0.0, "camera_front", "jpeg", b"not a jpeg", 7))


# --- rendered pairs: depth and footprints --------------------------------------------------------

FRONT_X_M = 0.2  # the front pair's x in base_link (avapp/rigs/r2g/README.md)


def _scenario(boxes: tuple[Box, ...]) -> Scenario:
    return Scenario(
        name="stereo-test",
        description="boxes ahead",
        vehicle="r2g",
        top_speed_mps=1.0,
        start=Pose2D(0.0, 0.0, 0.0),
        route_xy=np.array([[0.0, 0.0], [3.0, 0.0]]),
        cones_xy=np.zeros((0, 2)),
        obstacles=boxes,
        walls=(),
        max_duration_s=10.0,
        goal_tolerance_m=0.1,
        route_spacing_m=0.05,
    )


# A 0.15 m cube whose front face is 1 m ahead of the front cameras.
CUBE = Box(center_x_m=FRONT_X_M + 1.0 + 0.075, center_y_m=0.02, length_m=0.15, width_m=0.15, yaw_rad=0.0)


@cache
def _front_frames(seed: int) -> tuple[StereoObstacles, dict[str, tuple[np.ndarray, np.ndarray]]]:
    rig = load_rig("r2g")
    renderer = RigRenderer(SceneRenderer(_scenario((CUBE,)), seed=seed), rig, render_size=(640, 360))
    # Through JPEG at the cameras' quality, as the node reads them.
    image = renderer.render_pair("front", Pose2D(0.0, 0.0, 0.0), sequence=seed)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    frames = {"front": decode_pair(CompressedImage(0.0, "camera_front", "jpeg", bytes(data), 0))}
    work = StereoObstacles.for_rig(rig, "r2g", (640, 360), StereoConfig(), pairs=["front"])
    return work, frames


@pytest.mark.parametrize("seed", [0, 1])
def test_a_textured_box_at_1_m_is_ranged_within_5_percent(seed: int) -> None:
    work, frames = _front_frames(seed)
    from avapp.pipeline.stereo import StageTimes

    points = work.points(frames, StageTimes())
    face_x = CUBE.center_x_m - CUBE.length_m / 2.0
    on_face = (
        (np.abs(points[:, 1] - CUBE.center_y_m) < 0.05)
        & (points[:, 2] > 0.03)
        & (points[:, 2] < 0.12)
        & (np.abs(points[:, 0] - face_x) < 0.3)
    )
    assert np.count_nonzero(on_face) > 200
    ranged = float(np.median(points[on_face, 0])) - FRONT_X_M
    error = abs(ranged - (face_x - FRONT_X_M)) / (face_x - FRONT_X_M)
    print(f"seed {seed}: box face at {face_x - FRONT_X_M:.3f} m ranged {ranged:.3f} m, error {100 * error:.2f} %")
    assert error <= 0.05


@pytest.mark.parametrize("seed", [0, 1])
def test_a_boxs_footprint_at_1_m_is_within_5_cm(seed: int) -> None:
    work, frames = _front_frames(seed)
    work.tracker.confirm = work.memory.confirm = 1
    listed = work.process(frames, 0.0)
    assert work.floor is not None and work.floor.tilt_deg < 0.5
    obstacles = [o for o in listed if o.track_id >= 0]  # the tracked ones; the memory's cells are untracked
    near = [o for o in obstacles if math.hypot(o.x_m - CUBE.center_x_m, o.y_m - CUBE.center_y_m) < 0.3]
    assert len(near) == 1
    cube = near[0]
    true_radius = math.hypot(CUBE.length_m, CUBE.width_m) / 2.0
    centre_error = math.hypot(cube.x_m - CUBE.center_x_m, cube.y_m - CUBE.center_y_m)
    print(
        f"seed {seed}: cube centre off by {100 * centre_error:.1f} cm, radius {cube.radius_m:.3f} m "
        f"(true {true_radius:.3f}), height {cube.height_m:.3f} m"
    )
    assert centre_error <= 0.05
    assert abs(cube.radius_m - true_radius) <= 0.05
    assert abs(cube.height_m - 0.15) <= 0.03
    # Nothing else rises from an empty floor: the memory's cells are the cube's face (within a cell of it).
    assert len(obstacles) == 1
    cells = [o for o in listed if o.track_id < 0]
    assert len(cells) >= 3
    for o in cells:
        assert abs(o.x_m - CUBE.center_x_m) <= CUBE.length_m / 2 + 0.05 + 1e-9
        assert abs(o.y_m - CUBE.center_y_m) <= CUBE.width_m / 2 + 0.05 + 1e-9
    assert isinstance(work.floor, FloorPlane)


# --- the node ------------------------------------------------------------------------------------


def test_the_node_turns_a_bad_frame_into_one_fault_and_recovers_on_good_frames() -> None:
    import asyncio

    from avapp.drivers.nodes import camera_topic
    from avapp.messages import AppEvent, ObstacleList
    from avapp.pipeline.stereo import StereoNode
    from avapp.runtime import Inputs, check_wiring
    from avapp.topics import ALL_TOPICS, EVENTS, OBSTACLES, Bus

    work, frames = _front_frames(0)
    left, right = frames["front"]
    _, data = cv2.imencode(".jpg", np.concatenate([left, right], axis=1), [cv2.IMWRITE_JPEG_QUALITY, 95])
    topic = camera_topic("front", 10.0)
    node = StereoNode(lambda size: work, {"front": topic}, rate_hz=10.0, match_width_px=320)
    bus = Bus((*ALL_TOPICS, topic, OBSTACLES))
    check_wiring([node], bus)
    inputs = Inputs(bus, node)
    work.tracker.confirm = 1

    def step(image: CompressedImage | None, now_s: float) -> dict[str, object]:
        if image is not None:
            bus.publish(topic, image, now_s)
        inputs.now_s = now_s
        out = asyncio.run(node.step(inputs, now_s))
        return {spec.name: message for spec, message in out.items()}

    assert step(None, 0.0) == {}  # no frame yet: nothing to do
    broken = step(CompressedImage(0.1, "camera_front", "jpeg", b"\xff\xd8 cut off", 1), 0.1)
    event = broken[EVENTS.name]
    assert isinstance(event, AppEvent) and event.kind == "device_fault" and "does not decode" in event.detail
    assert OBSTACLES.name not in broken
    assert step(None, 0.2) == {}  # the same frame is not worked twice
    good = step(CompressedImage(0.25, "camera_front", "jpeg", bytes(data), 2), 0.3)
    listed = good[OBSTACLES.name]
    assert isinstance(listed, ObstacleList) and listed.stamp_s == 0.25 and listed.frame_id == "base_link"
    assert any(math.hypot(o.x_m - CUBE.center_x_m, o.y_m - CUBE.center_y_m) < 0.08 for o in listed.obstacles)
    recovered = good[EVENTS.name]
    assert isinstance(recovered, AppEvent) and recovered.kind == "device_recovered"
    node.close()


def test_the_node_holds_its_obstacles_until_min_latency_after_the_capture() -> None:
    import asyncio

    from avapp.drivers.nodes import camera_topic
    from avapp.messages import ObstacleList
    from avapp.pipeline.stereo import StereoNode
    from avapp.runtime import Inputs
    from avapp.topics import ALL_TOPICS, OBSTACLES, Bus

    work, frames = _front_frames(0)
    left, right = frames["front"]
    _, data = cv2.imencode(".jpg", np.concatenate([left, right], axis=1), [cv2.IMWRITE_JPEG_QUALITY, 95])
    topic = camera_topic("front", 10.0)
    node = StereoNode(lambda size: work, {"front": topic}, rate_hz=10.0, match_width_px=320, min_latency_s=0.15)
    bus = Bus((*ALL_TOPICS, topic, OBSTACLES))
    inputs = Inputs(bus, node)

    def step(image: CompressedImage | None, now_s: float) -> object:
        if image is not None:
            bus.publish(topic, image, now_s)
        inputs.now_s = now_s
        return asyncio.run(node.step(inputs, now_s)).get(OBSTACLES)

    assert step(CompressedImage(0.26, "camera_front", "jpeg", bytes(data), 1), 0.3) is None  # worked, not yet due
    assert step(CompressedImage(0.30, "camera_front", "jpeg", bytes(data), 2), 0.4) is None  # 0.26 + 0.15 > 0.4
    # Both are due at 0.5: the latest goes out (the topic keeps the latest), the older is dropped.
    due = step(CompressedImage(0.46, "camera_front", "jpeg", bytes(data), 3), 0.5)
    assert isinstance(due, ObstacleList) and due.stamp_s == 0.30
    assert step(None, 0.6) is None  # 0.46 + 0.15 > 0.6
    last = step(None, 0.7)
    assert isinstance(last, ObstacleList) and last.stamp_s == 0.46
    node.close()
