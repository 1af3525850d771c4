"""The bird's-eye top view: the cameras' left eyes on the floor around the car, with what matters drawn on top.

The floor is the plane z = 0 of base_link. A camera images it through a
homography: a floor point (x, y, 0) is at the undistorted pixel
``H (x, y, 1)`` with ``H = K [r1 r2 t]`` (``r1``, ``r2`` the first two
columns of the camera's rotation from base_link, ``t`` its translation:
``CameraModel.camera_from_base``), up to scale, the third component being the
point's depth. Two constructions give ``H``:

- from the calibration and the pose in the rig (``pose_homography``), as
  ``avapp.pipeline.ground`` puts detections on the floor;
- the study's: four floor points A, B, C, D forming a square, projected
  into the image with the calibrated projection matrix ``P = K [R | t]``,
  define the top-view frame, and ``cv2.findHomography`` fits the homography
  (least squares, then Levenberg-Marquardt refinement; ``square_homography``).
  For a camera whose pose was never measured the four points come from one
  of its images instead (``avapp topview-calibrate``, ``avapp.view.calibrate``).

Both agree on a calibrated rig (``tests/unit/test_topview.py``).

The top view (``TopViewFrame``) is a square image, x forward up the image, y
left to the image's left, the car's centre (base_link's origin) in the
middle. For each camera the homography from top-view pixels to the
undistorted image and the lens's distortion are fused into one ``cv2.remap``
table (fixed point), computed once per camera and image size
(``CameraWarp``). Where cameras overlap (the corners of the car), each
pixel is the camera's that sees it nearest its heading, and across the seam
between two cameras (and towards the border of what one sees) they are
blended over ``feather_m`` of floor (``blend_weights``), so the seams do not
show as edges and a cone in an overlap is drawn once.

What stands on the floor is drawn where the floor behind it is: a cone's
foot is where the cone stands, its tip is smeared away from the camera.
The overlays (``draw_overlays``) are drawn in base_link coordinates: the car,
the detected cones, the path of the current steering (kinematic arc from the
wheelbase) and the collision watchdog's stop zone. Everything here is
numpy and OpenCV, called from an executor; no state but the tables.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.camera import CameraModel, Rig
from avapp.messages import CollisionVerdict, ConeDetections
from avapp.vehicle import VehicleParams

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

# Floor points nearer the horizon than this (depth per unit of distance along the floor) are left
# out: a pixel there covers metres of floor.
_MIN_DEPTH_M = 0.02
# Default feather of the seams, m on the floor.
FEATHER_M = 0.15
# A share this close to 1 is a camera's alone (float32 rounding of w / sum w).
_SOLO_WEIGHT = 1.0 - 1e-6
# Where a remap table points for a pixel the camera does not give (outside any image).
_OUTSIDE_PX = -10.0
# BGR colours of the overlays.
_CAR_BGR = (60, 60, 60)
_CAR_EDGE_BGR = (230, 230, 230)
_WHEEL_BGR = (20, 20, 20)
_CONE_BGR = (0, 140, 255)
_PATH_BGR = (255, 200, 0)
_STOP_BGR = (0, 0, 255)
_WARN_BGR = (0, 170, 255)
_CLEAR_BGR = (0, 220, 120)
_UNSEEN_BGR = (40, 40, 40)


@dataclass(frozen=True)
class TopViewFrame:
    """The top-view image: ``size_px`` square, ``px_per_m``, base_link's origin at its centre.

    Pixel (c, r) (column, row; centres at integers) shows the floor point
    x = (r0 - r) / s, y = (c0 - c) / s with (c0, r0) the image centre.
    """

    size_px: int
    px_per_m: float

    @staticmethod
    def covering(range_m: float, size_px: int) -> TopViewFrame:
        """The frame that shows ``range_m`` ahead, behind and to each side of the car's centre."""
        if not (range_m > 0.0 and size_px > 1):
            raise ValueError(f"a top view needs range_m > 0 and size_px > 1, got {range_m!r}, {size_px!r}")
        return TopViewFrame(size_px, size_px / (2.0 * range_m))

    @property
    def centre_px(self) -> float:
        return (self.size_px - 1) / 2.0

    @property
    def top_from_floor(self) -> FloatArray:
        """3x3: floor (x, y, 1) in m to top-view pixel (c, r, 1)."""
        s, c0 = self.px_per_m, self.centre_px
        return np.array([[0.0, -s, c0], [-s, 0.0, c0], [0.0, 0.0, 1.0]])

    @property
    def floor_from_top(self) -> FloatArray:
        """3x3: top-view pixel (c, r, 1) to floor (x, y, 1) in m."""
        s, c0 = self.px_per_m, self.centre_px
        return np.array([[0.0, -1.0 / s, c0 / s], [-1.0 / s, 0.0, c0 / s], [0.0, 0.0, 1.0]])

    def pixels(self, xy_m: npt.ArrayLike) -> FloatArray:
        """Top-view pixels (N, 2) (column, row) of floor points (N, 2) in base_link."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        c0, s = self.centre_px, self.px_per_m
        return np.column_stack([c0 - s * xy[:, 1], c0 - s * xy[:, 0]])

    def floor(self, pixels: npt.ArrayLike) -> FloatArray:
        """Floor points (N, 2) in base_link of top-view pixels (N, 2)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        c0, s = self.centre_px, self.px_per_m
        return np.column_stack([(c0 - px[:, 1]) / s, (c0 - px[:, 0]) / s])


# --- the two constructions of the ground homography ------------------------------------------


def pose_homography(camera: CameraModel) -> FloatArray:
    """3x3 ``H``: floor (x, y, 1) in base_link to undistorted pixels (u w, v w, w), w the depth (m)."""
    camera_from_base = camera.camera_from_base
    plane = np.column_stack([camera_from_base[:3, 0], camera_from_base[:3, 1], camera_from_base[:3, 3]])
    out: FloatArray = camera.camera_matrix @ plane
    return out


def projection_matrix(camera: CameraModel) -> FloatArray:
    """The calibrated projection matrix ``P = K [R | t]`` (3x4) of base_link points to undistorted pixels."""
    out: FloatArray = camera.camera_matrix @ camera.camera_from_base[:3, :]
    return out


def default_square(camera: CameraModel, side_m: float = 0.4) -> FloatArray:
    """Floor square A, B, C, D (4, 2) in base_link, counter-clockwise, centred on the floor point
    ``side_m`` beyond the nearest floor the camera sees along its heading (in view of the eye)."""
    axis = camera.optical_axis[:2]
    heading = axis / np.linalg.norm(axis)
    normal = np.array([-heading[1], heading[0]])
    centre = camera.position_m[:2] + heading * (camera.position_m[2] / math.tan(0.3) + side_m)
    h = side_m / 2.0
    corners = [(-h, -h), (h, -h), (h, h), (-h, h)]
    return np.array([centre + a * heading + b * normal for a, b in corners])


def fit_homography(src: npt.ArrayLike, dst: npt.ArrayLike) -> FloatArray:
    """``cv2.findHomography`` of point pairs (N >= 4), method 0: least squares on all points, then
    Levenberg-Marquardt refinement of the reprojection error. Raises ``ValueError`` when degenerate."""
    a = np.ascontiguousarray(np.asarray(src, dtype=np.float64).reshape(-1, 1, 2))
    b = np.ascontiguousarray(np.asarray(dst, dtype=np.float64).reshape(-1, 1, 2))
    if len(a) < 4 or len(a) != len(b):
        raise ValueError(f"a homography needs at least 4 point pairs, got {len(a)} and {len(b)}")
    homography, _ = cv2.findHomography(a, b, 0)
    if homography is None or not np.all(np.isfinite(homography)):
        raise ValueError("the points do not define a homography (three of them on a line?)")
    return np.asarray(homography, dtype=np.float64)


def square_homography(camera: CameraModel, frame: TopViewFrame, square_xy_m: npt.ArrayLike) -> FloatArray:
    """The study's construction: 3x3 from top-view pixels (c, r, 1) to undistorted pixels of ``camera``.

    The floor points A, B, C, D are projected with ``projection_matrix`` and
    placed in the top-view frame; ``fit_homography`` maps the one onto the
    other. The result's scale makes the third component the points' depth
    sign (positive in front), as ``pose_homography``'s.
    """
    square = np.asarray(square_xy_m, dtype=np.float64).reshape(-1, 2)
    points = np.column_stack([square, np.zeros(len(square)), np.ones(len(square))])
    projected = points @ projection_matrix(camera).T
    if not np.all(projected[:, 2] > 0.0):
        raise ValueError(f"camera {camera.name!r}: the square is not in front of the camera")
    image_px = projected[:, :2] / projected[:, 2:3]
    return oriented(fit_homography(frame.pixels(square), image_px), frame.pixels(square))


def oriented(homography: FloatArray, src_points: npt.ArrayLike) -> FloatArray:
    """``homography`` scaled so that it maps ``src_points`` to a positive third component (in front)."""
    src = np.asarray(src_points, dtype=np.float64).reshape(-1, 2)
    w = np.column_stack([src, np.ones(len(src))]) @ homography[2]
    return homography if float(np.median(w)) > 0.0 else -homography


def normalized(homography: FloatArray) -> FloatArray:
    """``homography`` scaled to unit Frobenius norm with a positive bottom-right entry (to compare two)."""
    h: FloatArray = homography / np.linalg.norm(homography)
    return h if h[2, 2] >= 0.0 else -h


# --- one remap table per camera ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CameraWarp:
    """One eye's contribution to the top view: fixed-point remap table and blend weights over ``roi``.

    ``roi`` = (row0, row1, col0, col1) of the top view where the eye has
    weight; ``map1``/``map2`` the ``cv2.convertMaps`` table over it;
    ``weight`` (rows, cols, 1) float32 its share of each pixel (the shares
    of all cameras add up to 1 where any sees the floor). The table comes
    in two parts: ``map1``/``map2`` over ``roi`` for the pixels that are the
    camera's alone (remapped straight into the top view; the others point
    outside the image and are left as they are), and ``seam_map1``/
    ``seam_map2`` (K, 1) for the K seam pixels (``seam_index``: flat indices
    within ``roi``) blended with ``seam_weight``. ``source_px`` the image
    pixels (float, top-view size; NaN where unseen) for tests.
    """

    name: str
    width_px: int
    height_px: int
    roi: tuple[int, int, int, int]
    map1: npt.NDArray[np.int16]
    map2: npt.NDArray[np.uint16]
    weight: npt.NDArray[np.float32]
    source_px: npt.NDArray[np.float32]
    seam_map1: npt.NDArray[np.int16]
    seam_map2: npt.NDArray[np.uint16]
    seam_index: npt.NDArray[np.intp]
    seam_weight: npt.NDArray[np.float32]


def source_pixels(
    camera: CameraModel, image_from_top: FloatArray, frame: TopViewFrame, *, max_range_m: float = math.inf
) -> npt.NDArray[np.float32]:
    """(S, S, 2) distorted pixels of ``camera`` where each top-view pixel's floor point is imaged;
    NaN where it is not (behind, beyond the lens's field, outside the image, farther than ``max_range_m``).

    ``image_from_top`` maps top-view pixels to undistorted pixels (either
    construction); the undistorted pixel goes through ``K^-1`` and the lens
    (``CameraModel.distort_project``): undistortion and warp in one table.
    """
    n = frame.size_px
    cols, rows = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    top = np.stack([cols.ravel(), rows.ravel(), np.ones(n * n)], axis=1)
    rays = top @ (np.linalg.inv(camera.camera_matrix) @ image_from_top).T  # (x w, y w, w), w the depth
    depth = rays[:, 2]
    floor = top @ frame.floor_from_top.T
    ground_range = np.hypot(floor[:, 0] - camera.position_m[0], floor[:, 1] - camera.position_m[1])
    keep = (depth > _MIN_DEPTH_M) & (ground_range <= max_range_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = rays[:, :2] / depth[:, None]
    keep &= np.hypot(xy[:, 0], xy[:, 1]) <= camera.max_field_radius
    out = np.full((n * n, 2), np.nan)
    if np.any(keep):
        px = camera.distort_project(np.column_stack([xy[keep], np.ones(int(keep.sum()))]))
        inside = (
            (px[:, 0] >= 0.0)
            & (px[:, 0] <= camera.width_px - 1.0)
            & (px[:, 1] >= 0.0)
            & (px[:, 1] <= camera.height_px - 1.0)
        )
        px[~inside] = np.nan
        out[keep] = px
    result: npt.NDArray[np.float32] = out.reshape(n, n, 2).astype(np.float32)
    return result


def blend_weights(
    masks: Sequence[npt.NDArray[np.bool_]],
    cameras: Sequence[CameraModel],
    frame: TopViewFrame,
    feather_m: float,
) -> list[npt.NDArray[np.float32]]:
    """Each camera's share of each pixel (0 where none sees the floor; the shares add up to 1).

    A pixel belongs to the camera that sees it nearest its heading (the
    smallest bearing off its optical axis, on the floor), so where two
    cameras overlap each shows its own side and a cone is not drawn twice.
    Across the line where two cameras' bearings are equal, and towards the
    border of what a camera sees, the shares fade over ``feather_m`` of floor.
    """
    n = frame.size_px
    cols, rows = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    floor = frame.floor(np.column_stack([cols.ravel(), rows.ravel()])).reshape(n, n, 2)
    feather_px = max(feather_m * frame.px_per_m, 1.0)
    off_axis: list[FloatArray] = []
    ranges: list[FloatArray] = []
    for mask, camera in zip(masks, cameras, strict=True):
        heading = math.atan2(camera.optical_axis[1], camera.optical_axis[0])
        away = floor - camera.position_m[:2]
        bearing = np.abs(
            np.remainder(np.arctan2(away[..., 1], away[..., 0]) - heading + math.pi, 2 * math.pi) - math.pi
        )
        off_axis.append(np.where(mask, bearing, np.inf))
        ranges.append(np.hypot(away[..., 0], away[..., 1]))
    best = np.min(off_axis, axis=0) if off_axis else np.zeros((n, n))
    raw: list[FloatArray] = []
    for mask, angle, distance in zip(masks, off_axis, ranges, strict=True):
        padded = np.pad(mask.astype(np.uint8), 1, constant_values=0)
        edge = np.minimum(cv2.distanceTransform(padded, cv2.DIST_L2, 3)[1:-1, 1:-1] / feather_px, 1.0)
        with np.errstate(invalid="ignore"):
            side = np.clip(1.0 - (angle - best) * distance / feather_m, 0.0, 1.0)
        raw.append(np.where(mask, edge * side, 0.0))
    total = np.sum(raw, axis=0) if raw else np.zeros((n, n))
    with np.errstate(divide="ignore", invalid="ignore"):
        return [np.where(total > 0.0, w / total, 0.0).astype(np.float32) for w in raw]


def make_warp(
    name: str, camera: CameraModel, pixels: npt.NDArray[np.float32], weight: npt.NDArray[np.float32]
) -> CameraWarp:
    """The fixed-point table of ``pixels`` (top-view size) over the region where ``weight`` > 0."""
    rows = np.flatnonzero(weight.any(axis=1))
    cols = np.flatnonzero(weight.any(axis=0))
    roi = (0, 0, 0, 0) if len(rows) == 0 else (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)
    r0, r1, c0, c1 = roi
    share = np.ascontiguousarray(weight[r0:r1, c0:c1, None])
    solo = share[:, :, 0] >= _SOLO_WEIGHT
    seam_index = np.flatnonzero((share[:, :, 0] > 0.0) & ~solo)
    table = np.nan_to_num(pixels[r0:r1, c0:c1], nan=_OUTSIDE_PX)  # unseen: outside the image
    seam_table = np.ascontiguousarray(table.reshape(-1, 2)[seam_index].reshape(-1, 1, 2))
    table[~solo] = _OUTSIDE_PX  # the seams are blended apart, the rest is another camera's
    map1, map2 = _fixed_point(table)
    seam_map1, seam_map2 = _fixed_point(seam_table)
    return CameraWarp(
        name=name,
        width_px=camera.width_px,
        height_px=camera.height_px,
        roi=roi,
        map1=map1,
        map2=map2,
        weight=share,
        source_px=pixels,
        seam_map1=seam_map1,
        seam_map2=seam_map2,
        seam_index=seam_index,
        seam_weight=share.reshape(-1, 1)[seam_index],
    )


def _fixed_point(table: npt.NDArray[np.float32]) -> tuple[npt.NDArray[np.int16], npt.NDArray[np.uint16]]:
    """``cv2.convertMaps`` of a (rows, cols, 2) float table to OpenCV's fixed point (1/32 px; faster)."""
    if table.size == 0:
        return np.zeros((*table.shape[:2], 2), np.int16), np.zeros(table.shape[:2], np.uint16)
    no_map2 = np.empty((0, 0), dtype=np.float32)
    map1, map2 = cv2.convertMaps(np.ascontiguousarray(table, dtype=np.float32), no_map2, cv2.CV_16SC2)
    return np.asarray(map1, dtype=np.int16), np.asarray(map2, dtype=np.uint16)


class TopView:
    """The top view of a rig's left eyes (one per pair), at the eyes' image size.

    ``homographies`` (pair name -> 3x3 floor to undistorted pixels, at the
    eye's calibrated size) replaces a pair's pose where it was calibrated
    on the floor (``avapp topview-calibrate``); otherwise ``pose_homography``.
    """

    def __init__(
        self,
        rig: Rig,
        frame: TopViewFrame,
        *,
        image_size_px: tuple[int, int] | None = None,
        homographies: Mapping[str, FloatArray] | None = None,
        feather_m: float = FEATHER_M,
    ) -> None:
        self.rig = rig
        self.frame = frame
        given = dict(homographies or {})
        cameras: dict[str, CameraModel] = {}
        image_from_top: dict[str, FloatArray] = {}
        for pair in rig.pairs:
            eye = pair.left
            h = np.asarray(given[pair.name], dtype=np.float64) if pair.name in given else pose_homography(eye)
            if image_size_px is not None:
                scaled = eye.scaled(*image_size_px)
                # Pixel centres stay centres under scaling: the same map as CameraModel.scaled.
                h = _scale_pixels(eye, scaled) @ h
                eye = scaled
            cameras[pair.name] = eye
            image_from_top[pair.name] = h @ frame.floor_from_top
        self.cameras = cameras
        self.image_from_top = image_from_top
        pixels = {name: source_pixels(cameras[name], image_from_top[name], frame) for name in cameras}
        masks = [np.all(np.isfinite(p), axis=2) for p in pixels.values()]
        weights = blend_weights(masks, [cameras[name] for name in pixels], frame, feather_m)
        self.warps = [
            make_warp(name, cameras[name], pixels[name], weight) for name, weight in zip(pixels, weights, strict=True)
        ]
        coverage = np.sum([np.asarray(w) for w in weights], axis=0)
        self.unseen: npt.NDArray[np.bool_] = coverage <= 0.0
        # The seams' pixels (flat top-view indices) and, per camera, where its seam pixels are among them.
        n = frame.size_px
        per_camera = []
        for warp in self.warps:
            r0, _, c0, c1 = warp.roi
            rows, cols = np.divmod(warp.seam_index, max(c1 - c0, 1))
            per_camera.append((rows + r0) * n + cols + c0)
        self._seam_pixels = np.unique(np.concatenate(per_camera)) if per_camera else np.zeros(0, np.intp)
        self._seam_slots = [np.searchsorted(self._seam_pixels, p) for p in per_camera]
        self._seam_acc = np.zeros((len(self._seam_pixels), 3), dtype=np.float32)

    def weight(self, name: str) -> npt.NDArray[np.float32]:
        """The camera's share (top-view size) of each pixel."""
        warp = next(w for w in self.warps if w.name == name)
        out = np.zeros((self.frame.size_px, self.frame.size_px), dtype=np.float32)
        r0, r1, c0, c1 = warp.roi
        out[r0:r1, c0:c1] = warp.weight[:, :, 0]
        return out

    def compose(self, images: Mapping[str, Image | None]) -> Image:
        """The blended top view (BGR uint8) of the left-eye images by pair name (missing: left dark)."""
        n = self.frame.size_px
        out: Image = np.empty((n, n, 3), dtype=np.uint8)
        out[:] = _UNSEEN_BGR
        seam = self._seam_acc
        seam[:] = 0.5  # rounds the blend to the nearest value
        for warp, slots in zip(self.warps, self._seam_slots, strict=True):
            image = images.get(warp.name)
            r0, r1, c0, c1 = warp.roi
            if image is None or r1 <= r0:
                continue
            if image.shape[:2] != (warp.height_px, warp.width_px):
                raise ValueError(
                    f"camera {warp.name!r}: image {image.shape[1]}x{image.shape[0]} px, the top view was "
                    f"made for {warp.width_px}x{warp.height_px}"
                )
            # In place: the camera's own pixels are written, the rest point outside and stay.
            cv2.remap(
                image, warp.map1, warp.map2, cv2.INTER_LINEAR, dst=out[r0:r1, c0:c1], borderMode=cv2.BORDER_TRANSPARENT
            )
            if len(slots):
                values = cv2.remap(image, warp.seam_map1, warp.seam_map2, cv2.INTER_LINEAR)
                seam[slots] += values.reshape(-1, 3) * warp.seam_weight
        out.reshape(-1, 3)[self._seam_pixels] = seam.astype(np.uint8)
        return out


def _scale_pixels(model: CameraModel, scaled: CameraModel) -> FloatArray:
    """3x3 taking undistorted pixels of ``model`` to those of ``scaled`` (same lens, other size)."""
    out: FloatArray = scaled.camera_matrix @ np.linalg.inv(model.camera_matrix)
    return out


# --- overlays ------------------------------------------------------------------------------


def arc_poses(curvature_1pm: float, distances_m: FloatArray) -> FloatArray:
    """(N, 3) poses x, y, yaw after moving ``distances_m`` (signed: negative reverses) along a circle
    of ``curvature_1pm`` from the origin heading along +x."""
    s = np.asarray(distances_m, dtype=np.float64)
    k = curvature_1pm
    yaw = k * s
    if abs(k) < 1e-9:
        return np.column_stack([s, np.zeros_like(s), np.zeros_like(s)])
    return np.column_stack([np.sin(yaw) / k, (1.0 - np.cos(yaw)) / k, yaw])


def rear_axle_curvature(steer_angle_rad: float, wheelbase_m: float) -> float:
    """The kinematic bicycle's path curvature at the rear axle: tan(delta) / wheelbase."""
    return math.tan(steer_angle_rad) / wheelbase_m


def predicted_path(
    steer_angle_rad: float, vehicle: VehicleParams, length_m: float, *, direction: int = 1, step_m: float = 0.02
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Where the car's centre and its two outer edges go for ``steer_angle_rad`` (kinematic arc of the
    rear axle), base_link (N, 2) each: centre, left edge, right edge of the leading end of the body."""
    k = rear_axle_curvature(steer_angle_rad, vehicle.wheelbase_m)
    n = max(2, math.ceil(length_m / step_m) + 1)
    poses = arc_poses(k, direction * np.linspace(0.0, length_m, n))
    lead_m = vehicle.cg_to_rear_m + (vehicle.body_length_m / 2.0 if direction > 0 else -vehicle.body_length_m / 2.0)
    half_w = vehicle.body_width_m / 2.0
    cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    rear = poses[:, :2] + np.array([-vehicle.cg_to_rear_m, 0.0])

    def body_point(ax: float, ay: float) -> FloatArray:
        return np.column_stack([rear[:, 0] + ax * cos - ay * sin, rear[:, 1] + ax * sin + ay * cos])

    centre = body_point(vehicle.cg_to_rear_m, 0.0)
    return centre, body_point(lead_m, half_w), body_point(lead_m, -half_w)


def footprint(vehicle: VehicleParams, x_m: float = 0.0, y_m: float = 0.0, yaw_rad: float = 0.0) -> FloatArray:
    """The body's four corners (4, 2) with its centre at (x, y) turned by ``yaw_rad``."""
    hl, hw = vehicle.body_length_m / 2.0, vehicle.body_width_m / 2.0
    corners = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    out: FloatArray = corners @ np.array([[c, s], [-s, c]]) + np.array([x_m, y_m])
    return out


def stop_zone(verdict: CollisionVerdict, vehicle: VehicleParams, *, step_m: float = 0.02) -> list[FloatArray]:
    """The body's footprints (base_link) swept along the verdict's arc for its stopping distance."""
    distance = verdict.stopping_distance_m
    if not (math.isfinite(distance) and distance > 0.0 and math.isfinite(verdict.curvature_1pm)):
        return []
    n = max(2, math.ceil(distance / step_m) + 1)
    direction = -1.0 if verdict.direction < 0 else 1.0
    poses = arc_poses(verdict.curvature_1pm, direction * np.linspace(0.0, distance, n))
    return [footprint(vehicle, *pose) for pose in poses]


@dataclass(frozen=True)
class Overlays:
    """What is drawn over the floor: the latest of each topic (None: nothing drawn)."""

    cones: ConeDetections | None = None
    steer_angle_rad: float | None = None
    direction: int = 1  # +1 forward, -1 reverse: the way the duty drives the car
    verdict: CollisionVerdict | None = None


def draw_overlays(
    image: Image, frame: TopViewFrame, vehicle: VehicleParams, overlays: Overlays, *, path_length_m: float
) -> Image:
    """Draw the stop zone, the predicted path, the cones and the car on ``image`` (in place)."""
    shift = 4
    scale = float(1 << shift)

    def fixed(xy: FloatArray) -> npt.NDArray[np.int32]:
        px: npt.NDArray[np.int32] = np.rint(frame.pixels(xy) * scale).astype(np.int32)
        return px

    verdict = overlays.verdict
    if verdict is not None:
        zone = stop_zone(verdict, vehicle)
        if zone:
            colour = _STOP_BGR if verdict.brake else _WARN_BGR if verdict.warn else _CLEAR_BGR
            layer = image.copy()
            cv2.fillPoly(layer, [fixed(f) for f in zone], colour, cv2.LINE_AA, shift)
            cv2.addWeighted(layer, 0.35, image, 0.65, 0.0, dst=image)
            if math.isfinite(verdict.contact_distance_m):
                direction = -1.0 if verdict.direction < 0 else 1.0
                pose = arc_poses(verdict.curvature_1pm, np.array([direction * verdict.contact_distance_m]))[0]
                corners = footprint(vehicle, *pose)
                edge = corners[[0, 3]] if direction > 0 else corners[[1, 2]]
                cv2.polylines(image, [fixed(edge)], False, _STOP_BGR, 3, cv2.LINE_AA, shift)
    if overlays.steer_angle_rad is not None and math.isfinite(overlays.steer_angle_rad):
        centre, left, right = predicted_path(
            overlays.steer_angle_rad, vehicle, path_length_m, direction=-1 if overlays.direction < 0 else 1
        )
        for line, width in ((left, 2), (right, 2), (centre, 1)):
            cv2.polylines(image, [fixed(line)], False, _PATH_BGR, width, cv2.LINE_AA, shift)
        for k in range(1, int(path_length_m / 0.5) + 1):  # a tick every 0.5 m
            i = min(len(left) - 1, round(k * 0.5 / path_length_m * (len(left) - 1)))
            tick = fixed(np.array([left[i], right[i]]))
            start, end = (int(tick[0, 0]), int(tick[0, 1])), (int(tick[1, 0]), int(tick[1, 1]))
            cv2.line(image, start, end, _PATH_BGR, 1, cv2.LINE_AA, shift)
    if overlays.cones is not None and overlays.cones.cones:
        xy = np.array([(c.x_m, c.y_m) for c in overlays.cones.cones], dtype=np.float64)
        radius = round(max(4.0, 0.03 * frame.px_per_m) * scale)
        for p in fixed(xy):
            cv2.circle(image, (int(p[0]), int(p[1])), radius, (0, 0, 0), 3, cv2.LINE_AA, shift)
            cv2.circle(image, (int(p[0]), int(p[1])), radius, _CONE_BGR, 2, cv2.LINE_AA, shift)
    _draw_car(image, frame, vehicle, fixed, shift)
    return image


def _draw_car(image: Image, frame: TopViewFrame, vehicle: VehicleParams, fixed: Any, shift: int) -> None:
    body = footprint(vehicle)
    cv2.fillPoly(image, [fixed(body)], _CAR_BGR, cv2.LINE_AA, shift)
    wheel_l, wheel_w = 0.3 * vehicle.wheelbase_m, 0.12 * vehicle.body_width_m + 0.01
    for ax in (vehicle.cg_to_front_m, -vehicle.cg_to_rear_m):
        for ay in (vehicle.track_width_m / 2.0, -vehicle.track_width_m / 2.0):
            wheel = np.array([[wheel_l, wheel_w], [-wheel_l, wheel_w], [-wheel_l, -wheel_w], [wheel_l, -wheel_w]])
            cv2.fillPoly(image, [fixed(wheel / 2.0 + np.array([ax, ay]))], _WHEEL_BGR, cv2.LINE_AA, shift)
    cv2.polylines(image, [fixed(body)], True, _CAR_EDGE_BGR, 1, cv2.LINE_AA, shift)
    # The front: a bar across the leading quarter.
    hl, hw = vehicle.body_length_m / 2.0, vehicle.body_width_m / 2.0
    nose = np.array([[0.7 * hl, 0.8 * hw], [0.7 * hl, -0.8 * hw]])
    cv2.polylines(image, [fixed(nose)], False, _CAR_EDGE_BGR, 2, cv2.LINE_AA, shift)
