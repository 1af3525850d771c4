"""The simulator's ground-truth cones: what the plain sweep over every cone and camera reports."""

from __future__ import annotations

import math

import numpy as np
import pytest

from avapp.config import TruthEstimatorConfig, TruthPerceptionConfig
from avapp.messages import FRAME_MAP, Cone, VehicleState
from avapp.sim.topics import SimTruth
from avapp.sim.truth import CAMERA_YAWS_RAD, TruthConeSource, TruthStateEstimator


def _plain(
    cones_xy: np.ndarray, config: TruthPerceptionConfig, rng: np.random.Generator, car: SimTruth
) -> tuple[Cone, ...]:
    cos_yaw, sin_yaw = math.cos(car.yaw_rad), math.sin(car.yaw_rad)
    dx, dy = cones_xy[:, 0] - car.x_m, cones_xy[:, 1] - car.y_m
    x_body, y_body = cos_yaw * dx + sin_yaw * dy, -sin_yaw * dx + cos_yaw * dy
    distance = np.hypot(x_body, y_body)
    bearing = np.arctan2(y_body, x_body)
    yaws = np.array(list(CAMERA_YAWS_RAD.values()))[:, None]
    near = np.flatnonzero(distance <= config.max_range_m)
    turned = np.exp(1j * (bearing[near] - yaws))
    seen = np.zeros(len(distance), dtype=bool)
    seen[near] = (np.abs(np.angle(turned)) <= math.radians(config.camera_fov_deg) / 2).any(axis=0)
    misses = rng.random(len(distance)) < config.miss_probability
    noise = rng.standard_normal((len(distance), 2)) * (config.noise_per_m * distance)[:, None]
    keep = seen & ~misses
    xs, ys = (x_body[keep] + noise[keep, 0]).tolist(), (y_body[keep] + noise[keep, 1]).tolist()
    return tuple(Cone(x, y) for x, y in zip(xs, ys, strict=True))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_cones_reported_are_the_plain_ones(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cones = rng.uniform(-4.0, 4.0, (int(rng.integers(0, 120)), 2))
    config = TruthPerceptionConfig(camera_fov_deg=float(rng.choice([60.0, 120.0, 360.0])))
    source = TruthConeSource(cones, config, np.random.default_rng(seed))
    twin = np.random.default_rng(seed)
    for tick in range(300):
        x, y = (float(v) for v in rng.uniform(-3.0, 3.0, 2))
        car = SimTruth(tick * 0.01, x, y, float(rng.uniform(-4.0, 4.0)), 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0, 0.0, 1.0, 0)
        assert source.step(car, car.stamp_s).cones == _plain(source.cones_xy, config, twin, car)


def test_the_estimates_are_those_of_six_draws_a_step() -> None:
    config = TruthEstimatorConfig()
    estimator, twin = TruthStateEstimator(config, np.random.default_rng(4)), np.random.default_rng(4)
    rng = np.random.default_rng(5)
    for tick in range(1000):
        x, y, yaw = (float(v) for v in rng.uniform(-3.0, 3.0, 3))
        car = SimTruth(tick * 0.01, x, y, yaw, 1.0, 0.1, 0.2, 0.05, 1.0, 0.0, 0, 0.0, 1.0, 0)
        n = twin.standard_normal(6).tolist()
        assert estimator.step(car, car.stamp_s) == VehicleState(
            stamp_s=car.stamp_s,
            x_m=car.x_m + config.position_noise_m * n[0],
            y_m=car.y_m + config.position_noise_m * n[1],
            yaw_rad=car.yaw_rad + config.yaw_noise_rad * n[2],
            vx_mps=car.vx_mps + config.velocity_noise_mps * n[3],
            vy_mps=car.vy_mps + config.velocity_noise_mps * n[4],
            yaw_rate_radps=car.yaw_rate_radps + config.yaw_rate_noise_radps * n[5],
            steer_angle_rad=car.steer_angle_rad,
            frame_id=FRAME_MAP,
        )
