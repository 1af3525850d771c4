"""Longitudinal control: eq. 5.4 and the speed PID (ramp, anti-windup, derivative)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, cast

import pytest

from avapp.errors import ConfigError
from avapp.pipeline.longitudinal import (
    SpeedPid,
    braking_speed_limit,
    curve_speed_limit,
    desired_speed,
)
from tests.unit.param_sets import SPEED

DT_S = 0.02


def test_desired_speed_eq_5_4() -> None:
    # Study: L = 2.0 m, gamma_p = 2.5 1/s, lambda = 0 -> 2.5 * 2.0 = 5 m/s top speed.
    assert desired_speed(2.0, 2.5, 0.0, 5.0) == pytest.approx(5.0)
    assert desired_speed(1.0, 2.5, 0.0, 5.0) == pytest.approx(2.5)
    assert desired_speed(0.0, 2.5, 0.0, 5.0) == 0.0
    assert desired_speed(1.0, 2.5, 0.5, 5.0) == pytest.approx(3.0)  # 2.5 + 0.5
    assert desired_speed(3.0, 2.5, 0.0, 5.0) == 5.0  # clamped to top
    assert desired_speed(0.1, 2.5, -1.0, 5.0) == 0.0  # 0.25 - 1 < 0: clamped to 0


def test_curve_and_braking_limits() -> None:
    assert curve_speed_limit(0.1, 2.5) == pytest.approx(5.0)  # sqrt(2.5 / 0.1)
    assert curve_speed_limit(-0.1, 2.5) == pytest.approx(5.0)
    assert curve_speed_limit(0.1, 0.0) == math.inf  # disabled
    assert curve_speed_limit(0.0, 2.5) == math.inf
    assert braking_speed_limit(2.5, 5.0) == pytest.approx(5.0)  # sqrt(2 * 5 * 2.5)
    assert braking_speed_limit(-1.0, 5.0) == 0.0


def test_out_of_range_params_are_refused_when_built_naming_the_field() -> None:
    with pytest.raises(ConfigError, match=r"max_accel_mps2: must be > 0.0 m/s\^2, got 0.0"):
        replace(SPEED, max_accel_mps2=0.0)
    with pytest.raises(ConfigError, match=r"min_duty: must be <= 0\.0, got 0\.5"):
        replace(SPEED, min_duty=0.5)
    with pytest.raises(ConfigError, match="kp_duty_per_mps: must be finite"):
        replace(SPEED, kp_duty_per_mps=math.nan)
    with pytest.raises(ConfigError, match="end_braking: expected true or false"):
        replace(SPEED, end_braking=cast(Any, 1))
    # The switches that mean the same on any car have defaults; the rest each profile sets.
    assert (SPEED.lambda_mps, SPEED.kd_duty_per_mps2, SPEED.lateral_accel_limit_mps2) == (0.0, 0.0, 0.0)
    assert SPEED.end_braking and SPEED.standstill_speed_mps == 0.05


def test_first_step_is_feedforward_and_p_from_the_measured_speed() -> None:
    pid = SpeedPid(replace(SPEED, feedforward_duty_per_mps=0.1, kp_duty_per_mps=0.2))
    out = pid.step(5.0, 2.0, 10.0)
    # Bumpless: the setpoint starts at the measured 2 m/s, e = 0: duty = 0.1 * 2 = 0.2.
    assert out.setpoint_mps == pytest.approx(2.0)
    assert out.duty == pytest.approx(0.2)
    assert pid.integral_duty == 0.0


def test_setpoint_ramp_respects_accel_and_decel() -> None:
    pid = SpeedPid(replace(SPEED, max_accel_mps2=3.0, max_decel_mps2=5.0))
    pid.step(5.0, 0.0, 0.0)
    setpoints = [pid.step(5.0, 0.0, (k + 1) * 0.1).setpoint_mps for k in range(20)]
    # +3 m/s^2 * 0.1 s = 0.3 m/s per step until 5 m/s.
    assert setpoints[:3] == pytest.approx([0.3, 0.6, 0.9])
    assert all(b - a <= 0.3 + 1e-12 for a, b in zip([0.0, *setpoints], setpoints, strict=False))
    assert setpoints[-1] == pytest.approx(5.0)
    down = [pid.step(0.0, 5.0, 2.0 + (k + 1) * 0.1).setpoint_mps for k in range(3)]
    assert down == pytest.approx([4.5, 4.0, 3.5])  # -5 m/s^2 * 0.1 s


def test_derivative_on_measurement_gives_no_kick_on_a_setpoint_step() -> None:
    params = replace(
        SPEED,
        kp_duty_per_mps=0.2,
        ki_duty_per_m=0.0,
        kd_duty_per_mps2=0.5,
        feedforward_duty_per_mps=0.1,
        max_accel_mps2=1e6,
        max_decel_mps2=1e6,
    )
    pid = SpeedPid(params)
    pid.step(2.0, 2.0, 0.0)
    before = pid.step(2.0, 2.0, DT_S)
    after = pid.step(3.0, 2.0, 2 * DT_S)
    # Speed constant: no derivative term. duty = 0.1 * 3 + 0.2 * 1 = 0.5; on the
    # error it would have added 0.5 * 1 / 0.02 = 25.
    assert before.duty == pytest.approx(0.2)
    assert after.duty == pytest.approx(0.5, abs=1e-12)
    # The derivative does act on the measurement: speed rising 0.02 m/s in 0.02 s
    # (1 m/s^2) subtracts 0.5 * 1 = 0.5 duty: 0.1 * 3 + 0.2 * 0.98 - 0.5 = -0.004.
    moved = pid.step(3.0, 2.02, 3 * DT_S)
    assert moved.duty == pytest.approx(-0.004, abs=1e-9)


class NaivePi:
    """Textbook PI with an unbounded integrator, clipped output (the reference)."""

    def __init__(self, kp: float, ki: float, lo: float, hi: float) -> None:
        self.kp, self.ki, self.lo, self.hi = kp, ki, lo, hi
        self.integral = 0.0

    def step(self, error: float, dt: float) -> float:
        self.integral += self.ki * error * dt
        return min(max(self.kp * error + self.integral, self.lo), self.hi)


def test_anti_windup_bounds_the_integral_and_recovers_quickly() -> None:
    params = replace(
        SPEED,
        kp_duty_per_mps=0.1,
        ki_duty_per_m=0.5,
        kd_duty_per_mps2=0.0,
        feedforward_duty_per_mps=0.0,
        max_duty=0.6,
        min_duty=-0.3,
        integral_limit_duty=0.2,
        max_accel_mps2=1e6,
        max_decel_mps2=1e6,
    )
    pid = SpeedPid(params)
    naive = NaivePi(0.1, 0.5, -0.3, 0.6)
    pid.step(5.0, 0.0, 0.0)
    # 5 s blocked at 0 m/s asking for 5 m/s: e = 5, P = 0.5, saturated once I > 0.1.
    now = 0.0
    for _ in range(250):
        now += DT_S
        out = pid.step(5.0, 0.0, now)
        naive.step(5.0, DT_S)
        assert abs(pid.integral_duty) <= params.integral_limit_duty + 1e-12
    assert out.saturated
    assert out.duty == pytest.approx(0.6)
    assert pid.integral_duty == pytest.approx(0.1, abs=0.03)  # stopped where u hit 0.6
    assert naive.integral == pytest.approx(0.5 * 5.0 * 5.0, rel=1e-9)  # 12.5 duty
    # The error changes sign (target 0, car at 1 m/s): e = -1.
    ours = naive_steps = None
    for k in range(1, 2000):
        now += DT_S
        if ours is None and pid.step(0.0, 1.0, now).duty < 0.0:
            ours = k
        if naive_steps is None and naive.step(-1.0, DT_S) < 0.0:
            naive_steps = k
    # Ours: I ~ 0.1 - 0.01 k, duty = -0.1 + I < 0 within a couple of steps.
    assert ours is not None and ours <= 5
    # Naive: 12.5 duty to unwind at 0.5 * 1 * 0.02 = 0.01 per step: ~1240 steps.
    assert naive_steps is not None and naive_steps > 1000


def test_integral_clamp_holds_without_saturation() -> None:
    # Small persistent error, output far from the clip: only the clamp bounds I.
    params = replace(
        SPEED,
        kp_duty_per_mps=0.0,
        ki_duty_per_m=1.0,
        feedforward_duty_per_mps=0.0,
        integral_limit_duty=0.05,
        max_duty=1.0,
        max_accel_mps2=1e6,
    )
    pid = SpeedPid(params)
    pid.step(1.0, 0.9, 0.0)
    for k in range(1, 500):
        out = pid.step(1.0, 0.9, k * DT_S)
    assert pid.integral_duty == pytest.approx(0.05)
    assert out.duty == pytest.approx(0.05)
    assert not out.saturated


def test_standstill_holds_zero_duty() -> None:
    pid = SpeedPid(replace(SPEED, min_duty=-0.3))
    pid.step(0.0, 0.0, 0.0)
    out = pid.step(0.0, 0.01, DT_S)
    assert out.duty == 0.0
    assert pid.integral_duty == 0.0
