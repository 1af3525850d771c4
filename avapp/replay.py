"""``avapp replay RUN``: a recorded run log through the pipeline again, without hardware.

The ``replay`` platform builds the same app as the recorded run, on the
recorded effective configuration (``run_info.config_json``, with any
``--set`` on top), in lock-step time. Every node of that app is wrapped
(``ReplayNode``): with the same name, trigger and topics as the original, so
the tick order is the original's, it either *recomputes* (the original's
step) or *replays* (publishes the recorded messages of its topics at their
recorded log times). The nodes from ``--from NODE`` downstream (by their
inputs) recompute; every other node replays, and so do the device edges
(motor telemetry, gamepad, cameras, actuation: the hardware's part of a run)
and the simulator's own nodes (the plant's truth, truth perception).

A run recorded in lock-step time is reproduced exactly: each recorded
message is published at the same clock instant and in the same order within
it as in the run, so the recomputed nodes see what the originals saw and,
on the same configuration, publish the same commands, bit for bit
(``tests/sim/test_replay.py``). A run recorded in real time (the car,
``--sim`` without ``--fast``) is replayed on the lock-step grid of each
node's rate, every message at the nearest tick of its producer.

``compare_logs`` (``--compare``) pairs the messages of each topic of two
logs in order and tells, per topic, the first log time at which they
differ and the largest absolute difference of each numeric field.
"""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import enum
import inspect
import json
import math
import sys
import time
from collections.abc import Awaitable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any, NoReturn

import numpy as np

from avapp.config import Config
from avapp.configload import apply_overrides, build
from avapp.drivers.base import Camera, CameraFrame, Gamepad, GamepadState, MotorController, SteeringServo
from avapp.drivers.nodes import Devices
from avapp.errors import AvappError, ConfigError, DriverOperationError
from avapp.messages import AppEvent, MotorTelemetry, Route, RunInfo
from avapp.pipeline.nodes import BuildContext, Mission
from avapp.pipeline.odometry import Pose2D
from avapp.platform import Parts, Platform, RunOptions
from avapp.report import LOG_NAME
from avapp.runlog import LoggedMessage, read_run_messages, topic_counts
from avapp.runtime import Inputs, Node, OnMessage, Outputs, Rate, StopRun, Trigger
from avapp.topics import EVENTS, TopicSpec

# Nodes that stand for hardware (or the simulated world): they always replay.
DEVICE_EDGES = frozenset({"motor_telemetry", "gamepad", "actuation"})
WORLD_NODES = frozenset({"plant", "truth_perception", "fault_events", "status_line"})
# Topics the app publishes itself, never a node's.
_APP_TOPICS = frozenset({"run_info", "route", "sim_scene"})


class ReplayError(AvappError):
    """A run that cannot be replayed (no log, no run_info, an unknown --from): one line."""


@dataclass
class RecordedRun:
    """A run log in memory: the run's info, config, route, and every message by topic."""

    path: FsPath
    info: RunInfo
    config: Config
    route: Route
    by_topic: dict[str, list[LoggedMessage]]
    end_s: float
    exit_reason: str

    @classmethod
    def load(cls, run: FsPath, overrides: Sequence[str] = ()) -> RecordedRun:
        path = run / LOG_NAME if run.is_dir() else run
        if not path.is_file():
            raise ReplayError(f"{run}: no {LOG_NAME} there")
        by_topic: dict[str, list[LoggedMessage]] = {}
        for item in read_run_messages(path):
            by_topic.setdefault(item.topic, []).append(item)
        infos = by_topic.get("run_info", [])
        routes = by_topic.get("route", [])
        if not infos or not routes:
            raise ReplayError(f"{path}: no run_info or route in the log: not a run of avapp")
        info: RunInfo = infos[0].message
        try:
            tree = json.loads(info.config_json)
            config: Config = build(Config, tree, None, key="", source=f"{path}: run_info.config_json")
        except (ValueError, TypeError) as error:
            raise ReplayError(f"{path}: the recorded config does not load: {error}") from error
        config = apply_overrides(config, list(overrides))
        stops = [
            m
            for m in by_topic.get("events", [])
            if isinstance(m.message, AppEvent) and m.message.kind == "stop" and m.message.source == "app"
        ]
        if stops:
            end_s, reason = stops[-1].log_time_s, stops[-1].message.detail
        else:  # killed: up to the last message that reached the file
            end_s = max(items[-1].log_time_s for items in by_topic.values())
            reason = "duration"
        if reason not in ("route_completed", "duration"):
            reason = "duration"  # a signal or crash ended the run: the replay ends there, by its duration
        return cls(path, info, config, routes[0].message, by_topic, end_s, reason)

    def messages(self, topic: str) -> list[LoggedMessage]:
        return self.by_topic.get(topic, [])

    @property
    def camera_names(self) -> list[str]:
        """The cameras in the run's order (its log's channels: the order the app declared them)."""
        order = [name for name in topic_counts(self.path) if name.startswith("camera_") and name in self.by_topic]
        order += [name for name in self.by_topic if name.startswith("camera_") and name not in order]
        return [name.removeprefix("camera_") for name in order]


class _Feed:
    """The recorded messages of one topic, handed out in order as the clock reaches their log times."""

    def __init__(self, items: list[LoggedMessage], tolerance_s: float) -> None:
        self.items = items
        self.tolerance_s = tolerance_s
        self.next = 0
        self.skipped = 0

    def due(self, now_s: float) -> Any | None:
        """The latest message due by ``now_s`` (older ones due at the same tick are skipped)."""
        found = None
        while self.next < len(self.items) and self.items[self.next].log_time_s <= now_s + self.tolerance_s:
            if found is not None:
                self.skipped += 1
            found = self.items[self.next].message
            self.next += 1
        return found


class ReplayNode(Node):
    """One node of the recorded run: recomputes (its original's step) or replays its recorded outputs.

    It carries the original's name, trigger and topics, so the run's tick
    order is the recorded one whichever it does. ``recompute`` is decided once
    the whole graph is known (``ReplayPlatform.resolve``).
    """

    def __init__(
        self,
        name: str,
        *,
        original: Node | None,
        trigger: Trigger,
        inputs: tuple[TopicSpec[Any], ...],
        feedback: tuple[TopicSpec[Any], ...],
        outputs: tuple[TopicSpec[Any], ...],
        declares: tuple[TopicSpec[Any], ...] = (),
        timed: bool = False,
    ) -> None:
        self.name = name
        self.original = original
        self.trigger = trigger
        self.inputs = inputs
        self.feedback = feedback
        self.outputs = outputs
        self.declares = declares
        self.timed = timed
        self.recompute = False
        self._feeds: dict[TopicSpec[Any], _Feed] = {}
        self._events: list[AppEvent] = []
        self._pending_events: list[AppEvent] = []
        self._event_feed: _Feed | None = None

    @classmethod
    def of(cls, original: Node) -> ReplayNode:
        return cls(
            original.name,
            original=original,
            trigger=original.trigger,
            inputs=original.inputs,
            feedback=original.feedback,
            outputs=original.outputs,
            declares=original.declares,
            timed=original.timed,
        )

    @property
    def can_recompute(self) -> bool:
        return self.original is not None and self.name not in DEVICE_EDGES and not self.name.startswith("camera_")

    def attach(self, run: RecordedRun, tolerance_s: float) -> None:
        """Load the recorded messages of this node's topics (its events: those it is the source of)."""
        for spec in self.outputs:
            if spec.name == EVENTS.name:
                mine = [m for m in run.messages(EVENTS.name) if m.message.source == self.name]
                self._event_feed = _Feed(mine, tolerance_s)
            else:
                self._feeds[spec] = _Feed(run.messages(spec.name), tolerance_s)

    @property
    def skipped(self) -> int:
        """Recorded messages not replayed because two fell on one tick (real-time logs only)."""
        return sum(feed.skipped for feed in self._feeds.values())

    def _replay(self, now_s: float) -> Outputs:
        out: dict[TopicSpec[Any], Any] = {}
        for spec, feed in self._feeds.items():
            message = feed.due(now_s)
            if message is not None:
                out[spec] = message
        if self._event_feed is not None:
            feed = self._event_feed
            while feed.next < len(feed.items) and feed.items[feed.next].log_time_s <= now_s + feed.tolerance_s:
                self._pending_events.append(feed.items[feed.next].message)
                feed.next += 1
            if self._pending_events:  # one event a step: a second one goes out at the next tick
                out[EVENTS] = self._pending_events.pop(0)
        return out

    def step(self, inputs: Inputs, now_s: float) -> Outputs | Awaitable[Outputs | None] | None:
        if self.recompute:
            assert self.original is not None
            return self.original.step(inputs, now_s)
        return self._replay(now_s)

    def close(self) -> None:
        if self.original is not None:
            self.original.close()


class _AsyncReplayNode(ReplayNode):
    """A ``ReplayNode`` whose original's step is a coroutine (awaited the same way)."""

    async def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        if self.recompute:
            assert self.original is not None
            result: Outputs | None = await self.original.step(inputs, now_s)  # type: ignore[misc]
            return result
        return self._replay(now_s)


def wrap(original: Node) -> ReplayNode:
    if inspect.iscoroutinefunction(original.step):
        return _AsyncReplayNode.of(original)
    return ReplayNode.of(original)


class ReplayEnd(Node):
    """Ends the replay after the instant at which the recorded run ended, for the same reason."""

    name = "referee"

    def __init__(self, end_s: float, reason: str, inputs: tuple[TopicSpec[Any], ...]) -> None:
        self.end_s = end_s
        self.reason = reason
        self.inputs = inputs
        self.trigger = Rate(100.0)

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        if now_s >= self.end_s:
            raise StopRun(self.reason)
        return {}


# --- devices backed by the log ------------------------------------------------------------------


class _Timeline:
    def __init__(self, items: list[LoggedMessage], now: Any) -> None:
        self.items = items
        self.times = [m.log_time_s for m in items]
        self.now = now

    def at(self, what: str) -> Any:
        index = bisect.bisect_right(self.times, self.now()) - 1
        if index < 0:
            raise DriverOperationError(f"replay: no {what} recorded by {self.now():.3f} s")
        return self.items[index].message


class LogMotor(MotorController):
    """The motor as the log saw it: telemetry is the recorded one at the clock's time; commands are kept."""

    def __init__(self, items: list[LoggedMessage], now: Any) -> None:
        super().__init__()
        self._timeline = _Timeline(items, now)
        self.commands: list[tuple[str, float]] = []

    async def read_telemetry(self) -> MotorTelemetry:
        message: MotorTelemetry = self._timeline.at("motor telemetry")
        return message

    def _send_duty(self, duty: float) -> None:
        self.commands.append(("duty", duty))

    def _send_current(self, current_a: float) -> None:
        self.commands.append(("current", current_a))

    def _send_current_brake(self, current_a: float) -> None:
        self.commands.append(("brake", current_a))

    def _send_rpm(self, erpm: float) -> None:
        self.commands.append(("rpm", erpm))


class LogServo(SteeringServo):
    """A servo that keeps the positions it is sent (replay drives no hardware)."""

    def __init__(self) -> None:
        super().__init__()
        self.positions: list[float] = []

    def _send_position(self, position: float) -> None:
        self.positions.append(position)


class LogCamera(Camera):
    """A camera whose frames are the recorded JPEGs, decoded, as of the clock's time."""

    def __init__(self, name: str, items: list[LoggedMessage], now: Any) -> None:
        super().__init__(name)
        self._timeline = _Timeline(items, now)

    async def read(self) -> CameraFrame:
        import cv2

        image = self._timeline.at(f"camera {self.name} frame")
        pixels = cv2.imdecode(np.frombuffer(image.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if pixels is None:
            raise DriverOperationError(f"replay: camera {self.name}: frame {image.sequence} does not decode")
        return CameraFrame(image.stamp_s, self.name, pixels, image.sequence)


class LogGamepad(Gamepad):
    """The driver's pad as recorded."""

    def __init__(self, items: list[LoggedMessage], now: Any) -> None:
        self._timeline = _Timeline(items, now)

    def snapshot(self, now_s: float) -> GamepadState:
        del now_s
        m = self._timeline.at("gamepad reading")
        return GamepadState(m.stamp_s, m.steer, m.throttle, frozenset(m.buttons), m.connected)

    async def read(self) -> GamepadState:
        return self.snapshot(0.0)


# --- the platform --------------------------------------------------------------------------------


class ReplayPlatform(Platform):
    """A recorded run as the platform: its devices are the log, its nodes the recorded ones.

    ``options.scenario`` names the run directory (or its log.mcap);
    ``from_node`` the first node that recomputes (default: the first
    perception or estimation node the run has).
    """

    name = "replay"

    def __init__(
        self,
        config: Config,
        options: RunOptions,
        *,
        run: RecordedRun | None = None,
        from_node: str | None = None,
    ) -> None:
        super().__init__(config, options)
        if run is None:
            if options.scenario is None:
                raise ConfigError("replay: name the recorded run (its directory)")
            run = RecordedRun.load(FsPath(options.scenario))
        self.run = run
        self.from_node = from_node
        self.tolerance_s = 0.0 if run.info.lockstep else 0.5e-3
        self.wrapped: list[ReplayNode] = []

    @property
    def vehicle_name(self) -> str:
        return self.run.info.vehicle

    def mission(self) -> Mission:
        run = self.run
        route = run.route
        truth = run.messages("sim_truth")
        start = Pose2D(0.0, 0.0, 0.0)
        if truth:  # the car where the recorded run started it
            first = truth[0].message
            start = Pose2D(first.x_m, first.y_m, first.yaw_rad)
        scenes = run.messages("sim_scene")
        cone_map: Any = ()
        if scenes:
            scene = scenes[0].message
            cone_map = np.column_stack([np.asarray(scene.cones_x_m, float), np.asarray(scene.cones_y_m, float)])
        return Mission(
            name=run.info.scenario,
            route_xy=np.column_stack([np.asarray(route.x_m, float), np.asarray(route.y_m, float)]),
            start=start,
            top_speed_mps=route.top_speed_mps,
            goal_tolerance_m=route.goal_tolerance_m,
            duration_s=run.info.duration_limit_s,
            cone_map_xy=cone_map,
            laps=route.laps,
            lap_length_m=route.lap_length_m,
        )

    def build(self, ctx: BuildContext) -> Parts:
        run = self.run
        now = ctx.clock.now
        devices = Devices(motor=LogMotor(run.messages("motor_telemetry"), now), servo=LogServo())
        devices.cameras = {name: LogCamera(name, run.messages(f"camera_{name}"), now) for name in run.camera_names}
        if run.messages("gamepad"):
            devices.gamepad = LogGamepad(run.messages("gamepad"), now)
        topics: list[TopicSpec[Any]] = []
        nodes: list[Node] = []
        once: list[tuple[TopicSpec[Any], Any]] = []
        estimator: Node | None = None
        truth_inputs: tuple[TopicSpec[Any], ...] = ()
        if run.messages("sim_truth"):
            from avapp.sim.topics import SIM_SCENE, SIM_TRUTH

            topics += [SIM_TRUTH, SIM_SCENE]
            truth_inputs = (SIM_TRUTH,)
            nodes.append(_recorded("plant", Rate(100.0), (), (SIM_TRUTH,)))
            if run.messages("sim_scene"):
                once.append((SIM_SCENE, run.messages("sim_scene")[0].message))
        if run.messages("cone_boxes"):
            nodes += self._camera_perception(ctx, devices, topics)
        elif run.messages("cones"):
            from avapp.topics import CONES

            nodes.append(_recorded("truth_perception", Rate(100.0), truth_inputs, (CONES,)))
        if self.config.sim.state_source == "truth" and run.messages("sim_truth"):
            from avapp.sim.platform import TruthEstimatorNode
            from avapp.sim.truth import TruthStateEstimator

            # The simulator's truth estimator, seeded as in the run (the same noise).
            _, estimator_seed = np.random.SeedSequence(ctx.seed).spawn(2)
            estimator = TruthEstimatorNode(
                TruthStateEstimator(self.config.sim.truth_estimator, np.random.default_rng(estimator_seed)),
                latency_s=self.config.sim.timing.latency_s("state_latency_s"),
            )
        elif self.config.sim.state_source != "truth":
            from avapp.pipeline.nodes import ESTIMATORS

            estimator = ESTIMATORS[self.config.sim.state_source](ctx)
        nodes.append(ReplayEnd(run.end_s, run.exit_reason, truth_inputs))
        for node in nodes:
            if isinstance(node, ReplayNode):
                self._adopt(node)
        return Parts(
            devices=devices,
            nodes=nodes,
            topics=topics,
            once=once,
            estimator=estimator,
            course_margin_m=run.info.course_margin_m,
            wrap_node=self.wrap_node,
        )

    def _camera_perception(self, ctx: BuildContext, devices: Devices, topics: list[TopicSpec[Any]]) -> list[ReplayNode]:
        """The detector and the floor projection, as the simulator builds them, to recompute or replay."""
        from avapp.drivers.nodes import camera_topic
        from avapp.pipeline.detector import cone_boxes_topic
        from avapp.pipeline.nodes import camera_perception

        config = self.config
        boxes = cone_boxes_topic(config.detector.rate_hz)
        topics.append(boxes)
        try:
            from avapp.sim.render import style_for
            from avapp.sim.scenario import load_scenario

            height_m = style_for(load_scenario(self.run.info.scenario)).cone_height_m
            detector, floor = camera_perception(ctx, devices.cameras, cone_height_m=height_m)
            return [wrap(detector), wrap(floor)]
        except AvappError:
            from avapp.topics import CONES

            # No detector model or rig here: the recorded boxes and cones replay.
            camera_topics = [camera_topic(name, config.drivers.camera_rate_hz) for name in devices.cameras]
            return [
                _recorded(
                    "detector", Rate(config.detector.rate_hz), (), (boxes, EVENTS), feedback=tuple(camera_topics)
                ),
                _recorded("floor_cones", OnMessage(boxes), (boxes,), (CONES,)),
            ]

    def _adopt(self, node: ReplayNode) -> None:
        node.attach(self.run, self.tolerance_s)
        self.wrapped.append(node)

    def wrap_node(self, node: Node) -> Node:
        wrapped = wrap(node)
        self._adopt(wrapped)
        return wrapped

    def resolve(self, nodes: Sequence[Node]) -> list[str]:
        """Decide which nodes recompute: ``from_node`` and everything downstream of it. Returns their names."""
        replayable = [n for n in nodes if isinstance(n, ReplayNode)]
        choices = [n.name for n in replayable if n.can_recompute]
        start = self.from_node
        if start is None:
            start = next((name for name in ("detector", "estimator", "controller") if name in choices), None)
            if start is None:
                raise ReplayError("nothing in this run can be recomputed")
        if start not in choices:
            raise ReplayError(f"--from {start!r}: no such node to recompute (choose: {', '.join(choices)})")
        chosen = {start}
        produced: set[str] = set()
        changed = True
        while changed:
            changed = False
            for node in replayable:
                produced = {spec.name for n in replayable if n.name in chosen for spec in n.outputs}
                produced.discard(EVENTS.name)
                if node.name in chosen or not node.can_recompute:
                    continue
                reads = {spec.name for spec in node.inputs}
                if isinstance(node.trigger, OnMessage):
                    reads.add(node.trigger.topic.name)
                if reads & produced:
                    chosen.add(node.name)
                    changed = True
        for node in replayable:
            node.recompute = node.name in chosen
        return [n.name for n in replayable if n.recompute]


def _recorded(
    name: str,
    trigger: Trigger,
    inputs: tuple[TopicSpec[Any], ...],
    outputs: tuple[TopicSpec[Any], ...],
    *,
    feedback: tuple[TopicSpec[Any], ...] = (),
) -> ReplayNode:
    """A node of the recorded run that can only replay (the simulated world's)."""
    return ReplayNode(name, original=None, trigger=trigger, inputs=inputs, feedback=feedback, outputs=outputs)


# --- comparing two logs --------------------------------------------------------------------------


@dataclass
class TopicDiff:
    """How one topic differs between a recorded log and a replayed one."""

    topic: str
    recorded: int
    replayed: int
    first_difference_s: float | None = None  # recorded log time of the first pair that differs
    max_abs: dict[str, float] = field(default_factory=dict)  # numeric field -> largest |difference|
    other: list[str] = field(default_factory=list)  # fields that differ and are not numbers

    @property
    def identical(self) -> bool:
        return self.first_difference_s is None and self.recorded == self.replayed


def _flatten(value: Any, prefix: str, out: dict[str, Any]) -> None:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            _flatten(getattr(value, f.name), f"{prefix}.{f.name}" if prefix else f.name, out)
    elif isinstance(value, tuple):
        out[f"{prefix}.len"] = len(value)
        for i, item in enumerate(value):
            _flatten(item, f"{prefix}[{i}]", out)
    elif isinstance(value, enum.Enum):
        out[prefix] = value.value
    else:
        out[prefix] = value


def _strip_index(name: str) -> str:
    """``cones[3].x_m`` -> ``cones[].x_m``: one figure per field of a tuple's items."""
    out, depth = [], 0
    for char in name:
        if char == "[":
            depth += 1
            out.append("[]")
        elif char == "]":
            depth -= 1
        elif depth == 0:
            out.append(char)
    return "".join(out)


def _numeric(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


def compare_topic(topic: str, recorded: list[LoggedMessage], replayed: list[LoggedMessage]) -> TopicDiff:
    diff = TopicDiff(topic, len(recorded), len(replayed))
    for a, b in zip(recorded, replayed, strict=False):
        differs = not _same(a.log_time_s, b.log_time_s)
        if differs:
            diff.max_abs["log_time_s"] = max(diff.max_abs.get("log_time_s", 0.0), abs(a.log_time_s - b.log_time_s))
        fa: dict[str, Any] = {}
        fb: dict[str, Any] = {}
        _flatten(a.message, "", fa)
        _flatten(b.message, "", fb)
        for key in fa.keys() | fb.keys():
            va, vb = fa.get(key), fb.get(key)
            if _same(va, vb):
                continue
            differs = True
            name = _strip_index(key)
            if _numeric(va) and _numeric(vb):
                delta = abs(float(va) - float(vb))  # type: ignore[arg-type]
                delta = delta if math.isfinite(delta) else math.inf
                diff.max_abs[name] = max(diff.max_abs.get(name, 0.0), delta)
            elif name not in diff.other:
                diff.other.append(name)
        if differs and diff.first_difference_s is None:
            diff.first_difference_s = a.log_time_s
    if diff.recorded != diff.replayed and diff.first_difference_s is None:
        shorter = recorded if len(recorded) < len(replayed) else replayed
        diff.first_difference_s = shorter[-1].log_time_s if shorter else 0.0
    return diff


# Topics a replay publishes anew by construction: not the recorded run's to compare.
_NOT_COMPARED = frozenset({"run_info", "events"})


def compare_logs(recorded: FsPath, replayed: FsPath, topics: Iterable[str] | None = None) -> list[TopicDiff]:
    """Per topic of both logs (or of ``topics``), how the replayed messages differ from the recorded ones."""

    def load(path: FsPath) -> dict[str, list[LoggedMessage]]:
        out: dict[str, list[LoggedMessage]] = {}
        for item in read_run_messages(path):
            out.setdefault(item.topic, []).append(item)
        return out

    a, b = load(recorded), load(replayed)
    names = list(topics) if topics is not None else [t for t in a if t in b and t not in _NOT_COMPARED]
    return [compare_topic(name, a.get(name, []), b.get(name, [])) for name in names]


def format_diffs(diffs: Sequence[TopicDiff]) -> str:
    lines = [f"{'topic':22s} {'recorded':>8s} {'replayed':>8s}  {'first difference':>16s}  largest |difference|"]
    for d in diffs:
        first = "-" if d.first_difference_s is None else f"{d.first_difference_s:.3f} s"
        if d.identical:
            what = "identical"
        else:
            top = sorted(d.max_abs.items(), key=lambda kv: -kv[1])[:4]
            what = ", ".join(f"{k} {v:.3g}" for k, v in top)
            if d.other:
                what += (", " if what else "") + "differ: " + ", ".join(d.other[:4])
        lines.append(f"{d.topic:22s} {d.recorded:8d} {d.replayed:8d}  {first:>16s}  {what}")
    return "\n".join(lines)


# --- running it ----------------------------------------------------------------------------------


@dataclass
class ReplayResult:
    out_dir: FsPath
    exit_code: int
    recomputed: list[str]
    summary: dict[str, Any] | None


def replay_run(
    run_dir: FsPath,
    out_dir: FsPath,
    *,
    from_node: str | None = None,
    overrides: Sequence[str] = (),
) -> ReplayResult:
    """Replay ``run_dir`` into ``out_dir`` (a new run directory); the app's exit code and what recomputed."""
    from avapp.app import App, check_out_dir

    run = RecordedRun.load(run_dir, overrides)
    check_out_dir(out_dir)
    options = RunOptions(
        scenario=str(run_dir),
        fast=True,
        duration_s=run.info.duration_limit_s,
        seed=run.info.seed,
        controller=run.info.controller,
        out_dir=out_dir,
    )
    platform = ReplayPlatform(run.config, options, run=run, from_node=from_node)
    app = App(run.config, options, platform)
    recomputed = platform.resolve(app.nodes)
    exit_code = _run_loop(app.run())
    return ReplayResult(out_dir, exit_code, recomputed, app.summary)


def _run_loop(coro: Any) -> int:
    import asyncio

    try:
        import uvloop
    except ImportError:  # pragma: no cover
        return int(asyncio.run(coro))
    return int(uvloop.run(coro))


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


def main(argv: Sequence[str]) -> int:
    """``avapp replay RUN``: the run's log through perception, localization and control again."""
    from avapp import log

    parser = _Parser(prog="avapp replay", description=(main.__doc__ or "").splitlines()[0])
    parser.add_argument("run", type=FsPath, metavar="RUN", help="a run directory holding log.mcap")
    parser.add_argument(
        "--from",
        dest="from_node",
        metavar="NODE",
        help="first node to recompute (default: the first"
        " perception or estimation node); the nodes downstream of it recompute too",
    )
    parser.add_argument("--compare", action="store_true", help="print where the outputs differ from the recorded")
    parser.add_argument("--out", type=FsPath, metavar="DIR", help="the new run directory (default: RUN_DIR/replay-...)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="change a key of the recorded config"
    )
    log.configure("warning")
    try:
        args = parser.parse_args(argv)
        run = RecordedRun.load(args.run)
        out = args.out or FsPath(run.config.logging.run_dir) / time.strftime(
            f"replay-{run.info.scenario}-%Y%m%d-%H%M%S", time.gmtime()
        )
        result = replay_run(args.run, out, from_node=args.from_node, overrides=args.set)
    except AvappError as error:
        print(f"avapp replay: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"avapp replay: {error.strerror or error}", file=sys.stderr)
        return 2
    print(f"{result.out_dir}: recomputed {', '.join(result.recomputed)}; exit {result.exit_code}")
    if args.compare:
        print(format_diffs(compare_logs(run.path, result.out_dir / LOG_NAME)))
    return result.exit_code
