"""Top-down 2D simulated world: the car as a pymunk rigid body among cones,
obstacles and walls of a ``Scenario``.

The pymunk ``Space`` has no gravity: it only integrates the car's planar
rigid-body motion and resolves contacts. Tyre forces come from the pure
functions in ``avapp.sim.vehicle_model`` and are applied at the axles every
substep. Frames: ``map`` for poses, ``base_link`` (x forward, y left, origin
at the centre of gravity) for velocities, REP 103 signs.

Cones are sensors: the car drives through them (a knocked cone does not stop
a car) and each contact is counted once. Obstacles and walls are solid.
Everything is deterministic: no randomness and no wall clock inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pymunk

from avapp.sim.scenario import Scenario
from avapp.sim.vehicle_model import MotorMode, steer_step, tire_forces, wheel_speed_step
from avapp.vehicle import VehicleParams

# 1:10 NBR 15071 cone: square base 50 mm, height 70 mm (for perception).
CONE_BASE_M = 0.05
CONE_HEIGHT_M = 0.07
# A VESC counts 6 tachometer steps per electrical revolution (3 phases, two
# commutation edges each), i.e. 3 x poles per mechanical revolution; with
# ``erpm_per_mps`` already holding the pole pairs, steps = 6 x electrical revs.
TACHO_STEPS_PER_ELECTRICAL_REV = 6

_CAR, _CONE, _OBSTACLE, _WALL = 1, 2, 3, 4
_KIND_BY_TYPE = {_CONE: "cone", _OBSTACLE: "obstacle", _WALL: "wall"}
# Fraction of a substep below which a remainder is rounding noise.
_SUBSTEP_EPS = 1e-9


@dataclass(frozen=True, slots=True)
class CarState:
    """Ground-truth car state.

    Pose (m, rad) in the map frame at the centre of gravity; ``vx_mps``,
    ``vy_mps`` in base_link; ``yaw_rate_radps`` CCW positive;
    ``steer_angle_rad`` actual front wheel angle (+ left);
    ``wheel_speed_mps`` rear tread speed; ``erpm`` = wheel speed x
    ``erpm_per_mps``; ``tachometer`` VESC steps (6 per electrical rev);
    ``duty_applied`` the commanded duty in DUTY mode, otherwise the duty the
    back EMF implies (wheel speed / no-load speed).
    """

    time_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    yaw_rate_radps: float
    steer_angle_rad: float
    wheel_speed_mps: float
    erpm: float
    tachometer: int
    duty_applied: float


class SimWorld:
    """The simulated car and its static surroundings, stepped with fixed substeps."""

    def __init__(
        self,
        scenario: Scenario,
        params: VehicleParams,
        *,
        substep_s: float = 0.0025,
        command_timeout_s: float = 0.0,
        timeout_brake_current_a: float = 0.0,
    ) -> None:
        """``command_timeout_s`` > 0 models the VESC firmware's command timeout: with no motor
        command for that long, the motor switches to brake current ``timeout_brake_current_a``
        (0 A: it coasts) until the next command."""
        if not (math.isfinite(substep_s) and substep_s > 0.0):
            raise ValueError(f"substep_s must be > 0, got {substep_s}")
        params.validate()
        self._params = params
        self._substep_s = substep_s
        self.time_s = 0.0
        self._contact_time_s = 0.0
        self.collisions = 0
        self.collision_events: list[tuple[float, str, int]] = []
        self.cones_xy: npt.NDArray[np.float64] = np.array(scenario.cones_xy, dtype=np.float64).reshape(-1, 2)

        self._command_timeout_s = command_timeout_s
        self._timeout_brake_current_a = timeout_brake_current_a
        self._last_motor_cmd_s = 0.0
        self.motor_timed_out = False
        self._steer_cmd_rad = 0.0
        self._motor_mode = MotorMode.DUTY
        self._motor_value = 0.0
        self._steer_angle_rad = 0.0
        self._wheel_speed_mps = 0.0
        self._tacho_steps = 0.0

        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.sleep_time_threshold = math.inf
        self._space = space

        body = pymunk.Body(mass=params.mass_kg, moment=params.yaw_inertia_kgm2)
        body.position = (scenario.start.x_m, scenario.start.y_m)
        body.angle = scenario.start.yaw_rad
        # Box centred on the CG: the overhangs are not modelled separately.
        car_shape = pymunk.Poly.create_box(body, (params.body_length_m, params.body_width_m))
        car_shape.collision_type = _CAR
        car_shape.friction = 0.5
        space.add(body, car_shape)
        self._body = body
        self._car_shape = car_shape

        self._shape_ids: dict[pymunk.Shape, tuple[str, int]] = {}
        # Plain-float geometry of each static shape for clearance_m, which
        # pymunk's per-call point queries would make ~10x slower.
        self._boxes: dict[pymunk.Shape, _BoxGeometry] = {}
        self._segments: dict[pymunk.Shape, _SegmentGeometry] = {}
        static = space.static_body
        half = CONE_BASE_M / 2.0
        for i, (x, y) in enumerate(self.cones_xy):
            cone = _BoxGeometry.make(float(x), float(y), half, half, 0.0)
            self._boxes[self._add_static(pymunk.Poly(static, cone.corners), _CONE, i, sensor=True)] = cone
        for i, box in enumerate(scenario.obstacles):
            geom = _BoxGeometry.make(box.center_x_m, box.center_y_m, box.length_m / 2.0, box.width_m / 2.0, box.yaw_rad)
            self._boxes[self._add_static(pymunk.Poly(static, geom.corners), _OBSTACLE, i)] = geom
        for i, wall in enumerate(scenario.walls):
            radius_m = wall.thickness_m / 2.0
            seg = pymunk.Segment(static, (wall.x1_m, wall.y1_m), (wall.x2_m, wall.y2_m), radius_m)
            self._segments[self._add_static(seg, _WALL, i)] = _SegmentGeometry(
                wall.x1_m, wall.y1_m, wall.x2_m, wall.y2_m, radius_m
            )
        for kind_type in _KIND_BY_TYPE:
            space.on_collision(_CAR, kind_type, begin=self._on_contact)

        # Extent of everything static, to know when a search box covers it all.
        self._static_bb: pymunk.BB | None = None
        for shape in self._shape_ids:
            bb = shape.cache_bb()
            self._static_bb = bb if self._static_bb is None else self._static_bb.merge(bb)
        self._query_filter = pymunk.ShapeFilter()
        # Start small: most calls find a shape within one car width.
        self._clearance_start_m = params.body_width_m
        self._last_clearance_m = math.inf
        self._state_cache: CarState | None = None

    def _add_static(
        self, shape: pymunk.Shape, collision_type: int, index: int, *, sensor: bool = False
    ) -> pymunk.Shape:
        shape.collision_type = collision_type
        shape.sensor = sensor
        shape.friction = 0.5
        self._space.add(shape)
        self._shape_ids[shape] = (_KIND_BY_TYPE[collision_type], index)
        return shape

    def _on_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        for shape in arbiter.shapes:
            ident = self._shape_ids.get(shape)
            if ident is not None:
                self.collisions += 1
                self.collision_events.append((self._contact_time_s, ident[0], ident[1]))
                return

    def set_steer_command(self, steer_angle_rad: float) -> None:
        """Target front wheel angle, rad (+ left); non-finite means straight."""
        self._steer_cmd_rad = steer_angle_rad if math.isfinite(steer_angle_rad) else 0.0
        self._state_cache = None  # duty_applied reports the command

    def set_motor_command(self, mode: MotorMode, value: float) -> None:
        """Motor command (see ``wheel_speed_step``); non-finite means DUTY 0."""
        if math.isfinite(value):
            self._motor_mode, self._motor_value = mode, float(value)
        else:
            self._motor_mode, self._motor_value = MotorMode.DUTY, 0.0
        self._last_motor_cmd_s = self.time_s
        self.motor_timed_out = False
        self._state_cache = None

    @property
    def commanded(self) -> tuple[float, MotorMode, float]:
        """The standing commands: steering target (rad), motor mode and value."""
        return self._steer_cmd_rad, self._motor_mode, self._motor_value

    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` in substeps of ``substep_s``; a remainder becomes a shorter last substep."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        ratio = dt_s / self._substep_s
        n_full = int(ratio + _SUBSTEP_EPS)
        remainder_s = dt_s - n_full * self._substep_s
        for _ in range(n_full):
            self._substep(self._substep_s)
        if remainder_s > _SUBSTEP_EPS * self._substep_s:
            self._substep(remainder_s)
        self._state_cache = None

    def _substep(self, h_s: float) -> None:
        if (
            self._command_timeout_s > 0.0
            and not self.motor_timed_out
            and self.time_s - self._last_motor_cmd_s >= self._command_timeout_s
        ):
            # The VESC's timeout thread: no command came in time, brake (or coast).
            self._motor_mode, self._motor_value = MotorMode.BRAKE, self._timeout_brake_current_a
            self.motor_timed_out = True
        params = self._params
        body = self._body
        angle = body.angle
        cos_a, sin_a = math.cos(angle), math.sin(angle)
        vel_x, vel_y = body.velocity
        vx = cos_a * vel_x + sin_a * vel_y
        vy = -sin_a * vel_x + cos_a * vel_y
        yaw_rate = body.angular_velocity
        delta = self._steer_angle_rad
        forces = tire_forces(vx, vy, yaw_rate, delta, self._wheel_speed_mps, params)
        body.apply_force_at_local_point(
            (-forces.fy_front_n * math.sin(delta), forces.fy_front_n * math.cos(delta)),
            (params.cg_to_front_m, 0.0),
        )
        body.apply_force_at_local_point((forces.fx_rear_n, forces.fy_rear_n), (-params.cg_to_rear_m, 0.0))
        # Actuators advance over the same substep with the forces frozen
        # (explicit, like pymunk's own integration).
        self._steer_angle_rad = steer_step(delta, self._steer_cmd_rad, h_s, params)
        self._wheel_speed_mps = wheel_speed_step(
            self._wheel_speed_mps, self._motor_mode, self._motor_value, h_s, params
        )
        self._tacho_steps += self._wheel_speed_mps * params.erpm_per_mps / 60.0 * TACHO_STEPS_PER_ELECTRICAL_REV * h_s
        # Contacts found during this space step are stamped with its end time.
        self._contact_time_s = self.time_s + h_s
        self._space.step(h_s)
        self.time_s += h_s

    @property
    def state(self) -> CarState:
        """Current ground-truth state (see ``CarState``); computed once per step."""
        if self._state_cache is None:
            self._state_cache = self._compute_state()
        return self._state_cache

    def _compute_state(self) -> CarState:
        params = self._params
        body = self._body
        angle = body.angle
        cos_a, sin_a = math.cos(angle), math.sin(angle)
        vel_x, vel_y = body.velocity
        if self._motor_mode is MotorMode.DUTY:
            duty = max(-1.0, min(1.0, self._motor_value))
        else:
            duty = max(-1.0, min(1.0, self._wheel_speed_mps / params.no_load_speed_mps))
        return CarState(
            time_s=self.time_s,
            x_m=float(body.position.x),
            y_m=float(body.position.y),
            yaw_rad=math.atan2(sin_a, cos_a),
            vx_mps=cos_a * vel_x + sin_a * vel_y,
            vy_mps=-sin_a * vel_x + cos_a * vel_y,
            yaw_rate_radps=float(body.angular_velocity),
            steer_angle_rad=self._steer_angle_rad,
            wheel_speed_mps=self._wheel_speed_mps,
            erpm=self._wheel_speed_mps * params.erpm_per_mps,
            tachometer=round(self._tacho_steps),
            duty_applied=duty,
        )

    def clearance_m(self) -> float:
        """Smallest distance, m, from the car's box to any cone, obstacle or wall.

        0 when touching or overlapping; inf with nothing static in the world.
        Only shapes near the car are examined: the search box grows until the
        nearest candidate is provably the nearest shape.
        """
        if self._static_bb is None:
            return math.inf
        car_bb = self._car_shape.cache_bb()
        body = self._body
        car = _BoxGeometry.make(
            float(body.position.x),
            float(body.position.y),
            self._params.body_length_m / 2.0,
            self._params.body_width_m / 2.0,
            float(body.angle),
        )
        # The last answer is a good first guess (the car moves little between
        # calls); any start gives the exact result, only the cost changes.
        reach_m = self._clearance_start_m
        if math.isfinite(self._last_clearance_m):
            reach_m = max(reach_m, 1.1 * self._last_clearance_m)
        self._last_clearance_m = self._clearance_search(car_bb, car, reach_m, self._static_bb)
        return self._last_clearance_m

    def _clearance_search(self, car_bb: pymunk.BB, car: _BoxGeometry, reach_m: float, static_bb: pymunk.BB) -> float:
        while True:
            search_bb = pymunk.BB(
                car_bb.left - reach_m, car_bb.bottom - reach_m, car_bb.right + reach_m, car_bb.top + reach_m
            )
            # Branch and bound: the gap between bounding boxes is a lower
            # bound of the true distance, so shapes are examined nearest box
            # first and the search stops once no box can beat the best.
            bounded: list[tuple[float, pymunk.Shape]] = []
            for shape in self._space.bb_query(search_bb, self._query_filter):
                if shape in self._shape_ids:
                    bb = shape.bb
                    gap_x = max(bb.left - car_bb.right, car_bb.left - bb.right, 0.0)
                    gap_y = max(bb.bottom - car_bb.top, car_bb.bottom - bb.top, 0.0)
                    bounded.append((math.hypot(gap_x, gap_y), shape))
            bounded.sort(key=lambda item: item[0])
            best_m = math.inf
            for bound_m, shape in bounded:
                if bound_m >= best_m:
                    break
                box = self._boxes.get(shape)
                if box is not None:
                    best_m = min(best_m, _box_box_distance(car, box))
                else:
                    best_m = min(best_m, _box_segment_distance(car, self._segments[shape]))
            # Anything outside the search box is farther than reach_m.
            if best_m <= reach_m or search_bb.contains(static_bb):
                return best_m
            reach_m = max(2.0 * reach_m, best_m) if math.isfinite(best_m) else 4.0 * reach_m


@dataclass(frozen=True, slots=True)
class _BoxGeometry:
    """Oriented rectangle: centre (m), half sizes (m), heading cos/sin, corners."""

    cx: float
    cy: float
    half_l: float
    half_w: float
    cos_yaw: float
    sin_yaw: float
    corners: tuple[tuple[float, float], ...]

    @staticmethod
    def make(cx: float, cy: float, half_l: float, half_w: float, yaw_rad: float) -> _BoxGeometry:
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        corners = tuple(
            (cx + c * lx - s * ly, cy + s * lx + c * ly)
            for lx, ly in ((half_l, half_w), (-half_l, half_w), (-half_l, -half_w), (half_l, -half_w))
        )
        return _BoxGeometry(cx, cy, half_l, half_w, c, s, corners)

    def point_distance(self, x: float, y: float) -> float:
        """Distance from a map point to the rectangle, 0 inside."""
        dx, dy = x - self.cx, y - self.cy
        gap_l = abs(self.cos_yaw * dx + self.sin_yaw * dy) - self.half_l
        gap_w = abs(-self.sin_yaw * dx + self.cos_yaw * dy) - self.half_w
        return math.hypot(max(gap_l, 0.0), max(gap_w, 0.0))


@dataclass(frozen=True, slots=True)
class _SegmentGeometry:
    """Capsule: segment end points (m) and radius (m)."""

    ax: float
    ay: float
    bx: float
    by: float
    radius_m: float

    def point_distance(self, x: float, y: float) -> float:
        """Distance from a map point to the capsule surface (negative inside)."""
        ex, ey = self.bx - self.ax, self.by - self.ay
        t = ((x - self.ax) * ex + (y - self.ay) * ey) / (ex * ex + ey * ey)
        t = max(0.0, min(1.0, t))
        return math.hypot(x - self.ax - t * ex, y - self.ay - t * ey) - self.radius_m


# Between two disjoint convex shapes the closest pair always has a vertex (or
# segment end) of one of them, so vertex-to-shape distances are exact; a
# shallow overlap puts a vertex inside and gives 0. (A deep "plus sign"
# crossing would be missed, but solid shapes stop the car long before.)
def _box_box_distance(a: _BoxGeometry, b: _BoxGeometry) -> float:
    return min(
        min(b.point_distance(x, y) for x, y in a.corners),
        min(a.point_distance(x, y) for x, y in b.corners),
    )


def _box_segment_distance(box: _BoxGeometry, seg: _SegmentGeometry) -> float:
    to_ends = min(box.point_distance(seg.ax, seg.ay), box.point_distance(seg.bx, seg.by)) - seg.radius_m
    return max(0.0, min(to_ends, min(seg.point_distance(x, y) for x, y in box.corners)))
