"""The top view and the live view as nodes of a run (``[view]``; joined through ``avapp.addons``).

``TopViewNode`` composes the top view from the cameras' latest frames and
hands the JPEG to the live view's stream; ``LiveViewNode`` starts the server
and feeds it the status and the camera frames. Neither publishes a topic the
car reads, and neither waits on its work: the top view is decoded, warped,
drawn and encoded in the view's own executor thread, at most one frame in
flight (a frame that is not done by the next tick makes the tick skip), and
only while someone looks at it (a stream open, or a still asked for), so
the control loop never waits for the view and a lock-step run stays as it
would be without it. Both read their topics as feedback (last published).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.camera import Rig, load_rig
from avapp.messages import AppEvent, CompressedImage
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import (
    ACTUATOR_COMMAND,
    COLLISION_VERDICT,
    CONES,
    EVENTS,
    MOTOR_TELEMETRY,
    TopicSpec,
)
from avapp.vehicle import VehicleParams
from avapp.view.config import ViewConfig
from avapp.view.live import LiveViewServer, status_json
from avapp.view.topview import Overlays, TopView, TopViewFrame, draw_overlays

if TYPE_CHECKING:
    from avapp.drivers.nodes import Devices
    from avapp.pipeline.nodes import BuildContext

logger = logging.getLogger(__name__)

Image = npt.NDArray[np.uint8]
# Eyes wider than this are decoded at half size (JPEG's own DCT scaling): the top view at 1 cm per
# pixel needs no more, and decoding is most of its cost.
_FULL_DECODE_MAX_WIDTH_PX = 640
MAX_FRAME_AGE_S = 1.0
# Nice value of the view's thread: on a busy car computer the control loop's thread goes first.
VIEW_NICE = 10


def decode_left_eye(image: CompressedImage) -> Image:
    """The left eye of a side-by-side JPEG frame, decoded."""
    data = np.frombuffer(image.data, dtype=np.uint8)
    frame = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if frame is None:
        raise ValueError(f"frame {image.sequence} of {image.frame_id} does not decode")
    return np.ascontiguousarray(frame[:, : frame.shape[1] // 2])


def decode_for_top_view(image: CompressedImage, *, reduced: bool) -> Image:
    """The left eye for the top view; ``reduced``: at half size (JPEG's DCT scaling, ``IMREAD_REDUCED_COLOR_2``)."""
    if not reduced:
        return decode_left_eye(image)
    frame = cv2.imdecode(np.frombuffer(image.data, dtype=np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
    if frame is None:
        raise ValueError(f"frame {image.sequence} of {image.frame_id} does not decode")
    return np.ascontiguousarray(frame[:, : frame.shape[1] // 2])


class TopViewRenderer:
    """Decode, compose, draw, encode: the executor's side of the top view (one thread at a time)."""

    def __init__(
        self,
        rig: Rig,
        frame: TopViewFrame,
        vehicle: VehicleParams,
        *,
        path_length_m: float,
        jpeg_quality: int,
        homographies: dict[str, npt.NDArray[np.float64]] | None = None,
    ) -> None:
        self.rig = rig
        self.frame = frame
        self.vehicle = vehicle
        self.path_length_m = path_length_m
        self.jpeg_quality = jpeg_quality
        self.homographies = homographies
        self._views: dict[tuple[int, int], TopView] = {}
        # Per camera: decode at half size (learnt from its first frame's width).
        self._reduced: dict[str, bool] = {}

    def view(self, width_px: int, height_px: int) -> TopView:
        """The top view's tables for eyes of this size, made on first use."""
        key = (width_px, height_px)
        if key not in self._views:
            self._views[key] = TopView(self.rig, self.frame, image_size_px=key, homographies=self.homographies)
        return self._views[key]

    def render(self, frames: dict[str, CompressedImage | None], overlays: Overlays) -> bytes:
        eyes: dict[str, Image | None] = {}
        for name, message in frames.items():
            if message is None:
                eyes[name] = None
                continue
            try:
                eye = decode_for_top_view(message, reduced=self._reduced.get(name, False))
                if name not in self._reduced and eye.shape[1] > _FULL_DECODE_MAX_WIDTH_PX:
                    self._reduced[name] = True
                    half = (eye.shape[1] // 2, eye.shape[0] // 2)
                    eye = np.asarray(cv2.resize(eye, half, interpolation=cv2.INTER_AREA), dtype=np.uint8)
                self._reduced.setdefault(name, False)
                eyes[name] = eye
            except ValueError:
                eyes[name] = None  # a corrupt frame: its part of the floor stays dark this once
        sizes = {(e.shape[1], e.shape[0]) for e in eyes.values() if e is not None}
        if len(sizes) == 1:
            view = self.view(*sizes.pop())
            image = view.compose(eyes)
        else:  # no camera yet (or eyes of different sizes): the overlays on a dark floor
            image = np.full((self.frame.size_px, self.frame.size_px, 3), 40, np.uint8)
        draw_overlays(image, self.frame, self.vehicle, overlays, path_length_m=self.path_length_m)
        ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError("the top view did not encode")
        return bytes(encoded)


class TopViewNode(Node):
    """Composes the top view at ``[view] topview_rate_hz`` off the loop; the JPEG goes to ``server``."""

    name = "top_view"
    outputs = (EVENTS,)

    def __init__(
        self,
        renderer: TopViewRenderer,
        camera_topics: Sequence[TopicSpec[CompressedImage]],
        sink: Any,
        executor: ThreadPoolExecutor,
        *,
        rate_hz: float,
        wanted: Callable[[], bool] = lambda: True,
    ) -> None:
        self.renderer = renderer
        self.camera_topics = tuple(camera_topics)
        self.feedback = (*self.camera_topics, CONES, ACTUATOR_COMMAND, COLLISION_VERDICT)
        # The watchdog's verdict may not be in this run: declared so that it is on the bus (empty).
        self.declares = (COLLISION_VERDICT,)
        self.trigger = Rate(rate_hz)
        self.sink = sink
        self.wanted = wanted
        self.executor = executor
        self._in_flight: Future[bytes] | None = None
        self._direction = 1
        self.frames = 0
        self.skipped = 0
        self.unwatched = 0  # ticks with no one looking: nothing composed
        self.failed = 0
        self.render_s: list[float] = []
        self._failure_told = False
        self._pending_event: AppEvent | None = None

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        out: dict[TopicSpec[Any], Any] = {}
        if self._pending_event is not None:
            out[EVENTS] = self._pending_event
            self._pending_event = None
        if not self.wanted():
            self.unwatched += 1
            return out
        if self._in_flight is not None and not self._in_flight.done():
            self.skipped += 1
            return out
        # A frame up to MAX_FRAME_AGE_S old still shows (a camera that misses a read or two does not
        # blink); an older one is a camera gone: its part of the floor goes dark.
        frames: dict[str, CompressedImage | None] = {}
        for spec in self.camera_topics:
            frame = inputs.latest(spec)
            fresh = frame is not None and now_s - frame.stamp_s <= MAX_FRAME_AGE_S
            frames[spec.name.removeprefix("camera_")] = frame if fresh else None
        command = inputs.latest(ACTUATOR_COMMAND)
        if command is not None and command.duty != 0.0:
            self._direction = -1 if command.duty < 0.0 else 1
        overlays = Overlays(
            cones=inputs.fresh(CONES),
            steer_angle_rad=command.steer_angle_rad if command is not None else None,
            direction=self._direction,
            verdict=inputs.fresh(COLLISION_VERDICT),
        )
        started_s = time.perf_counter()
        future = self.executor.submit(self.renderer.render, frames, overlays)
        self._in_flight = future
        loop = asyncio.get_running_loop()

        def hand_back(done: Future[bytes]) -> None:
            # From the view's thread to the loop's; a frame that ends after the run has nowhere to go.
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._done, done, started_s, now_s)

        future.add_done_callback(hand_back)
        return out

    def _done(self, future: Future[bytes], started_s: float, now_s: float) -> None:
        if future.cancelled():
            return
        error = future.exception()
        if error is not None:
            self.failed += 1
            if not self._failure_told:
                self._failure_told = True
                logger.warning("top view failed: %s", error)
                self._pending_event = AppEvent(now_s, "warning", self.name, f"top view failed: {error}")
            return
        self.frames += 1
        self.render_s.append(time.perf_counter() - started_s)
        del self.render_s[:-200]
        self.sink(future.result())

    def close(self) -> None:
        if self._in_flight is not None:
            self._in_flight.cancel()


class LiveViewNode(Node):
    """Starts the live view's server and feeds it the status and the camera frames."""

    name = "live_view"
    outputs = (EVENTS,)

    def __init__(
        self,
        server: LiveViewServer,
        camera_topics: Sequence[TopicSpec[CompressedImage]],
        *,
        rate_hz: float,
        erpm_per_mps: float,
        drive_mode: TopicSpec[Any] | None,
        cone_boxes: TopicSpec[Any] | None,
        executor: ThreadPoolExecutor,
        top_view: TopViewNode | None = None,
    ) -> None:
        self.server = server
        self.camera_topics = tuple(camera_topics)
        optional = tuple(t for t in (drive_mode, cone_boxes) if t is not None)
        self.feedback = (*self.camera_topics, MOTOR_TELEMETRY, ACTUATOR_COMMAND, CONES, COLLISION_VERDICT, *optional)
        self.declares = (COLLISION_VERDICT, *optional)
        self.drive_mode = drive_mode
        self.cone_boxes = cone_boxes
        self.trigger = Rate(rate_hz)
        self.erpm_per_mps = erpm_per_mps
        self.executor = executor
        self.top_view = top_view
        self._started = False
        self._sent: dict[str, int] = {}
        self._boxes: dict[str, Any] = {}

    async def step(self, inputs: Inputs, now_s: float) -> Outputs:
        out: dict[TopicSpec[Any], Any] = {}
        if not self._started:
            self._started = True
            try:
                await self.server.start()
            except OSError as error:
                # The car drives on without a view: a viewer must never stop it.
                detail = f"live view not started on {self.server.bind}:{self.server.port}: {error.strerror or error}"
                logger.warning(detail)
                return {EVENTS: AppEvent(now_s, "warning", self.name, detail)}
            detail = f"live view on http://{self.server.bind}:{self.server.port}/"
            out[EVENTS] = AppEvent(now_s, "start", self.name, detail)
        for spec in self.camera_topics:
            frame = inputs.latest(spec)
            name = spec.name.removeprefix("camera_")
            if frame is not None and self._sent.get(name) != frame.sequence:
                self._sent[name] = frame.sequence
                self.server.cameras[name].put(frame.data)
        self.server.status.put(status_json(self.status(inputs, now_s)))
        return out

    def status(self, inputs: Inputs, now_s: float) -> dict[str, Any]:
        """What the page shows, from the latest of each topic."""
        telemetry = inputs.latest(MOTOR_TELEMETRY)
        command = inputs.latest(ACTUATOR_COMMAND)
        mode = inputs.latest(self.drive_mode) if self.drive_mode is not None else None
        verdict = inputs.latest(COLLISION_VERDICT)
        cones = inputs.latest(CONES)
        boxes = inputs.latest(self.cone_boxes) if self.cone_boxes is not None else None
        cameras: dict[str, Any] = {}
        # A detection cycle carries the cameras whose frames were new: keep each camera's latest boxes.
        if boxes is not None:
            for image in boxes.images:
                self._boxes[image.frame_id] = image
        by_frame = self._boxes
        for spec in self.camera_topics:
            name = spec.name.removeprefix("camera_")
            frame = inputs.latest(spec)
            image = by_frame.get(f"camera_{name}")
            cameras[name] = {
                "sequence": frame.sequence if frame is not None else None,
                "age_s": now_s - frame.stamp_s if frame is not None else None,
                "width": image.width_px if image is not None else 0,
                "height": image.height_px if image is not None else 0,
                "boxes": [[b.x0_px, b.y0_px, b.x1_px, b.y1_px, b.score] for b in image.boxes] if image else [],
            }
        top = self.top_view
        render_ms = 1000.0 * float(np.median(top.render_s)) if top is not None and top.render_s else None
        return {
            "t_s": now_s,
            "mode": mode.mode.value if mode is not None else None,
            "armed": bool(mode.armed) if mode is not None else None,
            "speed_mps": telemetry.erpm / self.erpm_per_mps if telemetry is not None else None,
            "gate": command.gate_state.value if command is not None else None,
            "vetoes": list(command.reasons) if command is not None else [],
            "steer_deg": math.degrees(command.steer_angle_rad) if command is not None else None,
            "duty": command.duty if command is not None else None,
            "watchdog": None
            if verdict is None
            else {
                "brake": verdict.brake,
                "warn": verdict.warn,
                "stopping_m": verdict.stopping_distance_m,
                "contact_m": verdict.contact_distance_m,
                "allowed_mps": verdict.allowed_speed_mps,
                "reasons": list(verdict.reasons),
            },
            "cones": len(cones.cones) if cones is not None else 0,
            "cameras": cameras,
            "top_view": None
            if top is None
            else {"frames": top.frames, "skipped": top.skipped, "failed": top.failed, "render_ms": render_ms},
        }

    def close(self) -> None:
        self.server.close()
        self.executor.shutdown(wait=False, cancel_futures=True)


def lower_priority() -> None:
    """Make the calling thread yield the CPU to the control loop (Linux: a thread has its own nice value)."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), VIEW_NICE)


def _homographies(config: ViewConfig, rig: Rig) -> dict[str, npt.NDArray[np.float64]]:
    """The ground homographies of ``[view] homography_dir`` (``<pair>.yaml`` from topview-calibrate)."""
    from avapp.view.calibrate import read_homography

    if config.homography_dir == "none":
        return {}
    folder = Path(config.homography_dir)
    found: dict[str, npt.NDArray[np.float64]] = {}
    for pair in rig.pairs:
        path = folder / f"{pair.name}.yaml"
        if path.is_file():
            found[pair.name] = read_homography(path, pair.left)
    return found


def view_nodes(ctx: BuildContext, devices: Devices) -> list[Node]:
    """The add-on's factory: [top_view, live_view] when ``[view] enabled``, else nothing."""
    config: ViewConfig = ctx.config.view
    if not config.enabled:
        return []
    from avapp.drivers.nodes import camera_topic
    from avapp.pipeline.detector import cone_boxes_topic
    from avapp.safety.modes_node import DRIVE_MODE

    rate = ctx.config.drivers.camera_rate_hz
    topics = [camera_topic(name, rate) for name in devices.cameras]
    rig = load_rig(ctx.vehicle.name if config.rig == "vehicle" else config.rig)
    executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="view", initializer=lower_priority)
    server = LiveViewServer(
        bind=config.bind,
        port=config.port,
        token=config.resolved_token(),
        cameras=tuple(devices.cameras),
        max_clients=config.max_clients,
    )
    renderer = TopViewRenderer(
        rig,
        TopViewFrame.covering(config.topview_range_m, config.topview_size_px),
        ctx.vehicle,
        path_length_m=config.path_length_m,
        jpeg_quality=config.jpeg_quality,
        homographies=_homographies(config, rig),
    )
    top = TopViewNode(
        renderer, topics, server.topview.put, executor, rate_hz=config.topview_rate_hz, wanted=server.topview.wanted
    )
    live = LiveViewNode(
        server,
        topics,
        rate_hz=config.status_rate_hz,
        erpm_per_mps=ctx.vehicle.erpm_per_mps,
        drive_mode=DRIVE_MODE if ctx.config.safety.require_arming else None,
        cone_boxes=cone_boxes_topic(ctx.config.detector.rate_hz),
        executor=executor,
        top_view=top,
    )
    return [top, live]
