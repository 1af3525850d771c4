"""``avapp topview-calibrate``: a camera's ground homography from four floor points of one of its images.

For a camera whose pose on the car was never measured, the floor points
A, B, C, D (or more) are clicked in one of its images (``--point U,V=X,Y``:
pixel of the image, floor position in base_link, m) or found as ArUco floor
markers (``--marker ID=X,Y``, dictionary 4x4_50, the marker's centre on the
floor). The pixels are undistorted with the camera's calibrated intrinsics
(a marker's centre is where its undistorted diagonals cross, exact under
perspective), and ``cv2.findHomography`` fits the floor to them
(least squares, then Levenberg-Marquardt). The file written
(``cv2.FileStorage`` YAML) holds the homography at the image's size, the
reprojection error, and the camera pose it implies (``T_base_camera``,
ready for the camera file); the top view takes it in place of the pose.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.camera import CameraModel, load_rig, read_camera_file
from avapp.errors import ConfigError
from avapp.view.topview import fit_homography, oriented

FloatArray = npt.NDArray[np.float64]

MARKER_DICTIONARY = cv2.aruco.DICT_4X4_50


@dataclass(frozen=True)
class GroundCalibration:
    """A fitted ground homography (floor m -> undistorted pixels, at ``width_px`` x ``height_px``)."""

    camera_name: str
    width_px: int
    height_px: int
    homography: FloatArray
    rms_px: float
    base_from_camera: FloatArray


def undistorted_pixels(camera: CameraModel, pixels: npt.ArrayLike) -> FloatArray:
    """Undistorted pixels (N, 2) (through the same camera matrix) of distorted pixels (N, 2)."""
    xy = camera.undistort_pixels(pixels)
    out: FloatArray = np.column_stack([xy, np.ones(len(xy))]) @ camera.camera_matrix.T
    return out[:, :2]


def pose_from_homography(camera: CameraModel, homography: FloatArray) -> FloatArray:
    """``base_from_camera`` (4x4) implied by a ground homography and the camera matrix.

    ``K^-1 H`` is ``[r1 r2 t]`` up to scale; the rotation is completed with
    ``r3 = r1 x r2`` and made orthonormal (SVD).
    """
    g = np.linalg.inv(camera.camera_matrix) @ homography
    scale = 2.0 / (np.linalg.norm(g[:, 0]) + np.linalg.norm(g[:, 1]))
    g = g * scale
    rotation = np.column_stack([g[:, 0], g[:, 1], np.cross(g[:, 0], g[:, 1])])
    u, _, vt = np.linalg.svd(rotation)
    rotation = u @ vt
    if np.linalg.det(rotation) < 0.0:
        rotation = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    camera_from_base = np.eye(4)
    camera_from_base[:3, :3] = rotation
    camera_from_base[:3, 3] = g[:, 2]
    out = np.eye(4)
    out[:3, :3] = rotation.T
    out[:3, 3] = -rotation.T @ g[:, 2]
    return out


def calibrate_ground(camera: CameraModel, pixels: npt.ArrayLike, floor_xy_m: npt.ArrayLike) -> GroundCalibration:
    """Fit the homography of ``floor_xy_m`` (N, 2) to the distorted ``pixels`` (N, 2) of ``camera``'s image."""
    return calibrate_undistorted(camera, undistorted_pixels(camera, pixels), floor_xy_m)


def calibrate_undistorted(
    camera: CameraModel, undistorted_px: npt.ArrayLike, floor_xy_m: npt.ArrayLike
) -> GroundCalibration:
    """As ``calibrate_ground`` for pixels already undistorted."""
    image = np.asarray(undistorted_px, dtype=np.float64).reshape(-1, 2)
    floor = np.asarray(floor_xy_m, dtype=np.float64).reshape(-1, 2)
    if len(floor) < 4 or len(floor) != len(image):
        raise ValueError(f"need at least 4 floor points with a pixel each, got {len(floor)} and {len(image)}")
    homography = oriented(fit_homography(floor, image), floor)
    mapped = np.column_stack([floor, np.ones(len(floor))]) @ homography.T
    residual = mapped[:, :2] / mapped[:, 2:3] - image
    rms = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    return GroundCalibration(
        camera.name, camera.width_px, camera.height_px, homography, rms, pose_from_homography(camera, homography)
    )


def marker_centres(camera: CameraModel, image: npt.NDArray[np.uint8]) -> dict[int, FloatArray]:
    """Undistorted pixel (2,) of the centre of each ArUco marker (4x4_50) found in ``image``, by id."""
    aruco: Any = cv2.aruco
    parameters = aruco.DetectorParameters()
    parameters.cornerRefinementMethod = aruco.CORNER_REFINE_SUBPIX  # the corners to a fraction of a pixel
    detector = aruco.ArucoDetector(aruco.getPredefinedDictionary(MARKER_DICTIONARY), parameters)
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids, _ = detector.detectMarkers(gray)
    found: dict[int, FloatArray] = {}
    if ids is None:
        return found
    for quad, marker_id in zip(corners, np.asarray(ids).reshape(-1), strict=True):
        p = undistorted_pixels(camera, np.asarray(quad, dtype=np.float64).reshape(4, 2))
        found[int(marker_id)] = _diagonals_cross(p)
    return found


def _diagonals_cross(quad: FloatArray) -> FloatArray:
    """Where the diagonals 0-2 and 1-3 of a quadrilateral cross (the centre of a square in perspective)."""
    line_a = np.cross(np.append(quad[0], 1.0), np.append(quad[2], 1.0))
    line_b = np.cross(np.append(quad[1], 1.0), np.append(quad[3], 1.0))
    point = np.cross(line_a, line_b)
    out: FloatArray = point[:2] / point[2]
    return out


def write_calibration(calibration: GroundCalibration, path: str | Path) -> None:
    storage = cv2.FileStorage(os.fspath(path), cv2.FILE_STORAGE_WRITE)
    try:
        storage.writeComment("avapp ground homography (avapp topview-calibrate): floor (x, y, 1) in base_link, m,")
        storage.writeComment("to undistorted pixels (u w, v w, w) of the image size below")
        storage.write("camera_name", calibration.camera_name)
        storage.write("image_width", calibration.width_px)
        storage.write("image_height", calibration.height_px)
        storage.write("H_image_floor", calibration.homography)
        storage.write("rms_px", calibration.rms_px)
        storage.writeComment("the pose of the optical frame in base_link this implies (for the camera file)")
        storage.write("T_base_camera", calibration.base_from_camera)
    finally:
        storage.release()


def read_homography(path: str | Path, camera: CameraModel) -> FloatArray:
    """The homography of a calibration file, at ``camera``'s image size; ``ConfigError`` naming the file."""
    file = os.fspath(path)
    if not os.path.isfile(file):
        raise ConfigError(f"{file}: no such file")
    storage = cv2.FileStorage(file, cv2.FILE_STORAGE_READ)
    try:
        node = storage.getNode("H_image_floor")
        width = storage.getNode("image_width")
        height = storage.getNode("image_height")
        if node.empty() or width.empty() or height.empty():
            raise ConfigError(f"{file}: needs H_image_floor, image_width and image_height")
        homography = np.asarray(node.mat(), dtype=np.float64)
        size = (int(width.real()), int(height.real()))
    finally:
        storage.release()
    if homography.shape != (3, 3) or not np.all(np.isfinite(homography)):
        raise ConfigError(f"{file}: key 'H_image_floor': must be a finite 3x3 matrix")
    at_size = camera.scaled(*size)
    out: FloatArray = camera.camera_matrix @ np.linalg.inv(at_size.camera_matrix) @ homography
    return out


# --- command line --------------------------------------------------------------------------------


def _pair(text: str, what: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        a, b = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be two numbers A,B, got {text!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise argparse.ArgumentTypeError(f"{what} must be finite, got {text!r}")
    return a, b


def _point(text: str) -> tuple[tuple[float, float], tuple[float, float]]:
    pixel, sep, floor = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"a point is U,V=X,Y (pixel=floor m), got {text!r}")
    return _pair(pixel, "a pixel"), _pair(floor, "a floor point")


def _marker(text: str) -> tuple[int, tuple[float, float]]:
    marker, sep, floor = text.partition("=")
    if not sep or not marker.strip().isdigit():
        raise argparse.ArgumentTypeError(f"a marker is ID=X,Y (ArUco id=floor m), got {text!r}")
    return int(marker), _pair(floor, "a floor point")


class _Parser(argparse.ArgumentParser):
    """Bad arguments are one line (a ConfigError), not the usage text."""

    def error(self, message: str) -> Any:
        raise ConfigError(message)


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = _Parser(
        prog="avapp topview-calibrate",
        description="Fit a camera's ground homography from four (or more) floor points of one of its images.",
    )
    parser.add_argument("--rig", default="r2g", help="rig name or file whose pair --camera names (default r2g)")
    parser.add_argument("--camera", default="front", help="pair of the rig (its left eye), default front")
    parser.add_argument("--camera-file", type=Path, help="an eye file instead of the rig (intrinsics used only)")
    parser.add_argument("--image", type=Path, help="the camera's image (a side-by-side frame: its left eye)")
    parser.add_argument("--size", help="image size WxH when no --image is given (default: the camera file's)")
    parser.add_argument("--point", type=_point, action="append", default=[], help="U,V=X,Y: pixel and floor point")
    parser.add_argument("--marker", type=_marker, action="append", default=[], help="ID=X,Y: an ArUco floor marker")
    parser.add_argument("--out", type=Path, help="file to write (default topview_<camera>.yaml)")
    return parser.parse_args(list(argv))


def main(argv: Sequence[str]) -> int:
    try:
        args = parse_args(argv)
        camera = read_camera_file(args.camera_file) if args.camera_file else load_rig(args.rig).pair(args.camera).left
        image: npt.NDArray[np.uint8] | None = None
        if args.image is not None:
            read = cv2.imread(os.fspath(args.image), cv2.IMREAD_COLOR)
            if read is None:
                raise ConfigError(f"{args.image}: not a readable image")
            image = np.asarray(read, dtype=np.uint8)
            if image.shape[1] * camera.height_px == 2 * image.shape[0] * camera.width_px:  # both eyes
                image = np.ascontiguousarray(image[:, : image.shape[1] // 2])
            camera = camera.scaled(image.shape[1], image.shape[0])
        elif args.size:
            width, _, height = args.size.partition("x")
            camera = camera.scaled(int(width), int(height))
        if bool(args.point) == bool(args.marker):
            raise ConfigError("give either four or more --point or four or more --marker")
        if args.marker:
            if image is None:
                raise ConfigError("--marker needs --image")
            centres = marker_centres(camera, image)
            missing = [m for m, _ in args.marker if m not in centres]
            if missing:
                seen = ", ".join(str(k) for k in sorted(centres)) or "none"
                raise ConfigError(f"{args.image}: markers {missing} not found (found: {seen})")
            calibration = calibrate_undistorted(
                camera, [centres[m] for m, _ in args.marker], [xy for _, xy in args.marker]
            )
        else:
            calibration = calibrate_ground(camera, [p for p, _ in args.point], [xy for _, xy in args.point])
    except (ConfigError, ValueError, KeyError) as error:
        print(f"avapp topview-calibrate: {error}")
        return 2
    out = args.out or Path(f"topview_{args.camera}.yaml")
    write_calibration(calibration, out)
    pose = calibration.base_from_camera
    axis = pose[:3, 2]
    yaw = math.degrees(math.atan2(axis[1], axis[0]))
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -axis[2]))))
    print(
        f"{out}: {camera.name} at {camera.width_px}x{camera.height_px} px,"
        f" reprojection RMS {calibration.rms_px:.3f} px;"
        f" camera at x={pose[0, 3]:+.3f} y={pose[1, 3]:+.3f} z={pose[2, 3]:.3f} m, yaw {yaw:+.1f} deg,"
        f" pitch {pitch:.1f} deg down"
    )
    return 0
