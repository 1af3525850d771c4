"""Frame capture on a thread of its own, for the car's cameras (V4L2, CSI, file replay).

A camera's device calls block (a V4L2 dequeue, a pipe read), so each camera
captures on its own thread and the event loop only waits for the next frame
(``read()``): no device call ever runs on the loop. The thread keeps the
latest frame only, so a slow reader gets the newest image, never a backlog;
frames overwritten before anyone read them count as dropped.

Each frame is stamped at capture, on the monotonic clock (the device's own
buffer time where the backend gives one), shifted by ``time_origin_s`` onto
the app's clock (``RealClock`` is the monotonic clock zeroed at its start).

A device that fails (unplugged, a pipe that ends) is a fault, not a crash:
``read()`` raises one ``DriverOperationError`` line naming the camera and
its device while the thread reopens it every ``reconnect_s``; frames resume
by themselves once it is back.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy.typing as npt

from avapp import log
from avapp.camera import split_side_by_side
from avapp.drivers.base import Camera, CameraFrame
from avapp.errors import DriverError, DriverOperationError

logger = log.get_logger("avapp.drivers.camera")

# A capture stamp this much before the grab returned is not believed (a
# backend whose buffer times are on another clock): the grab time is used.
_MAX_STAMP_AGE_S = 1.0
# Counters go to the process log at most this often, and only when they changed.
_STATS_LOG_PERIOD_S = 10.0


@dataclass(frozen=True, slots=True)
class CaptureStats:
    """A camera's counters since it was made.

    ``dropped``: frames captured but replaced before being read;
    ``missed``: frames the device should have delivered by its nominal rate
    but did not (gaps between capture stamps); ``latency_*``: from the capture
    stamp to the moment ``read()`` returned the frame.
    """

    captured: int
    delivered: int
    dropped: int
    missed: int
    reconnects: int
    latency_mean_s: float
    latency_max_s: float
    fault: str | None


class ThreadedCamera(Camera, ABC):
    """A ``Camera`` whose device is read on its own thread (see the module docstring).

    Backends implement ``_open`` (raise ``DriverError`` when the device is not
    there), ``_grab`` (block for one frame; return the image and its
    monotonic capture time, or raise ``DriverError``) and ``_close_device``.
    ``start()`` launches the thread; ``read()`` starts it on first use.
    """

    def __init__(
        self,
        name: str,
        *,
        device: str,
        frame_rate_hz: float,
        reconnect_s: float = 1.0,
        time_origin_s: float = 0.0,
    ) -> None:
        super().__init__(name)
        if not (math.isfinite(frame_rate_hz) and frame_rate_hz > 0.0):
            raise ValueError(f"camera {name}: frame_rate_hz must be > 0, got {frame_rate_hz}")
        self.device = device
        self.frame_rate_hz = frame_rate_hz
        self.reconnect_s = reconnect_s
        self.time_origin_s = time_origin_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._latest: CameraFrame | None = None
        self._latest_mono_s = math.nan
        self._read_sequence = -1
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]] = []
        self._fault: str | None = None
        self._captured = 0
        self._delivered = 0
        self._dropped = 0
        self._missed = 0
        self._reconnects = 0
        self._latency_sum_s = 0.0
        self._latency_max_s = 0.0
        self._last_capture_mono_s = math.nan
        self._closed = False
        self._logged: tuple[int, int, int] = (0, 0, 0)
        self._logged_at_s = time.monotonic()

    # --- backend hooks (called on the capture thread only) ---------------------

    @abstractmethod
    def _open(self) -> None:
        """Open the device; raise ``DriverError`` (one line naming it) when that fails."""

    @abstractmethod
    def _grab(self) -> tuple[npt.NDArray[Any], float]:
        """Block for the next frame: (BGR image, monotonic capture time, s); ``DriverError`` if lost."""

    @abstractmethod
    def _close_device(self) -> None:
        """Release the device (safe when it is not open)."""

    # --- the thread ----------------------------------------------------------------

    def start(self) -> None:
        """Start capturing (idempotent)."""
        if self._closed:
            raise DriverOperationError(f"camera {self.name}: started after close")
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        opened = False
        while not self._stop.is_set():
            if not opened:
                try:
                    self._open()
                except Exception as error:  # a backend's own error (cv2.error, OSError) is a fault too
                    self._set_fault(self._line(error))
                    self._close_device()
                    self._stop.wait(self.reconnect_s)
                    continue
                opened = True
                self._set_fault(None)
            try:
                image, capture_mono_s = self._grab()
            except Exception as error:  # the thread must outlive any device error
                if self._stop.is_set():
                    break
                with self._lock:
                    self._reconnects += 1
                self._set_fault(self._line(error))
                self._close_device()
                opened = False
                self._stop.wait(self.reconnect_s)
                continue
            self._post(image, capture_mono_s)
        self._close_device()

    def _line(self, error: Exception) -> str:
        """A driver error's own line; anything else named with the camera and its device."""
        if isinstance(error, DriverError):
            return str(error)
        text = " ".join(str(error).split())[:200]
        return f"camera {self.name}: {self.device}: {type(error).__name__}: {text}"

    def _set_fault(self, text: str | None) -> None:
        with self._lock:
            if text == self._fault:
                return
            self._fault = text
            waiters, self._waiters = self._waiters, []
        if text is None:
            logger.info("camera up", camera=self.name, device=self.device)
        else:
            logger.error("camera fault", camera=self.name, error=text)
        for loop, future in waiters:
            loop.call_soon_threadsafe(_wake, future)

    def _post(self, image: npt.NDArray[Any], capture_mono_s: float) -> None:
        now_mono_s = time.monotonic()
        if not (now_mono_s - _MAX_STAMP_AGE_S <= capture_mono_s <= now_mono_s):
            capture_mono_s = now_mono_s
        with self._lock:
            gap_s = capture_mono_s - self._last_capture_mono_s
            if math.isfinite(gap_s):
                # A gap of n nominal periods means n - 1 frames that never came.
                self._missed += max(0, round(gap_s * self.frame_rate_hz) - 1)
            self._last_capture_mono_s = capture_mono_s
            if self._latest is not None and self._latest.sequence > self._read_sequence:
                self._dropped += 1
            sequence = self._captured
            self._captured += 1
            self._latest = CameraFrame(capture_mono_s - self.time_origin_s, self.name, image, sequence)
            self._latest_mono_s = capture_mono_s
            waiters, self._waiters = self._waiters, []
        for loop, future in waiters:
            loop.call_soon_threadsafe(_wake, future)
        self._maybe_log_stats(now_mono_s)

    def _maybe_log_stats(self, now_mono_s: float) -> None:
        if now_mono_s - self._logged_at_s < _STATS_LOG_PERIOD_S:
            return
        self._logged_at_s = now_mono_s
        counters = (self._dropped, self._missed, self._reconnects)
        if counters != self._logged:
            self._logged = counters
            self._log_stats("camera counters")

    def _log_stats(self, what: str) -> None:
        stats = self.stats()
        logger.info(
            what,
            camera=self.name,
            captured=stats.captured,
            delivered=stats.delivered,
            dropped=stats.dropped,
            missed=stats.missed,
            reconnects=stats.reconnects,
            latency_mean_ms=round(stats.latency_mean_s * 1e3, 2) if math.isfinite(stats.latency_mean_s) else None,
            latency_max_ms=round(stats.latency_max_s * 1e3, 2),
        )

    # --- the event loop's side ---------------------------------------------------

    async def read(self) -> CameraFrame:
        """The newest frame not yet read; waits for one. A faulted camera raises at once."""
        if self._closed:
            raise DriverOperationError(f"camera {self.name}: read after close")
        self.start()
        loop = asyncio.get_running_loop()
        while True:
            with self._lock:
                frame = self._latest
                if frame is not None and frame.sequence > self._read_sequence:
                    self._read_sequence = frame.sequence
                    latency_s = max(0.0, time.monotonic() - self._latest_mono_s)
                    self._delivered += 1
                    self._latency_sum_s += latency_s
                    self._latency_max_s = max(self._latency_max_s, latency_s)
                    return frame
                if self._fault is not None:
                    raise DriverOperationError(self._fault)
                future: asyncio.Future[None] = loop.create_future()
                self._waiters.append((loop, future))
            try:
                await future
            finally:
                if not future.done():
                    with self._lock:
                        self._waiters = [w for w in self._waiters if w[1] is not future]

    async def read_eyes(self) -> tuple[CameraFrame, npt.NDArray[Any], npt.NDArray[Any]]:
        """The next frame and its left and right eye images (views of the side-by-side frame)."""
        frame = await self.read()
        try:
            left, right = split_side_by_side(frame.image)
        except ValueError as error:
            raise DriverOperationError(f"camera {self.name}: {error}") from None
        return frame, left, right

    def stats(self) -> CaptureStats:
        with self._lock:
            mean_s = self._latency_sum_s / self._delivered if self._delivered else math.nan
            return CaptureStats(
                captured=self._captured,
                delivered=self._delivered,
                dropped=self._dropped,
                missed=self._missed,
                reconnects=self._reconnects,
                latency_mean_s=mean_s,
                latency_max_s=self._latency_max_s,
                fault=self._fault,
            )

    def close(self) -> None:
        """Stop the thread and release the device. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._interrupt()
        thread = self._thread
        if thread is not None:
            thread.join(timeout=max(2.0, 2.0 / self.frame_rate_hz))
        else:
            self._close_device()
        if self._captured:
            self._log_stats("camera closed")

    def _interrupt(self) -> None:
        """Unblock a pending ``_grab`` (a backend whose reads can hang overrides it)."""


def _wake(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)
