"""The controller's latency compensation: a late state predicted to when the command acts."""

from __future__ import annotations

import bisect
import math
import random
import struct
from dataclasses import astuple, replace

import pytest

from avapp.messages import VehicleState
from avapp.pipeline.prediction import _KINEMATIC_BELOW_MPS, PredictionConfig, StatePredictor
from avapp.profiles import PROFILES
from avapp.sim.scenario import load_scenario
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import CarState, SimWorld

R2G = PROFILES["r2g"]


def _state(car: CarState) -> VehicleState:
    return VehicleState(
        car.time_s, car.x_m, car.y_m, car.yaw_rad, car.vx_mps, car.vy_mps, car.yaw_rate_radps, car.steer_angle_rad
    )


def test_disabled_or_zero_horizon_returns_the_state_unchanged() -> None:
    state = VehicleState(1.0, 0.5, 0.2, 0.3, 1.2, 0.01, 0.2, 0.05)
    assert StatePredictor(R2G, PredictionConfig(enabled=False)).predict(state, 1.2) is state
    assert StatePredictor(R2G, PredictionConfig(actuation_delay_s=0.0)).predict(state, 1.0) is state


def test_straight_at_constant_speed_moves_by_speed_times_horizon() -> None:
    predictor = StatePredictor(R2G, PredictionConfig(actuation_delay_s=0.02))
    predictor.record_command(0.0, 0.0)
    out = predictor.predict(VehicleState(0.0, 1.0, 2.0, 0.0, 1.5, 0.0, 0.0, 0.0), 0.08)
    assert out.stamp_s == pytest.approx(0.10)
    assert out.x_m == pytest.approx(1.0 + 1.5 * 0.10)
    assert out.y_m == pytest.approx(2.0) and out.yaw_rad == pytest.approx(0.0)


def test_horizon_is_capped() -> None:
    predictor = StatePredictor(R2G, PredictionConfig(actuation_delay_s=0.02, max_horizon_s=0.1))
    out = predictor.predict(VehicleState(0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), 5.0)
    assert out.stamp_s == pytest.approx(0.1) and out.x_m == pytest.approx(0.1)


def test_a_non_finite_command_counts_as_straight() -> None:
    predictor = StatePredictor(R2G, PredictionConfig(actuation_delay_s=0.0))
    predictor.record_command(0.0, math.nan)
    out = predictor.predict(VehicleState(0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), 0.1)
    assert all(math.isfinite(v) for v in (out.x_m, out.y_m, out.yaw_rad, out.yaw_rate_radps))
    assert out.yaw_rad == pytest.approx(0.0)


@pytest.mark.parametrize("age_s", [0.05, 0.15])
def test_prediction_lands_where_the_simulated_car_went(age_s: float) -> None:
    """A curve entry at 1.5 m/s: the steering swings while the estimate is late."""
    world = SimWorld(load_scenario("cone-track"), R2G)
    predictor = StatePredictor(R2G, PredictionConfig(actuation_delay_s=0.0))
    world.set_motor_command(MotorMode.DUTY, 0.25)
    world.set_steer_command(0.0)
    world.step(2.0)  # up to speed, straight
    start = world.state
    assert start.vx_mps > 1.0
    t_s = 0.0
    for i in range(round(age_s / 0.01)):
        steer_rad = 0.25 * math.sin(2 * math.pi * 2.0 * t_s)  # 2 Hz weave, up to 0.25 rad
        world.set_steer_command(steer_rad)
        predictor.record_command(start.time_s + i * 0.01, steer_rad)
        world.step(0.01)
        t_s += 0.01
    end = world.state
    out = predictor.predict(_state(start), end.time_s)
    assert out.stamp_s == pytest.approx(end.time_s)
    assert math.hypot(out.x_m - end.x_m, out.y_m - end.y_m) < 0.01
    assert abs(out.yaw_rad - end.yaw_rad) < 0.01
    assert abs(out.yaw_rate_radps - end.yaw_rate_radps) < 0.1
    assert abs(out.steer_angle_rad - end.steer_angle_rad) < 0.01
    # Without prediction the controller would steer on a pose this far off:
    assert math.hypot(start.x_m - end.x_m, start.y_m - end.y_m) > 0.05


class _PlainPredictor(StatePredictor):
    """``StatePredictor.predict`` as it was first written (the command walk and the trig every step)."""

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
        # The command whose clip to the steering range ``target`` holds (the same object, the same clip).
        clipped_of: float | None = None
        target = 0.0
        for _ in range(steps):
            while i < last and stamps[i + 1] <= t_s + 1e-9:
                i += 1
                command = steers[i]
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
            cos_d, sin_d = cos(steer), sin(steer)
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
                vx_cos_d = vx * cos_d
                vx_sin_d = vx * sin_d
                vyf = vy + lf * r
                fy_f = neg_cf * atan2(-vx_sin_d + vyf * cos_d, abs(vx_cos_d + vyf * sin_d))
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
                fy_f = neg_cf * atan2(-vx_sin_d + vyf * cos_d, abs(vx_cos_d + vyf * sin_d))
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


@pytest.mark.parametrize("profile", ["r2g", "model3"])
def test_the_prediction_is_the_plain_one_to_the_bit(profile: str) -> None:
    rng = random.Random(profile)
    vehicle = PROFILES[profile]
    for _ in range(300):
        config = PredictionConfig(max_horizon_s=rng.choice([0.4, 0.1]), step_s=rng.choice([0.005, 0.02]))
        fast, plain = StatePredictor(vehicle, config), _PlainPredictor(vehicle, config)
        t_s = 0.0
        steer = 0.0
        stamps = [0.0]
        for _ in range(rng.randrange(0, 60)):
            t_s = round(t_s + rng.choice([0.01, 0.01, 0.02, 0.005]), 9)
            stamps.append(t_s)
            # Held commands (the servo comes to rest on them), steps, and now and then a non-finite one.
            steer = rng.choice([steer, steer, rng.uniform(-0.8, 0.8), 0.0, -0.0, math.nan])
            fast.record_command(t_s, steer)
            plain.record_command(t_s, steer)
        speed = rng.choice([0.0, 0.1, -0.2, 0.29, 0.31, 1.0, -1.5, 3.0, rng.uniform(-4.0, 4.0)])
        # Half of the estimates stamped at a command's instant, so that steps land on command stamps.
        stamp_s = rng.choice(stamps[-20:]) if rng.random() < 0.5 else t_s - rng.uniform(0.0, 0.15)
        state = VehicleState(
            stamp_s,
            rng.uniform(-5.0, 5.0),
            rng.uniform(-5.0, 5.0),
            rng.uniform(-4.0, 4.0),
            speed,
            rng.uniform(-0.2, 0.2),
            rng.uniform(-2.0, 2.0),
            rng.choice([steer if math.isfinite(steer) else 0.0, 0.0, -0.0, rng.uniform(-0.6, 0.6)]),
        )
        now_s = t_s + rng.choice([0.0, 0.005, 0.03])
        a, b = fast.predict(state, now_s), plain.predict(state, now_s)
        assert [struct.pack("<d", v) for v in astuple(a)[:8]] == [struct.pack("<d", v) for v in astuple(b)[:8]]
