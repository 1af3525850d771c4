"""The centre line from the cones: straight and curved rows, missing cones, a missing row, replanning, the goal;
the exploring speed until the path reaches the goal; a scenario with ``route = "cones"``."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path as FsPath

import numpy as np
import pytest

from avapp.errors import ScenarioError
from avapp.messages import AppEvent, ControlCommand, VehicleState
from avapp.pipeline.cone_map import CONE_MAP, ConeMapMessage, MapCone
from avapp.pipeline.cone_path import ConePathConfig, ConePathController, ConePlanner, centre_line_route, march
from avapp.pipeline.follower import PathFollower
from avapp.pipeline.lateral import make_lateral_controller
from avapp.pipeline.longitudinal import SpeedPid
from avapp.pipeline.nodes import ControllerNode
from avapp.pipeline.path import Path
from avapp.profiles import R2G_CONTROL
from avapp.runtime import Inputs, check_wiring
from avapp.sim.scenario import load_scenario
from avapp.topics import ALL_TOPICS, CONTROL_COMMAND, EVENTS, VEHICLE_STATE, Bus

CFG = ConePathConfig()


def _rows(xs: np.ndarray, half_m: float = 0.3) -> np.ndarray:
    return np.array([(x, side) for x in xs for side in (-half_m, half_m)])


def test_between_two_straight_rows_the_line_is_their_middle() -> None:
    cones = _rows(np.arange(0.4, 6.0, 0.4)) + np.array([0.0, 0.1])  # the track's centre at y = 0.1
    line = march(cones, (0.0, 0.1), 0.0, CFG, max_length_m=20.0)
    assert line.ended == "map"  # where the rows end
    assert np.max(np.abs(line.points[:, 1] - 0.1)) < 1e-9
    assert line.points[-1, 0] == pytest.approx(5.6 + CFG.single_cone_m, abs=CFG.step_m)
    assert line.half_width_m == pytest.approx(0.3, abs=1e-3)


def test_a_start_off_the_centre_joins_it_within_a_bend_limited_distance() -> None:
    line = march(_rows(np.arange(0.4, 6.0, 0.4)), (0.0, 0.1), 0.0, CFG, max_length_m=20.0)
    # At most max_curvature step^2 = 2 cm nearer a step: the 10 cm are gone after 5 steps.
    raw_steps = 5 + 2 * CFG.smooth_points
    assert np.max(np.abs(line.points[raw_steps + 1 :, 1])) < 1e-6


def test_missing_cones_are_bridged_by_their_neighbours() -> None:
    full = _rows(np.arange(0.4, 6.0, 0.4))
    gaps = np.array([c for c in full if not (1.5 < c[0] < 2.5 and c[1] > 0) and not (3.9 < c[0] < 4.1)])
    assert len(full) - len(gaps) == 5  # two left cones in a row, then one pair
    line = march(gaps, (0.0, 0.0), 0.0, CFG, max_length_m=20.0)
    assert line.ended == "map" and line.length_m > 5.5
    assert np.max(np.abs(line.points[:, 1])) < 1e-9


def test_a_row_missing_for_a_while_is_stood_off_by_the_half_width_measured() -> None:
    xs = np.arange(0.4, 8.0, 0.4)
    cones = np.array([c for c in _rows(xs, half_m=0.25) if not (2.0 < c[0] < 5.0 and c[1] > 0)])
    line = march(cones, (0.0, 0.0), 0.0, CFG, max_length_m=20.0)
    assert line.length_m > 7.0
    # The left row is gone for 3 m: the line keeps 0.25 m off the right one, not the 0.3 m default.
    assert line.half_width_m == pytest.approx(0.25, abs=1e-3)
    assert np.max(np.abs(line.points[:, 1])) < 1e-3


def test_around_a_circle_the_line_closes_on_its_centre() -> None:
    radius_m = 1.5
    angles = np.arange(0.0, 2 * math.pi - 1e-9, 0.4 / radius_m)
    cones = np.array(
        [
            ((radius_m + side) * math.sin(a), radius_m - (radius_m + side) * math.cos(a))
            for a in angles
            for side in (-0.3, 0.3)
        ]
    )
    line = centre_line_route(cones, (0.0, 0.0), 0.0, CFG, max_length_m=50.0)
    assert line.closed and np.array_equal(line.points[-1], line.points[0])
    assert line.length_m == pytest.approx(2 * math.pi * radius_m, rel=0.01)
    radii = np.hypot(line.points[:, 0], line.points[:, 1] - radius_m)
    assert np.max(np.abs(radii - radius_m)) < 0.01


def test_cone_track_centre_line_is_its_route_within_a_few_cm() -> None:
    s = load_scenario("cone-track")
    line = centre_line_route(s.cones_xy, (s.start.x_m, s.start.y_m), s.start.yaw_rad, CFG, max_length_m=50.0)
    assert line.closed
    route = Path(s.laps_route_xy(2))
    hint = 0
    errors = []
    for x, y in line.points:
        p = route.project(x, y, hint_index=hint)
        hint = p.index
        errors.append(p.cross_track_error_m)
    assert np.sqrt(np.mean(np.square(errors))) < 0.012
    assert np.max(np.abs(errors)) < 0.06  # at the lap's end: a 1.5 m gap between its last and first cones


def _planner(route_length_m: float, goal: tuple[float, float], lap_m: float = 0.0) -> ConePlanner:
    return ConePlanner(
        CFG, start_xy=(0.0, 0.0), start_heading_rad=0.0, goal_xy=goal, route_length_m=route_length_m, lap_length_m=lap_m
    )


def test_replanning_keeps_the_path_behind_the_freeze_point_and_extends_it() -> None:
    cones = _rows(np.arange(0.4, 12.0, 0.4))
    planner = _planner(11.0, (11.0, 0.0))
    assert planner.plan(cones[cones[:, 0] < 3.0], None)  # the map so far: 3 m of it
    first = planner.points.copy()
    assert not planner.complete and first[-1, 0] < 4.0
    index = int(np.searchsorted(first[:, 0], 1.0))  # the car at x = 1 m
    assert planner.plan(cones, index)  # the map has grown
    kept = int(np.searchsorted(first[:, 0], 1.0 + CFG.freeze_ahead_m))
    assert np.array_equal(planner.points[:kept], first[:kept])
    assert planner.complete and planner.points[-1] == pytest.approx((11.0, 0.0), abs=1e-9)
    assert not planner.plan(cones, index)  # the same map: nothing to change


def test_on_a_closed_course_the_goal_counts_on_the_last_lap_only() -> None:
    s = load_scenario("cone-track")
    route = s.laps_route_xy(2)
    lap_m = s.route_length_m + 1.0
    planner = ConePlanner(
        CFG,
        start_xy=(s.start.x_m, s.start.y_m),
        start_heading_rad=s.start.yaw_rad,
        goal_xy=(float(route[-1, 0]), float(route[-1, 1])),
        route_length_m=float(Path(route).length_m),
        lap_length_m=lap_m,
    )
    assert planner.plan(s.cones_xy, None) and planner.complete
    length = Path(planner.points).length_m
    assert length == pytest.approx(Path(route).length_m, abs=0.3)  # two laps, not the goal's first pass


def test_the_car_explores_at_its_exploring_speed_until_the_path_reaches_the_goal() -> None:
    cones = _rows(np.arange(0.4, 12.0, 0.4))
    speed = replace(R2G_CONTROL.speed, top_speed_mps=1.5)
    lateral = make_lateral_controller(
        "pursuit", R2G_CONTROL.sliding, R2G_CONTROL.pursuit, wheelbase_m=0.257, max_steer_rad=0.6
    )
    base = ControllerNode(
        PathFollower(Path(np.array([[0.0, 0.0], [11.0, 0.0]])), lateral, SpeedPid(speed), speed, goal_tolerance_m=0.3),
        "pursuit",
    )
    node = ConePathController(base, _planner(11.0, (11.0, 0.0)), goal_tolerance_m=0.3)
    bus = Bus((*ALL_TOPICS, CONE_MAP))
    check_wiring([node], bus)
    inputs = Inputs(bus, node)

    def tick(now_s: float, known: np.ndarray, x_m: float) -> dict[str, object]:
        map_cones = tuple(MapCone(i, float(x), float(y)) for i, (x, y) in enumerate(known))
        bus.publish(CONE_MAP, ConeMapMessage(now_s, map_cones, "slam"), now_s)
        bus.publish(VEHICLE_STATE, VehicleState(now_s, x_m, 0.0, 0.0, 1.0, 0.0, 0.0), now_s)
        inputs.now_s = now_s
        return {spec.name: message for spec, message in node.step(inputs, now_s).items()}

    first = tick(0.0, cones[cones[:, 0] < 3.0], 0.0)  # the map so far: 3 m of it, the path ends there
    assert base.follower.speed_params.top_speed_mps == CFG.explore_speed_mps
    event = first[EVENTS.name]
    assert isinstance(event, AppEvent) and event.kind == "plan" and "exploring at up to 1 m/s" in event.detail
    assert EVENTS.name not in tick(0.1, cones[cones[:, 0] < 4.0], 0.1)  # still exploring: no news
    done = tick(0.2, cones, 0.2)  # the map reaches the goal: the course's top speed
    assert node.planner.complete and base.follower.speed_params.top_speed_mps == 1.5
    event = done[EVENTS.name]
    assert isinstance(event, AppEvent) and event.stamp_s == 0.2 and "top speed 1.5 m/s" in event.detail
    command = done[CONTROL_COMMAND.name]
    assert isinstance(command, ControlCommand) and command.target_speed_mps > CFG.explore_speed_mps


def _cone_scenario(tmp_path: FsPath, cones: np.ndarray, extra: str = "") -> FsPath:
    text = [
        'description = "cones only"',
        'vehicle = "r2g"',
        "top_speed_mps = 1.5",
        "max_duration_s = 60.0",
        "goal_tolerance_m = 0.3",
        'route = "cones"',
        extra,
        "[start]",
        "x_m = 0.0",
        "y_m = 0.0",
        "yaw_deg = 0.0",
    ]
    for x, y in cones:
        text += ["[[cones]]", f"x_m = {x}", f"y_m = {y}"]
    path = tmp_path / "course.toml"
    path.write_text("\n".join(text) + "\n")
    return path


def test_a_scenario_route_from_its_cones(tmp_path: FsPath) -> None:
    s = load_scenario(_cone_scenario(tmp_path, _rows(np.arange(0.4, 6.0, 0.4))))
    assert s.route_from_cones and not s.closed and len(s.cones_xy) == 28
    assert s.route_xy[0] == pytest.approx((0.0, 0.0)) and np.max(np.abs(s.route_xy[:, 1])) < 1e-9
    assert s.route_length_m == pytest.approx(5.6 + CFG.single_cone_m, abs=0.1)


def test_a_scenario_route_from_cones_refuses_what_it_cannot_use(tmp_path: FsPath) -> None:
    cones = _rows(np.arange(0.4, 6.0, 0.4))
    with pytest.raises(ScenarioError, match="not back at the start"):
        load_scenario(_cone_scenario(tmp_path, cones, "closed = true"))
    text = _cone_scenario(tmp_path, cones).read_text()
    (tmp_path / "spline.toml").write_text(text.replace('route = "cones"', 'route = "spline"'))
    with pytest.raises(ScenarioError, match='expected a \\[route\\] table or "cones"'):
        load_scenario(tmp_path / "spline.toml")
    (tmp_path / "nostart.toml").write_text(text.split("[start]")[0] + "[[cones]]" + text.split("[[cones]]", 1)[1])
    with pytest.raises(ScenarioError, match="give \\[start\\]"):
        load_scenario(tmp_path / "nostart.toml")
    (tmp_path / "rows.toml").write_text(text + "[[cone_rows]]\noffset_m = 0.3\nspacing_m = 0.4\n")
    with pytest.raises(ScenarioError, match="cone rows are laid along a route"):
        load_scenario(tmp_path / "rows.toml")
    (tmp_path / "far.toml").write_text(text.replace("x_m = 0.0\ny_m = 0.0", "x_m = 20.0\ny_m = 20.0", 1))
    with pytest.raises(ScenarioError, match="no row of cones beside the start pose"):
        load_scenario(tmp_path / "far.toml")
