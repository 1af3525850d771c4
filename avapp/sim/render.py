"""Rendered camera images of the simulated world: what one eye sees at a car pose.

``SceneRenderer`` turns a ``Scenario`` (route, cones, obstacle boxes, walls)
into images through the same ``avapp.camera.CameraModel`` the car measures
with, so that a cone drawn at a pixel is a cone the car would locate there:

- **Floor**: a procedural texture per scenario and seed (light concrete tiles
  with seams and tape lines along the route edges for the 1:10 courses;
  asphalt with painted lane lines for the full-size car), mip-mapped. Each
  eye's pixel rays (``CameraModel.pixel_rays``, i.e. ``cv2.undistortPoints``)
  are intersected with the floor once, giving every pixel a fixed base_link
  floor point and mip level (from its footprint). Per pose, ``FloorAtlas``
  resamples each mip level around the car (one ``cv2.warpAffine`` per level,
  shared by all eyes), and each eye samples it with one ``cv2.remap``
  through its fixed map: the floor is distorted exactly as the lens model
  says.
- **Solids**: cones (truncated square pyramids with the study's 50 mm base
  and 70 mm height, orange with a white band), obstacle boxes (coloured cars
  in town02, with dark windows) and walls, as shaded planar faces. Faces are
  clipped in the camera frame against the near plane and a view frustum
  kept inside the lens model's valid field, their edges subdivided so that
  each projected chord is short, and their vertices projected with
  ``cv2.projectPoints``. A solid is filled supersampled and averaged down
  (edges within about 0.15 px of the projection; a far cone of a few pixels
  or a wall with OpenCV's anti-aliased fill, within 0.5 px). Occlusion:
  solids stand on the floor and do not overlap, so the order in which a ray
  meets them is the order in which its horizontal projection meets their
  footprints; solids are drawn back to front in that visibility order (a
  topological sort of the pairs whose angular extents overlap), and back
  faces are culled. Solids whose image boxes are disjoint are filled in one
  pass, a ``cv2.fillPoly`` per colour for all of them.
- **Cones move**: ``render(..., cones=ConeLayout)`` draws the cones where
  the world has them this frame, a knocked one lying on its side (its
  solids are built once per layout); without it, where the scenario put them.
- **Background**: above the floor's range, a fixed gradient (a far wall, the
  sky) that depends only on each pixel's elevation in base_link.
- **Sensor**: per-eye fixed white balance (unit-to-unit spread), per-frame
  auto-exposure and white-balance wander, a black level, Gaussian read
  noise (a per-eye bank of it read at a random offset each frame), and
  optional motion blur (sub-frames between two poses, averaged).

Everything is deterministic for a seed: the texture depends on (scenario,
seed), and each frame's random values on (seed, eye name, frame sequence),
never on the call order or the thread. Rendering makes no event-loop call
and spends its time in numpy and OpenCV, which release the GIL: run it in
an executor; several eyes may render at once from different threads (the
views are read-only, and the atlas of a pose is built once under a lock).
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.camera import CameraModel
from avapp.sim.scenario import Pose2D, Scenario

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]
BGR = tuple[int, int, int]

# Sub-pixel bits of the vertices handed to cv2.fillPoly (1/16 px).
_SHIFT = 4
# How far polygons are inset before cv2.fillPoly's anti-aliased fill, which
# reaches beyond their edges: by 0.49 to 0.79 px (0.68 on average) for large
# polygons over edge angles and sub-pixel offsets, less for polygons of a few
# pixels, whose anti-aliased outlines overlap. 0.5 px keeps far cones within
# 0.5 px of their projection and large faces within 0.2 px.
_AA_DILATION_PX = 0.5
# Solids whose bounding box in the image has between MIN and MAX pixels are
# drawn supersampled (see _fill_supersampled): 4 x 4 up to 128 x 128 px (edges
# within 0.13 px), 2 x 2 beyond (0.26 px, a small part of a solid that
# large), keeping the cost of a near solid down. Halving is OpenCV's fast
# INTER_AREA case, so 4 x 4 is averaged down in two halvings.
_SUPERSAMPLE_FINE_MAX_PX = 128 * 128
_SUPERSAMPLE_MIN_PX = 12 * 12
_SUPERSAMPLE_MAX_PX = 256 * 256
# Longest projected chord (px) of a face edge drawn straight: a straight edge
# bends under the lens distortion, and a 24 px chord of the tightest bend of
# the shipped lenses is off the curve by < 0.1 px.
_MAX_CHORD_PX = 24.0
_MAX_EDGE_PIECES = 64
# Near clipping plane, as a fraction of the camera height above the floor
# (every solid starts on the floor, so nothing nearer than this is in view
# but what touches the lens).
_NEAR_FRACTION = 0.02
# The clip frustum reaches this much beyond the image's undistorted extent.
_FRUSTUM_MARGIN = 1.03
# Floor atlas: texels per level side (a 4 mm texel: 2 m around the car at the
# finest level), padding between levels, and atlases kept for recent poses.
_ATLAS_SIZE_PX = 512
_ATLAS_PAD_PX = 2
_ATLAS_CACHE = 8
# Cone layouts whose solids are kept (the world moves a cone now and then).
_LAYOUT_CACHE = 4
# Most solids in one view ordered pair by pair (n^2 work and memory).
_MAX_ORDERED_SOLIDS = 1500
# Boxes' and walls' texture coordinates are computed every this many pixels and warped between.
_TEXTURE_STEP_PX = 4
# The texture's gain 1.0 as a uint8 (its steps of 1/128 are 0.8 % of a face's brightness).
_GAIN_ONE = 128.0
# Noise bank margin (px): each frame reads the bank at a random offset.
_NOISE_PAD_PX = 32
_BLACK_LEVEL_DN = 4.0


# --- appearance -------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class FloorStyle:
    """The floor texture: colours BGR 0..255, lengths m."""

    texel_m: float
    base_bgr: BGR
    mottle_amplitude: float  # relative brightness variation over patches of mottle_size_m
    mottle_size_m: float
    grain_amplitude: float  # relative per-texel noise
    tile_m: float  # square tiles (0: none)
    tile_amplitude: float  # relative brightness spread between tiles
    seam_width_m: float
    seam_bgr: BGR
    line_offsets_m: tuple[float, ...]  # lines along the route, + left of it
    line_width_m: float
    line_bgr: BGR
    margin_m: float  # texture beyond everything in the scenario
    max_texels: int = 24_000_000  # the texel grows beyond this many (memory: 3 bytes each, x4/3 for mip levels)


@dataclass(frozen=True, kw_only=True)
class SceneStyle:
    """How the world looks: the sizes a scenario leaves out (heights, cone shape), colours, light.

    Lengths in m, colours BGR 0..255. ``light_dir`` points towards the light
    (map frame); a face's colour is ``base x (ambient + diffuse x (1 + n . light) / 2)``.
    """

    floor: FloorStyle
    cone_base_m: float
    cone_top_m: float
    cone_height_m: float
    cone_band: tuple[float, float]  # white band between these fractions of the height
    cone_bgr: BGR
    cone_band_bgr: BGR
    obstacle_height_m: float
    obstacle_bgr: tuple[BGR, ...]  # by obstacle index, cycled
    obstacle_window: tuple[float, float] | None  # dark band on the sides (car windows), fractions of the height
    window_bgr: BGR
    wall_height_m: float
    wall_bgr: BGR
    max_range_m: float  # floor and solids drawn up to this distance
    horizon_bgr: BGR
    zenith_bgr: BGR
    light_dir: tuple[float, float, float] = (0.35, 0.25, 1.0)
    ambient: float = 0.62
    diffuse: float = 0.42
    # Boxes and walls carry a surface texture (printed cardboard, boards) with this relative
    # brightness spread, so that stereo can match them; 0: flat faces. Cones stay flat.
    solid_texture: float = 0.25
    solid_texel_m: float = 0.004


@dataclass(frozen=True, kw_only=True)
class SensorStyle:
    """The sensor's side of the image; all zero is an ideal camera (``IDEAL_SENSOR``)."""

    exposure_sigma: float = 0.06  # std of the per-frame log gain (auto exposure wander)
    white_balance_sigma: float = 0.005  # std of the per-frame log gain per channel
    unit_white_balance_sigma: float = 0.01  # std of each eye's fixed log gain per channel
    noise_std_dn: float = 2.0  # read noise, digital numbers of 255
    black_level_dn: float = _BLACK_LEVEL_DN
    motion_blur_subframes: int = 0  # sub-frames averaged over the exposure (0 or 1: no blur)


IDEAL_SENSOR = SensorStyle(
    exposure_sigma=0.0,
    white_balance_sigma=0.0,
    unit_white_balance_sigma=0.0,
    noise_std_dn=0.0,
    black_level_dn=0.0,
)

# The 1:10 courses: a lab floor of light concrete tiles (0.6 m, as 600 mm
# floor tiles), black electrical tape (19 mm) 0.30 m either side of the route
# (the cone rows of the cone track stand on it); the study's NBR 15071 cones
# at 1:10 (50 mm square base, 70 mm high; the 12 mm top and the band at
# 40-65 % of the height follow full-size road cones); boxes 0.15 m high
# (cardboard), walls 0.30 m (boards). Beyond 12 m the floor fades into a far wall.
R2G_STYLE = SceneStyle(
    floor=FloorStyle(
        texel_m=0.004,
        base_bgr=(168, 174, 180),
        mottle_amplitude=0.06,
        mottle_size_m=0.25,
        grain_amplitude=0.04,
        tile_m=0.6,
        tile_amplitude=0.03,
        seam_width_m=0.003,
        seam_bgr=(120, 124, 128),
        line_offsets_m=(0.30, -0.30),
        line_width_m=0.019,
        line_bgr=(38, 38, 42),
        margin_m=1.5,
    ),
    cone_base_m=0.05,
    cone_top_m=0.012,
    cone_height_m=0.07,
    cone_band=(0.40, 0.65),
    cone_bgr=(20, 95, 245),
    cone_band_bgr=(232, 234, 236),
    obstacle_height_m=0.15,
    obstacle_bgr=((90, 140, 175), (80, 125, 160)),
    obstacle_window=None,
    window_bgr=(40, 40, 40),
    wall_height_m=0.30,
    wall_bgr=(120, 160, 195),
    max_range_m=12.0,
    horizon_bgr=(175, 180, 182),
    zenith_bgr=(205, 206, 204),
)

# Town02 for the Model 3: asphalt, white lane lines (0.12 m) 1.75 m either
# side of the lane centre (a 3.5 m lane), parked cars 1.45 m high (a Model 3
# is 1.44 m) in car colours with dark windows in the upper 35 %, building
# fronts 6 m high; sky beyond 120 m.
MODEL3_STYLE = SceneStyle(
    floor=FloorStyle(
        texel_m=0.03,
        base_bgr=(92, 94, 96),
        mottle_amplitude=0.08,
        mottle_size_m=3.0,
        grain_amplitude=0.08,
        tile_m=0.0,
        tile_amplitude=0.0,
        seam_width_m=0.0,
        seam_bgr=(70, 70, 72),
        line_offsets_m=(1.75, -1.75),
        line_width_m=0.12,
        line_bgr=(215, 218, 220),
        margin_m=15.0,
    ),
    cone_base_m=0.5,
    cone_top_m=0.12,
    cone_height_m=0.7,
    cone_band=(0.40, 0.65),
    cone_bgr=(20, 95, 245),
    cone_band_bgr=(232, 234, 236),
    obstacle_height_m=1.45,
    obstacle_bgr=((40, 40, 190), (150, 90, 30), (190, 190, 190), (35, 35, 35), (225, 225, 225), (60, 110, 40)),
    obstacle_window=(0.62, 0.95),
    window_bgr=(45, 40, 38),
    wall_height_m=6.0,
    wall_bgr=(150, 175, 200),
    max_range_m=120.0,
    horizon_bgr=(225, 215, 200),
    zenith_bgr=(200, 150, 100),
)

STYLES: dict[str, SceneStyle] = {"r2g": R2G_STYLE, "model3": MODEL3_STYLE}


def style_for(scenario: Scenario) -> SceneStyle:
    """The shipped style of the scenario's vehicle (the 1:10 one for unknown vehicles)."""
    return STYLES.get(scenario.vehicle, R2G_STYLE)


# --- floor texture -------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FloorTexture:
    """Mip levels of the floor texture: level l texel (col, row) centre is at map
    ``origin + (2^l (col, row) + 0.5) * texel_m``."""

    levels: tuple[Image, ...]
    origin_xy_m: tuple[float, float]
    texel_m: float
    mean_bgr: tuple[float, float, float]

    def affine(self, pose: Pose2D, level: int) -> FloatArray:
        """2x3 map from base_link (x, y) on the floor at ``pose`` to (col, row) of ``levels[level]``."""
        c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
        t = self.texel_m
        x0, y0 = self.origin_xy_m
        out = np.array([[c, -s, pose.x_m - x0 - 0.5 * t], [s, c, pose.y_m - y0 - 0.5 * t]], dtype=np.float64) / (
            t * 2.0**level
        )
        return out


@dataclass(frozen=True, eq=False)
class FloorAtlas:
    """The floor around the car, resampled once per pose for every eye.

    Level k is a square of ``size_px`` texels of ``texel_m * 2^k`` centred on
    base_link's origin and aligned with its axes (texel (col, row) centre at
    base_link ``-half + (col - pad + 0.5, row - pad + 0.5) * texel``); the
    levels sit side by side in one image, ``pad`` texels apart, so that each
    eye samples its floor with one ``cv2.remap`` through a fixed per-pixel
    map that picks, pixel by pixel, the level matching its footprint. One
    ``cv2.warpAffine`` per level and pose moves the texture under the car.
    """

    levels: int
    size_px: int
    pad_px: int
    texel_m: float

    @staticmethod
    def covering(texture: FloorTexture, range_m: float, size_px: int = _ATLAS_SIZE_PX) -> FloorAtlas:
        """Enough levels (at most the texture's) for the coarsest to reach ``range_m``."""
        levels = 1
        while levels < len(texture.levels) and (size_px / 2 - 1) * texture.texel_m * 2 ** (levels - 1) < range_m:
            levels += 1
        return FloorAtlas(levels, size_px, _ATLAS_PAD_PX, texture.texel_m)

    def half_size_m(self, level: int) -> float:
        """Largest |x| and |y| (m) that level ``level`` holds with a texel to spare."""
        return (self.size_px / 2.0 - 1.0) * self.texel_m * 2.0**level

    def _origin_col(self, level: int) -> int:
        return level * (self.size_px + 2 * self.pad_px) + self.pad_px

    def lookup(self, floor_xy: FloatArray, level: npt.NDArray[np.int64]) -> FloatArray:
        """Atlas (col, row) of base_link floor points (..., 2) at their levels (...)."""
        texel = self.texel_m * np.exp2(level.astype(np.float64))
        half = self.size_px / 2.0
        col = floor_xy[..., 0] / texel + half - 0.5 + (level * (self.size_px + 2 * self.pad_px) + self.pad_px)
        row = floor_xy[..., 1] / texel + half - 0.5 + self.pad_px
        out: FloatArray = np.stack([col, row], axis=-1)
        return out

    def reach_of(self, floor_map: npt.NDArray[np.int16]) -> tuple[tuple[int, int], ...]:
        """Per level, the (rows, cols) from its corner that bilinear lookups at ``floor_map``
        (atlas (col, row) integer parts, (..., 2)) read."""
        tile = self.size_px + 2 * self.pad_px
        col = floor_map[..., 0].reshape(-1).astype(np.int64)
        row = floor_map[..., 1].reshape(-1).astype(np.int64)
        rows_to, cols_to = [0] * self.levels, [0] * self.levels
        for c in (col, col + 1):
            level = c // tile
            for r in (row, row + 1):
                inside = (c >= 0) & (level < self.levels) & (r >= 0) & (r < tile)
                for k in np.unique(level[inside]).tolist():
                    at = inside & (level == k)
                    rows_to[k] = max(rows_to[k], int(r[at].max()) + 1)
                    cols_to[k] = max(cols_to[k], int(c[at].max()) - k * tile + 1)
        return tuple(zip(rows_to, cols_to, strict=True))

    @property
    def shape(self) -> tuple[int, int, int]:
        """(rows, cols, 3) of the atlas image."""
        tile = self.size_px + 2 * self.pad_px
        return (tile, tile * self.levels, 3)

    def build(
        self,
        texture: FloorTexture,
        pose: Pose2D,
        out: Image | None = None,
        reach: tuple[tuple[int, int], ...] | None = None,
    ) -> Image:
        """The atlas image of the floor under the car at ``pose`` (into ``out``, of ``shape``, if given).

        ``reach``: per level, the (rows, cols) from its corner that are filled
        (``reach_of``: what some eye reads); the rest is left as it is. None: all.
        """
        tile = self.size_px + 2 * self.pad_px
        image = np.empty(self.shape, dtype=np.uint8) if out is None else out
        if image.shape != self.shape or image.dtype != np.uint8:
            raise ValueError(f"floor atlas: out is {image.shape} {image.dtype}, not {self.shape} uint8")
        for k in range(self.levels):
            t = self.texel_m * 2.0**k
            half = self.size_px / 2.0 * t
            # Atlas texel (c, r) -> base_link (x, y) -> texture level k (col, row).
            to_base = np.array([[t, 0.0, -half - (self.pad_px - 0.5) * t], [0.0, t, -half - (self.pad_px - 0.5) * t]])
            affine = texture.affine(pose, k)
            matrix = affine[:, :2] @ to_base
            matrix[:, 2] += affine[:, 2]
            # A warp cut short at the bottom and right gives the same texels (the
            # coarse levels are read only near their middle: a third less work).
            rows, cols = (tile, tile) if reach is None else reach[k]
            if rows <= 0 or cols <= 0:
                continue
            cv2.warpAffine(
                texture.levels[k],
                matrix,
                (cols, rows),
                dst=image[:rows, k * tile : k * tile + cols],
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=texture.mean_bgr,
            )
        return image


def _scenario_extent(scenario: Scenario, style: SceneStyle) -> tuple[float, float, float, float]:
    parts = [np.asarray(scenario.route_xy).reshape(-1, 2), np.asarray(scenario.cones_xy).reshape(-1, 2)]
    parts += [box.corners_xy() for box in scenario.obstacles]
    parts += [np.array([[w.x1_m, w.y1_m], [w.x2_m, w.y2_m]]) for w in scenario.walls]
    xy = np.vstack([p for p in parts if len(p)])
    pad = style.floor.margin_m + max((abs(o) for o in style.floor.line_offsets_m), default=0.0)
    return (
        float(xy[:, 0].min() - pad),
        float(xy[:, 1].min() - pad),
        float(xy[:, 0].max() + pad),
        float(xy[:, 1].max() + pad),
    )


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float) -> npt.NDArray[np.float32]:
    """Smooth noise in [-1, 1] with features of about ``cell_px`` texels."""
    gh = max(2, math.ceil(shape[0] / cell_px) + 1)
    gw = max(2, math.ceil(shape[1] / cell_px) + 1)
    grid = (rng.random((gh, gw), dtype=np.float32) * 2.0 - 1.0).astype(np.float32)
    out = cv2.resize(grid, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.asarray(out, dtype=np.float32)


def _offset_polyline(route_xy: FloatArray, offset_m: float) -> FloatArray:
    """The route shifted ``offset_m`` to its left (vertex normals averaged over the two segments)."""
    d = np.diff(route_xy, axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    tangent = np.vstack([d[:1], d[:-1] + d[1:], d[-1:]])
    tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-12)[:, None]
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    out: FloatArray = route_xy + offset_m * normal
    return out


def make_floor_texture(
    scenario: Scenario, style: FloorStyle, extent: tuple[float, float, float, float], seed: int
) -> FloorTexture:
    """The floor of ``scenario`` in ``extent`` (x0, y0, x1, y1), deterministic for ``seed``."""
    rng = np.random.default_rng([seed, 0x7E47])
    x0, y0, x1, y1 = extent
    texel = style.texel_m
    if (x1 - x0) * (y1 - y0) / texel**2 > style.max_texels:
        texel = math.sqrt((x1 - x0) * (y1 - y0) / style.max_texels)
    width = math.ceil((x1 - x0) / texel)
    height = math.ceil((y1 - y0) / texel)

    shade = np.ones((height, width), dtype=np.float32)
    if style.mottle_amplitude > 0.0:
        cell = style.mottle_size_m / texel
        shade += np.float32(0.6 * style.mottle_amplitude) * _value_noise(rng, (height, width), cell)
        shade += np.float32(0.4 * style.mottle_amplitude) * _value_noise(rng, (height, width), cell / 4.0)
    if style.grain_amplitude > 0.0:
        shade += np.float32(style.grain_amplitude) * rng.standard_normal((height, width), dtype=np.float32)
    if style.tile_m > 0.0 and style.tile_amplitude > 0.0:
        tiles_x = math.ceil((x1 - x0) / style.tile_m) + 2
        tiles_y = math.ceil((y1 - y0) / style.tile_m) + 2
        per_tile = (rng.standard_normal((tiles_y, tiles_x)) * style.tile_amplitude).astype(np.float32)
        # Tiles are aligned with the map's metre grid, not with the texture.
        cols = np.floor((x0 + (np.arange(width) + 0.5) * texel) / style.tile_m).astype(np.int64)
        rows = np.floor((y0 + (np.arange(height) + 0.5) * texel) / style.tile_m).astype(np.int64)
        shade += per_tile[(rows - rows.min())[:, None], (cols - cols.min())[None, :]]
    image: Image = np.asarray(
        cv2.merge([cv2.convertScaleAbs(shade, alpha=float(v)) for v in style.base_bgr]), dtype=np.uint8
    )

    def to_texels(xy: FloatArray) -> npt.NDArray[np.int32]:
        px = np.column_stack([(xy[:, 0] - x0) / texel - 0.5, (xy[:, 1] - y0) / texel - 0.5])
        out: npt.NDArray[np.int32] = np.round(px * (1 << _SHIFT)).astype(np.int32)
        return out

    if style.tile_m > 0.0 and style.seam_width_m > 0.0:
        thickness = max(1, round(style.seam_width_m / texel))
        for gx in np.arange(math.ceil(x0 / style.tile_m), math.floor(x1 / style.tile_m) + 1) * style.tile_m:
            pts = to_texels(np.array([[gx, y0], [gx, y1]]))
            cv2.line(image, tuple(pts[0]), tuple(pts[1]), style.seam_bgr, thickness, cv2.LINE_AA, _SHIFT)
        for gy in np.arange(math.ceil(y0 / style.tile_m), math.floor(y1 / style.tile_m) + 1) * style.tile_m:
            pts = to_texels(np.array([[x0, gy], [x1, gy]]))
            cv2.line(image, tuple(pts[0]), tuple(pts[1]), style.seam_bgr, thickness, cv2.LINE_AA, _SHIFT)

    route = np.asarray(scenario.route_xy, dtype=np.float64).reshape(-1, 2)
    if len(route) >= 2:
        half = style.line_width_m / 2.0
        for offset in style.line_offsets_m:
            outer = _offset_polyline(route, offset + half)
            inner = _offset_polyline(route, offset - half)
            strip = to_texels(np.vstack([outer, inner[::-1]]))
            cv2.fillPoly(image, [strip.reshape(-1, 1, 2)], style.line_bgr, cv2.LINE_AA, _SHIFT)

    # Fade the outer margin into the mean colour, which is also the colour
    # beyond the texture (remap's constant border): no edge where it ends.
    mean = image.reshape(-1, 3).mean(axis=0)
    fade_px = max(2.0, 0.5 * style.margin_m / texel)
    wx = np.clip(np.minimum(np.arange(width) + 0.5, width - 0.5 - np.arange(width)) / fade_px, 0.0, 1.0)
    wy = np.clip(np.minimum(np.arange(height) + 0.5, height - 0.5 - np.arange(height)) / fade_px, 0.0, 1.0)
    weight = np.minimum(wy[:, None], wx[None, :]).astype(np.float32)
    edge = weight < 1.0
    keep = weight[edge][:, None]
    faded = image[edge].astype(np.float32) * keep + mean.astype(np.float32) * (1.0 - keep)
    image[edge] = np.rint(faded).astype(np.uint8)

    levels: list[Image] = [image]
    while min(levels[-1].shape[:2]) > 32:
        levels.append(np.asarray(cv2.pyrDown(levels[-1]), dtype=np.uint8))
    for level in levels:
        level.setflags(write=False)
    mean_bgr = (float(mean[0]), float(mean[1]), float(mean[2]))
    return FloorTexture(tuple(levels), (x0, y0), texel, mean_bgr)


# --- solids ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Solids:
    """Every solid of the scene as prisms or frusta on quadrilateral footprints.

    ``footprints`` (N, 4, 2) counter-clockwise in the map frame (what the
    solid covers seen from above); ``heights`` (N,) its top; ``faces`` (F, 4, 3)
    planar quads in the map frame with outward ``normals`` (F, 3), ``centres``
    (F, 3), unlit ``base_colors`` and shaded ``colors`` (F, 3); ``face_start``
    (N + 1,) the faces of solid i are ``face_start[i]:face_start[i + 1]``,
    drawn in that order (a base face before the bands painted over it);
    ``layers`` (F,) the band a face belongs to: within a solid, faces of one
    layer never overlap, and a layer is drawn after the ones below it.
    ``kinds``: "cone", "obstacle" or "wall" per solid.
    """

    footprints: FloatArray
    heights: FloatArray
    faces: FloatArray
    normals: FloatArray
    centres: FloatArray
    colors: FloatArray
    face_start: npt.NDArray[np.int64]
    kinds: tuple[str, ...]
    base_colors: FloatArray
    layers: npt.NDArray[np.int64]

    @property
    def count(self) -> int:
        return len(self.heights)


def _rect(cx: float, cy: float, half_l: float, half_w: float, yaw: float) -> FloatArray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[half_l, half_w], [-half_l, half_w], [-half_l, -half_w], [half_l, -half_w]])
    # Counter-clockwise seen from above: (+,+), (-,+), (-,-), (+,-).
    out: FloatArray = local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])
    return out


class _SolidsBuilder:
    def __init__(self, style: SceneStyle) -> None:
        light = np.array(style.light_dir, dtype=np.float64)
        self.light = light / np.linalg.norm(light)
        self.style = style
        self.footprints: list[FloatArray] = []
        self.heights: list[float] = []
        self.faces: list[FloatArray] = []
        self.colors: list[BGR] = []
        self.layers: list[int] = []
        self.kinds: list[str] = []
        self.face_start = [0]

    def _face(self, quad: FloatArray, bgr: BGR, layer: int) -> None:
        self.faces.append(quad)
        self.colors.append(bgr)
        self.layers.append(layer)

    def add(
        self,
        kind: str,
        base: FloatArray,
        top: FloatArray,
        height_m: float,
        side_bands: list[tuple[float, float, BGR]],
        top_bgr: BGR,
        bottom_bgr: BGR | None = None,
    ) -> None:
        """A frustum from the ``base`` quad on the floor to the ``top`` quad at ``height_m``.

        ``side_bands``: (from, to, colour) fractions of the height painted on
        every side, in drawing order (the first covers 0..1). ``bottom_bgr``:
        the base face too (for a solid that will be turned over).
        """
        self.footprints.append(base)
        self.heights.append(height_m)
        self.kinds.append(kind)
        for i in range(4):
            j = (i + 1) % 4
            for layer, (lo, hi, bgr) in enumerate(side_bands):
                a0 = base[i] + (top[i] - base[i]) * lo
                b0 = base[j] + (top[j] - base[j]) * lo
                a1 = base[i] + (top[i] - base[i]) * hi
                b1 = base[j] + (top[j] - base[j]) * hi
                # Counter-clockwise seen from outside (footprints are counter-clockwise
                # from above), so (q1 - q0) x (q3 - q0) points outwards.
                quad = np.array(
                    [
                        [a0[0], a0[1], lo * height_m],
                        [b0[0], b0[1], lo * height_m],
                        [b1[0], b1[1], hi * height_m],
                        [a1[0], a1[1], hi * height_m],
                    ]
                )
                self._face(quad, bgr, layer)
        self._face(np.column_stack([top, np.full(4, height_m)]), top_bgr, len(side_bands))
        if bottom_bgr is not None:
            # Clockwise from above: its normal points down.
            self._face(np.column_stack([base[::-1], np.zeros(4)]), bottom_bgr, 0)
        self.face_start.append(len(self.faces))

    def build(self) -> Solids:
        return _solids_of(
            np.array(self.faces, dtype=np.float64).reshape(-1, 4, 3),
            np.array(self.colors, dtype=np.float64).reshape(-1, 3),
            np.array(self.layers, dtype=np.int64),
            np.array(self.footprints, dtype=np.float64).reshape(-1, 4, 2),
            np.array(self.heights, dtype=np.float64),
            np.array(self.face_start, dtype=np.int64),
            tuple(self.kinds),
            self.style,
        )


def _shade(style: SceneStyle, normals: FloatArray, base_colors: FloatArray) -> FloatArray:
    """Face colours under the scene's light."""
    light = np.array(style.light_dir, dtype=np.float64)
    light /= np.linalg.norm(light)
    # Half-Lambert (wrapped) diffuse term: indoor light comes from all sides.
    k = style.ambient + style.diffuse * 0.5 * (1.0 + normals @ light)
    out: FloatArray = np.clip(base_colors * k[:, None], 0.0, 255.0)
    return out


def _solids_of(
    faces: FloatArray,
    base_colors: FloatArray,
    layers: npt.NDArray[np.int64],
    footprints: FloatArray,
    heights: FloatArray,
    face_start: npt.NDArray[np.int64],
    kinds: tuple[str, ...],
    style: SceneStyle,
) -> Solids:
    normals = np.cross(faces[:, 1] - faces[:, 0], faces[:, 3] - faces[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    return Solids(
        footprints=footprints,
        heights=heights,
        faces=faces,
        normals=normals,
        centres=faces.mean(axis=1),
        colors=_shade(style, normals, base_colors),
        face_start=face_start,
        kinds=kinds,
        base_colors=base_colors,
        layers=layers,
    )


def _join(parts: list[Solids], style: SceneStyle) -> Solids:
    """The solids of ``parts``, one after another."""
    starts = [np.zeros(1, dtype=np.int64)]
    offset = 0
    for part in parts:
        starts.append(part.face_start[1:] + offset)
        offset += len(part.faces)
    return _solids_of(
        np.concatenate([p.faces for p in parts]).reshape(-1, 4, 3),
        np.concatenate([p.base_colors for p in parts]).reshape(-1, 3),
        np.concatenate([p.layers for p in parts]).astype(np.int64),
        np.concatenate([p.footprints for p in parts]).reshape(-1, 4, 2),
        np.concatenate([p.heights for p in parts]).astype(np.float64),
        np.concatenate(starts),
        tuple(k for p in parts for k in p.kinds),
        style,
    )


@dataclass(frozen=True, eq=False)
class ConeLayout:
    """Where the cones are in one frame (map frame), as the world has moved them.

    ``xy_m`` (N, 2): a standing cone's axis, a knocked cone's footprint
    centre (where its body lies); ``yaw_rad`` (N,): the cone's turn about
    the vertical (a knocked cone's tip points along it); ``knocked`` (N,):
    lying on one side. ``SceneRenderer.render(..., cones=layout)`` draws it.
    """

    xy_m: FloatArray
    yaw_rad: FloatArray
    knocked: npt.NDArray[np.bool_]

    @staticmethod
    def of(xy_m: Any, knocked: Any = None, yaw_rad: Any = None) -> ConeLayout:
        """A layout from array-likes (``knocked``, ``yaw_rad`` default to standing, 0); one-line error on bad shapes."""
        xy = np.array(xy_m, dtype=np.float64).reshape(-1, 2)
        n = len(xy)
        yaw = np.zeros(n) if yaw_rad is None else np.array(yaw_rad, dtype=np.float64).reshape(-1)
        down = np.zeros(n, dtype=bool) if knocked is None else np.array(knocked, dtype=bool).reshape(-1)
        if len(yaw) != n or len(down) != n:
            raise ValueError(f"cone layout: {n} positions but {len(yaw)} yaws and {len(down)} knocked flags")
        if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(yaw))):
            raise ValueError("cone layout: non-finite position or yaw")
        return ConeLayout(xy, yaw, down)

    def key(self) -> bytes:
        return self.xy_m.tobytes() + self.yaw_rad.tobytes() + self.knocked.tobytes()


def _cone_templates(style: SceneStyle) -> tuple[Solids, Solids]:
    """One cone at the origin standing, and lying on its +x side (tip towards +x, footprint centred)."""
    half_base, half_top = style.cone_base_m / 2.0, style.cone_top_m / 2.0
    lo, hi = style.cone_band
    bands = [(0.0, 1.0, style.cone_bgr), (lo, hi, style.cone_band_bgr)]
    base, top = _rect(0.0, 0.0, half_base, half_base, 0.0), _rect(0.0, 0.0, half_top, half_top, 0.0)
    builder = _SolidsBuilder(style)
    builder.add("cone", base, top, style.cone_height_m, bands, style.cone_bgr)
    standing = builder.build()
    builder = _SolidsBuilder(style)
    builder.add("cone", base, top, style.cone_height_m, bands, style.cone_bgr, bottom_bgr=style.cone_bgr)
    upright = builder.build()
    # Turn about y until the +x side's outward normal points down: it lies on that side.
    slant = math.atan2(half_base - half_top, style.cone_height_m)
    theta = slant + math.pi / 2.0
    c, s = math.cos(theta), math.sin(theta)
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    faces = upright.faces @ turn.T
    faces[..., 2] -= faces[..., 2].min()
    lo_xy, hi_xy = faces[..., :2].reshape(-1, 2).min(axis=0), faces[..., :2].reshape(-1, 2).max(axis=0)
    faces[..., :2] -= (lo_xy + hi_xy) / 2.0
    half = (hi_xy - lo_xy) / 2.0
    footprint = _rect(0.0, 0.0, float(half[0]), float(half[1]), 0.0)[None]
    lying = _solids_of(
        faces,
        upright.base_colors,
        upright.layers,
        footprint,
        np.array([faces[..., 2].max()]),
        upright.face_start,
        ("cone",),
        style,
    )
    return standing, lying


def _place(template: Solids, xy: FloatArray, yaw: FloatArray, style: SceneStyle) -> Solids:
    """Copies of a one-solid template turned by ``yaw`` and moved to ``xy``."""
    n, f = len(xy), len(template.faces)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.zeros((n, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    shift = np.column_stack([xy, np.zeros(n)])
    faces = np.einsum("nij,fkj->nfki", rot, template.faces) + shift[:, None, None, :]
    footprints = np.einsum("nij,kj->nki", rot[:, :2, :2], template.footprints[0]) + xy[:, None, :]
    return _solids_of(
        faces.reshape(-1, 4, 3),
        np.tile(template.base_colors, (n, 1)),
        np.tile(template.layers, n),
        footprints,
        np.full(n, template.heights[0]),
        np.arange(n + 1, dtype=np.int64) * f,
        ("cone",) * n,
        style,
    )


def make_solids(scenario: Scenario, style: SceneStyle, cones: ConeLayout | None = None) -> Solids:
    """Cones (the scenario's, standing and axis-aligned as the world's collision squares, or
    ``cones``), obstacle boxes and walls of the scenario as drawable solids."""
    return _join([cone_solids(style, cones or ConeLayout.of(scenario.cones_xy)), static_solids(scenario, style)], style)


def cone_solids(style: SceneStyle, cones: ConeLayout, templates: tuple[Solids, Solids] | None = None) -> Solids:
    """The cones of a layout as drawable solids (standing ones first); ``templates``: ``_cone_templates(style)``."""
    standing, lying = templates if templates is not None else _cone_templates(style)
    up = ~cones.knocked
    return _join(
        [
            _place(standing, cones.xy_m[up], cones.yaw_rad[up], style),
            _place(lying, cones.xy_m[~up], cones.yaw_rad[~up], style),
        ],
        style,
    )


def static_solids(scenario: Scenario, style: SceneStyle) -> Solids:
    """The scenario's obstacle boxes and walls, which never move."""
    builder = _SolidsBuilder(style)
    for i, box in enumerate(scenario.obstacles):
        bgr = style.obstacle_bgr[i % len(style.obstacle_bgr)]
        rect = box.corners_xy()
        bands = [(0.0, 1.0, bgr)]
        if style.obstacle_window is not None:
            bands.append((style.obstacle_window[0], style.obstacle_window[1], style.window_bgr))
        builder.add("obstacle", rect, rect, style.obstacle_height_m, bands, bgr)
    for wall in scenario.walls:
        dx, dy = wall.x2_m - wall.x1_m, wall.y2_m - wall.y1_m
        length = math.hypot(dx, dy)
        # Capsule ends (the physics shape) drawn square: flush at the corners of a block.
        rect = _rect(
            (wall.x1_m + wall.x2_m) / 2.0,
            (wall.y1_m + wall.y2_m) / 2.0,
            length / 2.0 + wall.thickness_m / 2.0,
            wall.thickness_m / 2.0,
            math.atan2(dy, dx),
        )
        builder.add("wall", rect, rect, style.wall_height_m, [(0.0, 1.0, style.wall_bgr)], style.wall_bgr)
    return builder.build()


def _wrap(angle: FloatArray) -> FloatArray:
    out: FloatArray = (angle + math.pi) % (2.0 * math.pi) - math.pi
    return out


def visibility_order(footprints: FloatArray, viewpoint_xy: FloatArray) -> list[int]:
    """Indices of disjoint convex footprints (N, 4, 2), farthest first in the order a viewer at
    ``viewpoint_xy`` sees them: whenever one hides part of another, it comes later.

    Exact for disjoint convex footprints seen from outside them (no cycles
    exist then); a cycle (touching footprints, rounding) is broken by distance.
    Beyond ``_MAX_ORDERED_SOLIDS`` solids, plain distance order (farthest first).
    """
    n = len(footprints)
    if n == 0:
        return []
    rel = footprints - viewpoint_xy[None, None, :]
    centre = _corner_mean(rel)
    distance = np.hypot(centre[:, 0], centre[:, 1])
    if n == 1:
        return [0]
    if n > _MAX_ORDERED_SOLIDS:
        # The pairwise test needs n^2 memory; so many solids in view are cones
        # far apart relative to their size, for which distance order is right.
        return [int(i) for i in np.argsort(-distance, kind="stable")]
    theta = np.arctan2(centre[:, 1], centre[:, 0])
    delta = _wrap(np.arctan2(rel[:, :, 1], rel[:, :, 0]) - theta[:, None])
    lo, hi = delta.min(axis=1), delta.max(axis=1)
    gap = _wrap(theta[None, :] - theta[:, None])  # j's centre direction seen from i's
    over_lo = np.maximum(lo[:, None], gap + lo[None, :])
    over_hi = np.minimum(hi[:, None], gap + hi[None, :])
    overlap = np.triu(over_hi > over_lo, k=1)
    ii, jj = np.nonzero(overlap)
    by_distance = np.argsort(-distance, kind="stable")
    if len(ii) == 0:
        return [int(i) for i in by_distance]
    psi = theta[ii] + 0.5 * (over_lo[ii, jj] + over_hi[ii, jj])
    ray = np.column_stack([np.cos(psi), np.sin(psi)])
    entry = _ray_entry(np.concatenate([rel[ii], rel[jj]]), np.concatenate([ray, ray]))  # one call for both
    i_farther = entry[: len(ii)] > entry[len(ii) :]
    fars = np.where(i_farther, ii, jj)
    nears = np.where(i_farther, jj, ii)
    rank = np.empty(n, dtype=np.int64)
    rank[by_distance] = np.arange(n)
    if np.all(rank[fars] < rank[nears]):
        # Distance order keeps every pair: it is what the sort below gives (its
        # farthest free solid is always the farthest left).
        return [int(i) for i in by_distance]
    before: list[list[int]] = [[] for _ in range(n)]  # before[a]: solids drawn after a
    indegree = [0] * n
    for far, near in zip(fars.tolist(), nears.tolist(), strict=True):
        before[far].append(near)
        indegree[near] += 1
    # Kahn's algorithm, farthest first among the free ones (deterministic).
    heap = [(-distance[i], i) for i in range(n) if indegree[i] == 0]
    heapq.heapify(heap)
    order: list[int] = []
    done = [False] * n
    while len(order) < n:
        if not heap:  # a cycle: release the farthest remaining
            rest = max((i for i in range(n) if not done[i]), key=lambda i: distance[i])
            indegree[rest] = 0
            heap.append((-distance[rest], rest))
        _, i = heapq.heappop(heap)
        if done[i]:
            continue
        done[i] = True
        order.append(i)
        for k in before[i]:
            indegree[k] -= 1
            if indegree[k] == 0 and not done[k]:
                heapq.heappush(heap, (-distance[k], k))
    return order


def _corner_mean(quads: FloatArray) -> FloatArray:
    """``quads.mean(axis=1)`` of (N, K, 2), bit for bit (numpy adds over that axis in order)."""
    out: FloatArray = quads[:, 0].copy()
    for k in range(1, quads.shape[1]):
        out += quads[:, k]
    out /= quads.shape[1]
    return out


def _ray_entry(quads: FloatArray, ray: FloatArray) -> FloatArray:
    """Distance along unit rays from the origin to where each ray enters its quad (M, 4, 2)."""
    a = quads
    b = _rolled(quads, 1)
    e = b - a
    denom = ray[:, None, 0] * e[:, :, 1] - ray[:, None, 1] * e[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[:, :, 0] * e[:, :, 1] - a[:, :, 1] * e[:, :, 0]) / denom
        s = (a[:, :, 0] * ray[:, None, 1] - a[:, :, 1] * ray[:, None, 0]) / denom
    valid = (np.abs(denom) > 1e-15) & (s >= -1e-9) & (s <= 1.0 + 1e-9) & (t >= 0.0)
    t = np.where(valid, t, np.inf)
    entry: FloatArray = t.min(axis=1)
    # A ray that misses (rounding at a grazing overlap) ranks by the nearest corner.
    miss = ~np.isfinite(entry)
    if np.any(miss):
        entry[miss] = np.hypot(quads[miss, :, 0], quads[miss, :, 1]).min(axis=1)
    return entry


# --- per-eye precomputation --------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class EyeView:
    """One eye's precomputed floor lookup, background and sensor state (see ``SceneRenderer.eye``)."""

    model: CameraModel
    key: int
    floor_map: tuple[npt.NDArray[np.int16], npt.NDArray[np.uint16]]  # atlas (col, row) of every pixel, fixed point
    background_mask: Image  # (H, W) 255 where no floor within range is seen
    floor_top_row: int  # rows above it see no floor (sky, the far wall): background only
    atlas_reach: tuple[tuple[int, int], ...]  # per atlas level, the (rows, cols) the floor lookup reads
    background: Image  # (H, W, 3)
    planes: FloatArray  # (5, 4) clip planes n . p + d >= 0 in the optical frame
    plane_norms: FloatArray  # (5,) |n| of each plane (signed distances for culling)
    unit_gains: FloatArray  # (3,) fixed white balance of this eye
    noise_bank: tuple[Image, Image] | None  # (H + pad, W + pad, 3) the noise's positive and negative parts


def _frustum_planes(model: CameraModel, near_m: float) -> FloatArray:
    """Clip planes (n, d) with n . p + d >= 0 inside: near, and |x| <= a z, |y| <= b z.

    ``a``, ``b`` bound the undistorted image border with a margin, and stay
    within the lens model's valid field (where its radial polynomial grows).
    """
    w, h = model.width_px, model.height_px
    border = np.vstack(
        [
            np.column_stack([np.linspace(-0.5, w - 0.5, 65), np.full(65, -0.5)]),
            np.column_stack([np.linspace(-0.5, w - 0.5, 65), np.full(65, h - 0.5)]),
            np.column_stack([np.full(37, -0.5), np.linspace(-0.5, h - 0.5, 37)]),
            np.column_stack([np.full(37, w - 0.5), np.linspace(-0.5, h - 0.5, 37)]),
        ]
    )
    xy = model.undistort_pixels(border)
    a = float(np.abs(xy[:, 0]).max()) * _FRUSTUM_MARGIN
    b = float(np.abs(xy[:, 1]).max()) * _FRUSTUM_MARGIN
    limit = model.max_field_radius
    if math.hypot(a, b) >= limit:
        # Keep the frustum's corner rays inside the valid field (shrinks only the margin
        # for the shipped lenses; a lens folding inside its image fails in pixel_rays).
        scale = 0.999 * limit / math.hypot(a, b)
        a, b = a * scale, b * scale
    return np.array(
        [
            [0.0, 0.0, 1.0, -near_m],
            [-1.0, 0.0, a, 0.0],
            [1.0, 0.0, a, 0.0],
            [0.0, -1.0, b, 0.0],
            [0.0, 1.0, b, 0.0],
        ]
    )


def _clip_polygon(poly: FloatArray, planes: FloatArray) -> FloatArray:
    """Sutherland-Hodgman clip of a planar polygon (K, 3) to n . p + d >= 0 for every plane."""
    for plane in planes:
        if len(poly) == 0:
            break
        dist = poly @ plane[:3] + plane[3]
        inside = dist >= 0.0
        if inside.all():
            continue
        out: list[FloatArray] = []
        k = len(poly)
        for i in range(k):
            j = (i + 1) % k
            if inside[i]:
                out.append(poly[i])
            if inside[i] != inside[j]:
                t = dist[i] / (dist[i] - dist[j])
                out.append(poly[i] + t * (poly[j] - poly[i]))
        poly = np.array(out).reshape(-1, 3)
    return poly


@dataclass(frozen=True, eq=False)
class _Drawable:
    """Solids with what culling and filling them needs, computed once."""

    solids: Solids
    centres_xy: FloatArray
    centres: FloatArray  # (N, 3) footprint centre at half height: the bounding sphere's centre
    radius: FloatArray
    sphere: FloatArray
    color_ids: npt.NDArray[np.int64]  # (F,) index into palette
    palette: list[tuple[float, ...]]
    textured: npt.NDArray[np.bool_]  # (N,) per solid: a box or a wall (textured), not a cone

    @staticmethod
    def of(solids: Solids) -> _Drawable:
        centres = solids.footprints.mean(axis=1)
        spread = solids.footprints - centres[:, None, :]
        radius = np.hypot(spread[:, :, 0], spread[:, :, 1]).max(axis=1, initial=0.0)
        sphere = np.hypot(radius, solids.heights / 2.0)
        # Whole levels, as cv2 rounds a fill colour: faces that look alike share a fill.
        q = np.clip(np.rint(solids.colors), 0, 255).astype(np.int64).reshape(-1, 3)
        packed, color_ids = np.unique((q[:, 0] << 16) | (q[:, 1] << 8) | q[:, 2], return_inverse=True)
        colors: list[tuple[float, ...]] = [
            (float(v >> 16), float((v >> 8) & 255), float(v & 255)) for v in packed.tolist()
        ]
        textured = np.array([kind != "cone" for kind in solids.kinds], dtype=bool)
        centres_3d = np.column_stack([centres, solids.heights / 2.0])
        ids = color_ids.reshape(-1).astype(np.int64)
        return _Drawable(solids, centres, centres_3d, radius, sphere, ids, colors, textured)


# --- the renderer ---------------------------------------------------------------------------


class SceneRenderer:
    """Renders eyes of a camera rig in one scenario (see the module docstring)."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        seed: int = 0,
        style: SceneStyle | None = None,
        sensor: SensorStyle | None = None,
    ) -> None:
        self.scenario = scenario
        self.seed = int(seed)
        self.style = style if style is not None else style_for(scenario)
        self.sensor = sensor if sensor is not None else SensorStyle()
        extent = _scenario_extent(scenario, self.style)
        self.texture = make_floor_texture(scenario, self.style.floor, extent, self.seed)
        self._static = static_solids(scenario, self.style)
        self._cone_templates = _cone_templates(self.style)
        self._standing = _Drawable.of(
            _join([cone_solids(self.style, ConeLayout.of(scenario.cones_xy)), self._static], self.style)
        )
        self.solids = self._standing.solids
        self._surface: Image | None = None
        if self.style.solid_texture > 0.0:
            # The pattern as a gain per channel, 1 + amplitude x pattern, in 1/_GAIN_ONE steps.
            pattern = _GAIN_ONE * (1.0 + self.style.solid_texture * _surface_texture(self.seed))
            gain = np.clip(np.rint(pattern), 0, 255).astype(np.uint8)
            self._surface = np.ascontiguousarray(cv2.merge([gain] * 3))
        self.atlas = FloorAtlas.covering(self.texture, self.style.max_range_m)
        self._atlas_lock = threading.Lock()
        self._atlas_cache: dict[tuple[tuple[float, float, float], tuple[tuple[int, int], ...]], Image] = {}
        # The texels of each atlas level that the eyes rendered so far read (see ``cover``).
        self._atlas_reach: tuple[tuple[int, int], ...] = ((0, 0),) * self.atlas.levels
        self._layout_cache: dict[bytes, _Drawable] = {}

    def drawable(self, cones: ConeLayout | None) -> _Drawable:
        """The scene's solids with ``cones`` (None: the scenario's, standing), built once per layout."""
        if cones is None:
            return self._standing
        key = cones.key()
        with self._atlas_lock:
            cached = self._layout_cache.get(key)
        if cached is not None:
            return cached
        cone_part = cone_solids(self.style, cones, self._cone_templates)
        drawable = _Drawable.of(_join([cone_part, self._static], self.style))
        with self._atlas_lock:
            self._layout_cache[key] = drawable
            while len(self._layout_cache) > _LAYOUT_CACHE:
                self._layout_cache.pop(next(iter(self._layout_cache)))
        return drawable

    # ---- per eye ----

    def eye(self, model: CameraModel) -> EyeView:
        """Precompute what rendering ``model`` needs (its rays meet the floor once, here)."""
        rays_cam = model.pixel_rays()
        rot = model.base_from_camera[:3, :3]
        centre = model.position_m
        if not centre[2] > 0.0:
            raise ValueError(f"camera {model.name!r} is not above the floor (z = {centre[2]:g} m)")
        rays = rays_cam @ rot.T  # (H, W, 3) in base_link
        down = rays[:, :, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(down < -1e-9, -centre[2] / down, np.inf)
        hit = rays[:, :, :2] * t[:, :, None] + centre[None, None, :2]
        ground_range = t * np.hypot(rays[:, :, 0], rays[:, :, 1])
        floor = np.isfinite(t) & (ground_range <= self.style.max_range_m)
        floor_xy = np.where(floor[:, :, None], hit, 0.0)

        # Mip level of every pixel from its floor footprint (geometric mean of
        # the two pixel axes: sharp across, a little aliasing along the depth),
        # then the finest atlas level whose square holds the point.
        du = np.gradient(floor_xy, axis=1)
        dv = np.gradient(floor_xy, axis=0)
        footprint = np.sqrt(np.hypot(du[:, :, 0], du[:, :, 1]) * np.hypot(dv[:, :, 0], dv[:, :, 1]))
        atlas = self.atlas
        with np.errstate(divide="ignore"):
            level = np.floor(np.log2(np.maximum(footprint, 1e-12) / self.texture.texel_m))
        level = np.clip(level, 0, atlas.levels - 1).astype(np.int64)
        reach = np.maximum(np.abs(floor_xy[:, :, 0]), np.abs(floor_xy[:, :, 1]))
        needed = np.full(level.shape, atlas.levels - 1, dtype=np.int64)
        for k in range(atlas.levels - 2, -1, -1):
            needed = np.where(reach <= atlas.half_size_m(k), k, needed)
        floor &= reach <= atlas.half_size_m(atlas.levels - 1)
        level = np.maximum(level, needed)
        # Fixed-point maps (1/32 texel): a third faster than float maps in cv2.remap.
        no_map2 = np.empty((0, 0), dtype=np.float32)
        map1, map2 = cv2.convertMaps(atlas.lookup(floor_xy, level).astype(np.float32), no_map2, cv2.CV_16SC2)
        floor_map = (np.asarray(map1, dtype=np.int16), np.asarray(map2, dtype=np.uint16))

        background = self._background(rays)
        background_mask = np.where(floor, 0, 255).astype(np.uint8)
        floor_rows = np.flatnonzero(floor.any(axis=1))
        floor_top_row = int(floor_rows[0]) if len(floor_rows) else model.height_px
        key = zlib.crc32(model.name.encode())
        rng = np.random.default_rng([self.seed, key, 0x5E75])
        unit_gains = np.exp(rng.standard_normal(3) * self.sensor.unit_white_balance_sigma)
        bank: tuple[Image, Image] | None = None
        if self.sensor.noise_std_dn > 0.0:
            noise = rng.standard_normal(
                (model.height_px + _NOISE_PAD_PX, model.width_px + _NOISE_PAD_PX, 3), dtype=np.float32
            )
            dn = np.clip(np.rint(noise * self.sensor.noise_std_dn), -255, 255)
            # Two saturating uint8 passes (add the positive part, subtract the
            # negative) give saturate(v + noise) exactly, at a third of the cost of one
            # signed pass (cv2.addWeighted goes through floats).
            bank = (np.maximum(dn, 0).astype(np.uint8), np.maximum(-dn, 0).astype(np.uint8))
        near = max(1e-4, _NEAR_FRACTION * centre[2])
        planes = _frustum_planes(model, near)
        view = EyeView(
            model=model,
            key=key,
            floor_map=floor_map,
            background_mask=background_mask,
            floor_top_row=floor_top_row,
            atlas_reach=atlas.reach_of(floor_map[0][floor_top_row:]),
            background=background,
            planes=planes,
            plane_norms=np.linalg.norm(planes[:, :3], axis=1),
            unit_gains=unit_gains,
            noise_bank=bank,
        )
        self.cover([view])
        return view

    def cover(self, views: Iterable[EyeView]) -> None:
        """Make this renderer's floor atlases hold every texel that ``views`` read (eyes prepared
        here are covered already; views prepared by another renderer of the scene are not)."""
        reach = self._atlas_reach
        wider = tuple(
            (max(rows, max((v.atlas_reach[k][0] for v in views), default=0)),
             max(cols, max((v.atlas_reach[k][1] for v in views), default=0)))
            for k, (rows, cols) in enumerate(reach)
        )  # fmt: skip
        if wider != reach:
            with self._atlas_lock:
                self._atlas_reach = tuple(
                    (max(a, c), max(b, d)) for (a, b), (c, d) in zip(self._atlas_reach, wider, strict=True)
                )

    def _background(self, rays_base: FloatArray) -> Image:
        """Far wall or sky by elevation; below the horizon the floor's mean colour."""
        style = self.style
        elevation = np.arcsin(np.clip(rays_base[:, :, 2], -1.0, 1.0)).astype(np.float32)
        up = np.clip(elevation * np.float32(3.0 / math.pi), 0.0, 1.0)[:, :, None]
        horizon = np.array(style.horizon_bgr, dtype=np.float32)
        zenith = np.array(style.zenith_bgr, dtype=np.float32)
        ground = np.array(self.texture.mean_bgr, dtype=np.float32)
        # Up to a degree below the horizon the far floor blends into it (haze).
        below = np.clip(-elevation * np.float32(180.0 / math.pi), 0.0, 1.0)[:, :, None]
        out = np.where(
            elevation[:, :, None] >= 0.0, horizon + (zenith - horizon) * up, horizon + (ground - horizon) * below
        )
        result: Image = np.rint(out).astype(np.uint8)
        return result

    # ---- per frame ----

    def render(
        self,
        view: EyeView,
        pose: Pose2D,
        *,
        sequence: int = 0,
        blur_from: Pose2D | None = None,
        cones: ConeLayout | None = None,
        atlas: Image | None = None,
        out: Image | None = None,
    ) -> Image:
        """The image (H, W, 3) BGR uint8 of ``view``'s eye with the car at ``pose`` (map frame).

        ``sequence`` (the frame number) draws the frame's exposure, white
        balance and noise; ``blur_from`` is the pose at the start of the
        exposure (motion blur with ``SensorStyle.motion_blur_subframes`` > 1);
        ``cones`` where the cones are now (None: where the scenario put them).
        ``atlas``: ``floor_atlas(pose)`` when the caller has it (built elsewhere,
        e.g. once for several processes); motion blur builds its own per sub-frame.
        ``out``: an (H, W, 3) uint8 array to render into (and return), e.g. a shared block.
        """
        shape = (view.model.height_px, view.model.width_px, 3)
        if out is not None and (out.shape != shape or out.dtype != np.uint8 or not out.flags.c_contiguous):
            raise ValueError(f"render: out is {out.shape} {out.dtype}, not a contiguous {shape} uint8 array")
        subframes = self.sensor.motion_blur_subframes
        scene = self.drawable(cones)
        if blur_from is None or subframes <= 1:
            image = self._render_scene(view, pose, scene, atlas)
        else:
            total = np.zeros((view.model.height_px, view.model.width_px, 3), dtype=np.float32)
            for k in range(subframes):
                f = k / (subframes - 1)
                dyaw = math.remainder(pose.yaw_rad - blur_from.yaw_rad, 2.0 * math.pi)
                sub = Pose2D(
                    blur_from.x_m + f * (pose.x_m - blur_from.x_m),
                    blur_from.y_m + f * (pose.y_m - blur_from.y_m),
                    blur_from.yaw_rad + f * dyaw,
                )
                cv2.accumulate(self._render_scene(view, sub, scene), total)
            image = np.clip(np.rint(total / subframes), 0, 255).astype(np.uint8)
        return self._sensor(view, image, sequence, out)

    def _render_scene(self, view: EyeView, pose: Pose2D, scene: _Drawable, atlas: Image | None = None) -> Image:
        model = view.model
        image = np.empty((model.height_px, model.width_px, 3), dtype=np.uint8)
        if atlas is None:
            self.cover([view])
            atlas = self.floor_atlas(pose)
        self.draw_floor(view, atlas, image)
        if scene.solids.count:
            self._draw_solids(view, pose, image, scene)
        return image

    def draw_floor(self, view: EyeView, atlas: Image, image: Image) -> None:
        """The floor (through the eye's fixed map into ``atlas``) and the background into ``image``."""
        top = view.floor_top_row
        # Rows that see no floor are background only: no lookup there (the upper
        # third of a camera looking at the horizon).
        image[:top] = view.background[:top]
        if top < len(image):
            below = image[top:]
            cv2.remap(
                atlas,
                view.floor_map[0][top:],
                view.floor_map[1][top:],
                cv2.INTER_LINEAR,
                dst=below,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=self.texture.mean_bgr,
            )
            cv2.copyTo(view.background[top:], view.background_mask[top:], below)

    def floor_atlas(self, pose: Pose2D) -> Image:
        """The floor around the car at ``pose`` (see ``FloorAtlas``), built once per pose.

        Safe from several threads: a new pose builds a new array, so an eye
        being rendered from an older one keeps reading it unchanged. It holds
        what the eyes covered so far read (``cover``).
        """
        reach = self._atlas_reach
        key = ((pose.x_m, pose.y_m, pose.yaw_rad), reach)
        with self._atlas_lock:
            cached = self._atlas_cache.get(key)
            if cached is not None:
                return cached
        image = self.atlas.build(self.texture, pose, reach=reach)
        with self._atlas_lock:
            self._atlas_cache[key] = image
            while len(self._atlas_cache) > _ATLAS_CACHE:
                self._atlas_cache.pop(next(iter(self._atlas_cache)))
        return image

    def build_atlas(self, pose: Pose2D, out: Image | None = None) -> Image:
        """``floor_atlas(pose)`` built anew (into ``out``, of ``atlas.shape``, if given), not cached."""
        return self.atlas.build(self.texture, pose, out=out, reach=self._atlas_reach)

    def _camera_in_map(self, view: EyeView, pose: Pose2D) -> tuple[FloatArray, FloatArray]:
        """Rotation camera_from_map (3, 3) and the camera position in the map (3,)."""
        c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
        map_from_base = np.array([[c, -s, 0.0, pose.x_m], [s, c, 0.0, pose.y_m], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]])
        map_from_camera = map_from_base @ view.model.base_from_camera
        rot = map_from_camera[:3, :3]
        return rot.T, map_from_camera[:3, 3]

    def _draw_solids(self, view: EyeView, pose: Pose2D, image: Image, scene: _Drawable | None = None) -> None:
        scene = scene if scene is not None else self._standing
        solids = scene.solids
        camera_from_map, position = self._camera_in_map(view, pose)
        planes = view.planes
        # Cull by range and by the bounding sphere against the clip frustum.
        rel = scene.centres_xy - position[None, :2]
        near_enough = np.hypot(rel[:, 0], rel[:, 1]) <= self.style.max_range_m + scene.radius
        cam = (scene.centres - position) @ camera_from_map.T
        signed = (cam @ planes[:, :3].T + planes[:, 3]) / view.plane_norms
        keep = np.flatnonzero(near_enough & np.all(signed >= -scene.sphere[:, None], axis=1))
        if len(keep) == 0:
            return
        order = keep[visibility_order(solids.footprints[keep], position[:2])]
        # The faces of the solids in that order: runs face_start[i]:face_start[i + 1].
        starts = solids.face_start[order]
        counts = solids.face_start[order + 1] - starts
        ends = np.cumsum(counts)
        face_ids = np.arange(int(ends[-1])) + np.repeat(starts - (ends - counts), counts)
        # Back faces off (convex solids: the rest do not overlap one another).
        facing = np.einsum("ij,ij->i", solids.normals[face_ids], position[None, :] - solids.centres[face_ids]) > 0.0
        face_ids = face_ids[facing]
        if len(face_ids) == 0:
            return
        verts = (solids.faces[face_ids] - position) @ camera_from_map.T  # (F, 4, 3) optical frame
        dist = verts @ planes[:, :3].T + planes[:, 3]  # (F, 4, 5)
        outside_one = np.any(np.all(dist < 0.0, axis=1), axis=1)
        inside_all = np.all(dist >= 0.0, axis=(1, 2))
        # Outlines: faces wholly inside the frustum whose projected edges are short
        # (most of them: far cones) stay one (P, 4, 2) array; the others (cut
        # edges, clipped faces) are a list.
        model = view.model
        inside = np.flatnonzero(inside_all)
        corner_px = _project(model, verts[inside].reshape(-1, 3)).reshape(-1, 4, 2)
        edge = corner_px - _rolled(corner_px, 1)
        plain = (edge**2).sum(axis=2).max(axis=1) <= _MAX_CHORD_PX**2
        plain_ids, plain_px = inside[plain], corner_px[plain]
        other_ids = inside[~plain].tolist()
        polygons = [verts[k] for k in other_ids]
        for k in np.flatnonzero(~inside_all & ~outside_one).tolist():
            clipped = _clip_polygon(verts[k], planes)
            if len(clipped) >= 3:
                other_ids.append(k)
                polygons.append(clipped)
        other_px = _outlines(model, polygons)
        n_plain = len(plain_ids)
        drawn = np.concatenate([plain_ids, np.array(other_ids, dtype=np.int64)])
        if len(drawn) == 0:
            return
        # Drawn faces in drawing order; position p is plain face sort[p] (< n_plain) or an other one.
        sort = np.argsort(drawn, kind="stable")
        drawn_ids = face_ids[drawn[sort]]
        face_lo, face_hi = plain_px.min(axis=1), plain_px.max(axis=1)
        if other_px:
            flat = np.concatenate(other_px)
            firsts = np.cumsum([0] + [len(o) for o in other_px[:-1]])
            face_lo = np.concatenate([face_lo, np.minimum.reduceat(flat, firsts, axis=0)])
            face_hi = np.concatenate([face_hi, np.maximum.reduceat(flat, firsts, axis=0)])

        def outline(p: int) -> FloatArray:
            j = int(sort[p])
            return plain_px[j] if j < n_plain else other_px[j - n_plain]

        # Faces of one solid are consecutive (drawn back to front, solid by solid).
        owner = np.searchsorted(solids.face_start, drawn_ids, side="right")
        breaks = np.flatnonzero(np.diff(owner)) + 1
        solid_first = np.concatenate([[0], breaks]).astype(np.int64)
        solid_last = np.concatenate([breaks, [len(drawn_ids)]]).astype(np.int64)
        low = np.minimum.reduceat(face_lo[sort], solid_first, axis=0)
        high = np.maximum.reduceat(face_hi[sort], solid_first, axis=0)
        box_px = np.prod(np.clip(high - low, 0.0, None) + 3.0, axis=1)
        sampled = (box_px >= _SUPERSAMPLE_MIN_PX) & (box_px <= _SUPERSAMPLE_MAX_PX)
        # Solids are drawn in levels: a solid's level is one above the highest
        # of the earlier solids whose boxes (anti-aliased reach included) it
        # meets, so that overlapping solids keep their order and solids of one
        # level are disjoint. The direct faces of a level are filled together,
        # one fillPoly per layer and colour (far cones: a few calls for all of them).
        reach = np.concatenate([low - 1.5, high + 1.5], axis=1)
        meets = (
            (reach[:, None, 0] < reach[None, :, 2])
            & (reach[None, :, 0] < reach[:, None, 2])
            & (reach[:, None, 1] < reach[None, :, 3])
            & (reach[None, :, 1] < reach[:, None, 3])
        )
        later, earlier = np.nonzero(np.tril(meets, k=-1))
        level = [0] * len(solid_first)
        for i, j in zip(later.tolist(), earlier.tolist(), strict=True):
            # Row-major: every j of solid i comes after all pairs of earlier solids.
            level[i] = max(level[i], level[j] + 1)
        batch_of = np.array(level, dtype=np.int64)
        levels = max(level) + 1
        sampled_at: list[list[int]] = [[] for _ in range(levels)]
        for i in np.flatnonzero(sampled).tolist():
            sampled_at[level[i]].append(i)
        steps = [step for b in range(levels) for step in [(False, b)] + [(True, i) for i in sampled_at[b]]]

        # Direct faces by (level, layer, colour): each group one fillPoly.
        solid_at = np.repeat(np.arange(len(solid_first)), solid_last - solid_first)  # by position
        direct = np.flatnonzero(~sampled[solid_at])
        groups: dict[int, list[tuple[tuple[float, ...], list[npt.NDArray[np.int32]]]]] = {}
        if len(direct):
            source = sort[direct]
            is_plain = source < n_plain
            fixed: list[npt.NDArray[np.int32]] = [np.empty((0, 2), np.int32)] * len(direct)
            plain_at = np.flatnonzero(is_plain)
            if len(plain_at):
                inset = _inset(plain_px[source[plain_at]], _AA_DILATION_PX)
                plain_fixed = np.rint(inset * float(1 << _SHIFT)).astype(np.int32)
                for q, f in zip(plain_at.tolist(), plain_fixed, strict=True):
                    fixed[q] = f
            other_at = np.flatnonzero(~is_plain).tolist()
            for q, f in zip(
                other_at, _inset_fixed([other_px[int(source[q]) - n_plain] for q in other_at]), strict=True
            ):
                fixed[q] = f
            solid_of = solid_at[direct]
            face = drawn_ids[direct]
            batch, layer, color = batch_of[solid_of], solids.layers[face], scene.color_ids[face]
            keys = np.lexsort((color, layer, batch))
            key_b, key_l, key_c = batch[keys], layer[keys], color[keys]
            # Runs of one (level, layer, colour) in that order, each one fillPoly.
            change = (key_b[1:] != key_b[:-1]) | (key_l[1:] != key_l[:-1]) | (key_c[1:] != key_c[:-1])
            cuts = [0, *(np.flatnonzero(change) + 1).tolist(), len(keys)]
            ordered = [fixed[q] for q in keys.tolist()]
            run_b, run_c = key_b.tolist(), key_c.tolist()
            for a, z in itertools.pairwise(cuts):
                groups.setdefault(run_b[a], []).append((scene.palette[run_c[a]], ordered[a:z]))
        for is_sampled, index in steps:
            if is_sampled:
                a, b = int(solid_first[index]), int(solid_last[index])
                faces = drawn_ids[a:b].tolist()
                _fill_supersampled(
                    image,
                    [outline(p) for p in range(a, b)],
                    [scene.palette[int(scene.color_ids[f])] for f in faces],
                    low[index],
                    high[index],
                )
            else:
                for color, outlines in groups.get(index, []):
                    cv2.fillPoly(image, outlines, color, cv2.LINE_AA, _SHIFT)
        if self.style.solid_texture > 0.0:
            textured = scene.textured[owner - 1]
            if textured.any():
                self._texture_faces(view, image, solids, drawn_ids, textured, outline, face_lo[sort], face_hi[sort],
                                    camera_from_map, position)  # fmt: skip

    def _texture_faces(
        self,
        view: EyeView,
        image: Image,
        solids: Solids,
        drawn_ids: npt.NDArray[np.int64],
        textured: npt.NDArray[np.bool_],
        outline: Any,
        lo: FloatArray,
        hi: FloatArray,
        camera_from_map: FloatArray,
        position: FloatArray,
    ) -> None:
        """Modulate the drawn box and wall faces by the surface texture at the point each pixel sees.

        Every face drawn over the textured ones' box is filled again, without anti-aliasing and
        in drawing order, into a label image (so what hides a face hides its texture); each
        labelled pixel's ray (``CameraModel.pixel_rays``) meets its face's plane, and the texture
        is looked up at that point in the face's own coordinates: it lies on the surface as the
        lens sees it, the same for both eyes.
        """
        height, width = image.shape[:2]
        x0 = max(0, math.floor(float(lo[textured, 0].min())) - 1)
        y0 = max(0, math.floor(float(lo[textured, 1].min())) - 1)
        x1 = min(width, math.ceil(float(hi[textured, 0].max())) + 2)
        y1 = min(height, math.ceil(float(hi[textured, 1].max())) + 2)
        if x1 <= x0 or y1 <= y0:
            return
        labels = np.full((y1 - y0, x1 - x0), -1, dtype=np.int32)
        scale = float(1 << _SHIFT)
        for p in range(len(drawn_ids)):
            if hi[p, 0] < x0 or lo[p, 0] >= x1 or hi[p, 1] < y0 or lo[p, 1] >= y1:
                continue
            poly = np.rint((outline(p) - (x0, y0)) * scale).astype(np.int32)
            cv2.fillPoly(labels, [poly], int(p) if textured[p] else -1, cv2.LINE_8, _SHIFT)
        surface = self._surface
        assert surface is not None
        rays_all = view.model.pixel_rays()
        texel = self.style.solid_texel_m
        step = _TEXTURE_STEP_PX
        for p in np.flatnonzero(textured).tolist():
            # The face's pixels in the label image's frame.
            fx0 = max(x0, math.floor(float(lo[p, 0])) - 1)
            fy0 = max(y0, math.floor(float(lo[p, 1])) - 1)
            fx1 = min(x1, math.ceil(float(hi[p, 0])) + 2)
            fy1 = min(y1, math.ceil(float(hi[p, 1])) + 2)
            if fx1 <= fx0 or fy1 <= fy0:
                continue
            mask = cv2.compare(labels[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0], p, cv2.CMP_EQ)
            if not cv2.countNonZero(mask):
                continue
            face = solids.faces[drawn_ids[p]]  # (4, 3) map frame
            origin = face[0]
            e_u = face[1] - face[0]
            e_u /= max(float(np.linalg.norm(e_u)), 1e-12)
            e_v = face[3] - face[0]
            e_v -= float(e_v @ e_u) * e_u
            e_v /= max(float(np.linalg.norm(e_v)), 1e-12)
            normal = solids.normals[drawn_ids[p]]
            # Face coordinates (texels) on a grid of every step-th pixel, where each ray meets the
            # face's plane; they vary smoothly over a planar face, so a bilinear warp fills in the rest.
            grid = rays_all[fy0 : fy1 + step : step, fx0 : fx1 + step : step] @ camera_from_map  # map frame
            with np.errstate(divide="ignore", invalid="ignore"):
                t = float((origin - position) @ normal) / (grid @ normal)
            point = position + grid * t[..., None] - origin
            shift = float(int(drawn_ids[p]) * 7919 % 4093)
            uv = np.stack([point @ e_u / texel + shift, point @ e_v / texel + 3.0 * shift], axis=-1)
            uv = np.nan_to_num(uv, nan=0.0, posinf=0.0, neginf=0.0)
            # Whole tiles off (the pattern repeats): texel coordinates within remap's fixed-point range.
            uv -= np.floor(uv.reshape(-1, 2).min(axis=0) / surface.shape[0]) * surface.shape[0]
            uv = uv.astype(np.float32)
            size = (fx1 - fx0, fy1 - fy0)
            inverse = np.array([[1.0 / step, 0.0, 0.0], [0.0, 1.0 / step, 0.0]])
            full = cv2.warpAffine(
                uv, inverse, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
            )
            gain = cv2.remap(surface, full, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            roi = image[fy0:fy1, fx0:fx1]
            cv2.copyTo(cv2.multiply(roi, gain, scale=1.0 / _GAIN_ONE), mask, roi)

    def _sensor(self, view: EyeView, image: Image, sequence: int, out: Image | None = None) -> Image:
        sensor = self.sensor
        rng = np.random.default_rng([self.seed, view.key, int(sequence) & 0xFFFFFFFF, int(sequence) >> 32])
        exposure = math.exp(float(rng.standard_normal()) * sensor.exposure_sigma)
        wander = np.exp(rng.standard_normal(3) * sensor.white_balance_sigma)
        gains = view.unit_gains * wander * exposure
        offset = rng.integers(0, _NOISE_PAD_PX, size=2)
        # np.allclose's test, without its overhead.
        if all(abs(g - 1.0) <= 1e-8 + 1e-5 for g in gains.tolist()) and sensor.black_level_dn == 0.0:
            if out is None:
                out = image
            else:
                np.copyto(out, image)
        else:
            # The black level lifts the darks; the gains scale the rest of the range.
            black = sensor.black_level_dn
            matrix = np.zeros((3, 4), dtype=np.float64)
            matrix[[0, 1, 2], [0, 1, 2]] = gains * (255.0 - black) / 255.0
            matrix[:, 3] = black
            out = np.asarray(cv2.transform(image, matrix, dst=out), dtype=np.uint8)
        if view.noise_bank is not None:
            h, w = out.shape[:2]
            dy, dx = int(offset[0]), int(offset[1])
            up, down = view.noise_bank
            cv2.add(out, up[dy : dy + h, dx : dx + w], dst=out)
            cv2.subtract(out, down[dy : dy + h, dx : dx + w], dst=out)
        return out


def _surface_texture(seed: int, size: int = 512) -> npt.NDArray[np.float32]:
    """A tileable surface pattern in about [-1, 1]: blotches of a few cm, print dots and grain."""
    rng = np.random.default_rng([seed, 0x5CF7])
    out = np.zeros((size, size), dtype=np.float32)
    for cell_px, weight in ((24.0, 0.45), (8.0, 0.35), (3.0, 0.2)):
        cells = round(size / cell_px)
        grid = rng.random((cells, cells), dtype=np.float32) * 2.0 - 1.0
        # Wrapped cubic upsampling keeps the tile seamless.
        tiled = np.tile(grid, (3, 3))
        big = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
        out += np.float32(weight) * big[size : 2 * size, size : 2 * size]
    out /= np.float32(max(1e-6, float(np.abs(out).max())))
    return np.ascontiguousarray(out)


def _outlines(model: CameraModel, polygons: list[FloatArray]) -> list[FloatArray]:
    """Pixel outlines (K', 2) of (K, 3) optical-frame polygons (in front of the camera).

    Each face's edges are cut into as many equal pieces as its longest
    projected edge needs for chords of at most ``_MAX_CHORD_PX``, so that the
    lens's bending of straight edges is drawn. Two ``cv2.projectPoints`` calls
    in all: the corners, then every cut.
    """
    if not polygons:
        return []
    by_size: dict[int, list[int]] = {}
    for k, p in enumerate(polygons):
        by_size.setdefault(len(p), []).append(k)
    out: list[FloatArray] = [np.empty((0, 2))] * len(polygons)
    stacks = [(group, np.stack([polygons[k] for k in group])) for group in by_size.values()]
    corner_px = _project(model, np.concatenate([stack.reshape(-1, 3) for _, stack in stacks]))
    cuts: list[tuple[list[int], int, FloatArray]] = []
    start = 0
    for group, stack in stacks:
        count, corners = stack.shape[0], stack.shape[1]
        px = corner_px[start : start + count * corners].reshape(count, corners, 2)
        start += count * corners
        edge = px - _rolled(px, 1)
        longest = np.sqrt((edge**2).sum(axis=2).max(axis=1))
        pieces = np.clip(np.ceil(longest / _MAX_CHORD_PX), 1, _MAX_EDGE_PIECES).astype(np.int64)
        for i, k in enumerate(group):
            out[k] = px[i]
        for m in np.unique(pieces[pieces > 1]).tolist():
            sub = np.flatnonzero(pieces == m)
            poly = stack[sub]
            f = (np.arange(m) / m)[None, None, :, None]
            pts = poly[:, :, None, :] * (1.0 - f) + _rolled(poly, 1)[:, :, None, :] * f  # (G, K, m, 3)
            cuts.append(([group[i] for i in sub.tolist()], corners * m, pts.reshape(-1, 3)))
    if cuts:
        cut_px = _project(model, np.concatenate([pts for _, _, pts in cuts]))
        start = 0
        for members, length, _ in cuts:
            block = cut_px[start : start + len(members) * length].reshape(len(members), length, 2)
            start += len(members) * length
            for k, outline in zip(members, block, strict=True):
                out[k] = outline
    return out


def _inset_fixed(polys: list[FloatArray]) -> list[npt.NDArray[np.int32]]:
    """Fixed-point outlines for ``cv2.fillPoly(..., LINE_AA)``: inset by its dilation (see ``_inset``)."""
    scale = float(1 << _SHIFT)
    out: list[npt.NDArray[np.int32]] = [np.empty((0, 2), np.int32)] * len(polys)
    by_size: dict[int, list[int]] = {}
    for k, p in enumerate(polys):
        by_size.setdefault(len(p), []).append(k)
    for group in by_size.values():
        fixed = np.rint(_inset(np.stack([polys[k] for k in group]), _AA_DILATION_PX) * scale).astype(np.int32)
        for k, outline in zip(group, fixed, strict=True):
            out[k] = outline
    return out


def _fill_supersampled(
    image: Image,
    polys: list[FloatArray],
    colors: list[tuple[float, ...]],
    low: FloatArray,
    high: FloatArray,
) -> None:
    """Draw one solid's faces (pixel outlines within ``low``..``high``, in order) over ``image``.

    The faces are filled 4 (2 for large solids) times finer without anti-aliasing,
    averaged down (``INTER_AREA``) and blended by their coverage: edges land
    within about 0.1 px of the projected ones and faces of one solid meet
    without seams. (OpenCV's anti-aliased fill, used for solids smaller than
    ``_SUPERSAMPLE_MIN_PX`` (far cones) or larger than ``_SUPERSAMPLE_MAX_PX``
    (walls, near boxes), quantizes horizontal edges to whole rows, up to
    0.5 px off.)
    """
    height, width = image.shape[:2]
    x0 = max(0, math.floor(low[0]) - 1)
    y0 = max(0, math.floor(low[1]) - 1)
    x1 = min(width, math.ceil(high[0]) + 2)
    y1 = min(height, math.ceil(high[1]) + 2)
    if x1 <= x0 or y1 <= y0:
        return
    w, h = x1 - x0, y1 - y0
    n = 4 if w * h <= _SUPERSAMPLE_FINE_MAX_PX else 2
    # Pixel centres map to supersample centres: X = (x + 0.5) n - 0.5.
    fine = np.rint(((np.concatenate(polys) - (x0, y0)) * n + (0.5 * n - 0.5)) * float(1 << _SHIFT)).astype(np.int32)
    patch = np.zeros((h * n, w * n, 4), dtype=np.uint8)
    start = 0
    for outline, color in zip(polys, colors, strict=True):
        stop = start + len(outline)
        cv2.fillPoly(patch, [fine[start:stop]], (*color[:3], 255.0), cv2.LINE_8, _SHIFT)
        start = stop
    while n > 1:
        n //= 2
        patch = np.asarray(cv2.resize(patch, (w * n, h * n), interpolation=cv2.INTER_AREA), dtype=np.uint8)
    small = patch
    roi = image[y0:y1, x0:x1]
    keep = cv2.cvtColor(255 - small[:, :, 3], cv2.COLOR_GRAY2BGR)
    cv2.add(cv2.multiply(roi, keep, scale=1.0 / 255.0), small[:, :, :3], dst=roi)


def _rolled(a: FloatArray, shift: int) -> FloatArray:
    """``np.roll(a, -shift, axis=1)`` for shift 1 or -1, without its overhead."""
    if shift == 1:
        return np.concatenate([a[:, 1:], a[:, :1]], axis=1)
    return np.concatenate([a[:, -1:], a[:, :-1]], axis=1)


def _row_sum(a: FloatArray) -> FloatArray:
    """``a.sum(axis=1)`` of (G, K) rows, bit for bit: numpy adds fewer than 8 terms in
    order (pairwise beyond), and a few column adds beat its loop per row."""
    k = a.shape[1]
    if not 2 <= k < 8:
        out: FloatArray = a.sum(axis=1)
        return out
    out = a[:, 0] + a[:, 1]
    for j in range(2, k):
        out += a[:, j]
    return out


def _signed_area(px: FloatArray) -> FloatArray:
    """Shoelace area of (G, K, 2) polygons, sign by orientation."""
    nxt = _rolled(px, 1)
    out: FloatArray = 0.5 * _row_sum(px[:, :, 0] * nxt[:, :, 1] - nxt[:, :, 0] * px[:, :, 1])
    return out


def _inset(px: FloatArray, delta_px: float) -> FloatArray:
    """(G, K, 2) polygons with every edge moved ``delta_px`` inwards (mitred corners).

    ``cv2.fillPoly`` with ``LINE_AA`` covers 0.5 to 0.8 px beyond each edge
    (its anti-aliased outline is centred on the edge and the fill reaches the
    edge); insetting by about that much puts the drawn edge where the
    projected one is. A face too thin to inset shrinks to its centroid (a dot of about
    the coverage it has).
    """
    # Corner by corner on (K, G) planes of x and y: the faces are a few hundred
    # quads per eye, and numpy's per-row steps (stacking, rolling, reducing
    # short rows) cost more than the arithmetic. Sums run in numpy's order.
    x, y = np.ascontiguousarray(px[:, :, 0].T), np.ascontiguousarray(px[:, :, 1].T)
    k = len(x)
    x_next, y_next = _next_corner(x, 1), _next_corner(y, 1)
    area = 0.5 * _corner_sum(x * y_next - x_next * y)
    orient = np.where(area >= 0.0, 1.0, -1.0)
    edge_x, edge_y = x_next - x, y_next - y
    length = np.maximum(np.hypot(edge_x, edge_y), 1e-9)
    # Inward normal of edge i (from vertex i to i + 1): left of it for a positive area (y down).
    normal_x, normal_y = orient * -edge_y / length, orient * edge_x / length
    before_x, before_y = _next_corner(normal_x, -1), _next_corner(normal_y, -1)  # edge ending at vertex i
    bend = np.maximum(1.0 + (before_x * normal_x + before_y * normal_y), 0.25)
    out_x = x + delta_px * ((before_x + normal_x) / bend)
    out_y = y + delta_px * ((before_y + normal_y) / bend)
    inset_area = 0.5 * _corner_sum(out_x * _next_corner(out_y, 1) - _next_corner(out_x, 1) * out_y)
    flipped = np.flatnonzero(inset_area * area <= 0.25 * np.abs(area))
    if len(flipped):
        fx, fy = x[:, flipped], y[:, flipped]
        centre_x, centre_y = _corner_sum(fx, ordered=True) / k, _corner_sum(fy, ordered=True) / k
        out_x[:, flipped] = centre_x + 0.01 * (fx - centre_x)
        out_y[:, flipped] = centre_y + 0.01 * (fy - centre_y)
    out: FloatArray = np.empty(px.shape)  # C order (np.stack would keep the planes' order)
    out[:, :, 0], out[:, :, 1] = out_x.T, out_y.T
    return out


def _next_corner(a: FloatArray, shift: int) -> FloatArray:
    """``np.roll(a, -shift, axis=0)`` of (K, G) corner planes, shift 1 or -1."""
    if shift == 1:
        return np.concatenate([a[1:], a[:1]])
    return np.concatenate([a[-1:], a[:-1]])


def _corner_sum(a: FloatArray, *, ordered: bool = False) -> FloatArray:
    """Sum over the K corners of (K, G) planes, bit for bit what numpy gives over a (G, K) row
    (``ordered``: over the corner axis of (G, K, 2), as ``mean`` adds it: always in order)."""
    if len(a) >= 8 and not ordered:
        out: FloatArray = np.ascontiguousarray(a.T).sum(axis=1)  # pairwise beyond 8 terms
        return out
    out = a[0].copy()
    for row in a[1:]:
        out += row
    return out


def _project(model: CameraModel, points_camera: FloatArray) -> FloatArray:
    """cv2.projectPoints of optical-frame points (all in front: clipped already)."""
    if len(points_camera) == 0:
        # OpenCV 4.11 answers an empty input with a one-element array.
        return np.empty((0, 2), dtype=np.float64)
    px, _ = cv2.projectPoints(
        np.ascontiguousarray(points_camera).reshape(-1, 1, 3),
        np.zeros(3),
        np.zeros(3),
        model.camera_matrix,
        model.dist_coeffs,
    )
    return np.asarray(px, dtype=np.float64).reshape(-1, 2)


def with_plain_floor(style: SceneStyle, bgr: BGR = (0, 0, 0)) -> SceneStyle:
    """``style`` with a flat uniform floor and no lines (for measuring what is drawn on it)."""
    floor = replace(
        style.floor,
        base_bgr=bgr,
        mottle_amplitude=0.0,
        grain_amplitude=0.0,
        tile_amplitude=0.0,
        seam_width_m=0.0,
        line_offsets_m=(),
    )
    return replace(style, floor=floor)


def render_eye(renderer: SceneRenderer, model: CameraModel, pose: Pose2D, **kwargs: Any) -> Image:
    """One-off render of ``model`` (precomputes its view each call: use ``eye`` + ``render`` in loops)."""
    return renderer.render(renderer.eye(model), pose, **kwargs)
