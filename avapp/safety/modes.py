"""Driver modes: who commands each axis, whether the car is armed, and the blended command.

A small state machine fed by events, each with a severity (``MODE_SEVERITY``),
pure (time passed in). The modes:

- ``DISARMED``: the car is held (brake, steering held). Every start, restart
  and latched stop ends here, and only the driver's arm press leaves it: the
  car never re-engages by itself after a fault.
- ``MANUAL``: the driver steers and drives with the pad; the safety gate and
  the watchdog behind it still brake automatically.
- ``ASSIST`` (SAE level 2): the system steers and controls speed; a stick or
  trigger past ``takeover_threshold`` takes that axis at once (and keeps it
  ``override_hold_s`` after release); the brake trigger disengages to MANUAL.
- ``AUTO``: the system drives while the deadman button is held; released,
  the car brakes and stays in AUTO; the brake trigger disengages to MANUAL.
- ``ESTOP``: a latched full stop that only an explicit reset clears (to
  DISARMED, so the driver still has to arm).

Pad conventions (``avapp.drivers.base.GamepadState``): ``steer`` +1 is full
left (REP 103: steering angle positive to the left), ``throttle`` 0..1
drives and -1..0 brakes (the brake trigger); buttons by action name
(``ACTIONS``).

``next_mode`` is the transition table; ``DriverModes.step`` derives the
events of one tick from the pad, the system's command and the gate's
latched faults, applies them in a fixed order and blends the command. The
safety gate stays the only producer of actuator commands: this output is one
more command source for it.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

from avapp.configload import Settings, setting
from avapp.messages import FRAME_BASE_LINK, ControlCommand
from avapp.safety.gate import Severity


class DriveMode(Enum):
    DISARMED = "disarmed"
    MANUAL = "manual"
    ASSIST = "assist"
    AUTO = "auto"
    ESTOP = "estop"


ARMED_MODES: frozenset[DriveMode] = frozenset({DriveMode.MANUAL, DriveMode.ASSIST, DriveMode.AUTO})


class ModeEvent(Enum):
    ARM = "arm"  # the arm button pressed (with the sticks neutral, pad healthy, no fault)
    DISARM = "disarm"  # the disarm button pressed
    SELECT_MANUAL = "select_manual"
    SELECT_ASSIST = "select_assist"  # refused while the system's command is missing
    SELECT_AUTO = "select_auto"
    BRAKE = "brake"  # the brake trigger past brake_disengage_threshold
    ESTOP = "estop"  # the e-stop button pressed
    RESET = "reset"  # the reset button pressed: clears an e-stop
    PAD_LOST = "pad_lost"  # disconnected, or no reading within the deadline
    PAD_INVALID = "pad_invalid"  # a non-finite or out-of-range axis
    SYSTEM_LOST = "system_lost"  # the system's command missing or non-finite
    FAULT = "fault"  # the gate holds a latched stop (motor fault, shutdown)


MODE_SEVERITY: dict[ModeEvent, Severity] = {
    ModeEvent.ARM: Severity.INFO,
    ModeEvent.DISARM: Severity.SOFT_STOP,
    ModeEvent.SELECT_MANUAL: Severity.INFO,
    ModeEvent.SELECT_ASSIST: Severity.INFO,
    ModeEvent.SELECT_AUTO: Severity.INFO,
    # The driver's own brake: the command is the driver's, not a stop by the system.
    ModeEvent.BRAKE: Severity.INFO,
    ModeEvent.ESTOP: Severity.IMMEDIATE_STOP,
    ModeEvent.RESET: Severity.INFO,
    ModeEvent.PAD_LOST: Severity.SOFT_STOP,
    ModeEvent.PAD_INVALID: Severity.SOFT_STOP,
    ModeEvent.SYSTEM_LOST: Severity.SOFT_STOP,
    ModeEvent.FAULT: Severity.IMMEDIATE_STOP,
}

# The order events of one tick are applied in: stops first, then the driver's
# requests, the brake last so that it wins over a mode selected in the same tick.
EVENT_ORDER: tuple[ModeEvent, ...] = (
    ModeEvent.ESTOP,
    ModeEvent.FAULT,
    ModeEvent.PAD_LOST,
    ModeEvent.PAD_INVALID,
    ModeEvent.SYSTEM_LOST,
    ModeEvent.RESET,
    ModeEvent.DISARM,
    ModeEvent.ARM,
    ModeEvent.SELECT_MANUAL,
    ModeEvent.SELECT_ASSIST,
    ModeEvent.SELECT_AUTO,
    ModeEvent.BRAKE,
)
assert set(EVENT_ORDER) == set(ModeEvent) == set(MODE_SEVERITY)

# Pad actions (button names a mapping binds, see avapp.drivers.gamepad).
ACTIONS: tuple[str, ...] = ("arm", "disarm", "estop", "reset", "deadman", "manual", "assist", "auto", "reverse")
_SELECT = {"manual": ModeEvent.SELECT_MANUAL, "assist": ModeEvent.SELECT_ASSIST, "auto": ModeEvent.SELECT_AUTO}


def next_mode(mode: DriveMode, event: ModeEvent) -> DriveMode:
    """The transition table, pure so that tests can walk every mode x event."""
    if event is ModeEvent.ESTOP:
        return DriveMode.ESTOP
    if mode is DriveMode.ESTOP:
        return DriveMode.DISARMED if event is ModeEvent.RESET else DriveMode.ESTOP
    if event in (ModeEvent.FAULT, ModeEvent.PAD_LOST, ModeEvent.PAD_INVALID, ModeEvent.DISARM):
        return DriveMode.DISARMED
    if mode is DriveMode.DISARMED:
        return DriveMode.MANUAL if event is ModeEvent.ARM else DriveMode.DISARMED
    # Armed from here on.
    if event is ModeEvent.SYSTEM_LOST:
        # A stale or non-finite controller is not a latched fault: the gate
        # stops the car on it and re-engages once the controller is back.
        return mode
    if event in (ModeEvent.BRAKE, ModeEvent.SELECT_MANUAL):
        return DriveMode.MANUAL
    if event is ModeEvent.SELECT_ASSIST:
        return DriveMode.ASSIST
    if event is ModeEvent.SELECT_AUTO:
        return DriveMode.AUTO
    return mode  # ARM, RESET: nothing to do while armed


class Source(Enum):
    """Who commands an axis."""

    NONE = "none"  # nobody: the axis is held (steering) or braking (throttle)
    DRIVER = "driver"
    SYSTEM = "system"


class PadReading(Protocol):
    """What the modes read of a pad: ``GamepadState`` and the ``gamepad`` topic's message both fit."""

    @property
    def steer(self) -> float: ...

    @property
    def throttle(self) -> float: ...

    @property
    def buttons(self) -> Collection[str]: ...

    @property
    def connected(self) -> bool: ...


@dataclass(frozen=True, kw_only=True)
class ModesConfig(Settings):
    takeover_threshold: float = setting(
        0.15, unit="1", above=0.0, below=1.0, help="in ASSIST a stick or trigger past this takes that axis at once"
    )
    override_hold_s: float = setting(
        0.5, unit="s", min=0.0, max=5.0, help="an axis taken over stays with the driver this long after release"
    )
    brake_disengage_threshold: float = setting(
        0.2, unit="1", above=0.0, below=1.0, help="the brake trigger past this leaves ASSIST and AUTO for MANUAL"
    )
    arm_neutral_max: float = setting(
        0.1, unit="1", min=0.0, below=1.0, help="arming is refused unless throttle and brake are within this of rest"
    )
    manual_max_duty: float = setting(
        0.3, unit="1", above=0.0, max=1.0, help="duty at full throttle in MANUAL (the gate clips to safety.max_duty)"
    )
    reverse_max_duty: float = setting(
        0.15, unit="1", min=0.0, max=1.0, help="duty at full throttle with the reverse button held (MANUAL)"
    )
    stop_brake_share: float = setting(
        0.3, unit="1", above=0.0, max=1.0, help="brake share (of the max brake current) while disarmed or deadman-off"
    )
    estop_brake_share: float = setting(1.0, unit="1", above=0.0, max=1.0, help="brake share in ESTOP")


@dataclass(frozen=True, slots=True)
class ModeOutput:
    """One tick of the driver modes: the ``drive_mode`` topic.

    ``steer_angle_rad``/``duty``/``brake_share`` is the blended command,
    within the limits (``brake_share`` > 0 means the motor brakes, ``duty`` is
    then 0). ``events`` are the events applied this tick, ``reasons`` why the
    command is what it is (overrides, refusals, the deadman).
    """

    stamp_s: float
    mode: DriveMode
    armed: bool
    steer_source: Source
    throttle_source: Source
    steer_angle_rad: float
    duty: float
    brake_share: float
    events: tuple[str, ...] = ()
    reasons: tuple[str, ...] = ()
    frame_id: str = FRAME_BASE_LINK


# A pad axis beyond 1 by more than rounding is a broken reading, not a strong push.
_AXIS_TOLERANCE = 1e-6


def _clip(value: float, limit: float) -> float:
    """``value`` within +-``limit``; a non-finite value is 0 (the safe value)."""
    if not math.isfinite(value):
        return 0.0
    return min(limit, max(-limit, value))


class DriverModes:
    """The mode machine with its memory: previous buttons (for presses), override timers, held steering.

    ``step`` is the whole interface: one call per tick with what holds now.
    """

    def __init__(
        self,
        config: ModesConfig,
        *,
        max_steer_rad: float,
        max_duty: float,
        initial_mode: DriveMode = DriveMode.DISARMED,
    ) -> None:
        if not (math.isfinite(max_steer_rad) and max_steer_rad > 0 and math.isfinite(max_duty) and max_duty > 0):
            raise ValueError(f"limits must be finite and > 0, got {max_steer_rad=}, {max_duty=}")
        self.config = config
        self.max_steer_rad = max_steer_rad
        self.max_duty = max_duty
        self.mode = initial_mode
        # None until a healthy reading is seen (and again after a loss): the
        # buttons held then are not presses, so a held arm button never arms.
        self._previous_buttons: frozenset[str] | None = None
        self._steer_override_until_s = -math.inf
        self._throttle_override_until_s = -math.inf
        self._held_steer_rad = 0.0

    @property
    def armed(self) -> bool:
        return self.mode in ARMED_MODES

    def step(
        self,
        now_s: float,
        *,
        pad: PadReading | None,
        system: ControlCommand | None,
        fault_latched: bool = False,
    ) -> ModeOutput:
        """One tick. ``pad`` is None when stale; ``system`` None when the controller's command is stale."""
        config = self.config
        events: set[ModeEvent] = set()
        reasons: set[str] = set()

        steer = throttle = 0.0
        buttons: frozenset[str] = frozenset()
        pad_ok = False
        if pad is None or not pad.connected:
            events.add(ModeEvent.PAD_LOST)
        elif not all(math.isfinite(v) and abs(v) <= 1.0 + _AXIS_TOLERANCE for v in (pad.steer, pad.throttle)):
            events.add(ModeEvent.PAD_INVALID)
        else:
            pad_ok = True
            steer = min(1.0, max(-1.0, pad.steer))
            throttle = min(1.0, max(-1.0, pad.throttle))
            buttons = frozenset(pad.buttons)

        system_ok = system is not None and math.isfinite(system.steer_angle_rad) and math.isfinite(system.duty)
        # Only where the system drives: driving in MANUAL needs no controller,
        # and a standing loss must not block arming.
        if not system_ok and self.mode in (DriveMode.ASSIST, DriveMode.AUTO):
            events.add(ModeEvent.SYSTEM_LOST)
        if fault_latched:
            events.add(ModeEvent.FAULT)

        pressed: frozenset[str] = frozenset()
        if pad_ok:
            if self._previous_buttons is not None:
                pressed = buttons - self._previous_buttons
            self._previous_buttons = buttons
        else:
            self._previous_buttons = None

        if "estop" in pressed:
            events.add(ModeEvent.ESTOP)
        if "reset" in pressed:
            events.add(ModeEvent.RESET)
        if "disarm" in pressed:
            events.add(ModeEvent.DISARM)
        if "arm" in pressed:
            if fault_latched:
                reasons.add("arm_refused_fault")
            elif abs(throttle) > config.arm_neutral_max:
                reasons.add("arm_refused_throttle")
            else:
                events.add(ModeEvent.ARM)
        for action, event in _SELECT.items():
            if action in pressed:
                if event is not ModeEvent.SELECT_MANUAL and not system_ok:
                    reasons.add(f"{action}_refused_no_system")
                else:
                    events.add(event)
        if pad_ok and throttle < -config.brake_disengage_threshold:
            events.add(ModeEvent.BRAKE)

        # No arming or mode change in a tick with a stop, nor in the tick of a reset:
        # leaving a stop takes a press of its own.
        applied: list[ModeEvent] = []
        before = self.mode
        # Most ticks have no event: nothing to order or apply.
        stopped_now = bool(events) and any(MODE_SEVERITY[e] >= Severity.SOFT_STOP for e in events)
        for event in EVENT_ORDER if events else ():
            if event not in events:
                continue
            if event is ModeEvent.ARM and (stopped_now or ModeEvent.RESET in events):
                continue
            if event in (ModeEvent.SELECT_ASSIST, ModeEvent.SELECT_AUTO, ModeEvent.SELECT_MANUAL) and stopped_now:
                continue
            self.mode = next_mode(self.mode, event)
            applied.append(event)
        if self.mode is not before:
            self._steer_override_until_s = self._throttle_override_until_s = -math.inf

        return self._blend(now_s, steer, throttle, buttons, system if system_ok else None, applied, reasons)

    def _blend(
        self,
        now_s: float,
        steer: float,
        throttle: float,
        buttons: frozenset[str],
        system: ControlCommand | None,
        applied: list[ModeEvent],
        reasons: set[str],
    ) -> ModeOutput:
        config = self.config
        mode = self.mode
        driver_steer_rad = steer * self.max_steer_rad
        if throttle >= 0.0:
            driver_brake = 0.0
            share = -config.reverse_max_duty if "reverse" in buttons else config.manual_max_duty
            driver_duty = throttle * share
        else:
            driver_duty, driver_brake = 0.0, -throttle
        system_steer_rad = system.steer_angle_rad if system is not None else self._held_steer_rad
        system_duty = system.duty if system is not None else 0.0

        steer_source = throttle_source = Source.NONE
        steer_rad, duty, brake = self._held_steer_rad, 0.0, config.stop_brake_share
        if mode is DriveMode.ESTOP:
            brake = config.estop_brake_share
        elif mode is DriveMode.MANUAL:
            steer_source = throttle_source = Source.DRIVER
            steer_rad, duty, brake = driver_steer_rad, driver_duty, driver_brake
        elif mode is DriveMode.ASSIST:
            if abs(steer) > config.takeover_threshold:
                self._steer_override_until_s = now_s + config.override_hold_s
            if throttle > config.takeover_threshold:
                self._throttle_override_until_s = now_s + config.override_hold_s
            if now_s < self._steer_override_until_s:
                steer_source, steer_rad = Source.DRIVER, driver_steer_rad
                reasons.add("steer_override")
            else:
                steer_source, steer_rad = Source.SYSTEM, system_steer_rad
            if now_s < self._throttle_override_until_s:
                throttle_source, duty, brake = Source.DRIVER, driver_duty, driver_brake
                reasons.add("throttle_override")
            else:
                throttle_source, duty, brake = Source.SYSTEM, system_duty, 0.0
        elif mode is DriveMode.AUTO:
            steer_source, steer_rad = Source.SYSTEM, system_steer_rad
            if "deadman" in buttons:
                throttle_source, duty, brake = Source.SYSTEM, system_duty, 0.0
            else:
                reasons.add("deadman_released")
        if system is None and throttle_source is Source.SYSTEM:
            # The controller is gone: brake, steering held; the gate stops on it too.
            duty, brake = 0.0, config.stop_brake_share
            reasons.add("system_lost")

        # The boundary: within the limits whatever came in; a brake never drives.
        steer_rad = _clip(steer_rad, self.max_steer_rad)
        brake = min(1.0, max(0.0, brake)) if math.isfinite(brake) else config.stop_brake_share
        duty = 0.0 if brake > 0.0 else _clip(duty, self.max_duty)
        if steer_source is not Source.NONE:
            self._held_steer_rad = steer_rad
        return ModeOutput(
            stamp_s=now_s,
            mode=mode,
            armed=mode in ARMED_MODES,
            steer_source=steer_source,
            throttle_source=throttle_source,
            steer_angle_rad=steer_rad,
            duty=duty,
            brake_share=brake,
            events=tuple(e.value for e in applied),
            reasons=tuple(sorted(reasons)),
        )
