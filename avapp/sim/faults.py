"""Injectable faults of the simulated car: ``--fault NAME[@T_S[+DUR_S]]``.

A fault is active from ``T_S`` (default 0) for ``DUR_S`` seconds of the
run's clock (default: to the end). Faults come from the command line
(repeatable) or a scenario file (``[[faults]]`` tables with ``name``,
``at_s``, ``duration_s``), and each start and end is an ``events`` message
(kind ``fault``) in the run log.

Where a fault acts:

- the simulated VESC (``avapp.sim.drivers``): ``vesc_disconnect``,
  ``vesc_garbage``, ``telemetry_nan``, ``servo_write_failure``;
- the app's nodes, through the platform's node wrapper (``wrap_node``):
  ``estimator_nan``, ``estimator_frozen``, ``loop_stall``.

``avapp --list-faults`` prints the table.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from avapp.errors import ConfigError
from avapp.messages import AppEvent, VehicleState
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import EVENTS, VEHICLE_STATE


@dataclass(frozen=True)
class FaultSpec:
    name: str
    target: str
    description: str


FAULTS: dict[str, FaultSpec] = {
    spec.name: spec
    for spec in (
        FaultSpec(
            "vesc_disconnect",
            "motor controller",
            "the VESC's USB link is gone: readings and commands fail; the VESC's own command timeout "
            "then stops the motor, the servo holds its last position",
        ),
        FaultSpec(
            "vesc_garbage",
            "motor controller",
            "the VESC's replies are corrupt (bad CRC): every reading is an operation error; commands still arrive",
        ),
        FaultSpec("telemetry_nan", "motor controller", "the VESC reports NaN ERPM, duty and current"),
        FaultSpec("servo_write_failure", "steering servo", "servo commands fail; the servo holds its last position"),
        FaultSpec("estimator_nan", "estimator", "the state estimate's pose, heading and yaw rate are NaN"),
        FaultSpec(
            "estimator_frozen",
            "estimator",
            "the state estimate repeats the pose of the fault's start with fresh stamps",
        ),
        FaultSpec(
            "loop_stall",
            "event loop",
            "the event loop stalls for the fault's duration (default 0.5 s): no node but the plant runs; "
            "in real time the loop is blocked for real",
        ),
    )
}

# A stall without a stated duration lasts this long (s).
DEFAULT_STALL_S = 0.5


@dataclass(frozen=True)
class FaultWindow:
    """One injection: ``name`` active over ``[start_s, start_s + duration_s)``."""

    name: str
    start_s: float = 0.0
    duration_s: float | None = None  # None: to the end of the run

    @property
    def end_s(self) -> float:
        if self.duration_s is None:
            return DEFAULT_STALL_S + self.start_s if self.name == "loop_stall" else math.inf
        return self.start_s + self.duration_s

    def active(self, now_s: float) -> bool:
        return self.start_s <= now_s < self.end_s

    def describe(self) -> str:
        end = "the end" if math.isinf(self.end_s) else f"{self.end_s:g} s"
        return f"{self.name} from {self.start_s:g} s to {end}"


def check_window(window: FaultWindow, where: str) -> FaultWindow:
    if window.name not in FAULTS:
        raise ConfigError(f"{where}: unknown fault {window.name!r} (avapp --list-faults: {', '.join(FAULTS)})")
    if not (math.isfinite(window.start_s) and window.start_s >= 0):
        raise ConfigError(f"{where}: fault start must be a finite time >= 0 s, got {window.start_s!r}")
    if window.duration_s is not None and not (math.isfinite(window.duration_s) and window.duration_s > 0):
        raise ConfigError(f"{where}: fault duration must be a finite time > 0 s, got {window.duration_s!r}")
    return window


def parse_fault(text: str) -> FaultWindow:
    """``NAME[@T_S[+DUR_S]]``, e.g. ``vesc_disconnect@3+0.5``; a ConfigError names ``--fault``."""
    where = f"--fault {text!r}"
    name, _, timing = text.strip().partition("@")
    start_text, plus, duration_text = timing.partition("+")
    try:
        start_s = float(start_text) if start_text else 0.0
        duration_s = float(duration_text) if plus else None
    except ValueError:
        raise ConfigError(f"{where}: expected NAME[@T_S[+DUR_S]], e.g. vesc_disconnect@3+0.5") from None
    return check_window(FaultWindow(name.strip(), start_s, duration_s), where)


class FaultPlan:
    """The faults of one run, asked by the devices and node wrappers whether they hold now."""

    def __init__(self, windows: Sequence[FaultWindow] = (), *, real_time: bool = False) -> None:
        self.windows = tuple(windows)
        self.real_time = real_time
        self._names = frozenset(w.name for w in self.windows)
        self.stalls_done: set[int] = set()  # windows whose real-time stall has happened

    def __bool__(self) -> bool:
        return bool(self.windows)

    def active(self, name: str, now_s: float) -> bool:
        return name in self._names and any(w.name == name and w.active(now_s) for w in self.windows)

    def window(self, name: str, now_s: float) -> FaultWindow | None:
        for w in self.windows:
            if w.name == name and w.active(now_s):
                return w
        return None

    def wrap_node(self, node: Node) -> Node:
        """The app's node with the faults that act on it (the node itself when none do)."""
        if node.name == "estimator" and self._names & {"estimator_nan", "estimator_frozen"}:
            return EstimatorFault(node, self)
        if "loop_stall" in self._names:
            return StallFault(node, self)
        return node


class FaultEvents(Node):
    """Publishes the start and the end of every injection on ``events``."""

    name = "fault_events"
    outputs = (EVENTS,)
    trigger = Rate(100.0)

    def __init__(self, plan: FaultPlan) -> None:
        self.plan = plan
        self._active: set[int] = set()

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        del inputs
        for index, window in enumerate(self.plan.windows):
            on = window.active(now_s)
            if on != (index in self._active):
                if on:
                    self._active.add(index)
                else:
                    self._active.discard(index)
                kind = "injected" if on else "cleared"
                # One event per tick: a second change shows on the next tick, 10 ms later.
                return {EVENTS: AppEvent(now_s, "fault", window.name, f"{kind}: {window.describe()}")}
        return {}


class _Wrapper(Node):
    """A node seen through a fault: same name, topics and trigger."""

    def __init__(self, inner: Node, plan: FaultPlan) -> None:
        self.inner = inner
        self.plan = plan
        self.name = inner.name
        self.inputs = inner.inputs
        self.feedback = inner.feedback
        self.outputs = inner.outputs
        self.trigger = inner.trigger
        self.timed = inner.timed

    def close(self) -> None:
        self.inner.close()


class EstimatorFault(_Wrapper):
    """NaN or frozen state estimates while the fault holds."""

    def __init__(self, inner: Node, plan: FaultPlan) -> None:
        super().__init__(inner, plan)
        self._frozen: VehicleState | None = None

    def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        result: Any = self.inner.step(inputs, now_s)
        state = result.get(VEHICLE_STATE) if result else None
        if state is None:
            return result  # type: ignore[no-any-return]
        if self.plan.active("estimator_nan", now_s):
            state = replace(state, x_m=math.nan, y_m=math.nan, yaw_rad=math.nan, yaw_rate_radps=math.nan)
        if self.plan.active("estimator_frozen", now_s):
            if self._frozen is None:
                self._frozen = state
            state = replace(self._frozen, stamp_s=now_s)
        else:
            self._frozen = None
        return {**result, VEHICLE_STATE: state}


class StallFault(_Wrapper):
    """While the loop stalls, the node does not step; in real time the first one blocks the loop for real."""

    async def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        window = self.plan.window("loop_stall", now_s)
        if window is not None:
            key = self.plan.windows.index(window)
            if self.plan.real_time and key not in self.plan.stalls_done:
                self.plan.stalls_done.add(key)
                time.sleep(window.end_s - now_s)  # the stall itself: nothing else runs meanwhile
            return None
        result: Any = self.inner.step(inputs, now_s)
        if hasattr(result, "__await__"):
            result = await result
        return result  # type: ignore[no-any-return]
