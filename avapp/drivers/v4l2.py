"""USB stereo cameras through OpenCV's V4L2 backend.

An ELP-style stereo module is one UVC device that delivers both eyes as one
side-by-side MJPG frame (left eye in the left half). The frame size asked
for is the rig's camera file size with the width doubled, at the configured
frame rate; a camera that delivers another size is refused at open with one
line (a wrong mode would silently break every pixel of the calibration).

Frames are stamped with the V4L2 buffer timestamp (``CAP_PROP_POS_MSEC`` of
the V4L2 backend is the buffer's ``timeval``, on ``CLOCK_MONOTONIC`` for
uvcvideo); where that is not on the monotonic clock, with the time the grab
returned. ``CAP_PROP_BUFFERSIZE`` 1 keeps the driver's queue short, so a
frame's latency is its exposure and transfer, not a queue of old frames.
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy.typing as npt

from avapp.drivers.capture import ThreadedCamera
from avapp.errors import DriverInitError, DriverOperationError


class V4L2StereoCamera(ThreadedCamera):
    """One side-by-side stereo camera at ``device`` (``/dev/video0`` or a udev name).

    ``width_px``/``height_px``: one eye's image (the camera file's); the
    device frame is ``2 * width_px`` by ``height_px``. ``api`` is OpenCV's
    capture backend (``cv2.CAP_V4L2``; tests open a video file with
    ``cv2.CAP_ANY`` through the same code).
    """

    def __init__(
        self,
        name: str,
        device: str,
        *,
        width_px: int,
        height_px: int,
        frame_rate_hz: float,
        fourcc: str = "MJPG",
        api: int = cv2.CAP_V4L2,
        reconnect_s: float = 1.0,
        time_origin_s: float = 0.0,
    ) -> None:
        super().__init__(
            name, device=device, frame_rate_hz=frame_rate_hz, reconnect_s=reconnect_s, time_origin_s=time_origin_s
        )
        if len(fourcc) != 4:
            raise ValueError(f"camera {name}: fourcc must be 4 characters, got {fourcc!r}")
        self.frame_width_px = 2 * width_px
        self.frame_height_px = height_px
        self.fourcc = fourcc
        self.api = api
        self._capture: Any = None

    def _open(self) -> None:
        # A numeric device ("0") is an index, as OpenCV's samples take it.
        source: int | str = int(self.device) if self.device.isdigit() else self.device
        capture = cv2.VideoCapture(source, self.api)
        if not capture.isOpened():
            capture.release()
            raise DriverInitError(f"camera {self.name}: {self.device} does not open (unplugged, or no access?)")
        capture.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*self.fourcc))
        capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.frame_width_px)
        capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.frame_height_px)
        capture.set(cv2.CAP_PROP_FPS, self.frame_rate_hz)
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if size != (self.frame_width_px, self.frame_height_px):
            capture.release()
            raise DriverInitError(
                f"camera {self.name}: {self.device} delivers {size[0]}x{size[1]}, the camera file wants "
                f"{self.frame_width_px}x{self.frame_height_px} (two eyes side by side)"
            )
        self._capture = capture

    def _grab(self) -> tuple[npt.NDArray[Any], float]:
        capture = self._capture
        if capture is None:
            raise DriverOperationError(f"camera {self.name}: {self.device} is not open")
        if not capture.grab():
            raise DriverOperationError(f"camera {self.name}: {self.device} delivers no frames (unplugged?)")
        grabbed_s = time.monotonic()
        stamp_ms = capture.get(cv2.CAP_PROP_POS_MSEC)
        ok, image = capture.retrieve()
        if not ok or image is None:
            raise DriverOperationError(f"camera {self.name}: {self.device}: a frame does not decode")
        if image.shape[:2] != (self.frame_height_px, self.frame_width_px):
            raise DriverOperationError(
                f"camera {self.name}: {self.device} sent a {image.shape[1]}x{image.shape[0]} frame, "
                f"expected {self.frame_width_px}x{self.frame_height_px}"
            )
        # The buffer time when it is on this clock; the base class checks it is plausible.
        stamp_s = stamp_ms / 1e3 if self.api == cv2.CAP_V4L2 and stamp_ms > 0.0 else grabbed_s
        return image, stamp_s

    def _close_device(self) -> None:
        capture, self._capture = self._capture, None
        if capture is not None:
            capture.release()
