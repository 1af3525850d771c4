"""Longitudinal control: desired speed (eq. 5.4) and a PID on speed.

Speeds in m/s along the body x axis, accelerations in m/s^2, time in s; the
output is a motor duty cycle (fraction, negative = reverse duty, used to
brake). The safety gate decides what reaches the motor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from avapp.configload import Settings, setting


def desired_speed(
    distance_to_followed_point_m: float, gamma_p: float, lambda_mps: float, top_speed_mps: float
) -> float:
    """Desired speed (m/s), eq. 5.4: ``v_d = gamma_p * rho + lambda``, clamped to ``[0, top]``.

    ``rho`` (m) is the distance from the car (CG) to the look-ahead point
    followed by the lateral controller, ``gamma_p`` in 1/s, ``lambda`` in m/s.
    Design note: with L = 2.0 m and gamma_p = 2.5 1/s (lambda = 0, as in the
    study's test) the car cruises at the study's 5 m/s top speed while the
    look-ahead point is a full L ahead, and slows to a stop as the look-ahead
    point is clamped to the route end and rho shrinks to 0.
    """
    v = gamma_p * distance_to_followed_point_m + lambda_mps
    return min(max(v, 0.0), top_speed_mps)


def curve_speed_limit(curvature_per_m: float, lateral_accel_limit_mps2: float) -> float:
    """Speed (m/s) at which ``v^2 |kappa|`` equals the lateral acceleration limit.

    ``inf`` when the limit is 0 (disabled) or the path is straight. Our
    addition: the study has no curve speed limit.
    """
    k = abs(curvature_per_m)
    if lateral_accel_limit_mps2 <= 0.0 or k < 1e-9:
        return math.inf
    return math.sqrt(lateral_accel_limit_mps2 / k)


def braking_speed_limit(distance_to_end_m: float, max_decel_mps2: float) -> float:
    """Speed (m/s) from which ``max_decel_mps2`` stops within ``distance_to_end_m``:
    ``sqrt(2 a d)`` (0 at or past the end)."""
    return math.sqrt(2.0 * max_decel_mps2 * max(distance_to_end_m, 0.0))


@dataclass(frozen=True, slots=True, kw_only=True)
class SpeedParams(Settings):
    """Speed targeting (eq. 5.4) and speed PID: ``[control.<profile>.speed]``.

    Each profile chooses the gains and limits (``avapp.profiles``); the
    defaults here are the switches that mean the same on any car. Our
    additions to the study: the curve speed limit (off by default), the end
    braking (eq. 5.4 alone asks for ``gamma_p * v`` of deceleration, 12.5
    m/s^2 at 5 m/s with the study's values, and the ramp then overshoots the
    end by about a metre) and the standstill hold (a stopped car does not
    creep or hunt in reverse on leftover integral).
    """

    gamma_p_per_s: float = setting(
        unit="1/s",
        min=0.0,
        help="gamma_p of eq. 5.4: v_d = gamma_p rho + lambda, rho = distance to the look-ahead point",
    )
    lambda_mps: float = setting(0.0, unit="m/s", help="lambda of eq. 5.4 (0 in the study)")
    top_speed_mps: float = setting(unit="m/s", above=0.0, help="speed cap (a scenario sets its own)")
    max_accel_mps2: float = setting(unit="m/s^2", above=0.0, help="setpoint ramp up")
    max_decel_mps2: float = setting(unit="m/s^2", above=0.0, help="setpoint ramp down")
    kp_duty_per_mps: float = setting(unit="s/m", min=0.0, help="duty per m/s of speed error")
    ki_duty_per_m: float = setting(unit="1/m", min=0.0, help="duty per m of integrated speed error")
    kd_duty_per_mps2: float = setting(
        0.0, unit="s^2/m", min=0.0, help="duty per m/s^2 of measured acceleration (derivative on measurement); 0 = off"
    )
    feedforward_duty_per_mps: float = setting(
        unit="s/m", min=0.0, help="duty per m/s of setpoint: 1 / the vehicle's no_load_speed_mps"
    )
    max_duty: float = setting(unit="1", above=0.0, max=1.0, help="largest duty the PID asks for")
    min_duty: float = setting(unit="1", min=-1.0, max=0.0, help="smallest duty; negative duty brakes")
    integral_limit_duty: float = setting(unit="1", min=0.0, help="clamp on the integral term")
    lateral_accel_limit_mps2: float = setting(
        0.0, unit="m/s^2", min=0.0, help="curve speed limit sqrt(a / |kappa|) at the look-ahead point; 0 = off (study)"
    )
    standstill_speed_mps: float = setting(
        0.05, unit="m/s", min=0.0, help="below this with a zero setpoint the duty is 0 and the integral cleared"
    )
    end_braking: bool = setting(
        True, help="cap the speed at sqrt(2 max_decel x distance left) to stop at the route end"
    )


@dataclass(frozen=True, slots=True)
class SpeedOutput:
    """One speed PID step: ``duty`` (clipped), ``setpoint_mps`` after the
    ramp, ``saturated`` (the unclipped duty is at or beyond a clip)."""

    duty: float
    setpoint_mps: float
    saturated: bool


class SpeedPid:
    """Speed PID with feed-forward, setpoint ramp and anti-windup.

    Per step, with ``dt = now_s - last now_s``::

        r   += clip(target - r, -max_decel * dt, max_accel * dt)   setpoint ramp
        e    = r - v
        u    = ff * r + kp * e + I - kd * dv/dt                     derivative on measurement
        I   += ki * e * dt   unless u (with the new I) is beyond a clip in the
                             direction of e (conditional integration),
                             then I is clamped to +-integral_limit
        duty = clip(u, min_duty, max_duty)

    The setpoint starts at the measured speed (bumpless start); the first step
    (and any step with dt <= 0) is feed-forward + P only, with the integral
    held. "Decel" limits any decrease of the setpoint (forward driving).

    State: setpoint r (m/s), integral I (duty), last speed (m/s), last now_s.
    """

    def __init__(self, params: SpeedParams) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        """Clear the integral, the ramp and the time history."""
        self._setpoint_mps: float | None = None
        self._integral_duty = 0.0
        self._last_speed_mps = 0.0
        self._last_now_s = 0.0

    @property
    def integral_duty(self) -> float:
        """Current integral term (duty)."""
        return self._integral_duty

    def step(self, target_speed_mps: float, speed_mps: float, now_s: float) -> SpeedOutput:
        """One PID step at ``now_s`` (s) towards ``target_speed_mps`` (m/s)."""
        p = self.params
        first = self._setpoint_mps is None
        dt = 0.0 if first else now_s - self._last_now_s
        # Bumpless start: the ramp begins at the measured speed.
        setpoint = speed_mps if self._setpoint_mps is None else self._setpoint_mps
        if dt > 0.0:
            setpoint += min(max(target_speed_mps - setpoint, -p.max_decel_mps2 * dt), p.max_accel_mps2 * dt)
        error = setpoint - speed_mps
        base = p.feedforward_duty_per_mps * setpoint + p.kp_duty_per_mps * error
        if dt > 0.0:
            base -= p.kd_duty_per_mps2 * (speed_mps - self._last_speed_mps) / dt
            candidate = self._integral_duty + p.ki_duty_per_m * error * dt
            trial = base + candidate
            winding_up = (trial > p.max_duty and error > 0.0) or (trial < p.min_duty and error < 0.0)
            if not winding_up:
                lim = p.integral_limit_duty
                self._integral_duty = min(max(candidate, -lim), lim)
        holding = setpoint <= 0.0 and target_speed_mps <= 0.0 and abs(speed_mps) < p.standstill_speed_mps
        if holding:
            self._integral_duty = 0.0
            base = 0.0
        unclipped = base + self._integral_duty
        duty = min(max(unclipped, p.min_duty), p.max_duty)
        # On the clip counts as saturated (conditional integration parks u there).
        saturated = not holding and (unclipped >= p.max_duty or unclipped <= p.min_duty)
        self._setpoint_mps = setpoint
        self._last_speed_mps = speed_mps
        self._last_now_s = now_s
        return SpeedOutput(duty=duty, setpoint_mps=setpoint, saturated=saturated)
