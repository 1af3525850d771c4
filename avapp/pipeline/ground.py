"""Cones on the floor from detected boxes: inverse perspective projection through a camera's full pose.

The study places a cone from the centre (x, y) of its box with the floor flat
and the cone's height H known. For a level camera at height h the cone
centre's camera-frame Y is h - H/2, and with the study's image axes (x to
the left, y up from the principal point) and focal length f in pixels:

    x = -f X / Z,  y = -f Y / Z   =>   X = Y x / y,   Z = -Y f / y

That holds only for a level camera. Here the box's reference pixel is
undistorted (only that point, never the image), turned into a ray through
the camera's full pose in base_link (``CameraModel.base_from_camera``: pitch
and roll included) and cut with the horizontal plane at the reference point's
height; for a level camera this is the study's formula
(``tests/unit/test_ground.py`` checks it).

Reference points of a box (x0, y0, x1, y1) in pixels:

- ``"centre"`` (the study's): the box centre, taken at half the cone's height;
- ``"base"``: the middle of the box's bottom edge, on the floor; that is the
  near edge of the cone's base, so the cone's axis lies ``base_radius_m``
  further along the horizontal ray.

A box is the tight box round the cone's image, not round the image of its
centre: near the edge of a 120-degree lens the distortion stretches the cone
to one side of its centre, and the box's centre lies off the centre's image
(1.8 cm median error within 1 m on cone-track, more at the edges). Given the
cone's shape (``ConeShape``) the reference pixel is corrected once: the cone
placed from the box is projected through the same camera model (its
silhouette, clipped to the image as the detector's box is), and the offset of
that box's centre from the centre's image is taken off the measured box
(0.5 cm median within 1 m).

Each cone gets a 2x2 covariance in base_link from the box's pixel noise
propagated through the projection (its Jacobian, so it grows with range and
stretches along the bearing: the far side of a floor ray is where a pixel
moves a point most), the reference height's uncertainty, and a floor.
Pure functions of arrays; no state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from avapp.camera import CameraModel, Rig
from avapp.messages import Cone, ConeDetections
from avapp.runtime import Inputs, Node, OnMessage, Outputs
from avapp.topics import CONES, TopicSpec

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

REFERENCES = ("centre", "base")
# Rays that meet the plane flatter than this (its z component per unit length)
# are at the horizon: a pixel there moves the point by metres.
_MIN_DOWN_COMPONENT = 1e-6
# Central differences of the projection for its Jacobian, px.
_JACOBIAN_STEP_PX = 0.5


@dataclass(frozen=True)
class FloorNoise:
    """Noise of a box's reference point, for the cones' covariance.

    ``pixel_sigma_px``: the reference pixel's jitter (a detector's box edges
    move by a pixel or two between frames); ``height_sigma_m``: the reference
    point's height above the floor (cone size, floor and car pitch);
    ``floor_sigma_m``: a floor on the position's sigma (the flat-floor model).
    """

    pixel_sigma_px: float = 2.0
    height_sigma_m: float = 0.005
    floor_sigma_m: float = 0.01

    def __post_init__(self) -> None:
        for name in ("pixel_sigma_px", "height_sigma_m", "floor_sigma_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"FloorNoise.{name} must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class ConeShape:
    """A cone's body for the box correction, m: the radii of its base and of its top, its height."""

    base_radius_m: float
    top_radius_m: float
    height_m: float

    @classmethod
    def scaled(cls, height_m: float) -> ConeShape:
        """The course's cones (50 mm base, 12 mm top, 70 mm high) at the scale of ``height_m``."""
        k = height_m / 0.07
        return cls(0.025 * k, 0.006 * k, height_m)


# Points round the silhouette's base and top circles (the box of 16 is within 1 % of the circle's).
_SILHOUETTE_POINTS = 16


def _box_centre_offsets(
    camera: CameraModel, position_m: FloatArray, centre_height_m: float, shape: ConeShape, valid: BoolArray
) -> FloatArray:
    """(N, 2) px: the centre of the box round each cone's projected silhouette (clipped to the image)
    less the projection of its reference point; 0 where it cannot be worked out."""
    n = len(position_m)
    out = np.zeros((n, 2))
    index = np.flatnonzero(valid)
    if not len(index):
        return out
    angle = np.linspace(0.0, 2.0 * math.pi, _SILHOUETTE_POINTS, endpoint=False)
    ring = np.column_stack([np.cos(angle), np.sin(angle)])
    body = np.vstack(
        [
            np.column_stack([shape.base_radius_m * ring, np.zeros(_SILHOUETTE_POINTS)]),
            np.column_stack([shape.top_radius_m * ring, np.full(_SILHOUETTE_POINTS, shape.height_m)]),
            [[0.0, 0.0, centre_height_m]],
        ]
    )
    k = len(body)
    points = np.concatenate([position_m[index], np.zeros((len(index), 1))], axis=1)[:, None, :] + body[None]
    camera_from_base = camera.camera_from_base
    in_camera = points.reshape(-1, 3) @ camera_from_base[:3, :3].T + camera_from_base[:3, 3]
    ahead = (in_camera[:, 2] > 1e-3).reshape(-1, k).all(axis=1)
    if not ahead.any():
        return out
    rows = index[ahead]
    pixels = camera.distort_project(in_camera.reshape(-1, k, 3)[ahead].reshape(-1, 3)).reshape(-1, k, 2)
    outline = pixels[:, :-1]
    lo = np.clip(outline.min(axis=1), 0.0, [camera.width_px, camera.height_px])
    hi = np.clip(outline.max(axis=1), 0.0, [camera.width_px, camera.height_px])
    offset = 0.5 * (lo + hi) - pixels[:, -1]
    good = np.all(np.isfinite(offset), axis=1)
    out[rows[good]] = offset[good]
    return out


@dataclass(frozen=True)
class FloorCones:
    """N cones in base_link: ``position_m`` (N, 2), ``covariance_m2`` (N, 2, 2), range and bearing
    from base_link's origin; ``valid`` is False (and the numbers NaN) where a box's ray misses the floor."""

    position_m: FloatArray
    covariance_m2: FloatArray
    range_m: FloatArray
    bearing_rad: FloatArray
    valid: BoolArray

    def __len__(self) -> int:
        return len(self.valid)


def reference_pixels(boxes_xyxy: npt.ArrayLike, reference: str = "centre") -> FloatArray:
    """(N, 2) reference pixels of (N, 4) boxes ``x0, y0, x1, y1``."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    u = 0.5 * (boxes[:, 0] + boxes[:, 2])
    if reference == "centre":
        v = 0.5 * (boxes[:, 1] + boxes[:, 3])
    elif reference == "base":
        v = np.maximum(boxes[:, 1], boxes[:, 3])
    else:
        raise ValueError(f"reference must be one of {', '.join(REFERENCES)}, got {reference!r}")
    return np.column_stack([u, v])


def pixel_rays_base(camera: CameraModel, pixels: npt.ArrayLike) -> FloatArray:
    """(N, 3) viewing directions in base_link (not unit) of (N, 2) distorted pixels."""
    xy = camera.undistort_pixels(pixels)
    rays_cam = np.column_stack([xy, np.ones(len(xy))])
    out: FloatArray = rays_cam @ camera.base_from_camera[:3, :3].T
    return out


def floor_points(camera: CameraModel, pixels: npt.ArrayLike, height_m: float | npt.ArrayLike = 0.0) -> FloatArray:
    """(N, 3) base_link points where the pixels' rays meet the plane z = ``height_m``; NaN where they
    do not (the ray runs level or up, or the plane is behind the camera)."""
    rays = pixel_rays_base(camera, pixels)
    origin = camera.position_m
    height = np.broadcast_to(np.asarray(height_m, dtype=np.float64), (len(rays),))
    norm = np.linalg.norm(rays, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (height - origin[2]) / rays[:, 2]
        hits = (rays[:, 2] < -_MIN_DOWN_COMPONENT * norm) & (t > 0.0) & np.isfinite(t)
    out = np.full((len(rays), 3), np.nan)
    out[hits] = origin + t[hits, None] * rays[hits]
    return out


def cones_from_boxes(
    camera: CameraModel,
    boxes_xyxy: npt.ArrayLike,
    *,
    cone_height_m: float,
    reference: str = "centre",
    base_radius_m: float = 0.0,
    noise: FloorNoise | None = None,
    shape: ConeShape | None = None,
) -> FloorCones:
    """Cones in base_link from one eye's boxes (x0, y0, x1, y1 in its distorted image), with covariances.

    ``shape`` (the "centre" reference): correct each box for the distortion of the cone's
    body once (see the module docstring); None: the box centre as the study takes it.
    """
    noise = noise or FloorNoise()
    if not (math.isfinite(cone_height_m) and cone_height_m > 0.0):
        raise ValueError(f"cone_height_m must be finite and > 0, got {cone_height_m!r}")
    pixels = reference_pixels(boxes_xyxy, reference)
    n = len(pixels)
    height = 0.5 * cone_height_m if reference == "centre" else 0.0
    if shape is not None and reference == "centre" and n:
        first = floor_points(camera, pixels, height)
        placed = np.all(np.isfinite(first), axis=1)
        pixels = pixels - _box_centre_offsets(camera, first[:, :2], height, shape, placed)
    step = _JACOBIAN_STEP_PX
    offsets = np.array([[0.0, 0.0], [step, 0.0], [-step, 0.0], [0.0, step], [0.0, -step]])
    # One undistortion for the points and their Jacobian's neighbours: (5, N, 2) -> (5N, 2).
    stacked = (pixels[None, :, :] + offsets[:, None, :]).reshape(-1, 2)
    points = floor_points(camera, stacked, height).reshape(5, n, 3)
    centre = points[0]
    d_du = (points[1, :, :2] - points[2, :, :2]) / (2.0 * step)
    d_dv = (points[3, :, :2] - points[4, :, :2]) / (2.0 * step)
    jacobian = np.stack([d_du, d_dv], axis=2)  # (N, 2, 2): d(x, y) / d(u, v)
    valid = np.all(np.isfinite(points), axis=(0, 2))
    position = centre[:, :2].copy()
    origin = camera.position_m
    if base_radius_m > 0.0 and reference == "base":
        away = position - origin[:2]
        position += base_radius_m * away / np.linalg.norm(away, axis=1, keepdims=True)
    # d(point)/d(height): the plane slides along the ray, (x, y) moves by ray_xy / ray_z per metre.
    rays = centre - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        d_dh = rays[:, :2] / rays[:, 2:3]
    covariance = (
        noise.pixel_sigma_px**2 * np.einsum("nij,nkj->nik", jacobian, jacobian)
        + noise.height_sigma_m**2 * np.einsum("ni,nk->nik", d_dh, d_dh)
        + noise.floor_sigma_m**2 * np.eye(2)[None]
    )
    position[~valid] = np.nan
    covariance[~valid] = np.nan
    return FloorCones(
        position_m=position,
        covariance_m2=covariance,
        range_m=np.hypot(position[:, 0], position[:, 1]),
        bearing_rad=np.arctan2(position[:, 1], position[:, 0]),
        valid=valid,
    )


def to_odom(cones: FloorCones, x_m: float, y_m: float, yaw_rad: float) -> tuple[FloatArray, FloatArray]:
    """Positions (N, 2) and covariances (N, 2, 2) in odom of base_link cones, the car at (x, y, yaw)
    in odom at the images' capture time."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rotation = np.array([[c, -s], [s, c]])
    position = cones.position_m @ rotation.T + np.array([x_m, y_m])
    covariance = rotation[None] @ cones.covariance_m2 @ rotation.T[None]
    return position, covariance


# --- the node: boxes in the images -> cones on the floor in base_link ---------------------------


class FloorConesNode(Node):
    """Turns each detection cycle's boxes into cones in ``base_link``, on ``cones``.

    Each image's boxes go through its camera (the left eye of the rig's pair
    named in the image's ``camera_<pair>`` frame, at the image's size) onto
    the floor; a cone seen by two cameras (their fields overlap at the
    corners) is one cone, the covariance-weighted mean of both. The message
    carries the images' capture stamp, so localization fuses it at the
    time of the exposure.
    """

    name = "floor_cones"
    outputs = (CONES,)

    def __init__(
        self,
        rig: Rig,
        boxes_topic: TopicSpec[Any],
        *,
        cone_height_m: float,
        merge_distance_m: float = 0.1,
        min_score: float = 0.0,
        reference: str = "centre",
        noise: FloorNoise | None = None,
        shape: ConeShape | None = None,
        box_offset_x: float = 0.0,
    ) -> None:
        self.rig = rig
        self.inputs = (boxes_topic,)
        self.trigger = OnMessage(boxes_topic)
        self.boxes_topic = boxes_topic
        self.cone_height_m = cone_height_m
        self.merge_distance_m = merge_distance_m
        self.min_score = min_score
        self.reference = reference
        self.noise = noise
        # The box correction for the cones' body, at the cones' scale (None: the study's box centre).
        self.shape = shape if shape is not None else ConeShape.scaled(cone_height_m)
        # The detector's horizontal bias, in image widths (DetectorConfig.box_offset_x).
        self.box_offset_x = box_offset_x
        self._cameras: dict[tuple[str, int, int], CameraModel] = {}

    def camera(self, frame_id: str, width_px: int, height_px: int) -> CameraModel:
        key = (frame_id, width_px, height_px)
        if key not in self._cameras:
            pair = self.rig.pair(frame_id.removeprefix("camera_"))
            self._cameras[key] = pair.left.scaled(width_px, height_px)
        return self._cameras[key]

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        cycle = inputs.latest(self.boxes_topic)
        if cycle is None or not cycle.images:
            return {}
        positions: list[FloatArray] = []
        covariances: list[FloatArray] = []
        scores: list[float] = []
        for image in cycle.images:
            image_scores, image_xyxy = image.scores, image.xyxy
            keep = [i for i, score in enumerate(image_scores) if score >= self.min_score]
            if not keep:
                continue
            camera = self.camera(image.frame_id, image.width_px, image.height_px)
            # Detector boxes are in YOLO's pixel-edge convention (pixel i spans i..i + 1); the camera
            # model puts pixel i's centre at i.
            boxes = np.asarray([image_xyxy[i] for i in keep], dtype=np.float64) - 0.5
            boxes[:, [0, 2]] += self.box_offset_x * image.width_px
            found = cones_from_boxes(
                camera,
                boxes,
                cone_height_m=self.cone_height_m,
                reference=self.reference,
                noise=self.noise,
                shape=self.shape,
            )
            for k in np.flatnonzero(found.valid):
                positions.append(found.position_m[k])
                covariances.append(found.covariance_m2[k])
                scores.append(image_scores[keep[int(k)]])
        stamp_s = min(image.stamp_s for image in cycle.images)
        cones = merge_cones(positions, covariances, scores, self.merge_distance_m)
        return {CONES: ConeDetections(stamp_s, cones, "camera")}


def merge_cones(
    positions: list[FloatArray], covariances: list[FloatArray], scores: list[float], merge_distance_m: float
) -> tuple[Cone, ...]:
    """One cone per cluster of positions closer than ``merge_distance_m``: the information-weighted mean.

    A cluster is a position and every later one within the distance of it that no earlier cluster took.
    """
    n = len(positions)
    if n == 0:
        return ()
    xy = np.asarray(positions, dtype=np.float64).reshape(n, 2)
    covs = np.asarray(covariances, dtype=np.float64).reshape(n, 2, 2)
    near = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1]) < merge_distance_m
    shared = near.sum(axis=1) > 1
    if shared.any():
        info = np.linalg.inv(covs)  # all at once
        weighted = np.einsum("nij,nj->ni", info, xy)
    used = np.zeros(n, dtype=bool)
    out: list[Cone] = []
    for i in range(n):
        if used[i]:
            continue
        if not shared[i]:  # alone (most cones): itself
            group = np.array([i])
            mean, cov = xy[i], covs[i]
        else:
            group = np.flatnonzero(near[i] & ~used)
            group = group[group >= i]
            cov = np.linalg.inv(info[group].sum(axis=0))
            mean = cov @ weighted[group].sum(axis=0)
        used[group] = True
        out.append(
            Cone(
                float(mean[0]),
                float(mean[1]),
                max(scores[k] for k in group),
                var_x_m2=float(cov[0, 0]),
                cov_xy_m2=float(cov[0, 1]),
                var_y_m2=float(cov[1, 1]),
            )
        )
    return tuple(out)
