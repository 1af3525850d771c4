"""Scenario limits: absurd sizes and numbers, start poses far from the route or inside an obstacle.

Every case is one ``ScenarioError`` line naming the file and the key, raised
before anything of the absurd size is allocated.
"""

from __future__ import annotations

import hashlib
import math
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np
import numpy.typing as npt
import pytest

from avapp.errors import ScenarioError
from avapp.profiles import PROFILES
from avapp.sim.scenario import (
    MAX_CONES,
    MAX_ROUTE_LENGTH_M,
    MAX_ROUTE_POINTS,
    MIN_ROUTE_SPACING_M,
    Scenario,
    load_scenario,
    resample_polyline,
    start_conflicts,
)

# Run alone, after the parallel part of the suite (make test): refusals timed against the wall clock.
pytestmark = pytest.mark.realtime

T = TypeVar("T")

HEADER = """
description = "limits"
vehicle = "r2g"
top_speed_mps = 1.0
max_duration_s = 10.0
goal_tolerance_m = 0.2
"""
MODEL3 = HEADER.replace('"r2g"', '"model3"')
STRAIGHT_ROUTE = "[route]\nwaypoints = [[0.0, 0.0], [3.0, 0.0]]\n"

# A scenario using every numeric key of the format once, each as {name}, so
# that any one of them can be replaced by nan or inf.
FULL = """
description = "every key"
vehicle = "r2g"
top_speed_mps = {top_speed_mps}
max_duration_s = {max_duration_s}
goal_tolerance_m = {goal_tolerance_m}
route_spacing_m = {route_spacing_m}

[start]
x_m = {start_x_m}
y_m = {start_y_m}
yaw_deg = {start_yaw_deg}

[route]
x_m = {route_x_m}
y_m = {route_y_m}
yaw_deg = {route_yaw_deg}
[[route.segments]]
kind = "straight"
length_m = {length_m}
[[route.segments]]
kind = "arc"
radius_m = {radius_m}
angle_deg = {angle_deg}

[[cone_rows]]
offset_m = {offset_m}
spacing_m = {cone_spacing_m}
from_m = {from_m}
to_m = {to_m}

[[cones]]
x_m = {cone_x_m}
y_m = {cone_y_m}

[[obstacles]]
center_x_m = {center_x_m}
center_y_m = {center_y_m}
length_m = {box_length_m}
width_m = {box_width_m}
yaw_deg = {box_yaw_deg}

[[walls]]
x1_m = {x1_m}
y1_m = {y1_m}
x2_m = {x2_m}
y2_m = {y2_m}
thickness_m = {thickness_m}
"""
FULL_VALUES = {
    "top_speed_mps": "1.0",
    "max_duration_s": "20.0",
    "goal_tolerance_m": "0.2",
    "route_spacing_m": "0.05",
    "start_x_m": "0.0",
    "start_y_m": "0.0",
    "start_yaw_deg": "0.0",
    "route_x_m": "0.0",
    "route_y_m": "0.0",
    "route_yaw_deg": "0.0",
    "length_m": "3.0",
    "radius_m": "1.0",
    "angle_deg": "90.0",
    "offset_m": "0.3",
    "cone_spacing_m": "0.5",
    "from_m": "0.5",
    "to_m": "2.0",
    "cone_x_m": "5.0",
    "cone_y_m": "5.0",
    "center_x_m": "10.0",
    "center_y_m": "10.0",
    "box_length_m": "1.0",
    "box_width_m": "0.5",
    "box_yaw_deg": "0.0",
    "x1_m": "-5.0",
    "y1_m": "-3.0",
    "x2_m": "5.0",
    "y2_m": "-3.0",
    "thickness_m": "0.1",
}
# The dotted key each placeholder is read from.
FULL_KEYS = {
    "top_speed_mps": "top_speed_mps",
    "max_duration_s": "max_duration_s",
    "goal_tolerance_m": "goal_tolerance_m",
    "route_spacing_m": "route_spacing_m",
    "start_x_m": "start.x_m",
    "start_y_m": "start.y_m",
    "start_yaw_deg": "start.yaw_deg",
    "route_x_m": "route.x_m",
    "route_y_m": "route.y_m",
    "route_yaw_deg": "route.yaw_deg",
    "length_m": "route.segments[0].length_m",
    "radius_m": "route.segments[1].radius_m",
    "angle_deg": "route.segments[1].angle_deg",
    "offset_m": "cone_rows[0].offset_m",
    "cone_spacing_m": "cone_rows[0].spacing_m",
    "from_m": "cone_rows[0].from_m",
    "to_m": "cone_rows[0].to_m",
    "cone_x_m": "cones[0].x_m",
    "cone_y_m": "cones[0].y_m",
    "center_x_m": "obstacles[0].center_x_m",
    "center_y_m": "obstacles[0].center_y_m",
    "box_length_m": "obstacles[0].length_m",
    "box_width_m": "obstacles[0].width_m",
    "box_yaw_deg": "obstacles[0].yaw_deg",
    "x1_m": "walls[0].x1_m",
    "y1_m": "walls[0].y1_m",
    "x2_m": "walls[0].x2_m",
    "y2_m": "walls[0].y2_m",
    "thickness_m": "walls[0].thickness_m",
}

# Allocation allowed while refusing an absurd file: far below the gigabytes
# the sizes in it would take, far above what parsing a small file needs.
PEAK_LIMIT_BYTES = 50 * 1024 * 1024
TIME_LIMIT_S = 2.0


def write(tmp_path: Path, body: str, name: str = "case") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(body)
    return path


def full(**changes: str) -> str:
    return FULL.format(**{**FULL_VALUES, **changes})


def refused(path: Path, key: str) -> str:
    """The one-line message of loading ``path``, checked to name the file and ``key``."""
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message
    assert f"'{key}" in message, message
    assert "\n" not in message and len(message.splitlines()) == 1
    return message


def measured(call: Callable[[], T]) -> tuple[T, int, float]:
    """``call()``'s result, its peak traced allocation (bytes) and its duration untraced (s)."""
    started = time.perf_counter()
    call()
    elapsed_s = time.perf_counter() - started
    tracemalloc.start()
    try:
        result = call()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return result, peak, elapsed_s


# --- the full scenario loads, and every number in it is checked ----------------


def test_full_scenario_loads(tmp_path: Path) -> None:
    scenario = load_scenario(write(tmp_path, full()))
    assert len(scenario.obstacles) == 1 and len(scenario.walls) == 1
    assert len(scenario.cones_xy) == 5


@pytest.mark.parametrize("literal", ["nan", "inf", "-inf", "+inf", "-nan"])
@pytest.mark.parametrize("name", sorted(FULL_VALUES))
def test_every_number_refuses_nan_and_inf(tmp_path: Path, name: str, literal: str) -> None:
    message = refused(write(tmp_path, full(**{name: literal})), FULL_KEYS[name])
    assert "finite" in message


@pytest.mark.parametrize("name", sorted(FULL_VALUES))
def test_every_number_refuses_absurd_magnitude(tmp_path: Path, name: str) -> None:
    refused(write(tmp_path, full(**{name: "1e300"})), FULL_KEYS[name])


@pytest.mark.parametrize("literal", ["nan", "inf", "1e300"])
def test_waypoints_refuse_non_finite_and_absurd(tmp_path: Path, literal: str) -> None:
    path = write(tmp_path, HEADER + f"[route]\nwaypoints = [[0.0, 0.0], [{literal}, 0.0]]\n")
    refused(path, "route.waypoints")


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"radius_m": "-1.0"}, "route.segments[1].radius_m"),
        ({"radius_m": "0.0"}, "route.segments[1].radius_m"),
        ({"length_m": "-3.0"}, "route.segments[0].length_m"),
        ({"length_m": "0"}, "route.segments[0].length_m"),
        ({"thickness_m": "-0.1"}, "walls[0].thickness_m"),
        ({"box_width_m": "-0.5"}, "obstacles[0].width_m"),
        ({"cone_spacing_m": "-0.5"}, "cone_rows[0].spacing_m"),
        ({"route_spacing_m": "-0.05"}, "route_spacing_m"),
        ({"angle_deg": "400.0"}, "route.segments[1].angle_deg"),
        ({"start_yaw_deg": "-720.0"}, "start.yaw_deg"),
        ({"top_speed_mps": "1000.0"}, "top_speed_mps"),
        ({"max_duration_s": "1e7"}, "max_duration_s"),
        ({"goal_tolerance_m": "100.0"}, "goal_tolerance_m"),
    ],
)
def test_out_of_range_numbers(tmp_path: Path, change: dict[str, str], key: str) -> None:
    refused(write(tmp_path, full(**change)), key)


@pytest.mark.parametrize(
    ("route", "key"),
    [
        ("[route]\nwaypoints = [[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]]\n", "route.waypoints"),
        ("[route]\nwaypoints = []\n", "route.waypoints"),
        ('[route]\ninterpolation = "catmull-rom"\nwaypoints = [[1.0, 2.0], [1.0, 2.0]]\n', "route.waypoints"),
        ("[route]\nsegments = []\n", "route.segments"),
        ('[route]\n[[route.segments]]\nkind = "straight"\nlength_m = 1e-12\n', "route.segments"),
    ],
)
def test_zero_length_routes(tmp_path: Path, route: str, key: str) -> None:
    refused(write(tmp_path, HEADER + route), key)


# --- sizes: refused before allocating ---------------------------------------------


def straight(length_m: str) -> str:
    return f'[route]\n[[route.segments]]\nkind = "straight"\nlength_m = {length_m}\n'


def waypoints(count: int, step_m: float) -> str:
    points = ", ".join(f"[{i * step_m:.3f}, {(i % 2) * step_m:.3f}]" for i in range(count))
    return f'[route]\ninterpolation = "catmull-rom"\nwaypoints = [{points}]\n'


SIZE_CASES = [
    pytest.param(HEADER + straight("1e6"), "route.segments[0].length_m", id="straight-1e6-m"),
    pytest.param(HEADER + straight("1e300"), "route.segments[0].length_m", id="straight-1e300-m"),
    pytest.param(
        MODEL3 + straight("15000") + '[[route.segments]]\nkind = "straight"\nlength_m = 15000\n',
        "route.segments[1].length_m",
        id="two-straights-over-20-km",
    ),
    pytest.param(HEADER + "route_spacing_m = 1e-9\n" + STRAIGHT_ROUTE, "route_spacing_m", id="spacing-1e-9-m"),
    pytest.param(HEADER + "route_spacing_m = 5e-324\n" + STRAIGHT_ROUTE, "route_spacing_m", id="spacing-denormal"),
    pytest.param(
        HEADER + f"route_spacing_m = {MIN_ROUTE_SPACING_M}\n" + straight("2000"),
        "route.segments[0].length_m",
        id="min-spacing-2-km-straight",
    ),
    pytest.param(
        HEADER + f"route_spacing_m = {MIN_ROUTE_SPACING_M}\n[route]\nwaypoints = [[0, 0], [5000, 0]]\n",
        "route_spacing_m",
        id="min-spacing-5-km-waypoints",
    ),
    pytest.param(
        HEADER + "[route]\nwaypoints = [[0, 0], [15000, 0], [0, 0]]\n", "route.waypoints", id="waypoints-30-km"
    ),
    pytest.param(
        HEADER + '[route]\n[[route.segments]]\nkind = "arc"\nradius_m = 1e6\nangle_deg = 90\n',
        "route.segments[0].radius_m",
        id="arc-radius-1e6-m",
    ),
    pytest.param(
        HEADER + '[route]\n[[route.segments]]\nkind = "arc"\nradius_m = 1e4\nangle_deg = 360\n',
        "route.segments[0].radius_m",
        id="arc-63-km",
    ),
    pytest.param(
        HEADER + '[route]\n[[route.segments]]\nkind = "arc"\nradius_m = 1\nangle_deg = 1e9\n',
        "route.segments[0].angle_deg",
        id="arc-angle-1e9-deg",
    ),
    pytest.param(
        HEADER + STRAIGHT_ROUTE + "[[cone_rows]]\noffset_m = 0.3\nspacing_m = 1e-9\n",
        "cone_rows[0].spacing_m",
        id="cone-spacing-1e-9-m",
    ),
    pytest.param(
        HEADER + STRAIGHT_ROUTE + "[[cone_rows]]\noffset_m = 0.3\nspacing_m = 5e-324\n",
        "cone_rows[0].spacing_m",
        id="cone-spacing-denormal",
    ),
    pytest.param(
        MODEL3 + straight("19000") + "[[cone_rows]]\noffset_m = 2\nspacing_m = 0.1\n",
        "cone_rows[0].spacing_m",
        id="cones-over-cap",
    ),
    pytest.param(HEADER + waypoints(MAX_ROUTE_POINTS // 32 + 2, 0.01), "route.waypoints", id="catmull-rom-over-cap"),
]


@pytest.mark.parametrize(("body", "key"), SIZE_CASES)
def test_absurd_sizes_refused_quickly_without_allocating(tmp_path: Path, body: str, key: str) -> None:
    path = write(tmp_path, body)
    message, peak, elapsed_s = measured(lambda: refused(path, key))
    assert peak < PEAK_LIMIT_BYTES, f"{peak / 1e6:.0f} MB allocated before: {message}"
    assert elapsed_s < TIME_LIMIT_S


def test_size_messages_give_the_numbers(tmp_path: Path) -> None:
    message = refused(write(tmp_path, HEADER + straight("1e6")), "route.segments[0].length_m")
    assert "1e+06 m" in message and f"{MAX_ROUTE_LENGTH_M:g} m" in message
    message = refused(write(tmp_path, HEADER + "route_spacing_m = 1e-9\n" + STRAIGHT_ROUTE), "route_spacing_m")
    assert "1e-09" in message and f"{MIN_ROUTE_SPACING_M:g}" in message
    body = HEADER + f"route_spacing_m = {MIN_ROUTE_SPACING_M}\n" + straight("2000")
    message = refused(write(tmp_path, body), "route.segments[0].length_m")
    assert str(MAX_ROUTE_POINTS) in message and "2000 m" in message
    body = HEADER + STRAIGHT_ROUTE + "[[cone_rows]]\noffset_m = 0.3\nspacing_m = 1e-9\n"
    message = refused(write(tmp_path, body), "cone_rows[0].spacing_m")
    assert str(MAX_CONES) in message and "1e-09" in message


def test_largest_allowed_route_loads_within_memory(tmp_path: Path) -> None:
    # Just under MAX_ROUTE_LENGTH_M at the Model 3's default spacing: 400,000 fine points.
    length_m = MAX_ROUTE_LENGTH_M - 1.0
    body = MODEL3 + straight(f"{length_m}")
    scenario, peak, _ = measured(lambda: load_scenario(write(tmp_path, body)))
    assert scenario.route_length_m == pytest.approx(length_m)
    assert peak < 4 * PEAK_LIMIT_BYTES


def test_resample_polyline_refuses_a_spacing_it_cannot_afford() -> None:
    line: npt.NDArray[np.float64] = np.array([[0.0, 0.0], [1000.0, 0.0]])
    for spacing_m in (1e-9, 0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="spacing"):
            resample_polyline(line, spacing_m)
    assert len(resample_polyline(line, 1.0)) == 1001


# --- start pose ---------------------------------------------------------------


def test_start_far_from_route(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + STRAIGHT_ROUTE + "[start]\nx_m = 1000.0\ny_m = 0.0\nyaw_deg = 0.0\n")
    message = refused(path, "start")
    assert "997 m" in message


def test_start_a_few_body_lengths_off_the_route_is_fine(tmp_path: Path) -> None:
    scenario = load_scenario(write(tmp_path, HEADER + STRAIGHT_ROUTE + "[start]\nx_m = 1.0\ny_m = 2.0\nyaw_deg = 0\n"))
    assert scenario.start.y_m == 2.0


OBSTACLE_AT_ORIGIN = "[[obstacles]]\ncenter_x_m = 0.0\ncenter_y_m = 0.0\nlength_m = 1.0\nwidth_m = 1.0\n"


def test_default_start_inside_obstacle(tmp_path: Path) -> None:
    path = write(tmp_path, HEADER + STRAIGHT_ROUTE + OBSTACLE_AT_ORIGIN)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message and "obstacles[0]" in message and "\n" not in message


def test_explicit_start_inside_rotated_obstacle(tmp_path: Path) -> None:
    body = (
        HEADER
        + STRAIGHT_ROUTE
        + "[start]\nx_m = 1.0\ny_m = 0.5\nyaw_deg = 90\n"
        + "[[obstacles]]\ncenter_x_m = 5.0\ncenter_y_m = 5.0\nlength_m = 0.5\nwidth_m = 0.5\n"
        + "[[obstacles]]\ncenter_x_m = 1.3\ncenter_y_m = 0.5\nlength_m = 1.0\nwidth_m = 0.1\nyaw_deg = 45\n"
    )
    message = refused(write(tmp_path, body), "start")
    assert "obstacles[1]" in message


def test_start_overlapping_wall(tmp_path: Path) -> None:
    # The r2g body is 0.43 x 0.19 m: its side at y = 0.095 m reaches into a
    # 0.05 m wall centred at y = 0.1 m.
    wall = "[[walls]]\nx1_m = -1.0\ny1_m = 0.1\nx2_m = 1.0\ny2_m = 0.1\nthickness_m = 0.05\n"
    path = write(tmp_path, HEADER + STRAIGHT_ROUTE + wall)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message and "walls[0]" in message and "\n" not in message


def test_wall_end_cap_and_clear_walls(tmp_path: Path) -> None:
    # A wall ending 0.05 m in front of the body's nose (x = 0.215 m), 0.12 m thick: its
    # rounded end reaches 0.06 m back, into the body.
    capped = "[[walls]]\nx1_m = 0.265\ny1_m = 0.0\nx2_m = 2.0\ny2_m = 2.0\nthickness_m = 0.12\n"
    refused(write(tmp_path, HEADER + STRAIGHT_ROUTE + "[start]\nx_m = 0\ny_m = 0\nyaw_deg = 0\n" + capped), "start")
    # The same wall 0.08 m thick stops 0.01 m short; a wall crossing far away is clear.
    clear = (
        capped.replace("0.12", "0.08") + "[[walls]]\nx1_m = 2.5\ny1_m = -1\nx2_m = 2.5\ny2_m = 1\nthickness_m = 0.1\n"
    )
    load_scenario(write(tmp_path, HEADER + STRAIGHT_ROUTE + clear))


def test_start_conflicts_uses_the_given_body(tmp_path: Path) -> None:
    # Box 0.5 m ahead of the start: clear for the r2g body, hit by a 1.2 m long one.
    box = "[[obstacles]]\ncenter_x_m = 0.75\ncenter_y_m = 0.0\nlength_m = 0.5\nwidth_m = 0.5\n"
    scenario = load_scenario(write(tmp_path, HEADER + STRAIGHT_ROUTE + box))
    r2g = PROFILES["r2g"]
    assert start_conflicts(scenario, r2g.body_length_m, r2g.body_width_m) is None
    conflict = start_conflicts(scenario, 1.2, r2g.body_width_m)
    assert conflict is not None and "obstacles[0]" in conflict and "\n" not in conflict
    assert start_conflicts(scenario, 0.99, 0.19) is None  # exact contact at 1.0 m is not an overlap
    with pytest.raises(ValueError):
        start_conflicts(scenario, math.nan, 0.19)


@pytest.mark.parametrize("name", ["cone-track", "slalom", "town02"])
def test_shipped_scenarios_start_clear(name: str) -> None:
    scenario = load_scenario(name)
    body = PROFILES[scenario.vehicle]
    assert start_conflicts(scenario, body.body_length_m, body.body_width_m) is None


# --- shipped scenarios unchanged --------------------------------------------------


def digest(array: npt.NDArray[np.float64]) -> str:
    """Hash of the values rounded to 1 um (last-bit libm differences do not count; -0.0 is 0.0)."""
    rounded = np.round(np.asarray(array, dtype=np.float64), 6) + 0.0
    return hashlib.sha256(np.ascontiguousarray(rounded).tobytes()).hexdigest()[:16]


def shipped_fingerprint(scenario: Scenario) -> tuple[int, int, str, str]:
    return len(scenario.route_xy), len(scenario.cones_xy), digest(scenario.route_xy), digest(scenario.cones_xy)


# Recorded from the loader before the limits were added: the simulator's
# determinism depends on the shipped routes and cones staying the same.
SHIPPED_FINGERPRINTS = {
    "cone-track": (412, 102, "6fd29baebf64f25b", "b6e0f08d751aa8d4"),
    "slalom": (247, 8, "9f16f99f5a2416e0", "8048ca73dd3719ab"),
    "town02": (651, 0, "abb35a7ee10d3ea9", "e3b0c44298fc1c14"),
}


@pytest.mark.parametrize("name", sorted(SHIPPED_FINGERPRINTS))
def test_shipped_routes_and_cones_unchanged(name: str) -> None:
    assert shipped_fingerprint(load_scenario(name)) == SHIPPED_FINGERPRINTS[name]
