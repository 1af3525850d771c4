"""Driver modes: every mode x event (the table and the machine's outputs), arming, overrides, limits."""

from __future__ import annotations

import math
from collections.abc import Collection

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avapp.drivers.base import GamepadState
from avapp.messages import ControlCommand
from avapp.safety.gate import Severity
from avapp.safety.modes import (
    ACTIONS,
    ARMED_MODES,
    MODE_SEVERITY,
    DriveMode,
    DriverModes,
    ModeEvent,
    ModeOutput,
    ModesConfig,
    Source,
    next_mode,
)

D, M, A, U, E = DriveMode.DISARMED, DriveMode.MANUAL, DriveMode.ASSIST, DriveMode.AUTO, DriveMode.ESTOP
EV = ModeEvent
MAX_STEER_RAD = 0.4
MAX_DUTY = 0.8
CONFIG = ModesConfig()
SYSTEM_STEER_RAD = 0.1
SYSTEM_DUTY = 0.2

# The expected table, written out by hand: row = mode before, column = event.
COLUMNS = (
    EV.ARM,
    EV.DISARM,
    EV.SELECT_MANUAL,
    EV.SELECT_ASSIST,
    EV.SELECT_AUTO,
    EV.BRAKE,
    EV.ESTOP,
    EV.RESET,
    EV.PAD_LOST,
    EV.PAD_INVALID,
    EV.SYSTEM_LOST,
    EV.FAULT,
)
TABLE: dict[DriveMode, tuple[DriveMode, ...]] = {
    #    ARM DISARM SEL_M SEL_A SEL_U BRAKE ESTOP RESET PAD_LOST PAD_INV SYS_LOST FAULT
    D: (M, D, D, D, D, D, E, D, D, D, D, D),
    M: (M, D, M, A, U, M, E, M, D, D, M, D),
    A: (A, D, M, A, U, M, E, A, D, D, A, D),
    U: (U, D, M, A, U, M, E, U, D, D, U, D),
    E: (E, E, E, E, E, E, E, D, E, E, E, E),
}
PAIRS = [(mode, event, TABLE[mode][i]) for mode in DriveMode for i, event in enumerate(COLUMNS)]


def test_the_table_covers_every_mode_and_event() -> None:
    assert set(TABLE) == set(DriveMode) and set(COLUMNS) == set(ModeEvent)
    assert len(PAIRS) == len(DriveMode) * len(ModeEvent)


@pytest.mark.parametrize(("mode", "event", "expected"), PAIRS, ids=[f"{m.value}-{e.value}" for m, e, _ in PAIRS])
def test_next_mode(mode: DriveMode, event: ModeEvent, expected: DriveMode) -> None:
    assert next_mode(mode, event) is expected


def test_severity_table() -> None:
    assert set(MODE_SEVERITY) == set(ModeEvent)
    assert MODE_SEVERITY[EV.ESTOP] is Severity.IMMEDIATE_STOP and MODE_SEVERITY[EV.FAULT] is Severity.IMMEDIATE_STOP
    for event in (EV.PAD_LOST, EV.PAD_INVALID, EV.SYSTEM_LOST, EV.DISARM):
        assert MODE_SEVERITY[event] is Severity.SOFT_STOP
    for event in (EV.ARM, EV.RESET, EV.SELECT_MANUAL, EV.SELECT_ASSIST, EV.SELECT_AUTO, EV.BRAKE):
        assert MODE_SEVERITY[event] is Severity.INFO


# --- the machine: every mode x event through step(), asserting mode and outputs ---


def pad(
    now_s: float, *, steer: float = 0.0, throttle: float = 0.0, buttons: Collection[str] = (), connected: bool = True
) -> GamepadState:
    return GamepadState(now_s, steer, throttle, frozenset(buttons), connected)


def system(now_s: float, steer_rad: float = SYSTEM_STEER_RAD, duty: float = SYSTEM_DUTY) -> ControlCommand:
    return ControlCommand(now_s, steer_rad, duty, 1.0, 0.0, 0.0, False, False, "sliding")


def machine(mode: DriveMode = D) -> DriverModes:
    return DriverModes(CONFIG, max_steer_rad=MAX_STEER_RAD, max_duty=MAX_DUTY, initial_mode=mode)


BASE = frozenset({"deadman"})  # held throughout, so that AUTO drives where it may


def step_with_event(modes: DriverModes, event: ModeEvent, now_s: float) -> ModeOutput:
    """One tick whose inputs raise exactly ``event``."""
    press = {
        EV.ARM: "arm",
        EV.DISARM: "disarm",
        EV.SELECT_MANUAL: "manual",
        EV.SELECT_ASSIST: "assist",
        EV.SELECT_AUTO: "auto",
        EV.ESTOP: "estop",
        EV.RESET: "reset",
    }
    if event in press:
        return modes.step(now_s, pad=pad(now_s, buttons=BASE | {press[event]}), system=system(now_s))
    if event is EV.BRAKE:
        return modes.step(now_s, pad=pad(now_s, throttle=-1.0, buttons=BASE), system=system(now_s))
    if event is EV.PAD_LOST:
        return modes.step(now_s, pad=None, system=system(now_s))
    if event is EV.PAD_INVALID:
        return modes.step(now_s, pad=pad(now_s, steer=math.nan, buttons=BASE), system=system(now_s))
    if event is EV.SYSTEM_LOST:
        return modes.step(now_s, pad=pad(now_s, buttons=BASE), system=None)
    assert event is EV.FAULT
    return modes.step(now_s, pad=pad(now_s, buttons=BASE), system=system(now_s), fault_latched=True)


@pytest.mark.parametrize(("mode", "event", "expected"), PAIRS, ids=[f"{m.value}-{e.value}" for m, e, _ in PAIRS])
def test_every_mode_and_event_through_the_machine(mode: DriveMode, event: ModeEvent, expected: DriveMode) -> None:
    modes = machine(mode)
    before = modes.step(0.0, pad=pad(0.0, buttons=BASE), system=system(0.0))
    assert before.mode is mode and before.events == ()  # the first reading presses nothing
    out = step_with_event(modes, event, 0.01)

    assert out.mode is expected and modes.mode is expected
    assert out.armed is (expected in ARMED_MODES)
    # SYSTEM_LOST exists only where the system drives: a controller is not needed to drive by hand.
    raised = event is not EV.SYSTEM_LOST or mode in (A, U)
    assert out.events == ((event.value,) if raised else ())
    braking = event is EV.BRAKE
    if expected is D:
        assert (out.steer_source, out.throttle_source) == (Source.NONE, Source.NONE)
        assert (out.duty, out.brake_share) == (0.0, CONFIG.stop_brake_share)
        assert out.steer_angle_rad == before.steer_angle_rad  # steering held while it stops
    elif expected is E:
        assert (out.steer_source, out.throttle_source) == (Source.NONE, Source.NONE)
        assert (out.duty, out.brake_share) == (0.0, CONFIG.estop_brake_share)
        assert out.steer_angle_rad == before.steer_angle_rad
    elif expected is M:
        assert (out.steer_source, out.throttle_source) == (Source.DRIVER, Source.DRIVER)
        assert (out.steer_angle_rad, out.duty, out.brake_share) == (0.0, 0.0, 1.0 if braking else 0.0)
    elif event is EV.SYSTEM_LOST:  # the system's axes brake with the steering held; the gate stops on it
        assert (out.steer_source, out.throttle_source) == (Source.SYSTEM, Source.SYSTEM)
        assert (out.steer_angle_rad, out.duty, out.brake_share) == (SYSTEM_STEER_RAD, 0.0, CONFIG.stop_brake_share)
        assert "system_lost" in out.reasons
    else:  # ASSIST with the sticks at rest, AUTO with the deadman held: the system drives
        assert (out.steer_source, out.throttle_source) == (Source.SYSTEM, Source.SYSTEM)
        assert (out.steer_angle_rad, out.duty, out.brake_share) == (SYSTEM_STEER_RAD, SYSTEM_DUTY, 0.0)


# --- arming ---


def test_the_car_holds_after_start_until_armed() -> None:
    modes = machine()
    for k in range(50):
        out = modes.step(k * 0.01, pad=pad(k * 0.01), system=system(k * 0.01))
        assert out.mode is D and not out.armed and out.brake_share > 0 and out.duty == 0.0
    out = modes.step(0.5, pad=pad(0.5, buttons={"arm"}), system=system(0.5))
    assert out.mode is M and out.armed and out.events == ("arm",)


def test_a_held_arm_button_is_not_a_press_at_start_nor_after_a_loss() -> None:
    modes = machine()
    for k in range(5):
        assert modes.step(k * 0.01, pad=pad(k * 0.01, buttons={"arm"}), system=None).mode is D
    modes.step(0.05, pad=pad(0.05), system=None)
    assert modes.step(0.06, pad=pad(0.06, buttons={"arm"}), system=None).mode is M
    # The pad drops out while the arm button is held, and comes back with it still held.
    assert modes.step(0.07, pad=pad(0.07, buttons={"arm"}, connected=False), system=None).mode is D
    for k in range(8, 20):
        assert modes.step(k * 0.01, pad=pad(k * 0.01, buttons={"arm"}), system=None).mode is D


def test_arming_is_refused_with_throttle_or_brake_applied_or_a_fault_standing() -> None:
    modes = machine()
    modes.step(0.0, pad=pad(0.0), system=None)
    out = modes.step(0.01, pad=pad(0.01, throttle=0.5, buttons={"arm"}), system=None)
    assert out.mode is D and out.reasons == ("arm_refused_throttle",)
    modes.step(0.02, pad=pad(0.02), system=None)
    out = modes.step(0.03, pad=pad(0.03, throttle=-0.5, buttons={"arm"}), system=None)
    assert out.mode is D and out.reasons == ("arm_refused_throttle",)
    modes.step(0.04, pad=pad(0.04), system=None, fault_latched=True)
    out = modes.step(0.05, pad=pad(0.05, buttons={"arm"}), system=None, fault_latched=True)
    assert out.mode is D and out.reasons == ("arm_refused_fault",)


def test_never_re_engages_by_itself_after_a_fault_latch() -> None:
    modes = machine(A)
    modes.step(0.0, pad=pad(0.0), system=system(0.0))
    assert modes.step(0.01, pad=pad(0.01), system=system(0.01), fault_latched=True).mode is D
    # The fault clears; everything is healthy for 10 s: still disarmed.
    for k in range(2, 1000):
        now_s = k * 0.01
        out = modes.step(now_s, pad=pad(now_s, buttons=BASE), system=system(now_s))
        assert out.mode is D and out.duty == 0.0 and out.brake_share > 0.0
    assert modes.step(10.0, pad=pad(10.0, buttons=BASE | {"arm"}), system=system(10.0)).mode is M


def test_estop_latches_until_reset_and_reset_alone_does_not_arm() -> None:
    modes = machine(U)
    modes.step(0.0, pad=pad(0.0, buttons=BASE), system=system(0.0))
    out = modes.step(0.01, pad=pad(0.01, buttons=BASE | {"estop", "arm"}), system=system(0.01))
    assert out.mode is E and out.brake_share == CONFIG.estop_brake_share and out.events == ("estop",)
    for k in range(2, 50):  # arm presses do nothing in ESTOP
        buttons = {"arm"} if k % 2 else set()
        assert modes.step(k * 0.01, pad=pad(k * 0.01, buttons=buttons), system=system(k * 0.01)).mode is E
    modes.step(0.5, pad=pad(0.5), system=system(0.5))
    out = modes.step(0.51, pad=pad(0.51, buttons={"reset", "arm"}), system=system(0.51))
    assert out.mode is D and out.events == ("reset",)  # the arm in the reset's tick is ignored
    modes.step(0.52, pad=pad(0.52), system=system(0.52))
    assert modes.step(0.53, pad=pad(0.53, buttons={"arm"}), system=system(0.53)).mode is M


def test_a_stop_and_a_request_in_one_tick_the_stop_wins() -> None:
    modes = machine()
    modes.step(0.0, pad=pad(0.0), system=system(0.0))
    out = modes.step(0.01, pad=pad(0.01, buttons={"arm", "disarm"}), system=system(0.01))
    assert out.mode is D and out.events == ("disarm",)
    modes = machine(M)
    modes.step(0.0, pad=pad(0.0), system=system(0.0))
    out = modes.step(0.01, pad=pad(0.01, throttle=-1.0, buttons={"assist"}), system=system(0.01))
    assert out.mode is M and out.brake_share == 1.0  # the brake beats the mode chosen in the same tick


# --- ASSIST: per-axis takeover; AUTO: the deadman ---


def test_assist_hands_each_axis_to_the_driver_at_once_and_back_after_the_hold() -> None:
    modes = machine(A)
    modes.step(0.0, pad=pad(0.0), system=system(0.0))
    out = modes.step(0.01, pad=pad(0.01, steer=0.5), system=system(0.01))
    assert (out.steer_source, out.throttle_source) == (Source.DRIVER, Source.SYSTEM)
    assert out.steer_angle_rad == pytest.approx(0.5 * MAX_STEER_RAD) and out.duty == SYSTEM_DUTY
    assert out.mode is A and out.reasons == ("steer_override",)
    # Let go: the driver keeps the axis for override_hold_s, then the system has it back.
    assert modes.step(0.02 + CONFIG.override_hold_s - 0.02, pad=pad(0.5), system=system(0.5)).steer_source is (
        Source.DRIVER
    )
    back = modes.step(0.02 + CONFIG.override_hold_s, pad=pad(0.52), system=system(0.52))
    assert back.steer_source is Source.SYSTEM and back.steer_angle_rad == SYSTEM_STEER_RAD
    # The throttle trigger takes the throttle only.
    out = modes.step(1.0, pad=pad(1.0, throttle=1.0), system=system(1.0))
    assert (out.steer_source, out.throttle_source) == (Source.SYSTEM, Source.DRIVER)
    assert out.duty == pytest.approx(CONFIG.manual_max_duty) and out.reasons == ("throttle_override",)
    # Below the threshold nothing is taken.
    out = modes.step(3.0, pad=pad(3.0, steer=0.1, throttle=0.1), system=system(3.0))
    assert (out.steer_source, out.throttle_source) == (Source.SYSTEM, Source.SYSTEM)


def test_assist_and_auto_are_refused_without_the_systems_command() -> None:
    modes = machine(M)
    modes.step(0.0, pad=pad(0.0), system=None)
    out = modes.step(0.01, pad=pad(0.01, buttons={"assist", "auto"}), system=None)
    assert out.mode is M and out.reasons == ("assist_refused_no_system", "auto_refused_no_system")
    # A system lost while it drives brakes with the steering held and keeps the mode (MANUAL
    # would be a surprise handover at speed); the gate stops the car, and re-engages once the
    # controller is back: a stale controller is not a latched fault.
    modes = machine(U)
    modes.step(0.0, pad=pad(0.0, buttons=BASE), system=system(0.0))
    out = modes.step(0.01, pad=pad(0.01, buttons=BASE), system=system(0.01, steer_rad=math.inf))
    assert out.mode is U and out.events == ("system_lost",)
    assert (out.duty, out.brake_share, out.steer_angle_rad) == (0.0, CONFIG.stop_brake_share, SYSTEM_STEER_RAD)


def test_auto_drives_only_while_the_deadman_is_held() -> None:
    modes = machine(U)
    out = modes.step(0.0, pad=pad(0.0, buttons=BASE), system=system(0.0))
    assert (out.throttle_source, out.duty, out.brake_share) == (Source.SYSTEM, SYSTEM_DUTY, 0.0)
    out = modes.step(0.01, pad=pad(0.01), system=system(0.01))
    assert out.mode is U and out.reasons == ("deadman_released",)
    assert (out.steer_source, out.throttle_source) == (Source.SYSTEM, Source.NONE)
    assert (out.duty, out.brake_share) == (0.0, CONFIG.stop_brake_share)
    out = modes.step(0.02, pad=pad(0.02, buttons=BASE), system=system(0.02))
    assert (out.throttle_source, out.duty) == (Source.SYSTEM, SYSTEM_DUTY)


def test_manual_drive_brake_and_reverse() -> None:
    modes = machine(M)
    modes.step(0.0, pad=pad(0.0), system=None)
    out = modes.step(0.01, pad=pad(0.01, steer=-1.0, throttle=1.0), system=None)
    assert (out.steer_angle_rad, out.duty, out.brake_share) == (-MAX_STEER_RAD, CONFIG.manual_max_duty, 0.0)
    out = modes.step(0.02, pad=pad(0.02, throttle=-0.1), system=None)
    assert (out.duty, out.mode) == (0.0, M) and out.brake_share == pytest.approx(0.1)
    out = modes.step(0.03, pad=pad(0.03, throttle=1.0, buttons={"reverse"}), system=None)
    assert out.duty == -CONFIG.reverse_max_duty


def test_out_of_range_axes_are_a_stop_never_a_clipped_command() -> None:
    modes = machine(M)
    modes.step(0.0, pad=pad(0.0), system=None)
    out = modes.step(0.01, pad=pad(0.01, throttle=1.5), system=None)
    assert out.mode is D and out.events == ("pad_invalid",) and out.duty == 0.0


def test_limits_must_be_finite_and_positive() -> None:
    with pytest.raises(ValueError, match="limits"):
        DriverModes(CONFIG, max_steer_rad=math.nan, max_duty=0.5)


# --- properties: random (also non-finite) inputs never give a command out of limits ---

_AXIS = st.one_of(
    st.floats(-1.0, 1.0),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1.0, -1.0, 0.0]),
)
_TICK = st.tuples(
    st.sampled_from(["ok", "ok", "ok", "none", "disconnected"]),
    _AXIS,
    _AXIS,
    st.frozensets(st.sampled_from(ACTIONS)),
    st.one_of(st.none(), st.tuples(_AXIS, _AXIS)),
    st.booleans(),
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(list(DriveMode)), st.lists(_TICK, min_size=1, max_size=60))
def test_random_inputs_never_give_a_command_out_of_limits(
    start: DriveMode,
    ticks: list[tuple[str, float, float, frozenset[str], tuple[float, float] | None, bool]],
) -> None:
    modes = machine(start)
    previous: frozenset[str] | None = None
    was_armed = modes.armed
    for k, (health, steer, throttle, buttons, command, fault) in enumerate(ticks):
        now_s = k * 0.01
        reading = None if health == "none" else pad(now_s, steer=steer, throttle=throttle, buttons=buttons)
        if health == "disconnected":
            reading = pad(now_s, buttons=buttons, connected=False)
        sys_cmd = None if command is None else system(now_s, *command)
        out = modes.step(now_s, pad=reading, system=sys_cmd, fault_latched=fault)

        values = (out.steer_angle_rad, out.duty, out.brake_share)
        assert all(math.isfinite(v) for v in values)
        assert abs(out.steer_angle_rad) <= MAX_STEER_RAD and abs(out.duty) <= MAX_DUTY
        assert 0.0 <= out.brake_share <= 1.0
        assert out.brake_share == 0.0 or out.duty == 0.0
        assert out.armed is (out.mode in ARMED_MODES)
        if not out.armed:
            assert (out.steer_source, out.throttle_source, out.duty) == (Source.NONE, Source.NONE, 0.0)
            assert out.brake_share > 0.0
        if out.armed and not was_armed:
            # Armed only by a fresh press of the arm button on a healthy pad, with no fault.
            assert health == "ok" and previous is not None and "arm" in buttons - previous and not fault
        ok = health == "ok" and all(math.isfinite(v) and abs(v) <= 1.0 + 1e-6 for v in (steer, throttle))
        previous = buttons if ok else None
        was_armed = out.armed
