"""The run plot, ``trajectory.png``: the trajectory over the map and the steering angle over time.

One fixed-size BGR image drawn with OpenCV (no plotting library), so two runs'
plots compare pixel for pixel in layout:

- top: the map in metres, equal aspect, ticks at 1/2/5 x 10^k m steps; the
  route, cones, obstacles and walls, the car's true path, its start (circle)
  and finish (square), each with an arrow along the car's heading there, and
  red crosses where the car touched something;
- bottom: the commanded and the actual steering angle over time (ticks in
  seconds), the vertical range fixed to the vehicle's steering limit (+-10 %)
  so that saturation shows and two plots of the same vehicle compare; the
  limit is drawn as dashed lines labelled in rad and deg;
- a legend beside each panel and the given title on top.

Every input may be empty: no trajectory samples, no cones, no obstacles,
commanded steering all NaN.
"""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]
Color = tuple[int, int, int]

WIDTH, HEIGHT = 1400, 1200
"""Size of every plot, px: the same whatever the data."""

# Panels: (left, top, right, bottom) in px; the right column holds the legends.
_MAP_BOX = (90, 70, 1100, 835)
_STEER_BOX = (90, 915, 1100, 1130)
_LEGEND_X = 1125
_MAP_PAD_PX = 45  # room around the data for markers and direction arrows
_MAP_TICK_PX = 80  # least distance between map ticks
_STEER_MARGIN = 1.1  # steering panel half-height / steering limit

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TICK_SCALE = 0.5
_LABEL_SCALE = 0.55
_TITLE_SCALE = 0.75

# BGR colours.
_BG: Color = (255, 255, 255)
_FRAME: Color = (60, 60, 60)
_GRID: Color = (232, 232, 232)
_TEXT: Color = (30, 30, 30)
_ROUTE: Color = (175, 175, 175)
_TRACK: Color = (200, 90, 20)
_CONE: Color = (0, 140, 255)
_OBSTACLE: Color = (90, 90, 90)
_START: Color = (40, 160, 40)
_FINISH: Color = (150, 30, 150)
_COLLISION: Color = (20, 20, 225)
_STEER_CMD: Color = (60, 170, 60)
_STEER_ACT: Color = (200, 90, 20)
_LIMIT: Color = (40, 40, 200)
_ZERO: Color = (175, 175, 175)


@dataclass(frozen=True)
class PlotData:
    """What one run's plot shows. Map quantities in m in the map frame, angles in rad, times in s.

    ``t_s``, ``x_m``, ``y_m``, ``yaw_rad``, ``steer_cmd_rad`` and ``steer_rad``
    have one sample per control tick, all of the same length T (possibly 0).
    """

    route_xy: FloatArray  # (N, 2)
    cones_xy: FloatArray  # (M, 2) cone centres
    obstacles: list[FloatArray]  # each (K, 2) polygon corners
    walls: list[FloatArray]  # each (2, 2) segment end points
    t_s: FloatArray  # (T,)
    x_m: FloatArray  # (T,) true car pose
    y_m: FloatArray  # (T,)
    yaw_rad: FloatArray  # (T,)
    steer_cmd_rad: FloatArray  # (T,) commanded steering, NaN where there was no command
    steer_rad: FloatArray  # (T,) actual wheel angle
    max_steer_rad: float  # the vehicle's steering limit
    collisions_xy: FloatArray  # (C, 2) where the car touched something
    title: str

    def __post_init__(self) -> None:
        lengths = {
            name: np.size(getattr(self, name))
            for name in ("t_s", "x_m", "y_m", "yaw_rad", "steer_cmd_rad", "steer_rad")
        }
        if len(set(lengths.values())) > 1:
            raise ValueError(f"PlotData: the per-tick series differ in length: {lengths}")


def write_plot(path: pathlib.Path, data: PlotData) -> None:
    """Render ``data`` and write it to ``path`` (PNG, or whatever the suffix names)."""
    if not cv2.imwrite(str(path), render_plot(data)):
        raise OSError(f"could not write the plot to {path}")


def render_plot(data: PlotData) -> Image:
    """The plot as a (HEIGHT, WIDTH, 3) BGR image."""
    canvas: Image = np.full((HEIGHT, WIDTH, 3), _BG, dtype=np.uint8)
    layout = _Layout.of(data)
    _draw_title(canvas, data.title)
    _draw_map(canvas, layout, data)
    _draw_steering(canvas, layout, data)
    return canvas


def pose_xy_at(t_s: FloatArray, x_m: FloatArray, y_m: FloatArray, times_s: FloatArray) -> FloatArray:
    """(C, 2) car positions at ``times_s``, interpolated in the trajectory; e.g. the collision points.

    Empty when the trajectory or ``times_s`` is empty; times outside the
    trajectory take its first or last position.
    """
    times = np.asarray(times_s, dtype=float).reshape(-1)
    t = np.asarray(t_s, dtype=float).reshape(-1)
    if len(t) == 0 or len(times) == 0:
        return np.empty((0, 2))
    out: FloatArray = np.stack([np.interp(times, t, x_m), np.interp(times, t, y_m)], axis=1)
    return out


# --- layout -----------------------------------------------------------------


def _xy(values: npt.ArrayLike) -> FloatArray:
    """Any (n, 2)-like input as a float (n, 2) array with the non-finite rows removed."""
    arr = np.asarray(values, dtype=float).reshape(-1, 2)
    out: FloatArray = arr[np.isfinite(arr).all(axis=1)]
    return out


@dataclass(frozen=True)
class _Layout:
    """Where data lands on the canvas: the map's metre-to-pixel transform and the steering panel's axes."""

    map_lo: FloatArray  # world (x, y) at the map panel's bottom-left corner
    map_scale: float  # px per m, the same on both axes
    t_lo: float
    t_hi: float
    steer_lim: float  # half-height of the steering panel, rad

    @classmethod
    def of(cls, data: PlotData) -> _Layout:
        traj = np.stack([np.asarray(data.x_m, dtype=float), np.asarray(data.y_m, dtype=float)], axis=-1)
        parts = [data.route_xy, traj, data.cones_xy, data.collisions_xy, *data.obstacles, *data.walls]
        pts = np.vstack([_xy(p) for p in parts])
        if len(pts):
            lo, hi = pts.min(axis=0), pts.max(axis=0)
        else:
            lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
        span = np.maximum(hi - lo, 1e-3)
        left, top, right, bottom = _MAP_BOX
        inner = np.array([right - left, bottom - top], dtype=float) - 2 * _MAP_PAD_PX
        scale = float(min(inner / span))
        # Centre the data; the panel then shows more than the data on one axis.
        centre = (lo + hi) / 2
        half_panel_m = np.array([right - left, bottom - top], dtype=float) / 2 / scale
        t = np.asarray(data.t_s, dtype=float)
        t = t[np.isfinite(t)]
        t_lo, t_hi = (float(t.min()), float(t.max())) if len(t) else (0.0, 1.0)
        if t_hi - t_lo < 1e-6:
            t_hi = t_lo + 1.0
        limit = float(data.max_steer_rad)
        if not (math.isfinite(limit) and limit > 0):
            steer = np.concatenate([np.asarray(data.steer_cmd_rad, float), np.asarray(data.steer_rad, float)])
            steer = np.abs(steer[np.isfinite(steer)])
            limit = float(steer.max()) if len(steer) and steer.max() > 0 else 1.0
        return cls(centre - half_panel_m, scale, t_lo, t_hi, _STEER_MARGIN * abs(limit))

    def map_px(self, xy: npt.ArrayLike) -> npt.NDArray[np.int32]:
        """Canvas pixels (col, row) of world points (n, 2) in m."""
        left, _, _, bottom = _MAP_BOX
        px = (np.asarray(xy, dtype=float).reshape(-1, 2) - self.map_lo) * self.map_scale
        out = np.empty_like(px)
        out[:, 0] = left + px[:, 0]
        out[:, 1] = bottom - px[:, 1]  # image rows grow downwards
        return _to_int(out)

    def map_view_m(self) -> tuple[FloatArray, FloatArray]:
        """World (x, y) at the map panel's bottom-left and top-right corners."""
        left, top, right, bottom = _MAP_BOX
        size = np.array([right - left, bottom - top], dtype=float) / self.map_scale
        return self.map_lo, self.map_lo + size

    def time_col(self, t_s: npt.ArrayLike) -> FloatArray:
        left, _, right, _ = _STEER_BOX
        out: FloatArray = left + (np.asarray(t_s, dtype=float) - self.t_lo) / (self.t_hi - self.t_lo) * (right - left)
        return out

    def steer_row(self, angle_rad: npt.ArrayLike) -> FloatArray:
        _, top, _, bottom = _STEER_BOX
        mid = (top + bottom) / 2
        out: FloatArray = mid - np.asarray(angle_rad, dtype=float) / self.steer_lim * (bottom - top) / 2
        return out


def _to_int(px: npt.ArrayLike) -> npt.NDArray[np.int32]:
    # Far-off points (a commanded angle far past the panel) stay in int32 range; drawing clips them.
    out: npt.NDArray[np.int32] = np.round(np.clip(np.nan_to_num(px), -20_000, 20_000)).astype(np.int32)
    return out


def nice_step(target: float) -> float:
    """The smallest of 1, 2, 5 x 10^k that is >= ``target`` (> 0)."""
    target = max(float(target), 1e-9)
    exponent = math.floor(math.log10(target))
    for mantissa in (1, 2, 5, 10):
        step = mantissa * 10.0**exponent
        if step >= target * (1 - 1e-9):
            return float(step)
    return float(10.0 ** (exponent + 1))


def _ticks(lo: float, hi: float, step: float) -> tuple[FloatArray, int]:
    """The multiples of ``step`` within [lo, hi] and the decimals that print them."""
    first = math.ceil(lo / step - 1e-9)
    last = math.floor(hi / step + 1e-9)
    values: FloatArray = np.arange(first, last + 1, dtype=float) * step
    values[np.abs(values) < step * 1e-9] = 0.0  # no "-0"
    decimals = max(0, -math.floor(math.log10(step) + 1e-9))
    return values, decimals


# --- drawing ------------------------------------------------------------------


def _text(
    img: Image,
    text: str,
    org: tuple[int, int],
    scale: float = _TICK_SCALE,
    color: Color = _TEXT,
    *,
    thickness: int = 1,
    align: str = "left",
) -> None:
    """Text with its baseline at ``org``; ``align`` left/centre/right moves it about ``org``'s column."""
    (w, _), _ = cv2.getTextSize(text, _FONT, scale, thickness)
    x = org[0] - (w if align == "right" else w // 2 if align == "centre" else 0)
    cv2.putText(img, text, (x, org[1]), _FONT, scale, color, thickness, cv2.LINE_AA)


def _draw_title(canvas: Image, title: str) -> None:
    scale = _TITLE_SCALE
    (w, _), _ = cv2.getTextSize(title, _FONT, scale, 2)
    room = WIDTH - 2 * 20
    if w > room:  # a long title shrinks rather than runs off the image
        scale *= room / w
    _text(canvas, title, (20, 34), scale, thickness=2)


def _finite_runs(pts: npt.NDArray[np.int32], finite: npt.NDArray[np.bool_]) -> list[npt.NDArray[np.int32]]:
    """The runs of consecutive finite points, each as a polyline (gaps where a value is missing)."""
    if not finite.any():
        return []
    if finite.all():
        return [pts]
    edges = np.flatnonzero(np.diff(np.concatenate(([0], finite.astype(np.int8), [0]))))
    return [pts[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _polyline(img: Image, pts: npt.NDArray[np.int32], finite: npt.NDArray[np.bool_], color: Color, width: int) -> None:
    runs = _finite_runs(pts, finite)
    lines = [run for run in runs if len(run) > 1]
    if lines:
        cv2.polylines(img, lines, False, color, width, cv2.LINE_AA)
    for run in runs:
        if len(run) == 1:
            cv2.circle(img, (int(run[0, 0]), int(run[0, 1])), max(1, width // 2), color, -1, cv2.LINE_AA)


def _cross(img: Image, x: int, y: int, color: Color, size: int = 9, thickness: int = 3) -> None:
    cv2.line(img, (x - size, y - size), (x + size, y + size), color, thickness, cv2.LINE_AA)
    cv2.line(img, (x - size, y + size), (x + size, y - size), color, thickness, cv2.LINE_AA)


def _start_marker(img: Image, x: int, y: int) -> None:
    cv2.circle(img, (x, y), 9, _START, -1, cv2.LINE_AA)
    cv2.circle(img, (x, y), 9, _BG, 2, cv2.LINE_AA)


def _finish_marker(img: Image, x: int, y: int) -> None:
    cv2.rectangle(img, (x - 10, y - 10), (x + 10, y + 10), _FINISH, -1)
    cv2.rectangle(img, (x - 10, y - 10), (x + 10, y + 10), _BG, 1)


def _heading_arrow(img: Image, x: int, y: int, yaw_rad: float, color: Color, length_px: int = 42) -> None:
    if not math.isfinite(yaw_rad):
        return
    tip = (round(x + length_px * math.cos(yaw_rad)), round(y - length_px * math.sin(yaw_rad)))
    cv2.arrowedLine(img, (x, y), tip, color, 3, cv2.LINE_AA, tipLength=0.35)


def _dashed_hline(img: Image, x0: int, x1: int, y: int, color: Color, dash: int = 14, gap: int = 8) -> None:
    for x in range(x0, x1, dash + gap):
        cv2.line(img, (x, y), (min(x + dash, x1), y), color, 2)


def _legend(canvas: Image, top: int, entries: list[tuple[str, str, Color]]) -> int:
    """Legend entries (symbol kind, label, colour) from row ``top``; returns the row below the box."""
    row_h, x = 26, _LEGEND_X
    box_w = WIDTH - 15 - x
    bottom = top + 12 + row_h * len(entries)
    cv2.rectangle(canvas, (x, top), (x + box_w, bottom), _GRID, -1)
    cv2.rectangle(canvas, (x, top), (x + box_w, bottom), _FRAME, 1)
    for i, (kind, label, color) in enumerate(entries):
        cy = top + 6 + row_h * i + row_h // 2
        sx = x + 24  # the symbol's centre
        if kind == "thin":
            cv2.line(canvas, (sx - 14, cy), (sx + 14, cy), color, 1, cv2.LINE_AA)
        elif kind == "line":
            cv2.line(canvas, (sx - 14, cy), (sx + 14, cy), color, 2, cv2.LINE_AA)
        elif kind == "thick":
            cv2.line(canvas, (sx - 14, cy), (sx + 14, cy), color, 6, cv2.LINE_AA)
        elif kind == "dashed":
            _dashed_hline(canvas, sx - 15, sx + 15, cy, color, dash=8, gap=5)
        elif kind == "dot":
            cv2.circle(canvas, (sx, cy), 5, color, -1, cv2.LINE_AA)
        elif kind == "fill":
            cv2.rectangle(canvas, (sx - 10, cy - 7), (sx + 10, cy + 7), color, -1)
        elif kind == "start":
            _start_marker(canvas, sx, cy)
        elif kind == "finish":
            _finish_marker(canvas, sx, cy)
        elif kind == "cross":
            _cross(canvas, sx, cy, color, size=7)
        _text(canvas, label, (x + 48, cy + 6), _LABEL_SCALE)
    return bottom


def _draw_map(canvas: Image, layout: _Layout, data: PlotData) -> None:
    left, top, right, bottom = _MAP_BOX
    view_lo, view_hi = layout.map_view_m()
    step = nice_step(_MAP_TICK_PX / layout.map_scale)  # one step on both axes: equal aspect
    x_ticks, decimals = _ticks(float(view_lo[0]), float(view_hi[0]), step)
    y_ticks, _ = _ticks(float(view_lo[1]), float(view_hi[1]), step)
    cols = layout.map_px(np.stack([x_ticks, np.zeros_like(x_ticks)], axis=1))[:, 0]
    rows = layout.map_px(np.stack([np.zeros_like(y_ticks), y_ticks], axis=1))[:, 1]

    panel = canvas[top : bottom + 1, left : right + 1]  # a view: drawing in it clips at the frame
    origin = np.array([left, top], dtype=np.int32)

    def px(xy: npt.ArrayLike) -> npt.NDArray[np.int32]:
        return layout.map_px(xy) - origin

    for c in cols:
        cv2.line(panel, (int(c) - left, 0), (int(c) - left, bottom - top), _GRID, 1)
    for r in rows:
        cv2.line(panel, (0, int(r) - top), (right - left, int(r) - top), _GRID, 1)
    for poly in data.obstacles:
        corners = _xy(poly)
        if len(corners) >= 3:
            cv2.fillPoly(panel, [px(corners)], _OBSTACLE, cv2.LINE_AA)
    for segment in data.walls:
        ends = _xy(segment)
        if len(ends) >= 2:
            cv2.polylines(panel, [px(ends)], False, _OBSTACLE, 4, cv2.LINE_AA)
    route = _xy(data.route_xy)
    if len(route):
        _polyline(panel, px(route), np.ones(len(route), dtype=bool), _ROUTE, 7)
    for x, y in px(_xy(data.cones_xy)):
        cv2.circle(panel, (int(x), int(y)), 5, _CONE, -1, cv2.LINE_AA)

    xs, ys = np.asarray(data.x_m, dtype=float), np.asarray(data.y_m, dtype=float)
    yaw = np.asarray(data.yaw_rad, dtype=float)
    finite = np.isfinite(xs) & np.isfinite(ys)
    track = px(np.stack([xs, ys], axis=-1))
    _polyline(panel, track, finite, _TRACK, 2)
    valid = np.flatnonzero(finite)
    if len(valid):
        first, last = int(valid[0]), int(valid[-1])
        _heading_arrow(panel, int(track[last, 0]), int(track[last, 1]), float(yaw[last]), _FINISH)
        _heading_arrow(panel, int(track[first, 0]), int(track[first, 1]), float(yaw[first]), _START)
        # The start over the finish: where they coincide (one sample) the square's corners still show.
        _finish_marker(panel, int(track[last, 0]), int(track[last, 1]))
        _start_marker(panel, int(track[first, 0]), int(track[first, 1]))
    collisions = _xy(data.collisions_xy)
    for x, y in px(collisions):
        _cross(panel, int(x), int(y), _COLLISION)
    cv2.rectangle(canvas, (left, top), (right, bottom), _FRAME, 1)

    for value, c in zip(x_ticks, cols, strict=True):
        cv2.line(canvas, (int(c), bottom), (int(c), bottom + 6), _FRAME, 1)
        _text(canvas, f"{value:.{decimals}f}", (int(c), bottom + 24), align="centre")
    for value, r in zip(y_ticks, rows, strict=True):
        cv2.line(canvas, (left - 6, int(r)), (left, int(r)), _FRAME, 1)
        _text(canvas, f"{value:.{decimals}f}", (left - 10, int(r) + 6), align="right")
    _text(canvas, "x [m]", ((left + right) // 2, bottom + 48), _LABEL_SCALE, align="centre")
    _text(canvas, "y [m]", (left, top - 10), _LABEL_SCALE, align="centre")

    n_cones, n_coll = len(_xy(data.cones_xy)), len(collisions)
    _legend(
        canvas,
        top,
        [
            ("thick", "route", _ROUTE),
            ("line", "car (true path)", _TRACK),
            ("start", "start, heading", _START),
            ("finish", "finish, heading", _FINISH),
            ("dot", f"cones ({n_cones})", _CONE),
            ("fill", "obstacles, walls", _OBSTACLE),
            ("cross", f"collisions ({n_coll})", _COLLISION),
        ],
    )


def _draw_steering(canvas: Image, layout: _Layout, data: PlotData) -> None:
    left, top, right, bottom = _STEER_BOX
    limit = layout.steer_lim / _STEER_MARGIN
    _text(canvas, "steering angle delta [rad], + = left", (left, top - 12), _LABEL_SCALE)

    t_ticks, t_dec = _ticks(layout.t_lo, layout.t_hi, nice_step((layout.t_hi - layout.t_lo) / 12))
    s_ticks, s_dec = _ticks(-layout.steer_lim, layout.steer_lim, nice_step(layout.steer_lim / 4))
    cols = layout.time_col(t_ticks)
    rows = layout.steer_row(s_ticks)
    panel = canvas[top : bottom + 1, left : right + 1]
    for c in cols:
        cv2.line(panel, (round(c) - left, 0), (round(c) - left, bottom - top), _GRID, 1)
    for r in rows:
        cv2.line(panel, (0, round(r) - top), (right - left, round(r) - top), _GRID, 1)
    zero = round(float(layout.steer_row(0.0)))
    cv2.line(canvas, (left, zero), (right, zero), _ZERO, 1)
    limit_rows = [round(float(layout.steer_row(sign * limit))) for sign in (1.0, -1.0)]
    for r in limit_rows:
        _dashed_hline(canvas, left, right, r, _LIMIT)

    t = np.asarray(data.t_s, dtype=float)
    if len(t):
        cols_t = layout.time_col(t)
        # The smooth actual angle over the commanded one, whose chatter then shows as a fringe.
        for series, color, width in ((data.steer_cmd_rad, _STEER_CMD, 1), (data.steer_rad, _STEER_ACT, 2)):
            values = np.asarray(series, dtype=float)
            finite = np.isfinite(values) & np.isfinite(t)
            pts = _to_int(np.stack([cols_t - left, layout.steer_row(np.nan_to_num(values)) - top], axis=1))
            _polyline(panel, pts, finite, color, width)
    else:
        _text(canvas, "no samples", ((left + right) // 2, zero - 10), _LABEL_SCALE, align="centre")
    cv2.rectangle(canvas, (left, top), (right, bottom), _FRAME, 1)

    for value, c in zip(t_ticks, cols, strict=True):
        cv2.line(canvas, (round(c), bottom), (round(c), bottom + 6), _FRAME, 1)
        _text(canvas, f"{value:.{t_dec}f}", (round(c), bottom + 24), align="centre")
    for value, r in zip(s_ticks, rows, strict=True):
        cv2.line(canvas, (left - 6, round(r)), (left, round(r)), _FRAME, 1)
        _text(canvas, f"{value:+.{s_dec}f}" if value else "0", (left - 10, round(r) + 6), align="right")
    _text(canvas, "time t [s]", ((left + right) // 2, bottom + 48), _LABEL_SCALE, align="centre")

    deg = math.degrees(limit)
    for sign, r in zip(("+", "-"), limit_rows, strict=True):
        _text(canvas, f"{sign}{limit:.3f} rad = {sign}{deg:.1f} deg", (right + 12, r + 6), _TICK_SCALE, _LIMIT)
    legend_h = 12 + 26 * 3
    _legend(
        canvas,
        (top + bottom - legend_h) // 2,
        [
            ("thin", "commanded", _STEER_CMD),
            ("line", "actual (wheel)", _STEER_ACT),
            ("dashed", "steering limit", _LIMIT),
        ],
    )


# --- charts: the report's figures, several runs overlaid ----------------------

CHART_WIDTH = 1400
"""Width of every chart, px (its height follows its panels)."""

_CHART_LEFT, _CHART_RIGHT = 90, 1100
_PANEL_H, _PANEL_GAP, _CHART_TOP = 260, 90, 70

# One colour per run or grid value, in order (BGR), distinct and readable on white.
PALETTE: tuple[Color, ...] = (
    (200, 90, 20),
    (40, 40, 210),
    (40, 150, 40),
    (160, 40, 160),
    (0, 140, 255),
    (120, 120, 0),
    (90, 90, 90),
    (200, 160, 0),
)


def palette(i: int) -> Color:
    return PALETTE[i % len(PALETTE)]


@dataclass(frozen=True)
class Series:
    """One line of a panel: ``y`` over ``x`` (NaN leaves a gap)."""

    label: str
    x: FloatArray
    y: FloatArray
    color: Color
    width: int = 2
    style: str = "line"  # "line", "dashed" (drawn as a thin line with a dashed legend), "dots"


@dataclass(frozen=True)
class Band:
    """A shaded stretch of the x axis (a curve of the route), with a short label at its top."""

    x0: float
    x1: float
    label: str
    color: Color = (235, 225, 205)


@dataclass(frozen=True)
class Panel:
    """One chart panel: series, shaded bands, dashed horizontal lines, and a fixed y range if given."""

    y_label: str
    series: tuple[Series, ...] = ()
    bands: tuple[Band, ...] = ()
    hlines: tuple[tuple[float, str], ...] = ()  # (y, label) dashed, e.g. the steering limit
    y_range: tuple[float, float] | None = None
    # Discrete rows instead of a y axis: row labels top to bottom; each series' y is its row index.
    rows: tuple[str, ...] = ()
    x_label: str = ""  # its own x axis (range and label); "" = the chart's shared one


def render_chart(title: str, panels: list[Panel], x_label: str = "time t [s]") -> Image:
    """Stacked panels over one shared x axis, a legend beside each; every input may be empty."""
    height = _CHART_TOP + len(panels) * (_PANEL_H + _PANEL_GAP) + 10
    canvas: Image = np.full((height, CHART_WIDTH, 3), _BG, dtype=np.uint8)
    _draw_chart_title(canvas, title)
    shared = _x_range([p for p in panels if not p.x_label])
    for i, panel in enumerate(panels):
        top = _CHART_TOP + i * (_PANEL_H + _PANEL_GAP)
        x_lo, x_hi = _x_range([panel]) if panel.x_label else shared
        box = (_CHART_LEFT, top, _CHART_RIGHT, top + _PANEL_H)
        _draw_panel(canvas, panel, box, x_lo, x_hi, panel.x_label or x_label)
    return canvas


def _x_range(panels: list[Panel]) -> tuple[float, float]:
    xs = [np.asarray(s.x, float) for p in panels for s in p.series]
    xs += [np.array([b.x0, b.x1]) for p in panels for b in p.bands]
    finite = np.concatenate([x[np.isfinite(x)] for x in xs]) if xs else np.zeros(0)
    x_lo, x_hi = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)
    if x_hi - x_lo < 1e-9:
        x_hi = x_lo + 1.0
    return x_lo, x_hi


def write_image(path: pathlib.Path, image: Image) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write the image to {path}")


def _draw_chart_title(canvas: Image, title: str) -> None:
    scale = _TITLE_SCALE
    (w, _), _ = cv2.getTextSize(title, _FONT, scale, 2)
    room = canvas.shape[1] - 40
    if w > room:
        scale *= room / w
    _text(canvas, title, (20, 34), scale, thickness=2)


def _draw_panel(
    canvas: Image, panel: Panel, box: tuple[int, int, int, int], x_lo: float, x_hi: float, x_label: str
) -> None:
    left, top, right, bottom = box
    if panel.rows:
        y_lo, y_hi = -0.5, len(panel.rows) - 0.5
    elif panel.y_range is not None:
        y_lo, y_hi = panel.y_range
    else:
        ys = [np.asarray(s.y, float) for s in panel.series] + [np.array([y for y, _ in panel.hlines])]
        finite = np.concatenate([y[np.isfinite(y)] for y in ys]) if ys else np.zeros(0)
        y_lo, y_hi = (float(finite.min()), float(finite.max())) if len(finite) else (-1.0, 1.0)
        pad = 0.08 * max(y_hi - y_lo, 1e-6)
        y_lo, y_hi = y_lo - pad, y_hi + pad
    if y_hi - y_lo < 1e-9:
        y_lo, y_hi = y_lo - 1.0, y_hi + 1.0

    def col(x: npt.ArrayLike) -> FloatArray:
        out: FloatArray = left + (np.asarray(x, float) - x_lo) / (x_hi - x_lo) * (right - left)
        return out

    def row(y: npt.ArrayLike) -> FloatArray:
        if panel.rows:  # row 0 at the top
            out: FloatArray = top + (np.asarray(y, float) - y_lo) / (y_hi - y_lo) * (bottom - top)
            return out
        out = bottom - (np.asarray(y, float) - y_lo) / (y_hi - y_lo) * (bottom - top)
        return out

    _text(canvas, panel.y_label, (left, top - 12), _LABEL_SCALE)
    for band in panel.bands:
        c0, c1 = (round(float(c)) for c in col([band.x0, band.x1]))
        c0, c1 = max(c0, left), min(c1, right)
        if c1 > c0:
            cv2.rectangle(canvas, (c0, top + 1), (c1, bottom - 1), band.color, -1)
            _text(canvas, band.label, ((c0 + c1) // 2, top + 18), _TICK_SCALE, (120, 100, 60), align="centre")
    x_ticks, x_dec = _ticks(x_lo, x_hi, nice_step((x_hi - x_lo) / 12))
    for c in col(x_ticks):
        cv2.line(canvas, (round(c), top), (round(c), bottom), _GRID, 1)
    if panel.rows:
        for i, name in enumerate(panel.rows):
            r = round(float(row(i)))
            cv2.line(canvas, (left, r), (right, r), _GRID, 1)
            _text(canvas, name, (left + 6, r - 9), _TICK_SCALE)  # inside: reason codes are long
    else:
        y_ticks, y_dec = _ticks(y_lo, y_hi, nice_step((y_hi - y_lo) / 5))
        for value, r in zip(y_ticks, row(y_ticks), strict=True):
            cv2.line(canvas, (left, round(r)), (right, round(r)), _GRID, 1)
            cv2.line(canvas, (left - 6, round(r)), (left, round(r)), _FRAME, 1)
            _text(canvas, f"{value:.{y_dec}f}" if value else "0", (left - 10, round(r) + 6), align="right")
        if y_lo < 0.0 < y_hi:
            zero = round(float(row(0.0)))
            cv2.line(canvas, (left, zero), (right, zero), _ZERO, 1)
    for value, label in panel.hlines:
        r = round(float(row(value)))
        if top <= r <= bottom:
            _dashed_hline(canvas, left, right, r, _LIMIT)
            below = r + 20 if r < (top + bottom) / 2 else r - 8  # inside the panel: the legend is to the right
            _text(canvas, label, (right - 8, below), _TICK_SCALE, _LIMIT, align="right")
    plot = canvas[top : bottom + 1, left : right + 1]
    for s in panel.series:
        x, y = np.asarray(s.x, float), np.asarray(s.y, float)
        n = min(len(x), len(y))
        x, y = x[:n], y[:n]
        ok = np.isfinite(x) & np.isfinite(y)
        pts = _to_int(np.stack([col(np.nan_to_num(x)) - left, row(np.nan_to_num(y)) - top], axis=1))
        if s.style == "dots":
            for px, py in pts[ok]:
                cv2.rectangle(plot, (int(px), int(py) - 5), (int(px) + 1, int(py) + 5), s.color, -1)
        else:
            _polyline(plot, pts, ok, s.color, 1 if s.style == "dashed" else s.width)
    cv2.rectangle(canvas, (left, top), (right, bottom), _FRAME, 1)
    for value, c in zip(x_ticks, col(x_ticks), strict=True):
        cv2.line(canvas, (round(c), bottom), (round(c), bottom + 6), _FRAME, 1)
        _text(canvas, f"{value:.{x_dec}f}", (round(c), bottom + 22), align="centre")
    _text(canvas, x_label, ((left + right) // 2, bottom + 44), _LABEL_SCALE, align="centre")
    entries: list[tuple[str, str, Color]] = []
    seen: set[str] = set()
    for s in panel.series:
        if s.label and s.label not in seen:
            seen.add(s.label)
            kind = "thin" if s.style == "dashed" else "fill" if s.style == "dots" else "line"
            entries.append((kind, s.label, s.color))
    if entries:
        _legend(canvas, top, entries[:9])


def render_tracks(
    title: str,
    route_xy: FloatArray,
    cones_xy: FloatArray,
    tracks: list[tuple[str, FloatArray, FloatArray, Color]],
) -> Image:
    """The route, the cones and several runs' paths on one map (equal aspect), a legend beside it."""
    canvas: Image = np.full((HEIGHT - 300, WIDTH, 3), _BG, dtype=np.uint8)
    _draw_chart_title(canvas, title)
    left, top, right, bottom = _MAP_BOX
    parts = [_xy(route_xy), _xy(cones_xy)] + [_xy(np.stack([x, y], axis=-1)) for _, x, y, _ in tracks]
    pts = np.vstack(parts) if parts else np.zeros((0, 2))
    lo, hi = (pts.min(axis=0), pts.max(axis=0)) if len(pts) else (np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    span = np.maximum(hi - lo, 1e-3)
    inner = np.array([right - left, bottom - top], dtype=float) - 2 * _MAP_PAD_PX
    scale = float(min(inner / span))
    origin = (lo + hi) / 2 - np.array([right - left, bottom - top], dtype=float) / 2 / scale

    def px(xy: npt.ArrayLike) -> npt.NDArray[np.int32]:
        p = (np.asarray(xy, dtype=float).reshape(-1, 2) - origin) * scale
        return _to_int(np.stack([left + p[:, 0], bottom - p[:, 1]], axis=1))

    view_hi = origin + np.array([right - left, bottom - top], dtype=float) / scale
    step = nice_step(_MAP_TICK_PX / scale)
    for axis in (0, 1):
        ticks, dec = _ticks(float(origin[axis]), float(view_hi[axis]), step)
        for value in ticks:
            a = px([[value, origin[1]]])[0] if axis == 0 else px([[origin[0], value]])[0]
            if axis == 0:
                cv2.line(canvas, (int(a[0]), top), (int(a[0]), bottom), _GRID, 1)
                _text(canvas, f"{value:.{dec}f}", (int(a[0]), bottom + 22), align="centre")
            else:
                cv2.line(canvas, (left, int(a[1])), (right, int(a[1])), _GRID, 1)
                _text(canvas, f"{value:.{dec}f}", (left - 10, int(a[1]) + 6), align="right")
    _text(canvas, "x [m]", ((left + right) // 2, bottom + 46), _LABEL_SCALE, align="centre")
    _text(canvas, "y [m]", (left, top - 12), _LABEL_SCALE)
    route = _xy(route_xy)
    if len(route) > 1:
        cv2.polylines(canvas, [px(route)], False, _ROUTE, 6, cv2.LINE_AA)
    for c in px(_xy(cones_xy)):
        cv2.circle(canvas, (int(c[0]), int(c[1])), 4, _CONE, -1, cv2.LINE_AA)
    entries: list[tuple[str, str, Color]] = [("thick", "route", _ROUTE)]
    if len(_xy(cones_xy)):
        entries.append(("dot", "cones", _CONE))
    for label, x, y, color in tracks:
        xy = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=-1)
        ok = np.isfinite(xy).all(axis=1)
        _polyline(canvas, px(np.nan_to_num(xy)), ok, color, 2)
        if ok.any():
            s = px(xy[ok][:1])[0]
            _start_marker(canvas, int(s[0]), int(s[1]))
        entries.append(("line", label, color))
    cv2.rectangle(canvas, (left, top), (right, bottom), _FRAME, 1)
    _legend(canvas, top, entries[:12])
    return canvas
