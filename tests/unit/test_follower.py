"""Closed-loop checks of PathFollower against a tiny kinematic-bicycle plant."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from avapp.messages import VehicleState
from avapp.pipeline.follower import FollowerOutput, PathFollower
from avapp.pipeline.lateral import SlidingModeParams, make_lateral_controller
from avapp.pipeline.longitudinal import SpeedParams, SpeedPid
from avapp.pipeline.path import Path
from tests.unit import param_sets
from tests.unit.param_sets import MAX_STEER_RAD, PURSUIT, STUDY_SLIDING, WHEELBASE_M

LR_M = 0.13  # CG halfway between the axles
NO_LOAD_SPEED_MPS = 10.0  # speed at full duty; feed-forward = 1 / this
MOTOR_TAU_S = 0.3
STEER_RATE_RADPS = 6.0  # servo slew
CONTROL_DT_S = 0.02  # 50 Hz
PLANT_SUBSTEPS = 4


@dataclass
class Bicycle:
    """Kinematic bicycle, state at the CG: x, y (m), yaw (rad), v (m/s), delta (rad)."""

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0
    v_mps: float = 0.0
    steer_rad: float = 0.0

    def state(self, now_s: float) -> VehicleState:
        beta = math.atan(LR_M / WHEELBASE_M * math.tan(self.steer_rad))
        return VehicleState(
            stamp_s=now_s,
            x_m=self.x_m,
            y_m=self.y_m,
            yaw_rad=self.yaw_rad,
            vx_mps=self.v_mps * math.cos(beta),
            vy_mps=self.v_mps * math.sin(beta),
            yaw_rate_radps=self.v_mps * math.cos(beta) * math.tan(self.steer_rad) / WHEELBASE_M,
            steer_angle_rad=self.steer_rad,
        )

    def advance(self, steer_cmd_rad: float, duty: float, dt_s: float) -> None:
        h = dt_s / PLANT_SUBSTEPS
        for _ in range(PLANT_SUBSTEPS):
            ds = max(-STEER_RATE_RADPS * h, min(STEER_RATE_RADPS * h, steer_cmd_rad - self.steer_rad))
            self.steer_rad += ds
            beta = math.atan(LR_M / WHEELBASE_M * math.tan(self.steer_rad))
            self.x_m += self.v_mps * math.cos(self.yaw_rad + beta) * h
            self.y_m += self.v_mps * math.sin(self.yaw_rad + beta) * h
            self.yaw_rad += self.v_mps * math.cos(beta) * math.tan(self.steer_rad) / WHEELBASE_M * h
            self.v_mps += (duty * NO_LOAD_SPEED_MPS - self.v_mps) / MOTOR_TAU_S * h


def straight_arc_path(straight_m: float, radius_m: float, angle_rad: float, tail_m: float) -> Path:
    """Straight along +x, a LEFT arc of ``radius_m`` through ``angle_rad``, then a straight tail."""
    spacing = 0.1
    xs = np.arange(0.0, straight_m, spacing)
    pts = [np.column_stack([xs, np.zeros_like(xs)])]
    th = np.arange(0.0, angle_rad, spacing / radius_m)
    pts.append(np.column_stack([straight_m + radius_m * np.sin(th), radius_m * (1.0 - np.cos(th))]))
    end = np.array([straight_m + radius_m * math.sin(angle_rad), radius_m * (1.0 - math.cos(angle_rad))])
    u = np.array([math.cos(angle_rad), math.sin(angle_rad)])
    ts = np.arange(0.0, tail_m + 1e-9, spacing)
    pts.append(end + ts[:, None] * u)
    return Path(np.vstack(pts))


SPEED = replace(
    param_sets.SPEED,
    feedforward_duty_per_mps=1.0 / NO_LOAD_SPEED_MPS,
    kp_duty_per_mps=0.4,
    ki_duty_per_m=0.2,
    max_duty=0.8,
)
# The study's values with the kinematic feed-forward and a 50 ms heading-rate filter.
SLIDING = replace(STUDY_SLIDING, feedforward="kinematic", heading_rate_filter_s=0.05)


def run(
    path: Path,
    name: str,
    *,
    sliding: SlidingModeParams = SLIDING,
    speed: SpeedParams = SPEED,
    start: Bicycle | None = None,
    duration_s: float = 20.0,
) -> tuple[list[FollowerOutput], Bicycle]:
    car = start if start is not None else Bicycle()
    follower = PathFollower(
        path,
        make_lateral_controller(name, sliding, PURSUIT, wheelbase_m=WHEELBASE_M, max_steer_rad=MAX_STEER_RAD),
        SpeedPid(speed),
        speed,
        goal_tolerance_m=0.2,
    )
    outs: list[FollowerOutput] = []
    now = 0.0
    for _ in range(int(duration_s / CONTROL_DT_S)):
        out = follower.step(car.state(now), now)
        outs.append(out)
        car.advance(out.steer_angle_rad, out.duty, CONTROL_DT_S)
        now += CONTROL_DT_S
    return outs, car


# 10 m straight, 90 deg LEFT arc of R = 10 m, 10 m tail: length = 20 + 5 pi = 35.708 m.
PATH = straight_arc_path(10.0, 10.0, math.pi / 2, 10.0)


def _end_distance(car: Bicycle, path: Path) -> float:
    ex, ey = path.end_xy
    return math.hypot(car.x_m - ex, car.y_m - ey)


def _max_cte_before_end(outs: list[FollowerOutput], path: Path) -> float:
    # Past the end the projection clamps to the end point; that is the stop
    # overshoot, checked separately.
    return max(abs(o.cross_track_error_m) for o in outs if o.progress_m < path.length_m - 0.5)


def test_path_length_as_built() -> None:
    assert PATH.length_m == pytest.approx(20.0 + 5.0 * math.pi, abs=0.02)


@pytest.mark.parametrize("name", ["sliding", "pursuit"])
def test_follows_straight_and_arc_then_stops(name: str) -> None:
    outs, car = run(PATH, name)
    # Sliding mode aims at the chord to a point L ahead: on an arc it settles
    # about L^2 / (2 R) = 4 / 20 = 0.2 m inside. Pure pursuit (Ld = 0.4 * 5 = 2 m)
    # steers on the curvature and stays within a few cm.
    bound = 0.3 if name == "sliding" else 0.1
    assert _max_cte_before_end(outs, PATH) < bound
    assert max(o.target_speed_mps for o in outs) == pytest.approx(5.0, abs=1e-9)
    assert outs[-1].route_done
    assert outs[-1].target_speed_mps == 0.0
    assert abs(car.v_mps) < 0.05
    # Stop overshoot from the motor lag (tau = 0.3 s) past the 0.2 m tolerance.
    assert _end_distance(car, PATH) < 0.4
    first_done = next(i for i, o in enumerate(outs) if o.route_done)
    assert all(o.route_done for o in outs[first_done:])  # latched
    assert not any(o.steer_saturated for o in outs)


@pytest.mark.parametrize("name", ["sliding", "pursuit"])
def test_recovers_from_lateral_offset(name: str) -> None:
    path = Path([[0.0, 0.0], [40.0, 0.0]])
    outs, car = run(path, name, start=Bicycle(y_m=0.5), duration_s=4.0)
    assert outs[0].cross_track_error_m == pytest.approx(0.5)
    assert abs(car.y_m) < 0.05
    assert abs(car.yaw_rad) < 0.05


def test_study_feedforward_chatters_on_the_arc() -> None:
    # At 5 m/s on R = 10 m, dpsi_d/dt ~ v / R = 0.5 rad/s: the study's
    # v * dpsi_d/dt asks for ~2.5 rad against 0.35 rad of steering, so the
    # steering bangs between the limits; the kinematic W * dpsi_d/dt / v gives
    # the 0.026 rad the bicycle needs.
    study, _ = run(PATH, "sliding", sliding=replace(SLIDING, feedforward="study"))
    kinematic, _ = run(PATH, "sliding")
    assert sum(o.steer_saturated for o in study) > 100
    assert sum(o.steer_saturated for o in kinematic) == 0
    assert _max_cte_before_end(study, PATH) > 2.0 * _max_cte_before_end(kinematic, PATH)
    sign_flips = sum(
        1 for a, b in itertools.pairwise(study) if a.steer_angle_rad * b.steer_angle_rad < 0 and a.steer_saturated
    )
    assert sign_flips >= 4


def test_curve_speed_limit_slows_in_the_arc() -> None:
    speed = replace(SPEED, lateral_accel_limit_mps2=1.0)  # sqrt(1.0 * 10) = 3.162 m/s
    outs, _ = run(PATH, "pursuit", speed=speed)
    in_arc = [o.target_speed_mps for o in outs if 13.0 < o.progress_m < 22.0]
    assert max(in_arc) == pytest.approx(math.sqrt(10.0), abs=0.1)
