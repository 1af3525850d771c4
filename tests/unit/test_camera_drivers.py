"""The car's camera drivers: V4L2 capture code on a real video file, the CSI pipe reader on a
real child process writing raw frames, file replay (video, images, run log), reconnect, faults."""

from __future__ import annotations

import asyncio
import os
import sys
import time
from collections.abc import Awaitable
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from avapp.camera import Rig, load_rig, split_side_by_side, write_rig
from avapp.drivers.base import CameraFrame
from avapp.drivers.cameras import CameraDeviceConfig, CamerasConfig, build_cameras
from avapp.drivers.capture import ThreadedCamera
from avapp.drivers.csi import CsiCamera
from avapp.drivers.filecam import FileCamera
from avapp.drivers.v4l2 import V4L2StereoCamera
from avapp.errors import ConfigError, DriverOperationError
from avapp.messages import CompressedImage
from avapp.runlog import RunLogWriter

# Run alone, after the parallel part of the suite (make test): capture threads and their stamps against the wall clock.
pytestmark = pytest.mark.realtime

T = TypeVar("T")
EYE_W, EYE_H = 32, 24


def _run(coro: Awaitable[T], timeout_s: float = 5.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


def _frame(k: int) -> npt.NDArray[np.uint8]:
    """A side-by-side frame: left eye dark, right eye bright, both carrying k."""
    image = np.zeros((EYE_H, 2 * EYE_W, 3), np.uint8)
    image[:, :EYE_W] = (10 + 10 * k) % 120
    image[:, EYE_W:] = 130 + (10 * k) % 120
    return image


def _video(path: Path, frames: int) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (2 * EYE_W, EYE_H))
    assert writer.isOpened()
    for k in range(frames):
        writer.write(_frame(k))
    writer.release()
    return path


async def _frames(camera: ThreadedCamera, n: int) -> list[CameraFrame]:
    return [await camera.read() for _ in range(n)]


async def _fault(camera: ThreadedCamera) -> str:
    """The camera's fault line, waiting for it to appear."""
    for _ in range(200):
        try:
            await camera.read()
        except DriverOperationError as error:
            return str(error)
    raise AssertionError("no fault")


async def _recovered(camera: ThreadedCamera) -> CameraFrame:
    """The first frame once the camera is back (reads fault meanwhile)."""
    for _ in range(200):
        try:
            return await camera.read()
        except DriverOperationError:
            await asyncio.sleep(0.01)
    raise AssertionError("no frame")


def test_v4l2_capture_splits_eyes_stamps_and_reconnects_after_the_device_goes(tmp_path: Path) -> None:
    video = tmp_path / "cam.avi"
    camera = V4L2StereoCamera(
        "front", str(video), width_px=EYE_W, height_px=EYE_H, frame_rate_hz=30.0, api=cv2.CAP_ANY, reconnect_s=0.05
    )

    async def drive() -> None:
        fault = await _fault(camera)  # not plugged in yet: a line naming the device, no crash
        assert fault == f"camera front: {video} does not open (unplugged, or no access?)"
        _video(video, 4)
        before = time.monotonic()
        frame = await _recovered(camera)
        left, right = split_side_by_side(frame.image)
        assert frame.image.shape == (EYE_H, 2 * EYE_W, 3) and frame.camera == "front"
        assert left.shape == right.shape == (EYE_H, EYE_W, 3)
        assert left.mean() < 100 < right.mean()
        assert before - 1.0 < frame.stamp_s <= time.monotonic()
        # The end of the file is the device going away: a fault line, then frames again.
        assert "delivers no frames (unplugged?)" in await _fault(camera)
        again = await _recovered(camera)
        assert again.sequence > frame.sequence

    try:
        _run(drive())
        stats = camera.stats()
        assert stats.reconnects >= 1 and stats.delivered >= 2 and stats.latency_max_s >= 0.0
    finally:
        camera.close()


def test_v4l2_refuses_a_device_of_another_size_in_one_line(tmp_path: Path) -> None:
    video = _video(tmp_path / "cam.avi", 2)
    camera = V4L2StereoCamera("rear", str(video), width_px=64, height_px=48, frame_rate_hz=30.0, api=cv2.CAP_ANY)
    try:
        assert _run(_fault(camera)) == (
            f"camera rear: {video} delivers 64x24, the camera file wants 128x48 (two eyes side by side)"
        )
    finally:
        camera.close()


_WRITER = """
import sys, time
w, h, n = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
for k in range(n):
    sys.stdout.buffer.write(bytes([k % 256]) * (w * h * 3))
    sys.stdout.buffer.flush()
    time.sleep(0.01)
sys.stdout.buffer.write(b"xx")  # a frame cut short
sys.stdout.buffer.flush()
sys.stderr.write("ERROR: pipeline doesn't want to preroll.\\n")
sys.exit(3)
"""


def test_csi_reads_raw_frames_from_the_pipeline_pipe_and_reports_its_end(tmp_path: Path) -> None:
    script = tmp_path / "fake_gst.py"
    script.write_text(_WRITER, encoding="utf-8")
    command = [sys.executable, str(script), str(2 * EYE_W), str(EYE_H), "3"]
    camera = CsiCamera(
        "left", "0", width_px=EYE_W, height_px=EYE_H, frame_rate_hz=100.0, command=command, reconnect_s=30.0
    )

    async def drive() -> tuple[list[CameraFrame], str]:
        frames = await _frames(camera, 1)
        return frames, await _fault(camera)

    try:
        frames, fault = _run(drive())
    finally:
        camera.close()
    assert frames[0].image.shape == (EYE_H, 2 * EYE_W, 3)
    assert frames[0].image.dtype == np.uint8 and len(np.unique(frames[0].image)) == 1
    assert camera.stats().captured == 3
    assert fault == (
        "camera left: sensor 0: the capture pipeline ended 2 bytes into a frame (exit status 3): "
        "ERROR: pipeline doesn't want to preroll."
    )


def test_csi_without_gstreamer_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", "")
    camera = CsiCamera("front", "0", width_px=EYE_W, height_px=EYE_H, frame_rate_hz=30.0)
    try:
        assert _run(_fault(camera)).startswith("camera front: gst-launch-1.0 not found on PATH")
    finally:
        camera.close()


def test_file_cameras_replay_video_images_and_run_log_frames(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    folder.mkdir()
    for k in range(3):
        cv2.imwrite(str(folder / f"{k:03d}.png"), _frame(k))
    log = tmp_path / "log.mcap"
    with RunLogWriter(log) as writer:
        writer.add_topic("camera_front", CompressedImage)
        for k in range(3):
            data = bytes(cv2.imencode(".png", _frame(k))[1])
            writer.write("camera_front", CompressedImage(0.01 * k, "camera_front", "png", data, k), log_time_s=0.01 * k)
    sources = {"video": _video(tmp_path / "v.avi", 3), "images": folder, "log": log}
    size = (2 * EYE_W, EYE_H)
    for kind, source in sources.items():
        camera = FileCamera("front", source, frame_rate_hz=200.0, size=size)
        try:
            frames = _run(_frames(camera, 5))  # 3 frames, then the replay starts over
            dropped = camera.stats().dropped
            _, left, right = _run(camera.read_eyes())
        finally:
            camera.close()
        levels = [int(f.image[0, 0, 0]) for f in frames]
        # Frame k of the source, k = sequence mod 3 (a reader that falls behind skips frames,
        # each counted as dropped). Exact for lossless sources; MJPG within its compression error.
        expected = [10 + 10 * (f.sequence % 3) for f in frames]
        assert np.allclose(levels, expected, atol=3), (kind, levels, expected)
        assert dropped >= frames[-1].sequence + 1 - len(frames)
        assert [f.stamp_s for f in frames] == sorted(f.stamp_s for f in frames)
        assert left.shape == right.shape == (EYE_H, EYE_W, 3) and left.mean() < 100 < right.mean()


def test_a_file_camera_without_its_topic_or_past_its_end_faults_in_one_line(tmp_path: Path) -> None:
    log = tmp_path / "log.mcap"
    with RunLogWriter(log) as writer:
        writer.add_topic("camera_front", CompressedImage)
    camera = FileCamera("rear", log, frame_rate_hz=100.0, loop=False)
    try:
        assert _run(_fault(camera)) == f"camera rear: {log}: no frames on topic camera_rear"
    finally:
        camera.close()
    missing = FileCamera("rear", tmp_path / "nothing.avi", frame_rate_hz=100.0)
    try:
        assert _run(_fault(missing)) == f"camera rear: {tmp_path / 'nothing.avi'}: no such file or folder"
    finally:
        missing.close()


def test_cameras_are_built_by_registered_driver_with_the_rig_size(tmp_path: Path) -> None:
    video = _video(tmp_path / "v.avi", 2)
    off = CameraDeviceConfig(driver="none")
    config = CamerasConfig(front=CameraDeviceConfig(driver="file", device=str(video)), rear=off, left=off, right=off)
    cameras = build_cameras(config)
    try:
        assert list(cameras) == ["front"] and isinstance(cameras["front"], FileCamera)
        # The r2g rig's eyes are 1280x720: the 64x24 video is refused.
        assert "expected 2560x720" in _run(_fault(cameras["front"]))
    finally:
        for camera in cameras.values():
            camera.close()
    rig = write_rig(Rig("mini", (load_rig("r2g").pair("front"),)), tmp_path / "rig")
    with pytest.raises(ConfigError, match=r"cameras.rear: rig 'mini' has no pair 'rear'"):
        build_cameras(CamerasConfig(rig=str(rig), rear=CameraDeviceConfig(driver="file", device=str(video))))
    assert os.path.exists(video)


class _Scripted(ThreadedCamera):
    """A backend whose frames carry scripted capture times; a RuntimeError after them."""

    def __init__(self, gaps: list[int]) -> None:
        super().__init__("front", device="scripted", frame_rate_hz=100.0, reconnect_s=30.0)
        self.t0_s = time.monotonic() - 0.5
        self.slots = iter(np.cumsum(gaps))

    def _open(self) -> None:
        pass

    def _grab(self) -> tuple[npt.NDArray[np.uint8], float]:
        slot = next(self.slots, None)
        if slot is None:
            raise RuntimeError("the backend broke")
        time.sleep(0.002)
        return _frame(int(slot)), self.t0_s + 0.01 * float(slot)

    def _close_device(self) -> None:
        pass


def test_counters_count_missed_and_dropped_frames_and_any_backend_error_is_a_fault_line() -> None:
    camera = _Scripted([0, 1, 1, 3, 1])  # slots 0, 1, 2, 5, 6: two frames missed
    try:
        fault = _run(_fault(camera))
        stats = camera.stats()
    finally:
        camera.close()
    assert fault == "camera front: scripted: RuntimeError: the backend broke"
    assert (stats.captured, stats.missed, stats.reconnects) == (5, 2, 1)
    assert stats.delivered + stats.dropped == stats.captured  # every frame read or replaced
