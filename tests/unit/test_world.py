"""SimWorld: rigid-body integration, steady cornering, determinism, collisions, clearance."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from avapp.profiles import MODEL3, R2G
from avapp.sim.scenario import Box, Pose2D, Scenario, Wall
from avapp.sim.vehicle_model import AIR_DENSITY_KGPM3, GRAVITY_MPS2, MotorMode
from avapp.sim.world import (
    CONE_BASE_M,
    CONE_HEIGHT_M,
    TACHO_STEPS_PER_ELECTRICAL_REV,
    CarState,
    SimWorld,
)
from avapp.vehicle import VehicleParams

ORIGIN = Pose2D(0.0, 0.0, 0.0)


def make_scenario(
    *,
    cones: list[tuple[float, float]] | None = None,
    obstacles: tuple[Box, ...] = (),
    walls: tuple[Wall, ...] = (),
    start: Pose2D = ORIGIN,
) -> Scenario:
    return Scenario(
        name="test",
        description="test",
        vehicle="r2g",
        top_speed_mps=1.0,
        start=start,
        route_xy=np.array([[0.0, 0.0], [10.0, 0.0]]),
        cones_xy=np.array(cones if cones else np.zeros((0, 2)), dtype=np.float64).reshape(-1, 2),
        obstacles=obstacles,
        walls=walls,
        max_duration_s=10.0,
        goal_tolerance_m=0.1,
        route_spacing_m=0.05,
    )


def drive_circle(speed_mps: float, steer_rad: float, params: VehicleParams = R2G, steps: int = 800) -> CarState:
    world = SimWorld(make_scenario(), params)
    world.set_steer_command(steer_rad)
    world.set_motor_command(MotorMode.RPM, speed_mps * params.erpm_per_mps)
    for _ in range(steps):  # 8 s: several time constants of every state
        world.step(0.01)
    return world.state


def test_starts_at_scenario_pose_at_rest() -> None:
    world = SimWorld(make_scenario(start=Pose2D(1.0, 2.0, 0.5)), R2G)
    state = world.state
    assert (state.x_m, state.y_m, state.yaw_rad) == pytest.approx((1.0, 2.0, 0.5), abs=1e-12)
    assert (state.vx_mps, state.vy_mps, state.yaw_rate_radps, state.time_s) == (0.0, 0.0, 0.0, 0.0)


def test_parked_car_with_wheels_turned_stays_put() -> None:
    world = SimWorld(make_scenario(), R2G)
    world.set_steer_command(0.5)
    for _ in range(100):
        world.step(0.01)
    state = world.state
    assert math.hypot(state.x_m, state.y_m) < 1e-9
    assert state.steer_angle_rad == pytest.approx(0.5, abs=R2G.servo_deadband_rad)


def test_straight_line_speed_where_the_motor_balances_the_resistance() -> None:
    world = SimWorld(make_scenario(), R2G)
    duty = 0.125
    world.set_motor_command(MotorMode.DUTY, duty)
    for _ in range(300):
        world.step(0.01)
    state = world.state
    # Steady: k i = c_rr m g + rho CdA v^2 / 2, the winding takes i (R_m + R_b d^2) of d V_oc.
    k = R2G.motor_force_n_per_a
    resist_n = R2G.rolling_resistance_coeff * R2G.mass_kg * GRAVITY_MPS2 + 0.5 * AIR_DENSITY_KGPM3 * R2G.drag_area_m2
    current_a = resist_n / k
    resistance_ohm = R2G.motor_resistance_ohm + R2G.battery_resistance_ohm * duty**2
    wheel_mps = (duty * R2G.battery_voltage_v - current_a * resistance_ohm) / k
    assert state.wheel_speed_mps == pytest.approx(wheel_mps, rel=2e-3)
    assert state.motor_current_a == pytest.approx(current_a, rel=0.02)
    assert state.input_voltage_v < R2G.battery_voltage_v
    # The tyre slips a little to pull: the car is a fraction of a percent slower.
    assert 0.98 * state.wheel_speed_mps < state.vx_mps < state.wheel_speed_mps
    assert state.y_m == 0.0 and state.yaw_rad == 0.0
    assert state.duty_applied == duty
    assert state.erpm == pytest.approx(state.wheel_speed_mps * R2G.erpm_per_mps, rel=1e-12)


def test_tachometer_counts_six_steps_per_electrical_rev() -> None:
    world = SimWorld(make_scenario(), R2G)
    world.set_motor_command(MotorMode.DUTY, 0.125)
    distance_m = 0.0
    for _ in range(200):
        world.step(0.01)
        distance_m += world.state.wheel_speed_mps * 0.01
    expected = distance_m * R2G.erpm_per_mps / 60.0 * TACHO_STEPS_PER_ELECTRICAL_REV
    assert world.state.tachometer == pytest.approx(expected, rel=0.01)


def test_low_speed_circle_matches_kinematic_bicycle() -> None:
    steer_rad = 0.2
    state = drive_circle(0.5, steer_rad)
    radius_rear_m = R2G.wheelbase_m / math.tan(steer_rad)  # rear axle radius
    radius_cg_m = math.hypot(radius_rear_m, R2G.cg_to_rear_m)
    measured_m = math.hypot(state.vx_mps, state.vy_mps) / state.yaw_rate_radps
    assert measured_m == pytest.approx(radius_cg_m, rel=0.05)


def linear_sideslip_rad(state: CarState, params: VehicleParams) -> float:
    """Steady-state sideslip of the linear bicycle, beta = lr/R - m lf v^2 / (C_r L R).

    From the rear axle: alpha_r = (vy - lr r) / v must give Fy_r = -C_r alpha_r
    = m v r lf / L (the rear's share of the centripetal force), so
    vy / v = lr / R - m lf v^2 / (C_r L R) with R = v / r.
    """
    speed_mps = math.hypot(state.vx_mps, state.vy_mps)
    radius_m = speed_mps / state.yaw_rate_radps
    return params.cg_to_rear_m / radius_m - params.mass_kg * params.cg_to_front_m * speed_mps**2 / (
        params.cornering_stiffness_rear_n_per_rad * params.wheelbase_m * radius_m
    )


def test_sideslip_positive_in_slow_left_turn() -> None:
    # Slow: the rear tyres barely slip, the rear axle moves along the heading
    # and the CG (ahead of it) moves towards the inside: velocity left of
    # the heading, beta = atan2(vy, vx) > 0, about lr / R = 0.096 rad.
    state = drive_circle(0.5, 0.2)
    beta_rad = math.atan2(state.vy_mps, state.vx_mps)
    assert beta_rad > 0.0
    assert beta_rad == pytest.approx(linear_sideslip_rad(state, R2G), rel=0.1)


def test_sideslip_negative_in_fast_left_turn() -> None:
    # Fast (4 m/s, R ~ 6 m, 2.7 m/s^2): the rear slip needed for the
    # centripetal force dominates and the nose points inside: beta < 0.
    # The sign changes at v^2 = lr C_r L / (m lf) = (2.6 m/s)^2 for the R2-G.
    state = drive_circle(4.0, 0.05)
    beta_rad = math.atan2(state.vy_mps, state.vx_mps)
    assert beta_rad < 0.0
    assert beta_rad == pytest.approx(linear_sideslip_rad(state, R2G), rel=0.15)


def test_left_steer_turns_left() -> None:
    state = drive_circle(1.0, 0.2)
    assert state.yaw_rate_radps > 0.0


def command_sequence(world: SimWorld) -> list[CarState]:
    states = []
    for k in range(400):
        world.set_steer_command(0.3 * math.sin(0.05 * k))
        world.set_motor_command(MotorMode.DUTY if k < 300 else MotorMode.BRAKE, 0.2 if k < 300 else 10.0)
        world.step(0.01)
        states.append(world.state)
    return states


def test_deterministic_bit_for_bit() -> None:
    scenario = make_scenario(cones=[(1.0, 0.3), (2.0, -0.3)], obstacles=(Box(3.0, 1.0, 0.5, 0.5, 0.3),))
    first = command_sequence(SimWorld(scenario, R2G))
    second = command_sequence(SimWorld(scenario, R2G))
    assert first == second


def test_cone_collision_counted_once_per_contact() -> None:
    world = SimWorld(make_scenario(cones=[(1.0, 0.0), (2.0, 0.05), (1.5, 1.0)]), R2G)
    world.set_motor_command(MotorMode.DUTY, 0.125)  # 1 m/s, straight through two cones
    for _ in range(300):
        world.step(0.01)
    assert world.collisions == 2
    assert [(kind, index) for _, kind, index in world.collision_events] == [("cone", 0), ("cone", 1)]
    # First contact when the front (0.215 m ahead of the CG) reaches the cone's near face.
    contact_x_m = 1.0 - CONE_BASE_M / 2 - R2G.body_length_m / 2
    assert 0.0 < world.collision_events[0][0] < contact_x_m + 0.3
    # Cones do not stop the car.
    assert world.state.x_m > 2.5


def test_wall_is_solid_and_counted() -> None:
    world = SimWorld(make_scenario(walls=(Wall(1.0, -1.0, 1.0, 1.0, 0.1),)), R2G)
    world.set_motor_command(MotorMode.DUTY, 0.125)
    for _ in range(300):
        world.step(0.01)
    assert world.collisions >= 1
    assert world.collision_events[0][1:] == ("wall", 0)
    assert world.state.x_m < 1.0 - 0.05 - R2G.body_length_m / 2 + 0.02


def test_clearance_exact_and_decreasing_towards_a_box() -> None:
    world = SimWorld(make_scenario(obstacles=(Box(3.0, 0.0, 0.5, 0.5, 0.0),)), R2G)
    assert world.clearance_m() == pytest.approx(3.0 - 0.25 - R2G.body_length_m / 2, abs=1e-9)
    world.set_motor_command(MotorMode.DUTY, 0.1)
    previous_m = world.clearance_m()
    for _ in range(150):
        world.step(0.01)
        clearance_m = world.clearance_m()
        assert clearance_m < previous_m
        previous_m = clearance_m
    assert previous_m == pytest.approx(3.0 - 0.25 - R2G.body_length_m / 2 - world.state.x_m, abs=1e-9)


def test_clearance_to_wall_cone_and_rotated_car() -> None:
    wall_world = SimWorld(make_scenario(walls=(Wall(-5.0, 1.0, 5.0, 1.0, 0.2),)), R2G)
    assert wall_world.clearance_m() == pytest.approx(1.0 - 0.1 - R2G.body_width_m / 2, abs=1e-9)
    # Car turned 90 degrees: its length now points at the wall.
    turned = SimWorld(make_scenario(walls=(Wall(-5.0, 1.0, 5.0, 1.0, 0.2),), start=Pose2D(0, 0, math.pi / 2)), R2G)
    assert turned.clearance_m() == pytest.approx(1.0 - 0.1 - R2G.body_length_m / 2, abs=1e-9)
    cone_world = SimWorld(make_scenario(cones=[(0.0, -0.5), (5.0, 5.0)]), R2G)
    assert cone_world.clearance_m() == pytest.approx(0.5 - CONE_BASE_M / 2 - R2G.body_width_m / 2, abs=1e-9)


def test_clearance_far_and_empty() -> None:
    far = SimWorld(make_scenario(cones=[(30.0, 40.0)]), R2G)
    assert far.clearance_m() == pytest.approx(math.hypot(30.0 - 0.025 - 0.215, 40.0 - 0.025 - 0.095), abs=1e-9)
    assert SimWorld(make_scenario(), R2G).clearance_m() == math.inf


def test_clearance_zero_on_contact() -> None:
    world = SimWorld(make_scenario(cones=[(0.2, 0.0)]), R2G)
    assert world.clearance_m() == 0.0


def test_non_finite_commands_are_neutral() -> None:
    world = SimWorld(make_scenario(), R2G)
    world.set_steer_command(math.nan)
    world.set_motor_command(MotorMode.CURRENT, math.inf)
    world.step(0.5)
    state = world.state
    assert state.steer_angle_rad == 0.0
    assert state.wheel_speed_mps == 0.0
    assert state.duty_applied == 0.0


def test_step_remainder_is_a_short_substep() -> None:
    world = SimWorld(make_scenario(), R2G)
    world.step(0.011)
    assert world.time_s == pytest.approx(0.011, abs=1e-12)
    world.step(0.01)
    assert world.time_s == pytest.approx(0.021, abs=1e-12)


def _inside_box(points: npt.NDArray[Any], cx: float, cy: float, yaw: float, half_l: float, half_w: float) -> Any:
    rel = points - np.array([cx, cy])
    c, s = math.cos(yaw), math.sin(yaw)
    return (np.abs(rel @ np.array([c, s])) <= half_l) & (np.abs(rel @ np.array([-s, c])) <= half_w)


def _outline(cx: float, cy: float, yaw: float, half_l: float, half_w: float, step_m: float) -> npt.NDArray[Any]:
    """Points every ``step_m`` along an oriented rectangle's edges, map frame."""
    edge_l = np.linspace(-half_l, half_l, max(2, round(2 * half_l / step_m) + 1))
    edge_w = np.linspace(-half_w, half_w, max(2, round(2 * half_w / step_m) + 1))
    local = np.vstack(
        (
            np.column_stack((edge_l, np.full_like(edge_l, half_w))),
            np.column_stack((edge_l, np.full_like(edge_l, -half_w))),
            np.column_stack((np.full_like(edge_w, half_l), edge_w)),
            np.column_stack((np.full_like(edge_w, -half_l), edge_w)),
        )
    )
    c, s = math.cos(yaw), math.sin(yaw)
    points: npt.NDArray[Any] = local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])
    return points


def brute_force_cone_clearance_m(world: SimWorld) -> float:
    """Distance between the car's outline and every cone's, both sampled every 1 mm; 0 on overlap."""
    state = world.state
    half_l, half_w = R2G.body_length_m / 2, R2G.body_width_m / 2
    car = _outline(state.x_m, state.y_m, state.yaw_rad, half_l, half_w, 0.001)
    best_m = math.inf
    centres = world.cone_positions_xy
    centre_m = np.hypot(centres[:, 0] - state.x_m, centres[:, 1] - state.y_m)
    # Only cones whose centres are near the nearest one's can hold the closest outline.
    near = centre_m <= centre_m.min() + 2 * math.hypot(half_l, half_w) + CONE_HEIGHT_M
    for (x, y), yaw, knocked in zip(centres[near], world.cone_yaws_rad[near], world.cone_knocked[near], strict=True):
        cone_l = CONE_HEIGHT_M / 2 if knocked else CONE_BASE_M / 2
        cone = _outline(float(x), float(y), float(yaw), cone_l, CONE_BASE_M / 2, 0.001)
        if (
            _inside_box(car, float(x), float(y), float(yaw), cone_l, CONE_BASE_M / 2).any()
            or _inside_box(cone, state.x_m, state.y_m, state.yaw_rad, half_l, half_w).any()
        ):
            return 0.0
        gaps = np.hypot(*(car[:, None, :] - cone[None, :, :]).transpose(2, 0, 1))
        best_m = min(best_m, float(gaps.min()))
    return best_m


def test_clearance_matches_brute_force_along_a_wandering_drive() -> None:
    rng = np.random.default_rng(7)
    cones = [(float(x), float(y)) for x, y in rng.uniform(-3.0, 3.0, size=(60, 2)) if math.hypot(x, y) > 0.6]
    world = SimWorld(make_scenario(cones=cones), R2G)
    world.set_motor_command(MotorMode.DUTY, 0.1)
    for k in range(400):
        world.set_steer_command(0.5 * math.sin(0.02 * k))
        world.step(0.01)
        if k % 10 == 0:
            assert world.clearance_m() == pytest.approx(brute_force_cone_clearance_m(world), abs=1.5e-3)
    # The drive did hit and move cones: the clearance followed them.
    assert world.cone_contacts > 0
    assert np.any(np.hypot(*(world.cone_positions_xy - np.array(cones)).T) > 0.01)


def test_clearance_from_the_shapes_found_near_is_the_fresh_search_to_the_bit() -> None:
    """The shapes near the car, found once and reused while nothing moves, give the fresh query's answer."""
    rng = np.random.default_rng(13)
    cones = [(float(x), float(y)) for x, y in rng.uniform(-3.0, 3.0, size=(80, 2)) if math.hypot(x, y) > 0.6]
    scenario = make_scenario(
        cones=cones,
        obstacles=(Box(2.0, 1.5, 0.4, 0.3, 0.3),),
        walls=(Wall(-3.5, -3.5, 3.5, -3.5, 0.05),),
    )
    reused, fresh = SimWorld(scenario, R2G), SimWorld(scenario, R2G)
    for world in (reused, fresh):
        world.set_motor_command(MotorMode.DUTY, 0.12)
    for k in range(500):
        for world in (reused, fresh):
            world.set_steer_command(0.5 * math.sin(0.02 * k))
            world.step(0.01)
        fresh._near = None  # every call asks the space again
        assert reused.clearance_m() == fresh.clearance_m()
    assert reused.cone_contacts > 0  # cones were hit, pushed and came to rest meanwhile


# --- actuator timing ------------------------------------------------------------


@pytest.mark.parametrize("params", [R2G, MODEL3])
def test_the_servos_substep_is_steer_step_to_the_bit(params: VehicleParams) -> None:
    """The world's servo over one substep, its constants worked out once, is ``steer_step`` exactly."""
    from avapp.sim.vehicle_model import steer_step

    world = SimWorld(make_scenario(), params)
    rng = np.random.default_rng(9)
    for angle, target in rng.uniform(-1.0, 1.0, size=(5000, 2)).tolist():
        for goal in (target, angle, angle + 1e-4, params.max_steer_rad, -5.0):
            expected = steer_step(angle, goal, world._substep_s, params)
            assert world._steer_substep(angle, goal) == expected


def test_servo_takes_commands_only_at_its_pwm_frames_after_its_delay() -> None:
    params = dataclasses.replace(R2G, servo_update_hz=50.0, servo_delay_s=0.005)
    world = SimWorld(make_scenario(), params, substep_s=0.001)
    world.step(0.001)  # the frame at t = 0 has gone out with the straight command
    world.set_steer_command(0.3)
    angles = []
    for _ in range(40):
        world.step(0.001)
        angles.append(world.state.steer_angle_rad)
    # Next frame at 20 ms, acted on from 25 ms: nothing moves before.
    moved = [i for i, angle in enumerate(angles) if angle != 0.0]
    assert moved and round(world.time_s, 6) == 0.041
    first_s = 0.002 + moved[0] * 0.001
    assert first_s == pytest.approx(0.026, abs=1e-9)  # the substep after the one starting at 25 ms


def test_servo_command_between_frames_is_missed_until_the_next() -> None:
    world = SimWorld(make_scenario(), R2G, substep_s=0.0025)
    world.step(0.005)
    world.set_steer_command(0.2)
    world.step(0.005)
    world.set_steer_command(0.0)  # withdrawn before the 20 ms frame
    world.step(0.05)
    assert world.state.steer_angle_rad == 0.0


# --- cones as bodies -----------------------------------------------------------


def test_slow_push_slides_a_cone_without_knocking_it() -> None:
    world = SimWorld(make_scenario(cones=[(0.5, 0.0)]), R2G)
    world.set_motor_command(MotorMode.RPM, 0.3 * R2G.erpm_per_mps)  # 0.3 m/s, below the tip speed
    for _ in range(300):
        world.step(0.01)
    assert world.collisions == 1 and world.cone_contacts == 1
    assert not world.cone_knocked[0]
    # Pushed ahead of the bumper: its near face at the car's front.
    x_m, y_m = world.cone_positions_xy[0]
    front_m = world.state.x_m + R2G.body_length_m / 2
    assert x_m == pytest.approx(front_m + CONE_BASE_M / 2, abs=0.01)
    assert abs(y_m) < 0.02


def test_fast_hit_knocks_a_cone_over_and_it_stays_where_it_fell() -> None:
    world = SimWorld(make_scenario(cones=[(1.0, 0.1)]), R2G)
    world.set_motor_command(MotorMode.DUTY, 0.25)  # 2 m/s, past the cone's side
    for _ in range(150):
        world.step(0.01)
    assert world.cone_knocked[0]
    assert [index for _, index in world.knock_events] == [0]
    assert world.collisions >= 1 and world.collision_events[0][1:] == ("cone", 0)
    lying_xy = world.cone_positions_xy[0].copy()
    assert math.hypot(*(lying_xy - np.array([1.0, 0.1]))) > 0.03
    world.set_motor_command(MotorMode.BRAKE, 20.0)
    for _ in range(300):
        world.step(0.01)
    np.testing.assert_array_equal(world.cone_positions_xy[0], lying_xy)  # at rest where it fell


def test_pushed_cone_hits_the_next_and_every_contact_counts() -> None:
    world = SimWorld(make_scenario(cones=[(0.5, 0.0), (0.62, 0.0)]), R2G)
    world.set_motor_command(MotorMode.RPM, 0.3 * R2G.erpm_per_mps)
    for _ in range(300):
        world.step(0.01)
    # The car touches the first, the first the second (then the car may touch it too).
    assert world.cone_contacts >= 2
    counts = world.cone_contact_counts
    assert counts[0] >= 1 and counts[1] >= 1
    assert world.cone_positions_xy[1][0] > 0.7


def test_cone_positions_are_each_bodys_own_while_cones_are_hit_and_knocked() -> None:
    """The positions read for all cones at once are those of each cone body, pushed or lying."""
    rng = np.random.default_rng(11)
    cones = [(float(x), float(y)) for x, y in rng.uniform(-2.0, 2.0, size=(40, 2)) if math.hypot(x, y) > 0.6]
    world = SimWorld(make_scenario(cones=cones), R2G)
    world.set_motor_command(MotorMode.DUTY, 0.3)
    for k in range(300):
        world.set_steer_command(0.6 * math.sin(0.03 * k))
        world.step(0.01)
        if k % 5 == 0:
            each = np.array([tuple(body.position) for body in world._cone_bodies], dtype=np.float64)
            np.testing.assert_array_equal(world.cone_positions_xy, each)
    assert world.cone_contacts > 0 and world.knock_events


def test_cones_at_rest_cost_nothing_and_report_their_layout() -> None:
    cones = [(float(x), 3.0) for x in range(100)]
    world = SimWorld(make_scenario(cones=cones), R2G)
    world.set_motor_command(MotorMode.DUTY, 0.125)
    for _ in range(100):
        world.step(0.01)
    np.testing.assert_array_equal(world.cone_positions_xy, np.array(cones))
    assert not world.cone_knocked.any()
    assert world.cone_contacts == 0
    np.testing.assert_array_equal(world.cones_xy, np.array(cones))  # the layout, unchanged


# --- handling ------------------------------------------------------------------


def steady_understeer_deg_per_g(params: VehicleParams, speed_mps: float, steer_rad: float) -> tuple[float, float]:
    """(understeer gradient, lateral acceleration in g) of a steady circle: K = (delta - L / R) / a_y."""
    state = drive_circle(speed_mps, steer_rad, params, steps=2000)
    speed = math.hypot(state.vx_mps, state.vy_mps)
    radius_m = speed / state.yaw_rate_radps
    lateral_mps2 = speed * state.yaw_rate_radps
    gradient = (state.steer_angle_rad - params.wheelbase_m / radius_m) / lateral_mps2
    return math.degrees(gradient) * GRAVITY_MPS2, lateral_mps2 / GRAVITY_MPS2


def test_model3_understeers_as_its_tyres_say_and_more_at_the_limit() -> None:
    linear = MODEL3.understeer_gradient_rad_per_mps2 * GRAVITY_MPS2 * 180.0 / math.pi
    low, low_g = steady_understeer_deg_per_g(MODEL3, 10.0, 0.05)
    high, high_g = steady_understeer_deg_per_g(MODEL3, 20.0, 0.05)
    assert low_g < 0.2 and high_g > 0.4
    assert low == pytest.approx(linear, rel=0.05)
    # Load transfer to the outer wheels costs the front (60 % of the roll stiffness) more grip.
    assert high > low + 0.1


def test_acceleration_never_beats_the_friction() -> None:
    # Full lock at half duty from rest: wheelspin, then a power slide. The
    # tyres (friction ellipse, mu 1.0 both ways) plus the rolling resistance
    # can give the body at most (mu + c_rr) g, whatever it does.
    world = SimWorld(make_scenario(), R2G)
    world.set_motor_command(MotorMode.DUTY, 0.5)
    world.set_steer_command(0.6)
    dt_s = 0.01
    peak_mps2 = 0.0
    last: tuple[float, float] | None = None
    for _ in range(400):
        world.step(dt_s)
        state = world.state
        c, s = math.cos(state.yaw_rad), math.sin(state.yaw_rad)
        velocity = (c * state.vx_mps - s * state.vy_mps, s * state.vx_mps + c * state.vy_mps)
        if last is not None:
            peak_mps2 = max(peak_mps2, math.hypot(velocity[0] - last[0], velocity[1] - last[1]) / dt_s)
        last = velocity
    limit_mps2 = (R2G.tire_friction_long_coeff + R2G.rolling_resistance_coeff) * GRAVITY_MPS2
    assert 0.5 * limit_mps2 < peak_mps2 <= limit_mps2
