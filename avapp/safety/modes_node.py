"""The driver modes as a node: the ``gamepad`` and the controller's command in, ``drive_mode`` out.

It reads the pad (stale past its topic's deadline: a lost pad), the
controller's command (the system's), and as feedback the gate's last
command, whose reasons say whether a latched stop (motor fault, shutdown)
stands. It publishes the blended command and who commands each axis on
``drive_mode`` every tick, and an event on each change of mode or reasons.
The safety gate, the only producer of ``actuator_command``, takes
``drive_mode`` as one more command source.
"""

from __future__ import annotations

from typing import Any

from avapp.drivers.gamepad import GAMEPAD
from avapp.messages import AppEvent
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.safety.gate import DISARMING
from avapp.safety.modes import DriverModes, ModeOutput
from avapp.topics import ACTUATOR_COMMAND, CONTROL_COMMAND, EVENTS, TopicSpec

DRIVE_MODE = TopicSpec(
    "drive_mode",
    ModeOutput,
    100.0,
    "driver_modes",
    "driver mode, armed, who commands each axis, the blended command",
)

_LATCHED_REASONS = frozenset(reason.value for reason in DISARMING)


class DriverModesNode(Node):
    name = "driver_modes"
    inputs = (GAMEPAD, CONTROL_COMMAND)
    feedback = (ACTUATOR_COMMAND,)
    outputs = (DRIVE_MODE, EVENTS)
    # The pad's topic too: without a pad it stays empty and the modes see the pad lost.
    declares = (GAMEPAD, DRIVE_MODE)
    assert DRIVE_MODE.rate_hz is not None
    trigger = Rate(DRIVE_MODE.rate_hz)

    def __init__(self, modes: DriverModes) -> None:
        self.modes = modes
        self._last_key: tuple[str, tuple[str, ...]] | None = None

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        gate = inputs.latest(ACTUATOR_COMMAND)
        out = self.modes.step(
            now_s,
            pad=inputs.fresh(GAMEPAD),
            system=inputs.fresh(CONTROL_COMMAND),
            fault_latched=gate is not None and not _LATCHED_REASONS.isdisjoint(gate.reasons),
        )
        published: dict[TopicSpec[Any], Any] = {DRIVE_MODE: out}
        key = (out.mode.value, out.reasons)
        if key != self._last_key:
            self._last_key = key
            detail = out.mode.value + (f": {', '.join(out.reasons)}" if out.reasons else "")
            published[EVENTS] = AppEvent(now_s, "mode", self.name, detail)
        return published
