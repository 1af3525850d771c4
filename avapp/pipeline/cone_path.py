"""A path from the cones: the centre line between a track's left and right rows, for the path follower.

**The centre line.** The course is marched in steps of ``step_m`` from a
start pose. At each step the cones are taken in the frame of the step point
and the current heading (``a`` along it, ``l`` to its left); a cone with
``min_lateral_m < |l| < max_lateral_m`` belongs to the left (``l > 0``) or
the right row. Each row's lateral offset at the step point is interpolated
between its nearest cone behind and its nearest cone ahead (within
``window_m``, 1 m, along the heading), so that a missing cone is bridged by
its neighbours (not a longer gap: a curve that SLAM has not mapped yet must
not be bridged by a chord). Where the next cone out is about as far from
them as they are from each other, on the parabola through the three (a
chord lies inside a bending row's arc: 1.6 cm for 0.48 m on 1.8 m) unless
it bows more than ``max_bow_m`` from the chord, else on the chord. With
only one of them, within ``single_cone_m``, that cone's offset is used.
Then:

- both rows seen: the vertex is the midpoint, and the half track width is
  updated (a running mean, ``width_smoothing``);
- one row seen (a row missing for a while): the vertex is offset from it by
  the half track width measured so far (``half_width_m`` before any pair);
- no row: the known cones end here, and so does the line.

A vertex moves at most ``max_curvature_1pm step_m^2`` sideways from the
straight step (a cone of another row, or the end of a row's gap, bends the
line by little, over several steps); the heading of the next step is that
of the last ``heading_points`` vertices (a chord, not one step: a cone's
noise does not turn the march), and the vertices are smoothed by a moving
average over ``2 smooth_points + 1`` of them. Across a gap longer than the
window the line goes on along its heading beside the last cones: at the
1.5 m gap between cone-track's last and first cones it strays by up to
6 cm. No colours are needed: the rows are told apart by side. Closed
courses are driven on by marching on: after a lap the cones ahead are the
first ones again.

**The path the car follows** (``ConePathController``, the ``controller``
node when the route comes from the cones): it marches over the map the
estimator holds (``cone_map``: the known map, or the SLAM map as it grows)
from the car's start pose, and again on every new map, from a point
``freeze_ahead_m`` ahead of the car: the path behind that point is kept
as it is (the follower's place on it and its look-ahead do not jump), the
rest is replanned. The path ends at the mission's goal (the route's end
point, reached after the route's length less half a lap) or where the known
cones end (SLAM, first lap: about the perception's range ahead). Until it
reaches the goal the car *explores*: its top speed is ``explore_speed_mps``,
so that a curve's cones are mapped before the car is in it (on the cameras
a curve's inner cones line up behind each other and are told apart only
about 1 m away: at the course's 1.5 m/s the path into a curve was planned
on its outer row alone, and the car stopped at the outer cones). Once the
map closes the course the path reaches the goal and the course's top speed
applies. Each change is an event (``plan``) in the run log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from avapp.configload import Settings, setting
from avapp.messages import AppEvent, ControlCommand, VehicleState
from avapp.pipeline.cone_map import CONE_MAP
from avapp.pipeline.follower import PathFollower
from avapp.pipeline.longitudinal import SpeedParams
from avapp.pipeline.path import Path
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import ACTUATOR_COMMAND, CONTROL_COMMAND, EVENTS, VEHICLE_STATE, TopicSpec

if TYPE_CHECKING:
    from avapp.pipeline.nodes import BuildContext, ControllerNode

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class ConePathConfig(Settings):
    enabled: bool = setting(
        False,
        help="the controller follows the centre line of the cones the estimator knows (cone_map: the known or the"
        ' SLAM map), replanned on each new map, not the route (a scenario with route = "cones" always does)',
    )
    step_m: float = setting(0.1, unit="m", above=0.0, max=1.0, help="distance between the centre line's vertices")
    half_width_m: float = setting(
        0.3, unit="m", above=0.0, help="half the track's width until a pair of cones has measured it"
    )
    min_lateral_m: float = setting(
        0.08, unit="m", min=0.0, help="a cone nearer the line than this belongs to neither row"
    )
    max_lateral_m: float = setting(0.75, unit="m", above=0.0, help="a cone farther from the line belongs to no row")
    window_m: float = setting(
        1.0,
        unit="m",
        above=0.0,
        help="how far along the line a row's cones bracket a vertex (bridges a missing cone; longer gaps are bridged"
        " by one cone and the heading: a longer window would bridge a curve SLAM has not mapped yet by a chord)",
    )
    max_bow_m: float = setting(
        0.05,
        unit="m",
        min=0.0,
        help="a row's bend, taken from a third cone, is believed up to this far from the chord of two",
    )
    single_cone_m: float = setting(
        0.6, unit="m", above=0.0, help="with one cone of a row only, how near along the line it must be"
    )
    width_smoothing: float = setting(
        0.2, unit="1", above=0.0, max=1.0, help="weight of each new pair in the running half width"
    )
    heading_points: int = setting(3, min=1, max=20, help="vertices whose chord sets the next step's heading")
    max_curvature_1pm: float = setting(
        2.0,
        unit="1/m",
        above=0.0,
        help="a vertex moves at most max_curvature step^2 sideways from the straight step (1 / the tightest radius)",
    )
    smooth_points: int = setting(2, min=0, max=20, help="moving average over 2 n + 1 vertices")
    explore_speed_mps: float = setting(
        1.0,
        unit="m/s",
        above=0.0,
        help="top speed while the path ends where the known cones end (SLAM before its map closes the course: the"
        " cameras tell a curve's inner cones apart only about 1 m away); the course's top speed once it reaches"
        " the goal",
    )
    freeze_ahead_m: float = setting(
        0.6, unit="m", min=0.0, help="replanning keeps the path up to this far ahead of the car (beyond the look-ahead)"
    )


@dataclass(frozen=True)
class CentreLine:
    """A marched centre line: ``points`` (N, 2), the half width measured, and why it ended."""

    points: FloatArray
    half_width_m: float
    ended: str  # "map" (no cone ahead), "goal", "start" (back at its start: closed), "length"

    @property
    def closed(self) -> bool:
        return self.ended == "start"

    @property
    def length_m(self) -> float:
        return float(np.sum(np.hypot(*np.diff(self.points, axis=0).T))) if len(self.points) > 1 else 0.0


def _row_offset(a: FloatArray, lat: FloatArray, cfg: ConePathConfig) -> float | None:
    """The row's lateral offset at a = 0: interpolated between its nearest cones behind and ahead."""
    behind = np.flatnonzero((a <= 0.0) & (a > -cfg.window_m))
    ahead = np.flatnonzero((a > 0.0) & (a < cfg.window_m))
    if len(behind) and len(ahead):
        i = behind[np.argmax(a[behind])]
        j = ahead[np.argmin(a[ahead])]
        linear = float(lat[i] + (lat[j] - lat[i]) * (0.0 - a[i]) / (a[j] - a[i]))
        # A row bends: the chord between two cones lies inside its arc (by spacing^2 / 8 R, 1.6 cm for
        # 0.48 m on 1.8 m). The parabola through a third cone, the next one out, takes the bend.
        others = np.setdiff1d(np.concatenate([behind, ahead]), [i, j])
        if not len(others):
            return linear
        k = others[np.argmin(np.abs(a[others]))]
        ai, aj, ak = float(a[i]), float(a[j]), float(a[k])
        li, lj, lk = float(lat[i]), float(lat[j]), float(lat[k])
        # Only along evenly spaced cones: across a gap the parabola would carry a bend into it.
        third_gap = ai - ak if ak < ai else ak - aj
        if not 0.5 <= third_gap / (aj - ai) <= 2.0:
            return linear
        quad = (
            li * (aj * ak) / ((ai - aj) * (ai - ak))
            + lj * (ai * ak) / ((aj - ai) * (aj - ak))
            + lk * (ai * aj) / ((ak - ai) * (ak - aj))
        )
        return quad if abs(quad - linear) < cfg.max_bow_m else linear
    near = np.flatnonzero(np.abs(a) < cfg.single_cone_m)
    if not len(near):
        return None
    k = near[np.argmin(np.abs(a[near]))]
    return float(lat[k])


def march(
    cones_xy: npt.ArrayLike,
    start_xy: tuple[float, float],
    heading_rad: float,
    cfg: ConePathConfig,
    *,
    max_length_m: float,
    half_width_m: float | None = None,
    goal_xy: tuple[float, float] | None = None,
    goal_after_m: float = math.inf,
    close_at_start: bool = False,
    prefix: FloatArray | None = None,
) -> CentreLine:
    """The centre line from ``start_xy`` along ``heading_rad`` over ``cones_xy`` (M, 2), map frame.

    It ends where no row is seen, after ``max_length_m``, at ``goal_xy`` once
    more than ``goal_after_m`` long (the vertex placed on the goal's normal),
    or, with ``close_at_start``, back at its start after at least twice
    ``window_m`` (its last vertex is then the first). ``prefix`` (K, 2):
    vertices before the start (the kept part of a replanned path), whose last
    ``heading_points`` set the first heading and which the smoothing reads but
    never moves.
    """
    cones = np.asarray(cones_xy, dtype=np.float64).reshape(-1, 2)
    half = cfg.half_width_m if half_width_m is None else half_width_m
    start = np.array(start_xy, dtype=np.float64)
    kept = np.zeros((0, 2)) if prefix is None else np.asarray(prefix, dtype=np.float64).reshape(-1, 2)
    raw: list[FloatArray] = [start]
    heading = heading_rad
    length = 0.0
    ended = "length"
    goal = None if goal_xy is None else np.array(goal_xy, dtype=np.float64)
    max_steps = math.ceil(max_length_m / cfg.step_m)
    for _ in range(max_steps):
        c, s = math.cos(heading), math.sin(heading)
        q0 = raw[-1] + cfg.step_m * np.array([c, s])
        d = cones - q0
        a = d[:, 0] * c + d[:, 1] * s
        lat = -d[:, 0] * s + d[:, 1] * c
        left = (lat > cfg.min_lateral_m) & (lat < cfg.max_lateral_m)
        right = (lat < -cfg.min_lateral_m) & (lat > -cfg.max_lateral_m)
        l_left = _row_offset(a[left], lat[left], cfg) if left.any() else None
        l_right = _row_offset(a[right], lat[right], cfg) if right.any() else None
        if l_left is not None and l_right is not None:
            centre = 0.5 * (l_left + l_right)
            half += cfg.width_smoothing * (0.5 * (l_left - l_right) - half)
        elif l_left is not None:
            centre = l_left - half
        elif l_right is not None:
            centre = l_right + half
        else:
            ended = "map"
            break
        # A cone of another row, or a row's gap, must not throw the line: it bends at most so much a step.
        bend = cfg.max_curvature_1pm * cfg.step_m * cfg.step_m
        q = q0 + max(-bend, min(bend, centre)) * np.array([-s, c])
        length += float(np.hypot(*(q - raw[-1])))
        if goal is not None and length >= goal_after_m:
            # Past the goal's normal (and beside the goal, not across the course): end on it.
            step = q - raw[-1]
            t = float(np.dot(goal - raw[-1], step) / max(float(np.dot(step, step)), 1e-12))
            if t <= 1.0 and float(np.hypot(*(goal - q))) < cfg.max_lateral_m + cfg.step_m:
                raw.append(raw[-1] + max(t, 0.0) * step)
                ended = "goal"
                break
        if close_at_start and length >= 2.0 * cfg.window_m and float(np.hypot(*(q - start))) < 0.75 * cfg.step_m:
            raw.append(start.copy())
            ended = "start"
            break
        raw.append(q)
        # The chord over the last heading_points vertices, reaching back into the prefix while raw is short.
        back = len(raw) - 1 - cfg.heading_points
        first = raw[back] if back >= 0 or not len(kept) else kept[max(0, len(kept) + back)]
        chord = raw[-1] - first
        heading = math.atan2(chord[1], chord[0]) if np.hypot(*chord) > 1e-9 else heading
    points = _smooth(kept, np.array(raw), cfg.smooth_points, closed=ended == "start")
    return CentreLine(points, half, ended)


def _smooth(kept: FloatArray, raw: FloatArray, n: int, *, closed: bool) -> FloatArray:
    """Moving average over 2n + 1 vertices of ``raw`` (the first and last stay); ``kept`` is read, not moved."""
    if n == 0 or len(raw) < 3:
        return raw
    full = np.vstack([kept, raw])
    k0 = len(kept)
    out: FloatArray = np.array(raw, dtype=np.float64)
    for i in range(1, len(raw) - 1):
        j = k0 + i
        lo, hi = max(0, j - n), min(len(full), j + n + 1)
        width = min(j - lo, hi - 1 - j)  # symmetric, so a straight line stays straight
        out[i] = full[j - width : j + width + 1].mean(axis=0)
    if closed:
        out[-1] = out[0]
    return out


def centre_line_route(
    cones_xy: npt.ArrayLike,
    start_xy: tuple[float, float],
    heading_rad: float,
    cfg: ConePathConfig,
    *,
    max_length_m: float,
) -> CentreLine:
    """One lap of the centre line from a start pose: it ends back at the start (closed) or where the cones end."""
    return march(cones_xy, start_xy, heading_rad, cfg, max_length_m=max_length_m, close_at_start=True)


# -- the planner and its controller node ----------------------------------------------


class ConePlanner:
    """The path over the cones the car knows, from its start to the goal; replanned ahead of the car."""

    def __init__(
        self,
        cfg: ConePathConfig,
        *,
        start_xy: tuple[float, float],
        start_heading_rad: float,
        goal_xy: tuple[float, float],
        route_length_m: float,
        lap_length_m: float,
    ) -> None:
        self.cfg = cfg
        self.start_xy = start_xy
        self.start_heading_rad = start_heading_rad
        self.goal_xy = goal_xy
        self.route_length_m = route_length_m
        # The goal counts once the path is this long: the route less half a lap (the goal is where the start was).
        self.goal_after_m = route_length_m - 0.5 * (lap_length_m if lap_length_m > 0.0 else route_length_m)
        self.points: FloatArray = np.zeros((0, 2))
        self.half_width_m: float | None = None
        self.complete = False  # it reaches the goal
        self.replans = 0

    def plan(self, cones_xy: npt.ArrayLike, path_index: int | None) -> bool:
        """Replan from ``freeze_ahead_m`` ahead of segment ``path_index`` (the car's); whether the path changed."""
        cfg = self.cfg
        pts = self.points
        if path_index is None or len(pts) < 2:
            keep = np.zeros((0, 2))
            start, heading, done_m = self.start_xy, self.start_heading_rad, 0.0
        else:
            s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))))
            k = int(np.searchsorted(s, s[min(path_index, len(s) - 1)] + cfg.freeze_ahead_m))
            if k >= len(pts) - 1:
                if self.complete:
                    return False
                k = len(pts) - 1
            k = max(k, 1)
            keep = pts[:k]
            tip = pts[k]
            back = pts[max(0, k - cfg.heading_points)]
            start = (float(tip[0]), float(tip[1]))
            heading = math.atan2(tip[1] - back[1], tip[0] - back[0])
            done_m = float(s[k])
        line = march(
            cones_xy,
            start,
            heading,
            cfg,
            max_length_m=max(self.route_length_m * 1.5 - done_m, cfg.step_m),
            half_width_m=self.half_width_m,
            goal_xy=self.goal_xy,
            goal_after_m=self.goal_after_m - done_m,
            prefix=keep,
        )
        points = np.vstack([keep, line.points])
        if len(points) < 2 or (len(points) == len(pts) and np.array_equal(points, pts)):
            return False
        self.points = points
        self.half_width_m = line.half_width_m
        self.complete = line.ended == "goal"
        self.replans += 1
        return True


def _hold_command(now_s: float, controller: str) -> ControlCommand:
    """No path yet (SLAM before its first cones): stand still, wheels straight."""
    return ControlCommand(
        stamp_s=now_s,
        steer_angle_rad=0.0,
        duty=0.0,
        target_speed_mps=0.0,
        cross_track_error_m=0.0,
        path_progress_m=0.0,
        steer_saturated=False,
        route_done=False,
        controller=controller,
    )


class ConePathController(Node):
    """The path follower on the centre line of the cones the estimator knows, replanned on each new map.

    It reads ``cone_map`` (and declares it, so that it runs beside an
    estimator that publishes none: it then plans once on the course's own
    cones, ``fallback_xy``). Before the first path it holds the car still.
    """

    name = "controller"
    inputs = (VEHICLE_STATE, CONE_MAP)
    feedback = (ACTUATOR_COMMAND,)
    outputs = (CONTROL_COMMAND, EVENTS)
    declares = (CONE_MAP,)
    assert CONTROL_COMMAND.rate_hz is not None
    trigger = Rate(CONTROL_COMMAND.rate_hz)
    timed = True

    def __init__(
        self,
        base: ControllerNode,
        planner: ConePlanner,
        *,
        goal_tolerance_m: float,
        fallback_xy: npt.ArrayLike = (),
    ) -> None:
        self.base = base  # the route's controller node: its follower gets each new path
        self.controller = base.controller
        self.planner = planner
        self.goal_tolerance_m = goal_tolerance_m
        self.fallback_xy = np.asarray(fallback_xy, dtype=np.float64).reshape(-1, 2)
        self._map_stamp_s = -math.inf
        self._hint: int | None = None
        self._has_path = False
        self._heard_map = False
        self._speed_params = base.follower.speed_params  # the course's: exploring caps its top speed
        self._exploring: bool | None = None
        self._event: AppEvent | None = None

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        cone_map = inputs.latest(CONE_MAP)
        state = inputs.latest(VEHICLE_STATE)
        if state is not None and _finite(state):
            if cone_map is not None and cone_map.stamp_s > self._map_stamp_s:
                self._map_stamp_s = cone_map.stamp_s
                self._heard_map = True
                self._replan(np.array([(c.x_m, c.y_m) for c in cone_map.cones], dtype=np.float64), state)
            elif not self._heard_map and not self._has_path:
                self._replan(self.fallback_xy, state)
        out: dict[TopicSpec[Any], Any] = {}
        if not self._has_path:
            if state is not None:
                out[CONTROL_COMMAND] = _hold_command(now_s, self.controller)
        else:
            out.update(self.base.step(inputs, now_s))
        if self._event is not None:
            out[EVENTS] = replace(self._event, stamp_s=now_s)
            self._event = None
        return out

    def _replan(self, cones_xy: FloatArray, state: VehicleState) -> None:
        if self._has_path:
            self._hint = self.base.follower.path.project(state.x_m, state.y_m, hint_index=self._hint).index
        if not self.planner.plan(cones_xy.reshape(-1, 2), self._hint if self._has_path else None):
            return
        # The kept vertices are the same, so the lateral law's place on the path (its hint) holds.
        old = self.base.follower
        self.base.follower = PathFollower(
            Path(self.planner.points),
            old.lateral,
            old.speed,
            self._speed_for_path(),
            goal_tolerance_m=self.goal_tolerance_m,
        )
        self._has_path = True

    def _speed_for_path(self) -> SpeedParams:
        """The course's speed once the path reaches the goal; before, its top speed capped at exploring speed."""
        exploring = not self.planner.complete
        top = self._speed_params.top_speed_mps
        explore = min(top, self.planner.cfg.explore_speed_mps)
        if exploring != self._exploring:
            self._exploring = exploring
            detail = (
                f"exploring at up to {explore:g} m/s: the path ends where the known cones end"
                if exploring
                else f"the path reaches the goal: top speed {top:g} m/s"
            )
            self._event = AppEvent(0.0, "plan", self.name, detail)
        return replace(self._speed_params, top_speed_mps=explore) if exploring else self._speed_params


def _finite(state: VehicleState) -> bool:
    return all(math.isfinite(v) for v in (state.x_m, state.y_m, state.yaw_rad))


def make_cone_path_controller(ctx: BuildContext, base: ControllerNode) -> ConePathController:
    """The controller on the path from the cones, with ``base``'s lateral law, speed loop and predictor."""
    mission = ctx.mission
    route = np.asarray(mission.route_xy, dtype=np.float64)
    planner = ConePlanner(
        ctx.config.cone_path,
        start_xy=(mission.start.x_m, mission.start.y_m),
        start_heading_rad=mission.start.yaw_rad,
        goal_xy=(float(route[-1, 0]), float(route[-1, 1])),
        route_length_m=float(np.sum(np.hypot(*np.diff(route, axis=0).T))),
        lap_length_m=mission.lap_length_m,
    )
    return ConePathController(base, planner, goal_tolerance_m=mission.goal_tolerance_m, fallback_xy=mission.cone_map_xy)
