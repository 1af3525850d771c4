"""Stereo depth for what is not a cone: rectified pairs, semi-global matching, the floor removed,
obstacles with footprints and heights, tracked, on ``obstacles``.

Per pair and frame (``StereoObstacles.process``):

1. **Rectify** both eyes to ``width_px`` x ``height_px`` (``avapp.pipeline.stereo_rectify``;
   the maps are computed once).
2. **Match** with OpenCV's semi-global matcher (``cv2.StereoSGBM``, 3-way mode) on grey
   images. Its parameters follow from the rectified focal length f (px), the baseline B
   (m) and the depth range of the 1:10 car (``sgbm_parameters``):

   - ``numDisparities = 16 ceil(f B / (16 min_depth_m))``: the nearest depth still matched
     (f = 160 px, B = 0.06 m, 0.15 m, the nearest floor a 10-degree-down eye 0.15 m high sees
     at the bottom of a 74-degree-high view: 64);
   - farther than ``max_depth_m`` (disparity below ``f B / max_depth_m``) is dropped;
   - ``blockSize = b``, the odd block side of ``block_size_px``; ``P1 = 8 cn b^2`` and
     ``P2 = 32 cn b^2`` (cn = 1 channel), the smoothness penalties of OpenCV's stereo
     sample, which scale with the block's area;
   - left-right consistency: ``disp12MaxDiff = lr_max_diff_px`` (a pixel whose match back
     from the right image lands farther away is invalid); ``uniquenessRatio``;
   - speckle filtering: connected regions smaller than ``speckle_window_px`` pixels whose
     disparity varies by more than ``speckle_range_px`` are invalid;
   - a texture threshold (SGBM has none): a block whose mean |Sobel dx| is below
     ``min_texture`` is not matched.

   The WLS filter (``cv2.ximgproc``) is not used: it needs opencv-contrib, and the car and
   the tests run opencv-python-headless.
3. **Points**: ``Z = f B / d`` along each rectified pixel's ray, into base_link through
   the left eye's pose (``T_base_camera``) and the rectifying rotation ``R1``.
4. **Floor**: a plane fitted by RANSAC to the points of the near field
   (``floor_range_m`` around the car, within ``floor_search_m`` of z = 0), refined by least
   squares on its inliers, so the car's pitch and roll are measured, not assumed. A fit that
   fails (too few inliers, tilted beyond ``floor_max_tilt_deg``) keeps the last good plane.
5. **Obstacles**: points between ``min_height_m`` and ``max_height_m`` above the plane, within
   ``max_range_m``, binned on a ``cell_m`` grid; occupied cells (``min_cell_points``) joined
   8-connected; each group of at least ``min_cluster_points`` points (that many times
   (1 m / range)^2 nearer than 1 m: the same solid angle) is an obstacle with the
   95th percentile of its heights and a circle: stereo sees near faces only, so across the
   line of sight the cells give the width, along it the near edge, the object is taken as
   deep as it is wide (or as seen, if deeper), and the circle is the one around that
   rectangle. A group whose smallest enclosing circle exceeds ``max_radius_m`` (a wall) is
   cut into pieces of about that radius, so that a wall is a row of circles, not one huge one.
6. **Cones are not counted twice**: a small obstacle (radius up to ``cone_radius_m``) with a
   cone of ``cones`` inside its circle (or within ``cone_match_m`` of it) is dropped: the
   detector reports it. (A small box right at a cone goes with it.)
7. **Tracks**: each obstacle is matched to the nearest track predicted by the car's motion
   (``vehicle_state``: its pose at the frames' capture, else its speed and yaw rate) within
   ``track_gate_m``; it keeps the track's id. A track is published once seen in
   ``confirm_cycles`` cycles (a one-frame mismatch at an occluding edge is not an obstacle).
8. **Memory** (``ObstacleMemory``): the obstacles' points within ``memory_range_m`` mark
   cells in the frame of the pose estimate, published (untracked, ``track_id`` -1) until
   stereo sees through them: an obstacle the car has stopped at is nearer than the matcher
   sees, or between two pairs' views, and must not vanish for the watchdog. The watchdog
   keeps only a message's obstacles, so what it must still know is in every message.

SGBM spreads over every core OpenCV has; beside the 100 Hz loop that lengthened the control
period (a 100 Hz task beside the cycles: p99 lateness 1.2 -> 11 ms on 2 cores), so the node
leaves a core free (``opencv_threads``, process-wide while it runs); ``benchmarks/stereo.py``
measures the app's own control ticks with the node working and idle in one run.

The node (``StereoNode``) reads the cameras' latest frames (the side-by-side JPEG
``camera_<name>`` topics, decoded grey, at half size when the eyes are at least twice the
matching size), works in an executor at ``rate_hz``, and publishes one ``ObstacleList``
stamped with the frames' capture time: when done, or no sooner than ``min_latency_s``
after the capture (a lock-step simulation's stand-in for the time the work takes on the car).
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.camera import Rig, invert_pose, load_rig
from avapp.configload import Settings, invalid, setting
from avapp.messages import CompressedImage, ConeDetections, Obstacle, ObstacleList, VehicleState
from avapp.pipeline.stereo_rectify import Rectifier, load_pair_calibration
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import CONES, EVENTS, OBSTACLES, VEHICLE_STATE, TopicSpec

if TYPE_CHECKING:
    from avapp.drivers.nodes import Devices
    from avapp.pipeline.nodes import BuildContext

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, kw_only=True)
class StereoConfig(Settings):
    enabled: bool = setting(False, help="stereo obstacles from the cameras' pairs (needs the cameras)")
    rig: str = setting("vehicle", help="camera rig with the pairs' stereo files; \"vehicle\" = the vehicle's rig")
    rate_hz: float = setting(10.0, unit="Hz", above=0.0, max=60.0, help="stereo cycles per second (all pairs)")
    min_latency_s: float = setting(
        0.0,
        unit="s",
        min=0.0,
        max=2.0,
        help="a cycle's obstacles are published no sooner than this after its frames' capture (at the node's next"
        " tick after that): the lock-step simulator counts no computing time, so a run there gets the car's capture"
        " to result time this way (camera latency plus a cycle's work, benchmarks/stereo.py); 0: when done",
    )
    width_px: int = setting(320, unit="px", min=32, max=2048, help="width of the rectified images matched")
    height_px: int = setting(240, unit="px", min=32, max=2048, help="height of the rectified images matched")
    fov_deg: float = setting(90.0, unit="deg", above=10.0, below=170.0, help="horizontal field of the rectified view")
    min_depth_m: float = setting(
        0.15, unit="m", above=0.0, help="nearest depth matched (sets numDisparities): the nearest floor in view"
    )
    max_depth_m: float = setting(2.5, unit="m", above=0.0, help="farthest depth kept (disparity f B / this)")
    block_size_px: int = setting(5, unit="px", min=1, max=21, help="matching block side (odd; P1, P2 follow)")
    uniqueness_pct: int = setting(10, unit="1", min=0, max=100, help="best match this % better than the next")
    lr_max_diff_px: int = setting(1, unit="px", min=0, max=16, help="left-right check: largest disagreement")
    speckle_window_px: int = setting(60, unit="px", min=0, help="disparity blobs smaller than this are dropped")
    speckle_range_px: int = setting(2, unit="px", min=0, max=16, help="disparity spread within one blob")
    min_texture: float = setting(
        6.0, unit="DN", min=0.0, help="blocks with a mean |Sobel dx| below this are not matched (plain wall, sky)"
    )
    floor_range_m: float = setting(1.2, unit="m", above=0.0, help="near field the floor plane is fitted on")
    floor_search_m: float = setting(0.06, unit="m", above=0.0, help="floor candidates within this of z = 0")
    floor_tolerance_m: float = setting(0.008, unit="m", above=0.0, help="RANSAC inlier distance from the plane")
    floor_max_tilt_deg: float = setting(8.0, unit="deg", above=0.0, max=45.0, help="largest floor tilt accepted")
    min_height_m: float = setting(0.03, unit="m", above=0.0, help="points lower than this above the floor are floor")
    max_height_m: float = setting(
        0.35, unit="m", above=0.0, help="points higher than this pass over the car (0.2 m high with its cameras)"
    )
    max_range_m: float = setting(2.5, unit="m", above=0.0, help="obstacles up to this far from base_link")
    cell_m: float = setting(0.03, unit="m", above=0.0, help="grid cell of the clustering")
    min_cell_points: int = setting(3, unit="1", min=1, help="points that make a cell occupied")
    min_cluster_points: int = setting(
        25, unit="1", min=1, help="points that make an obstacle at 1 m and beyond; x (1 m / range)^2 nearer"
    )
    max_radius_m: float = setting(0.25, unit="m", above=0.0, help="larger groups (walls) are cut into pieces")
    cone_radius_m: float = setting(0.12, unit="m", above=0.0, help="obstacles this small may be cones")
    cone_match_m: float = setting(
        0.03, unit="m", min=0.0, help="such an obstacle with a cone this near its circle is one"
    )
    track_gate_m: float = setting(0.20, unit="m", above=0.0, help="an obstacle within this of a track continues it")
    track_timeout_s: float = setting(0.5, unit="s", above=0.0, help="a track unseen this long ends")
    opencv_threads: int = setting(
        -1,
        unit="1",
        min=-1,
        max=64,
        help="OpenCV's threads in the process while stereo runs (process-wide): -1 = the cores less one, left to"
        " the control loop (with all cores SGBM lengthened its p99 period 10x on 2 cores); 0 = OpenCV's default",
    )
    confirm_cycles: int = setting(2, unit="1", min=1, max=10, help="cycles a track is seen in before it is published")
    memory_cell_m: float = setting(
        0.05, unit="m", above=0.0, help="grid of the obstacle memory (in the estimate's frame); each cell a circle"
    )
    memory_s: float = setting(
        10.0, unit="s", above=0.0, help="a remembered cell not seen for this long is forgotten, seen free or not"
    )
    memory_range_m: float = setting(
        1.2,
        unit="m",
        above=0.0,
        help="points farther than this from base_link are not remembered (their depth error, Z^2 / (f B) per px of"
        " disparity, exceeds a cell); farther obstacles are published while seen",
    )
    clear_misses: int = setting(
        2, unit="1", min=1, max=20, help="cycles a remembered cell is seen through (free) before it is forgotten"
    )
    clear_near_m: float = setting(
        0.25,
        unit="m",
        above=0.0,
        help="a remembered cell nearer than this to an eye is never seen free: the matcher does not see that near"
        " (min_depth_m) and what it reports there is something else",
    )
    clear_tolerance_m: float = setting(
        0.05, unit="m", min=0.0, help="a cell is seen through when the depth there is this (and 2 sigma) beyond it"
    )
    depth_noise_px: float = setting(
        0.5, unit="px", min=0.0, help="disparity noise (std) the free-space test allows for: sigma_Z = Z^2 s / (f B)"
    )

    def validate(self) -> None:
        if self.block_size_px % 2 == 0:
            raise invalid(self, "block_size_px", f"must be odd, got {self.block_size_px}")
        if self.max_depth_m <= self.min_depth_m:
            raise invalid(self, "max_depth_m", f"must exceed min_depth_m ({self.min_depth_m:g})")
        if self.max_height_m <= self.min_height_m:
            raise invalid(self, "max_height_m", f"must exceed min_height_m ({self.min_height_m:g})")


# --- matching ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SgbmParameters:
    """What ``cv2.StereoSGBM.create`` gets, and the disparity range kept."""

    num_disparities: int
    block_size: int
    p1: int
    p2: int
    disp12_max_diff: int
    uniqueness_ratio: int
    speckle_window_size: int
    speckle_range: int
    min_disparity_px: float  # disparities below this (beyond max_depth_m) are dropped
    min_texture: float  # mean |Sobel dx| over a block below which a pixel is not matched


def sgbm_parameters(focal_px: float, baseline_m: float, config: StereoConfig) -> SgbmParameters:
    """The matcher's parameters from the rectified focal length, the baseline and the depth range."""
    cn = 1  # grey images
    b = config.block_size_px
    num = 16 * math.ceil(focal_px * baseline_m / config.min_depth_m / 16.0 - 1e-9)
    return SgbmParameters(
        num_disparities=max(16, num),
        block_size=b,
        p1=8 * cn * b * b,
        p2=32 * cn * b * b,
        disp12_max_diff=config.lr_max_diff_px,
        uniqueness_ratio=config.uniqueness_pct,
        speckle_window_size=config.speckle_window_px,
        speckle_range=config.speckle_range_px,
        min_disparity_px=focal_px * baseline_m / config.max_depth_m,
        min_texture=config.min_texture,
    )


def make_matcher(params: SgbmParameters) -> Any:
    return cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=params.num_disparities,
        blockSize=params.block_size,
        P1=params.p1,
        P2=params.p2,
        disp12MaxDiff=params.disp12_max_diff,
        preFilterCap=31,
        uniquenessRatio=params.uniqueness_ratio,
        speckleWindowSize=params.speckle_window_size,
        speckleRange=params.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def disparity_px(matcher: Any, left: Image, right: Image, params: SgbmParameters) -> npt.NDArray[np.float32]:
    """Disparity (H, W) in px of rectified grey images; NaN where invalid, untextured or beyond the range.

    SGBM has no texture threshold (StereoBM's ``textureThreshold``): a block of the left image
    whose mean horizontal gradient is below ``min_texture`` matches noise, and is dropped. A
    match within a pixel of the search range's end is dropped too: what is nearer than
    ``min_depth_m`` (the floor at the bottom of the view) matches there, at the end, and would
    stand up from the floor as an obstacle at the nearest depth.
    """
    raw = np.asarray(matcher.compute(left, right), dtype=np.int16)
    out: npt.NDArray[np.float32] = raw.astype(np.float32) * np.float32(1.0 / 16.0)
    out[raw <= 0] = np.nan
    out[out < params.min_disparity_px] = np.nan
    out[out >= params.num_disparities - 1.0] = np.nan
    if params.min_texture > 0.0:
        gradient = cv2.boxFilter(
            np.abs(cv2.Sobel(left, cv2.CV_32F, 1, 0, ksize=3)), -1, (params.block_size, params.block_size)
        )
        out[np.asarray(gradient) < params.min_texture] = np.nan
    return out


def points_base(rect: Rectifier, disparity: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """(N, 3) base_link points of every valid disparity (``Z = f B / d`` along the pixel's ray)."""
    valid = np.isfinite(disparity)
    depth = np.float32(rect.focal_px * rect.baseline_m) / disparity[valid]
    origin = rect.origin_base.astype(np.float32)
    out: npt.NDArray[np.float32] = rect.rays_base[valid] * depth[:, None] + origin
    return out


# --- the floor -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FloorPlane:
    """``normal . p + offset_m`` is the height of p above the floor (unit normal, z up)."""

    normal: FloatArray
    offset_m: float
    inliers: int = 0

    def height_m(self, points: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        out: npt.NDArray[np.float32] = (points @ self.normal.astype(np.float32) + np.float32(self.offset_m)).astype(
            np.float32
        )
        return out

    @property
    def tilt_deg(self) -> float:
        return math.degrees(math.acos(max(-1.0, min(1.0, float(self.normal[2])))))


NOMINAL_FLOOR = FloorPlane(np.array([0.0, 0.0, 1.0]), 0.0)


def _plane_through(points: FloatArray) -> tuple[FloatArray, float] | None:
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    normal = vt[-1]
    if normal[2] < 0.0:
        normal = -normal
    norm = float(np.linalg.norm(normal))
    if not norm > 0.0:
        return None
    normal = normal / norm
    return normal, -float(normal @ centre)


def fit_floor(
    points: npt.NDArray[np.float32],
    rng: np.random.Generator,
    config: StereoConfig,
    *,
    iterations: int = 60,
    sample: int = 4000,
) -> FloorPlane | None:
    """RANSAC plane of the near-field floor candidates, refined on its inliers; None if it fails."""
    r = np.hypot(points[:, 0], points[:, 1])
    near = points[(r < config.floor_range_m) & (np.abs(points[:, 2]) < config.floor_search_m)].astype(np.float64)
    if len(near) < 100:
        return None
    if len(near) > sample:
        near = near[rng.choice(len(near), sample, replace=False)]
    # Every candidate plane at once (one matrix product: the worker holds the GIL briefly).
    triples = rng.integers(0, len(near), size=(iterations, 3))
    a, b, c = near[triples[:, 0]], near[triples[:, 1]], near[triples[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    usable = norms > 1e-9
    normals = normals[usable] / norms[usable, None]
    normals *= np.where(normals[:, 2] < 0.0, -1.0, 1.0)[:, None]
    level = normals[:, 2] >= math.cos(math.radians(config.floor_max_tilt_deg))
    normals, origins = normals[level], a[usable][level]
    if len(normals) == 0:
        return None
    offsets = -(normals * origins).sum(axis=1)
    counts = np.count_nonzero(np.abs(near @ normals.T + offsets) < config.floor_tolerance_m, axis=0)
    winner = int(np.argmax(counts))  # the first of the best, as a loop would keep it
    best = (int(counts[winner]), normals[winner], float(offsets[winner]))
    if best[0] < max(50, 0.3 * len(near)):
        return None
    _, normal, offset = best
    inliers = near[np.abs(near @ normal + offset) < config.floor_tolerance_m]
    refined = _plane_through(inliers)
    if refined is None:
        return None
    plane = FloorPlane(refined[0], refined[1], len(inliers))
    return plane if plane.tilt_deg <= config.floor_max_tilt_deg else None


# --- clustering ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cluster:
    x_m: float
    y_m: float
    radius_m: float
    height_m: float
    points: int
    # The points (x, y, height above the floor) it was made of, for the memory.
    members: npt.NDArray[np.float32] | None = field(default=None, compare=False, repr=False)


def cluster_points(
    xy: npt.NDArray[np.float32], heights: npt.NDArray[np.float32], config: StereoConfig
) -> list[Cluster]:
    """Obstacles of the points above the floor (base_link x, y and heights): see the module docstring."""
    cell = config.cell_m
    reach = config.max_range_m
    side = math.ceil(2.0 * reach / cell)
    col = np.floor((xy[:, 0] + reach) / cell).astype(np.int64)
    row = np.floor((xy[:, 1] + reach) / cell).astype(np.int64)
    inside = (col >= 0) & (col < side) & (row >= 0) & (row < side)
    col, row, h = col[inside], row[inside], heights[inside]
    flat = row * side + col
    counts = np.bincount(flat, minlength=side * side).reshape(side, side)
    occupied = (counts >= config.min_cell_points).astype(np.uint8)
    if not occupied.any():
        return []
    n, labels = cv2.connectedComponents(occupied, connectivity=8)
    label_of_point = labels.reshape(-1)[flat]
    keep = label_of_point > 0
    order = np.argsort(label_of_point[keep], kind="stable")
    point_labels = label_of_point[keep][order]
    point_heights = h[keep][order]
    point_cells = flat[keep][order]
    point_xy = xy[inside][keep][order]
    bounds = np.searchsorted(point_labels, np.arange(1, n + 1))
    out: list[Cluster] = []
    piece_m = config.max_radius_m * math.sqrt(2.0)
    for lab in range(1, n):
        lo, hi = int(bounds[lab - 1]), int(bounds[lab])
        if hi - lo < config.min_cluster_points:
            continue
        # An object of a given size shows ~1/range^2 as many points: nearer, it needs more.
        range_m = float(np.hypot(*point_xy[lo:hi].mean(axis=0)))
        if hi - lo < config.min_cluster_points / max(range_m, 0.05) ** 2:
            continue
        cells = point_cells[lo:hi]
        cx = ((cells % side) + 0.5) * cell - reach
        cy = ((cells // side) + 0.5) * cell - reach
        hs = point_heights[lo:hi]
        groups = [np.arange(hi - lo)]
        if _enclosing(cells, side, cell, reach)[2] > config.max_radius_m:
            # A wall: pieces on a grid of about the largest radius.
            key = np.floor(cx / piece_m).astype(np.int64) * 1_000_003 + np.floor(cy / piece_m).astype(np.int64)
            groups = [np.flatnonzero(key == k) for k in np.unique(key)]
        for g in groups:
            if len(g) < config.min_cell_points:
                continue
            x, y, radius = _footprint(point_xy[lo:hi][g])
            members = np.column_stack([point_xy[lo:hi][g], hs[g]])
            out.append(Cluster(x, y, radius, float(np.percentile(hs[g], 95)), len(g), members))
    return out


def _footprint(points_xy: npt.NDArray[np.float32]) -> tuple[float, float, float]:
    """The circle around what the points show, seen from base_link's origin (the cameras are near it).

    Stereo sees an object's near faces only: across the line of sight the points give the
    width, along it the near edge (2nd and 98th percentiles: a stray match does not widen
    it); the object is taken as deep as it is wide (or as deep as seen, if more), and the
    circle is the one around that rectangle.
    """
    xy = points_xy.astype(np.float64)
    cx, cy = float(xy[:, 0].mean()), float(xy[:, 1].mean())
    norm = math.hypot(cx, cy)
    ax, ay = (cx / norm, cy / norm) if norm > 1e-6 else (1.0, 0.0)
    along = xy[:, 0] * ax + xy[:, 1] * ay
    across = -xy[:, 0] * ay + xy[:, 1] * ax
    near, far = (float(v) for v in np.percentile(along, [2.0, 98.0]))
    lo, hi = (float(v) for v in np.percentile(across, [2.0, 98.0]))
    width = hi - lo
    depth = max(far - near, width)
    mid_along, mid_across = near + depth / 2.0, (lo + hi) / 2.0
    x = mid_along * ax - mid_across * ay
    y = mid_along * ay + mid_across * ax
    return x, y, math.hypot(depth / 2.0, width / 2.0)


def _enclosing(cells: npt.NDArray[np.int64], side: int, cell: float, reach: float) -> tuple[float, float, float]:
    """The smallest circle around the grid cells (their corners), m."""
    unique_cells = np.unique(cells)
    ux = ((unique_cells % side) + 0.5) * cell - reach
    uy = ((unique_cells // side) + 0.5) * cell - reach
    half = cell / 2.0
    corners = np.concatenate([np.column_stack([ux + dx, uy + dy]) for dx in (-half, half) for dy in (-half, half)])
    (x, y), radius = cv2.minEnclosingCircle(corners.astype(np.float32).reshape(-1, 1, 2))
    return float(x), float(y), float(radius)


def drop_cones(clusters: Sequence[Cluster], cones_xy: FloatArray, config: StereoConfig) -> list[Cluster]:
    """The clusters that are not a cone already on ``cones`` (small and near one)."""
    if len(cones_xy) == 0:
        return list(clusters)
    out = []
    for c in clusters:
        if c.radius_m <= config.cone_radius_m:
            d = np.hypot(cones_xy[:, 0] - c.x_m, cones_xy[:, 1] - c.y_m)
            if float(d.min()) <= c.radius_m + config.cone_match_m:
                continue
        out.append(c)
    return out


# --- tracking ------------------------------------------------------------------------------------


@dataclass
class _Track:
    track_id: int
    x_m: float  # in base_link at ``ObstacleTracker.last_s``
    y_m: float
    last_s: float  # last seen
    radius_m: float
    height_m: float
    hits: int = 1


def pose_at(state: VehicleState, stamp_s: float) -> tuple[float, float, float] | None:
    """The estimate's pose carried from its stamp to ``stamp_s`` (constant speed and yaw rate), or None."""
    values = (state.x_m, state.y_m, state.yaw_rad, state.vx_mps, state.vy_mps, state.yaw_rate_radps)
    if not all(math.isfinite(v) for v in values):
        return None
    dt = stamp_s - state.stamp_s
    if abs(dt) > 0.5:
        return None
    yaw_mid = state.yaw_rad + 0.5 * state.yaw_rate_radps * dt
    c, s = math.cos(yaw_mid), math.sin(yaw_mid)
    return (
        state.x_m + (c * state.vx_mps - s * state.vy_mps) * dt,
        state.y_m + (s * state.vx_mps + c * state.vy_mps) * dt,
        state.yaw_rad + state.yaw_rate_radps * dt,
    )


@dataclass
class ObstacleTracker:
    """Ids over frames: nearest predicted track within the gate, greedily by distance.

    The tracks move in base_link as the car does: from the estimate's pose at each
    cycle's capture stamp when it has one (the error does not add up from cycle to
    cycle), else from its speed and yaw rate. A confirmed track no longer seen is
    still published, where the car's motion puts it, for ``hold_s``: an obstacle
    the car stopped before is closer than the nearest depth matched (or below the
    view), and must not vanish for the watchdog while the car stands at it.
    """

    gate_m: float
    timeout_s: float
    confirm: int = 1
    tracks: list[_Track] = field(default_factory=list)
    next_id: int = 0
    last_s: float | None = None
    last_pose: tuple[float, float, float] | None = None

    def _predict(self, stamp_s: float, motion: VehicleState | None) -> None:
        pose = pose_at(motion, stamp_s) if motion is not None else None
        if self.last_s is not None and stamp_s > self.last_s:
            if pose is not None and self.last_pose is not None:
                # base_link then -> map -> base_link now.
                x0, y0, yaw0 = self.last_pose
                x1, y1, yaw1 = pose
                c0, s0, c1, s1 = math.cos(yaw0), math.sin(yaw0), math.cos(yaw1), math.sin(yaw1)
                for t in self.tracks:
                    mx, my = x0 + c0 * t.x_m - s0 * t.y_m - x1, y0 + s0 * t.x_m + c0 * t.y_m - y1
                    t.x_m, t.y_m = c1 * mx + s1 * my, -s1 * mx + c1 * my
            elif motion is not None:
                # A still obstacle moves in base_link opposite to the car: p' = R(-dpsi) (p - v dt).
                dt = stamp_s - self.last_s
                dpsi = motion.yaw_rate_radps * dt
                c, s = math.cos(dpsi), math.sin(dpsi)
                for t in self.tracks:
                    px, py = t.x_m - motion.vx_mps * dt, t.y_m - motion.vy_mps * dt
                    t.x_m, t.y_m = c * px + s * py, -s * px + c * py
        self.last_s = stamp_s
        self.last_pose = pose

    def update(self, clusters: Sequence[Cluster], stamp_s: float, motion: VehicleState | None) -> list[Obstacle]:
        self._predict(stamp_s, motion)
        self.tracks = [t for t in self.tracks if stamp_s - t.last_s <= self.timeout_s]
        pairs = []
        for i, cl in enumerate(clusters):
            for j, t in enumerate(self.tracks):
                d = math.hypot(cl.x_m - t.x_m, cl.y_m - t.y_m)
                if d <= self.gate_m:
                    pairs.append((d, i, j))
        pairs.sort()
        of_cluster: dict[int, int] = {}
        used: set[int] = set()
        for _, i, j in pairs:
            if i not in of_cluster and j not in used:
                of_cluster[i] = j
                used.add(j)
        out = []
        for i, cl in enumerate(clusters):
            if i not in of_cluster:
                track = _Track(self.next_id, cl.x_m, cl.y_m, stamp_s, cl.radius_m, cl.height_m)
                self.next_id += 1
                self.tracks.append(track)
            else:
                track = self.tracks[of_cluster[i]]
                track.x_m, track.y_m, track.last_s = cl.x_m, cl.y_m, stamp_s
                track.radius_m, track.height_m = cl.radius_m, cl.height_m
                track.hits += 1
            if track.hits >= self.confirm:
                out.append(Obstacle(cl.x_m, cl.y_m, cl.radius_m, cl.height_m, track.track_id))
        return out


# --- the memory ----------------------------------------------------------------------------------


class ObstacleMemory:
    """Every cell stereo saw an obstacle in, kept in the estimate's frame until it is seen free.

    An obstacle must not vanish for the watchdog when the stereo node stops seeing it:
    the car that stopped 5 cm before a box has it nearer than the nearest depth matched
    (``min_depth_m``), at a body corner it is between two pairs' views, and at close range
    a box shows only a part of itself. So the points of each cycle's obstacles (after the
    cones are dropped) within ``memory_range_m`` mark cells of ``cell_m`` in the frame of
    the car's pose estimate (at the frames' capture stamp). A cell is published once seen
    in ``confirm_cycles`` cycles (else it is dropped after ``track_timeout_s``: one
    mismatch is not an obstacle), and stays until

    - it is seen through ``clear_misses`` cycles in a row: projected into a pair's
      rectified view (at half its height), farther than ``clear_near_m`` from the eye, the
      nearest depth measured around it lies beyond it by ``clear_tolerance_m`` and two
      standard deviations of the depth (``sigma_Z = Z^2 depth_noise_px / (f B)``): the space
      is free. Behind something nearer, without depth there, or too near, it is not seen
      free, only not seen. Nearer than ``clear_near_m`` to an eye, where no cell can be seen
      free, a cell is kept but none is begun (the car came to what is there from farther off);
    - or it has not been seen for ``memory_s``, or is farther than the range plus 1 m.

    Each cell is published as a circle around it (radius ``cell_m / sqrt 2``), untracked
    (``track_id`` -1), with the highest point seen in it. Without a pose (no estimate yet)
    only the cycle's own cells are published.
    """

    def __init__(self, config: StereoConfig, eyes_xy: FloatArray | None = None) -> None:
        self.config = config
        self.eyes_xy = np.zeros((0, 2)) if eyes_xy is None else np.asarray(eyes_xy, dtype=np.float64).reshape(-1, 2)
        self.cell_m = config.memory_cell_m
        self.confirm = config.confirm_cycles
        self._reset()
        self._frameless = False
        self.cleared = 0  # cells forgotten as seen free (a figure for tests and logs)

    def _reset(self) -> None:
        self.keys = np.zeros(0, dtype=np.int64)
        self.height_m = np.zeros(0)
        self.last_s = np.zeros(0)
        self.misses = np.zeros(0, dtype=np.int64)
        self.hits = np.zeros(0, dtype=np.int64)

    _SPAN = 1 << 31  # cell indices within +-2^30 cells: a key is one integer

    def _cells(self, map_xy: FloatArray) -> npt.NDArray[np.int64]:
        ij = np.floor(map_xy / self.cell_m).astype(np.int64) + (self._SPAN >> 1)
        out: npt.NDArray[np.int64] = ij[:, 0] * self._SPAN + ij[:, 1]
        return out

    def _centres(self, keys: npt.NDArray[np.int64]) -> FloatArray:
        i, j = keys // self._SPAN - (self._SPAN >> 1), keys % self._SPAN - (self._SPAN >> 1)
        out: FloatArray = (np.column_stack([i, j]).astype(np.float64) + 0.5) * self.cell_m
        return out

    def update(
        self,
        members: npt.NDArray[np.float32],
        stamp_s: float,
        pose: tuple[float, float, float] | None,
        views: Sequence[PairProcessor],
    ) -> list[Obstacle]:
        """The cells to publish after this cycle's obstacle points (base_link x, y, height) at ``stamp_s``."""
        c = self.config
        radius = self.cell_m / math.sqrt(2.0)
        if pose is None or self._frameless:
            # Cells of a cycle without a pose are in its base_link: not kept past the next cycle.
            self._reset()
            self._frameless = pose is None
            pose = pose or (0.0, 0.0, 0.0)
        members = members[np.hypot(members[:, 0], members[:, 1]) <= c.memory_range_m]
        x0, y0, yaw = pose
        cos, sin = math.cos(yaw), math.sin(yaw)
        bx, by = members[:, 0].astype(np.float64), members[:, 1].astype(np.float64)
        seen = self._cells(np.column_stack([x0 + cos * bx - sin * by, y0 + sin * bx + cos * by]))
        seen_keys, inverse = np.unique(seen, return_inverse=True)
        seen_height = np.zeros(len(seen_keys))
        np.maximum.at(seen_height, inverse, members[:, 2].astype(np.float64))
        # Where no eye can see a cell free, one is only kept, never begun: what is there now was seen
        # farther off before (the car came to it); what first shows up there is a mismatch.
        blind = np.zeros(len(seen_keys), dtype=bool)
        if len(self.eyes_xy):
            reach = np.hypot(
                members[:, 0, None] - self.eyes_xy[None, :, 0], members[:, 1, None] - self.eyes_xy[None, :, 1]
            )
            np.logical_or.at(blind, inverse, reach.min(axis=1) < c.clear_near_m)
        # The cells remembered, in base_link now.
        centres = self._centres(self.keys)
        dx, dy = centres[:, 0] - x0, centres[:, 1] - y0
        base = np.column_stack([cos * dx + sin * dy, -sin * dx + cos * dy])
        again = np.isin(self.keys, seen_keys)
        free = ~again & self._seen_through(base, self.height_m, views)
        self.misses = np.where(again, 0, np.where(free, self.misses + 1, self.misses))
        # A cell seen once and not again soon was a mismatch (an occluding edge, a reflection).
        confirmed = self.hits >= self.confirm
        keep = (
            (self.misses < c.clear_misses)
            & (stamp_s - self.last_s <= np.where(confirmed, c.memory_s, c.track_timeout_s))
            & (np.hypot(base[:, 0], base[:, 1]) <= c.max_range_m + 1.0)
        )
        self.cleared += int(np.count_nonzero(self.misses >= c.clear_misses))
        self.keys, self.height_m = self.keys[keep], self.height_m[keep]
        self.last_s, self.misses, self.hits = self.last_s[keep], self.misses[keep], self.hits[keep]
        # This cycle's cells: refreshed, or new (the keys stay sorted).
        pos = np.searchsorted(self.keys, seen_keys)
        hit = pos < len(self.keys)
        hit[hit] = self.keys[pos[hit]] == seen_keys[hit]
        self.last_s[pos[hit]] = stamp_s
        self.hits[pos[hit]] += 1
        self.height_m[pos[hit]] = np.maximum(self.height_m[pos[hit]], seen_height[hit])
        new = ~hit & ~blind
        order = np.argsort(np.concatenate([self.keys, seen_keys[new]]), kind="stable")
        self.keys = np.concatenate([self.keys, seen_keys[new]])[order]
        self.height_m = np.concatenate([self.height_m, seen_height[new]])[order]
        self.last_s = np.concatenate([self.last_s, np.full(int(new.sum()), stamp_s)])[order]
        self.misses = np.concatenate([self.misses, np.zeros(int(new.sum()), np.int64)])[order]
        self.hits = np.concatenate([self.hits, np.ones(int(new.sum()), np.int64)])[order]
        centres = self._centres(self.keys)
        dx, dy = centres[:, 0] - x0, centres[:, 1] - y0
        bx2, by2 = cos * dx + sin * dy, -sin * dx + cos * dy
        near = (np.hypot(bx2, by2) <= c.max_range_m) & (self.hits >= self.confirm)
        return [
            Obstacle(float(x), float(y), radius, float(h))
            for x, y, h in zip(bx2[near], by2[near], self.height_m[near], strict=True)
        ]

    def _seen_through(
        self, base_xy: FloatArray, height_m: FloatArray, views: Sequence[PairProcessor]
    ) -> npt.NDArray[np.bool_]:
        """Which cells (base_link x, y now; their heights) one of ``views`` sees free space at and beyond."""
        c = self.config
        out = np.zeros(len(base_xy), dtype=bool)
        if len(base_xy) == 0:
            return out
        z = np.clip(height_m / 2.0, c.min_height_m, c.max_height_m)
        points = np.column_stack([base_xy, z])
        for view in views:
            disparity = view.disparity
            if disparity is None:
                continue
            rect = view.rect
            q = points @ view.rect_from_base[:3, :3].T + view.rect_from_base[:3, 3]
            depth = q[:, 2]
            ahead = depth > c.clear_near_m
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.round(rect.focal_px * q[:, 0] / depth + rect.cx_px).astype(np.int64)
                v = np.round(rect.focal_px * q[:, 1] / depth + rect.cy_px).astype(np.int64)
            # SGBM leaves its left border (numDisparities columns) unmatched; 1 px for the window.
            inside = ahead & (u >= view.params.num_disparities + 1) & (u < rect.width_px - 1) & (v >= 1)
            inside &= v < rect.height_px - 1
            k = np.flatnonzero(inside & ~out)
            if len(k) == 0:
                continue
            # The 3 x 3 pixels around each projection; the nearest depth measured among them.
            window = np.stack([disparity[v[k] + dv, u[k] + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)]).astype(
                np.float64
            )
            valid = np.isfinite(window)
            enough = valid.sum(axis=0) >= 3
            largest = np.where(valid, window, 0.0).max(axis=0)
            fb = rect.focal_px * rect.baseline_m
            with np.errstate(divide="ignore"):
                measured = np.where(enough & (largest > 0.0), fb / largest, 0.0)
            sigma = depth[k] ** 2 * c.depth_noise_px / fb
            out[k] = measured > depth[k] + c.clear_tolerance_m + 2.0 * sigma
        return out


# --- the whole step ------------------------------------------------------------------------------


@dataclass
class StageTimes:
    """Wall seconds of one cycle's stages (the benchmark prints them)."""

    rectify_s: float = 0.0
    match_s: float = 0.0
    points_s: float = 0.0
    floor_s: float = 0.0
    cluster_s: float = 0.0


class PairProcessor:
    """One pair: rectifier and matcher, built once."""

    def __init__(self, rect: Rectifier, config: StereoConfig) -> None:
        self.rect = rect
        self.params = sgbm_parameters(rect.focal_px, rect.baseline_m, config)
        self.matcher = make_matcher(self.params)
        self.disparity: npt.NDArray[np.float32] | None = None  # the last frame's
        self.rect_from_base = invert_pose(rect.base_from_rect)

    def depth_points(self, left: Image, right: Image, times: StageTimes) -> npt.NDArray[np.float32]:
        t0 = time.perf_counter()
        lr, rr = self.rect.rectify(_grey(left), _grey(right))
        t1 = time.perf_counter()
        disparity = disparity_px(self.matcher, lr, rr, self.params)
        self.disparity = disparity  # the free-space test of the memory looks through it
        t2 = time.perf_counter()
        points = points_base(self.rect, disparity)
        t3 = time.perf_counter()
        times.rectify_s += t1 - t0
        times.match_s += t2 - t1
        times.points_s += t3 - t2
        return points


def _grey(image: Image) -> Image:
    if image.ndim == 2:
        return image
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)


class StereoObstacles:
    """Pairs -> obstacles in base_link: the pure work of one cycle (see the module docstring)."""

    def __init__(self, processors: dict[str, PairProcessor], config: StereoConfig, seed: int = 0) -> None:
        self.processors = processors
        self.config = config
        self.rng = np.random.default_rng([seed, 0x57E4E0])
        self.floor: FloorPlane | None = None
        self.floor_fits = 0
        self.floor_misses = 0
        self.tracker = ObstacleTracker(config.track_gate_m, config.track_timeout_s, config.confirm_cycles)
        # The left eyes (the rectified views' centres) in base_link: near them the memory begins no cell.
        eyes = [p.rect.origin_base[:2] for p in processors.values()]
        self.memory = ObstacleMemory(config, np.array(eyes).reshape(-1, 2))

    @staticmethod
    def for_rig(
        rig: Rig,
        rig_name: str,
        input_size: tuple[int, int],
        config: StereoConfig,
        *,
        pairs: Sequence[str] | None = None,
    ) -> StereoObstacles:
        """Processors for the rig's pairs (or ``pairs``), each from its stereo file; eyes arrive at ``input_size``."""
        out = {}
        for pair in rig.pairs:
            if pairs is not None and pair.name not in pairs:
                continue
            calibration = load_pair_calibration(rig_name, pair)
            rect = Rectifier.build(
                calibration, pair.left, input_size, (config.width_px, config.height_px), config.fov_deg, pair.name
            )
            out[pair.name] = PairProcessor(rect, config)
        return StereoObstacles(out, config)

    def points(self, frames: dict[str, tuple[Image, Image]], times: StageTimes) -> npt.NDArray[np.float32]:
        parts = [self.processors[name].depth_points(lf, rt, times) for name, (lf, rt) in frames.items()]
        return np.concatenate(parts) if parts else np.empty((0, 3), np.float32)

    def process(
        self,
        frames: dict[str, tuple[Image, Image]],
        stamp_s: float,
        *,
        cones_xy: FloatArray | None = None,
        motion: VehicleState | None = None,
        times: StageTimes | None = None,
    ) -> list[Obstacle]:
        """The obstacles of one cycle's frames (left, right eye per pair name)."""
        times = times if times is not None else StageTimes()
        points = self.points(frames, times)
        t0 = time.perf_counter()
        plane = fit_floor(points, self.rng, self.config)
        if plane is not None:
            self.floor = plane
            self.floor_fits += 1
        else:
            self.floor_misses += 1
        floor = self.floor if self.floor is not None else NOMINAL_FLOOR
        t1 = time.perf_counter()
        clusters = self.clusters(points, floor)
        if cones_xy is not None:
            clusters = drop_cones(clusters, cones_xy, self.config)
        obstacles = self.tracker.update(clusters, stamp_s, motion)
        members = [cl.members for cl in clusters if cl.members is not None]
        remembered = self.memory.update(
            np.concatenate(members) if members else np.zeros((0, 3), np.float32),
            stamp_s,
            pose_at(motion, stamp_s) if motion is not None else None,
            [self.processors[name] for name in frames],
        )
        t2 = time.perf_counter()
        times.floor_s += t1 - t0
        times.cluster_s += t2 - t1
        return [*obstacles, *remembered]

    def clusters(self, points: npt.NDArray[np.float32], floor: FloorPlane) -> list[Cluster]:
        c = self.config
        heights = floor.height_m(points)
        r = np.hypot(points[:, 0], points[:, 1])
        above = (heights > c.min_height_m) & (heights < c.max_height_m) & (r <= c.max_range_m)
        return cluster_points(points[above, :2], heights[above], c)


# --- the node ------------------------------------------------------------------------------------


def decode_pair(image: CompressedImage, reduce: int = 1) -> tuple[Image, Image]:
    """Both eyes of a side-by-side JPEG frame, grey (at 1/``reduce`` of the size: 1, 2, 4 or 8)."""
    flags = {
        1: cv2.IMREAD_GRAYSCALE,
        2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
        4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
        8: cv2.IMREAD_REDUCED_GRAYSCALE_8,
    }[reduce]
    frame = cv2.imdecode(np.frombuffer(image.data, dtype=np.uint8), flags)
    if frame is None:
        raise ValueError(f"frame {image.sequence} of {image.frame_id} does not decode")
    half = frame.shape[1] // 2
    return np.ascontiguousarray(frame[:, :half]), np.ascontiguousarray(frame[:, half:])


def decode_factor(eye_width_px: int, match_width_px: int) -> int:
    """The JPEG decoder's reduction: the largest of 1, 2, 4, 8 keeping the eye 1.5x the matching width."""
    factor = 1
    while factor < 8 and eye_width_px / (2 * factor) >= 1.5 * match_width_px:
        factor *= 2
    return factor


class StereoNode(Node):
    """Reads the cameras' latest frames at its rate, works in an executor, publishes ``obstacles``.

    The pairs' rectification maps are computed once, in the executor, when the first frames
    show the size the eyes arrive at (the simulator renders at its own size, the car at the
    rig's); the JPEG decoder's reduction is chosen then too (``decode_factor``).
    """

    name = "stereo"

    def __init__(
        self,
        build: Callable[[tuple[int, int]], StereoObstacles],
        camera_topics: dict[str, TopicSpec[CompressedImage]],
        *,
        rate_hz: float,
        match_width_px: int,
        min_latency_s: float = 0.0,
    ) -> None:
        from avapp.drivers.nodes import DeviceHealth

        self.build = build
        self.work: StereoObstacles | None = None
        self.camera_topics = dict(camera_topics)
        self.inputs = ()
        self.feedback = (*self.camera_topics.values(), CONES, VEHICLE_STATE)
        self.outputs = (OBSTACLES, EVENTS)
        self.declares = (OBSTACLES,)  # not in the app's table: the topic comes with its producer
        self.trigger = Rate(rate_hz)
        self.match_width_px = match_width_px
        self.reduce = 1
        self._opencv_threads: int | None = None
        self.health = DeviceHealth(self.name)
        self._seen: dict[str, int] = {}
        self.times = StageTimes()
        self.cycles = 0
        self.min_latency_s = min_latency_s
        self._held: deque[ObstacleList] = deque()  # done, not yet due (min_latency_s)

    def limit_threads(self, threads: int) -> None:
        """OpenCV's thread count while the node runs (-1: the cores less one; 0: unchanged); ``close`` restores it."""
        if threads == 0:
            return
        self._opencv_threads = cv2.getNumThreads()
        cv2.setNumThreads(max(1, (os.cpu_count() or 2) - 1) if threads < 0 else threads)

    def close(self) -> None:
        if self._opencv_threads is not None:
            cv2.setNumThreads(self._opencv_threads)
            self._opencv_threads = None

    def _cycle(
        self, frames: dict[str, CompressedImage], stamp_s: float, cones: ConeDetections | None, motion: Any
    ) -> list[Obstacle]:
        if self.work is None:
            left, _ = decode_pair(next(iter(frames.values())))
            self.reduce = decode_factor(left.shape[1], self.match_width_px)
            self.work = self.build((left.shape[1] // self.reduce, left.shape[0] // self.reduce))
        images = {name: decode_pair(frame, self.reduce) for name, frame in frames.items()}
        cones_xy = np.array([[c.x_m, c.y_m] for c in cones.cones]).reshape(-1, 2) if cones is not None else None
        return self.work.process(images, stamp_s, cones_xy=cones_xy, motion=motion, times=self.times)

    def _due(self, now_s: float) -> ObstacleList | None:
        """The latest held result that is due now (``min_latency_s`` after its capture), the older ones dropped."""
        due = None
        while self._held and self._held[0].stamp_s + self.min_latency_s <= now_s + 1e-9:
            due = self._held.popleft()
        return due

    async def step(self, inputs: Inputs, now_s: float) -> Outputs:
        out: dict[TopicSpec[Any], Any] = {}
        if (due := self._due(now_s)) is not None:
            out[OBSTACLES] = due
        frames: dict[str, CompressedImage] = {}
        for pair, spec in self.camera_topics.items():
            frame = inputs.latest(spec)
            if frame is not None and self._seen.get(pair) != frame.sequence:
                frames[pair] = frame
                self._seen[pair] = frame.sequence
        if not frames:
            return out
        stamp_s = min(f.stamp_s for f in frames.values())
        cones = inputs.latest(CONES)
        motion = inputs.latest(VEHICLE_STATE)
        try:
            obstacles = await asyncio.get_running_loop().run_in_executor(
                None, self._cycle, frames, stamp_s, cones, motion
            )
        except Exception as error:  # a bad frame or file: a fault, the topic goes stale, nothing crashes
            event = self.health.update("stereo", error, now_s)
            if event:
                out[EVENTS] = event
            return out
        self.cycles += 1
        self._held.append(ObstacleList(stamp_s, tuple(obstacles), "stereo"))
        if (due := self._due(now_s)) is not None:
            out[OBSTACLES] = due
        if (event := self.health.update("stereo", None, now_s)) is not None:
            out[EVENTS] = event
        return out


def stereo_nodes(ctx: BuildContext, devices: Devices) -> list[Node]:
    """The add-on's factory: a ``StereoNode`` on the run's cameras when ``[stereo] enabled``."""
    config: StereoConfig = ctx.config.stereo
    if not config.enabled:
        return []
    from avapp.drivers.nodes import camera_topic
    from avapp.errors import ConfigError

    rig_name = ctx.vehicle.name if config.rig == "vehicle" else config.rig
    rig = load_rig(rig_name)
    names = [p.name for p in rig.pairs if p.name in devices.cameras]
    if not names:
        raise ConfigError("stereo.enabled: the run has no cameras of the rig's pairs (turn the cameras on)")
    for name in names:  # a missing or bad pair file stops start-up with its one line
        load_pair_calibration(rig_name, rig.pair(name))
    seed = ctx.seed

    def build(input_size: tuple[int, int]) -> StereoObstacles:
        work = StereoObstacles.for_rig(rig, rig_name, input_size, config, pairs=names)
        work.rng = np.random.default_rng([seed, 0x57E4E0])
        return work

    topics = {name: camera_topic(name, ctx.config.drivers.camera_rate_hz) for name in names}
    node = StereoNode(
        build, topics, rate_hz=config.rate_hz, match_width_px=config.width_px, min_latency_s=config.min_latency_s
    )
    node.limit_threads(config.opencv_threads)
    return [node]
