"""Pure vehicle model: servo, motor, wheel, tyres and load transfer against hand-computed values."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from avapp.errors import ConfigError
from avapp.profiles import MODEL3, PROFILES, R2G
from avapp.sim.vehicle_model import (
    AIR_DENSITY_KGPM3,
    GRAVITY_MPS2,
    VESC_MIN_DUTY,
    AxleLoads,
    MotorMode,
    axle_loads_n,
    grip_load_n,
    loaded_axles,
    low_speed_blend_mps,
    magic_formula,
    motor_current,
    peak_slip,
    resistance_n,
    steer_step,
    tire_forces,
    wheel_step,
)
from avapp.vehicle import VehicleParams

DT_S = 0.0025
DEG_PER_G = 180.0 / math.pi * GRAVITY_MPS2


# --- parameters -------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_profiles_validate(name: str) -> None:
    profile = PROFILES[name]
    profile.validate()  # raises ConfigError on an inconsistent profile
    assert profile.name == name
    assert profile.cg_to_front_m + profile.cg_to_rear_m == pytest.approx(profile.wheelbase_m)


@pytest.mark.parametrize(("params", "pole_pairs", "gear"), [(R2G, 2, 3.2), (MODEL3, 3, 9.03)])
def test_erpm_per_mps_from_drive_train(params: VehicleParams, pole_pairs: int, gear: float) -> None:
    expected = pole_pairs * gear * 60 / (2 * math.pi * params.wheel_radius_m)
    assert params.erpm_per_mps == pytest.approx(expected, abs=0.005)


def test_r2g_motor_constant_matches_the_maxon_data() -> None:
    # 13.6 mNm/A through 3.2:1 at a 32 mm radius: 1.36 N/A at the tread; the
    # profile's 11.1 V / 8 m/s is within 3 % of it.
    assert R2G.motor_force_n_per_a == pytest.approx(0.0136 * 3.2 / 0.032, rel=0.03)


def test_understeer_gradients_are_plausible() -> None:
    # Production cars understeer 1-4 deg/g in the linear range (Gillespie ch. 6).
    assert 1.0 < MODEL3.understeer_gradient_rad_per_mps2 * DEG_PER_G < 4.0
    assert R2G.understeer_gradient_rad_per_mps2 > 0.0


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"cg_to_front_m": 0.2}, "wheelbase_m"),
        ({"mass_kg": 0.0}, "mass_kg"),
        ({"max_steer_rate_radps": -1.0}, "max_steer_rate_radps"),
        ({"servo_gain_per_rad": 1.0}, "servo_gain_per_rad"),
        ({"servo_offset": 1.5}, "servo_offset"),
        ({"rolling_resistance_coeff": math.nan}, "rolling_resistance_coeff"),
        ({"tire_shape_factor": 2.5}, "tire_shape_factor"),
        ({"roll_stiffness_front_share": 1.5}, "roll_stiffness_front_share"),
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
    no_band = dataclasses.replace(R2G, servo_deadband_rad=0.0)
    angle = 0.0
    for _ in range(round(R2G.steer_time_constant_s / DT_S)):
        angle = steer_step(angle, 0.01, DT_S, no_band)
    # One time constant: 63.2 % of the way.
    assert angle == pytest.approx(0.01 * (1 - math.exp(-1.0)), rel=1e-6)


def test_steer_stops_within_the_dead_band() -> None:
    band_rad = R2G.servo_deadband_rad
    assert steer_step(0.1, 0.1 + 0.9 * band_rad, DT_S, R2G) == 0.1
    angle = 0.0
    for _ in range(400):
        angle = steer_step(angle, 0.05, DT_S, R2G)
    # The lag stops once the error is inside the band: within it, not at the target.
    assert 0.05 - band_rad <= angle < 0.05
    assert 0.05 - angle == pytest.approx(band_rad, rel=0.1)


def test_steer_clipped_to_max_and_non_finite_is_straight() -> None:
    angle = 0.0
    for _ in range(1000):
        angle = steer_step(angle, 2.0, DT_S, R2G)
    assert R2G.max_steer_rad - R2G.servo_deadband_rad <= angle <= R2G.max_steer_rad
    assert steer_step(0.2, math.nan, 0.01, R2G) < 0.2


# --- motor --------------------------------------------------------------------


def test_duty_current_from_back_emf_and_battery_sag() -> None:
    k = R2G.motor_force_n_per_a
    duty, wheel_mps = 0.2, 1.0
    out = motor_current(MotorMode.DUTY, duty, wheel_mps, R2G)
    resistance = R2G.motor_resistance_ohm + R2G.battery_resistance_ohm * duty**2
    expected_a = (duty * R2G.battery_voltage_v - k * wheel_mps) / resistance
    assert out.current_a == pytest.approx(expected_a, rel=1e-12)
    sag_v = R2G.battery_resistance_ohm * duty * expected_a
    assert out.battery_voltage_v == pytest.approx(R2G.battery_voltage_v - sag_v)
    assert out.duty == duty
    assert out.dcurrent_dw == pytest.approx(-k / resistance, rel=1e-12)


@pytest.mark.parametrize("duty", [0.2, -0.3, 1.0])
def test_duty_has_no_current_at_its_no_load_speed(duty: float) -> None:
    out = motor_current(MotorMode.DUTY, duty, duty * R2G.no_load_speed_mps, R2G)
    assert out.current_a == pytest.approx(0.0, abs=1e-9)


def test_duty_current_limited_and_the_duty_backs_off() -> None:
    out = motor_current(MotorMode.DUTY, 0.8, 0.0, R2G)  # stall: 8.9 V over 0.13 ohm, 70 A
    battery_limit_a = R2G.max_battery_current_a / 0.8
    assert out.current_a == pytest.approx(min(R2G.max_motor_current_a, battery_limit_a), rel=1e-12)
    assert out.dcurrent_dw == 0.0
    assert 0.0 < out.duty < 0.8
    regen = motor_current(MotorMode.DUTY, 0.1, 8.0, R2G)  # far above 0.1 x 8 m/s: it brakes
    assert regen.current_a == pytest.approx(-R2G.max_motor_current_a)
    assert regen.battery_voltage_v > R2G.battery_voltage_v  # charging raises it


def test_below_min_duty_the_motor_coasts() -> None:
    out = motor_current(MotorMode.DUTY, 0.5 * VESC_MIN_DUTY, 3.0, R2G)
    assert (out.current_a, out.dcurrent_dw, out.duty) == (0.0, 0.0, 0.0)


def test_current_mode_clipped_and_voltage_limited() -> None:
    assert motor_current(MotorMode.CURRENT, 5.0, 1.0, R2G).current_a == 5.0
    assert motor_current(MotorMode.CURRENT, 500.0, 0.0, R2G).current_a <= R2G.max_motor_current_a
    # Near the no-load speed the battery cannot push 5 A through the back-EMF.
    near_top = motor_current(MotorMode.CURRENT, 5.0, 0.99 * R2G.no_load_speed_mps, R2G)
    assert 0.0 < near_top.current_a < 5.0
    assert near_top.duty == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("wheel_mps", [2.0, -2.0])
def test_brake_opposes_rotation_and_fades_at_standstill(wheel_mps: float) -> None:
    out = motor_current(MotorMode.BRAKE, 10.0, wheel_mps, R2G)
    assert out.current_a == pytest.approx(-math.copysign(10.0, wheel_mps))
    assert motor_current(MotorMode.BRAKE, 10.0, 0.0, R2G).current_a == 0.0
    assert motor_current(MotorMode.BRAKE, 1e6, wheel_mps, R2G).current_a == pytest.approx(
        -math.copysign(R2G.max_brake_current_a, wheel_mps)
    )


def test_rpm_mode_pushes_towards_the_target() -> None:
    erpm = 2.5 * R2G.erpm_per_mps
    assert motor_current(MotorMode.RPM, erpm, 2.0, R2G).current_a > 0.0
    assert motor_current(MotorMode.RPM, erpm, 3.0, R2G).current_a < 0.0
    assert motor_current(MotorMode.RPM, erpm, 2.5, R2G).current_a == pytest.approx(0.0, abs=1e-9)


def test_non_finite_motor_value_is_duty_zero() -> None:
    out = motor_current(MotorMode.CURRENT, math.inf, 1.0, R2G)
    assert (out.current_a, out.duty) == (0.0, 0.0)


# --- driven wheel ---------------------------------------------------------------


@pytest.mark.parametrize("dt_s", [DT_S, 0.1])
def test_wheel_step_is_stable_against_a_stiff_tyre(dt_s: float) -> None:
    # A locked-up tyre of 1e4 N per m/s against 0.1 kg of drive inertia
    # (time constant 10 us): the implicit step never overshoots the balance.
    speed_mps = 2.0
    for _ in range(50):
        tyre_n = 1e4 * (speed_mps - 1.0)
        new_mps = wheel_step(speed_mps, 0.0, 0.0, tyre_n, 1e4, dt_s, R2G)
        assert 1.0 <= new_mps <= speed_mps
        speed_mps = new_mps
    assert speed_mps == pytest.approx(1.0, abs=1e-6)


def test_wheel_step_accelerates_with_the_drive_inertia() -> None:
    mass_kg = R2G.drive_inertia_kgm2 / R2G.wheel_radius_m**2
    assert wheel_step(0.0, 1.0, 0.0, 0.0, 0.0, 1e-4, R2G) == pytest.approx(1e-4 / mass_kg, rel=1e-12)


# --- tyres --------------------------------------------------------------------


def test_magic_formula_slope_peak_and_sliding() -> None:
    c, e = R2G.tire_shape_factor, R2G.tire_curvature_factor
    assert magic_formula(1e-6, c, e) / 1e-6 == pytest.approx(1.0, rel=1e-6)
    peak = peak_slip(c, e)
    assert magic_formula(peak, c, e) == pytest.approx(1.0, abs=1e-12)
    slips = np.linspace(0.0, 50.0, 5001)
    values = np.array([magic_formula(float(s), c, e) for s in slips])
    assert values.max() <= 1.0 + 1e-12
    assert slips[np.argmax(values)] == pytest.approx(peak, abs=0.01)
    assert magic_formula(1e6, c, e) == pytest.approx(math.sin(c * math.pi / 2), abs=1e-3)


@pytest.mark.parametrize("params", [R2G, MODEL3], ids=["r2g", "model3"])
def test_tyre_curve_never_rises_above_its_initial_slope(params: VehicleParams) -> None:
    slips = np.linspace(1e-4, 20.0, 4000)
    values = np.array([magic_formula(float(s), params.tire_shape_factor, params.tire_curvature_factor) for s in slips])
    assert np.all(values <= slips * (1.0 + 1e-4))  # E = -2 comes within 1e-5 of it


def test_low_speed_blend_scales_with_vehicle() -> None:
    assert low_speed_blend_mps(R2G) == pytest.approx(0.006 * 105.0 / 2.0, rel=1e-12)
    assert 0.2 < low_speed_blend_mps(R2G) < 0.4
    assert low_speed_blend_mps(MODEL3) > low_speed_blend_mps(R2G)


def test_axle_loads_sum_to_weight() -> None:
    front_n, rear_n = axle_loads_n(R2G)
    assert front_n + rear_n == pytest.approx(R2G.mass_kg * GRAVITY_MPS2, rel=1e-12)
    assert front_n == pytest.approx(R2G.mass_kg * GRAVITY_MPS2 * 0.122 / 0.257, rel=1e-12)


def test_load_transfer_longitudinal_and_lateral() -> None:
    front0_n, rear0_n = axle_loads_n(MODEL3)
    braking = loaded_axles(MODEL3, -5.0, 0.0)
    shift_n = MODEL3.mass_kg * 5.0 * MODEL3.cg_height_m / MODEL3.wheelbase_m
    assert braking.front_n == pytest.approx(front0_n + shift_n, rel=1e-12)
    assert braking.rear_n == pytest.approx(rear0_n - shift_n, rel=1e-12)
    cornering = loaded_axles(MODEL3, 0.0, 4.0)
    total_n = MODEL3.mass_kg * 4.0 * MODEL3.cg_height_m / MODEL3.track_width_m
    assert cornering.transfer_front_n + cornering.transfer_rear_n == pytest.approx(total_n, rel=1e-12)
    assert cornering.transfer_front_n == pytest.approx(MODEL3.roll_stiffness_front_share * total_n, rel=1e-12)


def test_load_transfer_across_an_axle_costs_grip() -> None:
    front0_n, _ = axle_loads_n(MODEL3)
    assert grip_load_n(front0_n, 0.0, front0_n, MODEL3) == pytest.approx(front0_n, rel=1e-12)
    # Half the load moved to the outer tyre: mu falls by 0.15 x 0.5 there and
    # rises by as much on the inner one, which carries a third as much.
    shifted_n = grip_load_n(front0_n, front0_n / 4, front0_n, MODEL3)
    assert shifted_n == pytest.approx(front0_n * (1 - 0.15 * 0.5 * 0.5), rel=1e-12)
    assert grip_load_n(front0_n, 10 * front0_n, front0_n, MODEL3) < shifted_n  # the inner wheel lifted


def test_forces_zero_when_driving_straight_at_tread_speed() -> None:
    forces = tire_forces(1.5, 0.0, 0.0, 0.0, 1.5, R2G)
    assert (forces.fx_rear_n, forces.fy_front_n, forces.fy_rear_n) == (0.0, 0.0, 0.0)


def test_forces_zero_at_standstill_with_wheels_turned() -> None:
    forces = tire_forces(0.0, 0.0, 0.0, 0.4, 0.0, R2G)
    assert forces.fy_front_n == 0.0
    assert forces.fy_rear_n == 0.0
    assert forces.fx_front_n == 0.0


def test_left_steer_gives_leftward_front_force_linear_at_small_slip() -> None:
    # tan(alpha_f) = -tan(0.01) -> Fy_f = C_f tan(0.01), 0.2 % of the friction: linear.
    forces = tire_forces(2.0, 0.0, 0.0, 0.01, 2.0, R2G)
    assert forces.fy_front_n == pytest.approx(46.0 * math.tan(0.01), rel=1e-3)
    assert forces.fy_rear_n == 0.0


def test_yaw_rate_slip_at_each_axle() -> None:
    # CCW yaw moves the front axle left (vy + lf r) and the rear right (vy - lr r).
    forces = tire_forces(2.0, 0.0, 0.05, 0.0, 2.0, R2G)
    assert forces.fy_front_n == pytest.approx(-46.0 * 0.135 * 0.05 / 2.0, rel=1e-2)
    assert forces.fy_rear_n == pytest.approx(59.0 * 0.122 * 0.05 / 2.0, rel=1e-2)


def test_lateral_force_peaks_at_friction() -> None:
    front_n, _ = axle_loads_n(R2G)
    slips = np.linspace(0.0, 1.4, 1401)
    fy = np.array([tire_forces(1.0, -float(math.tan(a)), 0.0, 0.0, 1.0, R2G).fy_front_n for a in slips])
    assert fy.max() == pytest.approx(R2G.tire_friction_coeff * front_n, rel=1e-3)
    assert fy[-1] > 0.7 * fy.max()  # sliding keeps most of it


@pytest.mark.parametrize("params", [R2G, MODEL3], ids=["r2g", "model3"])
def test_combined_slip_stays_inside_the_friction_ellipse(params: VehicleParams) -> None:
    _, rear_n = axle_loads_n(params)
    rng = np.random.default_rng(3)
    for vy_share, wheel_share in rng.uniform(-1.0, 1.0, size=(300, 2)):
        forces = tire_forces(2.0, 2.0 * float(vy_share), 0.0, 0.0, 2.0 * (1.0 + 2.0 * float(wheel_share)), params)
        ellipse = (forces.fx_rear_n / (params.tire_friction_long_coeff * rear_n)) ** 2 + (
            forces.fy_rear_n / (params.tire_friction_coeff * rear_n)
        ) ** 2
        assert ellipse <= 1.0 + 1e-9


def test_traction_takes_cornering_force_away() -> None:
    rolling = tire_forces(2.0, -0.1, 0.0, 0.0, 2.0, R2G)
    driving = tire_forces(2.0, -0.1, 0.0, 0.0, 2.3, R2G)
    assert driving.fx_rear_n > 0.0
    assert 0.0 < driving.fy_rear_n < 0.8 * rolling.fy_rear_n


def test_traction_slope_is_the_secant() -> None:
    forces = tire_forces(1.0, 0.0, 0.0, 0.0, 1.01, R2G)
    assert forces.fx_rear_n == pytest.approx(R2G.longitudinal_stiffness_rear_n * 0.01, rel=1e-2)
    assert forces.dfx_rear_dw == pytest.approx(forces.fx_rear_n / 0.01, rel=1e-9)
    locked = tire_forces(1.0, 0.0, 0.0, 0.0, 0.0, R2G, AxleLoads(*axle_loads_n(R2G)))
    _, rear_n = axle_loads_n(R2G)
    assert -R2G.tire_friction_long_coeff * rear_n <= locked.fx_rear_n < -0.7 * rear_n


def test_rolling_resistance_and_drag() -> None:
    loads = AxleLoads(*axle_loads_n(MODEL3))
    expected_n = MODEL3.rolling_resistance_coeff * loads.rear_n + 0.5 * AIR_DENSITY_KGPM3 * MODEL3.drag_area_m2 * 400.0
    assert resistance_n(20.0, loads, MODEL3) == pytest.approx(-expected_n, rel=1e-12)
    assert resistance_n(0.0, loads, MODEL3) == 0.0
    assert tire_forces(20.0, 0.0, 0.0, 0.0, 20.0, MODEL3).fx_front_n == pytest.approx(
        -MODEL3.rolling_resistance_coeff * loads.front_n
    )
