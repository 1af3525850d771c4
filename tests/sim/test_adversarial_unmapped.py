"""The adversarial rooms with their boxes off the map: the watchdog knows them from stereo alone.

``adversarial-unmapped`` is ``adversarial``'s room per seed with only the outer walls on the
course's map (the simulator takes it from the family: ``Family.map_outlines``), and
``STEREO_ONLY`` turns the cameras and the stereo node on. Checked here: nothing of the boxes
reaches the watchdog but the stereo node's ``obstacles``, and a short run stops before a box,
with the stereo obstacles on it, and hits nothing.
"""

from __future__ import annotations

import asyncio
import bisect
import math
from pathlib import Path

import numpy as np
import pytest

from avapp import log
from avapp.config import load_config
from avapp.platform import RunOptions
from avapp.runlog import read_messages
from avapp.safety.watchdog import CollisionWatchdog, outline_samples
from avapp.sim.families import FAMILIES, judge_run, stops_at
from avapp.sim.scenario import Box, list_scenarios, load_scenario
from avapp.sim.topics import SIM_SCENE, SIM_TRUTH
from avapp.topics import CONES, OBSTACLES
from benchmarks.adversarial import STEREO_ONLY, make_app


def _box_distance_m(points_xy: np.ndarray, box: Box) -> float:
    """The least distance from the points to the box's outline (0 inside it)."""
    outline = outline_samples(box.corners_xy(), 0.01)
    d = np.hypot(points_xy[:, None, 0] - outline[None, :, 0], points_xy[:, None, 1] - outline[None, :, 1])
    return float(d.min()) if d.size else math.inf


@pytest.mark.parametrize("seed", [0, 3])
def test_no_truth_of_the_boxes_reaches_the_watchdog(tmp_path: Path, seed: int) -> None:
    scenario = load_scenario("adversarial-unmapped", seed=seed)
    assert scenario.obstacles  # the room has boxes
    assert "adversarial-unmapped" in [name for name, _ in list_scenarios()]
    config = load_config(None, list(STEREO_ONLY))
    assert config.watchdog.map_file == "none"  # no map file over the course's
    app = make_app(config, RunOptions(scenario="adversarial-unmapped", fast=True, seed=seed, out_dir=tmp_path))
    # The course's map: the four outer walls, nothing in the room.
    assert len(app.mission.obstacle_outlines) == 4
    np.testing.assert_array_equal(app.mission.cone_map_xy, scenario.cones_xy)  # cones mapped, as in adversarial
    watchdog = next(n for n in app.nodes if isinstance(n, CollisionWatchdog))
    # What the watchdog was built with (its map points) keeps clear of every box: the nearest is an
    # outer wall, at least the room's margin less a box's half diagonal away.
    map_xy = watchdog._map_xy
    cones = {tuple(c) for c in scenario.cones_xy}
    wall_points = np.array([p for p in map_xy if tuple(p) not in cones])
    for box in scenario.obstacles:
        assert _box_distance_m(wall_points, box) >= 0.3
    # The same room mapped (``adversarial``) does put the boxes on the watchdog's map: the check sees them.
    mapped = make_app(config, RunOptions(scenario="adversarial", fast=True, seed=seed, out_dir=tmp_path / "mapped"))
    mapped_watchdog = next(n for n in mapped.nodes if isinstance(n, CollisionWatchdog))
    assert all(_box_distance_m(mapped_watchdog._map_xy, box) <= 0.03 for box in scenario.obstacles)
    # Its topics: the stereo node's obstacles, perception's cones; never the sim's truth or scene.
    topics = {spec.name for spec in (*watchdog.inputs, *watchdog.feedback)}
    assert OBSTACLES.name in topics and CONES.name in topics
    assert not topics & {SIM_TRUTH.name, SIM_SCENE.name}
    producers = {spec.name: sorted(n.name for n in app.nodes if spec in n.outputs) for spec in (OBSTACLES, CONES)}
    assert producers[OBSTACLES.name] == ["stereo"]
    stereo = app.node("stereo")
    assert not {spec.name for spec in (*stereo.inputs, *stereo.feedback)} & {SIM_TRUTH.name, SIM_SCENE.name}
    # Perception's cones are the scenario's cones, nothing else.
    (cone_node,) = [n for n in app.nodes if CONES in n.outputs]
    np.testing.assert_array_equal(np.asarray(cone_node.source.cones_xy), scenario.cones_xy)  # type: ignore[attr-defined]
    walls = FAMILIES["adversarial-unmapped"].map_outlines(scenario)
    assert all(np.array_equal(a, b) for a, b in zip(walls, app.mission.obstacle_outlines, strict=True))


def test_a_run_stops_before_a_box_known_from_stereo_alone_and_hits_nothing(tmp_path: Path) -> None:
    # Seed 1's car meets its second box 3.2 s in (a stop at it), after a stop at a cone wall.
    log.configure("warning")
    seed = 1
    config = load_config(None, list(STEREO_ONLY))
    options = RunOptions(scenario="adversarial-unmapped", fast=True, seed=seed, duration_s=4.5, out_dir=tmp_path)
    assert asyncio.run(make_app(config, options).run()) == 0
    judged = judge_run(tmp_path)
    scenario = load_scenario("adversarial-unmapped", seed=seed)
    at = stops_at(tmp_path, scenario, judged.stops_s)
    print(judged, at)
    assert judged.collisions == 0
    at_boxes = [s for s in at if s.kind == "box"]
    assert at_boxes
    # At each stop before a box, the stereo node's latest obstacles lie on that box (placed in map
    # through the car's true pose at their capture stamp): what stopped the car is what stereo saw.
    truth = [(m.message.stamp_s, m.message) for m in read_messages(tmp_path / "log.mcap", {"sim_truth"})]
    stamps = [t for t, _ in truth]
    lists = [(m.log_time_s, m.message) for m in read_messages(tmp_path / "log.mcap", {"obstacles"})]
    for stop in at_boxes:
        _, latest = max((item for item in lists if item[0] <= stop.stamp_s), key=lambda item: item[0])
        car = truth[max(0, bisect.bisect_left(stamps, latest.stamp_s) - 1)][1]
        c, s = math.cos(car.yaw_rad), math.sin(car.yaw_rad)
        xy = np.array([[car.x_m + c * o.x_m - s * o.y_m, car.y_m + s * o.x_m + c * o.y_m] for o in latest.obstacles])
        box = scenario.obstacles[stop.index]
        on_box = [o for o, p in zip(latest.obstacles, xy, strict=True) if _box_distance_m(p[None], box) <= o.radius_m]
        assert len(on_box) >= 3
        assert 0.0 < stop.clearance_m <= 0.3
