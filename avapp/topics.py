"""The topic table: every topic declared once, with its type and rate.

A topic keeps only its latest message, so a slow reader never makes anything
back up. Liveness is derived from the declared rate: a topic is stale when its
latest message is older than ``STALE_AFTER_PERIODS`` periods. A topic with no
rate (``rate_hz=None``) carries occasional messages (events, the route) and is
never stale. The nodes that produce a topic run at the topic's rate (see
``avapp.runtime``), so this table is also the schedule of the app.

The topics here are the app's own; a platform or a node may declare more
(the simulator's ground truth is in ``avapp.sim.topics``). The bus of a run
holds exactly the topics its nodes declare, and every message published on it
goes to the run log.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from avapp.messages import (
    ActuatorCommand,
    ActuatorStatus,
    AppEvent,
    CollisionVerdict,
    ConeDetections,
    ControlCommand,
    MotorTelemetry,
    ObstacleList,
    Route,
    RunInfo,
    VehicleState,
)

T = TypeVar("T")

# Tolerate a few missed periods (scheduling jitter, one slow inference) before
# calling a producer dead; at 100 Hz this is 50 ms, a few cm at r2g speeds.
STALE_AFTER_PERIODS = 5.0


@dataclass(frozen=True)
class TopicSpec(Generic[T]):
    name: str
    msg_type: type[T]
    rate_hz: float | None
    producer: str
    description: str

    @property
    def period_s(self) -> float:
        """Declared period; infinite for a topic without a rate."""
        return math.inf if self.rate_hz is None else 1.0 / self.rate_hz

    @property
    def max_age_s(self) -> float:
        return math.inf if self.rate_hz is None else STALE_AFTER_PERIODS / self.rate_hz


MOTOR_TELEMETRY = TopicSpec(
    "motor_telemetry",
    MotorTelemetry,
    50.0,
    "motor",
    "VESC values: ERPM, duty, current, voltage, faults",
)
CONES = TopicSpec(
    "cones",
    ConeDetections,
    15.0,
    "perception",
    "cones seen around the car, in base_link",
)
VEHICLE_STATE = TopicSpec(
    "vehicle_state",
    VehicleState,
    100.0,
    "estimator",
    "pose, body velocities and yaw rate of the car",
)
CONTROL_COMMAND = TopicSpec(
    "control_command",
    ControlCommand,
    100.0,
    "controller",
    "steering and duty the path follower asks for",
)
ACTUATOR_COMMAND = TopicSpec(
    "actuator_command",
    ActuatorCommand,
    100.0,
    "safety_gate",
    "what the safety gate sent to servo and motor",
)

EVENTS = TopicSpec(
    "events",
    AppEvent,
    None,
    "app",
    "start, stop, device faults, crashes, gate changes: on change only",
)
RUN_INFO = TopicSpec(
    "run_info",
    RunInfo,
    None,
    "app",
    "what the run is (platform, scenario, seed, config); once at start",
)
ROUTE = TopicSpec(
    "route",
    Route,
    None,
    "app",
    "the route the car follows; once at start",
)

ACTUATOR_STATUS = TopicSpec(
    "actuator_status",
    ActuatorStatus,
    None,
    "actuation",
    "whether the commands reach the servo and the motor, on change: a failed write stops the car",
)

OBSTACLES = TopicSpec(
    "obstacles",
    ObstacleList,
    10.0,
    "stereo",
    "what is not a cone (boxes, walls) from stereo depth, in base_link at the capture stamp",
)
COLLISION_VERDICT = TopicSpec(
    "collision_verdict",
    CollisionVerdict,
    100.0,
    "collision_watchdog",
    "the watchdog's judgement of each command: stopping distance, contact distance, allowed speed, brake",
)

ALL_TOPICS: tuple[TopicSpec[Any], ...] = (
    MOTOR_TELEMETRY,
    CONES,
    VEHICLE_STATE,
    CONTROL_COMMAND,
    ACTUATOR_COMMAND,
    ACTUATOR_STATUS,
    EVENTS,
    RUN_INFO,
    ROUTE,
)


PublishHook = Callable[[TopicSpec[Any], Any, float], None]


class Topic(Generic[T]):
    """Latest value of one topic, with the clock time it was published."""

    __slots__ = ("_waiters", "count", "latest", "published_s", "spec")

    def __init__(self, spec: TopicSpec[T]) -> None:
        self.spec = spec
        self.latest: T | None = None
        self.published_s = -math.inf
        self.count = 0
        self._waiters: list[Callable[[], None]] = []

    def publish(self, message: T, now_s: float) -> None:
        if not isinstance(message, self.spec.msg_type):
            raise TypeError(
                f"topic {self.spec.name} carries {self.spec.msg_type.__name__}, got {type(message).__name__}"
            )
        self.latest = message
        self.published_s = now_s
        self.count += 1
        for notify in self._waiters:
            notify()

    def on_publish(self, notify: Callable[[], None]) -> None:
        """Call ``notify()`` synchronously on every publish (message-triggered nodes)."""
        self._waiters.append(notify)

    def age_s(self, now_s: float) -> float:
        return now_s - self.published_s

    def alive(self, now_s: float) -> bool:
        return self.age_s(now_s) <= self.spec.max_age_s

    def fresh(self, now_s: float) -> T | None:
        """The latest message if the topic is alive, else None."""
        return self.latest if self.alive(now_s) else None


class Bus:
    """The topics of one app instance; every publish also goes to ``hooks`` (the run log)."""

    def __init__(self, specs: Iterable[TopicSpec[Any]] = ALL_TOPICS) -> None:
        self._topics: dict[str, Topic[Any]] = {}
        self._hooks: list[PublishHook] = []
        for spec in specs:
            self.declare(spec)

    def declare(self, spec: TopicSpec[Any]) -> None:
        """Add a topic; declaring the same spec twice is a no-op, another spec of the same name an error."""
        known = self._topics.get(spec.name)
        if known is not None:
            if known.spec != spec:
                raise ValueError(f"topic {spec.name!r} declared twice with different specs")
            return
        self._topics[spec.name] = Topic(spec)

    def add_hook(self, hook: PublishHook) -> None:
        self._hooks.append(hook)

    @property
    def specs(self) -> tuple[TopicSpec[Any], ...]:
        return tuple(t.spec for t in self._topics.values())

    def __contains__(self, spec: TopicSpec[Any]) -> bool:
        return spec.name in self._topics

    def __getitem__(self, spec: TopicSpec[T]) -> Topic[T]:
        try:
            topic: Topic[T] = self._topics[spec.name]
        except KeyError:
            raise KeyError(f"topic {spec.name!r} is not declared on this bus") from None
        return topic

    def publish(self, spec: TopicSpec[T], message: T, now_s: float) -> None:
        """Publish on ``spec`` and hand the message to every hook (the run log)."""
        topic = self._topics.get(spec.name)
        if topic is None:
            raise KeyError(f"topic {spec.name!r} is not declared on this bus")
        topic.publish(message, now_s)
        for hook in self._hooks:
            hook(spec, message, now_s)

    def stale(self, now_s: float) -> list[str]:
        """Names of topics that have published before but are now stale."""
        return [t.spec.name for t in self._topics.values() if t.count and not t.alive(now_s)]
