"""Dead reckoning: exact kinematic-bicycle arcs."""

from __future__ import annotations

import math

import pytest

from avapp.errors import ConfigError
from avapp.pipeline.odometry import Pose2D, odometry_step, speed_from_erpm

W = 0.26


def test_straight_line() -> None:
    # 2 m/s for 1.5 s at yaw 0.5: 3 m along (cos 0.5, sin 0.5).
    p = odometry_step(Pose2D(1.0, 2.0, 0.5), 2.0, 0.0, W, 1.5)
    assert p.x_m == pytest.approx(1.0 + 3.0 * math.cos(0.5), abs=1e-12)
    assert p.y_m == pytest.approx(2.0 + 3.0 * math.sin(0.5), abs=1e-12)
    assert p.yaw_rad == pytest.approx(0.5, abs=1e-12)


@pytest.mark.parametrize("delta", [0.3, -0.3])
def test_full_circle_returns_to_start(delta: float) -> None:
    r = W / math.tan(abs(delta))  # 0.26 / tan(0.3) = 0.8409 m
    period = 2.0 * math.pi * r / 1.5  # at 1.5 m/s
    p = odometry_step(Pose2D(0.0, 0.0, 0.0), 1.5, delta, W, period)
    assert p.x_m == pytest.approx(0.0, abs=1e-9)
    assert p.y_m == pytest.approx(0.0, abs=1e-9)
    assert p.yaw_rad == pytest.approx(math.copysign(2.0 * math.pi, delta), abs=1e-9)
    # Quarter circle: centre at (0, +-r), so (r, +-r) after pi/2.
    q = odometry_step(Pose2D(0.0, 0.0, 0.0), 1.5, delta, W, period / 4.0)
    assert q.x_m == pytest.approx(r, abs=1e-9)
    assert q.y_m == pytest.approx(math.copysign(r, delta), abs=1e-9)


@pytest.mark.parametrize("n", [1, 3, 17, 250])
def test_exact_independent_of_step_count(n: int) -> None:
    total = 2.7
    one = odometry_step(Pose2D(0.3, -0.2, 1.0), 2.0, 0.2, W, total)
    p = Pose2D(0.3, -0.2, 1.0)
    for _ in range(n):
        p = odometry_step(p, 2.0, 0.2, W, total / n)
    assert (p.x_m, p.y_m, p.yaw_rad) == pytest.approx((one.x_m, one.y_m, one.yaw_rad), abs=1e-9)


def test_tiny_steer_is_continuous_with_straight() -> None:
    a = odometry_step(Pose2D(0.0, 0.0, 0.0), 1.0, 1e-13, W, 1.0)
    assert (a.x_m, a.y_m) == pytest.approx((1.0, 0.0), abs=1e-9)
    b = odometry_step(Pose2D(0.0, 0.0, 0.0), -1.0, 0.0, W, 1.0)  # reversing
    assert b.x_m == pytest.approx(-1.0)


def test_speed_from_erpm() -> None:
    assert speed_from_erpm(4600.0, 2300.0) == pytest.approx(2.0)
    assert speed_from_erpm(-4600.0, 2300.0) == pytest.approx(-2.0)
    with pytest.raises(ConfigError, match="erpm_per_mps"):
        speed_from_erpm(100.0, 0.0)
    with pytest.raises(ConfigError, match="wheelbase_m"):
        odometry_step(Pose2D(0.0, 0.0, 0.0), 1.0, 0.1, 0.0, 0.1)
