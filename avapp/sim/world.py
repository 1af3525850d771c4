"""Top-down 2D simulated world: the car as a pymunk rigid body among cones,
obstacles and walls of a ``Scenario``.

The pymunk ``Space`` has no gravity: it integrates the planar rigid bodies
and resolves contacts. Tyre, drag and rolling forces come from the pure
functions in ``avapp.sim.vehicle_model`` and are applied at the axles every
substep; the world holds the states those functions step (servo, driven
wheel, load transfer). Frames: ``map`` for poses, ``base_link`` (x forward,
y left, origin at the centre of gravity) for velocities, REP 103 signs.

Actuator timing: the servo takes a new command only at its PWM frames
(``servo_update_hz``; 50 Hz on the VESC's servo output) and acts on it
``servo_delay_s`` later, within its dead band, lag and slew limit.

Cones are bodies: light dynamic pymunk bodies held by floor friction
(a pivot and a gear joint with no bias and a force limit of ``mu m g``, the
Chipmunk top-down friction idiom). The car pushes them; one that moves
faster than ``CONE_TIP_SPEED_MPS`` after a hit has tipped over (its kinetic
energy lifts its centre of gravity over the base edge): it lies where it
fell, as a 70 x 50 mm body, ``cone_knocked``. Cones at rest sleep, so a
course of a hundred cones costs nothing until one is hit. Every contact
(car with anything, cone with anything) is counted once; touching the same
thing again within ``CONTACT_MERGE_S`` is the same contact (a pushed cone
chatters). Obstacles and walls are solid and static. Everything is
deterministic: no randomness and no wall clock inside.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np
import numpy.typing as npt
import pymunk

try:  # every body's position in one call (pymunk >= 7.1; "experimental", so with a fallback)
    from pymunk import batch as _batch
except ImportError:  # pragma: no cover - the pinned pymunk has it
    _batch = None  # type: ignore[assignment]

from avapp.sim.scenario import Scenario
from avapp.sim.vehicle_model import GRAVITY_MPS2, MotorMode, VehicleModel, steer_step
from avapp.vehicle import VehicleParams

# 1:10 NBR 15071 cone: square base 50 mm, height 70 mm (for perception).
CONE_BASE_M = 0.05
CONE_HEIGHT_M = 0.07
# A 3D-printed 1:10 cone (PLA shell ~1 mm): about 10 g, its centre of
# gravity ~20 mm up (a thin cone shell has it at h/3, the base plate lowers it).
CONE_MASS_KG = 0.01
CONE_CG_HEIGHT_M = 0.02
# PLA on a smooth floor.
CONE_FLOOR_FRICTION = 0.4
# Speed whose kinetic energy lifts the CG over the base edge: g (d - h) = v^2 / 2
# with d the CG's distance to the edge; ~0.49 m/s. A slower push slides the cone
# (the friction's tipping moment mu h_push < b / 2 for any bumper below 60 mm).
CONE_TIP_SPEED_MPS = math.sqrt(2.0 * GRAVITY_MPS2 * (math.hypot(CONE_BASE_M / 2, CONE_CG_HEIGHT_M) - CONE_CG_HEIGHT_M))
# Touching the same thing again within this time is the same contact.
CONTACT_MERGE_S = 0.1
# A body slower than this counts as at rest (pymunk's sleeping threshold).
_IDLE_SPEED_MPS = 0.002
_SLEEP_AFTER_S = 0.3
# A VESC counts 6 tachometer steps per electrical revolution (3 phases, two
# commutation edges each), i.e. 3 x poles per mechanical revolution; with
# ``erpm_per_mps`` already holding the pole pairs, steps = 6 x electrical revs.
TACHO_STEPS_PER_ELECTRICAL_REV = 6

_CAR, _CONE, _OBSTACLE, _WALL = 1, 2, 3, 4
_KIND_BY_TYPE = {_CAR: "car", _CONE: "cone", _OBSTACLE: "obstacle", _WALL: "wall"}
_KIND_CODE = {kind: code for code, kind in _KIND_BY_TYPE.items()}
# Fraction of a substep below which a remainder is rounding noise.
_SUBSTEP_EPS = 1e-9
# The clearance's shapes near the car are looked for this much wider than asked, for the calls after.
_NEAR_MARGIN_M = 0.3


@dataclass(frozen=True, slots=True)
class CarState:
    """Ground-truth car state.

    Pose (m, rad) in the map frame at the centre of gravity; ``vx_mps``,
    ``vy_mps`` in base_link; ``yaw_rate_radps`` CCW positive;
    ``steer_angle_rad`` actual front wheel angle (+ left);
    ``wheel_speed_mps`` rear tread speed; ``erpm`` = wheel speed x
    ``erpm_per_mps``; ``tachometer`` VESC steps (6 per electrical rev);
    ``duty_applied`` the duty the VESC applies (the commanded one in DUTY
    mode unless a current limit holds it back); ``motor_current_a`` and
    ``input_voltage_v`` as the VESC measures them (the battery sags under load).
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
    motor_current_a: float = 0.0
    input_voltage_v: float = 0.0


class SimWorld:
    """The simulated car, its cones and its static surroundings, stepped with fixed substeps."""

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
        # Every contact a cone has (with the car, a cone, an obstacle or a wall),
        # and the knock-overs: (time, cone index).
        self.cone_contacts = 0
        self.knock_events: list[tuple[float, int]] = []
        # The layout as the scenario placed it; ``cone_positions_xy`` is where they are now.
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
        # Servo: the target it tracks, the frames on their way (delay), the next frame.
        self._servo_target_rad = 0.0
        self._servo_queue: deque[tuple[float, float]] = deque()
        self._servo_period_s = 1.0 / params.servo_update_hz
        self._next_frame_s = 0.0
        # Load transfer state: the body acceleration (base_link) as the suspension has followed it.
        self._ax_mps2 = 0.0
        self._ay_mps2 = 0.0
        self._lag_share = -math.expm1(-substep_s / params.load_transfer_time_constant_s)
        # The servo's lag share and slew limit over one substep (``steer_step``'s, worked out once).
        self._steer_share = -math.expm1(-substep_s / params.steer_time_constant_s)
        self._steer_step_limit_rad = params.max_steer_rate_radps * substep_s
        self._frame_eps_s = _SUBSTEP_EPS * substep_s
        self._model = VehicleModel(params)
        self._cos_sin_of = (0.0, 1.0, 0.0)
        self._tacho_per_m = params.erpm_per_mps / 60.0 * TACHO_STEPS_PER_ELECTRICAL_REV

        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.idle_speed_threshold = _IDLE_SPEED_MPS
        space.sleep_time_threshold = _SLEEP_AFTER_S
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
        n_cones = len(self.cones_xy)
        self._cone_bodies: list[pymunk.Body] = []
        self._cone_shapes: list[pymunk.Shape] = []
        self._cone_half_m: list[tuple[float, float]] = []
        self._knocked: npt.NDArray[np.bool_] = np.zeros(n_cones, dtype=bool)
        self._cone_contact_counts: npt.NDArray[np.int64] = np.zeros(n_cones, dtype=np.int64)
        half = CONE_BASE_M / 2.0
        cone_moment = pymunk.moment_for_box(CONE_MASS_KG, (CONE_BASE_M, CONE_BASE_M))
        for i, (x, y) in enumerate(self.cones_xy):
            cone_body = pymunk.Body(mass=CONE_MASS_KG, moment=cone_moment)
            cone_body.position = (float(x), float(y))
            shape = pymunk.Poly.create_box(cone_body, (CONE_BASE_M, CONE_BASE_M))
            shape.collision_type = _CONE
            shape.friction = 0.5
            space.add(cone_body, shape, *_floor_friction(static, cone_body, CONE_BASE_M / 3.0))
            self._shape_ids[shape] = ("cone", i)
            self._cone_bodies.append(cone_body)
            self._cone_shapes.append(shape)
            self._cone_half_m.append((half, half))
        for i, box in enumerate(scenario.obstacles):
            geom = _BoxGeometry.make(box.center_x_m, box.center_y_m, box.length_m / 2.0, box.width_m / 2.0, box.yaw_rad)
            self._boxes[self._add_static(pymunk.Poly(static, geom.corners), _OBSTACLE, i)] = geom
        for i, wall in enumerate(scenario.walls):
            radius_m = wall.thickness_m / 2.0
            seg = pymunk.Segment(static, (wall.x1_m, wall.y1_m), (wall.x2_m, wall.y2_m), radius_m)
            self._segments[self._add_static(seg, _WALL, i)] = _SegmentGeometry(
                wall.x1_m, wall.y1_m, wall.x2_m, wall.y2_m, radius_m
            )
        for type_a, type_b in (
            (_CAR, _CONE),
            (_CAR, _OBSTACLE),
            (_CAR, _WALL),
            (_CONE, _CONE),
            (_CONE, _OBSTACLE),
            (_CONE, _WALL),
        ):
            space.on_collision(type_a, type_b, begin=self._on_begin, separate=self._on_separate)
        # Contacts in progress or recently ended, by pair: the end time (inf while touching).
        self._contact_end_s: dict[tuple[int, int, int, int], float] = {}
        # Cones that may be moving: checked for tipping over after each substep.
        self._moving_cones: set[int] = set()
        # Cones at rest sleep: no integration, no solver work.
        for cone_body in self._cone_bodies:
            cone_body.sleep()

        # Extent of everything, to know when a search box covers it all; the
        # cones' part is redone after they moved.
        self._static_bb: pymunk.BB | None = None
        self._bb_dirty = True
        self._query_filter = pymunk.ShapeFilter()
        # Start small: most calls find a shape within one car width.
        self._clearance_start_m = params.body_width_m
        self._last_clearance_m = math.inf
        self._state_cache: CarState | None = None
        self._cone_boxes: dict[int, tuple[tuple[float, float, float, float, float], _BoxGeometry]] = {}
        # The shapes near the car as last found, the box they were looked for in, the cones among them.
        self._near: list[_NearShape] | None = None
        self._near_bb = pymunk.BB(0.0, 0.0, 0.0, 0.0)
        self._near_cones: list[pymunk.Body] = []
        self._cone_ids = np.array([cone_body.id for cone_body in self._cone_bodies], dtype=np.uintp)
        self._batch_buffer = _batch.Buffer() if _batch is not None else None

    def _add_static(self, shape: pymunk.Shape, collision_type: int, index: int) -> pymunk.Shape:
        shape.collision_type = collision_type
        shape.friction = 0.5
        self._space.add(shape)
        self._shape_ids[shape] = (_KIND_BY_TYPE[collision_type], index)
        return shape

    def _pair(self, arbiter: pymunk.Arbiter) -> tuple[tuple[str, int], tuple[str, int], tuple[int, int, int, int]]:
        shape_a, shape_b = arbiter.shapes
        a = self._shape_ids.get(shape_a, ("car", 0))
        b = self._shape_ids.get(shape_b, ("car", 0))
        ka, kb = _KIND_CODE[a[0]], _KIND_CODE[b[0]]
        key = (ka, a[1], kb, b[1]) if (ka, a[1]) <= (kb, b[1]) else (kb, b[1], ka, a[1])
        return a, b, key

    def _on_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        self._near = None  # something moves something
        a, b, key = self._pair(arbiter)
        ended_s = self._contact_end_s.get(key)
        self._contact_end_s[key] = math.inf
        for ident in (a, b):
            if ident[0] == "cone":
                self._moving_cones.add(ident[1])
        if ended_s is not None and self._contact_time_s - ended_s <= CONTACT_MERGE_S:
            return  # the same contact, resumed
        car_side = a[0] == "car" or b[0] == "car"
        other = b if a[0] == "car" else a
        if car_side:
            self.collisions += 1
            self.collision_events.append((self._contact_time_s, other[0], other[1]))
        for ident in (a, b):
            if ident[0] == "cone":
                self._cone_contact_counts[ident[1]] += 1
        if a[0] == "cone" or b[0] == "cone":
            self.cone_contacts += 1

    def _on_separate(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        _, _, key = self._pair(arbiter)
        self._contact_end_s[key] = self._contact_time_s

    def set_steer_command(self, steer_angle_rad: float) -> None:
        """Target front wheel angle, rad (+ left); non-finite means straight.

        The servo takes it at its next PWM frame and acts on it ``servo_delay_s`` later.
        """
        # The state stays as computed: it holds the wheels' angle, which only the servo moves.
        self._steer_cmd_rad = steer_angle_rad if math.isfinite(steer_angle_rad) else 0.0

    def set_motor_command(self, mode: MotorMode, value: float) -> None:
        """Motor command (see ``motor_current``); non-finite means DUTY 0."""
        if math.isfinite(value):
            self._motor_mode, self._motor_value = mode, float(value)
        else:
            self._motor_mode, self._motor_value = MotorMode.DUTY, 0.0
        self._last_motor_cmd_s = self.time_s
        self.motor_timed_out = False
        self._state_cache = None  # duty_applied reports the command

    @property
    def commanded(self) -> tuple[float, MotorMode, float]:
        """The standing commands: steering target (rad), motor mode and value."""
        return self._steer_cmd_rad, self._motor_mode, self._motor_value

    @property
    def cone_positions_xy(self) -> npt.NDArray[np.float64]:
        """Where each cone is now, (M, 2) m in the map frame (its footprint's centre)."""
        buffer = self._batch_buffer
        if buffer is not None and self._cone_ids.size:
            # One call for every body of the space, matched to the cones by body id:
            # a hundred cones' positions one by one cost ten times as much.
            buffer.clear()
            _batch.get_space_bodies(self._space, _batch.BodyFields.BODY_ID | _batch.BodyFields.POSITION, buffer)
            ids = np.frombuffer(buffer.int_buf(), dtype=np.uintp)
            xy = np.frombuffer(buffer.float_buf(), dtype=np.float64).reshape(-1, 2)
            if len(ids) == len(xy):
                order = np.argsort(ids)
                at = order[np.minimum(np.searchsorted(ids, self._cone_ids, sorter=order), len(ids) - 1)]
                if (ids[at] == self._cone_ids).all():
                    return xy[at]
        return np.array([cone_body.position for cone_body in self._cone_bodies], dtype=np.float64).reshape(-1, 2)

    @property
    def cone_yaws_rad(self) -> npt.NDArray[np.float64]:
        """Each cone's heading, (M,) rad; a knocked cone's points from its base to its tip."""
        return np.array([cone_body.angle for cone_body in self._cone_bodies], dtype=np.float64)

    @property
    def cone_knocked(self) -> npt.NDArray[np.bool_]:
        """Which cones lie knocked over, (M,) bool (a copy)."""
        return np.array(self._knocked, dtype=bool)

    @property
    def cone_contact_counts(self) -> npt.NDArray[np.int64]:
        """Contacts each cone has had, (M,) (a copy)."""
        return np.array(self._cone_contact_counts, dtype=np.int64)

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

    def _servo(self, h_s: float) -> None:
        now_s = self.time_s
        if now_s >= self._next_frame_s - self._frame_eps_s:
            # A PWM frame: the servo reads the pulse width the VESC holds now.
            while now_s >= self._next_frame_s - self._frame_eps_s:
                self._servo_queue.append((self._next_frame_s + self._params.servo_delay_s, self._steer_cmd_rad))
                self._next_frame_s += self._servo_period_s
        queue = self._servo_queue
        while queue and queue[0][0] <= now_s + self._frame_eps_s:
            self._servo_target_rad = queue.popleft()[1]
        if self._steer_angle_rad != self._servo_target_rad:
            if h_s == self._substep_s:
                self._steer_angle_rad = self._steer_substep(self._steer_angle_rad, self._servo_target_rad)
            else:
                self._steer_angle_rad = steer_step(self._steer_angle_rad, self._servo_target_rad, h_s, self._params)

    def _steer_substep(self, steer_angle_rad: float, target_rad: float) -> float:
        """``steer_step`` over one full substep, its constants worked out once (the same arithmetic).

        ``target_rad`` is finite: the world keeps only finite commands.
        """
        max_steer = self._params.max_steer_rad
        target_rad = target_rad if target_rad < max_steer else max_steer  # _clip, as max(-a, min(a, v))
        target_rad = target_rad if target_rad > -max_steer else -max_steer
        error_rad = target_rad - steer_angle_rad
        if abs(error_rad) <= self._params.servo_deadband_rad:
            return steer_angle_rad
        change_rad = error_rad * self._steer_share
        limit = self._steer_step_limit_rad
        change_rad = change_rad if change_rad < limit else limit
        change_rad = change_rad if change_rad > -limit else -limit
        steer_rad = steer_angle_rad + change_rad
        steer_rad = steer_rad if steer_rad < max_steer else max_steer
        return steer_rad if steer_rad > -max_steer else -max_steer

    def _substep(self, h_s: float) -> None:
        if (
            self._command_timeout_s > 0.0
            and not self.motor_timed_out
            and self.time_s - self._last_motor_cmd_s >= self._command_timeout_s
        ):
            # The VESC's timeout thread: no command came in time, brake (or coast).
            self._motor_mode, self._motor_value = MotorMode.BRAKE, self._timeout_brake_current_a
            self.motor_timed_out = True
        model = self._model
        body = self._body
        angle = body.angle
        cos_a, sin_a = math.cos(angle), math.sin(angle)
        vel_x, vel_y = body.velocity
        vx = cos_a * vel_x + sin_a * vel_y
        vy = -sin_a * vel_x + cos_a * vel_y
        yaw_rate = body.angular_velocity
        # The servo moves first: the wheels point where they point during this substep.
        self._servo(h_s)
        delta = self._steer_angle_rad
        if delta != self._cos_sin_of[0]:
            self._cos_sin_of = (delta, math.cos(delta), math.sin(delta))
        _, cos_d, sin_d = self._cos_sin_of
        loads = model.loads(self._ax_mps2, self._ay_mps2)
        wheel_mps = self._wheel_speed_mps
        fx_rear, dfx_dw, fy_front, fy_rear, fx_front = model.tires(vx, vy, yaw_rate, cos_d, sin_d, wheel_mps, loads)
        current_a, dcurrent_dw, _, _ = model.motor(self._motor_mode, self._motor_value, wheel_mps)
        k = model.k
        # The driven wheel, implicitly against the tyre and the motor's back-EMF.
        new_wheel_mps = model.wheel(wheel_mps, k * current_a, k * dcurrent_dw, fx_rear, dfx_dw, h_s)
        self._wheel_speed_mps = new_wheel_mps
        # The tyre force the body gets is the one the implicit step balanced against.
        rear_x = fx_rear + dfx_dw * (new_wheel_mps - wheel_mps) + model.resistance(vx, loads[1])
        front_x = fx_front * cos_d - fy_front * sin_d
        front_y = fx_front * sin_d + fy_front * cos_d
        # One force at the CG (map frame) and the axles' moment about it.
        force_x = front_x + rear_x
        force_y = front_y + fy_rear
        _set_force(body, (cos_a * force_x - sin_a * force_y, sin_a * force_x + cos_a * force_y))
        _set_torque(body, model.lf * front_y - model.lr * fy_rear)
        # The suspension follows the acceleration the tyres give the body.
        share = (
            self._lag_share
            if h_s == self._substep_s
            else -math.expm1(-h_s / self._params.load_transfer_time_constant_s)
        )
        mass_kg = self._params.mass_kg
        self._ax_mps2 += (force_x / mass_kg - self._ax_mps2) * share
        self._ay_mps2 += (force_y / mass_kg - self._ay_mps2) * share
        self._tacho_steps += new_wheel_mps * self._tacho_per_m * h_s
        # Contacts found during this space step are stamped with its end time.
        self._contact_time_s = self.time_s + h_s
        self._space.step(h_s)
        self.time_s += h_s
        if self._moving_cones:
            self._check_cones()

    def _check_cones(self) -> None:
        """Knock over the cones a hit sent faster than the tip speed; forget those at rest."""
        self._bb_dirty = True
        self._near = None
        for i in sorted(self._moving_cones):
            cone_body = self._cone_bodies[i]
            if cone_body.is_sleeping:
                self._moving_cones.discard(i)
                continue
            velocity = cone_body.velocity
            if not self._knocked[i] and velocity.length > CONE_TIP_SPEED_MPS:
                self._knock_over(i, math.atan2(velocity.y, velocity.x))

    def _knock_over(self, index: int, heading_rad: float) -> None:
        """The cone falls over its leading edge and lies there, base to tip along ``heading_rad``."""
        cone_body = self._cone_bodies[index]
        old_shape = self._cone_shapes[index]
        # Lying: the base (where the leading edge was) to the tip, one height further.
        reach_m = (CONE_BASE_M + CONE_HEIGHT_M) / 2.0
        x, y = cone_body.position
        cone_body.position = (x + reach_m * math.cos(heading_rad), y + reach_m * math.sin(heading_rad))
        cone_body.angle = heading_rad
        cone_body.velocity = (0.0, 0.0)
        cone_body.angular_velocity = 0.0
        shape = pymunk.Poly.create_box(cone_body, (CONE_HEIGHT_M, CONE_BASE_M))
        shape.collision_type = _CONE
        shape.friction = old_shape.friction
        self._space.remove(old_shape)
        self._space.add(shape)
        del self._shape_ids[old_shape]
        self._shape_ids[shape] = ("cone", index)
        self._cone_shapes[index] = shape
        self._cone_half_m[index] = (CONE_HEIGHT_M / 2.0, CONE_BASE_M / 2.0)
        cone_body.moment = pymunk.moment_for_box(CONE_MASS_KG, (CONE_HEIGHT_M, CONE_BASE_M))
        self._knocked[index] = True
        self.knock_events.append((self.time_s, index))
        self._near = None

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
        current_a, _, duty, battery_v = self._model.motor(self._motor_mode, self._motor_value, self._wheel_speed_mps)
        x_m, y_m = body.position
        return CarState(
            time_s=self.time_s,
            x_m=float(x_m),
            y_m=float(y_m),
            yaw_rad=math.atan2(sin_a, cos_a),
            vx_mps=cos_a * vel_x + sin_a * vel_y,
            vy_mps=-sin_a * vel_x + cos_a * vel_y,
            yaw_rate_radps=float(body.angular_velocity),
            steer_angle_rad=self._steer_angle_rad,
            wheel_speed_mps=self._wheel_speed_mps,
            erpm=self._wheel_speed_mps * params.erpm_per_mps,
            tachometer=round(self._tacho_steps),
            duty_applied=duty,
            motor_current_a=current_a,
            input_voltage_v=battery_v,
        )

    def clearance_m(self) -> float:
        """Smallest distance, m, from the car's box to any cone, obstacle or wall.

        0 when touching or overlapping; inf with nothing but the car in the
        world. Cones count where they are now. Only shapes near the car are
        examined: the search box grows until the nearest candidate is provably
        the nearest shape.
        """
        if self._bb_dirty:
            self._static_bb = None
            for shape in self._shape_ids:
                bb = shape.cache_bb()
                self._static_bb = bb if self._static_bb is None else self._static_bb.merge(bb)
            self._bb_dirty = bool(self._moving_cones)
        if self._static_bb is None:
            return math.inf
        car_bb = self._car_shape.cache_bb()
        body = self._body
        x_m, y_m = body.position
        car = _BoxGeometry.make(
            float(x_m),
            float(y_m),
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

    def _cone_box(self, index: int) -> _BoxGeometry:
        cone_body = self._cone_bodies[index]
        half_l, half_w = self._cone_half_m[index]
        x, y = cone_body.position
        angle = cone_body.angle
        # Most cones never move: their box is made once, and again only where it changed.
        key = (x, y, angle, half_l, half_w)
        cached = self._cone_boxes.get(index)
        if cached is not None and cached[0] == key:
            return cached[1]
        box = _BoxGeometry.make(float(x), float(y), half_l, half_w, float(angle))
        self._cone_boxes[index] = (key, box)
        return box

    def _shapes_in(self, search_bb: tuple[float, float, float, float]) -> list[_NearShape]:
        """The shapes whose bounding box meets ``search_bb`` (as ``Space.bb_query`` finds them), with their geometry.

        Answered from the shapes near the car found last time, while nothing
        could have moved them: no cone moving (or awake among those near) and
        the search inside the box they were found in. Else the space is asked
        again, ``_NEAR_MARGIN_M`` wider, so that the next calls, the car a few
        centimetres on, are answered from that.
        """
        left, bottom, right, top = search_bb
        near = self._near
        if near is not None:
            near_left, near_bottom, near_right, near_top = self._near_bb
            if (
                near_left <= left
                and near_bottom <= bottom
                and right <= near_right
                and top <= near_top
                and not self._moving_cones
                and all(body.is_sleeping for body in self._near_cones)
            ):
                return [c for c in near if c[0] <= right and left <= c[2] and c[1] <= top and bottom <= c[3]]
        margin = _NEAR_MARGIN_M
        query_bb = pymunk.BB(left - margin, bottom - margin, right + margin, top + margin)
        near = []
        cones: list[pymunk.Body] = []
        for shape in self._space.bb_query(query_bb, self._query_filter):
            ident = self._shape_ids.get(shape)
            if ident is None:
                continue  # the car
            geometry: _BoxGeometry | _SegmentGeometry
            if ident[0] == "cone":
                geometry = self._cone_box(ident[1])
                cones.append(self._cone_bodies[ident[1]])
            else:
                geometry = self._boxes.get(shape) or self._segments[shape]
            shape_left, shape_bottom, shape_right, shape_top = shape.bb
            near.append((shape_left, shape_bottom, shape_right, shape_top, geometry))
        # Only while the cones lie still does the list stay true.
        self._near = None if self._moving_cones else near
        self._near_bb = query_bb
        self._near_cones = cones
        return [c for c in near if c[0] <= right and left <= c[2] and c[1] <= top and bottom <= c[3]]

    def _clearance_search(self, car_bb: pymunk.BB, car: _BoxGeometry, reach_m: float, static_bb: pymunk.BB) -> float:
        static_left, static_bottom, static_right, static_top = static_bb
        while True:
            # A plain tuple: pymunk's BB and its ``contains`` (a C call on converted structs) cost more here.
            search_bb = (car_bb.left - reach_m, car_bb.bottom - reach_m, car_bb.right + reach_m, car_bb.top + reach_m)
            # Branch and bound: the gap between bounding boxes is a lower
            # bound of the true distance, so shapes are examined nearest box
            # first and the search stops once no box can beat the best.
            bounded: list[tuple[float, _BoxGeometry | _SegmentGeometry]] = []
            car_left, car_bottom, car_right, car_top = car_bb
            for left, bottom, right, top, geometry in self._shapes_in(search_bb):
                gap_x = max(left - car_right, car_left - right, 0.0)
                gap_y = max(bottom - car_top, car_bottom - top, 0.0)
                bounded.append((math.hypot(gap_x, gap_y), geometry))
            bounded.sort(key=_first)
            best_m = math.inf
            for bound_m, geometry in bounded:
                if bound_m >= best_m:
                    break
                if isinstance(geometry, _BoxGeometry):
                    best_m = min(best_m, _box_box_distance(car, geometry))
                else:
                    best_m = min(best_m, _box_segment_distance(car, geometry))
            # Anything outside the search box is farther than reach_m.
            # ``search_bb.contains(static_bb)``, as chipmunk's cpBBContainsBB compares.
            search_left, search_bottom, search_right, search_top = search_bb
            if best_m <= reach_m or (
                search_left <= static_left
                and search_right >= static_right
                and search_bottom <= static_bottom
                and search_top >= static_top
            ):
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
        # The corners (half_l, half_w), (-half_l, half_w), (-half_l, -half_w), (half_l, -half_w), written out.
        cl, sl, cw, sw = c * half_l, s * half_l, c * half_w, s * half_w
        ncl, nsl, ncw, nsw = c * -half_l, s * -half_l, c * -half_w, s * -half_w
        corners = (
            (cx + cl - sw, cy + sl + cw),
            (cx + ncl - sw, cy + nsl + cw),
            (cx + ncl - nsw, cy + nsl + ncw),
            (cx + cl - nsw, cy + sl + ncw),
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


# The body's force and torque setters, called as such: ``body.force = f`` goes through pymunk's
# ``__setattr__`` (a Python call for its type hints) before the property, twice a substep.
_set_force = vars(pymunk.Body)["force"].fset
_set_torque = vars(pymunk.Body)["torque"].fset
_first = operator.itemgetter(0)

# A shape near the car: its bounding box (left, bottom, right, top) and its geometry.
_NearShape: TypeAlias = "tuple[float, float, float, float, _BoxGeometry | _SegmentGeometry]"


def _floor_friction(static: pymunk.Body, body: pymunk.Body, lever_m: float) -> tuple[pymunk.Constraint, ...]:
    """Coulomb friction of a body on the floor: velocity-only joints to the static body, force-limited.

    With no bias the joints never pull the body back, they only brake it,
    with at most ``mu m g`` (and ``mu m g lever_m`` against turning).
    """
    limit_n = CONE_FLOOR_FRICTION * body.mass * GRAVITY_MPS2
    pivot = pymunk.PivotJoint(static, body, (0.0, 0.0), (0.0, 0.0))
    gear = pymunk.GearJoint(static, body, 0.0, 1.0)
    for joint, limit in ((pivot, limit_n), (gear, limit_n * lever_m)):
        joint.max_bias = 0.0
        joint.max_force = limit
    return pivot, gear


# Between two disjoint convex shapes the closest pair always has a vertex (or
# segment end) of one of them, so vertex-to-shape distances are exact; a
# shallow overlap puts a vertex inside and gives 0. (A deep "plus sign"
# crossing would be missed, but solid shapes stop the car long before.)
def _box_box_distance(a: _BoxGeometry, b: _BoxGeometry) -> float:
    return min(_corners_to_box(b, a.corners), _corners_to_box(a, b.corners))


def _corners_to_box(box: _BoxGeometry, corners: tuple[tuple[float, float], ...]) -> float:
    """``min(box.point_distance(x, y) for x, y in corners)`` for four corners, written out (the clearance's
    inner loop): the same arithmetic, no calls but ``hypot``."""
    cx, cy, c, s, half_l, half_w = box.cx, box.cy, box.cos_yaw, box.sin_yaw, box.half_l, box.half_w
    ns = -s
    hypot = math.hypot
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = corners
    dx, dy = x0 - cx, y0 - cy
    gap_l, gap_w = abs(c * dx + s * dy) - half_l, abs(ns * dx + c * dy) - half_w
    d0 = hypot(0.0 if gap_l < 0.0 else gap_l, 0.0 if gap_w < 0.0 else gap_w)
    dx, dy = x1 - cx, y1 - cy
    gap_l, gap_w = abs(c * dx + s * dy) - half_l, abs(ns * dx + c * dy) - half_w
    d1 = hypot(0.0 if gap_l < 0.0 else gap_l, 0.0 if gap_w < 0.0 else gap_w)
    dx, dy = x2 - cx, y2 - cy
    gap_l, gap_w = abs(c * dx + s * dy) - half_l, abs(ns * dx + c * dy) - half_w
    d2 = hypot(0.0 if gap_l < 0.0 else gap_l, 0.0 if gap_w < 0.0 else gap_w)
    dx, dy = x3 - cx, y3 - cy
    gap_l, gap_w = abs(c * dx + s * dy) - half_l, abs(ns * dx + c * dy) - half_w
    d3 = hypot(0.0 if gap_l < 0.0 else gap_l, 0.0 if gap_w < 0.0 else gap_w)
    return min(d0, d1, d2, d3)


def _box_segment_distance(box: _BoxGeometry, seg: _SegmentGeometry) -> float:
    """The capsule's end points to the box, the box's corners to the capsule: the point distances
    of ``_BoxGeometry`` and ``_SegmentGeometry`` written out (the same arithmetic)."""
    cx, cy, c, s, half_l, half_w = box.cx, box.cy, box.cos_yaw, box.sin_yaw, box.half_l, box.half_w
    ax, ay, bx, by, radius_m = seg.ax, seg.ay, seg.bx, seg.by, seg.radius_m
    hypot = math.hypot
    dx, dy = ax - cx, ay - cy
    gap_l, gap_w = abs(c * dx + s * dy) - half_l, abs(-s * dx + c * dy) - half_w
    to_a = hypot(0.0 if gap_l < 0.0 else gap_l, 0.0 if gap_w < 0.0 else gap_w)
    dx, dy = bx - cx, by - cy
    gap_l, gap_w = abs(c * dx + s * dy) - half_l, abs(-s * dx + c * dy) - half_w
    to_b = hypot(0.0 if gap_l < 0.0 else gap_l, 0.0 if gap_w < 0.0 else gap_w)
    to_ends = min(to_a, to_b) - radius_m
    ex, ey = bx - ax, by - ay
    length2 = ex * ex + ey * ey
    corner_distances = []
    for x, y in box.corners:
        t = ((x - ax) * ex + (y - ay) * ey) / length2
        t = t if t < 1.0 else 1.0  # max(0, min(1, t)), NaN included
        t = t if t > 0.0 else 0.0
        corner_distances.append(hypot(x - ax - t * ex, y - ay - t * ey) - radius_m)
    return max(0.0, min(to_ends, min(corner_distances)))
