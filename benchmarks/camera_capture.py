"""Capture throughput and latency of the car's camera drivers, without a camera.

- ``pipe``: the CSI driver's reader (``avapp.drivers.csi``) on a child
  process that writes raw BGR side-by-side frames to its stdout as fast as
  it can, as ``gst-launch-1.0 ... ! fdsink`` does: the most frames per second
  the pipe and the reader carry at a frame size (a stereo 1280 x 720 pair is
  2560 x 720 x 3 = 5.5 MB per frame), and the capture-to-read latency of a
  reader that awaits every frame on the event loop.
- ``video``: the V4L2 driver's OpenCV capture code on an MJPG video file
  (``cv2.CAP_ANY``: the same grab/retrieve/decode as a UVC camera's MJPG
  stream, without the USB transfer): the MJPG decode rate of one camera.

The car's cameras deliver 30 frames per second each; a figure far above
that leaves the CPU to detection.

    python -m benchmarks.camera_capture [--sizes 2560x720,1280x360] [--seconds 2]
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from avapp import log
from avapp.drivers.capture import ThreadedCamera
from avapp.drivers.csi import CsiCamera
from avapp.drivers.v4l2 import V4L2StereoCamera

_WRITER = """
import sys
w, h = int(sys.argv[1]), int(sys.argv[2])
frame = bytes(range(256)) * (w * h * 3 // 256) + bytes(w * h * 3 % 256)
out = sys.stdout.buffer
try:
    while True:
        out.write(frame)
except (BrokenPipeError, KeyboardInterrupt):
    pass
"""


async def _measure(camera: ThreadedCamera, seconds: float) -> tuple[float, float, float]:
    """(frames read per second, mean latency ms, max latency ms) over ``seconds`` after the first frame."""
    await camera.read()
    start_s = time.perf_counter()
    first = camera.stats().delivered
    while time.perf_counter() - start_s < seconds:
        await camera.read()
    elapsed_s = time.perf_counter() - start_s
    stats = camera.stats()
    return (stats.delivered - first) / elapsed_s, stats.latency_mean_s * 1e3, stats.latency_max_s * 1e3


def bench_pipe(width: int, height: int, seconds: float) -> str:
    command = [sys.executable, "-c", _WRITER, str(width), str(height)]
    eye_w = width // 2
    camera = CsiCamera("bench", "0", width_px=eye_w, height_px=height, frame_rate_hz=30.0, command=command)
    try:
        fps, mean_ms, max_ms = asyncio.run(_measure(camera, seconds))
        captured = camera.stats().captured
    finally:
        camera.close()
    mb_s = fps * width * height * 3 / 1e6
    return (
        f"pipe  {width}x{height}: {fps:7.1f} frames/s read ({mb_s:6.0f} MB/s), {captured} captured, "
        f"latency {mean_ms:.2f} ms mean, {max_ms:.2f} ms max"
    )


def bench_video(width: int, height: int, seconds: float) -> str:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "mjpg.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (width, height))
        rng = np.random.default_rng(0)
        base = cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (0, 0), 3)
        for k in range(60):
            writer.write(np.roll(base, 4 * k, axis=1))
        writer.release()
        camera = V4L2StereoCamera(
            "bench",
            str(path),
            width_px=width // 2,
            height_px=height,
            frame_rate_hz=30.0,
            api=cv2.CAP_ANY,
            reconnect_s=0.001,  # the end of the file: start over at once
        )
        try:
            start_s = time.perf_counter()
            frames = 0

            async def read_all() -> None:
                nonlocal frames
                while time.perf_counter() - start_s < seconds:
                    try:
                        await camera.read()
                    except Exception:  # the end of the file is a reconnect: keep counting
                        await asyncio.sleep(0.001)
                        continue
                    frames += 1

            asyncio.run(read_all())
            elapsed_s = time.perf_counter() - start_s
            stats = camera.stats()
        finally:
            camera.close()
    return (
        f"video {width}x{height}: {stats.captured / elapsed_s:7.1f} MJPG frames/s decoded, "
        f"{frames / elapsed_s:.1f} read, latency {stats.latency_mean_s * 1e3:.2f} ms mean"
    )


def main() -> None:
    log.configure("error")  # the end of the video file is a reconnect each time round
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--sizes", default="2560x720,1280x360", help="side-by-side frame sizes, WxH,...")
    parser.add_argument("--seconds", type=float, default=2.0)
    args = parser.parse_args()
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.split("x"))
        print(bench_pipe(width, height, args.seconds), flush=True)
        print(bench_video(width, height, args.seconds), flush=True)


if __name__ == "__main__":
    main()
