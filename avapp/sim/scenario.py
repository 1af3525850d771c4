"""Simulator scenarios: a route, cones, obstacles and walls in the ``map`` frame.

Scenarios are TOML files in ``avapp/sim/scenarios/NAME.toml``. Every length
is in m, every angle in degrees in the file (``*_deg``) and in radians in the
loaded ``Scenario`` (``*_rad``); x east, y north, yaw counter-clockwise from x.

File format (keys not listed here are errors)::

    description = "one line"          # shown by list_scenarios()
    vehicle = "r2g"                   # profile in avapp.vehicle.PROFILES
    top_speed_mps = 1.5               # speed limit for the controller, m/s
    max_duration_s = 60.0             # give up after this simulated time, s
    goal_tolerance_m = 0.3            # route done within this distance of its end, m
    route_spacing_m = 0.05            # optional, resampling step of route_xy, m
                                      # (default 0.05 for r2g, 0.5 for model3)

    [start]                           # optional; default: route start and heading
    x_m = 0.0
    y_m = 0.0
    yaw_deg = 0.0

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

    [[walls]]                         # static segments
    x1_m = 0.0
    y1_m = 0.0
    x2_m = 10.0
    y2_m = 0.0
    thickness_m = 0.2

The scenario name is the file stem. Every error raises ``ScenarioError`` with
one line naming the file and the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from avapp.configload import read_toml
from avapp.errors import ScenarioError
from avapp.vehicle import PROFILES

SCENARIO_DIR = Path(__file__).parent / "scenarios"
_DEFAULT_ROUTE_SPACING_M = {"r2g": 0.05, "model3": 0.5}
# Spacing of the intermediate polyline that arcs and splines are sampled on
# before resampling, as a fraction of the route spacing.
_FINE_FRACTION = 0.1
_CATMULL_ROM_SAMPLES = 32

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
        """(4, 2) corners in the map frame, counter-clockwise."""
        half_l, half_w = self.length_m / 2.0, self.width_m / 2.0
        local = np.array([[half_l, half_w], [-half_l, half_w], [-half_l, -half_w], [half_l, -half_w]])
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        rot = np.array([[c, -s], [s, c]])
        out: FloatArray = local @ rot.T + np.array([self.center_x_m, self.center_y_m])
        return out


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

    @property
    def route_length_m(self) -> float:
        """Arc length of the route polyline, m."""
        return float(np.sum(np.hypot(*np.diff(self.route_xy, axis=0).T)))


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

    def number(self, name: str, default: float | None = None, *, positive: bool = False) -> float:
        if default is not None and name not in self.table:
            self.used.add(name)
            return default
        value = self.raw(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(name, f"expected a number, got {type(value).__name__} {value!r}")
        result = float(value)
        if not math.isfinite(result):
            raise self.fail(name, f"must be finite, got {value!r}")
        if positive and result <= 0.0:
            raise self.fail(name, f"must be > 0, got {value!r}")
        return result

    def string(self, name: str, default: str | None = None) -> str:
        if default is not None and name not in self.table:
            self.used.add(name)
            return default
        value = self.raw(name)
        if not isinstance(value, str):
            raise self.fail(name, f"expected a string, got {type(value).__name__} {value!r}")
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
        return np.asarray(value, dtype=np.float64).reshape(-1, 2)

    def check_unknown(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise self.fail(unknown[0], "unknown key")


def _polyline_lengths(xy: FloatArray) -> FloatArray:
    steps = np.hypot(*np.diff(xy, axis=0).T)
    out: FloatArray = np.concatenate(([0.0], np.cumsum(steps)))
    return out


def _drop_duplicates(xy: FloatArray) -> FloatArray:
    keep = np.concatenate(([True], np.hypot(*np.diff(xy, axis=0).T) > 1e-9))
    out: FloatArray = xy[keep]
    return out


def resample_polyline(xy: FloatArray, spacing_m: float) -> FloatArray:
    """Points every ``spacing_m`` of arc length along ``xy`` plus its end point."""
    s_m = _polyline_lengths(xy)
    stations = np.arange(0.0, s_m[-1], spacing_m)
    if s_m[-1] - stations[-1] > 1e-9:
        stations = np.append(stations, s_m[-1])
    out: FloatArray = np.column_stack((np.interp(stations, s_m, xy[:, 0]), np.interp(stations, s_m, xy[:, 1])))
    return out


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


def _segments_route(route: _Reader, fine_m: float) -> FloatArray:
    x_m = route.number("x_m", 0.0)
    y_m = route.number("y_m", 0.0)
    yaw_rad = math.radians(route.number("yaw_deg", 0.0))
    points: list[FloatArray] = [np.array([[x_m, y_m]])]
    for seg in route.tables("segments"):
        kind = seg.string("kind")
        if kind == "straight":
            length_m = seg.number("length_m", positive=True)
            n = max(1, math.ceil(length_m / fine_m))
            s = np.linspace(0.0, length_m, n + 1)[1:]
            pts = np.column_stack((x_m + s * math.cos(yaw_rad), y_m + s * math.sin(yaw_rad)))
            x_m, y_m = x_m + length_m * math.cos(yaw_rad), y_m + length_m * math.sin(yaw_rad)
        elif kind == "arc":
            radius_m = seg.number("radius_m", positive=True)
            angle_rad = math.radians(seg.number("angle_deg"))
            if angle_rad == 0.0:
                raise seg.fail("angle_deg", "must not be 0")
            turn = math.copysign(1.0, angle_rad)  # +1 left, -1 right
            cx = x_m - turn * radius_m * math.sin(yaw_rad)
            cy = y_m + turn * radius_m * math.cos(yaw_rad)
            n = max(2, math.ceil(radius_m * abs(angle_rad) / fine_m))
            headings = yaw_rad + np.linspace(0.0, angle_rad, n + 1)[1:]
            pts = np.column_stack((cx + turn * radius_m * np.sin(headings), cy - turn * radius_m * np.cos(headings)))
            yaw_rad += angle_rad
            x_m = cx + turn * radius_m * math.sin(yaw_rad)
            y_m = cy - turn * radius_m * math.cos(yaw_rad)
        else:
            raise seg.fail("kind", f"unknown segment kind {kind!r} (expected 'straight' or 'arc')")
        seg.check_unknown()
        points.append(pts)
    return np.vstack(points)


def _route(route: _Reader, fine_m: float) -> tuple[FloatArray, str]:
    """Fine route polyline (duplicates dropped) and the key it came from."""
    if route.has("waypoints") == route.has("segments"):
        raise route.fail("waypoints", "give exactly one of 'waypoints' or 'segments'")
    if route.has("waypoints"):
        xy = route.points("waypoints")
        interpolation = route.string("interpolation", "linear")
        if interpolation not in ("linear", "catmull-rom"):
            raise route.fail(
                "interpolation", f"unknown interpolation {interpolation!r} (expected 'linear' or 'catmull-rom')"
            )
        xy = _drop_duplicates(xy)
        if len(xy) >= 2 and interpolation == "catmull-rom":
            xy = _catmull_rom(xy)
        return xy, "waypoints"
    return _drop_duplicates(_segments_route(route, fine_m)), "segments"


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
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
        raise ScenarioError(f"{file}: no such scenario file (shipped scenarios: {known})")
    data = read_toml(file, error=ScenarioError)
    top = _Reader(file, data, "")
    description = top.string("description")
    vehicle = top.string("vehicle")
    if vehicle not in PROFILES:
        raise top.fail("vehicle", f"unknown vehicle {vehicle!r} (known: {', '.join(sorted(PROFILES))})")
    top_speed_mps = top.number("top_speed_mps", positive=True)
    max_duration_s = top.number("max_duration_s", positive=True)
    goal_tolerance_m = top.number("goal_tolerance_m", positive=True)
    spacing_m = top.number("route_spacing_m", _DEFAULT_ROUTE_SPACING_M.get(vehicle, 0.05), positive=True)

    route = top.subtable("route")
    # Arcs and splines are sampled finer than the output so that resampling
    # cuts corners by a negligible amount.
    fine_m = spacing_m * _FINE_FRACTION
    fine_xy, route_key = _route(route, fine_m)
    route.check_unknown()
    if len(fine_xy) < 2:
        raise route.fail(route_key, "route needs at least 2 distinct points")
    route_xy = resample_polyline(fine_xy, spacing_m)

    if top.has("start"):
        start_reader = top.subtable("start")
        start = Pose2D(
            x_m=start_reader.number("x_m"),
            y_m=start_reader.number("y_m"),
            yaw_rad=math.radians(start_reader.number("yaw_deg")),
        )
        start_reader.check_unknown()
    else:
        dx, dy = fine_xy[1] - fine_xy[0]
        start = Pose2D(x_m=float(fine_xy[0, 0]), y_m=float(fine_xy[0, 1]), yaw_rad=math.atan2(dy, dx))

    route_length_m = float(_polyline_lengths(fine_xy)[-1])
    cones: list[FloatArray] = []
    for row in top.tables("cone_rows"):
        offset_m = row.number("offset_m")
        row_spacing_m = row.number("spacing_m", positive=True)
        from_m = row.number("from_m", 0.0)
        to_m = row.number("to_m", route_length_m)
        if not 0.0 <= from_m <= to_m <= route_length_m + 1e-9:
            raise row.fail("to_m", f"need 0 <= from_m <= to_m <= route length {route_length_m:.3f} m")
        row.check_unknown()
        stations = np.arange(from_m, to_m + 1e-9, row_spacing_m)
        cones.append(_place_along(fine_xy, stations, offset_m))
    for cone in top.tables("cones"):
        cones.append(np.array([[cone.number("x_m"), cone.number("y_m")]]))
        cone.check_unknown()
    cones_xy = np.vstack(cones) if cones else np.zeros((0, 2))

    obstacles = []
    for ob in top.tables("obstacles"):
        obstacles.append(
            Box(
                center_x_m=ob.number("center_x_m"),
                center_y_m=ob.number("center_y_m"),
                length_m=ob.number("length_m", positive=True),
                width_m=ob.number("width_m", positive=True),
                yaw_rad=math.radians(ob.number("yaw_deg", 0.0)),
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
    top.check_unknown()

    for array in (route_xy, cones_xy):
        array.setflags(write=False)
    return Scenario(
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
    )


def scenario_path(name_or_path: str | Path) -> Path:
    """File of a scenario: a bare name (no suffix, no folder) is looked up in the package."""
    path = Path(name_or_path)
    if path.suffix == "" and path.parent == Path("."):
        return SCENARIO_DIR / f"{path.name}.toml"
    return path


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario by bare name or file path; raises ``ScenarioError``."""
    return _load(scenario_path(name_or_path))


def list_scenarios() -> list[tuple[str, str]]:
    """(name, description) of every scenario shipped in the package, sorted by name."""
    out = []
    for path in sorted(SCENARIO_DIR.glob("*.toml")):
        out.append((path.stem, load_scenario(path).description))
    return out
