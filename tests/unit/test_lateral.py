"""Lateral control: eqs. 5.2-5.3 by hand, pure pursuit by hand, controller behaviour."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from avapp.errors import ConfigError
from avapp.messages import VehicleState
from avapp.pipeline.lateral import (
    PurePursuitController,
    SlidingModeController,
    SlidingModeParams,
    make_lateral_controller,
    sat,
    sliding_gain,
    sliding_mode_steer,
)
from avapp.pipeline.path import Path
from tests.unit.param_sets import MAX_STEER_RAD, PURSUIT, STUDY_SLIDING, WHEELBASE_M

# The study's validation values; W = 0.26 m, max steer 0.35 rad.
STUDY = STUDY_SLIDING
KINEMATIC = replace(STUDY, feedforward="kinematic")
GEOMETRY = {"wheelbase_m": WHEELBASE_M, "max_steer_rad": MAX_STEER_RAD}
# gamma(v=5, beta=0.05, r=0.3) = a11 |beta| + a12 |r| / v + a0 |beta| |r| + gamma0 / 2
#                              = 0.1 + 0.012 + 0.015 + 1.0 = 1.127 rad
GAMMA = 1.127


def _steer(
    heading: float, desired: float, rate: float, v: float, beta: float, r: float, params: SlidingModeParams
) -> float:
    """Eq. 5.3 for the test car's wheelbase."""
    return sliding_mode_steer(heading, desired, rate, v, beta, r, params, wheelbase_m=WHEELBASE_M)


def _state(x: float, y: float, yaw: float, v: float = 5.0) -> VehicleState:
    return VehicleState(stamp_s=0.0, x_m=x, y_m=y, yaw_rad=yaw, vx_mps=v, vy_mps=0.0, yaw_rate_radps=0.0)


def test_sat() -> None:
    assert sat(0.3) == 0.3
    assert sat(-0.3) == -0.3
    assert sat(7.0) == 1.0
    assert sat(-7.0) == -1.0
    assert sat(1.0) == 1.0


def test_sliding_gain_by_hand() -> None:
    assert sliding_gain(5.0, 0.05, 0.3, STUDY) == pytest.approx(GAMMA, abs=1e-12)
    # Signs do not matter: |beta|, |r|, |v|.
    assert sliding_gain(-5.0, -0.05, -0.3, STUDY) == pytest.approx(GAMMA, abs=1e-12)
    # v guarded to 0.5 m/s: 0.1 + 0.2 * 0.3 / 0.5 + 0.015 + 1.0 = 1.235 (the a12 term grows).
    assert sliding_gain(0.1, 0.05, 0.3, STUDY) == pytest.approx(1.235, abs=1e-12)
    assert sliding_gain(0.0, 0.05, 0.3, STUDY) == pytest.approx(1.235, abs=1e-12)
    # At rest with no slip or yaw only gamma0 / 2 remains.
    assert sliding_gain(0.0, 0.0, 0.0, STUDY) == pytest.approx(1.0, abs=1e-12)


def test_inside_the_boundary_layer_the_law_is_linear() -> None:
    # e = 0.1 rad, e / Phi = 0.25: delta = -1.127 * 0.25 = -0.28175 (heading LEFT
    # of desired -> steer RIGHT, negative).
    d = _steer(0.1, 0.0, 0.0, 5.0, 0.05, 0.3, STUDY)
    assert d == pytest.approx(-0.28175, abs=1e-12)
    d2 = _steer(0.2, 0.0, 0.0, 5.0, 0.05, 0.3, STUDY)
    assert d2 == pytest.approx(2.0 * d, abs=1e-12)
    # Heading right of desired -> steer left: e = -0.2, -1.127 * -0.5 = +0.5635.
    assert _steer(-0.2, 0.0, 0.0, 5.0, 0.05, 0.3, STUDY) == pytest.approx(0.5635, abs=1e-12)


def test_outside_the_boundary_layer_the_law_saturates_at_gamma() -> None:
    for e in (0.4, 1.0, 3.0):
        assert _steer(e, 0.0, 0.0, 5.0, 0.05, 0.3, STUDY) == pytest.approx(-GAMMA, abs=1e-12)
        assert _steer(-e, 0.0, 0.0, 5.0, 0.05, 0.3, STUDY) == pytest.approx(GAMMA, abs=1e-12)


def test_heading_error_wraps_across_pi() -> None:
    # psi = pi - 0.05, psi_d = -pi + 0.05: raw difference 2 pi - 0.1, wrapped -0.1:
    # the desired heading is 0.1 rad to the LEFT: delta = +1.127 * 0.25 = +0.28175.
    d = _steer(math.pi - 0.05, -math.pi + 0.05, 0.0, 5.0, 0.05, 0.3, STUDY)
    assert d == pytest.approx(0.28175, abs=1e-9)
    d = _steer(-math.pi + 0.05, math.pi - 0.05, 0.0, 5.0, 0.05, 0.3, STUDY)
    assert d == pytest.approx(-0.28175, abs=1e-9)


def test_study_versus_kinematic_feedforward() -> None:
    # Zero heading error, dpsi_d/dt = 0.5 rad/s (5 m/s on a 10 m radius):
    # study:     v * dpsi_d/dt      = 5 * 0.5          = 2.5 "rad"
    # kinematic: W * dpsi_d/dt / v  = 0.26 * 0.5 / 5  = 0.026 rad = atan-free W / R
    assert _steer(0.0, 0.0, 0.5, 5.0, 0.0, 0.0, STUDY) == pytest.approx(2.5, abs=1e-12)
    assert _steer(0.0, 0.0, 0.5, 5.0, 0.0, 0.0, KINEMATIC) == pytest.approx(0.026, abs=1e-12)
    # Kinematic at 0.1 m/s uses the 0.5 m/s guard: 0.26 * 0.5 / 0.5 = 0.26.
    assert _steer(0.0, 0.0, 0.5, 0.1, 0.0, 0.0, KINEMATIC) == pytest.approx(0.26, abs=1e-12)
    # Study at 0.1 m/s: 0.1 * 0.5 = 0.05.
    assert _steer(0.0, 0.0, 0.5, 0.1, 0.0, 0.0, STUDY) == pytest.approx(0.05, abs=1e-12)


def test_out_of_range_params_are_refused_when_built_naming_the_field() -> None:
    with pytest.raises(ConfigError, match=r"boundary_layer: must be > 0\.0 rad"):
        replace(STUDY, boundary_layer=0.0)
    with pytest.raises(ConfigError, match="feedforward: must be one of study, kinematic"):
        replace(STUDY, feedforward="magic")
    with pytest.raises(ConfigError, match="min_speed_mps"):
        replace(STUDY, min_speed_mps=0.0)
    with pytest.raises(ConfigError, match="a12: must be finite"):
        replace(STUDY, a12=math.nan)
    with pytest.raises(ConfigError, match="lookahead_gain_s"):
        replace(PURSUIT, lookahead_gain_s=-1.0)
    with pytest.raises(ConfigError) as info:
        replace(PURSUIT, lookahead_m=math.inf)
    assert str(info.value) == "PurePursuitParams.lookahead_m: must be finite, got inf"


def test_controllers_check_the_vehicle_geometry_they_are_given() -> None:
    with pytest.raises(ConfigError, match="max_steer_rad"):
        PurePursuitController(PURSUIT, wheelbase_m=WHEELBASE_M, max_steer_rad=2.0)
    with pytest.raises(ConfigError, match="wheelbase_m"):
        SlidingModeController(STUDY, wheelbase_m=0.0, max_steer_rad=MAX_STEER_RAD)
    with pytest.raises(ConfigError, match="wheelbase_m"):
        SlidingModeController(STUDY, wheelbase_m=math.nan, max_steer_rad=MAX_STEER_RAD)
    ctl = SlidingModeController(STUDY, **GEOMETRY)
    assert (ctl.wheelbase_m, ctl.max_steer_rad) == (WHEELBASE_M, MAX_STEER_RAD)


def test_factory() -> None:
    assert isinstance(make_lateral_controller("sliding", STUDY, PURSUIT, **GEOMETRY), SlidingModeController)
    pursuit = make_lateral_controller("pursuit", STUDY, PURSUIT, wheelbase_m=0.3, max_steer_rad=0.5)
    assert isinstance(pursuit, PurePursuitController)
    assert (pursuit.wheelbase_m, pursuit.max_steer_rad) == (0.3, 0.5)
    with pytest.raises(ConfigError, match="lateral controller"):
        make_lateral_controller("stanley", STUDY, PURSUIT, **GEOMETRY)


STRAIGHT = Path([[-10.0, 0.0], [30.0, 0.0]])


@pytest.mark.parametrize("params", [STUDY, KINEMATIC])
def test_sliding_controller_steers_back_to_a_straight_path(params: SlidingModeParams) -> None:
    ctl = SlidingModeController(params, **GEOMETRY)
    out = ctl.step(_state(0.0, 0.5, 0.0), STRAIGHT, 0.0)
    # Look-ahead (2, 0); psi_d = atan2(-0.5, 2) = -0.2450 rad; e / Phi = 0.6125;
    # gamma = gamma0 / 2 = 1 (no slip, no yaw rate): delta = -0.6125, clipped to -0.35.
    assert out.lookahead_xy == pytest.approx((2.0, 0.0))
    assert out.desired_heading_rad == pytest.approx(math.atan2(-0.5, 2.0), abs=1e-12)
    assert out.steer_unclipped_rad == pytest.approx(-0.6125, rel=1e-3)
    assert out.steer_angle_rad == pytest.approx(-0.35)
    assert out.saturated
    assert out.projection.cross_track_error_m == pytest.approx(0.5)
    mirrored = SlidingModeController(params, **GEOMETRY).step(_state(0.0, -0.1, 0.0), STRAIGHT, 0.0)
    assert 0.0 < mirrored.steer_angle_rad < 0.35
    assert not mirrored.saturated


def test_desired_heading_rate_is_a_finite_difference_of_unwrapped_psi_d() -> None:
    ctl = SlidingModeController(KINEMATIC, **GEOMETRY)
    ctl.step(_state(0.0, 0.0, 0.0), STRAIGHT, 0.0)
    assert ctl.desired_heading_rate_radps == 0.0  # first step
    # psi_d goes 0 -> atan2(0.2, 2) = 0.0996687 rad over 0.1 s: 0.996687 rad/s.
    ctl.step(_state(0.0, -0.2, 0.0), STRAIGHT, 0.1)
    assert ctl.desired_heading_rate_radps == pytest.approx(0.9966865, abs=1e-6)
    ctl.step(_state(0.0, -0.2, 0.0), STRAIGHT, 0.1)  # dt = 0
    assert ctl.desired_heading_rate_radps == 0.0
    # Across +-pi: going -x, psi_d -pi + 0.04996 -> pi - 0.04996: -0.09992 rad in 0.1 s.
    back = Path([[30.0, 0.0], [-10.0, 0.0]])
    ctl = SlidingModeController(KINEMATIC, **GEOMETRY)
    ctl.step(_state(0.0, 0.1, math.pi), back, 0.0)
    ctl.step(_state(0.0, -0.1, math.pi), back, 0.1)
    assert ctl.desired_heading_rate_radps == pytest.approx(-2.0 * 0.0499584 / 0.1, abs=1e-5)
    ctl.reset()
    ctl.step(_state(0.0, -0.1, math.pi), back, 0.2)
    assert ctl.desired_heading_rate_radps == 0.0


def test_heading_rate_filter_smooths() -> None:
    # tau = 0.1 s, dt = 0.1 s: y = (1 - e^-1) * 0.9966865 = 0.630033 rad/s.
    ctl = SlidingModeController(replace(KINEMATIC, heading_rate_filter_s=0.1), **GEOMETRY)
    ctl.step(_state(0.0, 0.0, 0.0), STRAIGHT, 0.0)
    ctl.step(_state(0.0, -0.2, 0.0), STRAIGHT, 0.1)
    assert ctl.desired_heading_rate_radps == pytest.approx((1.0 - math.exp(-1.0)) * 0.9966865, abs=1e-6)


def test_lookahead_is_clamped_to_the_route_end() -> None:
    ctl = SlidingModeController(KINEMATIC, **GEOMETRY)
    out = ctl.step(_state(29.0, 0.0, 0.0), STRAIGHT, 0.0)
    assert out.lookahead_xy == pytest.approx((30.0, 0.0))
    assert out.lookahead_s_m == pytest.approx(STRAIGHT.length_m)


def test_pure_pursuit_by_hand() -> None:
    # Path y = 1, car at the origin heading +x at 5 m/s: Ld = max(1.0, 0.4 * 5) = 2 m,
    # look-ahead (2, 1), alpha = atan2(1, 2), sin(alpha) = 1 / sqrt(5):
    # delta = atan(2 * 0.26 * 0.4472136 / 2) = atan(0.1162755) = 0.1157557 rad (left).
    path = Path([[-10.0, 1.0], [30.0, 1.0]])
    ctl = PurePursuitController(PURSUIT, **GEOMETRY)
    out = ctl.step(_state(0.0, 0.0, 0.0), path, 0.0)
    assert out.lookahead_xy == pytest.approx((2.0, 1.0))
    assert out.steer_angle_rad == pytest.approx(0.1157557, abs=1e-6)
    assert not out.saturated
    # At 1 m/s the minimum look-ahead (1 m) applies: alpha = atan2(1, 1) = pi/4,
    # delta = atan(2 * 0.26 * 0.7071068 / 1) = atan(0.3676955) = 0.3522 > 0.35: clipped.
    out = PurePursuitController(PURSUIT, **GEOMETRY).step(_state(0.0, 0.0, 0.0, v=1.0), path, 0.0)
    assert out.steer_unclipped_rad == pytest.approx(math.atan(0.52 * math.sqrt(0.5)), abs=1e-12)
    assert out.steer_angle_rad == pytest.approx(0.35)
    assert out.saturated
