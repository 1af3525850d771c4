"""The collision watchdog: every command judged against what the car knows is around it.

Each tick (100 Hz, before the safety gate) it takes the command the gate is
about to judge (the driver modes' blend, or the controller's) and sweeps the
car's footprint along the command's curvature, the way the car would go, as
far as it could need to stop from the top speed. The first contact with a
known obstacle gives the free distance ``f``; the speed from which the car
still stops before it is the root of

    v^2 / (2 a) + t_react v + margin = f

(``a`` the braking deceleration, ``t_react`` the reaction time plus the age
of the speed reading). Above that speed the gate brakes; below it the duty is
capped so that the car cannot speed up past it. A command that steers or
reverses away has its own arc, clear of the obstacle, so the car is never
stuck in a stop.

What counts as known: the cones perception reports (kept for a while in a
small memory, placed through the pose at their capture time), the course's
cone map and mapped obstacles (boxes, walls: ``Mission.obstacle_outlines``,
from the scenario in the simulator or a map file on the car), and the stereo
obstacles (``obstacles`` topic) when a stereo node runs. Never the
simulator's world.

It also carries the speed-dependent limits: top speed and the lateral
acceleration (the steering allowed at speed). Its verdict goes out on
``collision_verdict`` every tick, for the gate, the view and the run log,
with a warning flag when the command, held, would have it brake within
``warn_time_s`` (the sweep reaches that far beyond the stop zone; what it
finds there only warns): the pad's rumble (``avapp.safety.haptic``).

The sweep is exact for the kinematic single-track model: the rear axle
follows a circle of curvature ``tan(delta) / wheelbase``; the body box, in
the rear axle's frame, is tested against every obstacle point inflated by
its radius and the lateral margin, at steps of ``arc_step_m``, after a cheap
filter keeps only the points in the annulus the body sweeps.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from avapp.configload import Settings, setting
from avapp.messages import CollisionVerdict, ConeDetections, ControlCommand, ObstacleList, VehicleState
from avapp.pipeline.odometry import speed_from_erpm
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.safety.degraded import DEGRADED, DegradedMode
from avapp.topics import (
    COLLISION_VERDICT,
    CONES,
    CONTROL_COMMAND,
    MOTOR_TELEMETRY,
    OBSTACLES,
    VEHICLE_STATE,
    TopicSpec,
)

if TYPE_CHECKING:
    from avapp.safety.modes import ModeOutput
    from avapp.vehicle import VehicleParams

FloatArray = npt.NDArray[np.float64]

# The body length the settings' lengths are for: the R2-G's (avapp.profiles).
REFERENCE_BODY_LENGTH_M = 0.43

# Reason codes of the verdict (the gate adds them to its own).
COLLISION_BRAKE = "collision_brake"  # inside the stop zone: brake, steering as asked
COLLISION_LIMITED = "collision_limited"  # the duty is capped to the speed the free distance allows
COLLISION_STEER = "collision_steer"  # the steering is held off a path into the stop zone
TOP_SPEED_LIMITED = "top_speed_limited"
LATERAL_ACCEL_LIMITED = "lateral_accel_limited"  # the steering is capped at speed
POSE_UNKNOWN = "pose_unknown"  # mapped obstacles cannot be placed: moving is refused
DEGRADED_LIMITED = "degraded_limited"  # a degraded mode's speed cap (avapp.safety.degraded) holds the car back
# Above a degraded mode's cap by this much the car brakes down to it (below, the duty cap holds it).
DEGRADED_BRAKE_ABOVE_MPS = 0.05


@dataclass(frozen=True, kw_only=True)
class WatchdogConfig(Settings):
    enabled: bool = setting(True, help="judge every command against the known obstacles (off: tests of the gate alone)")
    brake_decel_mps2: float = setting(
        4.0,
        unit="m/s^2",
        above=0.0,
        help="braking deceleration counted on (the r2g's full brake stops from 1.5 m/s in 0.26 m: 4.4)",
    )
    reaction_time_s: float = setting(
        0.04,
        unit="s",
        min=0.0,
        help="from the verdict to the brake acting (a tick, the VESC frame), before the speed reading's own age",
    )
    stop_margin_m: float = setting(0.05, unit="m", min=0.0, help="distance kept to an obstacle at standstill")
    lateral_margin_m: float = setting(
        0.03, unit="m", min=0.0, help="the footprint is widened by this on every side (pose and steering errors)"
    )
    arc_step_m: float = setting(0.02, unit="m", above=0.0, help="step of the swept footprint along the arc")
    cone_radius_m: float = setting(0.025, unit="m", above=0.0, help="a cone's footprint (base 50 mm)")
    cone_memory_s: float = setting(
        3.0, unit="s", above=0.0, help="a cone perception reported stays known this long after it was last seen"
    )
    cone_range_m: float = setting(
        1.5, unit="m", above=0.0, help="cones reported farther than this are not remembered (their error is large)"
    )
    cone_noise_per_m: float = setting(
        0.02,
        unit="m/m",
        above=0.0,
        help="a reported cone's position error (std) per m of range, where perception gives no covariance",
    )
    obstacle_memory_s: float = setting(
        1.0, unit="s", above=0.0, help="the stereo obstacles of a message stay known this long"
    )
    map_point_spacing_m: float = setting(
        0.04, unit="m", above=0.0, help="mapped outlines are sampled this densely (each point inflated by half of it)"
    )
    top_speed_factor: float = setting(
        1.15, unit="1", above=1.0, help="the duty is capped at this x the course's top speed (a limit, not a stop)"
    )
    max_lateral_accel_mps2: float = setting(
        3.0,
        unit="m/s^2",
        above=0.0,
        help="the steering is capped to keep v^2 |kappa| within this, well below the tyres' grip, so that the car"
        " goes where the swept footprint (no slip) says",
    )
    speed_kp_duty_per_mps: float = setting(
        0.5, unit="s/m", min=0.0, help="the duty cap's gain on the gap between the allowed speed and the speed"
    )
    map_file: str = setting(
        "none",
        help="a map of what stands still (walls, boxes, cones; avapp/safety/obstacle_map.py), over the course's own;"
        ' "none" for none',
    )
    steer_candidates: int = setting(
        13, min=2, help="steering angles tried across the range when the commanded one leads into the stop zone"
    )
    warn_time_s: float = setting(
        0.5, unit="s", min=0.0, help="the haptic warning starts this long before the watchdog would brake"
    )


@dataclass(frozen=True, slots=True)
class Footprint:
    """The body box in the rear axle's frame (x forward, y left), m."""

    x_min_m: float
    x_max_m: float
    half_width_m: float

    @classmethod
    def of(cls, vehicle: VehicleParams) -> Footprint:
        # The body box is centred on the centre of gravity, cg_to_rear_m ahead of the rear axle.
        return cls(
            vehicle.cg_to_rear_m - vehicle.body_length_m / 2.0,
            vehicle.cg_to_rear_m + vehicle.body_length_m / 2.0,
            vehicle.body_width_m / 2.0,
        )


def stopping_distance_m(speed_mps: float, decel_mps2: float, latency_s: float, margin_m: float) -> float:
    """v^2 / (2 a) + t v + margin."""
    v = abs(speed_mps)
    return v * v / (2.0 * decel_mps2) + latency_s * v + margin_m


def allowed_speed_mps(free_m: float, decel_mps2: float, latency_s: float, margin_m: float) -> float:
    """The largest speed whose stopping distance fits in ``free_m`` (0 when even standstill's margin does not)."""
    room_m = free_m - margin_m
    if room_m <= 0.0:
        return 0.0
    if math.isinf(room_m):
        return math.inf
    a, t = decel_mps2, latency_s
    return a * (-t + math.sqrt(t * t + 2.0 * room_m / a))


# Nothing already this close to the body may come closer (m).
_FLOOR_M = 0.01


@functools.lru_cache(maxsize=16)
def _step_midpoints(steps: int, step_m: float) -> FloatArray:
    """The distance along the arc to the middle of each step (the same array for every sweep of a tick)."""
    s: FloatArray = step_m * (np.arange(steps, dtype=np.float64) + 0.5)
    s.flags.writeable = False
    return s


def steering_profile(
    start_rad: float, target_rad: float, *, speed_mps: float, rate_radps: float, steps: int, step_m: float
) -> FloatArray:
    """The steering over each step of the arc: from where it is to the command at the servo's slew rate."""
    s = _step_midpoints(steps, step_m)
    per_m = rate_radps / max(abs(speed_mps), 0.1) if math.isfinite(speed_mps) else math.inf
    change = target_rad - start_rad
    reach = np.minimum(per_m * s, abs(change)) if math.isfinite(per_m) else np.full(steps, abs(change))
    # ``start + copysign(1, change) * reach``: times +-1 is exact, and adding the negation is subtracting.
    if math.copysign(1.0, change) > 0.0:
        out: FloatArray = np.add(reach, start_rad, out=reach)
    else:
        out = np.subtract(start_rad, reach, out=reach)
    return out


def contact_distance_m(
    points_xy: FloatArray,
    radii_m: FloatArray,
    *,
    curvatures_1pm: FloatArray,
    direction: int,
    footprint: Footprint,
    step_m: float,
) -> float:
    """How far the rear axle travels before the footprint touches a point (inf: not within the arc).

    The arc is ``len(curvatures_1pm)`` steps of ``step_m``, each at its own
    curvature (the rear axle's, tan(delta) / wheelbase), ``direction`` +1
    forward, -1 reverse. ``points_xy`` (N, 2) are in the rear axle's frame,
    each inflated by its ``radii_m``. 0 when a point is inside the footprint
    now. The result is rounded down to a step: the contact lies within one
    step after it.
    """
    targets = SweepTargets.of(points_xy, radii_m, steps=len(curvatures_1pm), footprint=footprint, step_m=step_m)
    if targets is None:
        return math.inf
    return targets.contact_distance_m(curvatures_1pm, direction)


# The cheap bounds of a sweep are widened by this (m), far beyond any rounding: what they leave
# out is out of reach in the exact test too, so the result is the exact test's.
_BOUND_MARGIN_M = 1e-4
# Below this heading change over the arc's constant part, that part is taken as straight.
_STRAIGHT_BELOW_RAD = 1e-3
# Up to this many pairs, tested one by one rather than as arrays.
_PAIRS_ONE_BY_ONE = 256
# Up to this many points, the windows of poses worked out one by one rather than as arrays.
_WINDOWS_ONE_BY_ONE = 12


# ``np.cumsum`` without its wrapper: the running sum, in order.
_accumulate = np.add.accumulate

# An arc's poses: the rear axle's x, y, the heading's cosine and sine, the heading; a row per pose.
Poses = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]


def arc_poses(curvatures_1pm: FloatArray, dsigma_m: float) -> Poses:
    """The poses at the start of each step and at the end of the last (midpoint rule on the heading).

    The values of ``arc_poses_reference``, in cheaper numpy calls (a sweep's arrays are short, so
    the calls cost more than the arithmetic): ``np.cumsum`` is ``np.add.accumulate`` behind a
    Python wrapper, and the leading zero goes into a buffer instead of a ``concatenate``.
    """
    n = len(curvatures_1pm)
    dtheta = curvatures_1pm * dsigma_m
    theta = np.empty(n + 1)
    theta[0] = 0.0
    _accumulate(dtheta, out=theta[1:])
    mid = theta[:-1] + 0.5 * dtheta
    tx = np.empty(n + 1)
    tx[0] = 0.0
    _accumulate(np.cos(mid) * dsigma_m, out=tx[1:])
    ty = np.empty(n + 1)
    ty[0] = 0.0
    _accumulate(np.sin(mid) * dsigma_m, out=ty[1:])
    return tx, ty, np.cos(theta), np.sin(theta), theta


def arc_poses_reference(curvatures_1pm: FloatArray, dsigma_m: float) -> Poses:
    """``arc_poses`` written plainly (the tests hold the two to the same bits)."""
    dtheta = curvatures_1pm * dsigma_m
    theta = np.concatenate([[0.0], np.cumsum(dtheta)])
    mid = theta[:-1] + 0.5 * dtheta
    tx = np.concatenate([[0.0], np.cumsum(np.cos(mid) * dsigma_m)])
    ty = np.concatenate([[0.0], np.cumsum(np.sin(mid) * dsigma_m)])
    return tx, ty, np.cos(theta), np.sin(theta), theta


class SweepTargets:
    """The points one tick's sweeps can meet, with their inflated boxes: the same for every arc tried.

    ``contact_distance_m`` gives what the test of every point against the
    footprint at every pose of the arc gives (``_first_contact_full``), with
    the same arithmetic on the pairs it tests: it tests only the pairs that
    cheap bounds do not rule out. The arc's poses are those of the midpoint
    rule; its constant-curvature part (all of it when the steering is where
    the command wants it) is a rotation about one centre (a translation when
    straight), so a point can meet only the poses in a window of angles (one
    per turn), and only if its distance from the centre is within the box's.
    """

    __slots__ = (
        "_boxes",
        "box_bounds",
        "corner_m",
        "dist_m",
        "finite",
        "floor",
        "footprint",
        "px",
        "py",
        "r",
        "step_m",
        "steps",
    )

    def __init__(
        self,
        px: FloatArray,
        py: FloatArray,
        r: FloatArray,
        dist_m: FloatArray,
        floor: npt.NDArray[np.bool_] | None,
        r_max: float,
        *,
        footprint: Footprint,
        steps: int,
        step_m: float,
    ) -> None:
        self.px, self.py = px, py
        self.r = r  # each point's inflation of the footprint
        self.dist_m = dist_m  # from the rear axle now
        self.floor = floor  # already within the floor: not judged at the first pose (None: none is)
        self.footprint = footprint
        self.steps = steps
        self.step_m = step_m
        self._boxes: tuple[FloatArray, FloatArray, FloatArray] | None = None
        # The largest of the boxes (the bounds' box: ``r_max`` the largest inflation), and whether the bounds hold.
        lo, hi, half = footprint.x_min_m - r_max, footprint.x_max_m + r_max, footprint.half_width_m + r_max
        self.box_bounds = lo, hi, half
        self.corner_m = math.hypot(max(-lo, hi), half)  # the bounds' box's farthest corner from the rear axle
        self.finite = (
            math.isfinite(lo) and math.isfinite(hi) and math.isfinite(half) and lo <= 0.0 <= hi and half >= 0.0
        )

    @classmethod
    def of(
        cls, points_xy: FloatArray, radii_m: FloatArray, *, steps: int, footprint: Footprint, step_m: float
    ) -> SweepTargets | None:
        """The points within reach of an arc of ``steps`` steps (None: none, or no arc)."""
        return cls.of_xy(points_xy[:, 0], points_xy[:, 1], radii_m, steps=steps, footprint=footprint, step_m=step_m)

    @classmethod
    def of_xy(
        cls, px: FloatArray, py: FloatArray, radii_m: FloatArray, *, steps: int, footprint: Footprint, step_m: float
    ) -> SweepTargets | None:
        """``of`` with the points' x and y apart."""
        if len(px) == 0 or steps == 0:
            return None
        x_lo, x_hi, hw = footprint.x_min_m, footprint.x_max_m, footprint.half_width_m
        reach_m = math.hypot(max(abs(x_lo), abs(x_hi)), hw)
        # Cheap filter: what the body can reach within the arc's length.
        dist_m = np.hypot(px, py)
        keep = (dist_m <= steps * step_m + reach_m + radii_m).nonzero()[0]
        if len(keep) == 0:
            return None
        px, py, r, dist_m = px[keep], py[keep], radii_m[keep], dist_m[keep]
        # What is already within its margin of the body (the car slid or was placed there) must not
        # pin the car, nor let it creep in tick by tick: within the margin its margin shrinks to
        # ``_FLOOR_M`` (the car may close in that far, no farther); within the floor, any motion that
        # does not take the body away from it is blocked. Only a point this near the rear axle can be
        # within its margin (or the floor) of the body.
        r_max = float(np.maximum.reduce(r))
        near = (dist_m <= reach_m + 1.5 * max(r_max, _FLOOR_M) + _BOUND_MARGIN_M).nonzero()[0]
        floor = None
        if len(near):
            nx, ny, nr = px[near], py[near], r[near]
            gap = np.maximum(np.maximum(x_lo - nx, nx - x_hi), np.abs(ny) - hw)  # the inflation test's metric
            close = gap <= nr
            within = gap <= _FLOOR_M
            # Near but none within its margin (the usual case beside the cones): the radii, their
            # largest and the floor stay as they are.
            if np.count_nonzero(close) or np.count_nonzero(within):
                nr = np.where(close, np.minimum(nr, _FLOOR_M), nr)
                r[near] = np.where(within, gap + 1e-4, nr)
                r_max = float(np.maximum.reduce(r))
                if np.count_nonzero(within):
                    floor = np.zeros(len(px), dtype=bool)
                    floor[near] = within
        return cls(px, py, r, dist_m, floor, r_max, footprint=footprint, steps=steps, step_m=step_m)

    @property
    def boxes(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Each point's inflated box in the pose's frame: lo_x <= x <= hi_x, |y| <= half_y."""
        if self._boxes is None:
            fp, r = self.footprint, self.r
            self._boxes = fp.x_min_m - r, fp.x_max_m + r, fp.half_width_m + r
        return self._boxes

    def contact_distance_m(self, curvatures_1pm: FloatArray, direction: int) -> float:
        """As ``contact_distance_m`` for these points, along an arc of ``self.steps`` steps."""
        curvatures = np.asarray(curvatures_1pm, dtype=np.float64)
        n = len(curvatures)
        if n != self.steps:
            raise ValueError(f"an arc of {n} steps for targets prepared for {self.steps}")
        dsigma = direction * self.step_m
        # The constant part: steps ``start`` .. n - 1, poses ``start`` .. n.
        changes = (curvatures[1:] != curvatures[:-1]).nonzero()[0]
        start = int(changes[-1]) + 1 if len(changes) else 0
        if start == 0 and n >= 2 and self.finite:
            # One curvature all along: the bounds need no pose, the poses are worked out only for a candidate.
            first = self._first_contact_arc(curvatures, None, float(curvatures[0]) * dsigma, dsigma, 0)
        else:
            poses = arc_poses(curvatures, dsigma)
            tx, ty, theta = poses[0], poses[1], poses[4]
            first = math.inf
            if n - start < 2 or not (self.finite and math.isfinite(tx[-1] + ty[-1] + theta[-1])):
                first = self._first_contact_full(poses, 0, n + 1)
            else:
                if start > 0:
                    # The poses before it are within (start - 1) steps of the first: only what is that near.
                    near = (self.dist_m <= (start - 1) * self.step_m + self.corner_m + _BOUND_MARGIN_M).nonzero()[0]
                    if len(near) * start <= _PAIRS_ONE_BY_ONE:
                        first = self._first_contact_pairs([(0, start - 1, j) for j in near.tolist()], poses)
                    else:
                        first = self._first_contact_full(poses, 0, start, near)
                if not math.isfinite(first):
                    first = self._first_contact_arc(curvatures, poses, float(curvatures[start]) * dsigma, dsigma, start)
        if not math.isfinite(first):
            return math.inf
        return max(int(first) - 1, 0) * self.step_m

    def _first_contact_full(
        self,
        poses: Poses,
        k0: int,
        k1: int,
        points: npt.NDArray[np.intp] | None = None,
    ) -> float:
        """The first pose in ``k0 .. k1 - 1`` whose box holds one of ``points`` (default all): every pair tested."""
        tx, ty, c, s, _ = poses
        px, py, floor = self.px, self.py, self.floor
        lo_x, hi_x, half_y = self.boxes
        if points is not None:
            px, py, lo_x, hi_x, half_y = px[points], py[points], lo_x[points], hi_x[points], half_y[points]
            floor = floor[points] if floor is not None else None
        cx, sx = c[k0:k1, None], s[k0:k1, None]
        dx, dy = px[None, :] - tx[k0:k1, None], py[None, :] - ty[k0:k1, None]
        qx = cx * dx + sx * dy
        qy = -sx * dx + cx * dy
        inside = (qx >= lo_x) & (qx <= hi_x) & (np.abs(qy) <= half_y)
        if k0 == 0 and floor is not None:
            inside[0, floor] = False  # judged by where the motion takes them, not where they are
        hits = np.logical_or.reduce(inside, axis=1).nonzero()[0]  # ``any`` and ``argmax`` without their wrappers
        if not len(hits):
            return math.inf
        return float(k0 + int(hits[0]))

    def _first_contact_arc(
        self,
        curvatures: FloatArray,
        poses: Poses | None,
        dtheta: float,
        dsigma: float,
        start: int,
    ) -> float:
        """The first pose in ``start .. n`` whose box holds a point, the curvature constant over them (inf: none).

        Each pose is the one at ``start`` turned about the arc's centre by
        ``(k - start) * dtheta``. The bounds work in the frame of the pose at
        ``start``, with the largest of the points' boxes; the pairs within
        them are tested as ``_first_contact_full`` tests them, pose by pose
        from the first the window allows.
        """
        n = self.steps
        lo_x, hi_x, half_y = self.box_bounds
        if poses is None or start == 0:
            ux, uy = self.px, self.py
        else:
            tx, ty, c, s, _ = poses
            cb, sb = float(c[start]), float(s[start])
            ex, ey = self.px - float(tx[start]), self.py - float(ty[start])
            ux, uy = cb * ex + sb * ey, cb * ey - sb * ex
        turn_rad = (n - start) * dtheta
        ranges: list[tuple[int, int, int]] = []
        if abs(turn_rad) < _STRAIGHT_BELOW_RAD:
            # A translation along x: a point meets the box only beside it, at the shifts that bring it in.
            arc_m = (n - start) * abs(dsigma)
            margin_m = _BOUND_MARGIN_M + abs(turn_rad) * (arc_m + self.corner_m)
            candidates = (np.abs(uy) <= half_y + margin_m).nonzero()[0]
            if len(candidates) > _WINDOWS_ONE_BY_ONE:
                x_c = ux[candidates]
                shifts = (x_c - hi_x - margin_m) / dsigma, (x_c - lo_x + margin_m) / dsigma
                self._add_ranges(ranges, candidates, *(shifts if dsigma > 0.0 else shifts[::-1]), start)
            else:
                for j, x in zip(candidates.tolist(), ux[candidates].tolist(), strict=True):
                    shift_lo, shift_hi = x - hi_x - margin_m, x - lo_x + margin_m
                    k_lo, k_hi = (shift_lo, shift_hi) if dsigma > 0.0 else (shift_hi, shift_lo)
                    self._add_range(ranges, j, k_lo / dsigma, k_hi / dsigma, start)
        else:
            # The centre in the frame of the pose at ``start``: (0, radius), the chords' circle.
            radius_m = dsigma / (2.0 * math.sin(0.5 * dtheta))
            box_y_lo, box_y_hi = -half_y - radius_m, half_y - radius_m
            rho_min = max(box_y_lo, -box_y_hi, 0.0)  # the box spans x = 0 (it holds the origin)
            if rho_min <= 0.0:
                # The centre within the box: every pair.
                return self._first_contact_full(poses or arc_poses(curvatures, dsigma), start, n + 1)
            rho_max = math.hypot(max(-lo_x, hi_x), max(abs(box_y_lo), abs(box_y_hi)))
            vy = uy - radius_m
            rho = np.hypot(ux, vy)
            candidates = ((rho >= rho_min - _BOUND_MARGIN_M) & (rho <= rho_max + _BOUND_MARGIN_M)).nonzero()[0]
            if len(candidates) == 0:
                return math.inf
            # Angles about the centre from the direction of the pose's origin, counterclockwise: the
            # turn by phi adds phi. The box holds the origin and not the centre, so its angles lie
            # between those of its corners.
            sign = 1.0 if radius_m > 0.0 else -1.0
            corners = [math.atan2(sign * x, -sign * y) for x in (lo_x, hi_x) for y in (box_y_lo, box_y_hi)]
            margin_rad = _BOUND_MARGIN_M / rho_min
            beta_lo, beta_hi = min(corners) - margin_rad, max(corners) + margin_rad
            if beta_hi - beta_lo >= math.pi:
                return self._first_contact_full(poses or arc_poses(curvatures, dsigma), start, n + 1)
            two_pi = 2.0 * math.pi
            phi_lo, phi_hi = min(0.0, turn_rad), max(0.0, turn_rad)
            if len(candidates) > _WINDOWS_ONE_BY_ONE:
                alphas = np.arctan2(sign * ux[candidates], -sign * vy[candidates])
                lows, highs = alphas - beta_hi, alphas - beta_lo
                turns_lo, turns_hi = np.ceil((phi_lo - highs) / two_pi), np.floor((phi_hi - lows) / two_pi)
                if float(np.maximum.reduce(turns_hi - turns_lo)) <= 0.0:
                    # At most one turn of each window within the arc's turns.
                    within = (turns_lo <= turns_hi).nonzero()[0]
                    first_turn = turns_lo[within] * two_pi
                    k_a, k_b = (lows[within] + first_turn) / dtheta, (highs[within] + first_turn) / dtheta
                    self._add_ranges(ranges, candidates[within], *((k_a, k_b) if dtheta > 0.0 else (k_b, k_a)), start)
                    candidates = candidates[:0]
            for j, x, y in zip(candidates.tolist(), ux[candidates].tolist(), vy[candidates].tolist(), strict=True):
                alpha = math.atan2(sign * x, -sign * y)
                w_lo, w_hi = alpha - beta_hi, alpha - beta_lo
                # Every turn of the window (+- 2 pi) within the arc's turns.
                for m in range(math.ceil((phi_lo - w_hi) / two_pi), math.floor((phi_hi - w_lo) / two_pi) + 1):
                    a, b = w_lo + m * two_pi, w_hi + m * two_pi
                    k_lo, k_hi = (a, b) if dtheta > 0.0 else (b, a)
                    self._add_range(ranges, j, k_lo / dtheta, k_hi / dtheta, start)
        if not ranges:
            return math.inf
        return self._first_contact_pairs(ranges, poses or arc_poses(curvatures, dsigma))

    def _add_range(self, ranges: list[tuple[int, int, int]], j: int, k_lo: float, k_hi: float, start: int) -> None:
        """Point ``j``'s poses ``start + k_lo .. start + k_hi`` (widened to whole steps, within the arc)."""
        k_first = max(math.floor(k_lo), 0) + start
        k_last = min(math.ceil(k_hi) + start, self.steps)
        if k_first <= k_last:
            ranges.append((k_first, k_last, j))

    def _add_ranges(
        self,
        ranges: list[tuple[int, int, int]],
        points: npt.NDArray[np.intp],
        k_lo: FloatArray,
        k_hi: FloatArray,
        start: int,
    ) -> None:
        """``_add_range`` for many points at once."""
        k_first = np.maximum(np.floor(k_lo), 0.0) + start
        k_last = np.minimum(np.ceil(k_hi) + start, float(self.steps))
        ok = (k_first <= k_last).nonzero()[0]
        if len(ok):
            ranges.extend(
                zip(
                    k_first[ok].astype(np.int64).tolist(),
                    k_last[ok].astype(np.int64).tolist(),
                    points[ok].tolist(),
                    strict=True,
                )
            )

    def _first_contact_pairs(self, ranges: list[tuple[int, int, int]], poses: Poses) -> float:
        """The first pose whose box holds a point, among each point's ``(first, last, point)``; pair by pair."""
        ranges.sort()
        txs, tys, cs, ss = (a.tolist() for a in poses[:4])
        px, py, r, floor = self.px, self.py, self.r, self.floor
        x_lo, x_hi, hw = self.footprint.x_min_m, self.footprint.x_max_m, self.footprint.half_width_m
        best = math.inf
        for k0, k1, j in ranges:
            if k0 >= best:
                break
            x, y, rj = float(px[j]), float(py[j]), float(r[j])
            lo, hi, half = x_lo - rj, x_hi + rj, hw + rj
            skip_first = floor is not None and bool(floor[j])
            for k in range(k0, (k1 if k1 < best else int(best) - 1) + 1):
                if k == 0 and skip_first:
                    continue
                dx, dy = x - txs[k], y - tys[k]
                ck, sk = cs[k], ss[k]
                qx = ck * dx + sk * dy
                if qx >= lo and qx <= hi and abs(-sk * dx + ck * dy) <= half:
                    best = k
                    break
        return float(best)


def outline_samples(outline_xy: FloatArray, spacing_m: float) -> FloatArray:
    """Points every ``spacing_m`` (or closer) along a closed outline's edges, corners included."""
    corners = np.asarray(outline_xy, dtype=np.float64).reshape(-1, 2)
    if len(corners) == 0:
        return np.zeros((0, 2))
    ends = np.roll(corners, -1, axis=0)
    chunks = []
    for a, b in zip(corners, ends, strict=True):
        n = max(1, math.ceil(float(np.hypot(*(b - a))) / spacing_m))
        chunks.append(a + (b - a) * (np.arange(n)[:, None] / n))
    return np.vstack(chunks)


class ConeMemory:
    """Cones perception reported, in the pose's frame, each forgotten ``memory_s`` after it was last seen.

    A report within ``gate_sigmas`` combined standard deviations of a
    remembered cone is that cone seen again: the two positions are averaged
    by inverse variance, so the near (precise) sightings win over the far
    ones. A cone counts once it was seen ``confirm_after`` times: a single
    report far off any cone is noise more often than a cone (perception's
    error is independent from frame to frame). A remembered cone not seen
    again is kept: it may be out of view.
    """

    def __init__(self, memory_s: float, gate_sigmas: float = 4.0, confirm_after: int = 2) -> None:
        self.memory_s = memory_s
        self.gate_sigmas = gate_sigmas
        self.confirm_after = confirm_after
        self._xy = np.zeros((0, 2))
        self._var = np.zeros(0)  # m^2, per axis
        self._seen_s = np.zeros(0)
        self._count = np.zeros(0, dtype=np.int64)
        # ``points`` as last worked out: its time, its result, the oldest sighting in it; and a count
        # that changes whenever it is worked out anew (for what is built on it).
        self._points: tuple[float, FloatArray, FloatArray, float] | None = None
        self.version = 0

    def add(self, xy: FloatArray, var_m2: FloatArray, now_s: float) -> None:
        self._points = None
        self.version += 1
        keep = now_s - self._seen_s <= self.memory_s
        # A sighting not confirmed by the next ones soon is dropped.
        keep &= (self._count >= self.confirm_after) | (now_s - self._seen_s <= 0.5)
        if np.count_nonzero(keep) != len(keep):
            self._xy, self._var, self._seen_s, self._count = (
                self._xy[keep],
                self._var[keep],
                self._seen_s[keep],
                self._count[keep],
            )
        new = np.ones(len(xy), dtype=bool)
        if len(self._xy) and len(xy):
            d = np.hypot(self._xy[:, None, 0] - xy[None, :, 0], self._xy[:, None, 1] - xy[None, :, 1])
            gate = self.gate_sigmas * np.sqrt(self._var[:, None] + var_m2[None, :])
            rows, cols = (d <= gate).nonzero()
            if len(rows):
                self._match(rows, cols, d[rows, cols], xy, var_m2, now_s, new)
        added = np.count_nonzero(new)
        if added:
            self._xy = np.concatenate((self._xy, xy[new]))
            self._var = np.concatenate((self._var, var_m2[new]))
            self._seen_s = np.concatenate((self._seen_s, np.full(added, now_s)))
            self._count = np.concatenate((self._count, np.ones(added, dtype=np.int64)))

    def _match(
        self,
        rows: npt.NDArray[np.intp],
        cols: npt.NDArray[np.intp],
        d_m: FloatArray,
        xy: FloatArray,
        var_m2: FloatArray,
        now_s: float,
        new: npt.NDArray[np.bool_],
    ) -> None:
        """Each report, in order, to the nearest remembered cone within its gate not yet taken (the first of equals)."""
        gated: dict[int, list[tuple[int, float]]] = {}
        for i, j, dij in zip(rows.tolist(), cols.tolist(), d_m.tolist(), strict=True):
            gated.setdefault(j, []).append((i, dij))  # rows ascending within a report
        taken: set[int] = set()
        # Each remembered cone takes one report at most, so the updates are independent: worked out
        # in Python floats from the values before any of them, then written back at once.
        old_xy, old_var = self._xy.tolist(), self._var.tolist()
        new_xy, new_var = xy.tolist(), var_m2.tolist()
        matched: list[int] = []
        reports: list[int] = []
        xs: list[float] = []
        ys: list[float] = []
        variances: list[float] = []
        for j in sorted(gated):
            best, best_d = -1, math.inf
            for i, dij in gated[j]:
                if dij < best_d and i not in taken:
                    best, best_d = i, dij
            if best < 0:
                continue
            i = best
            w_old, w_new = 1.0 / old_var[i], 1.0 / new_var[j]
            (x_old, y_old), (x_new, y_new) = old_xy[i], new_xy[j]
            matched.append(i)
            reports.append(j)
            xs.append((w_old * x_old + w_new * x_new) / (w_old + w_new))
            ys.append((w_old * y_old + w_new * y_new) / (w_old + w_new))
            variances.append(1.0 / (w_old + w_new))
            taken.add(i)  # one report per remembered cone
        if matched:
            index = np.array(matched)
            self._xy[index, 0] = xs
            self._xy[index, 1] = ys
            self._var[index] = variances
            self._seen_s[index] = now_s
            self._count[index] += 1
            new[reports] = False

    def points(self, now_s: float) -> tuple[FloatArray, FloatArray]:
        """The confirmed cones and their position standard deviations (m)."""
        cached = self._points
        # Until the next report, the result changes only when its oldest sighting is forgotten (or time goes back).
        if cached is not None and now_s >= cached[0] and now_s - cached[3] <= self.memory_s:
            return cached[1], cached[2]
        keep = (now_s - self._seen_s <= self.memory_s) & (self._count >= self.confirm_after)
        xy, sigma = self._xy[keep], np.sqrt(self._var[keep])
        oldest_s = float(self._seen_s[keep].min()) if len(xy) else math.inf
        self.version += 1
        self._points = (now_s, xy, sigma, oldest_s)
        return xy, sigma


class PoseHistory:
    """The estimate's recent poses, to place a measurement at its capture time."""

    def __init__(self, span_s: float = 1.0) -> None:
        self.span_s = span_s
        self._poses: deque[tuple[float, float, float, float]] = deque()
        self._stamps: deque[float] = deque()  # the poses' stamps, ascending (to look them up)

    def add(self, state: VehicleState) -> None:
        isfinite = math.isfinite
        if not (isfinite(state.stamp_s) and isfinite(state.x_m) and isfinite(state.y_m) and isfinite(state.yaw_rad)):
            return
        poses, stamps = self._poses, self._stamps
        if poses and state.stamp_s <= stamps[-1]:
            return
        poses.append((state.stamp_s, state.x_m, state.y_m, state.yaw_rad))
        stamps.append(state.stamp_s)
        while stamps and stamps[0] < state.stamp_s - self.span_s:
            poses.popleft()
            stamps.popleft()

    def at(self, stamp_s: float) -> tuple[float, float, float] | None:
        """The pose at ``stamp_s`` (the nearest one kept, the earliest of equals; None when there is none)."""
        stamps = self._stamps
        if not stamps:
            return None
        # The nearest is beside where ``stamp_s`` would go: the distances fall towards it from either side.
        i = bisect.bisect_left(stamps, stamp_s)
        if i == len(stamps) or (i > 0 and abs(stamps[i - 1] - stamp_s) <= abs(stamps[i] - stamp_s)):
            i -= 1
            nearest = abs(stamps[i] - stamp_s)
            while i > 0 and abs(stamps[i - 1] - stamp_s) == nearest:
                i -= 1
        best = self._poses[i]
        return best[1], best[2], best[3]


def _to_frame(xy: FloatArray, pose: tuple[float, float, float]) -> FloatArray:
    """Points given in the body frame of ``pose`` into the frame the pose is in."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    bx, by = xy[:, 0], xy[:, 1]
    out: FloatArray = np.empty((len(xy), 2))  # ``np.column_stack`` of the two, without its wrapper
    out[:, 0] = x + c * bx - s * by
    out[:, 1] = y + s * bx + c * by
    return out


def requested(mode: ModeOutput | None, control: ControlCommand | None, arming: bool) -> tuple[float, float, float]:
    """The (steer, duty, brake share) the gate is about to judge; a hold when there is none or it is not finite."""
    if arming:
        if mode is None or not mode.armed:
            return 0.0, 0.0, 1.0
        values = (mode.steer_angle_rad, mode.duty, mode.brake_share)
    else:
        if control is None:
            return 0.0, 0.0, 1.0
        values = (control.steer_angle_rad, control.duty, 0.0)
    if not all(math.isfinite(v) for v in values):
        return 0.0, 0.0, 1.0
    return values


class CollisionWatchdog(Node):
    """Sweeps each command's footprint against the known obstacles; publishes ``collision_verdict``."""

    name = "collision_watchdog"
    outputs = (COLLISION_VERDICT,)
    declares = (COLLISION_VERDICT,)
    assert COLLISION_VERDICT.rate_hz is not None
    trigger = Rate(COLLISION_VERDICT.rate_hz)

    def __init__(
        self,
        config: WatchdogConfig,
        vehicle: VehicleParams,
        *,
        top_speed_mps: float,
        cone_map_xy: Any = (),
        obstacle_outlines: Any = (),
        arming: bool = True,
        stereo: bool = False,
        degraded: bool = False,
    ) -> None:
        self.config = config
        self.vehicle = vehicle
        self.footprint = Footprint.of(vehicle)
        self.top_speed_mps = top_speed_mps
        self.arming = arming
        self._ff_duty_per_mps = 1.0 / vehicle.no_load_speed_mps
        self._max_steer_rad = vehicle.max_steer_rad
        # The lengths of the settings are the 1:10 car's; a vehicle k times longer gets k times them.
        self.scale = vehicle.body_length_m / REFERENCE_BODY_LENGTH_M
        self.stop_margin_m = config.stop_margin_m * self.scale
        self.lateral_margin_m = config.lateral_margin_m * self.scale
        self.arc_step_m = config.arc_step_m * self.scale
        spacing_m = config.map_point_spacing_m * self.scale
        fastest_mps = config.top_speed_factor * top_speed_mps + 0.5
        # The sweep: as far as a stop from the fastest allowed speed (all a verdict needs), and the
        # warning's time of driving beyond it (a contact there warns warn_time_s ahead, nothing else).
        self.stop_range_m = stopping_distance_m(
            fastest_mps, config.brake_decel_mps2, config.reaction_time_s + 0.1, self.stop_margin_m
        )
        self.max_range_m = self.stop_range_m + fastest_mps * config.warn_time_s
        # The map: cones and outline samples in the map frame, with their radii.
        cones = np.asarray(cone_map_xy, dtype=np.float64).reshape(-1, 2)
        outline = [outline_samples(np.asarray(o, dtype=np.float64), spacing_m) for o in obstacle_outlines]
        outline_xy = np.vstack(outline) if outline else np.zeros((0, 2))
        self._map_xy = np.vstack([cones, outline_xy])
        self._map_r = np.concatenate(
            [np.full(len(cones), config.cone_radius_m), np.full(len(outline_xy), spacing_m / 2.0)]
        )
        # The map in cells as large as the farthest the sweep reaches: a tick looks at 3 x 3 cells.
        reach_m = math.hypot(vehicle.body_length_m, vehicle.body_width_m)
        self._cell_m = max(self.max_range_m + reach_m + float(self._map_r.max(initial=0.0)), 1e-3)
        self._grid: dict[tuple[int, int], npt.NDArray[np.intp]] = {}
        if len(self._map_xy):
            cells = np.floor(self._map_xy / self._cell_m).astype(np.int64)
            order = np.lexsort((cells[:, 1], cells[:, 0]))
            keys, starts = np.unique(cells[order], axis=0, return_index=True)
            for key, chunk in zip(keys, np.split(order, starts[1:]), strict=True):
                self._grid[(int(key[0]), int(key[1]))] = chunk
        self._cones = ConeMemory(config.cone_memory_s)
        self._poses = PoseHistory()
        self._last_cones_stamp_s = -math.inf
        self._stereo_xy = np.zeros((0, 2))
        self._stereo_r = np.zeros(0)
        self._stereo_s = -math.inf
        self._stereo_version = 0
        # The known obstacles in the map frame as last gathered, and what they were gathered for.
        self._near_cells: dict[tuple[int, int], tuple[FloatArray, FloatArray, FloatArray]] = {}
        self._obstacles_key: tuple[int, int, int, int] | None = None
        self._obstacles: tuple[FloatArray, FloatArray, FloatArray] = (np.zeros(0), np.zeros(0), np.zeros(0))
        self._last_obstacles_stamp_s = -math.inf
        # The blind floor of the lost cameras (degraded modes), in the map frame, and which cameras.
        self._blind_xy = np.zeros((0, 2))
        self._blind_lost: tuple[str, ...] = ()
        if arming:
            from avapp.safety.modes_node import DRIVE_MODE

            self.drive_mode: TopicSpec[Any] | None = DRIVE_MODE
            self.inputs: tuple[TopicSpec[Any], ...] = (
                DRIVE_MODE,
                CONTROL_COMMAND,
                MOTOR_TELEMETRY,
                VEHICLE_STATE,
                CONES,
            )
        else:
            self.drive_mode = None
            self.inputs = (CONTROL_COMMAND, MOTOR_TELEMETRY, VEHICLE_STATE, CONES)
        # The stereo obstacles, when a node publishes them (``stereo``).
        self.obstacles_topic: TopicSpec[Any] | None = OBSTACLES if stereo else None
        if stereo:
            self.inputs = (*self.inputs, OBSTACLES)
        # The degraded modes' speed cap and blind floor, when their node runs (``degraded``).
        self.degraded_topic: TopicSpec[Any] | None = DEGRADED if degraded else None
        if degraded:
            self.inputs = (*self.inputs, DEGRADED)

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        mode = inputs.fresh(self.drive_mode) if self.drive_mode is not None else None
        steer_rad, duty, brake_share = requested(mode, inputs.fresh(CONTROL_COMMAND), self.arming)
        telemetry = inputs.fresh(MOTOR_TELEMETRY)
        if telemetry is not None and math.isfinite(telemetry.erpm):
            speed_mps = speed_from_erpm(telemetry.erpm, self.vehicle.erpm_per_mps)
            age_s = max(now_s - telemetry.stamp_s, 0.0)
        else:
            speed_mps, age_s = math.nan, 0.0
        state = inputs.fresh(VEHICLE_STATE)
        if state is not None:
            self._poses.add(state)
            # The wheels stop turning before the car stops sliding under a hard brake: take the larger speed.
            if math.isfinite(state.speed_mps) and not abs(state.speed_mps) <= abs(speed_mps):
                speed_mps = state.speed_mps
        obstacles = inputs.fresh(self.obstacles_topic) if self.obstacles_topic is not None else None
        self._remember(inputs.fresh(CONES), obstacles, now_s)
        pose = self._pose_now(state, now_s)
        # Where the wheels point now (the servo slews towards the command): the estimate's steering.
        steer_now = state.steer_angle_rad if state is not None else math.nan
        degraded = inputs.fresh(self.degraded_topic) if self.degraded_topic is not None else None
        self._pin_blind(degraded)
        # The warning looks warn_time_s beyond the stop zone only for the driver's stick (the haptic warning's
        # reader); a system's command follows its route, which the held-command sweep does not know.
        driver = mode is not None and mode.throttle_source.value == "driver"
        verdict = self.judge(
            steer_rad, duty, brake_share, speed_mps, age_s, pose, now_s, steer_now, degraded, warn_ahead=driver
        )
        return {COLLISION_VERDICT: verdict}

    def _remember(self, cones: ConeDetections | None, obstacles: ObstacleList | None, now_s: float) -> None:
        if cones is not None and cones.stamp_s > self._last_cones_stamp_s:
            self._last_cones_stamp_s = cones.stamp_s
            pose = self._poses.at(cones.stamp_s)
            rows = np.array(
                [(c.x_m, c.y_m, 0.5 * (c.var_x_m2 + c.var_y_m2)) for c in cones.cones], dtype=np.float64
            ).reshape(-1, 3)
            rows = rows[np.logical_and.reduce(np.isfinite(rows), axis=1)]  # ``all``, without its wrapper
            range_m = np.hypot(rows[:, 0], rows[:, 1])
            in_range = range_m <= self.config.cone_range_m
            rows = rows[in_range]
            model = (self.config.cone_noise_per_m * np.maximum(range_m[in_range], 0.1)) ** 2
            var = np.where(rows[:, 2] > 0.0, rows[:, 2], model)
            if pose is not None:
                self._cones.add(_to_frame(rows[:, :2], pose), var, now_s)
        if obstacles is not None and obstacles.stamp_s > self._last_obstacles_stamp_s:
            self._last_obstacles_stamp_s = obstacles.stamp_s
            pose = self._poses.at(obstacles.stamp_s)
            items = [(o.x_m, o.y_m, o.radius_m) for o in obstacles.obstacles]
            arr = np.array(items, dtype=np.float64).reshape(-1, 3)
            arr = arr[np.isfinite(arr).all(axis=1)]
            if pose is not None:
                self._stereo_xy, self._stereo_r = _to_frame(arr[:, :2], pose), np.maximum(arr[:, 2], 0.0)
                self._stereo_s = now_s
                self._stereo_version += 1

    def _pin_blind(self, degraded: DegradedMode | None) -> None:
        """A new set of lost cameras: their blind floor's edge pinned to the map through the pose then."""
        lost = degraded.lost_cameras if degraded is not None else ()
        if lost == self._blind_lost:
            return
        pose = self._poses.at(degraded.stamp_s) if degraded is not None else None
        if degraded is not None and lost and pose is None:
            return  # no pose yet to pin it with: the next message tries again
        self._blind_lost = lost
        if degraded is None or not lost or pose is None:
            self._blind_xy = np.zeros((0, 2))
            return
        edge = np.column_stack([np.asarray(degraded.blind_x_m), np.asarray(degraded.blind_y_m)]).reshape(-1, 2)
        self._blind_xy = _to_frame(edge, pose)

    def _pose_now(self, state: VehicleState | None, now_s: float) -> tuple[float, float, float] | None:
        """The estimate carried forward from its stamp to now (constant speed and yaw rate)."""
        if state is None:
            return None
        isfinite = math.isfinite
        if not (
            isfinite(state.x_m)
            and isfinite(state.y_m)
            and isfinite(state.yaw_rad)
            and isfinite(state.vx_mps)
            and isfinite(state.vy_mps)
            and isfinite(state.yaw_rate_radps)
        ):
            return None
        dt = min(max(now_s - state.stamp_s, 0.0), 0.5)
        yaw_mid = state.yaw_rad + 0.5 * state.yaw_rate_radps * dt
        c, s = math.cos(yaw_mid), math.sin(yaw_mid)
        x = state.x_m + (c * state.vx_mps - s * state.vy_mps) * dt
        y = state.y_m + (s * state.vx_mps + c * state.vy_mps) * dt
        return x, y, state.yaw_rad + state.yaw_rate_radps * dt

    def _speed_ahead(self, speed_mps: float, duty: float, horizon_s: float) -> float:
        """The speed ``horizon_s`` on under ``duty``: towards the duty's own speed, at most the braking
        deceleration's worth faster (the motor pulls the 1:10 car less hard than its brakes stop it)."""
        target_mps = abs(duty) / self._ff_duty_per_mps
        rise_mps = self.config.brake_decel_mps2 * horizon_s
        return min(max(target_mps, speed_mps - rise_mps), speed_mps + rise_mps)

    def _allowed(self, free_m: float, latency_s: float) -> float:
        return allowed_speed_mps(free_m, self.config.brake_decel_mps2, latency_s, self.stop_margin_m)

    def known_obstacles(self, pose: tuple[float, float, float], now_s: float) -> tuple[FloatArray, FloatArray]:
        """Every known obstacle point in the rear axle's frame now, with its radius (m)."""
        x, y, radii = self._known_obstacles_xy(pose, now_s)
        return np.column_stack([x, y]), radii

    def _known_obstacles_xy(
        self, pose: tuple[float, float, float], now_s: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``known_obstacles`` as x, y and radius arrays (the same values)."""
        map_x, map_y, radii = self._known_obstacles_map(pose, now_s)
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = map_x - x, map_y - y
        # Into the body frame of the pose, then base_link (CG) -> rear axle.
        return (c * dx + s * dy) + self.vehicle.cg_to_rear_m, -s * dx + c * dy, radii

    def _known_obstacles_map(
        self, pose: tuple[float, float, float], now_s: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The known obstacle points near ``pose`` in the map frame: x, y, radius with the lateral margin.

        Kept from tick to tick while the car stays in its cell and the cones and stereo obstacles
        known stay the same.
        """
        cfg = self.config
        cones, sigma = self._cones.points(now_s)
        ix, iy = math.floor(pose[0] / self._cell_m), math.floor(pose[1] / self._cell_m)
        stereo = now_s - self._stereo_s <= cfg.obstacle_memory_s
        key = (ix, iy, self._cones.version, self._stereo_version if stereo else -1)
        if self._obstacles_key == key:
            return self._obstacles
        map_x, map_y, map_r = self._near_map(ix, iy)
        parts_x, parts_y = [map_x, cones[:, 0]], [map_y, cones[:, 1]]
        # A perceived cone is widened by two standard deviations of its position.
        parts_r = [map_r, (cfg.cone_radius_m + 2.0 * sigma) + self.lateral_margin_m]
        if stereo:
            parts_x.append(self._stereo_xy[:, 0])
            parts_y.append(self._stereo_xy[:, 1])
            parts_r.append(self._stereo_r + self.lateral_margin_m)
        self._obstacles_key = key
        self._obstacles = np.concatenate(parts_x), np.concatenate(parts_y), np.concatenate(parts_r)
        return self._obstacles

    def _near_map(self, ix: int, iy: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The map's points in the 3 x 3 cells round cell (ix, iy): x, y, radius with the lateral margin."""
        cached = self._near_cells.get((ix, iy))
        if cached is None:
            near = [
                self._grid[key]
                for key in ((ix + i, iy + j) for i in (-1, 0, 1) for j in (-1, 0, 1))
                if key in self._grid
            ]
            index = np.concatenate(near) if near else np.zeros(0, dtype=np.intp)
            xy = self._map_xy[index]
            cached = xy[:, 0].copy(), xy[:, 1].copy(), self._map_r[index] + self.lateral_margin_m
            if len(self._near_cells) >= 256:
                self._near_cells.clear()
            self._near_cells[(ix, iy)] = cached
        return cached

    def judge(
        self,
        steer_rad: float,
        duty: float,
        brake_share: float,
        speed_mps: float,
        speed_age_s: float,
        pose: tuple[float, float, float] | None,
        now_s: float,
        steer_now_rad: float = math.nan,
        degraded: DegradedMode | None = None,
        *,
        warn_ahead: bool = False,
    ) -> CollisionVerdict:
        """The verdict on one command (pure given the memory): the zones, the allowed speed, what to cap."""
        cfg = self.config
        reasons: list[str] = []
        if not (math.isfinite(steer_rad) and math.isfinite(duty) and math.isfinite(brake_share)):
            steer_rad, duty, brake_share = 0.0, 0.0, 1.0  # judged as a hold (the gate stops on it)
        stopped = abs(speed_mps) < 0.05 if math.isfinite(speed_mps) else False
        speed = abs(speed_mps) if math.isfinite(speed_mps) else math.inf
        if not stopped and math.isfinite(speed_mps):
            direction = 1 if speed_mps > 0.0 else -1
        else:
            direction = -1 if duty < 0.0 else 1
        # Speed-dependent steering: v^2 |kappa| <= a_lat.
        steer_limit = self._max_steer_rad
        if math.isfinite(speed) and speed > 1e-3:
            kappa_max = cfg.max_lateral_accel_mps2 / (speed * speed)
            steer_limit = min(steer_limit, math.atan(kappa_max * self.vehicle.wheelbase_m))
        if abs(steer_rad) > steer_limit:
            reasons.append(LATERAL_ACCEL_LIMITED)
            steer_rad = math.copysign(steer_limit, steer_rad)
        steer_rad = max(-self._max_steer_rad, min(self._max_steer_rad, steer_rad))
        curvature = math.tan(steer_rad) / self.vehicle.wheelbase_m
        latency_s = cfg.reaction_time_s + speed_age_s
        stop_m = stopping_distance_m(
            speed if math.isfinite(speed) else 0.0, cfg.brake_decel_mps2, latency_s, self.stop_margin_m
        )
        wants_motion = brake_share <= 0.0 and duty != 0.0
        considered = 0
        steer_override = math.nan
        brake_on_commanded_path = False
        if pose is None:
            free_m = 0.0 if (wants_motion or not stopped) else math.inf
            warn_free_m = free_m
            if wants_motion or not stopped:
                reasons.append(POSE_UNKNOWN)
        else:
            points_x, points_y, radii = self._known_obstacles_xy(pose, now_s)
            if len(self._blind_xy):
                # The floor only a lost camera saw is occupied, where it was at the loss: map -> rear axle.
                x, y, yaw = pose
                c, s = math.cos(yaw), math.sin(yaw)
                dx, dy = self._blind_xy[:, 0] - x, self._blind_xy[:, 1] - y
                points_x = np.concatenate([points_x, c * dx + s * dy + self.vehicle.cg_to_rear_m])
                points_y = np.concatenate([points_y, -s * dx + c * dy])
                radii = np.concatenate([radii, np.full(len(dx), self.lateral_margin_m)])
            considered = len(points_x)
            # As far as a stop from the fastest the car may go needs (a faster car brakes on a shorter sweep),
            # and for the warning ahead the warning's time of driving beyond it.
            steps = math.ceil((self.max_range_m if warn_ahead else self.stop_range_m) / self.arc_step_m)
            now_rad = steer_now_rad if math.isfinite(steer_now_rad) else steer_rad
            now_rad = max(-self._max_steer_rad, min(self._max_steer_rad, now_rad))

            # The points within reach, prepared once for every arc tried.
            targets = SweepTargets.of_xy(
                points_x, points_y, radii, steps=steps, footprint=self.footprint, step_m=self.arc_step_m
            )

            def free_along(target_rad: float, *, beyond: bool = False) -> float:
                if targets is None:
                    return math.inf
                profile = steering_profile(
                    now_rad,
                    target_rad,
                    speed_mps=speed,
                    rate_radps=self.vehicle.max_steer_rate_radps,
                    steps=steps,
                    step_m=self.arc_step_m,
                )
                curvatures = np.divide(np.tan(profile, out=profile), self.vehicle.wheelbase_m, out=profile)
                free = targets.contact_distance_m(curvatures, direction)
                # What lies beyond a stop from the fastest speed only warns: no verdict looks at it.
                return free if beyond or free <= self.stop_range_m else math.inf

            warn_free_m = free_along(steer_rad, beyond=True)
            free_m = warn_free_m if warn_free_m <= self.stop_range_m else math.inf
            if not stopped and speed > self._allowed(free_m, latency_s):
                # The commanded path leads into the stop zone: the car brakes (below), and steers
                # meanwhile on the path nearest to the command that the brake keeps clear; with
                # none, on the one that leaves the most room.
                candidates = sorted(
                    [*np.linspace(-steer_limit, steer_limit, cfg.steer_candidates).tolist(), now_rad],
                    key=lambda c: abs(c - steer_rad),
                )
                best = (free_m, steer_rad)
                for candidate in candidates:
                    free_c = free_along(candidate)
                    if speed <= self._allowed(free_c, latency_s):
                        best = (free_c, candidate)
                        break
                    best = max(best, (free_c, candidate))
                if best[1] != steer_rad:
                    steer_override = steer_rad = best[1]
                    reasons.append(COLLISION_STEER)
                brake_on_commanded_path = True
        allowed = self._allowed(free_m, latency_s)
        top = cfg.top_speed_factor * self.top_speed_mps
        # Braking is never vetoed; a command that moves the car the way it goes is judged.
        moving_that_way = (direction > 0 and duty > 0.0) or (direction < 0 and duty < 0.0)
        # A stopped car is held by the duty cap (0 towards a contact), not braked: it may still steer away.
        brake = bool(not stopped and (speed > allowed or brake_on_commanded_path))
        # A degraded mode's cap (a camera or the cones lost): braked down to it, then held to it.
        cap = degraded.speed_cap_mps if degraded is not None else math.inf
        over_cap = not stopped and speed > cap + DEGRADED_BRAKE_ABOVE_MPS
        duty_limit = math.inf
        if brake:
            reasons.append(COLLISION_BRAKE)
        elif over_cap:
            brake = True
            reasons.append(DEGRADED_LIMITED)
        elif wants_motion and moving_that_way:
            cap_speed = min(allowed, top, cap)
            if math.isfinite(cap_speed):
                gap = cap_speed - (speed if math.isfinite(speed) else 0.0)
                duty_limit = max(self._ff_duty_per_mps * cap_speed + cfg.speed_kp_duty_per_mps * gap, 0.0)
                if abs(duty) > duty_limit:
                    limited = COLLISION_LIMITED if allowed <= min(top, cap) else TOP_SPEED_LIMITED
                    reasons.append(DEGRADED_LIMITED if cap < min(allowed, top) else limited)
        curvature = math.tan(steer_rad) / self.vehicle.wheelbase_m
        margin_m = warn_free_m - stop_m
        warn = brake or (math.isfinite(speed) and not stopped and margin_m < speed * cfg.warn_time_s)
        if not warn and wants_motion and moving_that_way and math.isfinite(speed):
            # As the command would have it in warn_time_s: a car speeding up (a driver flooring it near
            # a wall) is warned before the brake too, not only a car already fast.
            ahead_mps = self._speed_ahead(speed, duty, cfg.warn_time_s)
            covered_m = 0.5 * (speed + ahead_mps) * cfg.warn_time_s
            warn = warn_free_m - covered_m < stopping_distance_m(
                ahead_mps, cfg.brake_decel_mps2, latency_s, self.stop_margin_m
            )
        return CollisionVerdict(
            stamp_s=now_s,
            speed_mps=speed_mps,
            curvature_1pm=curvature,
            direction=direction,
            stopping_distance_m=stop_m,
            contact_distance_m=free_m,
            allowed_speed_mps=allowed,
            brake=brake,
            warn=bool(warn),
            reasons=tuple(reasons),
            obstacles_considered=considered,
            duty_limit=duty_limit,
            steer_override_rad=steer_override,
            steer_limit_rad=steer_limit,
        )
