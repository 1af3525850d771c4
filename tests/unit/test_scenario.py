"""Scenario loader: file format, errors naming file and key, and the shipped scenarios' geometry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from avapp.errors import ScenarioError
from avapp.sim.scenario import (
    Scenario,
    list_scenarios,
    load_scenario,
    resample_polyline,
)

FloatArray = npt.NDArray[np.float64]

HEADER = """
description = "test"
vehicle = "r2g"
top_speed_mps = 1.0
max_duration_s = 10.0
goal_tolerance_m = 0.2
"""

STRAIGHT_ROUTE = """
[route]
waypoints = [[0.0, 0.0], [2.0, 0.0]]
"""


def write(tmp_path: Path, body: str, name: str = "case") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(body)
    return path


def load_text(tmp_path: Path, body: str) -> Scenario:
    return load_scenario(write(tmp_path, body))


def point_to_polyline_m(points: FloatArray, line: FloatArray) -> FloatArray:
    """Distance from each point (N, 2) to the polyline (M, 2)."""
    a = line[:-1][None, :, :]
    ab = (line[1:] - line[:-1])[None, :, :]
    ap = points[:, None, :] - a
    t = np.clip(np.sum(ap * ab, axis=2) / np.sum(ab * ab, axis=2), 0.0, 1.0)
    closest = a + t[:, :, None] * ab
    out: FloatArray = np.min(np.hypot(*(points[:, None, :] - closest).transpose(2, 0, 1)), axis=1)
    return out


def self_intersections(line: FloatArray) -> list[tuple[int, int]]:
    """Pairs of non-adjacent polyline segments that properly cross or touch."""
    p, r = line[:-1], line[1:] - line[:-1]
    n = len(p)
    i, j = np.triu_indices(n, k=2)
    cross_rs = r[i, 0] * r[j, 1] - r[i, 1] * r[j, 0]
    qp = p[j] - p[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[:, 0] * r[j, 1] - qp[:, 1] * r[j, 0]) / cross_rs
        u = (qp[:, 0] * r[i, 1] - qp[:, 1] * r[i, 0]) / cross_rs
    hit = (np.abs(cross_rs) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    return [(int(a), int(b)) for a, b in zip(i[hit], j[hit], strict=True)]


# --- format -------------------------------------------------------------------


def test_waypoint_route_resampled_and_start_defaults(tmp_path: Path) -> None:
    scenario = load_text(tmp_path, HEADER + "route_spacing_m = 0.5\n[route]\nwaypoints = [[0, 0], [0, 1.2]]\n")
    assert scenario.name == "case"
    np.testing.assert_allclose(scenario.route_xy, [[0.0, 0.0], [0.0, 0.5], [0.0, 1.0], [0.0, 1.2]], atol=1e-12)
    assert (scenario.start.x_m, scenario.start.y_m) == (0.0, 0.0)
    assert scenario.start.yaw_rad == pytest.approx(math.pi / 2, abs=1e-12)
    assert scenario.route_xy.flags.writeable is False


def test_default_spacing_depends_on_vehicle(tmp_path: Path) -> None:
    r2g = load_text(tmp_path, HEADER + STRAIGHT_ROUTE)
    assert r2g.route_spacing_m == 0.05
    model3 = load_text(tmp_path, HEADER.replace('"r2g"', '"model3"') + STRAIGHT_ROUTE)
    assert model3.route_spacing_m == 0.5
    assert len(model3.route_xy) == 5


def test_segments_left_and_right_arcs(tmp_path: Path) -> None:
    body = (
        HEADER
        + """
[route]
x_m = 1.0
y_m = 0.0
yaw_deg = 0.0
[[route.segments]]
kind = "straight"
length_m = 1.0
[[route.segments]]
kind = "arc"
radius_m = 1.0
angle_deg = 90
[[route.segments]]
kind = "arc"
radius_m = 2.0
angle_deg = -90
"""
    )
    scenario = load_text(tmp_path, body)
    # straight to (2, 0), left quarter to (3, 1) heading north, right quarter
    # of radius 2 to (5, 3) heading east.
    np.testing.assert_allclose(scenario.route_xy[-1], [5.0, 3.0], atol=1e-9)
    assert scenario.route_length_m == pytest.approx(1.0 + math.pi / 2 + math.pi, rel=1e-3)
    steps_m = np.hypot(*np.diff(scenario.route_xy, axis=0).T)
    assert np.all(steps_m <= 0.05 + 1e-9)
    assert np.all(steps_m[:-1] >= 0.049)


def test_explicit_start_in_degrees(tmp_path: Path) -> None:
    scenario = load_text(tmp_path, HEADER + STRAIGHT_ROUTE + "[start]\nx_m = -0.5\ny_m = 0.1\nyaw_deg = 90\n")
    assert (scenario.start.x_m, scenario.start.y_m) == (-0.5, 0.1)
    assert scenario.start.yaw_rad == pytest.approx(math.pi / 2, abs=1e-12)


def test_cone_rows_obstacles_walls(tmp_path: Path) -> None:
    body = (
        HEADER
        + STRAIGHT_ROUTE
        + """
[[cone_rows]]
offset_m = 0.3
spacing_m = 0.5
from_m = 0.5
[[cone_rows]]
offset_m = -0.3
spacing_m = 1.0
to_m = 1.0
[[cones]]
x_m = 5.0
y_m = 6.0
[[obstacles]]
center_x_m = 1.0
center_y_m = 2.0
length_m = 0.4
width_m = 0.2
yaw_deg = 90
[[walls]]
x1_m = 0
y1_m = 1
x2_m = 2
y2_m = 1
thickness_m = 0.1
"""
    )
    scenario = load_text(tmp_path, body)
    expected = [[0.5, 0.3], [1.0, 0.3], [1.5, 0.3], [2.0, 0.3], [0.0, -0.3], [1.0, -0.3], [5.0, 6.0]]
    np.testing.assert_allclose(scenario.cones_xy, expected, atol=1e-12)
    box = scenario.obstacles[0]
    assert box.yaw_rad == pytest.approx(math.pi / 2)
    corners = box.corners_xy()
    assert np.ptp(corners[:, 1]) == pytest.approx(0.4) and np.ptp(corners[:, 0]) == pytest.approx(0.2)
    assert scenario.walls[0].thickness_m == 0.1


def test_catmull_rom_passes_through_waypoints(tmp_path: Path) -> None:
    body = (
        HEADER + '[route]\ninterpolation = "catmull-rom"\nwaypoints = [[0, 0], [1, 0.5], [2, 0], [3, -0.5], [4, 0]]\n'
    )
    scenario = load_text(tmp_path, body)
    waypoints = np.array([[0, 0], [1, 0.5], [2, 0], [3, -0.5], [4, 0]], dtype=np.float64)
    assert np.max(point_to_polyline_m(waypoints, scenario.route_xy)) < 0.005


# --- errors -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "key"),
    [
        (HEADER + "colour = 'red'\n" + STRAIGHT_ROUTE, "'colour'"),
        (HEADER + STRAIGHT_ROUTE + "colour = 'red'\n", "'route.colour'"),
        (HEADER.replace("top_speed_mps = 1.0", 'top_speed_mps = "fast"') + STRAIGHT_ROUTE, "'top_speed_mps'"),
        (HEADER.replace("top_speed_mps = 1.0", "top_speed_mps = -1.0") + STRAIGHT_ROUTE, "'top_speed_mps'"),
        (HEADER.replace('"r2g"', '"bus"') + STRAIGHT_ROUTE, "'vehicle'"),
        (HEADER.replace('description = "test"', "") + STRAIGHT_ROUTE, "'description'"),
        (HEADER + "[route]\nwaypoints = [[0, 0]]\n", "'route.waypoints'"),
        (HEADER + "[route]\nwaypoints = [[0, 0], [0, 0]]\n", "'route.waypoints'"),
        (HEADER + "[route]\nwaypoints = [[0, 'a']]\n", "'route.waypoints'"),
        (HEADER + '[route]\nwaypoints = [[0, 0], [1, 0]]\ninterpolation = "cubic"\n', "'route.interpolation'"),
        (HEADER + "[route]\n", "'route.waypoints'"),
        (HEADER, "'route'"),
        (HEADER + '[route]\n[[route.segments]]\nkind = "spiral"\n', "'route.segments[0].kind'"),
        (HEADER + '[route]\n[[route.segments]]\nkind = "arc"\nradius_m = 1.0\n', "'route.segments[0].angle_deg'"),
        (
            HEADER + '[route]\n[[route.segments]]\nkind = "straight"\nlength_m = 1\nradius_m = 2\n',
            "'route.segments[0].radius_m'",
        ),
        (HEADER + STRAIGHT_ROUTE + "[[cone_rows]]\noffset_m = 0.3\n", "'cone_rows[0].spacing_m'"),
        (HEADER + STRAIGHT_ROUTE + "[[cone_rows]]\noffset_m = 0.3\nspacing_m = 0.5\nto_m = 9\n", "'cone_rows[0].to_m'"),
        (HEADER + STRAIGHT_ROUTE + "[[cones]]\nx_m = 1\n", "'cones[0].y_m'"),
        (HEADER + STRAIGHT_ROUTE + "[[walls]]\nx1_m = 0\ny1_m = 0\nx2_m = 1\ny2_m = 0\n", "'walls[0].thickness_m'"),
        (HEADER + STRAIGHT_ROUTE + "[start]\nx_m = 0\ny_m = 0\nyaw_rad = 0\n", "'start.yaw"),
        (HEADER + "cones = 3\n" + STRAIGHT_ROUTE, "'cones'"),
    ],
)
def test_errors_name_file_and_key(tmp_path: Path, body: str, key: str) -> None:
    path = write(tmp_path, body)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message
    assert key in message
    assert "\n" not in message


def test_toml_syntax_error_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"case\.toml"):
        load_scenario(write(tmp_path, "description = \n"))
    with pytest.raises(ScenarioError, match="no such scenario"):
        load_scenario("no-such-scenario")


# --- shipped scenarios ------------------------------------------------------------


SHIPPED = ["boxes", "cone-track", "slalom", "town02"]


def test_list_scenarios() -> None:
    from avapp.sim.families import FAMILIES

    listed = dict(list_scenarios())
    assert sorted(listed) == sorted([*SHIPPED, *FAMILIES])
    assert all(listed.values())


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_loads_without_self_intersection(name: str) -> None:
    scenario = load_scenario(name)
    assert scenario.name == name
    assert len(scenario.route_xy) >= 2
    assert self_intersections(scenario.route_xy) == []
    # The start pose lies on the route start and looks along it.
    start = scenario.start
    assert math.hypot(start.x_m - scenario.route_xy[0, 0], start.y_m - scenario.route_xy[0, 1]) < 1e-9


@pytest.mark.parametrize("name", ["cone-track", "slalom"])
def test_r2g_cones_clear_of_route(name: str) -> None:
    scenario = load_scenario(name)
    assert scenario.vehicle == "r2g"
    fine = resample_polyline(scenario.route_xy, 0.005)
    assert np.min(point_to_polyline_m(scenario.cones_xy, fine)) >= 0.2


def test_cone_track_layout() -> None:
    scenario = load_scenario("cone-track")
    assert 15.0 <= scenario.route_length_m <= 25.0
    assert scenario.top_speed_mps == pytest.approx(1.5)
    distance_m = point_to_polyline_m(scenario.cones_xy, scenario.route_xy)
    assert np.all(np.abs(distance_m - 0.30) < 0.01)  # two rows at +-0.30 m
    start = np.array([scenario.start.x_m, scenario.start.y_m])
    # First cone pair just ahead of the start, nothing touching the car there.
    assert np.min(np.hypot(*(scenario.cones_xy - start).T)) > 0.3


def test_slalom_layout() -> None:
    scenario = load_scenario("slalom")
    cones = scenario.cones_xy
    np.testing.assert_allclose(np.diff(cones[:, 0]), 1.2, atol=1e-9)
    assert np.all(cones[:, 1] == 0.0)
    # The route passes the cones on alternate sides.
    side = [np.sign(np.interp(x, scenario.route_xy[:, 0], scenario.route_xy[:, 1])) for x in cones[:, 0]]
    assert side == [1.0, -1.0] * 4


def turn_angles_deg(route_xy: FloatArray) -> tuple[list[float], int]:
    """Heading change of each turn (deg, + left) and the number of straights."""
    heading = np.unwrap(np.arctan2(*np.diff(route_xy, axis=0).T[::-1]))
    turning = np.abs(np.diff(heading)) > 1e-6
    turns: list[float] = []
    straights = 0
    k = 0
    while k < len(turning):
        run_end = k
        while run_end < len(turning) and turning[run_end] == turning[k]:
            run_end += 1
        if turning[k]:
            turns.append(math.degrees(heading[run_end] - heading[k]))
        else:
            straights += 1
        k = run_end
    return turns, straights


def test_town02_turn_sequence() -> None:
    scenario = load_scenario("town02")
    assert scenario.vehicle == "model3"
    assert scenario.top_speed_mps == 5.0
    turns, straights = turn_angles_deg(scenario.route_xy)
    assert turns == pytest.approx([-90, -90, -90, 90, 90, 90], abs=2.0)
    assert straights == 7


def test_town02_obstacles_clear_of_route() -> None:
    scenario = load_scenario("town02")
    assert len(scenario.obstacles) >= 3 and len(scenario.walls) >= 4
    fine = resample_polyline(scenario.route_xy, 0.05)
    for box in scenario.obstacles:
        corners = box.corners_xy()
        outline = np.vstack((corners, corners[:1]))
        assert np.min(point_to_polyline_m(fine, outline)) >= 2.5
    for wall in scenario.walls:
        segment = np.array([[wall.x1_m, wall.y1_m], [wall.x2_m, wall.y2_m]])
        assert np.min(point_to_polyline_m(fine, segment)) - wall.thickness_m / 2 >= 2.5


def test_laps_of_a_closed_course_join_end_to_start() -> None:
    track = load_scenario("cone-track")
    assert track.closed
    one = track.laps_route_xy(1)
    three = track.laps_route_xy(3)
    gap_m = float(np.hypot(*(one[0] - one[-1])))
    steps_m = np.hypot(*np.diff(three, axis=0).T)
    assert float(steps_m.sum()) == pytest.approx(3 * track.route_length_m + 2 * gap_m, rel=1e-9)
    assert float(steps_m.max()) <= track.route_spacing_m + 1e-9  # no jump where the laps join
    assert np.array_equal(three[-len(one) :], one)
    with pytest.raises(ScenarioError, match="not a closed course"):
        load_scenario("town02").laps_route_xy(2)
