"""The collision watchdog's map file: what stands still around the car (a room's walls, boxes, surveyed cones).

A TOML file in the scenario format's terms (m and degrees, map frame)::

    [[cones]]
    x_m = 1.0
    y_m = 2.0

    [[obstacles]]          # boxes
    center_x_m = 5.0
    center_y_m = 3.0
    length_m = 0.4         # along yaw
    width_m = 0.3
    yaw_deg = 0.0          # optional

    [[walls]]              # segments with a thickness
    x1_m = 0.0
    y1_m = 0.0
    x2_m = 4.0
    y2_m = 0.0
    thickness_m = 0.1

Any other key, a missing one or a value that is not a finite number is a
``ConfigError`` of one line naming the file and the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from avapp.configload import read_toml
from avapp.errors import ConfigError

FloatArray = npt.NDArray[np.float64]

_KEYS = {
    "cones": ({"x_m", "y_m"}, set()),
    "obstacles": ({"center_x_m", "center_y_m", "length_m", "width_m"}, {"yaw_deg"}),
    "walls": ({"x1_m", "y1_m", "x2_m", "y2_m", "thickness_m"}, set()),
}


@dataclass(frozen=True)
class ObstacleMap:
    cones_xy: tuple[tuple[float, float], ...]
    outlines: tuple[FloatArray, ...]  # closed outlines (K, 2), map frame


def box_outline(cx_m: float, cy_m: float, length_m: float, width_m: float, yaw_rad: float) -> FloatArray:
    """A box's four corners, counter-clockwise."""
    hl, hw = length_m / 2.0, width_m / 2.0
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    out: FloatArray = local @ np.array([[c, s], [-s, c]]) + np.array([cx_m, cy_m])
    return out


def wall_outline(x1_m: float, y1_m: float, x2_m: float, y2_m: float, thickness_m: float) -> FloatArray:
    """A wall segment widened by its thickness: four corners."""
    length_m = math.hypot(x2_m - x1_m, y2_m - y1_m)
    yaw = math.atan2(y2_m - y1_m, x2_m - x1_m)
    return box_outline((x1_m + x2_m) / 2.0, (y1_m + y2_m) / 2.0, length_m, max(thickness_m, 0.0), yaw)


def _number(path: str, where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{path}: {where}: must be a finite number, got {value!r}")
    return float(value)


def load_obstacle_map(path: str) -> ObstacleMap:
    """The map in ``path`` (see the module's doc)."""
    top = read_toml(path)
    unknown = set(top) - set(_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown table {sorted(unknown)[0]!r} (known: {', '.join(_KEYS)})")
    rows: dict[str, list[dict[str, float]]] = {}
    for name, (required, optional) in _KEYS.items():
        tables = top.get(name, [])
        if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
            raise ConfigError(f"{path}: {name}: must be an array of tables ([[{name}]])")
        rows[name] = []
        for i, table in enumerate(tables):
            where = f"{name}[{i}]"
            missing = required - set(table)
            if missing:
                raise ConfigError(f"{path}: {where}: missing key {sorted(missing)[0]!r}")
            extra = set(table) - required - optional
            if extra:
                raise ConfigError(f"{path}: {where}: unknown key {sorted(extra)[0]!r}")
            rows[name].append({k: _number(path, f"{where}.{k}", v) for k, v in table.items()})
    outlines = [
        box_outline(b["center_x_m"], b["center_y_m"], b["length_m"], b["width_m"], math.radians(b.get("yaw_deg", 0.0)))
        for b in rows["obstacles"]
    ] + [wall_outline(w["x1_m"], w["y1_m"], w["x2_m"], w["y2_m"], w["thickness_m"]) for w in rows["walls"]]
    return ObstacleMap(tuple((c["x_m"], c["y_m"]) for c in rows["cones"]), tuple(outlines))
