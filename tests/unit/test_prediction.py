"""The controller's latency compensation: a late state predicted to when the command acts."""

from __future__ import annotations

import math

import pytest

from avapp.messages import VehicleState
from avapp.pipeline.prediction import PredictionConfig, StatePredictor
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
