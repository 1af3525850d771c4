"""Safety gate: every state x event, sanitizing, recovery and latching."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import pytest

from avapp.messages import (
    ActuatorCommand,
    ActuatorStatus,
    CollisionVerdict,
    ControlCommand,
    GateState,
    MotorTelemetry,
    VehicleState,
)
from avapp.safety.gate import HOLD_STEERING, LATCHED, SEVERITY, Reason, SafetyConfig, SafetyGate, Severity
from avapp.safety.modes import ARMED_MODES, DriveMode, ModeOutput, Source

MAX_STEER_RAD = 0.6
MAX_BRAKE_A = 20.0
# The duty's rise limit would shape every command of these single-tick tests; it has its own test.
CONFIG = SafetyConfig(max_duty_rise_per_s=1000.0)


def _command(t: float, steer: float = 0.1, duty: float = 0.2) -> ControlCommand:
    return ControlCommand(t, steer, duty, 1.0, 0.0, 0.0, False, False, "sliding")


def _telemetry(t: float, fault: int = 0) -> MotorTelemetry:
    return MotorTelemetry(t, 1000.0, 0.2, 1.0, 11.1, 0, fault_code=fault)


def _mode(
    t: float, mode: DriveMode = DriveMode.ASSIST, *, steer: float = 0.1, duty: float = 0.2, brake: float = 0.0
) -> ModeOutput:
    source = Source.SYSTEM if mode in (DriveMode.ASSIST, DriveMode.AUTO) else Source.DRIVER
    if mode is DriveMode.DISARMED:
        source = Source.NONE
    return ModeOutput(t, mode, mode in ARMED_MODES, source, source, steer, duty, brake)


# A trigger with this key goes through the driver modes' path (judge_mode) with that output.
MODE = "mode"


def _tick(gate: SafetyGate, t: float, *, speed: float = 1.0, **over: Any) -> ActuatorCommand:
    inputs: dict[str, Any] = {
        "command": _command(t),
        "state_fresh": True,
        "telemetry": _telemetry(t),
        "speed_mps": speed,
    }
    inputs.update(over)
    if MODE in inputs:
        mode = inputs.pop(MODE)
        return gate.judge_mode(mode, inputs.pop("command"), now_s=t, **inputs)
    return gate.judge(inputs.pop("command"), now_s=t, **inputs)


TOP_SPEED_MPS = 2.0


def _gate_in(state: GateState) -> tuple[SafetyGate, float]:
    gate = SafetyGate(CONFIG, max_steer_rad=MAX_STEER_RAD, max_brake_current_a=MAX_BRAKE_A, top_speed_mps=TOP_SPEED_MPS)
    assert _tick(gate, 0.0).gate_state is GateState.ENGAGED
    if state is GateState.ENGAGED:
        return gate, 0.0
    assert _tick(gate, 0.01, command=None).gate_state is GateState.STOPPING
    if state is GateState.STOPPING:
        return gate, 0.01
    assert _tick(gate, 0.02, command=None, speed=0.0).gate_state is GateState.STOPPED
    return gate, 0.02


def _shutdown(gate: SafetyGate) -> dict[str, Any]:
    gate.request_shutdown()
    return {}


def _state(t: float, x: float) -> VehicleState:
    return VehicleState(t, x, 0.0, 0.0, 1.0, 0.0, 0.0)


def _plausibility(gate: SafetyGate, t: float, *, moved_m: float, speed_mps: float) -> dict[str, Any]:
    """Feed one plausibility window ending at ``t``: the estimate moves ``moved_m`` while the wheels roll."""
    window = CONFIG.plausibility_window_s
    for k in range(11):
        u = t - window + k * window / 10
        verdict = gate.input_events(_state(u, moved_m * k / 10), None, speed_mps, u)
    return {"extra": verdict}


def _verdict(gate: SafetyGate, t: float, *reasons: str, **fields: Any) -> dict[str, Any]:
    """The collision watchdog's verdict on this tick's command (the gate then requires one)."""
    gate.watchdog = True
    base: dict[str, Any] = {
        "stamp_s": t,
        "speed_mps": 1.0,
        "curvature_1pm": 0.0,
        "direction": 1,
        "stopping_distance_m": 0.3,
        "contact_distance_m": math.inf,
        "allowed_speed_mps": math.inf,
        "brake": False,
        "warn": False,
        "reasons": reasons,
    }
    return {"verdict": CollisionVerdict(**{**base, **fields})}


def _no_verdict(gate: SafetyGate) -> dict[str, Any]:
    gate.watchdog = True
    return {"verdict": None}


def _slow_rise(gate: SafetyGate, t: float) -> dict[str, Any]:
    gate.config = replace(gate.config, max_duty_rise_per_s=1.0)
    return {"command": _command(t, duty=0.7)}


# How to make each event happen on one tick.
TRIGGERS: dict[Reason, Callable[[SafetyGate, float], dict[str, Any]]] = {
    Reason.CONTROL_STALE: lambda g, t: {"command": None},
    Reason.STATE_STALE: lambda g, t: {"state_fresh": False},
    Reason.TELEMETRY_STALE: lambda g, t: {"telemetry": None},
    Reason.NON_FINITE_COMMAND: lambda g, t: {"command": _command(t, steer=math.nan)},
    Reason.COMMAND_OUT_OF_RANGE: lambda g, t: {"command": _command(t, duty=-5.0)},
    Reason.MOTOR_FAULT: lambda g, t: {"telemetry": _telemetry(t, fault=4)},
    Reason.NON_FINITE_TELEMETRY: lambda g, t: {"telemetry": MotorTelemetry(t, math.nan, math.nan, 0.0, 11.1, 0)},
    Reason.SHUTDOWN: lambda g, t: _shutdown(g),
    Reason.STEER_LIMITED: lambda g, t: {"command": _command(t, steer=1.0)},
    Reason.DUTY_LIMITED: lambda g, t: {"command": _command(t, duty=0.95)},
    Reason.DISARMED: lambda g, t: {MODE: _mode(t, DriveMode.DISARMED)},
    Reason.MODE_STALE: lambda g, t: {MODE: None},
    Reason.SERVO_FAULT: lambda g, t: {"extra": g.input_events(None, ActuatorStatus(t, False, True), 1.0, t)},
    Reason.MOTOR_WRITE_FAULT: lambda g, t: {"extra": g.input_events(None, ActuatorStatus(t, True, False), 1.0, t)},
    Reason.STATE_FROZEN: lambda g, t: _plausibility(g, t, moved_m=0.0, speed_mps=1.0),
    Reason.STATE_JUMP: lambda g, t: _plausibility(g, t, moved_m=1.5, speed_mps=0.5),
    Reason.OVERSPEED: lambda g, t: {"extra": g.input_events(None, None, 1.5 * TOP_SPEED_MPS + 0.6, t)},
    Reason.REVERSE_BLOCKED: lambda g, t: {"command": _command(t, duty=-0.2)},
    Reason.ACCEL_LIMITED: lambda g, t: _slow_rise(g, t),
    Reason.COLLISION_BRAKE: lambda g, t: _verdict(g, t, "collision_brake", brake=True),
    Reason.COLLISION_LIMITED: lambda g, t: _verdict(g, t, "collision_limited", duty_limit=0.1),
    Reason.COLLISION_STEER: lambda g, t: _verdict(
        g, t, "collision_steer", "collision_brake", brake=True, steer_override_rad=-0.2
    ),
    Reason.TOP_SPEED_LIMITED: lambda g, t: _verdict(g, t, "top_speed_limited", duty_limit=0.1),
    Reason.LATERAL_ACCEL_LIMITED: lambda g, t: _verdict(g, t, "lateral_accel_limited", steer_limit_rad=0.05),
    Reason.POSE_UNKNOWN: lambda g, t: _verdict(g, t, "pose_unknown", duty_limit=0.0),
    Reason.DEGRADED_LIMITED: lambda g, t: _verdict(g, t, "degraded_limited", duty_limit=0.1),
    Reason.WATCHDOG_STALE: lambda g, t: _no_verdict(g),
    Reason.LOOP_STALLED: lambda g, t: {"extra": frozenset({Reason.LOOP_STALLED})},
    Reason.LOW_BATTERY: lambda g, t: {"telemetry": _telemetry(t, fault=2)},
    Reason.OVER_TEMPERATURE: lambda g, t: {"telemetry": _telemetry(t, fault=5)},
}

# Expected next state for (state, event) with the car moving, right after the
# setup tick (so not yet recovered from an earlier stop).
EXPECTED_MOVING: dict[tuple[GateState, Severity], GateState] = {
    (GateState.ENGAGED, Severity.INFO): GateState.ENGAGED,
    (GateState.STOPPING, Severity.INFO): GateState.STOPPING,
    (GateState.STOPPED, Severity.INFO): GateState.STOPPING,  # rolling again, still vetoed
    **{(s, sev): GateState.STOPPING for s in GateState for sev in (Severity.SOFT_STOP, Severity.IMMEDIATE_STOP)},
}


def test_every_reason_has_a_severity_and_a_trigger() -> None:
    assert set(SEVERITY) == set(Reason) == set(TRIGGERS)


@pytest.mark.parametrize("state", list(GateState))
@pytest.mark.parametrize("reason", list(Reason))
@pytest.mark.parametrize("moving", [True, False])
def test_state_by_event(state: GateState, reason: Reason, moving: bool) -> None:
    gate, t = _gate_in(state)
    t += 0.01
    over = TRIGGERS[reason](gate, t)
    out = _tick(gate, t, speed=1.0 if moving else 0.0, **over)
    severity = SEVERITY[reason]
    if reason is Reason.REVERSE_BLOCKED:
        # Reversing is for a car at a standstill only; rolling forward, the reverse command brakes.
        if not moving:
            assert reason.value not in out.reasons
            return
        if out.gate_state is GateState.ENGAGED:
            assert out.duty == 0.0 and out.brake_current_a == CONFIG.soft_brake_share * MAX_BRAKE_A
            assert reason.value in out.reasons
            return
    if reason in (Reason.COLLISION_BRAKE, Reason.COLLISION_STEER) and out.gate_state is GateState.ENGAGED:
        # The watchdog's stop zone brakes without leaving ENGAGED: steering away stays possible.
        assert out.duty == 0.0 and out.brake_current_a == CONFIG.collision_brake_share * MAX_BRAKE_A
        if reason is Reason.COLLISION_STEER:
            assert out.steer_angle_rad == -0.2
        assert reason.value in out.reasons
        return
    assert reason.value in out.reasons
    expected = EXPECTED_MOVING[(state, severity)]
    if not moving and expected is GateState.STOPPING:
        expected = GateState.STOPPED
    assert out.gate_state is expected
    if out.gate_state is GateState.ENGAGED:
        assert abs(out.steer_angle_rad) <= MAX_STEER_RAD and abs(out.duty) <= CONFIG.max_duty
        assert out.brake_current_a == 0.0
    else:
        assert out.duty == 0.0 and out.brake_current_a > 0.0
        if severity is Severity.IMMEDIATE_STOP:
            hold = reason in HOLD_STEERING  # a shutdown brakes as hard as the wheels keep turning
            share = CONFIG.collision_brake_share if hold else CONFIG.hard_brake_share
            assert out.brake_current_a == share * MAX_BRAKE_A
            # A shutdown or a stalled loop brakes on the path the car was on; a fault centres the steering.
            assert out.steer_angle_rad == (0.1 if reason in HOLD_STEERING else 0.0)
        else:
            assert out.brake_current_a == CONFIG.soft_brake_share * MAX_BRAKE_A
    assert all(math.isfinite(v) for v in (out.steer_angle_rad, out.duty, out.brake_current_a))


def test_limits_are_clipped_while_engaged() -> None:
    gate, _ = _gate_in(GateState.ENGAGED)
    out = _tick(gate, 0.01, command=_command(0.01, steer=-1.2, duty=0.95))
    assert out.gate_state is GateState.ENGAGED
    assert out.steer_angle_rad == -MAX_STEER_RAD and out.duty == CONFIG.max_duty
    assert set(out.reasons) == {"steer_limited", "duty_limited"}


@pytest.mark.parametrize(("steer", "duty"), [(0.0, 3.0), (0.0, -5.0), (2.0, 0.2), (-1e9, 0.2)])
def test_a_command_no_device_can_carry_out_stops_the_car(steer: float, duty: float) -> None:
    """Duty -5 at speed was clipped to full reverse and reversed the car to -2.7 m/s: now a stop, nothing sent."""
    gate, _ = _gate_in(GateState.ENGAGED)
    out = _tick(gate, 0.01, command=_command(0.01, steer=steer, duty=duty))
    assert out.gate_state is GateState.STOPPING and out.duty == 0.0 and out.brake_current_a > 0.0
    assert "command_out_of_range" in out.reasons


def test_soft_stop_holds_the_last_sane_steering() -> None:
    gate, _ = _gate_in(GateState.ENGAGED)
    _tick(gate, 0.01, command=_command(0.01, steer=0.3))
    out = _tick(gate, 0.02, command=None)
    assert out.steer_angle_rad == 0.3


def test_recovers_only_after_calm_period() -> None:
    gate, t = _gate_in(GateState.STOPPED)
    steps = round(CONFIG.recover_after_s / 0.01)
    states = [_tick(gate, t + 0.01 * (i + 1), speed=0.0).gate_state for i in range(steps + 1)]
    assert states[:-2] == [GateState.STOPPED] * (steps - 1)
    assert states[-1] is GateState.ENGAGED


@pytest.mark.parametrize("reason", sorted(LATCHED, key=str))
def test_latched_events_never_recover(reason: Reason) -> None:
    gate, t = _gate_in(GateState.ENGAGED)
    _tick(gate, t + 0.01, **TRIGGERS[reason](gate, t + 0.01))
    for i in range(200):
        out = _tick(gate, t + 0.02 + 0.01 * i, speed=0.0)
    assert out.gate_state is GateState.STOPPED and reason.value in out.reasons


def test_unknown_speed_counts_as_moving() -> None:
    gate, _ = _gate_in(GateState.ENGAGED)
    out = _tick(gate, 0.01, command=None, speed=math.nan)
    assert out.gate_state is GateState.STOPPING


# --- commands through the driver modes (safety.require_arming) ---


def test_an_armed_mode_passes_its_command_and_a_disarmed_one_holds_the_car() -> None:
    gate, _ = _gate_in(GateState.ENGAGED)
    out = _tick(gate, 0.01, mode=_mode(0.01, steer=0.2, duty=0.3))
    assert (out.gate_state, out.steer_angle_rad, out.duty, out.brake_current_a) == (GateState.ENGAGED, 0.2, 0.3, 0.0)
    out = _tick(gate, 0.02, mode=_mode(0.02, DriveMode.DISARMED))
    assert out.gate_state is GateState.STOPPING and out.reasons == ("disarmed",)
    assert out.duty == 0.0 and out.brake_current_a == CONFIG.soft_brake_share * MAX_BRAKE_A


def test_the_drivers_brake_is_a_brake_current_while_engaged() -> None:
    gate, _ = _gate_in(GateState.ENGAGED)
    out = _tick(gate, 0.01, mode=_mode(0.01, DriveMode.MANUAL, steer=-0.1, duty=0.0, brake=0.5))
    assert out.gate_state is GateState.ENGAGED
    assert (out.steer_angle_rad, out.duty, out.brake_current_a) == (-0.1, 0.0, 0.5 * MAX_BRAKE_A)


def test_the_controller_is_judged_only_while_it_commands_an_axis() -> None:
    nan_command = _command(0.01, steer=math.nan)
    gate, _ = _gate_in(GateState.ENGAGED)
    out = _tick(gate, 0.01, command=nan_command, mode=_mode(0.01, DriveMode.MANUAL))
    assert out.gate_state is GateState.ENGAGED  # the driver drives; the controller is not used
    out = _tick(gate, 0.02, command=nan_command, mode=_mode(0.02, DriveMode.ASSIST))
    assert out.gate_state is GateState.STOPPING and "non_finite_command" in out.reasons
    assert out.steer_angle_rad == 0.0 and out.brake_current_a == CONFIG.hard_brake_share * MAX_BRAKE_A
    gate, _ = _gate_in(GateState.ENGAGED)
    out = _tick(gate, 0.01, command=None, mode=_mode(0.01, DriveMode.AUTO))
    assert out.gate_state is GateState.STOPPING and "control_stale" in out.reasons


def test_after_arming_the_gate_engages_once_inputs_were_calm_for_the_recovery_time() -> None:
    gate = SafetyGate(CONFIG, max_steer_rad=MAX_STEER_RAD, max_brake_current_a=MAX_BRAKE_A, arming=True)
    t = 0.0
    for _ in range(20):
        assert _tick(gate, t, speed=0.0, mode=_mode(t, DriveMode.DISARMED)).gate_state is GateState.STOPPED
        t += 0.01
    last_disarmed_s = t - 0.01
    while t < last_disarmed_s + CONFIG.recover_after_s - 0.005:
        assert _tick(gate, t, speed=0.0, mode=_mode(t)).gate_state is GateState.STOPPED
        t += 0.01
    t = last_disarmed_s + CONFIG.recover_after_s + 0.001
    assert _tick(gate, t, speed=0.0, mode=_mode(t)).gate_state is GateState.ENGAGED


def test_a_plausible_estimate_raises_nothing_a_frozen_or_jumping_one_is_told() -> None:
    def verdict(moved_m: float, speed_mps: float) -> frozenset[Reason]:
        gate, _ = _gate_in(GateState.ENGAGED)
        result: frozenset[Reason] = _plausibility(gate, 0.5, moved_m=moved_m, speed_mps=speed_mps)["extra"]
        return result

    window = CONFIG.plausibility_window_s
    assert verdict(1.0 * window, 1.0) == frozenset()  # moved as far as it rolled
    assert verdict(0.5 * window, 1.0) == frozenset()  # slip and latency: half is still plausible
    assert verdict(0.0, 1.5) == {Reason.STATE_FROZEN}
    assert verdict(0.0, 0.1) == frozenset()  # standing still: not judged, the wheels rolled too little
    assert verdict(1.5, 0.5) == {Reason.STATE_JUMP}


def test_a_frozen_estimate_is_told_within_two_thirds_of_the_window() -> None:
    gate, _ = _gate_in(GateState.ENGAGED)
    frozen_at_s, x_m, t = 1.0, 0.0, 0.0
    told_at_s = None
    while t < 2.0 and told_at_s is None:
        if t < frozen_at_s:
            x_m = 1.5 * t
        if Reason.STATE_FROZEN in gate.input_events(_state(t, x_m), None, 1.5, t):
            told_at_s = t
        t = round(t + 0.01, 6)
    assert (
        told_at_s is not None and frozen_at_s < told_at_s <= frozen_at_s + 2 / 3 * CONFIG.plausibility_window_s + 0.01
    )


def test_the_duty_rises_at_a_bounded_rate_and_falls_at_once() -> None:
    gate, _ = _gate_in(GateState.ENGAGED)  # engaged at duty 0.2
    gate.config = replace(gate.config, max_duty_rise_per_s=SafetyConfig().max_duty_rise_per_s)
    rate = gate.config.max_duty_rise_per_s
    out = _tick(gate, 0.01, command=_command(0.01, duty=0.8))
    assert out.duty == pytest.approx(0.2 + rate * 0.01) and Reason.ACCEL_LIMITED.value in out.reasons
    out = _tick(gate, 0.02, command=_command(0.02, duty=0.8))
    assert out.duty == pytest.approx(0.2 + rate * 0.02)
    out = _tick(gate, 0.03, command=_command(0.03, duty=0.05))
    assert out.duty == 0.05 and Reason.ACCEL_LIMITED.value not in out.reasons
    # Reversing starts from zero duty, whatever the forward duty was.
    stopped = _tick(gate, 0.04, command=_command(0.04, duty=-0.5), speed=0.0)
    assert stopped.duty == pytest.approx(-rate * 0.01)
