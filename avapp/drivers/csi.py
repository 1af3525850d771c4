"""The CSI camera through GStreamer's ``nvarguscamerasrc``, read from a ``gst-launch-1.0`` pipe.

The OpenCV wheels have no GStreamer, so the pipeline runs as a child
process that writes raw BGR frames to its stdout (``fdsink``), and the
capture thread reads exactly one frame's bytes at a time. A stereo CSI
module (one sensor id delivering both eyes side by side) gives frames of
twice the camera file's width; a mono sensor is a camera whose file says
its own width (``side_by_side=False``).

The pipe gives no buffer times: a frame is stamped when its last byte has
been read, which is later than the exposure by the ISP and conversion time
(a few ms on an Orin at 1280x720).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from collections.abc import Sequence
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from avapp.drivers.capture import ThreadedCamera
from avapp.errors import DriverInitError, DriverOperationError

GST_LAUNCH = "gst-launch-1.0"
_BYTES_PER_PIXEL = 3  # BGR


def argus_pipeline(sensor_id: int, width_px: int, height_px: int, frame_rate_hz: float) -> list[str]:
    """``gst-launch-1.0`` arguments: ``nvarguscamerasrc`` to raw BGR on stdout."""
    rate = f"{round(frame_rate_hz * 1000)}/1000"
    caps = f"video/x-raw(memory:NVMM),width={width_px},height={height_px},framerate={rate},format=NV12"
    return [
        "-q",
        "nvarguscamerasrc",
        f"sensor-id={sensor_id}",
        "!",
        caps,
        "!",
        "nvvidconv",
        "!",
        "video/x-raw,format=BGRx",
        "!",
        "videoconvert",
        "!",
        "video/x-raw,format=BGR",
        "!",
        "fdsink",
        "fd=1",
        "sync=false",
    ]


class CsiCamera(ThreadedCamera):
    """A CSI camera: ``gst-launch-1.0`` (or ``command``) writing raw BGR frames to its stdout.

    ``device`` is the sensor id (``"0"``). ``command`` replaces the whole
    command line (a different pipeline, or a test's frame writer); without
    it ``gst-launch-1.0`` must be on the PATH.
    """

    def __init__(
        self,
        name: str,
        device: str,
        *,
        width_px: int,
        height_px: int,
        frame_rate_hz: float,
        side_by_side: bool = True,
        command: Sequence[str] | None = None,
        reconnect_s: float = 1.0,
        time_origin_s: float = 0.0,
    ) -> None:
        super().__init__(
            name, device=device, frame_rate_hz=frame_rate_hz, reconnect_s=reconnect_s, time_origin_s=time_origin_s
        )
        self.frame_width_px = 2 * width_px if side_by_side else width_px
        self.frame_height_px = height_px
        self.frame_bytes = self.frame_width_px * self.frame_height_px * _BYTES_PER_PIXEL
        if command is None and not device.isdigit():
            raise ValueError(f"camera {name}: a CSI device is a sensor id (0, 1, ...), got {device!r}")
        self.command = list(command) if command is not None else None
        self._process: subprocess.Popen[bytes] | None = None

    def command_line(self) -> list[str]:
        if self.command is not None:
            return self.command
        gst = shutil.which(GST_LAUNCH)
        if gst is None:
            raise DriverInitError(
                f"camera {self.name}: {GST_LAUNCH} not found on PATH; the CSI camera needs GStreamer with "
                "nvarguscamerasrc (JetPack's nvidia-l4t-gstreamer)"
            )
        return [gst, *argus_pipeline(int(self.device), self.frame_width_px, self.frame_height_px, self.frame_rate_hz)]

    def _open(self) -> None:
        argv = self.command_line()
        try:
            self._process = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
            )
        except OSError as error:
            raise DriverInitError(f"camera {self.name}: {argv[0]} does not start: {error.strerror or error}") from None

    def _grab(self) -> tuple[npt.NDArray[Any], float]:
        process = self._process
        if process is None or process.stdout is None:
            raise DriverOperationError(f"camera {self.name}: the capture pipeline is not running")
        buffer = bytearray(self.frame_bytes)
        got = _read_exactly(process.stdout, memoryview(buffer))
        stamp_s = time.monotonic()
        if got < self.frame_bytes:
            raise DriverOperationError(f"camera {self.name}: sensor {self.device}: {self._ended(process, got)}")
        image = np.frombuffer(buffer, dtype=np.uint8).reshape(self.frame_height_px, self.frame_width_px, 3)
        return image, stamp_s

    def _ended(self, process: subprocess.Popen[bytes], got: int) -> str:
        """One line on why the pipe ended: the exit status and the last line the pipeline wrote."""
        try:
            code = process.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            code = None
        last = ""
        if process.stderr is not None and code is not None:
            lines = process.stderr.read().decode("utf-8", "replace").strip().splitlines()
            last = f": {lines[-1].strip()[:200]}" if lines else ""
        where = "between frames" if got == 0 else f"{got} bytes into a frame"
        status = "still running" if code is None else f"exit status {code}"
        return f"the capture pipeline ended {where} ({status}){last}"

    def _close_device(self) -> None:
        process, self._process = self._process, None
        if process is None:
            return
        if process.poll() is None:
            # SIGINT lets gst-launch send EOS and release the Argus session cleanly.
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        for stream in (process.stdout, process.stderr):
            if stream is not None:
                stream.close()

    def _interrupt(self) -> None:
        process = self._process
        if process is not None and process.poll() is None:
            process.send_signal(signal.SIGINT)


def _read_exactly(stream: IO[bytes], view: memoryview) -> int:
    """Fill ``view`` from ``stream``; the bytes read (fewer only at end of stream)."""
    fd = stream.fileno()
    got = 0
    while got < len(view):
        n = os.readv(fd, [view[got:]])
        if n == 0:
            break
        got += n
    return got
