"""The car's course file: the mission on the car (avapp/course.py, app.course)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from avapp.config import load_config
from avapp.course import CourseError, load_course
from avapp.drivers.car import CarPlatform
from avapp.errors import ConfigError
from avapp.pipeline.cone_map import map_of_scenario, save_map
from avapp.platform import RunOptions
from avapp.sim.scenario import load_scenario


def _write(tmp_path: Path, text: str, name: str = "hall.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_waypoint_course_is_a_mission_on_the_car(tmp_path: Path) -> None:
    path = _write(tmp_path, "top_speed_mps = 0.8\n[route]\nwaypoints = [[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]]\n")
    course = load_course(path)
    assert course.name == "hall" and course.top_speed_mps == 0.8 and not course.route_from_cones
    # Every 5 cm along the 3 m route, the corner and the end included; the car starts at the first point, heading along.
    steps = np.hypot(*np.diff(course.route_xy, axis=0).T)
    assert len(course.route_xy) == 61 and np.all(steps <= 0.05 + 1e-9)
    assert course.route_xy[-1] == pytest.approx([2.0, 1.0])
    assert (course.start.x_m, course.start.y_m, course.start.yaw_rad) == (0.0, 0.0, 0.0)
    config = load_config(None, [f"app.course={path}"])
    mission = CarPlatform(config, RunOptions()).mission()
    assert mission.name == "hall" and mission.duration_s == 600.0 and len(mission.cone_map_xy) == 0
    assert np.array_equal(mission.route_xy, course.route_xy)


def test_route_cones_is_the_centre_line_of_the_mapped_cones(tmp_path: Path) -> None:
    """cone-track's cones surveyed into a map file: the car's course follows their centre line, round."""
    save_map(tmp_path / "track.csv", map_of_scenario("cone-track"))
    scenario = load_scenario("cone-track")
    start = scenario.start
    path = _write(
        tmp_path,
        'top_speed_mps = 1.5\ncone_map = "track.csv"\nroute = "cones"\n'
        f"[start]\nx_m = {start.x_m}\ny_m = {start.y_m}\nyaw_deg = {math.degrees(start.yaw_rad)}\n",
    )
    course = load_course(path)
    assert course.route_from_cones and course.closed and len(course.cone_map_xy) == len(scenario.cones_xy)
    # The centre line lies on the scenario's own route (the cones are laid 0.3 m either side of it).
    from avapp.pipeline.path import Path as Route

    route = Route(np.vstack([scenario.route_xy, scenario.route_xy[:1]]))  # closed: its end leads to its start
    off = [abs(route.project(float(x), float(y)).cross_track_error_m) for x, y in course.route_xy[::10]]
    assert max(off) < 0.05
    mission = course.mission(laps=2)
    assert mission.laps == 2 and mission.lap_length_m > 0.0 and len(mission.route_xy) == 2 * len(course.route_xy)


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("top_speed_mps = 1.0\nspeed = 2\n[route]\nwaypoints = [[0, 0], [1, 0]]\n", "unknown key 'speed'"),
        ("[route]\nwaypoints = [[0, 0], [1, 0]]\n", "top_speed_mps is missing"),
        ("top_speed_mps = 100.0\n[route]\nwaypoints = [[0, 0], [1, 0]]\n", "top_speed_mps must be in"),
        ("top_speed_mps = 1.0\n[route]\nwaypoints = [[0, 0]]\n", "at least two finite"),
        ("top_speed_mps = 1.0\n[route]\nwaypoints = [[0, 0], [0.1, 0]]\n", "no longer than goal_tolerance_m"),
        ("top_speed_mps = 1.0\n", "give [route] waypoints"),
        ('top_speed_mps = 1.0\nroute = "cones"\n', 'route = "cones" needs a [start]'),
        ('top_speed_mps = 1.0\ncone_map = "gone.csv"\n[route]\nwaypoints = [[0, 0], [1, 0]]\n', "cone_map"),
        ("top_speed_mps = [1.0\n", "hall.toml"),
    ],
)
def test_a_bad_course_is_one_line_naming_the_file(tmp_path: Path, text: str, words: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(CourseError) as caught:
        load_course(path)
    message = str(caught.value)
    assert words in message and "\n" not in message and str(path) in message


def test_the_car_without_a_course_says_so(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"no course to drive: set app\.course"):
        CarPlatform(load_config(None, []), RunOptions()).mission()
    path = _write(tmp_path, "top_speed_mps = 1.0\n[route]\nwaypoints = [[0, 0], [1, 0]]\n")
    with pytest.raises(CourseError, match="not a closed course"):
        CarPlatform(load_config(None, [f"app.course={path}"]), RunOptions(laps=2)).mission()
