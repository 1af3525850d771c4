"""The cone EKF against hand-computed cases: updates, gating, late measurements, dead reckoning."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from avapp.pipeline.localization import VX, YAW, ConeEkf, ConeObservation, LocalizationConfig, R, X, Y, _kalman
from avapp.profiles import PROFILES

R2G = PROFILES["r2g"]
CONFIG = LocalizationConfig()
TINY_S = 1e-6  # a step with no motion and next to no process noise


def _ekf(cone_map: list[tuple[float, float]], **kwargs: Any) -> ConeEkf:
    return ConeEkf(R2G, CONFIG, cone_map, start_xy_yaw=(0.0, 0.0, 0.0), **kwargs)


def test_kalman_update_of_one_scalar_measurement() -> None:
    state = np.zeros(6)
    cov = np.diag([1.0, 1.0, 1.0, 0.04, 1.0, 1.0])
    h = np.zeros((1, 6))
    h[0, VX] = 1.0
    new_state, new_cov = _kalman(state, cov, h, np.array([1.0]), np.array([[0.01]]))
    gain = 0.04 / (0.04 + 0.01)
    assert new_state[VX] == pytest.approx(gain * 1.0)
    assert new_cov[VX, VX] == pytest.approx((1 - gain) * 0.04)
    assert new_state[X] == 0.0 and new_cov[X, X] == pytest.approx(1.0)


def test_a_cone_seen_closer_moves_the_car_forward_by_the_hand_computed_gain() -> None:
    ekf = _ekf([(1.0, 0.0)])
    var_p = CONFIG.initial_position_std_m**2
    var_obs = 0.01**2
    ekf.add_cones(TINY_S, [ConeObservation(0.9, 0.0, (var_obs, 0.0, var_obs))])
    ekf.advance(TINY_S, 0.0)
    # h = R^T (m - p); at the start pose dh_x/dx = -1, so x moves by
    # -(-1) * P / (P + R) * (0.9 - 1.0).
    assert ekf.state[X] == pytest.approx(0.1 * var_p / (var_p + var_obs), rel=1e-4)
    assert ekf.state[Y] == pytest.approx(0.0, abs=1e-9)
    assert ekf.cov[X, X] == pytest.approx(var_p * var_obs / (var_p + var_obs), rel=1e-3)
    assert ekf.counters.last is not None and ekf.counters.last.matched == ((0, 0),)


def test_a_bearing_error_turns_the_heading() -> None:
    """A cone 1 m ahead seen 2 cm to the right: the car is turned left (yaw > 0)."""
    ekf = _ekf([(1.0, 0.0)])
    ekf.add_cones(TINY_S, [ConeObservation(1.0, -0.02, (1e-4, 0.0, 1e-4))])
    ekf.advance(TINY_S, 0.0)
    assert ekf.state[YAW] > 0.0
    assert ekf.state[Y] > 0.0  # and partly explained as a shift to the left


def test_gating_rejects_what_is_too_far_and_matches_each_cone_once() -> None:
    ekf = _ekf([(1.0, 0.0), (1.0, 0.5)])
    small = (1e-4, 0.0, 1e-4)
    ekf.add_cones(
        TINY_S,
        [
            ConeObservation(1.0, 0.51, small),  # the second cone
            ConeObservation(1.01, 0.0, small),  # the first cone
            ConeObservation(1.0, 0.25, small),  # between both: a false detection
            ConeObservation(3.0, 3.0, small),  # nothing there
        ],
    )
    ekf.advance(TINY_S, 0.0)
    last = ekf.counters.last
    assert last is not None
    assert sorted(last.matched) == [(0, 1), (1, 0)]
    assert last.rejected == 2 and ekf.counters.rejected == 2


def test_an_empty_map_rejects_every_observation_and_leaves_the_state() -> None:
    ekf = _ekf([])
    ekf.add_cones(TINY_S, [ConeObservation(1.0, 0.0, (1e-4, 0.0, 1e-4))])
    ekf.advance(TINY_S, 0.0)
    assert ekf.counters.rejected == 1
    assert np.allclose(ekf.state[:3], 0.0)


def _drive(ekf: ConeEkf, *, cone_delay_s: float, seconds: float = 2.0) -> None:
    """1.2 m/s with a gentle steering weave; wheel speed at 50 Hz, cones at 15 Hz (capture times)."""
    rng = np.random.default_rng(3)
    cones_map = ekf.cone_map_xy
    pending: list[tuple[float, float, list[ConeObservation]]] = []  # (deliver_at, capture, cones)
    truth_x, truth_y, truth_yaw = 0.0, 0.0, 0.0
    steps = round(seconds / 0.01)
    next_capture = 0.05
    for k in range(1, steps + 1):
        now = round(k * 0.01, 6)
        steer = 0.1 * math.sin(now * 2.0)
        truth_yaw += 1.2 * math.tan(steer) / R2G.wheelbase_m * 0.01
        truth_x += 1.2 * math.cos(truth_yaw) * 0.01
        truth_y += 1.2 * math.sin(truth_yaw) * 0.01
        if k % 2 == 0:
            ekf.add_wheel_speed(now, 1.2 + 0.01 * rng.standard_normal())
        if now >= next_capture - 1e-9 and now < seconds - 0.2:  # the last ones delivered too
            next_capture += 1 / 15
            c, s = math.cos(truth_yaw), math.sin(truth_yaw)
            obs = []
            for mx, my in cones_map:
                dx, dy = mx - truth_x, my - truth_y
                bx, by = c * dx + s * dy, -s * dx + c * dy
                if math.hypot(bx, by) < 2.5:
                    n = 0.01 * rng.standard_normal(2)
                    obs.append(ConeObservation(bx + n[0], by + n[1], (1e-4, 0.0, 1e-4)))
            pending.append((now + cone_delay_s, now, obs))
        for item in [p for p in pending if p[0] <= now + 1e-9]:
            ekf.add_cones(item[1], item[2])
            pending.remove(item)
        ekf.advance(now, steer)


def test_a_late_measurement_gives_the_estimate_it_gives_on_time() -> None:
    cone_map = [(x, side) for x in np.arange(0.5, 4.0, 0.5) for side in (-0.4, 0.4)]
    on_time, late = _ekf(cone_map), _ekf(cone_map)
    _drive(on_time, cone_delay_s=0.0)
    _drive(late, cone_delay_s=0.08)
    assert late.counters.replays > 20
    assert on_time.counters.matched == late.counters.matched > 100
    assert np.allclose(late.state, on_time.state, atol=1e-9)
    assert np.allclose(late.cov, on_time.cov, atol=1e-12)


def test_a_measurement_older_than_the_history_is_counted_not_fused() -> None:
    ekf = _ekf([(1.0, 0.0)])
    for k in range(1, 101):
        ekf.advance(k * 0.01, 0.0)
    ekf.add_cones(0.1, [ConeObservation(1.0, 0.0, (1e-4, 0.0, 1e-4))])
    assert ekf.counters.too_late == 1 and ekf.counters.cone_updates == 0


def test_without_cones_it_dead_reckons_and_grows_uncertain() -> None:
    ekf = _ekf([])
    start_cov = ekf.cov
    for k in range(1, 101):
        now = k * 0.01
        if k % 2 == 0:
            ekf.add_wheel_speed(now, 1.0)
        ekf.advance(now, 0.0)
    assert ekf.state[X] == pytest.approx(1.0, abs=0.05)
    assert abs(ekf.state[Y]) < 1e-6 and abs(ekf.state[YAW]) < 1e-6
    assert ekf.cov[Y, Y] > start_cov[Y, Y] and ekf.cov[X, X] > start_cov[X, X]


def test_a_steering_command_is_followed_through_the_servo_model() -> None:
    ekf = _ekf([])
    for k in range(1, 101):
        now = k * 0.01
        if k % 2 == 0:
            ekf.add_wheel_speed(now, 1.0)
        ekf.advance(now, 0.3)
    assert ekf.steer_rad == pytest.approx(0.3, abs=1e-3)
    assert ekf.state[YAW] > 0.3  # turning left


def test_non_finite_inputs_are_ignored() -> None:
    ekf = _ekf([(1.0, 0.0)])
    ekf.add_wheel_speed(0.01, math.nan)
    ekf.advance(0.01, math.nan)
    assert np.all(np.isfinite(ekf.state)) and np.all(np.isfinite(ekf.cov))


def _rolling(
    ekf: ConeEkf, speed_mps: float, until_s: float, start_s: float = 0.0, current_a: float | None = 0.0
) -> None:
    """Straight ahead, wheel speed ``speed_mps`` at 50 Hz from ``start_s`` to ``until_s``, the motor
    current read with it ``current_a`` (None: not known)."""
    for k in range(round(start_s / 0.01) + 1, round(until_s / 0.01) + 1):
        now = round(k * 0.01, 6)
        if k % 2 == 0:
            ekf.add_wheel_speed(now, speed_mps, motor_current_a=current_a)
        ekf.advance(now, 0.0)


def test_a_filter_started_on_a_rolling_car_takes_its_first_wheel_reading() -> None:
    """After a restart at speed the car is not at rest: the start prior leaves the speed open."""
    ekf = _ekf([])
    _rolling(ekf, 1.5, 0.1)
    assert ekf.state[VX] == pytest.approx(1.5, abs=0.05) and ekf.counters.wheel_slips == 0


def test_locked_wheels_are_not_the_car_and_a_lasting_difference_is_taken_again() -> None:
    """Braking hard, the wheel reads 0.7 m/s below the car: left out, counted; the speed carries on."""
    ekf = _ekf([])
    _rolling(ekf, 1.5, 1.0)
    settled_std = math.sqrt(ekf.cov[VX, VX])
    _rolling(ekf, 0.8, 1.1, start_s=1.0)  # five readings of a locked wheel
    assert ekf.counters.wheel_slips == 5
    assert ekf.state[VX] == pytest.approx(1.5, abs=0.01)  # the filter's speed was not dragged down
    assert math.sqrt(ekf.cov[VX, VX]) > settled_std  # but it is less sure of it
    # A wheel that keeps reading 0.8 m/s is the car: the growing variance lets it in again.
    _rolling(ekf, 0.8, 2.5, start_s=1.1)
    assert ekf.state[VX] == pytest.approx(0.8, abs=0.05)
    assert ekf.counters.wheel_slips < 40  # under 0.8 s of readings left out
    # Without the current (localization.motor_current = false) the filter cannot follow a brake:
    # every reading counts.
    blind = _ekf([])
    _rolling(blind, 1.5, 1.0, current_a=None)
    _rolling(blind, 0.8, 1.1, start_s=1.0, current_a=None)
    assert blind.counters.wheel_slips == 0 and blind.state[VX] < 1.0


def test_the_motor_current_drives_the_speed_as_the_mass_and_the_rear_grip_allow() -> None:
    """Between wheel readings the speed follows the current read with the last one."""
    p = R2G
    push_per_a = p.motor_force_n_per_a / (p.mass_kg + p.drive_inertia_kgm2 / p.wheel_radius_m**2)
    rolling = p.rolling_resistance_coeff * 9.81
    ekf = _ekf([])
    ekf.add_wheel_speed(0.02, 0.0, motor_current_a=3.0)
    ekf.advance(0.02, 0.0)
    ekf.advance(0.12, 0.0)  # no reading for 0.1 s: the push alone
    # Rolling resistance acts once the car moves (after the first 5 cm/s).
    rolling_s = 0.1 - 0.05 / (push_per_a * 3.0)
    assert ekf.state[VX] == pytest.approx(push_per_a * 3.0 * 0.1 - rolling * rolling_s, abs=2e-3)
    # Braking at -20 A asks for more than the rear tyres pass on: the car slows at their grip.
    braking = _ekf([])
    _rolling(braking, 1.5, 1.0)
    braking.add_wheel_speed(1.02, 1.5, motor_current_a=-20.0)
    braking.advance(1.02, 0.0)
    before = float(braking.state[VX])
    braking.advance(1.12, 0.0)
    grip = p.tire_friction_long_coeff * 9.81 * p.cg_to_front_m / p.wheelbase_m  # the rear axle's static load
    assert 20.0 * push_per_a > grip
    assert before - float(braking.state[VX]) == pytest.approx((grip + rolling) * 0.1, rel=1e-3)


def test_braked_at_its_grip_the_rear_axle_has_none_left_for_cornering_and_the_car_yaws() -> None:
    """The rear tyres' friction ellipse: at the full push no lateral force, so the front turns the car faster."""

    def turning(current_a: float) -> float:
        ekf = _ekf([])
        for k in range(1, 101):  # a steady left turn at 1.2 m/s
            now = round(k * 0.01, 6)
            if k % 2 == 0:
                ekf.add_wheel_speed(now, 1.2, motor_current_a=0.0)
            ekf.advance(now, 0.15)
        ekf.add_wheel_speed(1.02, 1.2, motor_current_a=current_a)
        ekf.advance(1.02, 0.15)
        ekf.advance(1.07, 0.15)
        return float(ekf.state[R])

    rolling, braked = turning(0.0), turning(-20.0)
    assert rolling > 0.3  # turning left
    assert braked > rolling + 0.05  # the rear lets go: oversteer
