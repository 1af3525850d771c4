"""A course for the car: where it starts, the route it follows, the cones it knows (``app.course``).

The simulator's scenarios carry their own world; on the car the world is
real and the app only needs the mission. A course file (TOML, map frame, m
and degrees) says it::

    name = "hallway"                  # optional: the file's name
    top_speed_mps = 1.0               # the controller's speed limit
    goal_tolerance_m = 0.3            # optional: done within this of the route's end
    max_duration_s = 600              # optional: the run ends after this long
    closed = false                    # optional: the end leads back to the start (--laps N)
    cone_map = "hallway-cones.csv"    # optional: the surveyed cones, an `avapp map` file
                                      #   (relative to this file): localization and the watchdog
    route = "cones"                   # either: the centre line of the mapped cones ...

    [start]                           # where the car stands at start (required with route = "cones";
    x_m = 0.0                         #   default: the first waypoint, heading along the route)
    y_m = 0.0
    yaw_deg = 0.0

    [route]                           # ... or waypoints, linear between them, resampled every 5 cm
    waypoints = [[0.0, 0.0], [3.0, 0.0], [3.0, 2.0]]

A bad file stops start-up with one line naming it and the key (exit 2).
Boxes and walls for the watchdog come from ``watchdog.map_file``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any

import numpy as np
import numpy.typing as npt

from avapp.configload import read_toml
from avapp.errors import ConfigError
from avapp.pipeline.nodes import Mission
from avapp.pipeline.odometry import Pose2D
from avapp.pipeline.path import Path

FloatArray = npt.NDArray[np.float64]

ROUTE_SPACING_M = 0.05  # as the simulator's scenarios: the follower's look-ahead works on points this close
KEYS = {"name", "top_speed_mps", "goal_tolerance_m", "max_duration_s", "closed", "cone_map", "route", "start"}
# The fastest a course may ask: far above the 1:10 car (about 6 m/s); a typo (10x) more likely.
MAX_TOP_SPEED_MPS = 30.0


class CourseError(ConfigError):
    """A course file that cannot be used: one line, naming the file."""


@dataclass(frozen=True)
class Course:
    name: str
    route_xy: FloatArray  # (N, 2), resampled; for route = "cones" the centre line of the mapped cones
    start: Pose2D
    top_speed_mps: float
    goal_tolerance_m: float
    max_duration_s: float
    closed: bool
    cone_map_xy: FloatArray  # (M, 2); empty: none surveyed
    route_from_cones: bool

    def mission(self, *, laps: int = 1, duration_s: float | None = None) -> Mission:
        route = self.route_xy
        lap_length_m = 0.0
        if laps > 1 and not self.closed:
            raise CourseError(f"course {self.name!r}: --laps {laps}: the route is not a closed course")
        if self.closed:
            lap_length_m = Path(route).length_m + float(np.hypot(*(route[0] - route[-1])))
            route = np.vstack([route, *[route for _ in range(laps - 1)]])
        return Mission(
            name=self.name,
            route_xy=route,
            start=self.start,
            top_speed_mps=self.top_speed_mps,
            goal_tolerance_m=self.goal_tolerance_m,
            duration_s=duration_s if duration_s is not None else self.max_duration_s * laps,
            cone_map_xy=self.cone_map_xy,
            laps=laps,
            lap_length_m=lap_length_m,
            route_from_cones=self.route_from_cones,
        )


def _number(table: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    value = table.get(key, default)
    if value is None:
        raise CourseError(f"{where}: {key} is missing")
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CourseError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def resample(xy: FloatArray, spacing_m: float = ROUTE_SPACING_M) -> FloatArray:
    """Points every ``spacing_m`` along the polyline ``xy``, its end included."""
    path = Path(xy)
    stations = [*np.arange(0.0, path.length_m, spacing_m).tolist(), path.length_m]
    return np.array([path.point_at(s) for s in stations], dtype=np.float64)


def load_course(path: str | FsPath) -> Course:
    """The course in ``path``; a ``CourseError`` (one line) for anything wrong with it."""
    where = f"course {path}"
    table = read_toml(str(path), error=CourseError)
    unknown = sorted(set(table) - KEYS)
    if unknown:
        raise CourseError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(KEYS))})")
    top = _number(table, "top_speed_mps", where)
    if not 0.0 < top <= MAX_TOP_SPEED_MPS:
        raise CourseError(f"{where}: top_speed_mps must be in (0, {MAX_TOP_SPEED_MPS:g}] m/s, got {top:g}")
    tolerance = _number(table, "goal_tolerance_m", where, 0.3)
    duration = _number(table, "max_duration_s", where, 600.0)
    if tolerance <= 0.0 or duration <= 0.0:
        raise CourseError(f"{where}: goal_tolerance_m and max_duration_s must be > 0")
    closed = table.get("closed", False)
    if not isinstance(closed, bool):
        raise CourseError(f"{where}: closed must be true or false, got {closed!r}")
    cones = np.zeros((0, 2))
    if "cone_map" in table:
        from avapp.pipeline.cone_map import load_map

        map_path = FsPath(path).parent / str(table["cone_map"])
        try:
            cones = np.array([(c.x_m, c.y_m) for c in load_map(map_path).cones], dtype=np.float64).reshape(-1, 2)
        except ConfigError as error:
            raise CourseError(f"{where}: cone_map: {error}") from None
    start_table = table.get("start")
    start: Pose2D | None = None
    if start_table is not None:
        if not isinstance(start_table, dict):
            raise CourseError(f"{where}: [start] must be a table with x_m, y_m, yaw_deg")
        start = Pose2D(
            _number(start_table, "x_m", f"{where} [start]"),
            _number(start_table, "y_m", f"{where} [start]"),
            math.radians(_number(start_table, "yaw_deg", f"{where} [start]", 0.0)),
        )
    route = table.get("route")
    if route == "cones":
        from avapp.pipeline.cone_path import ConePathConfig, centre_line_route

        if start is None or len(cones) < 2:
            raise CourseError(f'{where}: route = "cones" needs a [start] and a cone_map with the rows\' cones')
        # The centre line of the mapped cones from the start, as the simulator's scenarios have it; the
        # car follows the one of the cones it knows (avapp.pipeline.cone_path).
        line = centre_line_route(cones, (start.x_m, start.y_m), start.yaw_rad, ConePathConfig(), max_length_m=20e3)
        if line.length_m <= 0.0:
            raise CourseError(f"{where}: no row of cones beside the start pose: no centre line")
        if closed and not line.closed:
            raise CourseError(f"{where}: the cones' centre line ends after {line.length_m:.3g} m, not at the start")
        closed = closed or line.closed
        route_xy, from_cones = resample(np.asarray(line.points, dtype=np.float64)), True
    else:
        if not isinstance(route, dict) or not isinstance(route.get("waypoints"), list):
            raise CourseError(f'{where}: give [route] waypoints = [[x, y], ...] or route = "cones"')
        try:
            xy = np.array(route["waypoints"], dtype=np.float64)
        except (TypeError, ValueError):
            raise CourseError(f"{where}: [route] waypoints must be [[x_m, y_m], ...] numbers") from None
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.isfinite(xy).all():
            raise CourseError(f"{where}: [route] waypoints must be at least two finite [x_m, y_m] points")
        if float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) <= tolerance:
            raise CourseError(f"{where}: the route is no longer than goal_tolerance_m")
        route_xy, from_cones = resample(xy), False
        if start is None:
            d = route_xy[1] - route_xy[0]
            start = Pose2D(float(route_xy[0, 0]), float(route_xy[0, 1]), math.atan2(float(d[1]), float(d[0])))
    name = table.get("name", FsPath(path).stem)
    if not isinstance(name, str) or not name:
        raise CourseError(f"{where}: name must be a non-empty string")
    return Course(name, route_xy, start, top, tolerance, duration, closed, cones, from_cones)
