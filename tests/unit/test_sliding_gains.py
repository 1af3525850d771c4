"""The sliding-mode gain constants a11, a12, a0 derived from the vehicle parameters (docs/sliding-gains.md)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from avapp.config import Config
from avapp.pipeline.sliding_gains import (
    Envelope,
    SteadyState,
    derive_gains,
    gain_bound_rad,
    linear_gains,
    main,
    required_a0,
    sideslip_sign_speed_mps,
    steady_state,
    tightest_state,
)
from avapp.profiles import CONTROL_PROFILES, MODEL3, PROFILES, R2G
from avapp.sim.scenario import Pose2D, Scenario
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import SimWorld
from avapp.vehicle import VehicleParams


def _open_floor() -> Scenario:
    """An empty floor to drive circles on."""
    return Scenario(
        name="floor",
        description="an empty floor",
        vehicle="r2g",
        top_speed_mps=1.0,
        start=Pose2D(0.0, 0.0, 0.0),
        route_xy=np.array([[0.0, 0.0], [10.0, 0.0]]),
        cones_xy=np.zeros((0, 2)),
        obstacles=(),
        walls=(),
        max_duration_s=10.0,
        goal_tolerance_m=0.1,
        route_spacing_m=0.05,
    )


def _envelope(name: str) -> Envelope:
    """The envelope the profiles' constants are derived over: the default configuration's."""
    config = Config()
    control = config.control[name]
    return Envelope(
        min_speed_mps=control.sliding.min_speed_mps,
        top_speed_mps=control.speed.top_speed_mps,
        max_lateral_accel_mps2=config.watchdog.max_lateral_accel_mps2,
    )


def test_neutral_steer_car_has_no_sideslip_term_and_the_wheelbase() -> None:
    # lr Cr = lf Cf: a11 = 0, a12 = lf + lr^2 Cr / (lf Cf) = lf + lr = L.
    neutral = replace(
        R2G,
        cornering_stiffness_rear_n_per_rad=R2G.cg_to_front_m
        * R2G.cornering_stiffness_front_n_per_rad
        / R2G.cg_to_rear_m,
    )
    a11, a12 = linear_gains(neutral)
    assert a11 == pytest.approx(0.0, abs=1e-12)
    assert a12 == pytest.approx(neutral.wheelbase_m, abs=1e-12)


def test_linear_gains_by_hand() -> None:
    # lf = 1, lr = 2, Cf = 4, Cr = 1: lf Cf = 4, lr Cr = 2; a11 = 2 / 4, a12 = (1 x 4 + 4 x 1) / 4.
    car = replace(
        R2G,
        wheelbase_m=3.0,
        cg_to_front_m=1.0,
        cg_to_rear_m=2.0,
        cornering_stiffness_front_n_per_rad=4.0,
        cornering_stiffness_rear_n_per_rad=1.0,
    )
    assert linear_gains(car) == pytest.approx((0.5, 2.0), abs=1e-12)
    # R2G: lf Cf = 0.135 x 46 = 6.21, lr Cr = 0.122 x 59 = 7.198;
    # a11 = 0.988 / 6.21, a12 = (0.83835 + 0.878156) / 6.21.
    a11, a12 = linear_gains(R2G)
    assert a11 == pytest.approx(0.988 / 6.21, abs=1e-12)
    assert a12 == pytest.approx(1.716506 / 6.21, abs=1e-12)
    assert (round(a11, 3), round(a12, 3)) == (0.159, 0.276)
    # Model 3: lf Cf = 104241.6, lr Cr = 141449.7.
    assert linear_gains(MODEL3) == pytest.approx((37208.1 / 104241.6, 349962.743 / 104241.6), rel=1e-6)


def test_sideslip_sign_speed_by_hand() -> None:
    # v^2 = L Cr lr / (m lf) = 0.257 x 59 x 0.122 / (2 x 0.135) = 1.849886 / 0.27.
    assert sideslip_sign_speed_mps(R2G) == pytest.approx(math.sqrt(1.849886 / 0.27), rel=1e-9)
    assert sideslip_sign_speed_mps(MODEL3) == pytest.approx(12.01, abs=0.01)


def test_required_a0_by_hand() -> None:
    # v = 1, r = 1, beta = 0.1, delta = 0.5 with a11 = 1, a12 = 0.2: linear bound 0.1 + 0.2 = 0.3,
    # excess 0.2 over |beta| |r| = 0.1: a0 = 2 s.
    state = SteadyState(1.0, 1.0, 0.1, 1.0, 0.5, 1.0)
    assert required_a0(1.0, 0.2, [state]) == pytest.approx(2.0, abs=1e-12)
    assert gain_bound_rad(1.0, 0.2, 2.0, state) == pytest.approx(0.5, abs=1e-12)
    # Covered already: 0; an excess at beta = 0 cannot be covered.
    assert required_a0(1.0, 0.2, [replace(state, steer_rad=0.25)]) == 0.0
    assert required_a0(1.0, 0.2, [replace(state, sideslip_rad=0.0)]) == math.inf


def test_small_turn_is_the_linear_model() -> None:
    # At 0.05 m/s^2 the tyres are linear: the steering is the signed linear formula
    # beta (lf Cf - lr Cr) / (lf Cf) + a12 r / v, within the rear's combined slip (the
    # traction for the rolling resistance: 0.6 % on the R2-G, 0.1 % on the Model 3).
    for params, speed, share in ((R2G, 1.0, 0.0061), (MODEL3, 4.0, 0.0011)):
        state = steady_state(params, speed, 0.05)
        assert state is not None
        moment_front = params.cg_to_front_m * params.cornering_stiffness_front_n_per_rad
        moment_rear = params.cg_to_rear_m * params.cornering_stiffness_rear_n_per_rad
        linear = (
            state.sideslip_rad * (moment_front - moment_rear) / moment_front
            + linear_gains(params)[1] * state.yaw_rate_radps / speed
        )
        assert state.steer_rad / linear - 1.0 == pytest.approx(share, abs=1e-4)


@pytest.mark.parametrize(("params", "speed_mps", "steer_rad"), [(R2G, 1.2, 0.3), (MODEL3, 5.0, 0.3)])
def test_steady_state_is_the_simulated_cars(params: VehicleParams, speed_mps: float, steer_rad: float) -> None:
    """The equilibrium solved here is where the simulator's car settles at constant steer and speed."""
    world = SimWorld(_open_floor(), params)
    world.set_steer_command(steer_rad)
    world.set_motor_command(MotorMode.RPM, speed_mps * params.erpm_per_mps)
    for _ in range(1000):  # 10 s: many time constants of every state
        world.step(0.01)
    car = world.state
    speed = math.hypot(car.vx_mps, car.vy_mps)
    solved = steady_state(params, speed, speed * car.yaw_rate_radps)
    assert solved is not None
    assert solved.steer_rad == pytest.approx(car.steer_angle_rad, abs=2e-4)
    assert solved.sideslip_rad == pytest.approx(math.atan2(car.vy_mps, car.vx_mps), abs=2e-4)


@pytest.mark.parametrize(("name", "margin"), [("r2g", 0.091), ("model3", 0.268)])
def test_profile_constants_cover_the_nonlinear_steady_states(name: str, margin: float) -> None:
    params = PROFILES[name]
    sliding = CONTROL_PROFILES[name].sliding
    gains = derive_gains(params, _envelope(name))
    # 15 speeds x 20 accelerations; the rest lie beyond full lock at the low speeds.
    assert (len(gains.states), gains.unreached) == (279, 21)
    for state in gains.states:
        assert gain_bound_rad(sliding.a11, sliding.a12, sliding.a0, state) >= abs(state.steer_rad)
    # The tightest state: the top speed at the smallest turn, where the linear terms hold
    # |delta| with the slack the understeer leaves (a11 beta is of the other sign).
    state, least = tightest_state(gains, sliding.a11, sliding.a12, sliding.a0)
    assert least == pytest.approx(margin, abs=0.001)
    assert state.speed_mps == pytest.approx(CONTROL_PROFILES[name].speed.top_speed_mps)
    assert state.sideslip_rad > 0.0


@pytest.mark.parametrize("name", ["r2g", "model3"])
def test_profiles_hold_the_derived_values(name: str) -> None:
    gains = derive_gains(PROFILES[name], _envelope(name))
    sliding = CONTROL_PROFILES[name].sliding
    assert gains.rounded == (sliding.a11, sliding.a12, sliding.a0)
    # Below the speed at which the sideslip changes sign no a0 is needed.
    assert gains.a0 == 0.0
    assert gains.envelope.top_speed_mps < sideslip_sign_speed_mps(PROFILES[name])


def test_a0_is_needed_beyond_the_sideslip_sign_change() -> None:
    # The R2-G to 4 m/s passes 2.62 m/s, where beta = 0 while the tyres' excess is not:
    # the |beta| |r| form then needs a large a0 (12.6 s at the grid point next to it).
    gains = derive_gains(R2G, replace(_envelope("r2g"), top_speed_mps=4.0))
    assert gains.a0 == pytest.approx(12.586, abs=0.001)
    # Without a0 the linear terms fall short above the sign change (by 1.2 % at 4 m/s, 3 m/s^2) ...
    state, least = tightest_state(gains, gains.a11, gains.a12, 0.0)
    assert least == pytest.approx(-0.0118, abs=0.0001)
    assert (state.speed_mps, state.lateral_accel_mps2) == pytest.approx((4.0, 3.0))
    # ... and the a0 that covers them is set next to it, where |beta| |r| is smallest.
    worst = max(
        gains.states,
        key=lambda s: (
            (abs(s.steer_rad) - gain_bound_rad(gains.a11, gains.a12, 0.0, s)) / (abs(s.sideslip_rad) * s.yaw_rate_radps)
        ),
    )
    assert abs(worst.speed_mps - sideslip_sign_speed_mps(R2G)) < 0.1
    assert abs(worst.sideslip_rad) < 1e-4
    assert all(gain_bound_rad(gains.a11, gains.a12, gains.a0, s) >= abs(s.steer_rad) - 1e-12 for s in gains.states)


def test_cli_prints_the_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--vehicle", "r2g"]) == 0
    out = capsys.readouterr().out
    assert "vehicle r2g" in out
    assert "a11 = |lf Cf - lr Cr| / lf Cf       0.159" in out
    assert "a12 = (lf^2 Cf + lr^2 Cr) / lf Cf   0.276 m" in out
    assert "a0  = max excess / (|beta| |r|)     0.000 s" in out
    assert "279 solved, 21 beyond" in out
    assert main(["--vehicle", "kart"]) == 2
