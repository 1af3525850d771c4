"""Path follower: one lateral controller plus the speed PID on one route.

Per step: the lateral controller gives the steering and the look-ahead
point; the desired speed is eq. 5.4 with ``rho`` = distance from the CG to
that point, optionally capped by the curve limit ``sqrt(a_lat / |kappa|)``
at the look-ahead point and by the braking limit ``sqrt(2 a_dec (length -
progress))`` (both our additions, see :class:`SpeedParams`), and 0 once the
route is done.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from avapp.messages import VehicleState
from avapp.pipeline.lateral import LateralController, LateralOutput
from avapp.pipeline.longitudinal import (
    SpeedParams,
    SpeedPid,
    braking_speed_limit,
    curve_speed_limit,
    desired_speed,
)
from avapp.pipeline.path import Path


@dataclass(frozen=True, slots=True)
class FollowerOutput:
    """One follower step.

    ``steer_angle_rad`` (rad, + left, clipped; 0 once the route is done),
    ``duty`` (fraction), ``target_speed_mps`` (before the setpoint ramp),
    ``cross_track_error_m`` (+ when the car is left of the path),
    ``progress_m`` (arc length of the closest path point),
    ``steer_saturated``, ``route_done``, ``lateral`` (the full lateral step).
    """

    steer_angle_rad: float
    duty: float
    target_speed_mps: float
    cross_track_error_m: float
    progress_m: float
    steer_saturated: bool
    route_done: bool
    lateral: LateralOutput


class PathFollower:
    """Follow ``path`` with ``lateral`` steering and ``speed`` PID.

    ``route_done`` latches True once the CG is within ``goal_tolerance_m``
    of the end: ``progress >= length - tol`` and distance to the end point
    ``<= tol``, or the CG has crossed the end line (the normal to the last
    segment through the end point) while projecting on the last segment, so
    that a car passing the end wide of the tolerance still stops. Once done
    the target speed is 0 and the steering is straight: the look-ahead point
    sits on the end point and its bearing is meaningless.
    """

    def __init__(
        self,
        path: Path,
        lateral: LateralController,
        speed: SpeedPid,
        speed_params: SpeedParams,
        *,
        goal_tolerance_m: float,
    ) -> None:
        if not goal_tolerance_m > 0.0:
            raise ValueError(f"goal_tolerance_m must be > 0, got {goal_tolerance_m}")
        speed_params.validate()
        self.path = path
        self.lateral = lateral
        self.speed = speed
        self.speed_params = speed_params
        self.goal_tolerance_m = goal_tolerance_m
        pts = path.points
        self._end = (float(pts[-1, 0]), float(pts[-1, 1]))
        ex = float(pts[-1, 0] - pts[-2, 0])
        ey = float(pts[-1, 1] - pts[-2, 1])
        norm = math.hypot(ex, ey)
        self._end_dir = (ex / norm, ey / norm)
        self._route_done = False

    @property
    def route_done(self) -> bool:
        """Whether the end of the route has been reached (latched)."""
        return self._route_done

    def reset(self) -> None:
        """Start the route again (clears the controllers and the done latch)."""
        self.lateral.reset()
        self.speed.reset()
        self._route_done = False

    def _reached_end(self, state: VehicleState, progress_m: float, index: int) -> bool:
        tol = self.goal_tolerance_m
        dx = state.x_m - self._end[0]
        dy = state.y_m - self._end[1]
        if progress_m >= self.path.length_m - tol and dx * dx + dy * dy <= tol * tol:
            return True
        return index == self.path.n_segments - 1 and dx * self._end_dir[0] + dy * self._end_dir[1] >= 0.0

    def step(self, state: VehicleState, now_s: float) -> FollowerOutput:
        """One control step at ``now_s`` (s)."""
        lat = self.lateral.step(state, self.path, now_s)
        proj = lat.projection
        if not self._route_done and self._reached_end(state, proj.s_m, proj.index):
            self._route_done = True
        sp = self.speed_params
        if self._route_done:
            target = 0.0
            steer = 0.0
        else:
            rho = math.hypot(lat.lookahead_xy[0] - state.x_m, lat.lookahead_xy[1] - state.y_m)
            target = desired_speed(rho, sp.gamma_p_per_s, sp.lambda_mps, sp.top_speed_mps)
            if sp.lateral_accel_limit_mps2 > 0.0:
                kappa = self.path.curvature_at(lat.lookahead_s_m)
                target = min(target, curve_speed_limit(kappa, sp.lateral_accel_limit_mps2))
            if sp.end_braking:
                target = min(target, braking_speed_limit(self.path.length_m - proj.s_m, sp.max_decel_mps2))
            steer = lat.steer_angle_rad
        out = self.speed.step(target, state.speed_mps, now_s)
        return FollowerOutput(
            steer_angle_rad=steer,
            duty=out.duty,
            target_speed_mps=target,
            cross_track_error_m=proj.cross_track_error_m,
            progress_m=proj.s_m,
            steer_saturated=lat.saturated and not self._route_done,
            route_done=self._route_done,
            lateral=lat,
        )
