"""The safety gate: the only path from the controller to the actuators.

A small state machine fed by events, each with a severity (the table
``SEVERITY``). Every tick the gate:

1. collects the events that hold now (stale inputs, non-finite commands,
   motor faults, shutdown) plus the latched ones;
2. moves its state: any stop event -> STOPPING (STOPPED once the car is
   still); ENGAGED again only after ``recover_after_s`` without stop events,
   and never while a latched event (motor fault, shutdown) stands;
3. sanitizes what goes out: limits clipped, non-finite values zeroed, and in
   a stop the motor brakes.

Every veto carries its reason codes in ``ActuatorCommand.reasons``. The
collision-avoidance watchdog adds its events to this same table.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import TYPE_CHECKING, Any

from avapp.configload import Settings, setting
from avapp.messages import (
    ActuatorCommand,
    ActuatorStatus,
    AppEvent,
    CollisionVerdict,
    ControlCommand,
    GateState,
    MotorTelemetry,
    VehicleState,
)
from avapp.pipeline.odometry import speed_from_erpm
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import (
    ACTUATOR_COMMAND,
    ACTUATOR_STATUS,
    COLLISION_VERDICT,
    CONTROL_COMMAND,
    EVENTS,
    MOTOR_TELEMETRY,
    VEHICLE_STATE,
    TopicSpec,
)

if TYPE_CHECKING:
    from avapp.safety.liveness import LoopGuard
    from avapp.safety.modes import ModeOutput


class Severity(IntEnum):
    INFO = 0
    SOFT_STOP = 1  # brake gently, keep the last sane steering
    IMMEDIATE_STOP = 2  # full brake, steering neutral


class Reason(Enum):
    CONTROL_STALE = "control_stale"
    STATE_STALE = "state_stale"
    TELEMETRY_STALE = "telemetry_stale"
    NON_FINITE_COMMAND = "non_finite_command"
    NON_FINITE_TELEMETRY = "non_finite_telemetry"
    # A command no motor or servo can carry out (|duty| > 1, a wheel angle past 90 deg): a broken
    # controller, stopped rather than clipped into something that looks sane.
    COMMAND_OUT_OF_RANGE = "command_out_of_range"
    MOTOR_FAULT = "motor_fault"
    SHUTDOWN = "shutdown"
    STEER_LIMITED = "steer_limited"
    DUTY_LIMITED = "duty_limited"
    DISARMED = "disarmed"  # the driver has not armed the car (start, restart, after a stop)
    MODE_STALE = "mode_stale"  # the driver modes' output is missing
    SERVO_FAULT = "servo_fault"  # the last steering command did not reach the servo
    MOTOR_WRITE_FAULT = "motor_write_fault"  # the last motor command did not reach the motor controller
    STATE_FROZEN = "state_frozen"  # the estimate stands still while the wheels say the car moves
    STATE_JUMP = "state_jump"  # the estimate moved much farther than the wheels say
    OVERSPEED = "overspeed"  # far beyond the course's top speed: a runaway, not a regulation error
    REVERSE_BLOCKED = "reverse_blocked"  # a reverse command while rolling forward (or the other way): braked
    ACCEL_LIMITED = "accel_limited"  # the duty rises no faster than max_duty_rise_per_s (no wheelspin)
    # The collision watchdog's verdict (avapp.safety.watchdog): limits applied while engaged.
    COLLISION_BRAKE = "collision_brake"  # the stop zone reaches an obstacle: brake, steering as asked
    COLLISION_LIMITED = "collision_limited"  # the duty is capped to the speed the free distance allows
    COLLISION_STEER = "collision_steer"  # the steering is held off a path into the stop zone
    TOP_SPEED_LIMITED = "top_speed_limited"
    LATERAL_ACCEL_LIMITED = "lateral_accel_limited"
    POSE_UNKNOWN = "pose_unknown"  # the watchdog cannot place the mapped obstacles: no motion
    DEGRADED_LIMITED = "degraded_limited"  # a degraded mode's speed cap (a camera or the cones lost)
    WATCHDOG_STALE = "watchdog_stale"  # no verdict on this command: nothing is judged, stop
    LOOP_STALLED = "loop_stalled"  # the loop guard braked from outside a stalled event loop
    LOW_BATTERY = "low_battery"  # the VESC reports under-voltage (fault code 2): a battery swap
    OVER_TEMPERATURE = "over_temperature"  # the VESC's FETs or motor too hot (fault codes 5, 6)


SEVERITY: dict[Reason, Severity] = {
    Reason.CONTROL_STALE: Severity.SOFT_STOP,
    Reason.STATE_STALE: Severity.SOFT_STOP,
    Reason.TELEMETRY_STALE: Severity.SOFT_STOP,
    Reason.NON_FINITE_COMMAND: Severity.IMMEDIATE_STOP,
    Reason.COMMAND_OUT_OF_RANGE: Severity.IMMEDIATE_STOP,
    # The gate's own speed comes from the ERPM: without it, it cannot tell a stopped car.
    Reason.NON_FINITE_TELEMETRY: Severity.IMMEDIATE_STOP,
    Reason.MOTOR_FAULT: Severity.IMMEDIATE_STOP,
    Reason.SHUTDOWN: Severity.IMMEDIATE_STOP,
    Reason.STEER_LIMITED: Severity.INFO,
    Reason.DUTY_LIMITED: Severity.INFO,
    Reason.DISARMED: Severity.SOFT_STOP,
    Reason.MODE_STALE: Severity.SOFT_STOP,
    # The steering is stuck where it was: the only safe thing is to brake straight.
    Reason.SERVO_FAULT: Severity.IMMEDIATE_STOP,
    Reason.MOTOR_WRITE_FAULT: Severity.IMMEDIATE_STOP,
    Reason.STATE_FROZEN: Severity.IMMEDIATE_STOP,
    Reason.STATE_JUMP: Severity.IMMEDIATE_STOP,
    Reason.OVERSPEED: Severity.SOFT_STOP,
    Reason.REVERSE_BLOCKED: Severity.INFO,
    Reason.ACCEL_LIMITED: Severity.INFO,
    # The watchdog's limits shape the command without leaving ENGAGED: steering
    # or reversing away stays possible, so the car is never stuck in a stop.
    Reason.COLLISION_BRAKE: Severity.INFO,
    Reason.COLLISION_LIMITED: Severity.INFO,
    Reason.COLLISION_STEER: Severity.INFO,
    Reason.TOP_SPEED_LIMITED: Severity.INFO,
    Reason.LATERAL_ACCEL_LIMITED: Severity.INFO,
    Reason.POSE_UNKNOWN: Severity.INFO,
    Reason.DEGRADED_LIMITED: Severity.INFO,
    Reason.WATCHDOG_STALE: Severity.SOFT_STOP,
    Reason.LOOP_STALLED: Severity.IMMEDIATE_STOP,
    # The motor still works: brake gently, steering held, and stay stopped.
    Reason.LOW_BATTERY: Severity.SOFT_STOP,
    Reason.OVER_TEMPERATURE: Severity.SOFT_STOP,
}

# The VESC's fault codes that are limits rather than faults of the controller (vesc-protocol.md).
FAULT_REASONS: dict[int, Reason] = {2: Reason.LOW_BATTERY, 5: Reason.OVER_TEMPERATURE, 6: Reason.OVER_TEMPERATURE}

# The watchdog's reasons that change what is sent (the others only explain it).
VETOES: frozenset[Reason] = frozenset(
    {
        Reason.COLLISION_BRAKE,
        Reason.COLLISION_LIMITED,
        Reason.COLLISION_STEER,
        Reason.POSE_UNKNOWN,
        Reason.DEGRADED_LIMITED,
    }
)

# Events that stay until the process restarts: a faulted motor controller or a
# shutdown must not be driven again by a recovered input.
LATCHED: frozenset[Reason] = frozenset({Reason.MOTOR_FAULT, Reason.SHUTDOWN, Reason.LOW_BATTERY})
# Immediate stops that keep the last sane steering (the others centre it: the steering is suspect).
HOLD_STEERING: frozenset[Reason] = frozenset({Reason.SHUTDOWN, Reason.LOOP_STALLED})
# Stops after which the driver must arm again (avapp.safety.modes): the latched ones, a stalled loop, a
# lost link to the motor controller or the servo (it may come back: the car waits for the driver), heat.
DISARMING: frozenset[Reason] = LATCHED | {
    Reason.LOOP_STALLED,
    Reason.MOTOR_WRITE_FAULT,
    Reason.SERVO_FAULT,
    Reason.OVER_TEMPERATURE,
}


# A command that is nonsense, not merely beyond a limit: nothing of it is sent.
BAD_COMMAND: frozenset[Reason] = frozenset({Reason.NON_FINITE_COMMAND, Reason.COMMAND_OUT_OF_RANGE})
# Beyond these no device can act: a duty cycle is a fraction, a road wheel turns less than a right angle.
MAX_COMMAND_DUTY = 1.0
MAX_COMMAND_STEER_RAD = math.pi / 2


def command_fault(command: ControlCommand) -> Reason | None:
    """Why the controller's ``command`` is nonsense (non-finite, out of any device's range), else None."""
    steer_rad, duty = command.steer_angle_rad, command.duty
    if not (math.isfinite(steer_rad) and math.isfinite(duty)):
        return Reason.NON_FINITE_COMMAND
    if abs(duty) > MAX_COMMAND_DUTY or abs(steer_rad) > MAX_COMMAND_STEER_RAD:
        return Reason.COMMAND_OUT_OF_RANGE
    return None


@dataclass(frozen=True, kw_only=True)
class SafetyConfig(Settings):
    max_duty: float = setting(0.8, unit="1", above=0.0, max=1.0, help="largest duty cycle ever sent to the motor")
    soft_brake_share: float = setting(
        0.3, unit="1", above=0.0, max=1.0, help="share of the vehicle's max brake current used for a soft stop"
    )
    hard_brake_share: float = setting(1.0, unit="1", above=0.0, max=1.0, help="share used for an immediate stop")
    collision_brake_share: float = setting(
        0.3,
        unit="1",
        above=0.0,
        max=1.0,
        help="share used in the watchdog's stop zone: the floor's grip stops the r2g about as fast from 6 A as from 20,"
        " with the wheels still turning (steering works, the ERPM tells the speed)",
    )
    recover_after_s: float = setting(
        0.5, unit="s", min=0.0, help="inputs must be healthy this long before the gate re-engages"
    )
    stopped_speed_mps: float = setting(0.05, unit="m/s", above=0.0, help="below this the car counts as stopped")
    overspeed_factor: float = setting(
        1.5, unit="1", above=1.0, help="speed (from the ERPM) beyond factor x top speed + margin is a runaway: stop"
    )
    overspeed_margin_mps: float = setting(0.5, unit="m/s", min=0.0, help="the margin of the runaway speed")
    plausibility_window_s: float = setting(
        0.12, unit="s", above=0.0, help="the estimate's displacement is judged against the wheels' over this window"
    )
    plausibility_min_distance_m: float = setting(
        0.12, unit="m", above=0.0, help="judged only once the wheels say the car rolled this far in the window"
    )
    max_duty_rise_per_s: float = setting(
        1.0,
        unit="1/s",
        above=0.0,
        help="the duty grows no faster than this (a full-throttle launch spins the wheels; the controller ramps at"
        " a quarter of it)",
    )
    stop_brake_s: float = setting(
        3.0,
        unit="s",
        min=0.0,
        help="a stop (a signal, a crash) brakes to standstill with the steering held, at most this long, before the"
        " devices are released (within the service's TimeoutStopSec); 0: release at once",
    )
    require_arming: bool = setting(
        True,
        help="commands come through the driver modes (drive_mode): nothing moves until the driver arms the car;"
        " false: the controller's command directly (controller-level tests)",
    )


def next_state(
    state: GateState,
    severity: Severity,
    *,
    moving: bool,
    calm_for_s: float,
    recover_after_s: float,
    latched: bool,
) -> GateState:
    """The transition function, pure so that tests can walk every state x event."""
    if severity >= Severity.SOFT_STOP or latched:
        return GateState.STOPPING if moving else GateState.STOPPED
    if state is GateState.ENGAGED or calm_for_s >= recover_after_s:
        return GateState.ENGAGED
    return GateState.STOPPING if moving else GateState.STOPPED


class SafetyGate(Node):
    """Sanitizes controller commands and stops the car on stop events.

    As a node it reads the controller's command, the liveness of the state
    estimate and the motor telemetry from their topics, and publishes what
    it sends (the actuation node writes it to the devices) plus an event on
    every change of state or reasons.
    """

    name = "safety_gate"
    inputs: tuple[TopicSpec[Any], ...] = (CONTROL_COMMAND, VEHICLE_STATE, MOTOR_TELEMETRY)
    # Whether the last command reached the devices (the actuation node runs after the gate).
    feedback = (ACTUATOR_STATUS,)
    outputs = (ACTUATOR_COMMAND, EVENTS)
    assert ACTUATOR_COMMAND.rate_hz is not None
    trigger = Rate(ACTUATOR_COMMAND.rate_hz)

    def __init__(
        self,
        config: SafetyConfig,
        *,
        max_steer_rad: float,
        max_brake_current_a: float,
        erpm_per_mps: float = 1.0,
        arming: bool = False,
        top_speed_mps: float = math.inf,
        watchdog: bool = False,
        guard: LoopGuard | None = None,
    ) -> None:
        self.config = config
        self.max_speed_mps = config.overspeed_factor * top_speed_mps + config.overspeed_margin_mps
        self.plausibility = PosePlausibility(config.plausibility_window_s, config.plausibility_min_distance_m)
        # With arming, the command source is the driver modes' blended command
        # (avapp.safety.modes): the driver arms, and takes over any axis.
        self.arming = arming
        if arming:
            from avapp.safety.modes_node import DRIVE_MODE

            self.drive_mode: TopicSpec[Any] | None = DRIVE_MODE
            self.inputs = (DRIVE_MODE, CONTROL_COMMAND, VEHICLE_STATE, MOTOR_TELEMETRY)
        else:
            self.drive_mode = None
        # With the collision watchdog, every command needs its fresh verdict.
        self.watchdog = watchdog
        # The loop guard brakes from outside the loop when the gate stops ticking (avapp.safety.liveness).
        self.guard = guard
        if watchdog:
            self.inputs = (*self.inputs, COLLISION_VERDICT)
        self.max_steer_rad = max_steer_rad
        self.max_brake_current_a = max_brake_current_a
        self.erpm_per_mps = erpm_per_mps
        self.state = GateState.STOPPED
        self.latched: set[Reason] = set()
        self._last_stop_s = -math.inf
        self._held_steer_rad = 0.0
        self._last_key: tuple[GateState, tuple[str, ...]] | None = None
        self._last_duty = 0.0
        self._last_duty_s: float | None = None

    def request_shutdown(self) -> None:
        self.latched.add(Reason.SHUTDOWN)

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        telemetry = inputs.fresh(MOTOR_TELEMETRY)
        # Speed from the motor controller, independent of the estimator, so
        # that one failing source does not blind the gate.
        speed_mps = speed_from_erpm(telemetry.erpm, self.erpm_per_mps) if telemetry else math.nan
        extra = self.input_events(inputs.fresh(VEHICLE_STATE), inputs.latest(ACTUATOR_STATUS), speed_mps, now_s)
        verdict = inputs.fresh(COLLISION_VERDICT) if self.watchdog else None
        if self.guard is not None:
            self.guard.beat(now_s)
            if self.guard.take_fired() is not None:
                extra = extra | {Reason.LOOP_STALLED}
        if self.drive_mode is not None:
            command = self.judge_mode(
                inputs.fresh(self.drive_mode),
                inputs.fresh(CONTROL_COMMAND),
                state_fresh=inputs.alive(VEHICLE_STATE),
                telemetry=telemetry,
                speed_mps=speed_mps,
                now_s=now_s,
                extra=extra,
                verdict=verdict,
            )
        else:
            command = self.judge(
                inputs.fresh(CONTROL_COMMAND),
                state_fresh=inputs.alive(VEHICLE_STATE),
                telemetry=telemetry,
                speed_mps=speed_mps,
                now_s=now_s,
                extra=extra,
                verdict=verdict,
            )
        out: dict[TopicSpec[Any], Any] = {ACTUATOR_COMMAND: command}
        key = (command.gate_state, command.reasons)
        if key != self._last_key:
            self._last_key = key
            detail = command.gate_state.value + (f": {', '.join(command.reasons)}" if command.reasons else "")
            out[EVENTS] = AppEvent(now_s, "gate", self.name, detail)
        return out

    def input_events(
        self, state: VehicleState | None, status: ActuatorStatus | None, speed_mps: float, now_s: float
    ) -> frozenset[Reason]:
        """Stop events from the inputs' plausibility: failed writes, an estimate at odds with the wheels, a runaway."""
        events: set[Reason] = set()
        if status is not None:
            if not status.servo_ok:
                events.add(Reason.SERVO_FAULT)
            if not status.motor_ok:
                events.add(Reason.MOTOR_WRITE_FAULT)
        if state is not None:
            verdict = self.plausibility.step(state, speed_mps, now_s)
            if verdict is not None:
                events.add(verdict)
        if math.isfinite(speed_mps) and abs(speed_mps) > self.max_speed_mps:
            events.add(Reason.OVERSPEED)
        return frozenset(events)

    def judge_mode(
        self,
        mode: ModeOutput | None,
        system: ControlCommand | None,
        *,
        state_fresh: bool,
        telemetry: MotorTelemetry | None,
        speed_mps: float,
        now_s: float,
        extra: frozenset[Reason] = frozenset(),
        verdict: CollisionVerdict | None = None,
    ) -> ActuatorCommand:
        """One gate tick on the driver modes' command; ``system`` is the controller's (None when stale).

        Disarmed or missing modes hold the car. The controller's command is
        judged only while it commands an axis (ASSIST, AUTO): a driver in
        MANUAL is not stopped by a controller it does not use.
        """
        from avapp.safety.modes import Source

        events: set[Reason] = set()
        request: tuple[float, float, float] | None = None
        if mode is None:
            events.add(Reason.MODE_STALE)
        elif not mode.armed:
            events.add(Reason.DISARMED)
        else:
            request = (mode.steer_angle_rad, mode.duty, mode.brake_share)
            if Source.SYSTEM in (mode.steer_source, mode.throttle_source):
                if system is None:
                    events.add(Reason.CONTROL_STALE)
                elif (reason := command_fault(system)) is not None:
                    events.add(reason)
        if request is not None and not all(math.isfinite(v) for v in request):
            events.add(Reason.NON_FINITE_COMMAND)
        return self._decide(
            events | extra,
            request,
            state_fresh=state_fresh,
            telemetry=telemetry,
            speed_mps=speed_mps,
            now_s=now_s,
            verdict=verdict,
        )

    def judge(
        self,
        command: ControlCommand | None,
        *,
        state_fresh: bool,
        telemetry: MotorTelemetry | None,
        speed_mps: float,
        now_s: float,
        extra: frozenset[Reason] = frozenset(),
        verdict: CollisionVerdict | None = None,
    ) -> ActuatorCommand:
        """One gate tick. ``command``/``telemetry`` are None when stale; ``extra``: events of ``input_events``."""
        events: set[Reason] = set()
        request: tuple[float, float, float] | None = None
        if command is None:
            events.add(Reason.CONTROL_STALE)
        elif (reason := command_fault(command)) is not None:
            events.add(reason)
        else:
            request = (command.steer_angle_rad, command.duty, 0.0)
        return self._decide(
            events | extra,
            request,
            state_fresh=state_fresh,
            telemetry=telemetry,
            speed_mps=speed_mps,
            now_s=now_s,
            verdict=verdict,
        )

    def _decide(
        self,
        events: set[Reason],
        request: tuple[float, float, float] | None,
        *,
        state_fresh: bool,
        telemetry: MotorTelemetry | None,
        speed_mps: float,
        now_s: float,
        verdict: CollisionVerdict | None = None,
    ) -> ActuatorCommand:
        """The events of the inputs, the state machine, and what goes out. ``request``: steer, duty, brake share."""
        if not state_fresh:
            events.add(Reason.STATE_STALE)
        if telemetry is None:
            events.add(Reason.TELEMETRY_STALE)
        elif telemetry.fault_code != 0:
            events.add(FAULT_REASONS.get(telemetry.fault_code, Reason.MOTOR_FAULT))
        elif not (math.isfinite(telemetry.erpm) and math.isfinite(telemetry.duty)):
            events.add(Reason.NON_FINITE_TELEMETRY)
        self.latched |= events & LATCHED
        events |= self.latched

        steer_rad = 0.0
        duty = 0.0
        brake_share = 0.0
        if request is not None and events.isdisjoint(BAD_COMMAND):
            steer_rad, duty, brake_share = request
            brake_share = min(max(brake_share, 0.0), 1.0)
            if abs(steer_rad) > self.max_steer_rad:
                events.add(Reason.STEER_LIMITED)
                steer_rad = math.copysign(self.max_steer_rad, steer_rad)
            if abs(duty) > self.config.max_duty:
                events.add(Reason.DUTY_LIMITED)
                duty = math.copysign(self.config.max_duty, duty)
            stopped = self.config.stopped_speed_mps
            if brake_share == 0.0 and ((duty < 0.0 and speed_mps > stopped) or (duty > 0.0 and speed_mps < -stopped)):
                # Reversing only from standstill: a reverse command while rolling brakes.
                events.add(Reason.REVERSE_BLOCKED)
                duty, brake_share = 0.0, self.config.soft_brake_share
        if self._last_duty_s is not None and duty != 0.0:
            # The duty may fall at once but rises at a bounded rate.
            step = self.config.max_duty_rise_per_s * max(now_s - self._last_duty_s, 0.0)
            last = self._last_duty if self._last_duty * duty > 0.0 else 0.0
            if abs(duty) > abs(last) + step + 1e-12:
                events.add(Reason.ACCEL_LIMITED)
                duty = math.copysign(abs(last) + step, duty)
        collision_brake = False
        if self.watchdog:
            if verdict is None:
                events.add(Reason.WATCHDOG_STALE)
            elif request is not None:
                events.update(Reason(code) for code in verdict.reasons)
                steer_rad = max(-verdict.steer_limit_rad, min(verdict.steer_limit_rad, steer_rad))
                if math.isfinite(verdict.steer_override_rad):
                    steer_rad = verdict.steer_override_rad
                collision_brake = verdict.brake and brake_share == 0.0
                if abs(duty) > verdict.duty_limit:
                    duty = math.copysign(verdict.duty_limit, duty)

        severity = max((SEVERITY[e] for e in events), default=Severity.INFO)
        if severity >= Severity.SOFT_STOP:
            self._last_stop_s = now_s
        # "not <" so that an unknown (NaN) speed counts as moving: keep braking.
        self.state = next_state(
            self.state,
            severity,
            moving=not abs(speed_mps) < self.config.stopped_speed_mps,
            calm_for_s=now_s - self._last_stop_s,
            recover_after_s=self.config.recover_after_s,
            latched=bool(self.latched),
        )
        reasons = tuple(sorted(e.value for e in events))
        self._last_duty_s = now_s
        sent = self.state is GateState.ENGAGED and not collision_brake and brake_share == 0.0
        self._last_duty = duty if sent else 0.0
        if self.state is GateState.ENGAGED:
            self._held_steer_rad = steer_rad
            if collision_brake:  # the watchdog's stop zone: brake hard, steering as asked (it may steer away)
                brake_a = self.config.collision_brake_share * self.max_brake_current_a
                return ActuatorCommand(now_s, steer_rad, 0.0, brake_a, self.state, reasons)
            if brake_share > 0.0:  # the driver's brake (or a released deadman): brake, steering as asked
                return ActuatorCommand(
                    now_s, steer_rad, 0.0, brake_share * self.max_brake_current_a, self.state, reasons
                )
            return ActuatorCommand(now_s, steer_rad, duty, 0.0, self.state, reasons)
        if severity >= Severity.IMMEDIATE_STOP:
            brake_a, steer_out = self.config.hard_brake_share * self.max_brake_current_a, 0.0
            if all(SEVERITY[e] < Severity.IMMEDIATE_STOP or e in HOLD_STEERING for e in events):
                # A shutdown brakes on the path the car was on, as hard as the wheels keep turning.
                steer_out = self._held_steer_rad
                brake_a = self.config.collision_brake_share * self.max_brake_current_a
        else:
            brake_a = self.config.soft_brake_share * self.max_brake_current_a
            steer_out = self._held_steer_rad
        return ActuatorCommand(now_s, steer_out, 0.0, brake_a, self.state, reasons)


class PosePlausibility:
    """The estimate's displacement against the distance the wheels (ERPM) say the car rolled.

    Every tick, over the last ``window_s``, once the wheels rolled at least
    ``min_distance_m``: an estimate that moved less than a third of it is
    frozen (fresh stamps, the same pose; the gate's duty rise limit keeps a
    full-throttle launch from spinning the wheels that much), one that moved more than twice it
    plus 0.2 m jumped. Slip makes the wheels overstate the distance, hence
    the wide bounds; the estimate's own latency shifts its window by a few
    tens of ms, which they also cover. A frozen estimate is told within
    two thirds of the window.
    """

    def __init__(self, window_s: float, min_distance_m: float) -> None:
        self.window_s = window_s
        self.min_distance_m = min_distance_m
        # (time, x, y, distance rolled since the first sample), oldest first.
        self._samples: deque[tuple[float, float, float, float]] = deque()
        self._rolled_m = 0.0
        self._last_s: float | None = None

    def step(self, state: VehicleState, speed_mps: float, now_s: float) -> Reason | None:
        if self._last_s is not None and math.isfinite(speed_mps):
            self._rolled_m += abs(speed_mps) * max(now_s - self._last_s, 0.0)
        self._last_s = now_s
        if not (math.isfinite(state.x_m) and math.isfinite(state.y_m)):
            return None  # a non-finite estimate is the controller's and the gate's NaN check
        samples = self._samples
        samples.append((now_s, state.x_m, state.y_m, self._rolled_m))
        # Keep the newest sample at least a window old as the reference.
        while len(samples) > 1 and samples[1][0] <= now_s - self.window_s + 1e-9:
            samples.popleft()
        t0, x0, y0, rolled0 = samples[0]
        if now_s - t0 < self.window_s - 1e-9:
            return None
        rolled_m = self._rolled_m - rolled0
        moved_m = math.hypot(state.x_m - x0, state.y_m - y0)
        if rolled_m >= self.min_distance_m and moved_m < rolled_m / 3.0:
            return Reason.STATE_FROZEN
        if moved_m > 2.0 * rolled_m + 0.2:
            return Reason.STATE_JUMP
        return None
