"""A car camera driver inside the app: its frames and its capture counters in the run log."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from avapp.drivers import camera_counters
from avapp.drivers.base import CameraFrame
from avapp.drivers.camera_counters import CameraCounters
from avapp.drivers.filecam import FileCamera
from avapp.drivers.nodes import CameraNode
from avapp.runlog import read_messages
from avapp.topics import EVENTS
from tests.sim.conftest import sim_app


def test_a_file_camera_in_the_app_logs_its_frames_and_counters(tmp_path: Path) -> None:
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(3):
        cv2.imwrite(str(frames / f"{k}.png"), np.full((24, 64, 3), 40 * k, np.uint8))
    app = sim_app(tmp_path / "run", duration_s=1.5)
    camera = app.devices.cameras["front"] = FileCamera("front", frames, frame_rate_hz=50.0, size=(64, 24))
    node = CameraNode(camera, rate_hz=10.0, timeout_s=2.0, jpeg_quality=90)
    app.add_node(node, topics=(node.topic,))
    assert camera_counters.attach(app) is not None
    assert asyncio.run(app.run()) == 0
    log = tmp_path / "run" / "log.mcap"
    images = [m.message for m in read_messages(log, topics=["camera_front"])]
    counters = [m.message for m in read_messages(log, topics=["camera_counters"], types=[CameraCounters])]
    assert len(images) == 16  # 10 Hz over 1.5 s, both ends
    assert [c.stamp_s for c in counters] == [0.0, 1.0]
    (last,) = counters[-1].cameras
    assert last.camera == "front" and last.fault == "" and last.reconnects == 0
    assert last.captured >= last.delivered >= 11 and last.latency_max_s >= last.latency_mean_s >= 0.0


class _SlowStart(FileCamera):
    """A file camera whose reads take ``delays_s`` in turn (a USB camera starting to stream, then a hang)."""

    def __init__(self, frames: Path, delays_s: list[float]) -> None:
        super().__init__("front", frames, frame_rate_hz=50.0, size=(64, 24))
        self.delays_s = delays_s

    async def read(self) -> CameraFrame:
        if self.delays_s:
            await asyncio.sleep(self.delays_s.pop(0))
        return await super().read()


def test_a_camera_gets_its_start_up_for_the_first_frame_and_the_timeout_after(tmp_path: Path) -> None:
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0.png"), np.full((24, 64, 3), 80, np.uint8))
    camera = _SlowStart(frames, [0.3, 0.0, 0.3])
    node = CameraNode(camera, rate_hz=10.0, timeout_s=0.1, jpeg_quality=90, start_timeout_s=1.0)

    async def steps() -> list[Any]:
        return [await node.step(None, t) for t in (0.0, 0.1, 0.2)]  # type: ignore[arg-type]

    first, second, third = asyncio.run(steps())
    assert node.topic in first and node.topic in second  # 0.3 s for the first frame: within its start-up
    assert node.topic not in third and "no answer within 100 ms" in third[EVENTS].detail  # later: a fault
    camera.close()
