"""Odometry dead reckoning against the simulator's truth, where the kinematic model holds."""

from __future__ import annotations

import math

import pytest

from avapp.messages import MotorTelemetry
from avapp.pipeline.estimation import OdometryEstimator
from avapp.pipeline.odometry import Pose2D
from avapp.profiles import R2G
from avapp.sim.scenario import load_scenario
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import SimWorld


def _drive(duty: float, steer_rad: float, seconds: float) -> tuple[float, float]:
    scenario = load_scenario("cone-track")
    world = SimWorld(scenario, R2G)
    start = world.state
    odometry = OdometryEstimator(R2G, Pose2D(start.x_m, start.y_m, start.yaw_rad))
    world.set_motor_command(MotorMode.DUTY, duty)
    world.set_steer_command(steer_rad)
    t = 0.0
    for _ in range(round(seconds / 0.01)):
        s = world.state
        estimate = odometry.step(MotorTelemetry(t, s.erpm, duty, 0.0, 11.1, s.tachometer), steer_rad, t)
        world.step(0.01)
        t += 0.01
    s = world.state
    estimate = odometry.step(MotorTelemetry(t, s.erpm, duty, 0.0, 11.1, s.tachometer), steer_rad, t)
    travelled = math.hypot(s.x_m - start.x_m, s.y_m - start.y_m)
    return math.hypot(estimate.x_m - s.x_m, estimate.y_m - s.y_m), travelled


def test_odometry_tracks_a_slow_circle() -> None:
    # 0.4 m/s on a 0.9 m radius for 6 s (2.4 m of arc): lateral acceleration
    # 0.18 m/s^2, tyre slip negligible. What remains is mostly the 50 ms lag of
    # the car behind its wheels while it speeds up (~2 cm).
    error_m, travelled_m = _drive(duty=0.05, steer_rad=0.28, seconds=6.0)
    assert travelled_m > 0.5
    assert error_m < 0.05


def test_odometry_drifts_when_the_tyres_slip() -> None:
    """At 2 m/s on the same circle the tyres slip and dead reckoning drifts:
    this is why the car localizes against cones (documented, not hidden)."""
    slow_error_m, _ = _drive(duty=0.05, steer_rad=0.28, seconds=6.0)
    fast_error_m, _ = _drive(duty=0.25, steer_rad=0.28, seconds=6.0)
    assert fast_error_m > 5 * slow_error_m


def test_stale_telemetry_holds_the_last_speed() -> None:
    odometry = OdometryEstimator(R2G, Pose2D(0.0, 0.0, 0.0))
    odometry.step(MotorTelemetry(0.0, R2G.erpm_per_mps * 1.0, 0.1, 0.0, 11.1, 0), 0.0, 0.0)
    state = odometry.step(None, 0.0, 1.0)
    assert state.vx_mps == pytest.approx(1.0)
    assert state.x_m == pytest.approx(1.0, abs=1e-9)
