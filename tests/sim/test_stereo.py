"""Stereo obstacles in a run: the boxes scenario with the cameras and ``[stereo]`` on publishes
obstacles where the boxes truly are (the sim's truth is only used to check, never given to it)."""

from __future__ import annotations

import asyncio
import bisect
import math
from pathlib import Path

import numpy as np

from avapp.messages import Obstacle, ObstacleList
from avapp.runlog import read_messages
from avapp.sim.scenario import load_scenario
from tests.sim.conftest import sim_app

ON = ("sim.cameras.enabled=true", "stereo.enabled=true", "sim.cameras.render_workers=0")


SCENARIO = load_scenario("boxes")


def _on_something(o: Obstacle, x: float, y: float, yaw: float, within_m: float = 0.1) -> bool:
    """Whether a base_link obstacle (the car at x, y, yaw in map) is within ``within_m`` of a box, wall or cone."""
    from avapp.safety.obstacle_map import wall_outline
    from avapp.safety.watchdog import outline_samples

    mx = x + math.cos(yaw) * o.x_m - math.sin(yaw) * o.y_m
    my = y + math.sin(yaw) * o.x_m + math.cos(yaw) * o.y_m
    outlines = [b.corners_xy() for b in SCENARIO.obstacles]
    outlines += [wall_outline(w.x1_m, w.y1_m, w.x2_m, w.y2_m, w.thickness_m) for w in SCENARIO.walls]
    points = np.vstack([*(outline_samples(p, 0.01) for p in outlines), SCENARIO.cones_xy])
    return bool(np.hypot(points[:, 0] - mx, points[:, 1] - my).min() <= within_m + o.radius_m)


def test_the_boxes_on_the_path_appear_on_obstacles_where_they_are(tmp_path: Path) -> None:
    app = sim_app(tmp_path, "boxes", overrides=ON, duration_s=1.5, seed=0)
    assert "stereo" in [n.name for n in app.nodes]
    assert asyncio.run(app.run()) == 0
    truth: list[tuple[float, float, float, float]] = []
    lists: list[ObstacleList] = []
    for logged in read_messages(tmp_path / "log.mcap", {"sim_truth", "obstacles"}):
        if logged.topic == "sim_truth":
            t = logged.message
            truth.append((t.stamp_s, t.x_m, t.y_m, t.yaw_rad))
        else:
            lists.append(logged.message)
    assert len(lists) >= 12  # 10 Hz for 1.5 s, the first cycles confirming tracks
    stamps = [s for s, *_ in truth]
    box = load_scenario("boxes").obstacles[0]  # the cube on the path, 1.2 m ahead of the start
    found = 0
    ids = set()
    for message in lists:
        assert message.frame_id == "base_link" and message.source == "stereo"
        # The car's true pose at the capture stamp puts the box in base_link.
        _, x, y, yaw = truth[max(0, bisect.bisect_left(stamps, message.stamp_s) - 1)]
        dx, dy = box.center_x_m - x, box.center_y_m - y
        bx, by = math.cos(yaw) * dx + math.sin(yaw) * dy, -math.sin(yaw) * dx + math.cos(yaw) * dy
        near = [o for o in message.obstacles if o.track_id >= 0 and math.hypot(o.x_m - bx, o.y_m - by) <= 0.08]
        # The memory's cells (untracked) lie on the boxes, the wall and the cones, never on the open floor.
        cells = [o for o in message.obstacles if o.track_id < 0]
        assert all(_on_something(o, x, y, yaw) for o in cells)
        if near:
            found += 1
            ids.add(near[0].track_id)
            assert abs(near[0].height_m - 0.15) <= 0.04
    assert found >= len(lists) - 1
    assert len(ids) == 1  # one track all along


def test_stereo_obstacles_are_the_same_in_two_runs_of_one_seed(tmp_path: Path) -> None:
    lists = []
    for name in ("a", "b"):
        app = sim_app(tmp_path / name, "boxes", overrides=ON, duration_s=0.5, seed=3)
        assert asyncio.run(app.run()) == 0
        lists.append([item.message for item in read_messages(tmp_path / name / "log.mcap", {"obstacles"})])
    assert len(lists[0]) >= 4
    assert lists[0] == lists[1]
