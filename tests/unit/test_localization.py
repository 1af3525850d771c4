"""The cone EKF against hand-computed cases: updates, gating, late measurements, dead reckoning."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from avapp.pipeline.localization import VX, YAW, ConeEkf, ConeObservation, LocalizationConfig, X, Y, _kalman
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
