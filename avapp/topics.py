"""The topic table: every topic declared once, with its type and rate.

A topic keeps only its latest message, so a slow reader never makes anything
back up. Liveness is derived from the declared rate: a topic is stale when its
latest message is older than ``STALE_AFTER_PERIODS`` periods. The tasks that
produce a topic run at the topic's rate (see ``avapp.main``), so this table is
also the schedule of the app.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from avapp.messages import (
    ActuatorCommand,
    ConeDetections,
    ControlCommand,
    MotorTelemetry,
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
    rate_hz: float
    producer: str
    description: str

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def max_age_s(self) -> float:
        return STALE_AFTER_PERIODS / self.rate_hz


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

ALL_TOPICS: tuple[TopicSpec[Any], ...] = (
    MOTOR_TELEMETRY,
    CONES,
    VEHICLE_STATE,
    CONTROL_COMMAND,
    ACTUATOR_COMMAND,
)


class Topic(Generic[T]):
    """Latest value of one topic, with the clock time it was published."""

    __slots__ = ("count", "latest", "published_s", "spec")

    def __init__(self, spec: TopicSpec[T]) -> None:
        self.spec = spec
        self.latest: T | None = None
        self.published_s = -math.inf
        self.count = 0

    def publish(self, message: T, now_s: float) -> None:
        if not isinstance(message, self.spec.msg_type):
            raise TypeError(
                f"topic {self.spec.name} carries {self.spec.msg_type.__name__}, got {type(message).__name__}"
            )
        self.latest = message
        self.published_s = now_s
        self.count += 1

    def age_s(self, now_s: float) -> float:
        return now_s - self.published_s

    def alive(self, now_s: float) -> bool:
        return self.age_s(now_s) <= self.spec.max_age_s

    def fresh(self, now_s: float) -> T | None:
        """The latest message if the topic is alive, else None."""
        return self.latest if self.alive(now_s) else None


class Bus:
    """All declared topics of one app instance."""

    def __init__(self, specs: tuple[TopicSpec[Any], ...] = ALL_TOPICS) -> None:
        names = [spec.name for spec in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"topic declared twice in {names}")
        self._topics: dict[str, Topic[Any]] = {spec.name: Topic(spec) for spec in specs}

    def __getitem__(self, spec: TopicSpec[T]) -> Topic[T]:
        topic: Topic[T] = self._topics[spec.name]
        return topic

    def stale(self, now_s: float) -> list[str]:
        """Names of topics that have published before but are now stale."""
        return [t.spec.name for t in self._topics.values() if t.count and not t.alive(now_s)]
