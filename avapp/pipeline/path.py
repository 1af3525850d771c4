"""A route as a dense polyline with cumulative arc length.

Geometry is in one fixed frame (``map`` or ``odom``), metres and radians,
REP 103: x forward along the route start, y left, yaw counter-clockwise.

Segment ``i`` joins vertex ``i`` and ``i + 1``; ``s_i`` is the arc length
of vertex ``i`` (``s_0 = 0``, ``s_{N-1} = length_m``).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

_TWO_PI = 2.0 * math.pi
# A search over at most this many segments runs on Python floats (cheaper than numpy's per-call cost).
_SCALAR_SEARCH_MAX = 96
# The scalar search skips whole blocks of this many segments that cannot hold the closest point:
# each has a bounding circle, ``_BLOCK_SLACK_M`` wider than its vertices need (rounding).
_BLOCK = 8
_BLOCK_SLACK_M = 1e-9


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle into (-pi, pi]."""
    wrapped = math.remainder(angle_rad, _TWO_PI)  # [-pi, pi]
    # remainder() may return exactly -pi; the half-open interval wants +pi.
    return wrapped + _TWO_PI if wrapped <= -math.pi else wrapped


@dataclass(frozen=True, slots=True)
class Projection:
    """Closest point of a path to a query point.

    ``s_m``: arc length of the closest point (m); ``cross_track_error_m``:
    signed distance, positive when the query point is LEFT of the path
    direction (m); ``index``: segment of the closest point; ``heading_rad``:
    tangent of that segment; ``distance_m``: unsigned distance (m);
    ``x_m``, ``y_m``: the closest point itself.
    """

    s_m: float
    cross_track_error_m: float
    index: int
    heading_rad: float
    distance_m: float
    x_m: float
    y_m: float


class Path:
    """Polyline route ``points`` (N, 2), N >= 2, with cumulative arc length.

    Consecutive duplicate vertices are dropped (a zero-length segment has no
    tangent). ``window_m`` is the half-width, in arc length, of the segment
    window searched by :meth:`project` when given a hint; the default
    ``max(1.0, 20 * mean spacing)`` covers several control periods of travel
    at any sampling density while keeping a route that passes near itself
    (a hairpin, a figure of eight) from capturing the projection.
    ``curvature_arc_m`` is the arc over which :meth:`curvature_at`
    differentiates the heading (default ``2 * mean spacing``).
    """

    def __init__(
        self,
        points: npt.ArrayLike,
        *,
        window_m: float | None = None,
        curvature_arc_m: float | None = None,
    ) -> None:
        pts: npt.NDArray[np.float64] = np.array(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"path points must have shape (N, 2), got {pts.shape}")
        if pts.shape[0] < 2:
            raise ValueError(f"a path needs at least 2 points, got {pts.shape[0]}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("path points must be finite")
        step = np.diff(pts, axis=0)
        keep = np.concatenate(([True], np.hypot(step[:, 0], step[:, 1]) > 0.0))
        pts = pts[keep]
        if pts.shape[0] < 2:
            raise ValueError("path has zero length")
        pts.setflags(write=False)
        self._points = pts
        d = np.diff(pts, axis=0)
        seg_len = np.hypot(d[:, 0], d[:, 1])
        s = np.concatenate(([0.0], np.cumsum(seg_len)))
        # Separate contiguous columns: slicing them is cheaper than strided views.
        self._ax = np.ascontiguousarray(pts[:-1, 0])
        self._ay = np.ascontiguousarray(pts[:-1, 1])
        self._dx = np.ascontiguousarray(d[:, 0])
        self._dy = np.ascontiguousarray(d[:, 1])
        self._seg_len2 = seg_len * seg_len
        self._n_seg = int(d.shape[0])
        self._length_m = float(s[-1])
        mean_spacing = self._length_m / self._n_seg
        self._window_m = max(1.0, 20.0 * mean_spacing) if window_m is None else float(window_m)
        if not self._window_m > 0.0:
            raise ValueError(f"window_m must be > 0, got {window_m}")
        self._curv_arc_m = 2.0 * mean_spacing if curvature_arc_m is None else float(curvature_arc_m)
        if not self._curv_arc_m > 0.0:
            raise ValueError(f"curvature_arc_m must be > 0, got {curvature_arc_m}")
        heading = np.arctan2(d[:, 1], d[:, 0])
        # Scalar queries run on Python lists: bisect and float arithmetic on
        # them are several times cheaper than numpy calls on one element.
        self._s: list[float] = s.tolist()
        self._x: list[float] = pts[:, 0].tolist()
        self._y: list[float] = pts[:, 1].tolist()
        self._seg_len: list[float] = seg_len.tolist()
        self._dx_list: list[float] = d[:, 0].tolist()
        self._dy_list: list[float] = d[:, 1].tolist()
        self._seg_len2_list: list[float] = self._seg_len2.tolist()
        # Each block's bounding circle: the box of its vertices (end point included), centre and half diagonal.
        starts = np.arange(0, self._n_seg, _BLOCK)
        low = np.minimum.reduceat(pts[:-1], starts)
        high = np.maximum.reduceat(pts[:-1], starts)
        ends = pts[np.minimum(starts + _BLOCK, self._n_seg)]
        low, high = np.minimum(low, ends), np.maximum(high, ends)
        centre = 0.5 * (low + high)
        self._block_x: list[float] = centre[:, 0].tolist()
        self._block_y: list[float] = centre[:, 1].tolist()
        self._block_r: list[float] = (0.5 * np.hypot(*(high - low).T) + _BLOCK_SLACK_M).tolist()
        self._heading: list[float] = heading.tolist()
        # Unwrapped heading at segment midpoints: interpolating it linearly
        # gives a heading that is exact for a uniformly sampled arc, so the
        # curvature estimate does not depend on where the vertices fall.
        self._mid_s: list[float] = (0.5 * (s[:-1] + s[1:])).tolist()
        self._mid_heading: list[float] = np.unwrap(heading).tolist()

    @property
    def length_m(self) -> float:
        """Total arc length (m)."""
        return self._length_m

    @property
    def points(self) -> npt.NDArray[np.float64]:
        """The vertices (N, 2), read-only."""
        return self._points

    @property
    def n_segments(self) -> int:
        """Number of segments (N - 1)."""
        return self._n_seg

    @property
    def window_m(self) -> float:
        """Half-width of the hinted search window (m of arc length)."""
        return self._window_m

    @property
    def end_xy(self) -> tuple[float, float]:
        """Last vertex (m)."""
        return self._x[-1], self._y[-1]

    def project(self, x_m: float, y_m: float, *, hint_index: int | None = None) -> Projection:
        """Closest point of the path to ``(x_m, y_m)``.

        For each segment ``a + t d``, ``t = clip(((p - a) . d) / |d|^2, 0, 1)``;
        the segment with the smallest ``|p - a - t d|`` wins (the first one on
        ties). The sign of the cross-track error is that of ``d x (p - a)``.
        With ``hint_index`` only segments within ``window_m`` of arc length of
        that segment are searched; without it, all of them.
        """
        if hint_index is None:
            lo, hi = 0, self._n_seg
        else:
            h = min(max(int(hint_index), 0), self._n_seg - 1)
            s = self._s
            lo = max(bisect_right(s, s[h] - self._window_m) - 1, 0)
            hi = min(bisect_right(s, s[h + 1] + self._window_m), self._n_seg)
        if hi - lo <= _SCALAR_SEARCH_MAX:
            i, tk = self._closest_scalar(x_m, y_m, lo, hi, lo if hint_index is None else h)
        else:
            px = x_m - self._ax[lo:hi]
            py = y_m - self._ay[lo:hi]
            dx = self._dx[lo:hi]
            dy = self._dy[lo:hi]
            t = np.clip((px * dx + py * dy) / self._seg_len2[lo:hi], 0.0, 1.0)
            ex = px - t * dx
            ey = py - t * dy
            k = int(np.argmin(ex * ex + ey * ey))
            i = lo + k
            tk = float(t[k])
        dxk = self._x[i + 1] - self._x[i]
        dyk = self._y[i + 1] - self._y[i]
        cx = self._x[i] + tk * dxk
        cy = self._y[i] + tk * dyk
        dist = math.hypot(x_m - cx, y_m - cy)
        cross = dxk * (y_m - self._y[i]) - dyk * (x_m - self._x[i])
        return Projection(
            s_m=self._s[i] + tk * self._seg_len[i],
            cross_track_error_m=math.copysign(dist, cross) if cross != 0.0 else 0.0,
            index=i,
            heading_rad=self._heading[i],
            distance_m=dist,
            x_m=cx,
            y_m=cy,
        )

    def _closest_scalar(self, x_m: float, y_m: float, lo: int, hi: int, near: int) -> tuple[int, float]:
        """The segment in ``[lo, hi)`` closest to the point and its ``t``: the numpy search, one float at a time.

        The same operations in the same order, so the same result to the bit
        (the first segment on ties). The block of ``near`` (the hint) goes
        first; a block whose bounding circle is farther than the best so far
        cannot hold the closest segment, nor one as close, and is skipped.
        """
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            return self._closest_in_order(x_m, y_m, lo, hi)
        first = near // _BLOCK
        best_i, best_t, best_d2 = self._scan(
            x_m, y_m, max(lo, first * _BLOCK), min(hi, (first + 1) * _BLOCK), -1, 0.0, math.inf
        )
        block_x, block_y, block_r, hypot, slack = (
            self._block_x,
            self._block_y,
            self._block_r,
            math.hypot,
            _BLOCK_SLACK_M,
        )
        for block in range(lo // _BLOCK, (hi - 1) // _BLOCK + 1):
            if block == first:
                continue
            gap = hypot(x_m - block_x[block], y_m - block_y[block]) - block_r[block] - slack
            if gap > 0.0 and gap * gap > best_d2:
                continue
            best_i, best_t, best_d2 = self._scan(
                x_m, y_m, max(lo, block * _BLOCK), min(hi, (block + 1) * _BLOCK), best_i, best_t, best_d2
            )
        return best_i, best_t

    def _scan(
        self, x_m: float, y_m: float, lo: int, hi: int, best_i: int, best_t: float, best_d2: float
    ) -> tuple[int, float, float]:
        """Segments ``[lo, hi)`` against the best so far (index -1: none): the least squared distance,
        the lower index on ties. A finite query gives no NaN."""
        xs, ys, dxs, dys, len2s = self._x, self._y, self._dx_list, self._dy_list, self._seg_len2_list
        for i in range(lo, hi):
            px = x_m - xs[i]
            py = y_m - ys[i]
            dx = dxs[i]
            dy = dys[i]
            t = (px * dx + py * dy) / len2s[i]
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            ex = px - t * dx
            ey = py - t * dy
            d2 = ex * ex + ey * ey
            if d2 < best_d2 or best_i < 0 or (d2 == best_d2 and i < best_i):
                best_i, best_t, best_d2 = i, t, d2
        return best_i, best_t, best_d2

    def _closest_in_order(self, x_m: float, y_m: float, lo: int, hi: int) -> tuple[int, float]:
        """Every segment in order, with argmin's rules: the first minimum, or the first NaN if any."""
        xs, ys, dxs, dys, len2s = self._x, self._y, self._dx_list, self._dy_list, self._seg_len2_list
        best_i, best_t, best_d2 = lo, 0.0, math.inf
        for i in range(lo, hi):
            px = x_m - xs[i]
            py = y_m - ys[i]
            dx = dxs[i]
            dy = dys[i]
            t = (px * dx + py * dy) / len2s[i]
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            ex = px - t * dx
            ey = py - t * dy
            d2 = ex * ex + ey * ey
            if d2 < best_d2 or i == lo or (d2 != d2 and best_d2 == best_d2):
                best_i, best_t, best_d2 = i, t, d2
        return best_i, best_t

    def _segment_at(self, s_m: float) -> int:
        return min(max(bisect_right(self._s, s_m) - 1, 0), self._n_seg - 1)

    def point_at(self, s_m: float) -> tuple[float, float]:
        """Point at arc length ``s_m`` (m), clamped to ``[0, length_m]``."""
        s_m = min(max(s_m, 0.0), self._length_m)
        i = self._segment_at(s_m)
        t = (s_m - self._s[i]) / self._seg_len[i]
        x0 = self._x[i]
        y0 = self._y[i]
        return x0 + t * (self._x[i + 1] - x0), y0 + t * (self._y[i + 1] - y0)

    def heading_at(self, s_m: float) -> float:
        """Tangent (rad, in (-pi, pi]) of the segment holding arc length ``s_m`` (clamped)."""
        return self._heading[self._segment_at(min(max(s_m, 0.0), self._length_m))]

    def _smooth_heading(self, s_m: float) -> float:
        ms = self._mid_s
        mh = self._mid_heading
        if s_m <= ms[0]:
            return mh[0]
        if s_m >= ms[-1]:
            return mh[-1]
        j = bisect_right(ms, s_m) - 1
        return mh[j] + (s_m - ms[j]) * (mh[j + 1] - mh[j]) / (ms[j + 1] - ms[j])

    def curvature_at(self, s_m: float) -> float:
        """Signed curvature (1/m, + turning left) at arc length ``s_m``.

        ``kappa = (psi(s + ds/2) - psi(s - ds/2)) / ds`` with ``ds =
        curvature_arc_m`` (shortened at the route ends) and ``psi`` the
        unwrapped heading interpolated between segment midpoints.
        """
        half = 0.5 * self._curv_arc_m
        s0 = min(max(s_m - half, 0.0), self._length_m)
        s1 = min(max(s_m + half, 0.0), self._length_m)
        if s1 <= s0:
            return 0.0
        return (self._smooth_heading(s1) - self._smooth_heading(s0)) / (s1 - s0)
