"""The driver-modes node on a bus: the pad's staleness, the gate's latched stops, events on change; the run log."""

from __future__ import annotations

import math
from pathlib import Path

from avapp.drivers.gamepad import GAMEPAD, GamepadMessage
from avapp.messages import ActuatorCommand, ControlCommand, GateState
from avapp.runlog import RunLogWriter, read_messages
from avapp.runtime import Inputs, check_wiring
from avapp.safety.modes import DriveMode, DriverModes, ModeOutput, ModesConfig, Source
from avapp.safety.modes_node import DRIVE_MODE, DriverModesNode
from avapp.topics import ACTUATOR_COMMAND, ALL_TOPICS, CONTROL_COMMAND, EVENTS, Bus


def _setup() -> tuple[Bus, DriverModesNode, Inputs]:
    bus = Bus((*ALL_TOPICS, GAMEPAD, DRIVE_MODE))
    node = DriverModesNode(DriverModes(ModesConfig(), max_steer_rad=0.4, max_duty=0.8))
    check_wiring([node], bus)
    return bus, node, Inputs(bus, node)


def _tick(bus: Bus, node: DriverModesNode, inputs: Inputs, now_s: float, buttons: tuple[str, ...] = ()) -> ModeOutput:
    bus.publish(GAMEPAD, GamepadMessage(now_s, 0.0, 0.0, buttons, True), now_s)
    bus.publish(CONTROL_COMMAND, ControlCommand(now_s, 0.1, 0.2, 1.0, 0.0, 0.0, False, False, "sliding"), now_s)
    inputs.now_s = now_s
    out = node.step(inputs, now_s)
    message = out[DRIVE_MODE]
    assert isinstance(message, ModeOutput)
    return message


def test_node_arms_on_the_pad_and_reports_each_change_once() -> None:
    bus, node, inputs = _setup()
    inputs.now_s = 0.0
    first = node.step(inputs, 0.0)  # no pad yet: stale, the car is held
    assert first[DRIVE_MODE].mode is DriveMode.DISARMED and first[EVENTS].detail == "disarmed"
    _tick(bus, node, inputs, 0.01)
    assert _tick(bus, node, inputs, 0.02, ("arm",)).mode is DriveMode.MANUAL
    inputs.now_s = 0.03
    bus.publish(GAMEPAD, GamepadMessage(0.03, 0.0, 0.0, (), True), 0.03)
    assert EVENTS not in node.step(inputs, 0.03)  # unchanged: no event
    out = _tick(bus, node, inputs, 0.04, ("assist",))
    assert out.mode is DriveMode.ASSIST and out.steer_source is Source.SYSTEM and out.duty == 0.2


def test_a_stale_pad_disarms() -> None:
    bus, node, inputs = _setup()
    _tick(bus, node, inputs, 0.0)
    _tick(bus, node, inputs, 0.01, ("arm",))
    # The pad topic runs at 50 Hz: five periods (100 ms) without a reading is a lost pad.
    for k in range(2, 20):
        now_s = k * 0.01
        bus.publish(CONTROL_COMMAND, ControlCommand(now_s, 0.1, 0.2, 1.0, 0.0, 0.0, False, False, "x"), now_s)
        inputs.now_s = now_s
        out = node.step(inputs, now_s)[DRIVE_MODE]
        assert out.mode is (DriveMode.MANUAL if now_s <= 0.11 + 1e-9 else DriveMode.DISARMED), now_s


def test_a_latched_stop_of_the_gate_disarms_and_refuses_arming() -> None:
    bus, node, inputs = _setup()
    _tick(bus, node, inputs, 0.0)
    _tick(bus, node, inputs, 0.01, ("arm",))
    gate = ActuatorCommand(0.01, 0.0, 0.0, 5.0, GateState.STOPPING, ("motor_fault",))
    bus.publish(ACTUATOR_COMMAND, gate, 0.01)
    out = _tick(bus, node, inputs, 0.02)
    assert out.mode is DriveMode.DISARMED and out.events == ("fault",)
    _tick(bus, node, inputs, 0.03)
    assert _tick(bus, node, inputs, 0.04, ("arm",)).reasons == ("arm_refused_fault",)
    # A stale-input stop is not latched: it does not keep the driver from arming.
    bus.publish(ACTUATOR_COMMAND, ActuatorCommand(0.05, 0.0, 0.0, 1.0, GateState.STOPPED, ("control_stale",)), 0.05)
    _tick(bus, node, inputs, 0.05)
    assert _tick(bus, node, inputs, 0.06, ("arm",)).mode is DriveMode.MANUAL


def test_gamepad_and_drive_mode_messages_round_trip_through_the_run_log(tmp_path: Path) -> None:
    pad = GamepadMessage(1.5, -0.25, math.nan, ("arm", "deadman"), False)
    mode = ModeOutput(1.5, DriveMode.ASSIST, True, Source.DRIVER, Source.SYSTEM, 0.1, 0.2, 0.0, ("arm",), ("x",))
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic(GAMEPAD.name, GamepadMessage)
        log.add_topic(DRIVE_MODE.name, ModeOutput)
        log.write(GAMEPAD.name, pad, log_time_s=1.5)
        log.write(DRIVE_MODE.name, mode, log_time_s=1.5)
    got = [m.message for m in read_messages(path)]
    assert got[1] == mode
    assert isinstance(got[0], GamepadMessage) and math.isnan(got[0].throttle)
    assert (got[0].steer, got[0].buttons, got[0].connected) == (-0.25, ("arm", "deadman"), False)
