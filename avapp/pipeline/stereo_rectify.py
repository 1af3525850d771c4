"""A stereo pair's calibration file and its rectification at the matching resolution.

The pair file is what ``avapp calibrate --stereo`` writes (``cv2.FileStorage``
YAML with the names of OpenCV's stereo calibration sample): ``M1 D1 M2 D2``
(the eyes' camera matrices and distortion), ``R T`` (``p_right = R p_left +
T``), ``R1 R2 P1 P2 Q`` (``cv2.stereoRectify``), plus ``image_width``,
``image_height`` and ``distortion_model``. A rig names each pair's file with
the key ``stereo`` of its entry in ``rig.yaml`` (``avapp.camera.read_rig``
ignores the key, so older readers keep working); a rig without the key is
looked up as ``<pair>_stereo.yaml`` beside ``rig.yaml``.

Matching runs on rectified images of its own size (``width_px`` x
``height_px``, 320 x 240 by default) through an ideal pinhole of its own
horizontal field of view: ``f = (W / 2) / tan(fov / 2)``, principal point
at the image centre, the same for both eyes. The rectifying rotations
``R1``, ``R2`` and the rectified baseline ``B = -P2[0, 3] / P2[0, 0]`` come
from the file; the camera matrices are scaled from the calibration's image
size to the size the frames arrive at (``avapp.camera.CameraModel.scaled``'s
rule). The maps are computed once (``cv2.initUndistortRectifyMap``, or
``cv2.fisheye.initUndistortRectifyMap``), each frame is one ``cv2.remap``
per eye.

A rectified pixel (u, v) with disparity d lies at depth ``Z = f B / d``
along the ray ``((u - cx) / f, (v - cy) / f, 1)`` of the rectified left
camera, which is ``R1`` turned from the left eye's optical frame; the eye's
``T_base_camera`` (the rig) puts it in base_link.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.camera import CameraModel, StereoPair, invert_pose, rig_path
from avapp.errors import ConfigError

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

STEREO_KEY = "stereo"
_MATRICES = {
    "M1": (3, 3),
    "M2": (3, 3),
    "R": (3, 3),
    "T": (3,),
    "R1": (3, 3),
    "R2": (3, 3),
    "P1": (3, 4),
    "P2": (3, 4),
    "Q": (4, 4),
}


@dataclass(frozen=True, eq=False)
class PairCalibration:
    """One stereo pair's calibration as the file holds it (names of OpenCV's stereo sample)."""

    image_size: tuple[int, int]  # (width, height) the calibration was made at
    lens_model: str  # "standard", "rational" or "fisheye" (avapp calibrate's --model)
    M1: FloatArray
    D1: FloatArray
    M2: FloatArray
    D2: FloatArray
    R: FloatArray
    T: FloatArray
    R1: FloatArray
    R2: FloatArray
    P1: FloatArray
    P2: FloatArray
    Q: FloatArray

    @property
    def baseline_m(self) -> float:
        """The rectified baseline: the right eye's offset along the rectified x axis, m."""
        return float(-self.P2[0, 3] / self.P2[0, 0])


def pair_calibration_from_eyes(pair: StereoPair) -> PairCalibration:
    """The calibration a perfect ``avapp calibrate --stereo`` of ``pair``'s eye models would give:
    R and T from the two poses, the rectification from ``cv2.stereoRectify`` (the rig's design values)."""
    left, right = pair.left, pair.right
    right_from_left = invert_pose(right.base_from_camera) @ left.base_from_camera
    rotation = np.ascontiguousarray(right_from_left[:3, :3])
    translation = np.ascontiguousarray(right_from_left[:3, 3])
    size = (left.width_px, left.height_px)
    if left.lens_model == "fisheye":
        fisheye: Any = cv2.fisheye
        rect = fisheye.stereoRectify(
            left.camera_matrix, left.dist_coeffs, right.camera_matrix, right.dist_coeffs, size,
            rotation, translation.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY,
        )  # fmt: skip
        model = "fisheye"
    else:
        rect = cv2.stereoRectify(
            left.camera_matrix, left.dist_coeffs, right.camera_matrix, right.dist_coeffs, size,
            rotation, translation.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0,
        )  # fmt: skip
        model = "rational" if len(left.dist_coeffs) == 8 else "standard"
    r1, r2, p1, p2, q = (np.asarray(m, dtype=np.float64) for m in rect[:5])
    return PairCalibration(
        size, model, left.camera_matrix.copy(), left.dist_coeffs.copy(), right.camera_matrix.copy(),
        right.dist_coeffs.copy(), rotation, translation, r1, r2, p1, p2, q,
    )  # fmt: skip


def write_pair_file(calibration: PairCalibration, path: str | Path, comment: str = "") -> None:
    """The pair's file, as ``avapp.calibration.write_stereo_file`` writes a measured one."""
    storage = cv2.FileStorage(os.fspath(path), cv2.FILE_STORAGE_WRITE)
    try:
        storage.writeComment("avapp stereo calibration; names as OpenCV's stereo_calib sample (p_right = R p_left + T)")
        if comment:
            storage.writeComment(comment)
        storage.write("image_width", calibration.image_size[0])
        storage.write("image_height", calibration.image_size[1])
        storage.write("distortion_model", calibration.lens_model)
        c = calibration
        for name, value in (("M1", c.M1), ("D1", c.D1.reshape(1, -1)), ("M2", c.M2), ("D2", c.D2.reshape(1, -1))):
            storage.write(name, value)
        for name, value in (("R", c.R), ("T", c.T.reshape(3, 1)), ("R1", c.R1), ("R2", c.R2)):
            storage.write(name, value)
        for name, value in (("P1", c.P1), ("P2", c.P2), ("Q", c.Q)):
            storage.write(name, value)
    finally:
        storage.release()


def read_pair_file(path: str | Path) -> PairCalibration:
    """A pair file; every problem is one ``ConfigError`` naming the file and the key."""
    file = os.fspath(path)
    if not os.path.isfile(file):
        raise ConfigError(f"{file}: no such file (write it with avapp calibrate --stereo)")
    try:
        storage = cv2.FileStorage(file, cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):
        raise ConfigError(f"{file}: not a readable OpenCV YAML file") from None
    if not storage.isOpened():
        raise ConfigError(f"{file}: not a readable OpenCV YAML file")
    try:
        width = _integer(file, storage, "image_width")
        height = _integer(file, storage, "image_height")
        model_node = storage.getNode("distortion_model")
        model = str(model_node.string()) if not model_node.empty() and model_node.isString() else "standard"
        if model not in ("standard", "rational", "fisheye"):
            raise ConfigError(f"{file}: key 'distortion_model': must be standard, rational or fisheye, got {model!r}")
        values = {name: _matrix(file, storage, name, shape) for name, shape in _MATRICES.items()}
        sizes = (4,) if model == "fisheye" else (5, 8)
        d1 = _vector(file, storage, "D1", sizes)
        d2 = _vector(file, storage, "D2", sizes)
    finally:
        storage.release()
    calibration = PairCalibration((width, height), model, D1=d1, D2=d2, **values)
    if not calibration.P2[0, 0] > 0.0 or not calibration.baseline_m > 0.0:
        raise ConfigError(f"{file}: key 'P2': the right eye must sit to the right of the left one (P2[0, 3] < 0)")
    return calibration


def _integer(file: str, storage: Any, key: str) -> int:
    node = storage.getNode(key)
    if node.empty() or not node.isInt() or not 0 < int(node.real()) <= 16_384:
        raise ConfigError(f"{file}: key '{key}': missing or not an image size in px")
    return int(node.real())


def _matrix(file: str, storage: Any, key: str, shape: tuple[int, ...]) -> FloatArray:
    node = storage.getNode(key)
    value = node.mat() if not node.empty() and node.isMap() else None
    if value is None:
        raise ConfigError(f"{file}: key '{key}': missing or not an !!opencv-matrix")
    array = np.asarray(value, dtype=np.float64)
    if array.size != math.prod(shape) or not np.all(np.isfinite(array)):
        raise ConfigError(f"{file}: key '{key}': must be {'x'.join(map(str, shape))} finite values")
    return array.reshape(shape)


def _vector(file: str, storage: Any, key: str, sizes: tuple[int, ...]) -> FloatArray:
    node = storage.getNode(key)
    value = node.mat() if not node.empty() and node.isMap() else None
    if value is None:
        raise ConfigError(f"{file}: key '{key}': missing or not an !!opencv-matrix")
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.size not in sizes or not np.all(np.isfinite(array)):
        raise ConfigError(f"{file}: key '{key}': must hold {' or '.join(map(str, sizes))} finite values")
    return array


def pair_file_path(rig_name_or_path: str | Path, pair_name: str) -> Path:
    """The pair's file named by the rig (key ``stereo`` of the pair), else ``<pair>_stereo.yaml`` beside it."""
    file = rig_path(rig_name_or_path)
    storage = cv2.FileStorage(os.fspath(file), cv2.FILE_STORAGE_READ) if file.is_file() else None
    try:
        pairs = storage.getNode("pairs") if storage is not None and storage.isOpened() else None
        if pairs is not None and pairs.isSeq():
            for i in range(pairs.size()):
                item = pairs.at(i)
                if item.isMap() and item.getNode("name").string() == pair_name:
                    node = item.getNode(STEREO_KEY)
                    if not node.empty() and node.isString() and node.string():
                        return file.parent / str(node.string())
    finally:
        if storage is not None:
            storage.release()
    return file.parent / f"{pair_name}_stereo.yaml"


def load_pair_calibration(rig_name_or_path: str | Path, pair: StereoPair) -> PairCalibration:
    """The pair's file of the rig, checked against the rig's eyes (image size)."""
    file = pair_file_path(rig_name_or_path, pair.name)
    calibration = read_pair_file(file)
    size = (pair.left.width_px, pair.left.height_px)
    if calibration.image_size != size:
        w, h = calibration.image_size
        raise ConfigError(f"{file}: calibrated at {w}x{h} px, but the rig's {pair.name!r} eyes are {size[0]}x{size[1]}")
    return calibration


def _scaled_matrix(k: FloatArray, sx: float, sy: float) -> FloatArray:
    out: FloatArray = np.array(k, dtype=np.float64)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    return out


@dataclass(frozen=True, eq=False)
class Rectifier:
    """One pair's rectification maps at the matching size and the geometry of its rectified images."""

    name: str
    width_px: int
    height_px: int
    input_size: tuple[int, int]  # (width, height) of each eye's frame as it arrives
    focal_px: float
    cx_px: float
    cy_px: float
    baseline_m: float
    maps: tuple[tuple[npt.NDArray[Any], npt.NDArray[Any]], tuple[npt.NDArray[Any], npt.NDArray[Any]]]
    base_from_rect: FloatArray  # 4x4: rectified left camera frame -> base_link
    rays_base: npt.NDArray[np.float32]  # (H, W, 3) base_link direction of each rectified pixel, z = 1 in rect

    @staticmethod
    def build(
        calibration: PairCalibration,
        left_eye: CameraModel,
        input_size: tuple[int, int],
        size: tuple[int, int] = (320, 240),
        fov_deg: float = 90.0,
        name: str = "",
    ) -> Rectifier:
        """Maps from frames of ``input_size`` per eye into rectified ``size`` images of ``fov_deg`` across."""
        width, height = size
        if not 0.0 < fov_deg < 170.0:
            raise ConfigError(f"stereo: rectified field of view must be in 0..170 deg, got {fov_deg:g}")
        sx = input_size[0] / calibration.image_size[0]
        sy = input_size[1] / calibration.image_size[1]
        m1 = _scaled_matrix(calibration.M1, sx, sy)
        m2 = _scaled_matrix(calibration.M2, sx, sy)
        focal = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
        projection = np.array([[focal, 0.0, cx, 0.0], [0.0, focal, cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
        maps = []
        for k, d, r in ((m1, calibration.D1, calibration.R1), (m2, calibration.D2, calibration.R2)):
            if calibration.lens_model == "fisheye":
                fisheye: Any = cv2.fisheye
                a, b = fisheye.initUndistortRectifyMap(k, d, r, projection[:, :3], size, cv2.CV_16SC2)
            else:
                a, b = cv2.initUndistortRectifyMap(k, d, r, projection[:, :3], size, cv2.CV_16SC2)
            maps.append((a, b))
        rect_from_cam = np.eye(4)
        rect_from_cam[:3, :3] = calibration.R1
        base_from_rect = left_eye.base_from_camera @ invert_pose(rect_from_cam)
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        rays = np.stack([(u - cx) / focal, (v - cy) / focal, np.ones_like(u)], axis=-1)
        rays_base = (rays @ base_from_rect[:3, :3].T).astype(np.float32)
        return Rectifier(
            name or left_eye.name, width, height, input_size, focal, cx, cy, calibration.baseline_m,
            (maps[0], maps[1]), base_from_rect, rays_base,
        )  # fmt: skip

    def rectify(self, left: Image, right: Image) -> tuple[Image, Image]:
        """Both eyes' images (grey or BGR, of ``input_size``) rectified to (height, width)."""
        for image in (left, right):
            if (image.shape[1], image.shape[0]) != self.input_size:
                w, h = self.input_size
                raise ValueError(f"stereo {self.name}: frame is {image.shape[1]}x{image.shape[0]}, expected {w}x{h}")
        out: list[Image] = []
        for image, (a, b) in zip((left, right), self.maps, strict=True):
            rectified = cv2.remap(image, a, b, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            out.append(np.asarray(rectified, dtype=np.uint8))
        return out[0], out[1]

    @property
    def origin_base(self) -> FloatArray:
        """The left eye's projection centre in base_link."""
        out: FloatArray = self.base_from_rect[:3, 3].copy()
        return out
