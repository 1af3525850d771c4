"""The brake from outside the event loop: when the loop stalls, a thread stops the car.

The gate beats every tick (``LoopGuard.beat``). ``LoopGuard.check`` asks
whether the last beat is older than ``deadline_s``; if so it commands the
motor's brake itself, once, with the steering left where it is (the servo
holds its last position), and remembers that it did. The gate sees that on
its next tick (``take_fired``), stops with ``loop_stalled`` and keeps the
car stopped until its inputs are calm again; the driver modes disarm on it.

Who calls ``check``: in real time a daemon thread every ``period_s`` on
the monotonic clock, outside the loop it watches; in a lock-step run,
where a stall is simulated and the clock only moves while the plant steps,
``LoopGuardNode``, which no fault wraps, at the same period on the run's
clock (what the thread would do, in the simulated time). On the car the
VESC's own command timeout is the line after this one, and the service
watchdog the one after that.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from avapp.configload import Settings, setting
from avapp.drivers.base import MotorController
from avapp.messages import AppEvent
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import EVENTS


@dataclass(frozen=True, kw_only=True)
class LivenessConfig(Settings):
    enabled: bool = setting(True, help="brake from outside the event loop when the control loop stalls")
    deadline_s: float = setting(
        0.09,
        unit="s",
        above=0.0,
        help="the gate's last tick may be this old before the guard brakes (9 periods: a busy host's 60-80 ms"
        " hiccups pass, a stall brakes within 100 ms)",
    )
    period_s: float = setting(0.01, unit="s", above=0.0, help="how often the guard looks")
    brake_share: float = setting(
        0.3, unit="1", above=0.0, max=1.0, help="share of the vehicle's max brake current the guard brakes with"
    )


class LoopGuard:
    """Brakes the motor when the gate has not ticked for ``deadline_s``; thread-safe."""

    def __init__(self, motor: MotorController, *, deadline_s: float, brake_current_a: float) -> None:
        self.motor = motor
        self.deadline_s = deadline_s
        self.brake_current_a = brake_current_a
        self._lock = threading.Lock()
        self._last_beat_s = math.nan
        self._fired_at_s: float | None = None  # the guard braked; not yet seen by the gate
        self._braking = False
        self.fired = 0  # how many times it braked
        self.errors: list[str] = []

    def beat(self, now_s: float) -> None:
        with self._lock:
            self._last_beat_s = now_s
            self._braking = False

    def check(self, now_s: float) -> float | None:
        """Brake if the loop is late; the silence (s) when it braked now, else None."""
        with self._lock:
            silent_s = now_s - self._last_beat_s
            if self._braking or not silent_s > self.deadline_s:  # also: no beat yet (NaN)
                return None
            self._braking = True
            self._fired_at_s = now_s
            self.fired += 1
        try:
            self.motor.set_current_brake(self.brake_current_a)
        except Exception as error:  # the VESC's own timeout is the next line; say why this one failed
            self.errors.append(f"{type(error).__name__}: {error}")
        return silent_s

    def brake_now(self, now_s: float) -> None:
        """Brake at once (the gate crashed: no beat will come); the gate, if it ever ticks again, sees it."""
        with self._lock:
            self._last_beat_s = -math.inf  # keep braking: no late beat releases it
            self._braking = True
            self._fired_at_s = now_s
            self.fired += 1
        try:
            self.motor.set_current_brake(self.brake_current_a)
        except Exception as error:
            self.errors.append(f"{type(error).__name__}: {error}")

    def take_fired(self) -> float | None:
        """When the guard braked since the last call (s), else None."""
        with self._lock:
            fired, self._fired_at_s = self._fired_at_s, None
        return fired


class GuardThread:
    """Calls ``guard.check`` every ``period_s`` on ``clock`` from a daemon thread, until ``stop``."""

    def __init__(self, guard: LoopGuard, *, period_s: float, clock: Callable[[], float]) -> None:
        self.guard = guard
        self.period_s = period_s
        self.clock = clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="avapp-loop-guard", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.guard.check(self.clock())

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)


class LoopGuardNode(Node):
    """The guard's thread in simulated time: checks on the run's clock; no fault wraps it."""

    name = "loop_guard"
    outputs = (EVENTS,)

    def __init__(self, guard: LoopGuard, *, period_s: float) -> None:
        self.guard = guard
        self.trigger = Rate(1.0 / period_s)

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        silent_s = self.guard.check(now_s)
        if silent_s is None:
            return {}
        detail = f"braked: the control loop silent for {silent_s * 1e3:.0f} ms"
        return {EVENTS: AppEvent(now_s, "warning", self.name, detail)}


def monotonic_clock(start_s: float) -> Callable[[], float]:
    """The app's real-time clock, as the thread reads it (seconds since ``start_s`` on the monotonic clock)."""
    return lambda: time.monotonic() - start_s
