"""Simulator scenarios: a route, cones, obstacles and walls in the ``map`` frame.

Scenarios are TOML files in ``avapp/sim/scenarios/NAME.toml``. Every length
is in m, every angle in degrees in the file (``*_deg``) and in radians in the
loaded ``Scenario`` (``*_rad``); x east, y north, yaw counter-clockwise from x.

File format (keys not listed here are errors)::

    description = "one line"          # shown by list_scenarios()
    vehicle = "r2g"                   # profile in avapp.profiles.PROFILES
    top_speed_mps = 1.5               # speed limit for the controller, m/s
    max_duration_s = 60.0             # give up after this simulated time, s
    goal_tolerance_m = 0.3            # route done within this distance of its end, m
    route_spacing_m = 0.05            # optional, resampling step of route_xy, m
                                      # (default 0.05 for r2g, 0.5 for model3)
    margin_m = 0.18                   # optional, largest cross-track error the course
                                      # allows, m: a run succeeds only within it
    closed = true                     # optional (default false): the route's end leads
                                      # back to its start, so --laps N drives it N times

    [start]                           # optional; default: route start and heading
    x_m = 0.0
    y_m = 0.0
    yaw_deg = 0.0

    route = "cones"                   # instead of the [route] table: the route is the centre
                                      # line between the left and right rows of [[cones]],
                                      # marched from [start] (required) over the cones
                                      # (avapp/pipeline/cone_path.py, the [cone_path] defaults);
                                      # closed when it comes back to the start; the car follows
                                      # the centre line of the cones it knows, replanned as its
                                      # map grows, and the route scores it ([[cone_rows]], laid
                                      # along a route, cannot be used then)

    [route]                           # exactly one of waypoints / segments
    waypoints = [[0.0, 0.0], [1.0, 0.5]]   # m, polyline through the points
    interpolation = "linear"          # waypoints only: "linear" or "catmull-rom"
    x_m = 0.0                         # segments only: origin of the first one,
    y_m = 0.0                         #   m, and its heading, deg (default 0)
    yaw_deg = 0.0
    [[route.segments]]
    kind = "straight"
    length_m = 3.0
    [[route.segments]]
    kind = "arc"
    radius_m = 1.0
    angle_deg = -90.0                 # + left (CCW) turn, - right turn

    [[cone_rows]]                     # cones along the route
    offset_m = 0.3                    # lateral offset, + left of the route
    spacing_m = 0.4                   # arc length between cones
    from_m = 0.0                      # optional, first cone's arc length
    to_m = 10.0                       # optional, last arc length (default: route end)

    [[cones]]                         # single cones
    x_m = 1.0
    y_m = 2.0

    [[obstacles]]                     # static boxes
    center_x_m = 5.0
    center_y_m = 3.0
    length_m = 4.5                    # along the box's yaw
    width_m = 1.8
    yaw_deg = 0.0                     # optional, default 0

    [[faults]]                        # optional, injected in every run (avapp --list-faults)
    name = "vesc_disconnect"
    at_s = 3.0                        # s of the run's clock (default 0)
    duration_s = 0.5                  # s (default: to the end)

    [[walls]]                         # static segments
    x1_m = 0.0
    y1_m = 0.0
    x2_m = 10.0
    y2_m = 0.0
    thickness_m = 0.2

The scenario name is the file stem. Every error raises ``ScenarioError`` with
one line naming the file and the key.

Limits (module constants, checked before anything is allocated): numbers
are finite (TOML's ``nan`` and ``inf`` are refused); positions, lengths and
radii within ``MAX_COORDINATE_M``; headings and arc angles within +-360 deg;
the route at most ``MAX_ROUTE_LENGTH_M`` long and longer than
``goal_tolerance_m``; ``route_spacing_m`` at least ``MIN_ROUTE_SPACING_M``; at
most ``MAX_ROUTE_POINTS`` route points (sampled or resampled) and
``MAX_CONES`` cones; ``top_speed_mps`` up to ``MAX_TOP_SPEED_MPS``,
``max_duration_s`` up to ``MAX_DURATION_S``. The start pose lies within
``MAX_START_OFFSET_BODY_LENGTHS`` body lengths of the route, and the
vehicle's body box there overlaps no obstacle or wall (``start_conflicts``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from avapp.configload import read_toml
from avapp.errors import ScenarioError
from avapp.profiles import PROFILES

SCENARIO_DIR = Path(__file__).parent / "scenarios"
_DEFAULT_ROUTE_SPACING_M = {"r2g": 0.05, "model3": 0.5}
# Spacing of the intermediate polyline that arcs and splines are sampled on
# before resampling, as a fraction of the route spacing.
_FINE_FRACTION = 0.1
_CATMULL_ROM_SAMPLES = 32

# Longest route: the study's longest course (town02) is ~325 m and the largest
# CARLA towns have routes of a few km; 20 km is far beyond any of them, so a
# longer route is a typo (1e6 for 1e2) rather than a course.
MAX_ROUTE_LENGTH_M = 20_000.0
# Smallest route_spacing_m: 1 mm, 50x finer than the R2-G's default 0.05 m
# and well below the ~15 mm the R2-G moves in one 10 ms tick at 1.5 m/s.
MIN_ROUTE_SPACING_M = 0.001
# Most points in any route polyline (the fine sampling of segments and splines,
# at a tenth of the spacing, and the resampled route_xy): 16 MB of float64
# pairs and ~40 MB peak while loading. Enough for 20 km at the Model 3's
# 0.5 m spacing (400,000 fine points) or 5 km at the R2-G's 0.05 m; the shipped
# scenarios need at most ~6,500.
MAX_ROUTE_POINTS = 1_000_000
# Most cones: each becomes a physics shape and is looked at by the perception
# model every tick; the cone track has 102. Two rows every 0.4 m along 20 km.
MAX_CONES = 100_000
# Largest coordinate, length or radius: scenarios span a few hundred metres;
# 100 km keeps float64 resolution below 1e-10 m and the physics engine's
# bounding boxes finite, and stops an arc centre 1e300 m away from cancelling
# its route points to noise.
MAX_COORDINATE_M = 100_000.0
# Largest heading or arc angle: one full turn; more is a typo (an arc of more
# than 360 deg runs over itself).
MAX_ANGLE_DEG = 360.0
# Fastest top_speed_mps: 100 m/s (360 km/h), above anything the profiles in
# avapp.vehicle can reach (the R2-G ~8 m/s, the study runs the Model 3 at 5).
MAX_TOP_SPEED_MPS = 100.0
# Longest max_duration_s: one day; the longest course at its speed takes ~1 min.
MAX_DURATION_S = 86_400.0
# Farthest start pose from the route, in body lengths of the scenario's vehicle
# (4.3 m for the R2-G, 47 m for the Model 3): a start the follower can reach;
# farther is a start or route in the wrong place.
MAX_START_OFFSET_BODY_LENGTHS = 10.0
# Overlap (m) the start checks allow: exact contact is not a conflict.
_CONTACT_TOLERANCE_M = 1e-9

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Pose2D:
    """Planar pose in the map frame: position (m) and yaw (rad, CCW from x)."""

    x_m: float
    y_m: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class Box:
    """Static rectangular obstacle; ``length_m`` lies along ``yaw_rad``."""

    center_x_m: float
    center_y_m: float
    length_m: float
    width_m: float
    yaw_rad: float

    def corners_xy(self) -> FloatArray:
        """(4, 2) corners in the map frame, counter-clockwise (the watchdog's map file draws boxes the same way)."""
        from avapp.safety.obstacle_map import box_outline

        return box_outline(self.center_x_m, self.center_y_m, self.length_m, self.width_m, self.yaw_rad)


@dataclass(frozen=True, slots=True)
class Wall:
    """Static wall: a segment of thickness ``thickness_m`` (m) between two points."""

    x1_m: float
    y1_m: float
    x2_m: float
    y2_m: float
    thickness_m: float


@dataclass(frozen=True, slots=True, eq=False)
class Scenario:
    """A loaded scenario. Arrays are read-only, in the map frame, in m.

    ``route_xy`` is (N, 2), resampled every ``route_spacing_m`` of arc length
    (the last step may be shorter); ``cones_xy`` is (M, 2) cone centres.
    """

    name: str
    description: str
    vehicle: str
    top_speed_mps: float
    start: Pose2D
    route_xy: FloatArray
    cones_xy: FloatArray
    obstacles: tuple[Box, ...]
    walls: tuple[Wall, ...]
    max_duration_s: float
    goal_tolerance_m: float
    route_spacing_m: float
    margin_m: float | None = None
    # The route's end leads back to its start (a straight from end to start closes the lap).
    closed: bool = False
    # (name, at_s, duration_s or None): faults injected in every run (avapp.sim.faults)
    faults: tuple[tuple[str, float, float | None], ...] = ()
    # The scripted driver and the mode it selects, over sim.driver / sim.driver_mode (a family's own driver).
    driver: str | None = None
    driver_mode: str | None = None
    # route = "cones": the route is the cones' centre line, and the car follows the one of the cones it knows.
    route_from_cones: bool = False

    @property
    def route_length_m(self) -> float:
        """Arc length of the route polyline, m."""
        return float(np.sum(np.hypot(*np.diff(self.route_xy, axis=0).T)))

    def laps_route_xy(self, laps: int) -> FloatArray:
        """The route driven ``laps`` times: each lap closed back to the start, the last one open.

        A closed course's laps are joined by the straight from the route's end
        to its start, resampled at ``route_spacing_m``.
        """
        if laps == 1:
            return self.route_xy
        if not self.closed:
            raise ScenarioError(f"scenario {self.name!r}: --laps {laps}: the route is not a closed course")
        start, end = self.route_xy[0], self.route_xy[-1]
        gap_m = float(np.hypot(*(start - end)))
        n = max(1, math.ceil(gap_m / self.route_spacing_m - 1e-9))
        closing = end + (start - end) * (np.arange(1, n + 1) / n)[:, None]
        lap = np.vstack([self.route_xy, closing[:-1]])  # the next lap begins at the start point
        return np.vstack([*([lap] * (laps - 1)), self.route_xy])


class _Reader:
    """Typed access to one TOML table, with errors naming file and key."""

    def __init__(self, file: str, table: dict[str, Any], prefix: str) -> None:
        self.file = file
        self.table = table
        self.prefix = prefix
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def fail(self, name: str, why: str) -> ScenarioError:
        return ScenarioError(f"{self.file}: key '{self.key(name)}': {why}")

    def has(self, name: str) -> bool:
        return name in self.table

    def raw(self, name: str) -> Any:
        self.used.add(name)
        if name not in self.table:
            raise self.fail(name, "missing")
        return self.table[name]

    def number(
        self,
        name: str,
        default: float | None = None,
        *,
        positive: bool = False,
        at_least: float | None = None,
        magnitude: float = MAX_COORDINATE_M,
        unit: str = "m",
    ) -> float:
        """A finite number with ``|value| <= magnitude`` (and > 0 / >= ``at_least`` if asked)."""
        if default is not None and name not in self.table:
            self.used.add(name)
            return default
        value = self.raw(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(name, f"expected a number, got {type(value).__name__} {_show(value)}")
        result = float(value)
        if not math.isfinite(result):
            raise self.fail(name, f"must be finite, got {value!r}")
        if positive and result <= 0.0:
            raise self.fail(name, f"must be > 0, got {value!r}")
        if at_least is not None and result < at_least:
            raise self.fail(name, f"must be >= {at_least:g} {unit}, got {value!r}")
        if abs(result) > magnitude:
            bound = f"<= {magnitude:g}" if positive or at_least is not None else f"within +-{magnitude:g}"
            raise self.fail(name, f"must be {bound} {unit}, got {value!r}")
        return result

    def angle_rad(self, name: str, default: float | None = None) -> float:
        """An angle given in degrees (within +-``MAX_ANGLE_DEG``), in radians."""
        return math.radians(self.number(name, default, magnitude=MAX_ANGLE_DEG, unit="deg"))

    def flag(self, name: str, default: bool) -> bool:
        if name not in self.table:
            self.used.add(name)
            return default
        value = self.raw(name)
        if not isinstance(value, bool):
            raise self.fail(name, f"expected true or false, got {type(value).__name__} {_show(value)}")
        return value

    def string(self, name: str, default: str | None = None) -> str:
        if default is not None and name not in self.table:
            self.used.add(name)
            return default
        value = self.raw(name)
        if not isinstance(value, str):
            raise self.fail(name, f"expected a string, got {type(value).__name__} {_show(value)}")
        return value

    def subtable(self, name: str) -> _Reader:
        value = self.raw(name)
        if not isinstance(value, dict):
            raise self.fail(name, f"expected a table, got {type(value).__name__}")
        return _Reader(self.file, value, f"{self.key(name)}.")

    def tables(self, name: str) -> list[_Reader]:
        if name not in self.table:
            self.used.add(name)
            return []
        value = self.raw(name)
        if not isinstance(value, list) or not all(isinstance(item, dict) for item in value):
            raise self.fail(name, "expected an array of tables ([[...]])")
        return [_Reader(self.file, item, f"{self.key(name)}[{i}].") for i, item in enumerate(value)]

    def points(self, name: str) -> FloatArray:
        value = self.raw(name)
        ok = isinstance(value, list) and all(
            isinstance(p, list)
            and len(p) == 2
            and all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in p)
            for p in value
        )
        if not ok:
            raise self.fail(name, "expected a list of [x, y] number pairs")
        xy = np.asarray(value, dtype=np.float64).reshape(-1, 2)
        far = np.flatnonzero(np.any(np.abs(xy) > MAX_COORDINATE_M, axis=1))
        if len(far):
            raise self.fail(name, f"point {far[0]} {value[far[0]]!r} is not within +-{MAX_COORDINATE_M:g} m")
        return xy

    def check_unknown(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise self.fail(unknown[0], "unknown key")


def _show(value: Any) -> str:
    """``repr(value)``, cut to a readable length for a one-line message."""
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:57]}..."


def _polyline_lengths(xy: FloatArray) -> FloatArray:
    steps = np.hypot(*np.diff(xy, axis=0).T)
    out: FloatArray = np.concatenate(([0.0], np.cumsum(steps)))
    return out


def _drop_duplicates(xy: FloatArray) -> FloatArray:
    if len(xy) == 0:
        return xy
    keep = np.concatenate(([True], np.hypot(*np.diff(xy, axis=0).T) > 1e-9))
    out: FloatArray = xy[keep]
    return out


def resample_polyline(xy: FloatArray, spacing_m: float) -> FloatArray:
    """Points every ``spacing_m`` of arc length along ``xy`` plus its end point.

    Raises ``ValueError`` for a spacing that is not a positive finite number
    or that would give more than ``MAX_ROUTE_POINTS`` points.
    """
    s_m = _polyline_lengths(xy)
    if not (math.isfinite(spacing_m) and spacing_m > 0.0):
        raise ValueError(f"spacing_m must be a positive finite number, got {spacing_m!r}")
    count = _resampled_count(float(s_m[-1]), spacing_m)
    if count > MAX_ROUTE_POINTS:
        raise ValueError(
            f"spacing_m = {spacing_m:g} m along {s_m[-1]:.6g} m is {count:.4g} points, more than {MAX_ROUTE_POINTS}"
        )
    stations = np.arange(0.0, s_m[-1], spacing_m)
    if s_m[-1] - stations[-1] > 1e-9:
        stations = np.append(stations, s_m[-1])
    out: FloatArray = np.column_stack((np.interp(stations, s_m, xy[:, 0]), np.interp(stations, s_m, xy[:, 1])))
    return out


def _resampled_count(length_m: float, spacing_m: float) -> float:
    """Upper bound of the points ``resample_polyline`` gives for this length and spacing (inf if huge)."""
    return length_m / spacing_m + 2.0


def _catmull_rom(xy: FloatArray) -> FloatArray:
    """Uniform Catmull-Rom spline through all points (end points repeated)."""
    padded = np.vstack((2 * xy[0] - xy[1], xy, 2 * xy[-1] - xy[-2]))
    t = np.linspace(0.0, 1.0, _CATMULL_ROM_SAMPLES, endpoint=False)[:, None]
    pieces = []
    for i in range(1, len(padded) - 2):
        p0, p1, p2, p3 = padded[i - 1], padded[i], padded[i + 1], padded[i + 2]
        pieces.append(
            0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (3 * p1 - p0 - 3 * p2 + p3) * t**3)
        )
    pieces.append(xy[-1:])
    out: FloatArray = np.vstack(pieces)
    return out


def _segments_route(route: _Reader, fine_m: float, spacing_m: float) -> FloatArray:
    x_m = route.number("x_m", 0.0)
    y_m = route.number("y_m", 0.0)
    yaw_rad = route.angle_rad("yaw_deg", 0.0)
    points: list[FloatArray] = [np.array([[x_m, y_m]])]
    total_m = 0.0
    total_points = 1
    for seg in route.tables("segments"):
        kind = seg.string("kind")
        if kind == "straight":
            length_key = "length_m"
            length_m = seg.number("length_m", positive=True, magnitude=math.inf)
            least = 1
        elif kind == "arc":
            radius_m = seg.number("radius_m", positive=True)
            angle_rad = seg.angle_rad("angle_deg")
            if angle_rad == 0.0:
                raise seg.fail("angle_deg", "must not be 0")
            length_key = "radius_m"
            length_m = radius_m * abs(angle_rad)
            least = 2
        else:
            raise seg.fail("kind", f"unknown segment kind {_show(kind)} (expected 'straight' or 'arc')")
        seg.check_unknown()
        # Both limits are checked before this segment's points are allocated.
        total_m += length_m
        if total_m > MAX_ROUTE_LENGTH_M:
            before = f", {total_m - length_m:.6g} m before it," if total_m > length_m else ""
            raise seg.fail(
                length_key,
                f"a {length_m:.6g} m {kind}{before} makes a route longer than MAX_ROUTE_LENGTH_M = "
                f"{MAX_ROUTE_LENGTH_M:g} m",
            )
        # Finite: length_m <= MAX_ROUTE_LENGTH_M and fine_m >= MIN_ROUTE_SPACING_M * _FINE_FRACTION.
        n = max(least, math.ceil(length_m / fine_m))
        total_points += n
        if total_points > MAX_ROUTE_POINTS:
            raise seg.fail(
                length_key,
                f"{total_m:.6g} m of route sampled every {fine_m:g} m (route_spacing_m = {spacing_m:g} m x "
                f"{_FINE_FRACTION:g}) is {total_points} points, more than MAX_ROUTE_POINTS = {MAX_ROUTE_POINTS}; "
                "use a larger route_spacing_m",
            )
        if kind == "straight":
            s = np.linspace(0.0, length_m, n + 1)[1:]
            pts = np.column_stack((x_m + s * math.cos(yaw_rad), y_m + s * math.sin(yaw_rad)))
            x_m, y_m = x_m + length_m * math.cos(yaw_rad), y_m + length_m * math.sin(yaw_rad)
        else:
            turn = math.copysign(1.0, angle_rad)  # +1 left, -1 right
            cx = x_m - turn * radius_m * math.sin(yaw_rad)
            cy = y_m + turn * radius_m * math.cos(yaw_rad)
            headings = yaw_rad + np.linspace(0.0, angle_rad, n + 1)[1:]
            pts = np.column_stack((cx + turn * radius_m * np.sin(headings), cy - turn * radius_m * np.cos(headings)))
            yaw_rad += angle_rad
            x_m = cx + turn * radius_m * math.sin(yaw_rad)
            y_m = cy - turn * radius_m * math.cos(yaw_rad)
        points.append(pts)
    return np.vstack(points)


def _route(route: _Reader, fine_m: float, spacing_m: float) -> tuple[FloatArray, str]:
    """Fine route polyline (duplicates dropped) and the key it came from."""
    if route.has("waypoints") == route.has("segments"):
        raise route.fail("waypoints", "give exactly one of 'waypoints' or 'segments'")
    if route.has("waypoints"):
        xy = route.points("waypoints")
        interpolation = route.string("interpolation", "linear")
        if interpolation not in ("linear", "catmull-rom"):
            raise route.fail(
                "interpolation",
                f"unknown interpolation {_show(interpolation)} (expected 'linear' or 'catmull-rom')",
            )
        xy = _drop_duplicates(xy)
        if len(xy) >= 2 and interpolation == "catmull-rom":
            count = _CATMULL_ROM_SAMPLES * (len(xy) - 1) + 1
            if count > MAX_ROUTE_POINTS:
                raise route.fail(
                    "waypoints",
                    f"a catmull-rom spline through {len(xy)} waypoints is {count} points "
                    f"({_CATMULL_ROM_SAMPLES} per waypoint), more than MAX_ROUTE_POINTS = {MAX_ROUTE_POINTS}",
                )
            xy = _catmull_rom(xy)
        return xy, "waypoints"
    return _drop_duplicates(_segments_route(route, fine_m, spacing_m)), "segments"


def _place_along(route_xy: FloatArray, s_m: FloatArray, offset_m: float) -> FloatArray:
    """Points at arc lengths ``s_m`` shifted ``offset_m`` to the left of the route."""
    s_route = _polyline_lengths(route_xy)
    idx = np.clip(np.searchsorted(s_route, s_m, side="right") - 1, 0, len(route_xy) - 2)
    seg = route_xy[idx + 1] - route_xy[idx]
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    frac = ((s_m - s_route[idx]) / seg_len)[:, None]
    base = route_xy[idx] + frac * seg
    normal = np.column_stack((-seg[:, 1], seg[:, 0])) / seg_len[:, None]
    out: FloatArray = base + offset_m * normal
    return out


def _load(path: Path) -> Scenario:
    file = str(path)
    if not os.path.exists(path):
        known = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
        raise ScenarioError(f"{file}: no such scenario file (shipped scenarios: {known})")
    data = read_toml(file, error=ScenarioError)
    top = _Reader(file, data, "")
    description = top.string("description")
    vehicle = top.string("vehicle")
    if vehicle not in PROFILES:
        raise top.fail("vehicle", f"unknown vehicle {_show(vehicle)} (known: {', '.join(sorted(PROFILES))})")
    body = PROFILES[vehicle]
    top_speed_mps = top.number("top_speed_mps", positive=True, magnitude=MAX_TOP_SPEED_MPS, unit="m/s")
    max_duration_s = top.number("max_duration_s", positive=True, magnitude=MAX_DURATION_S, unit="s")
    goal_tolerance_m = top.number("goal_tolerance_m", positive=True)
    spacing_m = top.number("route_spacing_m", _DEFAULT_ROUTE_SPACING_M.get(vehicle, 0.05), at_least=MIN_ROUTE_SPACING_M)
    margin_m = top.number("margin_m", positive=True, magnitude=MAX_COORDINATE_M) if top.has("margin_m") else None
    route_from_cones = top.has("route") and isinstance(top.table["route"], str)
    single_cones = _single_cones(top)
    if route_from_cones:
        fine_xy, closed = _route_from_cones(top, single_cones)
        route: _Reader = top
        route_key = "route"
        fine_m = spacing_m * _FINE_FRACTION
    else:
        closed = top.flag("closed", False)
        route = top.subtable("route")
        # Arcs and splines are sampled finer than the output so that resampling
        # cuts corners by a negligible amount.
        fine_m = spacing_m * _FINE_FRACTION
        fine_xy, route_key = _route(route, fine_m, spacing_m)
        route.check_unknown()
    if len(fine_xy) < 2:
        raise route.fail(route_key, "route needs at least 2 distinct points")
    route_length_m = float(_polyline_lengths(fine_xy)[-1])
    if route_length_m > MAX_ROUTE_LENGTH_M:
        raise route.fail(
            route_key, f"route is {route_length_m:.6g} m long, more than MAX_ROUTE_LENGTH_M = {MAX_ROUTE_LENGTH_M:g} m"
        )
    count = _resampled_count(route_length_m, spacing_m)
    if count > MAX_ROUTE_POINTS:
        raise top.fail(
            "route_spacing_m",
            f"a {route_length_m:.6g} m route every {spacing_m:g} m is {count:.6g} points, "
            f"more than MAX_ROUTE_POINTS = {MAX_ROUTE_POINTS}",
        )
    if route_length_m <= goal_tolerance_m:
        raise top.fail(
            "goal_tolerance_m",
            f"{goal_tolerance_m:g} m is not less than the route's length {route_length_m:.6g} m: "
            "the run would end at once",
        )
    route_xy = resample_polyline(fine_xy, spacing_m)

    if top.has("start"):
        start_reader = top.subtable("start")
        start = Pose2D(
            x_m=start_reader.number("x_m"),
            y_m=start_reader.number("y_m"),
            yaw_rad=start_reader.angle_rad("yaw_deg"),
        )
        start_reader.check_unknown()
        offset_m = _distance_to_polyline_m(start.x_m, start.y_m, fine_xy)
        limit_m = MAX_START_OFFSET_BODY_LENGTHS * body.body_length_m
        if offset_m > limit_m:
            raise top.fail(
                "start",
                f"start pose ({start.x_m:g}, {start.y_m:g}) is {offset_m:.6g} m from the route, more than "
                f"{limit_m:g} m ({MAX_START_OFFSET_BODY_LENGTHS:g} body lengths of the {vehicle})",
            )
    else:
        dx, dy = fine_xy[1] - fine_xy[0]
        start = Pose2D(x_m=float(fine_xy[0, 0]), y_m=float(fine_xy[0, 1]), yaw_rad=math.atan2(dy, dx))

    cones: list[FloatArray] = []
    cone_count = 0
    if route_from_cones and top.has("cone_rows"):
        raise top.fail("cone_rows", 'cone rows are laid along a route: with route = "cones" give [[cones]]')
    for row in top.tables("cone_rows"):
        offset_m = row.number("offset_m")
        row_spacing_m = row.number("spacing_m", positive=True)
        from_m = row.number("from_m", 0.0)
        to_m = row.number("to_m", route_length_m)
        if not 0.0 <= from_m <= to_m <= route_length_m + 1e-9:
            raise row.fail("to_m", f"need 0 <= from_m <= to_m <= route length {route_length_m:.3f} m")
        row.check_unknown()
        # Counted before np.arange allocates them (an upper bound; inf for a tiny spacing).
        row_cones = (to_m - from_m) / row_spacing_m + 2.0
        if cone_count + row_cones > MAX_CONES:
            raise row.fail(
                "spacing_m",
                f"cones every {row_spacing_m:g} m from {from_m:g} m to {to_m:g} m are {row_cones:.6g} cones"
                + (f" ({cone_count} in the rows before)" if cone_count else "")
                + f", more than MAX_CONES = {MAX_CONES}",
            )
        cone_count += int(row_cones)
        stations = np.arange(from_m, to_m + 1e-9, row_spacing_m)
        cones.append(_place_along(fine_xy, stations, offset_m))
    if cone_count + len(single_cones) > MAX_CONES:
        raise top.fail("cones", f"more than MAX_CONES = {MAX_CONES} cones")
    cones.append(single_cones)
    cones_xy = np.vstack(cones)

    obstacles = []
    for ob in top.tables("obstacles"):
        obstacles.append(
            Box(
                center_x_m=ob.number("center_x_m"),
                center_y_m=ob.number("center_y_m"),
                length_m=ob.number("length_m", positive=True),
                width_m=ob.number("width_m", positive=True),
                yaw_rad=ob.angle_rad("yaw_deg", 0.0),
            )
        )
        ob.check_unknown()
    walls = []
    for w in top.tables("walls"):
        wall = Wall(
            x1_m=w.number("x1_m"),
            y1_m=w.number("y1_m"),
            x2_m=w.number("x2_m"),
            y2_m=w.number("y2_m"),
            thickness_m=w.number("thickness_m", positive=True),
        )
        if math.hypot(wall.x2_m - wall.x1_m, wall.y2_m - wall.y1_m) == 0.0:
            raise w.fail("x2_m", "wall has zero length")
        w.check_unknown()
        walls.append(wall)
    faults = []
    for f in top.tables("faults"):
        duration_s = (
            f.number("duration_s", positive=True, magnitude=MAX_DURATION_S, unit="s") if f.has("duration_s") else None
        )
        faults.append((f.string("name"), f.number("at_s", 0.0, magnitude=MAX_DURATION_S, unit="s"), duration_s))
        f.check_unknown()
    top.check_unknown()

    for array in (route_xy, cones_xy):
        array.setflags(write=False)
    scenario = Scenario(
        name=path.stem,
        description=description,
        vehicle=vehicle,
        top_speed_mps=top_speed_mps,
        start=start,
        route_xy=route_xy,
        cones_xy=cones_xy,
        obstacles=tuple(obstacles),
        walls=tuple(walls),
        max_duration_s=max_duration_s,
        goal_tolerance_m=goal_tolerance_m,
        route_spacing_m=spacing_m,
        margin_m=margin_m,
        closed=closed,
        faults=tuple(faults),
        route_from_cones=route_from_cones,
    )
    conflict = start_conflicts(scenario, body.body_length_m, body.body_width_m)
    if conflict is not None and top.has("start"):
        raise top.fail("start", conflict)
    if conflict is not None:
        raise ScenarioError(f"{file}: {conflict} (no [start]: the start pose is the route start)")
    return scenario


def _single_cones(top: _Reader) -> FloatArray:
    """The ``[[cones]]`` (K, 2), m."""
    points: list[tuple[float, float]] = []
    for cone in top.tables("cones"):
        if len(points) >= MAX_CONES:
            raise cone.fail("x_m", f"more than MAX_CONES = {MAX_CONES} cones")
        points.append((cone.number("x_m"), cone.number("y_m")))
        cone.check_unknown()
    return np.array(points, dtype=np.float64).reshape(-1, 2)


def _route_from_cones(top: _Reader, cones_xy: FloatArray) -> tuple[FloatArray, bool]:
    """``route = "cones"``: the centre line of the cones from the start pose, and whether it closes."""
    from avapp.pipeline.cone_path import ConePathConfig, centre_line_route

    value = top.string("route")
    if value != "cones":
        raise top.fail("route", f'expected a [route] table or "cones", got {_show(value)}')
    if not top.has("start"):
        raise top.fail("start", 'route = "cones" marches from the start pose: give [start]')
    start = top.table["start"]
    if not isinstance(start, dict):
        raise top.fail("start", f"expected a table, got {type(start).__name__}")
    reader = _Reader(top.file, start, "start.")
    x_m, y_m, yaw_rad = reader.number("x_m"), reader.number("y_m"), reader.angle_rad("yaw_deg")
    if len(cones_xy) < 2:
        raise top.fail("cones", 'route = "cones" needs the cones of a track: give [[cones]]')
    line = centre_line_route(cones_xy, (x_m, y_m), yaw_rad, ConePathConfig(), max_length_m=MAX_ROUTE_LENGTH_M)
    if line.length_m <= 0.0:
        raise top.fail("cones", f"no row of cones beside the start pose ({x_m:g}, {y_m:g}): no centre line")
    closed = top.flag("closed", line.closed)
    if closed and not line.closed:
        raise top.fail(
            "closed", f"the centre line of the cones ends after {line.length_m:.3g} m, not back at the start"
        )
    return _drop_duplicates(line.points), closed


def start_conflicts(scenario: Scenario, body_length_m: float, body_width_m: float) -> str | None:
    """What the car's body overlaps at ``scenario.start``, or None when it is clear.

    The body is a ``body_length_m`` x ``body_width_m`` box centred on the start
    pose and turned by its yaw, as the simulator places the car. Checked: every
    obstacle box and every wall (a segment widened by half its thickness either
    side, rounded at its ends); exact contact is not a conflict. The answer is
    one line naming the first conflicting obstacle or wall, e.g. for
    ``ScenarioError(f"{file}: {answer}")``. ``load_scenario`` checks this with
    the body of the scenario's vehicle profile; call it again when the vehicle
    parameters in use differ (a config override of the body size).
    """
    if not (
        math.isfinite(body_length_m) and math.isfinite(body_width_m) and body_length_m > 0.0 and body_width_m > 0.0
    ):
        raise ValueError(f"body size must be positive and finite, got {body_length_m!r} x {body_width_m!r}")
    start = scenario.start
    car = Box(start.x_m, start.y_m, body_length_m, body_width_m, start.yaw_rad)
    body = (
        f"the car's {body_length_m:g} x {body_width_m:g} m body at the start pose "
        f"({start.x_m:g}, {start.y_m:g}, yaw {math.degrees(start.yaw_rad):g} deg)"
    )
    for i, box in enumerate(scenario.obstacles):
        if _boxes_overlap(car, box):
            return (
                f"{body} overlaps obstacles[{i}] ({box.length_m:g} x {box.width_m:g} m box at "
                f"({box.center_x_m:g}, {box.center_y_m:g}), yaw {math.degrees(box.yaw_rad):g} deg)"
            )
    for i, wall in enumerate(scenario.walls):
        gap_m = _box_segment_distance_m(car, wall.x1_m, wall.y1_m, wall.x2_m, wall.y2_m) - wall.thickness_m / 2.0
        if gap_m < -_CONTACT_TOLERANCE_M:
            return (
                f"{body} overlaps walls[{i}] (({wall.x1_m:g}, {wall.y1_m:g}) to ({wall.x2_m:g}, {wall.y2_m:g}), "
                f"{wall.thickness_m:g} m thick)"
            )
    return None


def _distance_to_polyline_m(x_m: float, y_m: float, xy: FloatArray) -> float:
    """Distance from the point to the polyline ``xy`` (N >= 2, no repeated points), m."""
    a = xy[:-1]
    ab = xy[1:] - a
    # A zero-length step (possible in a spline) then counts as its start point.
    length2 = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    t = np.clip(((x_m - a[:, 0]) * ab[:, 0] + (y_m - a[:, 1]) * ab[:, 1]) / length2, 0.0, 1.0)
    return float(np.min(np.hypot(a[:, 0] + t * ab[:, 0] - x_m, a[:, 1] + t * ab[:, 1] - y_m)))


def _boxes_overlap(a: Box, b: Box) -> bool:
    """Whether two boxes overlap by more than the contact tolerance (separating axis test)."""
    ca, cb = a.corners_xy(), b.corners_xy()
    for yaw in (a.yaw_rad, b.yaw_rad):
        for axis in ((math.cos(yaw), math.sin(yaw)), (-math.sin(yaw), math.cos(yaw))):
            pa, pb = ca @ axis, cb @ axis
            if min(pa.max(), pb.max()) - max(pa.min(), pb.min()) <= _CONTACT_TOLERANCE_M:
                return False
    return True


def _box_segment_distance_m(box: Box, x1_m: float, y1_m: float, x2_m: float, y2_m: float) -> float:
    """Distance from the segment to the box, m; 0 when they cross."""
    # In the box's frame, where it spans [-hl, hl] x [-hw, hw].
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    hl, hw = box.length_m / 2.0, box.width_m / 2.0

    def local(x: float, y: float) -> tuple[float, float]:
        dx, dy = x - box.center_x_m, y - box.center_y_m
        return c * dx + s * dy, -s * dx + c * dy

    p, q = local(x1_m, y1_m), local(x2_m, y2_m)
    # Liang-Barsky clipping: does the segment enter the box?
    t0, t1 = 0.0, 1.0
    crosses = True
    for d, lo, hi, start in ((q[0] - p[0], -hl, hl, p[0]), (q[1] - p[1], -hw, hw, p[1])):
        if d == 0.0:
            if not lo <= start <= hi:
                crosses = False
        else:
            ta, tb = sorted(((lo - start) / d, (hi - start) / d))
            t0, t1 = max(t0, ta), min(t1, tb)
    if crosses and t0 <= t1:
        return 0.0

    # Apart: the closest pair has an end point of the segment or a corner of the box.
    def to_box(x: float, y: float) -> float:
        return math.hypot(max(abs(x) - hl, 0.0), max(abs(y) - hw, 0.0))

    def to_segment(x: float, y: float) -> float:
        dx, dy = q[0] - p[0], q[1] - p[1]
        t = min(max(((x - p[0]) * dx + (y - p[1]) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
        return math.hypot(p[0] + t * dx - x, p[1] + t * dy - y)

    corners = ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
    return min(to_box(*p), to_box(*q), *(to_segment(x, y) for x, y in corners))


def scenario_path(name_or_path: str | Path) -> Path:
    """File of a scenario: a bare name (no suffix, no folder) is looked up in the package."""
    path = Path(name_or_path)
    if path.suffix == "" and path.parent == Path("."):
        return SCENARIO_DIR / f"{path.name}.toml"
    return path


def load_scenario(name_or_path: str | Path, *, seed: int = 0) -> Scenario:
    """A scenario by bare name or file path, or one drawn from a family by ``seed``; raises ``ScenarioError``."""
    from avapp.sim.families import FAMILIES

    family = FAMILIES.get(str(name_or_path))
    if family is not None:
        return family.build(seed)
    return _load(scenario_path(name_or_path))


def list_scenarios() -> list[tuple[str, str]]:
    """(name, description) of every scenario shipped in the package and every family, sorted by name."""
    from avapp.sim.families import FAMILIES

    out = [(path.stem, load_scenario(path).description) for path in SCENARIO_DIR.glob("*.toml")]
    out += [(name, f"{family.description} [family: --seed varies it]") for name, family in FAMILIES.items()]
    return sorted(out)
