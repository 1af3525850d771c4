"""The cameras' capture counters on a topic, and so in the run log (``camera_counters``, 1 Hz).

Each threaded camera (V4L2, CSI, file replay: ``avapp.drivers.capture``)
counts the frames it captured, delivered, dropped (replaced before being
read: a reader slower than the camera drops the rest by design) and missed
(never sent by the device at its nominal rate), its reconnects and the
capture-to-read latency. This node publishes them all in one message per
second. The app adds it with ``attach(app)``; a camera without counters
(the simulator's renderer) is left out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from avapp.drivers.base import Camera
from avapp.drivers.capture import ThreadedCamera
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import TopicSpec

if TYPE_CHECKING:
    from avapp.app import App


@dataclass(frozen=True, slots=True)
class CameraCount:
    """One camera's counters since it was opened (see ``avapp.drivers.capture.CaptureStats``)."""

    camera: str
    captured: int
    delivered: int
    dropped: int
    missed: int
    reconnects: int
    latency_mean_s: float
    latency_max_s: float
    fault: str


@dataclass(frozen=True, slots=True)
class CameraCounters:
    stamp_s: float
    cameras: tuple[CameraCount, ...]
    frame_id: str = ""


CAMERA_COUNTERS = TopicSpec(
    "camera_counters",
    CameraCounters,
    1.0,
    "camera_counters",
    "each camera's captured, delivered, dropped and missed frames, reconnects and latency",
)


class CameraCountersNode(Node):
    name = "camera_counters"
    outputs = (CAMERA_COUNTERS,)
    trigger = Rate(CAMERA_COUNTERS.rate_hz or 1.0)

    def __init__(self, cameras: Mapping[str, Camera]) -> None:
        self.cameras = {name: c for name, c in cameras.items() if isinstance(c, ThreadedCamera)}

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        del inputs
        counts = []
        for name, camera in self.cameras.items():
            s = camera.stats()
            mean_s = s.latency_mean_s if math.isfinite(s.latency_mean_s) else 0.0
            counts.append(
                CameraCount(
                    name,
                    s.captured,
                    s.delivered,
                    s.dropped,
                    s.missed,
                    s.reconnects,
                    mean_s,
                    s.latency_max_s,
                    s.fault or "",
                )
            )
        return {CAMERA_COUNTERS: CameraCounters(now_s, tuple(counts))}


def attach(app: App) -> CameraCountersNode | None:
    """Add the counters node to ``app`` when it has threaded cameras; else nothing."""
    node = CameraCountersNode(app.devices.cameras)
    if not node.cameras:
        return None
    app.add_node(node, topics=(CAMERA_COUNTERS,))
    return node
