"""Cameras that replay files: a video file, a folder of images, or a run log's frames.

Behind the same ``Camera`` interface as the V4L2 and CSI drivers (the same
capture thread, stamps, counters and fault lines), for replaying a drive and
for tests. Frames come at ``frame_rate_hz``; a run log's frames by default at
the intervals they were recorded (``frame_rate_hz`` then only sets the
counters' nominal rate). At the end of the source the replay starts over
(``loop=True``) or the camera reports one fault line.

A run log source is ``RUN/log.mcap`` (or its run directory), and the frames
are the ``CompressedImage`` messages of topic ``camera_<name>``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.drivers.capture import ThreadedCamera
from avapp.errors import AvappError, DriverInitError, DriverOperationError

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm"})
_LOG_NAME = "log.mcap"


def source_kind(path: Path) -> str:
    """``"log"``, ``"images"`` or ``"video"``: what a file camera's source is."""
    if path.is_dir():
        return "log" if (path / _LOG_NAME).is_file() else "images"
    return "log" if path.suffix == ".mcap" else "video"


class FileCamera(ThreadedCamera):
    """Camera ``name`` replaying ``source`` (see the module docstring).

    ``size``: (width, height) every frame must have (the side-by-side frame),
    or None to accept the source's. ``realtime_log``: pace a run log's frames
    by their recorded stamps.
    """

    def __init__(
        self,
        name: str,
        source: str | Path,
        *,
        frame_rate_hz: float,
        size: tuple[int, int] | None = None,
        loop: bool = True,
        realtime_log: bool = True,
        reconnect_s: float = 1.0,
        time_origin_s: float = 0.0,
    ) -> None:
        super().__init__(
            name,
            device=str(source),
            frame_rate_hz=frame_rate_hz,
            reconnect_s=reconnect_s,
            time_origin_s=time_origin_s,
        )
        self.source = Path(source)
        self.size = size
        self.loop = loop
        self.realtime_log = realtime_log
        self._frames: Iterator[tuple[npt.NDArray[Any], float | None]] | None = None
        self._next_s = math.nan
        self._last_stamp_s: float | None = None
        self._yielded = 0

    def _open(self) -> None:
        if not self.source.exists():
            raise DriverInitError(f"camera {self.name}: {self.source}: no such file or folder")
        self._start_over()
        self._next_s = math.nan

    def _start_over(self) -> None:
        kind = source_kind(self.source)
        self._frames = {"log": self._log_frames, "images": self._image_frames, "video": self._video_frames}[kind]()
        self._last_stamp_s = None
        self._yielded = 0

    def _video_frames(self) -> Iterator[tuple[npt.NDArray[Any], float | None]]:
        capture = cv2.VideoCapture(str(self.source), cv2.CAP_ANY)
        if not capture.isOpened():
            capture.release()
            raise DriverInitError(f"camera {self.name}: {self.source}: not a video file OpenCV can read")

        def frames() -> Iterator[tuple[npt.NDArray[Any], float | None]]:
            try:
                while True:
                    ok, image = capture.read()
                    if not ok or image is None:
                        return
                    yield image, None
            finally:
                capture.release()

        return frames()

    def _image_frames(self) -> Iterator[tuple[npt.NDArray[Any], float | None]]:
        files = sorted(p for p in self.source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise DriverInitError(f"camera {self.name}: {self.source}: no images in the folder")

        def frames() -> Iterator[tuple[npt.NDArray[Any], float | None]]:
            for file in files:
                image = cv2.imread(str(file), cv2.IMREAD_COLOR)
                if image is None:
                    raise DriverOperationError(f"camera {self.name}: {file}: not an image OpenCV can read")
                yield image, None

        return frames()

    def _log_frames(self) -> Iterator[tuple[npt.NDArray[Any], float | None]]:
        from avapp.runlog import read_messages

        path = self.source / _LOG_NAME if self.source.is_dir() else self.source
        topic = f"camera_{self.name}"
        try:
            messages = read_messages(path, topics=[topic])
        except (AvappError, OSError, ValueError) as error:
            raise DriverInitError(f"camera {self.name}: {path}: not a readable run log: {error}") from None

        def frames() -> Iterator[tuple[npt.NDArray[Any], float | None]]:
            count = 0
            for logged in messages:
                message = logged.message
                image = cv2.imdecode(np.frombuffer(message.data, np.uint8), cv2.IMREAD_COLOR)
                if image is None:
                    raise DriverOperationError(
                        f"camera {self.name}: {path}: frame {message.sequence} of {topic} does not decode"
                    )
                count += 1
                yield image, float(message.stamp_s)
            if count == 0:
                raise DriverOperationError(f"camera {self.name}: {path}: no frames on topic {topic}")

        return frames()

    def _grab(self) -> tuple[npt.NDArray[Any], float]:
        frames = self._frames
        if frames is None:
            raise DriverOperationError(f"camera {self.name}: {self.source} is not open")
        item = next(frames, None)
        if item is None:
            if not self.loop or self._yielded == 0:
                raise DriverOperationError(f"camera {self.name}: {self.source}: end of the recording")
            self._start_over()
            return self._grab()
        image, stamp_s = item
        self._yielded += 1
        if self.size is not None and (image.shape[1], image.shape[0]) != self.size:
            raise DriverOperationError(
                f"camera {self.name}: {self.source}: a {image.shape[1]}x{image.shape[0]} frame, "
                f"expected {self.size[0]}x{self.size[1]}"
            )
        # Pace: the recorded interval for a run log, else the nominal period.
        period_s = 1.0 / self.frame_rate_hz
        if self.realtime_log and stamp_s is not None and self._last_stamp_s is not None:
            period_s = min(max(0.0, stamp_s - self._last_stamp_s), 1.0)
        if stamp_s is not None:
            self._last_stamp_s = stamp_s
        now_s = time.monotonic()
        # A replay that fell behind (a reconnect, a stalled thread) restarts its schedule, no burst.
        late = math.isnan(self._next_s) or self._next_s + period_s < now_s - period_s
        self._next_s = now_s if late else self._next_s + period_s
        if self._stop.wait(max(0.0, self._next_s - time.monotonic())):
            raise DriverOperationError(f"camera {self.name}: closed")
        return image, time.monotonic()

    def _close_device(self) -> None:
        frames, self._frames = self._frames, None
        close = getattr(frames, "close", None)
        if close is not None:
            close()
