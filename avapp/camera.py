"""Camera models and the stereo rig: intrinsics, distortion, mounting, files.

The same model serves the car (cone localization, top view, stereo) and the
simulator's renderer, so that images are drawn and measured through one set
of numbers. It imports nothing from ``avapp.sim``.

Frames (REP 103 / 105):

- ``base_link``: x forward, y left, z up; origin on the floor below the
  car's centre of gravity (the planar pose of ``avapp.sim.world``), so a
  camera's z is its height above the floor.
- camera optical frame (``camera_<eye>``): z along the optical axis, x to the
  right of the image, y down, origin at the projection centre.

``CameraModel.base_from_camera`` is the 4x4 pose of the optical frame in
base_link: ``p_base = base_from_camera @ p_camera`` (homogeneous). The lens
is OpenCV's pinhole model with five distortion coefficients
``[k1 k2 p1 p2 k3]``, or eight for OpenCV's rational model
``[k1 k2 p1 p2 k3 k4 k5 k6]`` (radial factor
``(1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)``, what
``cv2.calibrateCamera`` fits with ``CALIB_RATIONAL_MODEL``). A model with
``lens_model="fisheye"`` is OpenCV's fisheye model instead (``cv2.fisheye``:
``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``,
four coefficients ``[k1 k2 k3 k4]``); its file says ``distortion_model:
fisheye``. Pixel centres have integer coordinates, (0, 0) the centre of the
top-left pixel, as in ``cv2.projectPoints``.

Files (``cv2.FileStorage`` YAML):

- one per eye, with the keys OpenCV's calibration sample writes
  (``image_width``, ``image_height``, ``camera_matrix``,
  ``distortion_coefficients``) plus ``camera_name`` and ``T_base_camera``
  (the 4x4 ``base_from_camera``);
- one per rig (``rig.yaml``): ``rig_name`` and ``pairs``, a sequence of maps
  ``{name, left, right}`` whose ``left`` and ``right`` name eye files
  relative to the rig file.

The shipped rigs live in ``avapp/rigs/<name>/`` (``load_rig("r2g")``); the
README there says where each number comes from. A stereo pair's ``left``
eye is the one on the left of the camera's own view (smaller optical x), as
in OpenCV's stereo functions; for the rear pair that is the car's right.
Every loading error is one ``ConfigError`` line naming the file and the key.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt

from avapp.errors import ConfigError

FloatArray = npt.NDArray[np.float64]

RIG_DIR = Path(__file__).parent / "rigs"
RIG_FILE_NAME = "rig.yaml"

# Largest image side accepted from a file: 16k pixels covers any camera sold
# today; more is a typo that would allocate gigabytes of rays.
MAX_IMAGE_SIDE_PX = 16_384
# Tolerance on R^T R = I of a T_base_camera rotation (a 6-decimal file still passes).
_ROTATION_TOLERANCE = 1e-5
# undistortPoints runs a fixed 5 iterations by default, which leaves pixels of
# error in the corners of a 120-degree lens; iterate to convergence instead.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
# Largest reprojection error of pixel_rays (px) before the lens model is
# called non-invertible over its image (its radial polynomial folds).
_RAY_TOLERANCE_PX = 1e-3

# Distortion vector lengths a camera file may hold: the five-coefficient model
# and OpenCV's rational model (cv2.projectPoints takes both as they are).
DISTORTION_SIZES = (5, 8)
# Lens models: OpenCV's pinhole model (cv2.projectPoints) and its fisheye model (cv2.fisheye).
LENS_MODELS = ("pinhole", "fisheye")
FISHEYE_DISTORTION_SIZE = 4

# Camera body (x forward, y left, z up) to optical frame (z forward, x right, y down).
_BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _undistort(px: FloatArray, camera_matrix: FloatArray, dist_coeffs: FloatArray) -> FloatArray:
    """``cv2.undistortPoints`` iterated to convergence.

    OpenCV 5 takes the termination criteria as a keyword of undistortPoints;
    OpenCV 4 (the Jetson's pins) exports that overload as undistortPointsIter.
    """
    iterate: Any = getattr(cv2, "undistortPointsIter", None)
    if iterate is not None:
        out = iterate(px, camera_matrix, dist_coeffs, None, None, _UNDISTORT_CRITERIA)
    else:
        undistort: Any = cv2.undistortPoints
        out = undistort(px, camera_matrix, dist_coeffs, criteria=_UNDISTORT_CRITERIA)
    return np.asarray(out, dtype=np.float64)


def _undistort_fisheye(px: FloatArray, camera_matrix: FloatArray, dist_coeffs: FloatArray) -> FloatArray:
    """``cv2.fisheye.undistortPoints`` iterated to convergence (normalized coordinates)."""
    fisheye: Any = cv2.fisheye
    out = fisheye.undistortPoints(px, camera_matrix, dist_coeffs, None, None, None, _UNDISTORT_CRITERIA)
    return np.asarray(out, dtype=np.float64)


def mount_pose(
    *, x_m: float, y_m: float, z_m: float, yaw_rad: float, pitch_down_rad: float = 0.0, roll_rad: float = 0.0
) -> FloatArray:
    """``base_from_camera`` of a camera at (x, y, z) in base_link looking along ``yaw_rad``.

    The camera body is turned by yaw about z (+ left), then pitched about its
    own y (+ pitch_down_rad looks down, REP 103's positive pitch), then
    rolled about its own x (+ clockwise as seen from behind the camera).
    """
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_down_rad), math.sin(pitch_down_rad)
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    pitch = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    roll = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    pose = np.eye(4)
    pose[:3, :3] = yaw @ pitch @ roll @ _BODY_FROM_OPTICAL
    pose[:3, 3] = (x_m, y_m, z_m)
    return pose


def invert_pose(pose: FloatArray) -> FloatArray:
    """Inverse of a 4x4 rigid transform."""
    out = np.eye(4)
    rot = pose[:3, :3]
    out[:3, :3] = rot.T
    out[:3, 3] = -rot.T @ pose[:3, 3]
    return out


def rvec_tvec(camera_from_points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``cv2.projectPoints``'s rvec and tvec of a 4x4 transform from the points' frame to the camera."""
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(camera_from_points[:3, :3]))
    return np.asarray(rvec, dtype=np.float64).reshape(3), np.array(camera_from_points[:3, 3], dtype=np.float64)


class Projection(NamedTuple):
    """Pixels (N, 2) of N points, NaN where not in front; ``visible``: in front, within the lens's
    valid field and inside the image; ``depth_m``: z in the optical frame."""

    pixels: FloatArray
    visible: npt.NDArray[np.bool_]
    depth_m: FloatArray


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One eye: image size, camera matrix, distortion ``[k1 k2 p1 p2 k3]`` (or the rational
    model's eight, or ``[k1 k2 k3 k4]`` of a fisheye ``lens_model``), pose in base_link."""

    name: str
    width_px: int
    height_px: int
    camera_matrix: FloatArray
    dist_coeffs: FloatArray
    base_from_camera: FloatArray
    lens_model: str = "pinhole"
    _rays: list[FloatArray] = field(default_factory=list, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k = np.array(self.camera_matrix, dtype=np.float64).reshape(3, 3)
        d = np.array(self.dist_coeffs, dtype=np.float64).reshape(-1)
        pose = np.array(self.base_from_camera, dtype=np.float64).reshape(4, 4)
        problem = _check_model(self.width_px, self.height_px, k, d, pose, self.lens_model)
        if problem is not None:
            raise ValueError(f"camera {self.name!r}: {problem[1]}")
        for array in (k, d, pose):
            array.setflags(write=False)
        object.__setattr__(self, "camera_matrix", k)
        object.__setattr__(self, "dist_coeffs", d)
        object.__setattr__(self, "base_from_camera", pose)

    # --- geometry ---------------------------------------------------------------

    @property
    def camera_from_base(self) -> FloatArray:
        """4x4 transform of base_link points into the optical frame."""
        return invert_pose(self.base_from_camera)

    @property
    def position_m(self) -> FloatArray:
        """Projection centre in base_link, m."""
        out: FloatArray = self.base_from_camera[:3, 3].copy()
        return out

    @property
    def optical_axis(self) -> FloatArray:
        """Unit viewing direction in base_link."""
        out: FloatArray = self.base_from_camera[:3, 2].copy()
        return out

    @property
    def max_field_radius(self) -> float:
        """Largest undistorted radius sqrt(x^2 + y^2) (x = X/Z, y = Y/Z) where the radial
        polynomial still grows: beyond it the model folds back and is not a lens (inf if never)."""
        d = self.dist_coeffs
        if self.lens_model == "fisheye":
            # d theta_d / d theta = 1 + 3 k1 t + 5 k2 t^2 + 7 k3 t^3 + 9 k4 t^4, t = theta^2;
            # beyond 90 degrees there is no x/z.
            slope_t = [1.0, 3.0 * d[0], 5.0 * d[1], 7.0 * d[2], 9.0 * d[3]]
            theta = min([math.sqrt(t) for t in _real_roots(np.array(slope_t)) if t > 0.0], default=math.inf)
            return math.tan(theta) if theta < math.pi / 2.0 else math.inf
        k1, k2, k3 = d[0], d[1], d[4]
        k4, k5, k6 = (d[5], d[6], d[7]) if len(d) == 8 else (0.0, 0.0, 0.0)
        # r_d = r N(s) / D(s), s = r^2: d r_d / dr has the sign of
        # (N + 2 s N') D - 2 s N D' (for D = 1: 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3), and the
        # model also ends where D reaches 0.
        poly: Any = np.polynomial.polynomial  # untyped in numpy 1.26
        num = np.array([1.0, k1, k2, k3])
        den = np.array([1.0, k4, k5, k6])
        s_num = poly.polymulx(poly.polyder(num))
        s_den = poly.polymulx(poly.polyder(den))
        slope = poly.polysub(poly.polymul(poly.polyadd(num, 2.0 * s_num), den), 2.0 * poly.polymul(num, s_den))
        roots = [*_real_roots(slope), *_real_roots(den)]
        positive = [r for r in roots if r > 0.0]
        return math.sqrt(min(positive)) if positive else math.inf

    def project(self, points_base_link: npt.ArrayLike) -> Projection:
        """Pixels of (N, 3) base_link points through ``cv2.projectPoints`` (distortion included)."""
        pts = np.asarray(points_base_link, dtype=np.float64).reshape(-1, 3)
        cam = pts @ self.base_from_camera[:3, :3] - self.base_from_camera[:3, 3] @ self.base_from_camera[:3, :3]
        return self.project_camera(cam)

    def project_camera(self, points_camera: npt.ArrayLike) -> Projection:
        """Pixels of (N, 3) points given in this eye's optical frame."""
        cam = np.asarray(points_camera, dtype=np.float64).reshape(-1, 3)
        depth = cam[:, 2].copy()
        in_front = depth > 0.0
        pixels = np.full((len(cam), 2), np.nan)
        if np.any(in_front):
            pixels[in_front] = self.distort_project(cam[in_front])
        with np.errstate(invalid="ignore", divide="ignore"):
            radius = np.hypot(cam[:, 0], cam[:, 1]) / np.where(in_front, depth, np.nan)
        visible = (
            in_front
            & (radius <= self.max_field_radius)
            & (pixels[:, 0] >= -0.5)
            & (pixels[:, 0] < self.width_px - 0.5)
            & (pixels[:, 1] >= -0.5)
            & (pixels[:, 1] < self.height_px - 0.5)
        )
        return Projection(pixels, visible, depth)

    def distort_project(self, points_camera: npt.ArrayLike) -> FloatArray:
        """Pixels (N, 2) of (N, 3) optical-frame points in front of the camera, through the lens
        (``cv2.projectPoints``, or ``cv2.fisheye.projectPoints`` for a fisheye lens)."""
        cam = np.ascontiguousarray(points_camera, dtype=np.float64).reshape(-1, 1, 3)
        if self.lens_model == "fisheye":
            fisheye: Any = cv2.fisheye
            projected, _ = fisheye.projectPoints(cam, np.zeros(3), np.zeros(3), self.camera_matrix, self.dist_coeffs)
        else:
            projected, _ = cv2.projectPoints(cam, np.zeros(3), np.zeros(3), self.camera_matrix, self.dist_coeffs)
        return np.asarray(projected, dtype=np.float64).reshape(-1, 2)

    def undistort_pixels(self, pixels: npt.ArrayLike) -> FloatArray:
        """Normalized undistorted coordinates (N, 2) = (X/Z, Y/Z) of (N, 2) pixels (``cv2.undistortPoints``)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if self.lens_model == "fisheye":
            return _undistort_fisheye(px, self.camera_matrix, self.dist_coeffs).reshape(-1, 2)
        return _undistort(px, self.camera_matrix, self.dist_coeffs).reshape(-1, 2)

    def pixel_rays(self) -> FloatArray:
        """Unit viewing rays (H, W, 3) in the optical frame through every pixel centre.

        Computed once per model with ``cv2.undistortPoints`` iterated to
        convergence, and checked: the rays project back onto their pixels
        within 1e-3 px (raises ``ValueError`` for a lens model that folds
        inside its own image). The array is read-only.
        """
        if self._rays:
            return self._rays[0]
        u, v = np.meshgrid(np.arange(self.width_px, dtype=np.float64), np.arange(self.height_px, dtype=np.float64))
        pixels = np.stack([u.ravel(), v.ravel()], axis=1)
        xy = self.undistort_pixels(pixels)
        rays = np.column_stack([xy, np.ones(len(xy))])
        # Checked on every 4th row and column and the whole border (where a
        # folding polynomial fails first); the rest lies between them.
        grid = np.zeros((self.height_px, self.width_px), dtype=bool)
        grid[::4, ::4] = True
        grid[[0, -1], :] = True
        grid[:, [0, -1]] = True
        check = np.flatnonzero(grid.ravel())
        back = self.distort_project(rays[check])
        error_px = float(np.max(np.abs(back - pixels[check])))
        if not error_px <= _RAY_TOLERANCE_PX:
            raise ValueError(
                f"camera {self.name!r}: the distortion model cannot be inverted over the image "
                f"(rays reproject {error_px:.3g} px off): it folds inside the field of view"
            )
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        out = rays.reshape(self.height_px, self.width_px, 3)
        out.setflags(write=False)
        self._rays.append(out)
        return out

    def field_of_view_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view through the image centre lines, degrees."""
        cx, cy = self.camera_matrix[0, 2], self.camera_matrix[1, 2]
        edges = np.array([[-0.5, cy], [self.width_px - 0.5, cy], [cx, -0.5], [cx, self.height_px - 0.5]])
        xy = self.undistort_pixels(edges)
        angles = np.degrees(np.arctan(np.abs(xy)))
        return float(angles[0, 0] + angles[1, 0]), float(angles[2, 1] + angles[3, 1])

    def scaled(self, width_px: int, height_px: int) -> CameraModel:
        """The same lens and pose imaged at another resolution (K scaled, distortion unchanged).

        Pixel centres stay pixel centres: ``c' = (c + 0.5) s - 0.5``.
        """
        if width_px == self.width_px and height_px == self.height_px:
            return self
        sx, sy = width_px / self.width_px, height_px / self.height_px
        k = self.camera_matrix.copy()
        k[0, 0] *= sx
        k[0, 1] *= sx
        k[1, 1] *= sy
        k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
        k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
        return CameraModel(
            self.name, width_px, height_px, k, self.dist_coeffs.copy(), self.base_from_camera.copy(), self.lens_model
        )

    def same_as(self, other: CameraModel, *, tolerance: float = 1e-12) -> bool:
        """Whether two models have the same name, size and numbers (within ``tolerance``)."""
        return (
            self.name == other.name
            and self.width_px == other.width_px
            and self.height_px == other.height_px
            and self.lens_model == other.lens_model
            and np.allclose(self.camera_matrix, other.camera_matrix, rtol=0.0, atol=tolerance)
            and self.dist_coeffs.shape == other.dist_coeffs.shape
            and np.allclose(self.dist_coeffs, other.dist_coeffs, rtol=0.0, atol=tolerance)
            and np.allclose(self.base_from_camera, other.base_from_camera, rtol=0.0, atol=tolerance)
        )


@dataclass(frozen=True, eq=False)
class StereoPair:
    """Two eyes of one stereo camera, imaged together (one device, one side-by-side frame)."""

    name: str
    left: CameraModel
    right: CameraModel

    def __post_init__(self) -> None:
        if (self.left.width_px, self.left.height_px) != (self.right.width_px, self.right.height_px):
            raise ValueError(f"stereo pair {self.name!r}: its eyes have different image sizes")

    @property
    def baseline_m(self) -> float:
        """Distance between the two projection centres, m."""
        return float(np.linalg.norm(self.right.position_m - self.left.position_m))

    @property
    def eyes(self) -> tuple[CameraModel, CameraModel]:
        return self.left, self.right

    def scaled(self, width_px: int, height_px: int) -> StereoPair:
        return StereoPair(self.name, self.left.scaled(width_px, height_px), self.right.scaled(width_px, height_px))


@dataclass(frozen=True, eq=False)
class Rig:
    """The car's stereo cameras (the shipped rigs: front, rear, left, right)."""

    name: str
    pairs: tuple[StereoPair, ...]

    def __post_init__(self) -> None:
        names = [p.name for p in self.pairs]
        eyes = [e.name for p in self.pairs for e in p.eyes]
        if not names:
            raise ValueError(f"rig {self.name!r} has no stereo pairs")
        if len(set(names)) != len(names) or len(set(eyes)) != len(eyes):
            raise ValueError(f"rig {self.name!r}: pair and eye names must be unique, got {names} / {eyes}")

    def pair(self, name: str) -> StereoPair:
        for pair in self.pairs:
            if pair.name == name:
                return pair
        raise KeyError(f"rig {self.name!r} has no pair {name!r} (pairs: {', '.join(p.name for p in self.pairs)})")

    @property
    def eyes(self) -> tuple[CameraModel, ...]:
        """Every eye, pair by pair, left before right."""
        return tuple(eye for pair in self.pairs for eye in pair.eyes)

    def scaled(self, width_px: int, height_px: int) -> Rig:
        """The rig imaged at another resolution (see ``CameraModel.scaled``)."""
        return Rig(self.name, tuple(p.scaled(width_px, height_px) for p in self.pairs))


def split_side_by_side(image: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], npt.NDArray[Any]]:
    """Left and right eye images (views) of a side-by-side stereo frame (H, 2W, ...)."""
    width = image.shape[1]
    if width % 2:
        raise ValueError(f"a side-by-side frame has an even width, got {width}")
    return image[:, : width // 2], image[:, width // 2 :]


# --- files ----------------------------------------------------------------------


def write_camera_file(model: CameraModel, path: str | Path) -> None:
    """Write one eye as OpenCV calibration YAML (plus ``camera_name`` and ``T_base_camera``)."""
    storage = cv2.FileStorage(os.fspath(path), cv2.FILE_STORAGE_WRITE)
    try:
        storage.writeComment(f"avapp camera model of eye '{model.name}' (avapp.camera)")
        if model.lens_model == "fisheye":
            storage.writeComment("pixels: (0, 0) is the centre of the top-left pixel; fisheye distortion [k1 k2 k3 k4]")
        else:
            storage.writeComment(
                "pixels: (0, 0) is the centre of the top-left pixel; distortion [k1 k2 p1 p2 k3]"
                + (" k4 k5 k6 (rational model)" if len(model.dist_coeffs) == 8 else "")
            )
        storage.write("camera_name", model.name)
        if model.lens_model != "pinhole":
            storage.write("distortion_model", model.lens_model)
        storage.write("image_width", model.width_px)
        storage.write("image_height", model.height_px)
        storage.write("camera_matrix", model.camera_matrix)
        storage.write("distortion_coefficients", model.dist_coeffs.reshape(1, -1))
        storage.writeComment("pose of the optical frame (z forward, x right, y down) in base_link, m")
        storage.write("T_base_camera", model.base_from_camera)
    finally:
        storage.release()


def read_camera_file(path: str | Path, *, name: str | None = None) -> CameraModel:
    """Read one eye file; ``name`` (default: the file's ``camera_name``, else its stem) names the eye."""
    file = os.fspath(path)
    with _Storage(file) as storage:
        width = storage.integer("image_width")
        height = storage.integer("image_height")
        k = storage.matrix("camera_matrix", (3, 3))
        lens = storage.string("distortion_model", default="pinhole")
        if lens not in LENS_MODELS:
            raise ConfigError(f"{file}: key 'distortion_model': must be one of {', '.join(LENS_MODELS)}, got {lens!r}")
        if lens == "fisheye":
            d = storage.matrix("distortion_coefficients", (FISHEYE_DISTORTION_SIZE,))
        else:
            d = storage.distortion("distortion_coefficients")
        pose = storage.matrix("T_base_camera", (4, 4))
        eye_name = name or storage.string("camera_name", default=Path(file).stem)
    problem = _check_model(width, height, k, d, pose, lens)
    if problem is not None:
        raise ConfigError(f"{file}: key '{problem[0]}': {problem[1]}")
    return CameraModel(eye_name, width, height, k, d, pose, lens)


def write_rig(rig: Rig, directory: str | Path) -> Path:
    """Write ``rig.yaml`` and one file per eye (``<eye name>.yaml``) into ``directory``; the rig file."""
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    for eye in rig.eyes:
        write_camera_file(eye, folder / f"{eye.name}.yaml")
    rig_path = folder / RIG_FILE_NAME
    storage = cv2.FileStorage(os.fspath(rig_path), cv2.FILE_STORAGE_WRITE)
    try:
        storage.writeComment(f"avapp stereo rig '{rig.name}': one entry per stereo camera, eye files beside this one")
        storage.write("rig_name", rig.name)
        storage.startWriteStruct("pairs", cv2.FileNode_SEQ)
        for pair in rig.pairs:
            storage.startWriteStruct("", cv2.FileNode_MAP)
            storage.write("name", pair.name)
            storage.write("left", f"{pair.left.name}.yaml")
            storage.write("right", f"{pair.right.name}.yaml")
            storage.endWriteStruct()
        storage.endWriteStruct()
    finally:
        storage.release()
    return rig_path


def read_rig(path: str | Path) -> Rig:
    """Read a rig file and the eye files it names (relative to its folder)."""
    file = os.fspath(path)
    folder = Path(file).parent
    pairs: list[StereoPair] = []
    with _Storage(file) as storage:
        rig_name = storage.string("rig_name")
        node = storage.node("pairs")
        if not node.isSeq() or node.size() == 0:
            raise ConfigError(f"{file}: key 'pairs': must be a non-empty sequence of {{name, left, right}} maps")
        entries: list[tuple[str, str, str]] = []
        for i in range(node.size()):
            item = node.at(i)
            where = f"pairs[{i}]"
            if not item.isMap():
                raise ConfigError(f"{file}: key '{where}': must be a map with keys name, left, right")
            entries.append(
                (
                    _node_string(file, item, "name", where),
                    _node_string(file, item, "left", where),
                    _node_string(file, item, "right", where),
                )
            )
    seen: set[str] = set()
    for i, (pair_name, left_file, right_file) in enumerate(entries):
        if pair_name in seen:
            raise ConfigError(f"{file}: key 'pairs[{i}].name': pair {pair_name!r} appears twice")
        seen.add(pair_name)
        left = read_camera_file(folder / left_file)
        right = read_camera_file(folder / right_file)
        if (left.width_px, left.height_px) != (right.width_px, right.height_px):
            raise ConfigError(
                f"{file}: key 'pairs[{i}]': eyes {left.name!r} ({left.width_px}x{left.height_px}) and "
                f"{right.name!r} ({right.width_px}x{right.height_px}) differ in image size"
            )
        pairs.append(StereoPair(pair_name, left, right))
    eye_names = [e.name for p in pairs for e in p.eyes]
    duplicates = sorted({n for n in eye_names if eye_names.count(n) > 1})
    if duplicates:
        raise ConfigError(f"{file}: key 'pairs': eye {duplicates[0]!r} is used twice")
    return Rig(rig_name, tuple(pairs))


def rig_path(name_or_path: str | Path) -> Path:
    """The rig file of a bare name (``avapp/rigs/NAME/rig.yaml``), a folder, or a file path."""
    path = Path(name_or_path)
    if path.suffix == "" and path.parent == Path(".") and not path.exists():
        return RIG_DIR / path.name / RIG_FILE_NAME
    if path.is_dir():
        return path / RIG_FILE_NAME
    return path


def load_rig(name_or_path: str | Path) -> Rig:
    """A shipped rig by name (``"r2g"``, ``"model3"``) or a rig file or folder; raises ``ConfigError``."""
    return read_rig(rig_path(name_or_path))


def shipped_rigs() -> list[str]:
    """Names of the rigs shipped in the package."""
    return sorted(p.parent.name for p in RIG_DIR.glob(f"*/{RIG_FILE_NAME}"))


# --- reading helpers --------------------------------------------------------------


def _check_model(
    width: int, height: int, k: FloatArray, d: FloatArray, pose: FloatArray, lens: str = "pinhole"
) -> tuple[str, str] | None:
    """(key, problem) of the first inconsistent value of an eye, or None."""
    for key, value in (("image_width", width), ("image_height", height)):
        if not (isinstance(value, (int, np.integer)) and 0 < value <= MAX_IMAGE_SIDE_PX):
            return key, f"must be an integer in 1..{MAX_IMAGE_SIDE_PX} px, got {value!r}"
    if k.shape != (3, 3) or not np.all(np.isfinite(k)):
        return "camera_matrix", "must be a finite 3x3 matrix"
    if not (k[0, 0] > 0.0 and k[1, 1] > 0.0):
        return "camera_matrix", f"focal lengths must be > 0 px, got fx={k[0, 0]:g}, fy={k[1, 1]:g}"
    if k[1, 0] != 0.0 or k[2, 0] != 0.0 or k[2, 1] != 0.0 or k[2, 2] != 1.0:
        return "camera_matrix", "must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
    if lens not in LENS_MODELS:
        return "distortion_model", f"must be one of {', '.join(LENS_MODELS)}, got {lens!r}"
    if lens == "fisheye":
        if d.shape != (FISHEYE_DISTORTION_SIZE,) or not np.all(np.isfinite(d)):
            return "distortion_coefficients", "a fisheye lens has 4 finite numbers [k1 k2 k3 k4]"
    elif d.ndim != 1 or d.size not in DISTORTION_SIZES or not np.all(np.isfinite(d)):
        return "distortion_coefficients", "must be 5 finite numbers [k1 k2 p1 p2 k3] or 8 (rational model)"
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return "T_base_camera", "must be a finite 4x4 matrix"
    rot = pose[:3, :3]
    if not np.allclose(pose[3], (0.0, 0.0, 0.0, 1.0)):
        return "T_base_camera", "last row must be [0, 0, 0, 1]"
    if not (np.allclose(rot.T @ rot, np.eye(3), atol=_ROTATION_TOLERANCE) and np.linalg.det(rot) > 0.0):
        return "T_base_camera", "top-left 3x3 must be a rotation (orthonormal, determinant +1)"
    return None


def _real_roots(coefficients: FloatArray) -> list[float]:
    """Real roots of a polynomial given lowest order first (none for a constant)."""
    trimmed = np.trim_zeros(np.asarray(coefficients, dtype=np.float64), "b")
    if len(trimmed) < 2:
        return []
    poly: Any = np.polynomial.polynomial  # untyped in numpy 1.26
    return [float(r.real) for r in poly.polyroots(trimmed) if abs(r.imag) < 1e-12]


def _flat(error: BaseException) -> str:
    """One line of an OpenCV error (they span several)."""
    text = " ".join(str(error).split())
    return text[:300]


def _node_string(file: str, parent: Any, key: str, where: str) -> str:
    node = parent.getNode(key)
    if node.empty():
        raise ConfigError(f"{file}: key '{where}.{key}': missing")
    if not node.isString() or not node.string():
        raise ConfigError(f"{file}: key '{where}.{key}': must be a non-empty string")
    return str(node.string())


class _Storage:
    """A ``cv2.FileStorage`` opened for reading, with errors naming the file and the key."""

    def __init__(self, file: str) -> None:
        self.file = file
        self._storage: Any = None

    def __enter__(self) -> _Storage:
        if not os.path.isfile(self.file):
            raise ConfigError(f"{self.file}: no such file")
        try:
            storage = cv2.FileStorage(self.file, cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as error:
            # A parse error surfaces as a SystemError wrapping the cv2.error.
            cause = error.__cause__ if isinstance(error.__cause__, cv2.error) else error
            raise ConfigError(f"{self.file}: not a readable OpenCV YAML file: {_flat(cause)}") from None
        if not storage.isOpened():
            raise ConfigError(f"{self.file}: not a readable OpenCV YAML file")
        self._storage = storage
        return self

    def __exit__(self, *exc: object) -> None:
        if self._storage is not None:
            self._storage.release()

    def node(self, key: str) -> Any:
        try:
            node = self._storage.getNode(key)
        except cv2.error as error:
            raise ConfigError(f"{self.file}: key '{key}': {_flat(error)}") from None
        if node.empty():
            raise ConfigError(f"{self.file}: key '{key}': missing")
        return node

    def integer(self, key: str) -> int:
        node = self.node(key)
        if not node.isInt():
            raise ConfigError(f"{self.file}: key '{key}': must be an integer")
        return int(node.real())

    def string(self, key: str, *, default: str | None = None) -> str:
        if default is not None and self._storage.getNode(key).empty():
            return default
        node = self.node(key)
        if not node.isString() or not node.string():
            raise ConfigError(f"{self.file}: key '{key}': must be a non-empty string")
        return str(node.string())

    def distortion(self, key: str) -> FloatArray:
        """A distortion vector of one of ``DISTORTION_SIZES``."""
        node = self.node(key)
        try:
            value = node.mat() if node.isMap() else None
        except cv2.error:
            value = None
        if value is None:
            return self.matrix(key, (5,))  # raises its one line for what is not a matrix
        size = int(value.size)
        if size not in DISTORTION_SIZES:
            raise ConfigError(
                f"{self.file}: key '{key}': must have 5 values [k1 k2 p1 p2 k3] "
                f"or 8 (rational model, + k4 k5 k6), got {size}"
            )
        return self.matrix(key, (size,))

    def matrix(self, key: str, shape: tuple[int, ...]) -> FloatArray:
        node = self.node(key)
        want = "x".join(str(n) for n in shape) if len(shape) > 1 else f"1x{shape[0]}"
        if not node.isMap():
            raise ConfigError(f"{self.file}: key '{key}': must be an !!opencv-matrix of {want}")
        try:
            value = node.mat()
        except cv2.error as error:
            raise ConfigError(f"{self.file}: key '{key}': not a readable matrix: {_flat(error)}") from None
        if value is None:
            raise ConfigError(f"{self.file}: key '{key}': must be an !!opencv-matrix of {want}")
        array = np.asarray(value, dtype=np.float64)
        if len(shape) == 1:
            if array.size != shape[0]:
                raise ConfigError(f"{self.file}: key '{key}': must have {shape[0]} values, got {array.size}")
            array = array.reshape(shape)
        elif array.shape != shape:
            raise ConfigError(f"{self.file}: key '{key}': must be {want}, got {'x'.join(map(str, array.shape))}")
        if not np.all(np.isfinite(array)):
            raise ConfigError(f"{self.file}: key '{key}': values must be finite")
        return array
