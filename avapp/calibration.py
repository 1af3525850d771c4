"""Camera calibration from chessboard photographs: ``avapp calibrate``.

One camera (``avapp calibrate --pattern 9x6 --square 0.025 --out eye.yaml IMAGES...``):
chessboard corners found with ``cv2.findChessboardCorners`` and refined to
sub-pixel with ``cv2.cornerSubPix``; the lens fitted with the five-coefficient
model (``cv2.calibrateCamera``), OpenCV's rational model (k4-k6) and the
fisheye model (``cv2.fisheye.calibrate``), compared by reprojection error; the
model named by ``--model`` is written as an avapp camera file
(``avapp.camera``). Every image whose board is not found is one line, and the
image is skipped.

A stereo pair (``--stereo LEFT... --right RIGHT...``): each eye as above, then
``cv2.stereoCalibrate`` with the eyes' intrinsics fixed and
``cv2.stereoRectify``; the pair's file has the names OpenCV's stereo sample
writes (``M1 D1 M2 D2 R T R1 R2 P1 P2 Q``). The check of the rectification is
the mean ``|y_left - y_right|`` of the matched corners after rectification.

A camera's pose on the car (``--extrinsics --rig RIG --eye NAME --board-pose
X,Y,YAW_DEG IMAGE``): a chessboard laid flat on the floor with its first
corner at (X, Y) in base_link and its rows along YAW_DEG; ``cv2.solvePnP``
gives the camera's pose, and the eye's ``T_base_camera`` in the rig is
replaced (the rig folder ``--out``, else the rig's own). The first corner's
pixel is printed so that it can be checked against the board on the floor
(OpenCV may number a board from either end). ``--cones CSV`` instead takes
cones at measured places: one row ``u_px,v_px,x_m,y_m,z_m`` per cone, its box
centre's pixel and that point in base_link (z: half the cone's height).

The fisheye fit is written with ``distortion_model: fisheye`` (see
``avapp.camera``). A fit whose radial function turns back inside the boards'
field or the image (too few views for its coefficients) is one warning line.

Board frame (OpenCV's object points): corner (i, j) at (i s, j s, 0), i along
a row (COLS corners), j down the columns (ROWS corners); z = x cross y points
into the board's back, so a board lying face up has z down.

Exit codes: 0 done, 2 for a bad option, an unreadable file or too few boards
(one line naming it).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NoReturn

import cv2
import numpy as np
import numpy.typing as npt

from avapp.camera import (
    CameraModel,
    Rig,
    StereoPair,
    invert_pose,
    load_rig,
    rig_path,
    write_camera_file,
    write_rig,
)
from avapp.errors import AvappError, ConfigError

FloatArray = npt.NDArray[np.float64]

MODELS = ("standard", "rational", "fisheye")
# Fewer views than this leave the focal length and the distortion confounded.
MIN_VIEWS = 3
# A stereo fit whose RMS exceeds this (and 10x the eyes' own) has diverged, px.
MAX_STEREO_RMS_PX = 5.0
# cornerSubPix: an 11x11 search window (OpenCV's calibration sample) and convergence to 0.01 px.
_SUBPIX_WINDOW = (11, 11)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
_FIND_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
_FISHEYE_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-10)
_PATTERN = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


@dataclass(frozen=True)
class Board:
    """A chessboard: inner corners per row (``cols``) and per column (``rows``), square side in m."""

    cols: int
    rows: int
    square_m: float

    @property
    def size(self) -> tuple[int, int]:
        """OpenCV's ``patternSize``."""
        return self.cols, self.rows

    def object_points(self) -> FloatArray:
        """(cols * rows, 3) corners in the board frame, in the order findChessboardCorners returns them."""
        grid = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2)
        points = np.zeros((len(grid), 3))
        points[:, :2] = grid * self.square_m
        return points


def parse_pattern(text: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6): inner corners per row and per column; raises ``ConfigError``."""
    match = _PATTERN.match(text)
    if match is None:
        raise ConfigError(f"--pattern: expected COLSxROWS inner corners such as 9x6, got {text!r}")
    cols, rows = int(match.group(1)), int(match.group(2))
    if cols < 2 or rows < 2 or cols * rows < 6:
        raise ConfigError(f"--pattern: a chessboard needs at least 2x3 inner corners, got {text!r}")
    return cols, rows


@dataclass(frozen=True)
class Detection:
    """One image's board: its corners (N, 2) in pixels (sub-pixel), or None with the reason."""

    path: str
    image_size: tuple[int, int] | None  # (width, height)
    corners: FloatArray | None
    problem: str | None = None


def find_board(gray: npt.NDArray[np.uint8], board: Board) -> FloatArray | None:
    """Sub-pixel chessboard corners (N, 2) of an 8-bit grayscale image, or None if not found."""
    found, corners = cv2.findChessboardCorners(gray, board.size, flags=_FIND_FLAGS)
    if not found or corners is None:
        return None
    refined = cv2.cornerSubPix(gray, np.asarray(corners, dtype=np.float32), _SUBPIX_WINDOW, (-1, -1), _SUBPIX_CRITERIA)
    return np.asarray(refined, dtype=np.float64).reshape(-1, 2)


def detect(path: str | Path, board: Board) -> Detection:
    """Read an image and find its board; an unreadable file or a missing board is a ``problem``."""
    file = os.fspath(path)
    gray = cv2.imread(file, cv2.IMREAD_GRAYSCALE)
    if gray is None:
        return Detection(file, None, None, "not a readable image")
    size = (int(gray.shape[1]), int(gray.shape[0]))
    corners = find_board(np.asarray(gray, dtype=np.uint8), board)
    if corners is None:
        return Detection(file, size, None, f"no {board.cols}x{board.rows} chessboard found")
    return Detection(file, size, corners)


@dataclass(frozen=True)
class Calibration:
    """One lens model fitted to the views: K, distortion, RMS over all corners and per view (px)."""

    model: str
    image_size: tuple[int, int]
    camera_matrix: FloatArray
    dist_coeffs: FloatArray
    rms_px: float
    per_view_px: tuple[float, ...]
    rvecs: tuple[FloatArray, ...]
    tvecs: tuple[FloatArray, ...]


def calibrate(
    object_points: FloatArray, views: Sequence[FloatArray], image_size: tuple[int, int], model: str = "standard"
) -> Calibration:
    """Fit ``model`` (one of ``MODELS``) to the corners of each view; raises ``ConfigError`` if OpenCV cannot."""
    if model not in MODELS:
        raise ConfigError(f"--model: expected one of {', '.join(MODELS)}, got {model!r}")
    if len(views) < MIN_VIEWS:
        raise ConfigError(f"calibration needs boards in at least {MIN_VIEWS} images, found {len(views)}")
    obj = [object_points.reshape(-1, 1, 3).astype(np.float64) for _ in views]
    img = [v.reshape(-1, 1, 2).astype(np.float64) for v in views]
    try:
        if model == "fisheye":
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            fisheye: Any = cv2.fisheye
            _, k, d, rvecs, tvecs = fisheye.calibrate(
                obj, img, image_size, None, None, flags=flags, criteria=_FISHEYE_CRITERIA
            )
            dist = np.asarray(d, dtype=np.float64).reshape(-1)[:4]
        else:
            flags = cv2.CALIB_RATIONAL_MODEL if model == "rational" else 0
            obj32 = [o.astype(np.float32) for o in obj]
            img32 = [i.astype(np.float32) for i in img]
            calibrate_camera: Any = cv2.calibrateCamera  # OpenCV 4's stubs refuse the None guesses
            _, k, d, rvecs, tvecs = calibrate_camera(obj32, img32, image_size, None, None, flags=flags)
            # OpenCV 5 returns 14 coefficients for the rational model (the last six zero).
            dist = np.asarray(d, dtype=np.float64).reshape(-1)[: 8 if model == "rational" else 5]
    except cv2.error as error:
        raise ConfigError(f"calibration ({model} model) failed: {_flat(error)}") from None
    camera_matrix = np.asarray(k, dtype=np.float64).reshape(3, 3)
    rv = tuple(np.asarray(r, dtype=np.float64).reshape(3) for r in rvecs)
    tv = tuple(np.asarray(t, dtype=np.float64).reshape(3) for t in tvecs)
    squared: list[float] = []
    per_view: list[float] = []
    for view, r, t in zip(views, rv, tv, strict=True):
        projected = project_points(object_points, r, t, camera_matrix, dist, model)
        residual = np.sum((projected - view) ** 2, axis=1)
        squared.extend(residual.tolist())
        per_view.append(math.sqrt(float(np.mean(residual))))
    return Calibration(
        model, image_size, camera_matrix, dist, math.sqrt(float(np.mean(squared))), tuple(per_view), rv, tv
    )


def lens_limit_deg(fit: Calibration) -> float:
    """Off-axis angle (degrees) up to which a fit's lens stays one-to-one (90 if always)."""
    return math.degrees(math.atan(camera_model(fit, "fit").max_field_radius))


def camera_model(fit: Calibration, name: str, base_from_camera: FloatArray | None = None) -> CameraModel:
    """The fit as an avapp camera (pose: identity unless given)."""
    width, height = fit.image_size
    pose = np.eye(4) if base_from_camera is None else base_from_camera
    lens = "fisheye" if fit.model == "fisheye" else "pinhole"
    return CameraModel(name, width, height, fit.camera_matrix, fit.dist_coeffs, pose, lens)


def board_field_deg(object_points: FloatArray, fit: Calibration) -> float:
    """Largest angle off the optical axis of any board corner in the fitted views, degrees."""
    largest = 0.0
    for rvec, tvec in zip(fit.rvecs, fit.tvecs, strict=True):
        rotation, _ = cv2.Rodrigues(rvec)
        cam = object_points @ np.asarray(rotation, dtype=np.float64).T + tvec
        angle = np.degrees(np.arctan2(np.hypot(cam[:, 0], cam[:, 1]), cam[:, 2]))
        largest = max(largest, float(np.max(angle)))
    return largest


def project_points(
    points: FloatArray, rvec: FloatArray, tvec: FloatArray, camera_matrix: FloatArray, dist: FloatArray, model: str
) -> FloatArray:
    """Pixels (N, 2) of (N, 3) points through a pinhole (5 or 8 coefficients) or fisheye lens."""
    if model == "fisheye":
        fisheye: Any = cv2.fisheye
        px, _ = fisheye.projectPoints(points.reshape(-1, 1, 3), rvec, tvec, camera_matrix, dist)
    else:
        px, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, tvec, camera_matrix, dist)
    return np.asarray(px, dtype=np.float64).reshape(-1, 2)


def undistort_to(
    pixels: FloatArray, camera_matrix: FloatArray, dist: FloatArray, model: str, rect: FloatArray, proj: FloatArray
) -> FloatArray:
    """Pixels (N, 2) moved into a rectified image (rotation ``rect``, projection ``proj``)."""
    px = pixels.reshape(-1, 1, 2).astype(np.float64)
    if model == "fisheye":
        fisheye: Any = cv2.fisheye
        out = fisheye.undistortPoints(px, camera_matrix, dist, R=rect, P=proj, criteria=_FISHEYE_CRITERIA)
    else:
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
        iterate: Any = getattr(cv2, "undistortPointsIter", None)
        if iterate is not None:
            out = iterate(px, camera_matrix, dist, rect, proj, criteria)
        else:
            undistort: Any = cv2.undistortPoints
            out = undistort(px, camera_matrix, dist, R=rect, P=proj, criteria=criteria)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class StereoCalibration:
    """A pair: the eyes, their relative pose (``p_right = R p_left + T``), rectification and its check."""

    left: Calibration
    right: Calibration
    rms_px: float
    rotation: FloatArray
    translation: FloatArray
    rect_left: FloatArray
    rect_right: FloatArray
    proj_left: FloatArray
    proj_right: FloatArray
    disparity_to_depth: FloatArray
    views: int
    mean_vertical_px: float
    max_vertical_px: float


def calibrate_stereo(
    object_points: FloatArray,
    left_views: Sequence[FloatArray],
    right_views: Sequence[FloatArray],
    image_size: tuple[int, int],
    model: str = "standard",
) -> StereoCalibration:
    """Each eye alone, then their relative pose with the intrinsics fixed, then the rectification."""
    if len(left_views) != len(right_views):
        raise ConfigError(f"stereo: {len(left_views)} left views but {len(right_views)} right views")
    left = calibrate(object_points, left_views, image_size, model)
    right = calibrate(object_points, right_views, image_size, model)
    obj = [object_points.reshape(-1, 1, 3).astype(np.float64) for _ in left_views]
    lv = [v.reshape(-1, 1, 2).astype(np.float64) for v in left_views]
    rv = [v.reshape(-1, 1, 2).astype(np.float64) for v in right_views]
    try:
        if model == "fisheye":
            fisheye: Any = cv2.fisheye
            result = fisheye.stereoCalibrate(
                obj, lv, rv, left.camera_matrix, left.dist_coeffs, right.camera_matrix, right.dist_coeffs,
                image_size, flags=cv2.fisheye.CALIB_FIX_INTRINSIC, criteria=_FISHEYE_CRITERIA,
            )  # fmt: skip
            rms, rotation, translation = result[0], result[5], result[6]
            rect = fisheye.stereoRectify(
                left.camera_matrix, left.dist_coeffs, right.camera_matrix, right.dist_coeffs, image_size,
                rotation, translation, flags=cv2.CALIB_ZERO_DISPARITY,
            )  # fmt: skip
            r1, r2, p1, p2, q = rect[:5]
        else:
            result = cv2.stereoCalibrate(
                [o.astype(np.float32) for o in obj],
                [v.astype(np.float32) for v in lv],
                [v.astype(np.float32) for v in rv],
                left.camera_matrix, left.dist_coeffs, right.camera_matrix, right.dist_coeffs,
                image_size, flags=cv2.CALIB_FIX_INTRINSIC,
            )  # fmt: skip
            rms, rotation, translation = result[0], result[5], result[6]
            r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
                left.camera_matrix, left.dist_coeffs, right.camera_matrix, right.dist_coeffs, image_size,
                rotation, translation, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
            )  # fmt: skip
    except cv2.error as error:
        raise ConfigError(f"stereo calibration ({model} model) failed: {_flat(error)}") from None
    # A pair RMS far above the eyes' own means the joint fit ran away (a lens that folds, say).
    limit_px = max(MAX_STEREO_RMS_PX, 10.0 * max(left.rms_px, right.rms_px))
    if not (math.isfinite(rms) and rms <= limit_px):
        folds = [
            f"the {side} eye's fit folds {lens_limit_deg(fit):.1f} deg off axis"
            for side, fit in (("left", left), ("right", right))
            if lens_limit_deg(fit) < board_field_deg(object_points, fit)
        ]
        raise ConfigError(
            f"stereo calibration ({model} model) diverged: pair RMS {rms:.3g} px against the eyes' "
            f"{left.rms_px:.3f} / {right.rms_px:.3f} px" + (f" ({'; '.join(folds)})" if folds else "")
        )
    f64 = [np.asarray(m, dtype=np.float64) for m in (rotation, translation, r1, r2, p1, p2, q)]
    rotation, translation, r1, r2, p1, p2, q = f64
    translation = translation.reshape(3)
    rect_l = undistort_to(np.concatenate(left_views), left.camera_matrix, left.dist_coeffs, model, r1, p1)
    rect_r = undistort_to(np.concatenate(right_views), right.camera_matrix, right.dist_coeffs, model, r2, p2)
    dy = np.abs(rect_l[:, 1] - rect_r[:, 1])
    return StereoCalibration(
        left, right, float(rms), rotation, translation, r1, r2, p1, p2, q,
        len(left_views), float(np.mean(dy)), float(np.max(dy)),
    )  # fmt: skip


def same_numbering(left: FloatArray, right: FloatArray) -> FloatArray:
    """``right``'s corners numbered as ``left``'s: findChessboardCorners may start a board from
    either end, and two eyes side by side see it turned the same way, so a first-to-last
    corner direction that turns round between them is a half-turn of the numbering."""
    d_left, d_right = left[-1] - left[0], right[-1] - right[0]
    return right[::-1].copy() if float(d_left @ d_right) < 0.0 else right


def write_stereo_file(stereo: StereoCalibration, path: str | Path) -> None:
    """The pair's file with the names of OpenCV's stereo sample (M1 D1 M2 D2, R T R1 R2 P1 P2 Q)."""
    storage = cv2.FileStorage(os.fspath(path), cv2.FILE_STORAGE_WRITE)
    try:
        storage.writeComment("avapp stereo calibration; names as OpenCV's stereo_calib sample (p_right = R p_left + T)")
        storage.write("image_width", stereo.left.image_size[0])
        storage.write("image_height", stereo.left.image_size[1])
        storage.write("distortion_model", stereo.left.model)
        storage.write("M1", stereo.left.camera_matrix)
        storage.write("D1", stereo.left.dist_coeffs.reshape(1, -1))
        storage.write("M2", stereo.right.camera_matrix)
        storage.write("D2", stereo.right.dist_coeffs.reshape(1, -1))
        storage.write("R", stereo.rotation)
        storage.write("T", stereo.translation.reshape(3, 1))
        storage.write("R1", stereo.rect_left)
        storage.write("R2", stereo.rect_right)
        storage.write("P1", stereo.proj_left)
        storage.write("P2", stereo.proj_right)
        storage.write("Q", stereo.disparity_to_depth)
        storage.write("rms_px", stereo.rms_px)
        storage.write("mean_vertical_disparity_px", stereo.mean_vertical_px)
    finally:
        storage.release()


# --- extrinsics --------------------------------------------------------------------


def base_from_floor_board(x_m: float, y_m: float, yaw_rad: float, z_m: float = 0.0) -> FloatArray:
    """4x4 pose in base_link of a board lying face up: first corner at (x, y, z), rows along ``yaw_rad``.

    The board's x axis runs along its rows, its y axis to the right of it seen
    from above, its z axis down into the floor (OpenCV's board frame).
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    pose = np.eye(4)
    pose[:3, :3] = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    pose[:3, 3] = (x_m, y_m, z_m)
    return pose


def camera_pose_from_points(
    pixels: FloatArray, points_base: FloatArray, camera: CameraModel
) -> tuple[FloatArray, float]:
    """``base_from_camera`` from N >= 4 points at known base_link positions seen at ``pixels`` by
    ``camera`` (its intrinsics), and the reprojection RMS (px).

    Raises ``ConfigError`` when solvePnP finds no pose or puts the camera at or below the points.
    """
    # solvePnP wants contiguous (N, 1, k) arrays.
    pixels = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 2)
    points = np.ascontiguousarray(points_base, dtype=np.float64).reshape(-1, 3)
    if len(points) < 4 or len(points) != len(pixels):
        raise ConfigError(f"extrinsics: needs at least 4 points with a pixel each, got {len(points)} / {len(pixels)}")
    if camera.lens_model == "fisheye":
        # solvePnP knows pinhole lenses: give it the pixels undistorted, through an ideal lens.
        image_points = camera.undistort_pixels(pixels)
        matrix, dist = np.eye(3), np.zeros(5)
    else:
        image_points, matrix, dist = pixels, camera.camera_matrix, camera.dist_coeffs
    try:
        ok, rvec, tvec = cv2.solvePnP(
            points.reshape(-1, 1, 3), image_points.reshape(-1, 1, 2), matrix, dist, flags=cv2.SOLVEPNP_ITERATIVE
        )
    except cv2.error as error:
        raise ConfigError(f"extrinsics: solvePnP failed: {_flat(error)}") from None
    if not ok:
        raise ConfigError("extrinsics: solvePnP found no pose for the points")
    rvec = np.asarray(rvec, dtype=np.float64).reshape(3)
    tvec = np.asarray(tvec, dtype=np.float64).reshape(3)
    rotation, _ = cv2.Rodrigues(rvec)
    camera_from_base = np.eye(4)
    camera_from_base[:3, :3] = np.asarray(rotation, dtype=np.float64)
    camera_from_base[:3, 3] = tvec
    base_from_camera = invert_pose(camera_from_base)
    # Orthonormalize what rounding left (a file check wants R^T R = I to 1e-5).
    u, _, vt = np.linalg.svd(base_from_camera[:3, :3])
    base_from_camera[:3, :3] = u @ vt
    model = "fisheye" if camera.lens_model == "fisheye" else "standard"
    residual = project_points(points, rvec, tvec, camera.camera_matrix, camera.dist_coeffs, model) - pixels
    rms = math.sqrt(float(np.mean(np.sum(residual**2, axis=1))))
    if base_from_camera[2, 3] <= float(np.max(points[:, 2])):
        raise ConfigError(
            f"extrinsics: the pose puts the camera {base_from_camera[2, 3]:.3f} m high, not above the points: "
            "are the positions and the pixels in the same order and frame?"
        )
    return base_from_camera, rms


def camera_pose_from_board(
    corners_px: FloatArray, board: Board, camera: CameraModel, base_from_board: FloatArray
) -> tuple[FloatArray, float]:
    """``base_from_camera`` from a board's corners seen by ``camera``, the board at ``base_from_board``."""
    obj = board.object_points()
    points = obj @ base_from_board[:3, :3].T + base_from_board[:3, 3]
    return camera_pose_from_points(corners_px, points, camera)


def read_cone_points(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """Pixels (N, 2) and base_link points (N, 3) from a CSV with a header ``u_px,v_px,x_m,y_m,z_m``:
    each row a cone's reference pixel (its box centre) and that point's place on the car's floor
    (z: half the cone's height for a box centre)."""
    file = os.fspath(path)
    try:
        lines = Path(file).read_text().splitlines()
    except OSError as error:
        raise ConfigError(f"{file}: {error.strerror or error}") from None
    want = ["u_px", "v_px", "x_m", "y_m", "z_m"]
    rows = [line for line in lines if line.strip() and not line.lstrip().startswith("#")]
    if not rows or [c.strip() for c in rows[0].split(",")] != want:
        raise ConfigError(f"{file}: line 1: expected the header {','.join(want)}")
    values = []
    for number, line in enumerate(rows[1:], start=2):
        try:
            row = [float(c) for c in line.split(",")]
        except ValueError:
            row = []
        if len(row) != 5 or not all(math.isfinite(v) for v in row):
            raise ConfigError(f"{file}: row {number}: expected five numbers {','.join(want)}, got {line.strip()!r}")
        values.append(row)
    table = np.array(values, dtype=np.float64).reshape(-1, 5)
    return np.ascontiguousarray(table[:, :2]), np.ascontiguousarray(table[:, 2:])


def with_eye(rig: Rig, camera: CameraModel) -> Rig:
    """``rig`` with the eye of ``camera``'s name replaced by it; raises ``ConfigError``."""
    if camera.name not in [e.name for e in rig.eyes]:
        names = ", ".join(e.name for e in rig.eyes)
        raise ConfigError(f"--eye: rig {rig.name!r} has no eye {camera.name!r} (eyes: {names})")
    try:
        pairs = tuple(
            StereoPair(pair.name, *(camera if eye.name == camera.name else eye for eye in pair.eyes))
            for pair in rig.pairs
        )
    except ValueError as error:
        raise ConfigError(f"rig {rig.name!r}: {error}") from None
    return Rig(rig.name, pairs)


def with_eye_pose(rig: Rig, eye_name: str, base_from_camera: FloatArray) -> Rig:
    """``rig`` with one eye's ``T_base_camera`` replaced."""
    eye = next((e for e in rig.eyes if e.name == eye_name), None)
    if eye is None:
        names = ", ".join(e.name for e in rig.eyes)
        raise ConfigError(f"--eye: rig {rig.name!r} has no eye {eye_name!r} (eyes: {names})")
    return with_eye(rig, replace(eye, base_from_camera=base_from_camera))


def pose_angles_deg(base_from_camera: FloatArray) -> tuple[float, float, float]:
    """Yaw, pitch down and roll (degrees) of a pose in ``avapp.camera.mount_pose``'s convention."""
    body = base_from_camera[:3, :3] @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]).T
    yaw = math.atan2(body[1, 0], body[0, 0])
    pitch = math.asin(max(-1.0, min(1.0, -body[2, 0])))
    roll = math.atan2(body[2, 1], body[2, 2])
    return math.degrees(yaw), math.degrees(pitch), math.degrees(roll)


# --- command line ------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (0.0 < value < math.inf):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _board_pose(text: str) -> tuple[float, float, float, float]:
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (3, 4) or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW_DEG[,Z] (m, m, degrees, m), got {text!r}")
    x, y, yaw = values[:3]
    return x, y, math.radians(yaw), values[3] if len(values) == 4 else 0.0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="avapp calibrate",
        description="Calibrate a camera, a stereo pair or a camera's pose on the car from chessboard images.",
    )
    parser.add_argument("images", nargs="*", metavar="IMAGES", help="chessboard images of one camera")
    parser.add_argument("--pattern", metavar="COLSxROWS", help="chessboard inner corners per row x per column")
    parser.add_argument("--square", type=_positive, metavar="METRES", help="chessboard square side, m")
    parser.add_argument("--out", type=Path, metavar="FILE", help="camera file, pair file, or rig folder to write")
    parser.add_argument("--model", choices=MODELS, default="standard", help="lens model written (default standard)")
    parser.add_argument("--name", help="eye name in the camera file (default: the file's stem)")
    parser.add_argument("--stereo", nargs="+", metavar="LEFT", help="left images of a stereo pair")
    parser.add_argument("--right", nargs="+", metavar="RIGHT", help="right images, in the order of --stereo")
    parser.add_argument("--extrinsics", action="store_true", help="a camera's pose from a board on the floor")
    parser.add_argument("--rig", help="rig name or file: write the eye into it (--out: its folder, else in place)")
    parser.add_argument("--eye", help="the eye's name in --rig")
    parser.add_argument("--board-pose", type=_board_pose, metavar="X,Y,YAW_DEG[,Z]",
                        help="the floor board's first corner in base_link and its rows' direction")  # fmt: skip
    parser.add_argument("--cones", type=Path, metavar="CSV",
                        help="for --extrinsics instead of a board: u_px,v_px,x_m,y_m,z_m per cone")  # fmt: skip
    return parser


def _say(line: str) -> None:
    print(line, flush=True)


def _warn(line: str) -> None:
    print(f"avapp calibrate: {line}", file=sys.stderr, flush=True)


def _detect_all(paths: Sequence[str], board: Board) -> list[Detection]:
    """Detections of every image; a line for each one that is skipped."""
    out = []
    size: tuple[int, int] | None = None
    for path in paths:
        found = detect(path, board)
        if found.problem is None and size is not None and found.image_size != size:
            w, h = found.image_size or (0, 0)
            found = Detection(found.path, found.image_size, None, f"{w}x{h} px, the others are {size[0]}x{size[1]}")
        if found.problem is not None:
            _warn(f"{found.path}: {found.problem}, skipped")
        elif size is None:
            size = found.image_size
        out.append(found)
    return out


def _image_size(detections: Sequence[Detection]) -> tuple[int, int]:
    for found in detections:
        if found.corners is not None and found.image_size is not None:
            return found.image_size
    raise ConfigError(f"calibration needs boards in at least {MIN_VIEWS} images, found 0")


def _print_models(object_points: FloatArray, views: Sequence[FloatArray], names: Sequence[str],
                  size: tuple[int, int], chosen: str) -> Calibration:  # fmt: skip
    """Fit every model, print their errors side by side, return the chosen one."""
    fits: dict[str, Calibration] = {}
    for model in MODELS:
        try:
            fits[model] = calibrate(object_points, views, size, model)
        except ConfigError as error:
            if model == chosen:
                raise
            _warn(f"{model} model: {error}")
    field_deg = board_field_deg(object_points, fits[chosen])
    _say(f"{len(views)} boards in {size[0]}x{size[1]} px images, up to {field_deg:.1f} deg off axis; by lens model")
    _say("(lens deg: how far off axis the fitted lens stays one-to-one):")
    _say(f"  {'model':9s} {'RMS px':>7s} {'worst px':>8s} {'lens deg':>8s}   fx        fy        cx        cy")
    for model, fit in fits.items():
        k = fit.camera_matrix
        limit = lens_limit_deg(fit)
        mark = " <- written" if model == chosen else ""
        _say(
            f"  {model:9s} {fit.rms_px:7.3f} {max(fit.per_view_px):8.3f} {limit:8.1f}   {k[0, 0]:8.2f}  "
            f"{k[1, 1]:8.2f}  {k[0, 2]:8.2f}  {k[1, 2]:8.2f}{mark}"
        )
    fit = fits[chosen]
    _warn_if_folding(object_points, fit)
    _say(f"per-image reprojection error ({chosen} model), px:")
    for name, view_px in zip(names, fit.per_view_px, strict=True):
        _say(f"  {name}: {view_px:.3f}")
    _say(f"distortion ({chosen}): [{' '.join(f'{c:.6g}' for c in fit.dist_coeffs)}]")
    return fit


def _warn_if_folding(object_points: FloatArray, fit: Calibration, eye: str = "") -> None:
    limit, field_deg = lens_limit_deg(fit), board_field_deg(object_points, fit)
    if limit < field_deg:
        _warn(
            f"the {fit.model} fit{eye} folds {limit:.1f} deg off axis, inside the boards' {field_deg:.1f} deg: "
            "it is not a lens there (too few views for its coefficients?)"
        )
        return
    try:
        camera_model(fit, "fit").pixel_rays()
    except ValueError:
        _warn(
            f"the {fit.model} fit{eye} folds {limit:.1f} deg off axis, inside the image but beyond the boards' "
            f"{field_deg:.1f} deg: its image corners have no rays; add views with the board in the corners"
        )


def _mono(args: argparse.Namespace, board: Board) -> int:
    if not args.images:
        raise ConfigError("no images given")
    if (args.rig is None) != (args.eye is None):
        raise ConfigError("--rig and --eye go together (the eye whose lens is calibrated, in that rig)")
    rig = load_rig(args.rig) if args.rig is not None else None
    if rig is not None and args.eye not in [e.name for e in rig.eyes]:
        raise ConfigError(
            f"--eye: rig {rig.name!r} has no eye {args.eye!r} (eyes: {', '.join(e.name for e in rig.eyes)})"
        )
    if args.out is None and rig is None:
        raise ConfigError("--out FILE: where to write the camera file")
    detections = _detect_all(args.images, board)
    good = [d for d in detections if d.corners is not None]
    size = _image_size(good)
    views = [d.corners for d in good if d.corners is not None]
    fit = _print_models(board.object_points(), views, [Path(d.path).name for d in good], size, args.model)
    if rig is not None:
        # The eye keeps its pose on the car; its lens is the new one.
        old = next(e for e in rig.eyes if e.name == args.eye)
        updated = with_eye(rig, camera_model(fit, old.name, old.base_from_camera))
        out = args.out if args.out is not None else rig_path(args.rig).parent
        _write(lambda: write_rig(updated, out), out)
        _say(f"wrote eye {old.name!r} of rig {rig.name!r} to {out} ({args.model} model, RMS {fit.rms_px:.3f} px)")
        return 0
    name = args.name or args.out.stem
    # The pose on the car comes from --extrinsics; until then the optical frame sits at base_link's origin.
    camera = camera_model(fit, name)
    _write(lambda: write_camera_file(camera, args.out), args.out)
    _say(f"wrote {args.out} ({args.model} model, RMS {fit.rms_px:.3f} px); set its pose with --extrinsics")
    return 0


def _stereo(args: argparse.Namespace, board: Board) -> int:
    if args.images:
        raise ConfigError("with --stereo give the images as --stereo LEFT... --right RIGHT..., not positionally")
    if not args.right:
        raise ConfigError("--stereo needs --right RIGHT... (one right image per left image)")
    if len(args.stereo) != len(args.right):
        raise ConfigError(f"--stereo has {len(args.stereo)} left images but --right has {len(args.right)}")
    if args.out is None:
        raise ConfigError("--out FILE: where to write the pair's file")
    left = _detect_all(args.stereo, board)
    right = _detect_all(args.right, board)
    pairs = [(lf, rt) for lf, rt in zip(left, right, strict=True) if lf.corners is not None and rt.corners is not None]
    for lf, rt in zip(left, right, strict=True):
        if (lf.corners is None) != (rt.corners is None):
            _warn(f"{lf.path} + {rt.path}: board in one eye only, pair skipped")
    if pairs and pairs[0][0].image_size != pairs[0][1].image_size:
        raise ConfigError(f"stereo: left images are {pairs[0][0].image_size}, right ones {pairs[0][1].image_size}")
    size = _image_size([p[0] for p in pairs])
    lv = [p[0].corners for p in pairs if p[0].corners is not None]
    rv = [p[1].corners for p in pairs if p[1].corners is not None]
    for i, (lf, rt) in enumerate(pairs):
        rv[i] = same_numbering(lv[i], rv[i])
        if rv[i] is not rt.corners:
            _say(f"{rt.path}: board numbered from the other end than in {lf.path}; renumbered")
    stereo = calibrate_stereo(board.object_points(), lv, rv, size, args.model)
    _warn_if_folding(board.object_points(), stereo.left, " of the left eye")
    _warn_if_folding(board.object_points(), stereo.right, " of the right eye")
    baseline = float(np.linalg.norm(stereo.translation))
    _say(f"{stereo.views} stereo pairs, {args.model} model")
    _say(f"  left  RMS {stereo.left.rms_px:.3f} px   right RMS {stereo.right.rms_px:.3f} px   pair RMS "
         f"{stereo.rms_px:.3f} px")  # fmt: skip
    _say(f"  baseline {baseline:.4f} m   T = [{' '.join(f'{t:.4f}' for t in stereo.translation)}] m")
    _say(f"  rectified: mean |y_left - y_right| {stereo.mean_vertical_px:.3f} px, max {stereo.max_vertical_px:.3f} px")
    _write(lambda: write_stereo_file(stereo, args.out), args.out)
    _say(f"wrote {args.out}")
    return 0


def _extrinsics(args: argparse.Namespace) -> int:
    if args.rig is None or args.eye is None:
        raise ConfigError("--extrinsics needs --rig RIG and --eye NAME")
    board_pose: tuple[float, float, float, float] | None = args.board_pose
    board: Board | None = None
    if args.cones is None:
        if board_pose is None:
            raise ConfigError("--extrinsics needs --board-pose X,Y,YAW_DEG[,Z] (or --cones CSV)")
        if len(args.images) != 1:
            raise ConfigError(f"--extrinsics takes one image of the board on the floor, got {len(args.images)}")
        board = _board(args)
    elif args.images or board_pose is not None:
        raise ConfigError("--extrinsics --cones CSV takes no image and no --board-pose")
    rig = load_rig(args.rig)
    camera = next((e for e in rig.eyes if e.name == args.eye), None)
    if camera is None:
        raise ConfigError(
            f"--eye: rig {rig.name!r} has no eye {args.eye!r} (eyes: {', '.join(e.name for e in rig.eyes)})"
        )
    if board is None or board_pose is None:
        pixels, points = read_cone_points(args.cones)
        pose, rms = camera_pose_from_points(pixels, points, camera)
        _say(f"{camera.name}: {len(points)} cones, reprojection RMS {rms:.3f} px")
    else:
        found = detect(args.images[0], board)
        if found.corners is None:
            raise ConfigError(f"{found.path}: {found.problem}")
        if found.image_size != (camera.width_px, camera.height_px):
            w, h = found.image_size or (0, 0)
            size = f"{camera.width_px}x{camera.height_px}"
            raise ConfigError(f"{found.path}: {w}x{h} px, but eye {camera.name!r} is {size}")
        x, y, yaw, z = board_pose
        pose, rms = camera_pose_from_board(found.corners, board, camera, base_from_floor_board(x, y, yaw, z))
        first = found.corners[0]
        _say(f"{camera.name}: first corner at pixel ({first[0]:.1f}, {first[1]:.1f}), reprojection RMS {rms:.3f} px")
    yaw_deg, pitch_deg, roll_deg = pose_angles_deg(pose)
    _say(
        f"  position x {pose[0, 3]:+.4f} y {pose[1, 3]:+.4f} z {pose[2, 3]:.4f} m; "
        f"yaw {yaw_deg:+.2f} pitch down {pitch_deg:+.2f} roll {roll_deg:+.2f} deg"
    )
    out = args.out if args.out is not None else rig_path(args.rig).parent
    updated = with_eye_pose(rig, camera.name, pose)
    _write(lambda: write_rig(updated, out), out)
    _say(f"wrote rig {rig.name!r} to {out}")
    return 0


def _write(action: Any, path: Path) -> None:
    try:
        action()
    except (OSError, cv2.error) as error:
        text = error.strerror if isinstance(error, OSError) and error.strerror else _flat(error)
        raise ConfigError(f"{path}: cannot write: {text}") from None


def _flat(error: BaseException) -> str:
    return " ".join(str(error).split())[:300]


def _board(args: argparse.Namespace) -> Board:
    if args.pattern is None or args.square is None:
        raise ConfigError("a chessboard needs --pattern COLSxROWS and --square METRES")
    cols, rows = parse_pattern(args.pattern)
    return Board(cols, rows, args.square)


def main(argv: Sequence[str]) -> int:
    """``avapp calibrate ...``; the exit code."""
    try:
        args = build_parser().parse_args(list(argv))
        if args.extrinsics:
            return _extrinsics(args)
        if args.cones is not None:
            raise ConfigError("--cones goes with --extrinsics")
        board = _board(args)
        if args.stereo:
            return _stereo(args, board)
        if args.right:
            raise ConfigError("--right needs --stereo LEFT...")
        return _mono(args, board)
    except AvappError as error:
        _warn(str(error))
        return 2
