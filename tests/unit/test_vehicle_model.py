"""Pure vehicle model: actuators, motor modes and tyre forces against hand-computed values."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import pytest

from avapp.errors import ConfigError
from avapp.profiles import MODEL3, PROFILES, R2G
from avapp.sim.vehicle_model import (
    GRAVITY_MPS2,
    TRACTION_TIME_CONSTANT_S,
    MotorMode,
    axle_loads_n,
    low_speed_blend_mps,
    steer_step,
    tire_forces,
    wheel_speed_step,
)

DT_S = 0.0025


def run_wheel(mode: MotorMode, value: float, duration_s: float, start_mps: float = 0.0) -> float:
    speed_mps = start_mps
    for _ in range(round(duration_s / DT_S)):
        speed_mps = wheel_speed_step(speed_mps, mode, value, DT_S, R2G)
    return speed_mps


# --- parameters -------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_profiles_validate(name: str) -> None:
    profile = PROFILES[name]
    profile.validate()  # raises ConfigError on an inconsistent profile
    assert profile.name == name
    assert profile.cg_to_front_m + profile.cg_to_rear_m == pytest.approx(profile.wheelbase_m)


def test_r2g_erpm_per_mps_from_drive_train() -> None:
    # 2 pole pairs x 3.2 reduction x 60 / (2 pi x 0.032 m), written to 0.01
    assert R2G.erpm_per_mps == pytest.approx(2 * 3.2 * 60 / (2 * math.pi * 0.032), abs=0.005)


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"cg_to_front_m": 0.2}, "wheelbase_m"),
        ({"mass_kg": 0.0}, "mass_kg"),
        ({"max_steer_rate_radps": -1.0}, "max_steer_rate_radps"),
        ({"servo_gain_per_rad": 1.0}, "servo_gain_per_rad"),
        ({"servo_offset": 1.5}, "servo_offset"),
        ({"drag_coeff_per_s": math.nan}, "drag_coeff_per_s"),
    ],
)
def test_validate_names_the_field(change: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError, match=key) as info:
        dataclasses.replace(R2G, **change).validate()
    assert "\n" not in str(info.value)


# --- steering ---------------------------------------------------------------


def test_steer_rate_limited() -> None:
    # Lag alone would move 0.5 (1 - e^-0.2) = 0.091 rad in 10 ms; the
    # 6 rad/s limit allows 0.06 rad.
    assert steer_step(0.0, 0.5, 0.01, R2G) == pytest.approx(0.06, abs=1e-12)
    assert steer_step(0.0, -0.5, 0.01, R2G) == pytest.approx(-0.06, abs=1e-12)


def test_steer_first_order_lag_for_small_steps() -> None:
    expected = 0.01 * (1.0 - math.exp(-0.01 / R2G.steer_time_constant_s))
    assert steer_step(0.0, 0.01, 0.01, R2G) == pytest.approx(expected, rel=1e-12)
    angle = 0.0
    for _ in range(round(R2G.steer_time_constant_s / DT_S)):
        angle = steer_step(angle, 0.01, DT_S, R2G)
    # One time constant: 63.2 % of the way.
    assert angle == pytest.approx(0.01 * (1 - math.exp(-1.0)), rel=1e-6)


def test_steer_clipped_to_max_and_non_finite_is_straight() -> None:
    angle = 0.0
    for _ in range(1000):
        angle = steer_step(angle, 2.0, DT_S, R2G)
    assert angle == pytest.approx(R2G.max_steer_rad, abs=1e-12)
    assert steer_step(0.2, math.nan, 0.01, R2G) < 0.2


# --- motor --------------------------------------------------------------------


@pytest.mark.parametrize("duty", [0.2, -0.3, 1.0])
def test_duty_steady_state(duty: float) -> None:
    assert run_wheel(MotorMode.DUTY, duty, 3.0) == pytest.approx(duty * R2G.no_load_speed_mps, abs=1e-6)


def test_duty_clipped_and_first_order() -> None:
    assert run_wheel(MotorMode.DUTY, 5.0, 3.0) == pytest.approx(R2G.no_load_speed_mps, abs=1e-6)
    tau_s = R2G.motor_time_constant_s
    assert run_wheel(MotorMode.DUTY, 0.5, tau_s) == pytest.approx(4.0 * (1 - math.exp(-1.0)), rel=1e-6)


def test_rpm_mode_converts_erpm() -> None:
    target_mps = 2.5
    erpm = target_mps * R2G.erpm_per_mps
    assert run_wheel(MotorMode.RPM, erpm, 3.0) == pytest.approx(target_mps, abs=1e-6)


def test_current_mode_steady_state_balances_drag() -> None:
    # accel = 1.0 m/s^2/A x 2 A - 0.5 /s x w = 0  ->  w = 4 m/s
    assert run_wheel(MotorMode.CURRENT, 2.0, 40.0) == pytest.approx(4.0, abs=1e-3)


def test_brake_decelerates_at_scaled_rate() -> None:
    # Half the max brake current: 2 m/s^2, plus drag 0.5 /s x 2 m/s = 1 m/s^2.
    assert wheel_speed_step(2.0, MotorMode.BRAKE, 10.0, 0.01, R2G) == pytest.approx(2.0 - 0.03, abs=1e-12)


@pytest.mark.parametrize("start_mps", [2.0, -2.0])
def test_brake_never_reverses(start_mps: float) -> None:
    speed_mps = start_mps
    for _ in range(2000):
        new_mps = wheel_speed_step(speed_mps, MotorMode.BRAKE, 20.0, DT_S, R2G)
        assert abs(new_mps) <= abs(speed_mps)
        assert new_mps * start_mps >= 0.0
        speed_mps = new_mps
    assert speed_mps == 0.0


def test_non_finite_motor_value_is_duty_zero() -> None:
    assert wheel_speed_step(1.0, MotorMode.CURRENT, math.inf, 0.01, R2G) < 1.0


# --- tyres --------------------------------------------------------------------


def test_low_speed_blend_scales_with_vehicle() -> None:
    assert low_speed_blend_mps(R2G) == pytest.approx(0.006 * 105.0 / 2.0, rel=1e-12)
    assert 0.2 < low_speed_blend_mps(R2G) < 0.4
    assert low_speed_blend_mps(MODEL3) > low_speed_blend_mps(R2G)


def test_axle_loads_sum_to_weight() -> None:
    front_n, rear_n = axle_loads_n(R2G)
    assert front_n + rear_n == pytest.approx(R2G.mass_kg * GRAVITY_MPS2, rel=1e-12)
    assert front_n == pytest.approx(R2G.mass_kg * GRAVITY_MPS2 * 0.122 / 0.257, rel=1e-12)


def test_forces_zero_when_driving_straight() -> None:
    forces = tire_forces(1.5, 0.0, 0.0, 0.0, 1.5, R2G)
    assert (forces.fx_rear_n, forces.fy_front_n, forces.fy_rear_n) == (0.0, 0.0, 0.0)


def test_forces_zero_at_standstill_with_wheels_turned() -> None:
    forces = tire_forces(0.0, 0.0, 0.0, 0.4, 0.0, R2G)
    assert forces.fy_front_n == 0.0
    assert forces.fy_rear_n == 0.0


def test_left_steer_gives_leftward_front_force() -> None:
    # alpha_f = atan2(0, 2) - 0.05 = -0.05 rad -> Fy_f = -C_f alpha_f = +2.3 N
    forces = tire_forces(2.0, 0.0, 0.0, 0.05, 2.0, R2G)
    assert forces.fy_front_n == pytest.approx(46.0 * 0.05, rel=1e-9)
    assert forces.fy_rear_n == 0.0


def test_sliding_left_gives_rightward_forces() -> None:
    forces = tire_forces(2.0, 0.1, 0.0, 0.0, 2.0, R2G)
    assert forces.fy_front_n == pytest.approx(-46.0 * math.atan2(0.1, 2.0), rel=1e-9)
    assert forces.fy_rear_n == pytest.approx(-59.0 * math.atan2(0.1, 2.0), rel=1e-9)


def test_yaw_rate_slip_at_each_axle() -> None:
    # CCW yaw moves the front axle left (vy + lf r) and the rear right (vy - lr r).
    forces = tire_forces(2.0, 0.0, 1.0, 0.0, 2.0, R2G)
    assert forces.fy_front_n == pytest.approx(-46.0 * math.atan2(0.135, 2.0), rel=1e-9)
    assert forces.fy_rear_n == pytest.approx(59.0 * math.atan2(0.122, 2.0), rel=1e-9)


def test_lateral_force_saturates_at_friction() -> None:
    front_n, rear_n = axle_loads_n(R2G)
    forces = tire_forces(1.0, -2.0, 0.0, 0.5, 1.0, R2G)
    assert forces.fy_front_n == pytest.approx(R2G.tire_friction_coeff * front_n, rel=1e-12)
    assert forces.fy_rear_n == pytest.approx(R2G.tire_friction_coeff * rear_n, rel=1e-12)


def test_traction_linear_then_saturated() -> None:
    _, rear_n = axle_loads_n(R2G)
    small = tire_forces(1.0, 0.0, 0.0, 0.0, 1.01, R2G)
    assert small.fx_rear_n == pytest.approx(R2G.mass_kg / TRACTION_TIME_CONSTANT_S * 0.01, rel=1e-9)
    big = tire_forces(0.0, 0.0, 0.0, 0.0, -5.0, R2G)
    assert big.fx_rear_n == pytest.approx(-R2G.tire_friction_coeff * rear_n, rel=1e-12)
