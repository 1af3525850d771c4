"""Latency compensation: the state predicted to the time the next command acts.

Every estimate is late: a pose from the cameras describes the instant of the
exposure (``stamp_s``), and the command computed from it reaches the wheels
after the servo's own delay. Steering on the late state makes the loop
oscillate (50 ms are enough for the sliding law to hit cones). The
predictor integrates the car from the estimate's stamp to
``now + actuation_delay_s`` with the steering commands the gate actually
sent meanwhile, through a model of the servo and a single-track model with
linear tyres saturating at the friction limit, so the controller steers the
car where it will be, not where it was.

This is the controller's model of the car, built from the vehicle profile
only; it never sees the simulator.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, replace

from avapp.configload import Settings, setting
from avapp.messages import VehicleState
from avapp.vehicle import VehicleParams

# Below this speed the tyre slip angles are ill-defined: move kinematically.
_KINEMATIC_BELOW_MPS = 0.3


@dataclass(frozen=True, kw_only=True)
class PredictionConfig(Settings):
    enabled: bool = setting(True, help="predict the estimated state to the time the command acts")
    actuation_delay_s: float = setting(
        0.02,
        unit="s",
        min=0.0,
        max=0.5,
        help="command to wheels: the servo's PWM frame (20 ms at 50 Hz) and its own dead time, on average",
    )
    max_horizon_s: float = setting(
        0.4,
        unit="s",
        above=0.0,
        max=2.0,
        help="longest prediction; an older estimate is predicted this far only (the gate judges its age)",
    )
    step_s: float = setting(0.005, unit="s", above=0.0, max=0.05, help="integration step of the prediction")


class StatePredictor:
    """Predicts a ``VehicleState`` forward through the steering commands sent since its stamp."""

    def __init__(self, vehicle: VehicleParams, config: PredictionConfig) -> None:
        self.vehicle = vehicle
        self.config = config
        self._max_fy_front_n, self._max_fy_rear_n = vehicle.axle_grip_n
        # The constant parts of the lateral modes' rates (see ``predict``), worked out once.
        cf, cr = vehicle.cornering_stiffness_front_n_per_rad, vehicle.cornering_stiffness_rear_n_per_rad
        self._stiffness_sum = cf + cr
        self._stiffness_moment = cf * vehicle.cg_to_front_m**2 + cr * vehicle.cg_to_rear_m**2
        # The commands sent, oldest first: their stamps and steering angles.
        self._stamps_s: list[float] = []
        self._steers_rad: list[float] = []

    def record_command(self, stamp_s: float, steer_angle_rad: float) -> None:
        """One command as the gate sent it to the servo (non-finite ones count as straight)."""
        if self._stamps_s and stamp_s <= self._stamps_s[-1]:
            return
        self._stamps_s.append(stamp_s)
        self._steers_rad.append(steer_angle_rad if math.isfinite(steer_angle_rad) else 0.0)
        # Keep twice the longest horizon, trimmed in batches.
        keep_s = 2 * (self.config.max_horizon_s + self.config.actuation_delay_s)
        if len(self._stamps_s) > 256 and self._stamps_s[0] < stamp_s - 2 * keep_s:
            cut = bisect.bisect_left(self._stamps_s, stamp_s - keep_s) - 1
            del self._stamps_s[:cut]
            del self._steers_rad[:cut]

    def horizon_s(self, state: VehicleState, now_s: float) -> float:
        age_s = max(now_s - state.stamp_s, 0.0)
        return min(age_s + self.config.actuation_delay_s, self.config.max_horizon_s)

    def predict(self, state: VehicleState, now_s: float) -> VehicleState:
        """The state at ``now_s + actuation_delay_s`` (at most ``max_horizon_s`` past its stamp)."""
        if not self.config.enabled:
            return state
        horizon_s = self.horizon_s(state, now_s)
        if horizon_s <= 0.0:
            return state
        p = self.vehicle
        # The lateral modes are fast at low speed (rate ~ C / (m v)): keep the
        # explicit step well inside their stability bound.
        speed = max(abs(state.vx_mps), _KINEMATIC_BELOW_MPS)
        fastest_per_s = max(
            self._stiffness_sum / (p.mass_kg * speed),
            self._stiffness_moment / (p.yaw_inertia_kgm2 * speed),
        )
        step_s = min(self.config.step_s, 0.5 / fastest_per_s)
        steps = max(1, math.ceil(horizon_s / step_s - 1e-9))
        h_s = horizon_s / steps
        x, y, yaw = state.x_m, state.y_m, state.yaw_rad
        vx, vy, r = state.vx_mps, state.vy_mps, state.yaw_rate_radps
        steer = state.steer_angle_rad
        t_s = state.stamp_s
        lag = -math.expm1(-h_s / p.steer_time_constant_s)
        max_change_rad = p.max_steer_rate_radps * h_s
        max_steer = p.max_steer_rad
        lf, lr, wheelbase = p.cg_to_front_m, p.cg_to_rear_m, p.wheelbase_m
        cf, cr = p.cornering_stiffness_front_n_per_rad, p.cornering_stiffness_rear_n_per_rad
        neg_cf, neg_cr = -cf, -cr
        inv_m, inv_iz = 1.0 / p.mass_kg, 1.0 / p.yaw_inertia_kgm2
        half_h_s = 0.5 * h_s
        fy_f_max, fy_r_max = self._max_fy_front_n, self._max_fy_rear_n
        abs_vx = abs(vx)
        kinematic = abs_vx < _KINEMATIC_BELOW_MPS
        # The single-track model of the EKF's ``_derivatives`` (avapp/pipeline/localization.py),
        # inlined: this loop runs 16 times per control tick. The clips are written out as
        # ``max(-a, min(a, v))`` evaluates them (NaN included), without the two calls.
        atan2, cos, sin = math.atan2, math.cos, math.sin
        # The commands in force over the horizon, walked forward with the time.
        stamps, steers = self._stamps_s, self._steers_rad
        last = len(stamps) - 1
        i = bisect.bisect_right(stamps, t_s + 1e-9) - 1
        command = steers[i] if i >= 0 else steer
        # The stamp of the next command (inf: none): the walk's test, once per command instead of per step.
        next_stamp_s = stamps[i + 1] if i < last else math.inf
        # The command whose clip to the steering range ``target`` holds (the same object, the same clip).
        clipped_of: float | None = None
        target = 0.0
        # The steering angle whose cosine and sine ``cos_d``, ``sin_d`` hold (the servo often rests).
        trig_of = math.nan
        cos_d = sin_d = vx_cos_d = neg_vx_sin_d = 0.0
        for _ in range(steps):
            if next_stamp_s <= t_s + 1e-9:
                while i < last and stamps[i + 1] <= t_s + 1e-9:
                    i += 1
                    command = steers[i]
                next_stamp_s = stamps[i + 1] if i < last else math.inf
            # The servo first (a lag with a slew limit), then the body over the
            # step with that steering angle, by Heun's method (second order:
            # an explicit first-order step drifts by degrees over 150 ms).
            if command is not clipped_of:
                clipped_of = command
                target = command if command < max_steer else max_steer
                target = target if target > -max_steer else -max_steer
            change = (target - steer) * lag
            change = change if change < max_change_rad else max_change_rad
            change = change if change > -max_change_rad else -max_change_rad
            steer += change
            steer = steer if steer < max_steer else max_steer
            steer = steer if steer > -max_steer else -max_steer
            if steer != trig_of or steer == 0.0:  # (0.0 and -0.0 are equal, their sines are not)
                trig_of = steer
                cos_d, sin_d = cos(steer), sin(steer)
                # The speed along the body is held over the horizon: its products with these too.
                vx_cos_d = vx * cos_d
                neg_vx_sin_d = -(vx * sin_d)
            if kinematic:
                # Kinematic: no slip, the velocity along the heading.
                r = vx * sin_d / (cos_d * wheelbase)
                vy = r * lr
                yaw2 = yaw + r * h_s
                cos1, sin1, cos2, sin2 = cos(yaw), sin(yaw), cos(yaw2), sin(yaw2)
                x += 0.5 * ((vx * cos1 - vy * sin1) + (vx * cos2 - vy * sin2)) * h_s
                y += 0.5 * ((vx * sin1 + vy * cos1) + (vx * sin2 + vy * cos2)) * h_s
                yaw = yaw2
            else:
                # d(vy)/dt, d(r)/dt at the start of the step, then at its Euler end.
                # Slip angles in each wheel's frame (the front axle's velocity
                # rotated by the steering angle); linear tyres, clipped at mu Fz.
                vyf = vy + lf * r
                fy_f = neg_cf * atan2(neg_vx_sin_d + vyf * cos_d, abs(vx_cos_d + vyf * sin_d))
                fy_r = neg_cr * atan2(vy - lr * r, abs_vx)
                fy_f = fy_f if fy_f < fy_f_max else fy_f_max
                fy_f = (fy_f if fy_f > -fy_f_max else -fy_f_max) * cos_d
                fy_r = fy_r if fy_r < fy_r_max else fy_r_max
                fy_r = fy_r if fy_r > -fy_r_max else -fy_r_max
                vy_dot1 = (fy_f + fy_r) * inv_m - vx * r
                r_dot1 = (lf * fy_f - lr * fy_r) * inv_iz
                vy2 = vy + vy_dot1 * h_s
                r2 = r + r_dot1 * h_s
                yaw2 = yaw + r * h_s
                vyf = vy2 + lf * r2
                fy_f = neg_cf * atan2(neg_vx_sin_d + vyf * cos_d, abs(vx_cos_d + vyf * sin_d))
                fy_r = neg_cr * atan2(vy2 - lr * r2, abs_vx)
                fy_f = fy_f if fy_f < fy_f_max else fy_f_max
                fy_f = (fy_f if fy_f > -fy_f_max else -fy_f_max) * cos_d
                fy_r = fy_r if fy_r < fy_r_max else fy_r_max
                fy_r = fy_r if fy_r > -fy_r_max else -fy_r_max
                vy_dot2 = (fy_f + fy_r) * inv_m - vx * r2
                r_dot2 = (lf * fy_f - lr * fy_r) * inv_iz
                cos1 = cos(yaw)
                sin1 = sin(yaw)
                cos2 = cos(yaw2)
                sin2 = sin(yaw2)
                # 0.5 * a * h rounds as a * (h / 2): halving is exact.
                x += ((vx * cos1 - vy * sin1) + (vx * cos2 - vy2 * sin2)) * half_h_s
                y += ((vx * sin1 + vy * cos1) + (vx * sin2 + vy2 * cos2)) * half_h_s
                yaw += (r + r2) * half_h_s
                vy += (vy_dot1 + vy_dot2) * half_h_s
                r += (r_dot1 + r_dot2) * half_h_s
            t_s += h_s
        stamp_s = state.stamp_s + horizon_s
        if state.__class__ is not VehicleState:
            return replace(
                state, stamp_s=stamp_s, x_m=x, y_m=y, yaw_rad=yaw, vy_mps=vy, yaw_rate_radps=r, steer_angle_rad=steer
            )
        # ``replace`` without its cost (it inspects the fields on every call).
        return VehicleState(stamp_s, x, y, yaw, state.vx_mps, vy, r, steer, state.frame_id)
