"""The simulator's stereo cameras as devices of the sim platform: frames on their topics, in the run log."""

from __future__ import annotations

import asyncio
from pathlib import Path

import cv2
import numpy as np
import pytest

from avapp.config import SimTimingConfig
from avapp.runlog import read_messages, topic_counts
from tests.sim.conftest import sim_app

CAMERAS = ("front", "rear", "left", "right")
ON = ("sim.cameras.enabled=true", "sim.cameras.render_width_px=320", "sim.cameras.render_height_px=180")


def _run(out: Path, overrides: tuple[str, ...]) -> None:
    app = sim_app(out, duration_s=0.5, overrides=(*overrides, "drivers.camera_rate_hz=10"))
    assert asyncio.run(app.run()) == 0


def test_every_camera_publishes_jpeg_frames_at_its_rate(tmp_path: Path) -> None:
    _run(tmp_path, ON)
    counts = topic_counts(tmp_path / "log.mcap")
    assert all(counts[f"camera_{name}"] == 6 for name in CAMERAS)  # 10 Hz over 0.5 s, both ends
    frames = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["camera_front"])]
    # Read every 0.1 s; each frame was exposed the camera's latency before it was read.
    latency_s = SimTimingConfig().camera_latency_s
    assert [f.stamp_s for f in frames] == pytest.approx([max(k * 0.1 - latency_s, 0.0) for k in range(6)])
    assert [f.sequence for f in frames] == list(range(6))
    image = cv2.imdecode(np.frombuffer(frames[-1].data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    assert image.shape == (180, 640, 3)  # both eyes side by side
    assert frames[-1].frame_id == "camera_front" and frames[-1].format == "jpeg"
    # Cones are in view ahead: orange pixels in the front camera's image.
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    orange = (hsv[..., 0] >= 5) & (hsv[..., 0] <= 20) & (hsv[..., 1] > 150) & (hsv[..., 2] > 120)
    assert orange.sum() > 50


def test_cameras_only_observe_and_render_the_same_for_a_seed(tmp_path: Path) -> None:
    _run(tmp_path / "a", ON)
    _run(tmp_path / "b", ON)
    _run(tmp_path / "off", ())
    frames = [
        [m.message.data for m in read_messages(tmp_path / run / "log.mcap", topics=["camera_left"])] for run in "ab"
    ]
    assert frames[0] == frames[1]
    trajectory = [(tmp_path / run / "trajectory.csv").read_bytes() for run in ("a", "off")]
    assert trajectory[0] == trajectory[1]
