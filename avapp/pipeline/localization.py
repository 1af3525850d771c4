"""Localization against the cones: an EKF over pose and velocities that fuses late measurements at their capture time.

State ``s = [x, y, yaw, vx, vy, r]``: the CG's pose in ``map`` and its
velocities in ``base_link`` (m, rad, m/s, rad/s). The car measures neither
its sideslip nor its yaw rate (no IMU by default); both come out of the
process model, a single-track car with linear tyres steered by the angle the
servo reaches (the commands sent, through the servo's lag and slew limit),
corrected by what is measured:

- **wheel speed** from the VESC's ERPM (``h = vx``, its noise grows with
  speed to cover tyre slip), at the telemetry's rate;
- **cones** in ``base_link`` at the camera's capture stamp, matched to a cone
  map by nearest neighbour under a Mahalanobis gate (``h = R(yaw)^T (m - p)``).

**Late measurements.** A cone observation arrives 50-150 ms after its
exposure. The filter keeps a checkpoint of its state after every step and a
log of every measurement by capture time; a measurement older than the
filter's time is inserted in the log, the filter goes back to the last
checkpoint before it and runs forward again through every input and
measurement since, so it is fused exactly as if it had come on time
(``tests/unit/test_localization.py`` checks that equivalence).

**Data association.** Each observation is matched to the nearest map cone
in Mahalanobis distance (its innovation covariance ``H P H^T + R``, with the
map cone's own covariance in it), one map cone per observation, greedily by
distance; one farther than the gate (chi-square, 2 degrees of freedom) is
not used: a false detection, a cone missing from the map, or a knocked
cone. The counts are published.

**Two modes** (``localization.mode``):

- ``known_map``: the cones are a map given at start, ``localization.map_file``
  (a cone-map file, ``avapp/pipeline/cone_map.py``) or, by default, the
  course's own surveyed cones. A map cone's covariance (a map built by SLAM
  has one) is added to the observation's, ``R + R(yaw)^T Sigma_m R(yaw)``.
- ``slam``: the map is built while driving, EKF-SLAM: each mapped cone is two
  more states ``(m_x, m_y)`` in ``map``, correlated with the pose, so that
  seeing the first cones again at the end of a lap corrects the whole map.
  The map frame is the course's, defined by the start pose: the car starts
  there, known to ``slam.initial_*_std`` (with a start as uncertain as in
  known-map mode, map and car could turn together unobserved, and the map
  drifts as a whole: 0.6 deg in three laps of cone-track).
  Policy for what does not match:

  * an observation closer than ``slam.new_cone_range_m`` that matches no
    mapped cone and lies farther than
    ``slam.min_separation_m`` from every one is a *tentative* cone, kept
    beside the filter (its mean and covariance in ``map``); observations of
    later captures that fall in its gate are counted on it. Seen
    ``slam.confirm_sightings`` times, it joins the state, initialised from
    that last observation: ``m = p + R(yaw) z`` with covariance
    ``G_x P_pose G_x^T + R(yaw) R_z R(yaw)^T`` and cross-covariance
    ``G_x P_pose,*`` (``G_x = dm/d(x, y, yaw)``). A tentative cone not seen
    again within ``slam.tentative_timeout_s`` is dropped: a false detection;
  * a match is nearer its cone than ``slam.min_separation_m`` besides being
    in the gate (far away the gate is wide, and an unmapped cone's
    observation would pass it for its mapped neighbour);
  * an unmatched observation closer than ``slam.min_separation_m`` to a
    mapped cone, or within ``slam.new_cone_chi2`` (squared Mahalanobis, with
    the pose's and the cone's uncertainty) of one, is rejected: an outlier,
    a cone pushed a little, or one that cannot yet be told from its
    neighbour (a duplicate of a mapped cone would pull the car towards
    itself; it is mapped once seen nearer, with less noise);
  * a mapped cone that should be seen (closer than ``slam.expected_range_m``)
    and is not matched in ``slam.retire_after_misses`` captures in a row,
    while at least two others are, is *retired*: knocked over or moved. It
    no longer takes part in association and is left out of the map written;
    where it went, it is mapped again as a new cone.

  Decisions that change the map (a cone confirmed, retired, a tentative
  counted) are taken once, when a capture is first fused; a replay after a
  late measurement re-applies them at the same capture, so the state keeps
  the same cones in the same order.

Everything is pure: time is passed in, nothing reads a clock.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from avapp.configload import Settings, section, setting
from avapp.errors import ConfigError
from avapp.messages import FRAME_MAP, PoseEstimate, VehicleState
from avapp.pipeline.cone_map import CONE_MAP, ConeMap, ConeMapMessage, MapCone, load_map, save_map
from avapp.pipeline.estimation import OdometryEstimator
from avapp.pipeline.odometry import speed_from_erpm
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import ACTUATOR_COMMAND, CONES, MOTOR_TELEMETRY, VEHICLE_STATE, TopicSpec
from avapp.vehicle import VehicleParams

if TYPE_CHECKING:
    from avapp.pipeline.nodes import BuildContext

Vector = npt.NDArray[np.float64]
Matrix = npt.NDArray[np.float64]

X, Y, YAW, VX, VY, R = range(6)
N_STATE = 6
# Speed std at start (m/s), twice the r2g's top speed: the first wheel reading is believed.
_START_SPEED_STD_MPS = 3.0
# Below this speed slip angles are ill-defined: the velocities relax to the kinematic car's.
_KINEMATIC_BELOW_MPS = 0.3
_KINEMATIC_RELAX_S = 0.02


MODES = ("known_map", "slam")
COURSE_MAP = "course"
MAP_OUT_NAME = "cone_map.csv"  # the map SLAM built, written into the run's directory at the end


@dataclass(frozen=True, kw_only=True)
class SlamConfig(Settings):
    confirm_sightings: int = setting(
        3, min=1, max=100, help="a new cone joins the map once seen in this many captures (tentative before)"
    )
    tentative_timeout_s: float = setting(
        0.5, unit="s", above=0.0, help="a tentative cone not seen again for this long is dropped: a false detection"
    )
    min_separation_m: float = setting(
        0.15,
        unit="m",
        above=0.0,
        help="an unmatched observation this close to a mapped cone is no new cone (an outlier, a pushed cone)",
    )
    new_cone_chi2: float = setting(
        25.0,
        unit="1",
        above=0.0,
        help="an unmatched observation is a new cone only this far (squared Mahalanobis) from every mapped one:"
        " between the gate and this it is ambiguous, left out",
    )
    new_cone_range_m: float = setting(
        2.0,
        unit="m",
        above=0.0,
        help="a new cone is mapped from observations this close only (a camera's cone 3 m away can be 25 cm off,"
        " a ghost between the rows that bends the path from the cones); farther ones still match mapped cones",
    )
    expected_range_m: float = setting(2.0, unit="m", above=0.0, help="a mapped cone closer than this should be seen")
    retire_after_misses: int = setting(
        10,
        min=1,
        help="a mapped cone that should be seen, unmatched in this many captures in a row while others"
        " match, is retired (knocked or moved)",
    )
    max_landmarks: int = setting(400, min=1, max=5000, help="most cones in the filter's state (two states each)")
    # The map frame is where the car starts: an uncertain start would let map and car turn together, unobserved.
    initial_position_std_m: float = setting(
        0.001, unit="m", above=0.0, help="start pose uncertainty in SLAM (the start defines the map frame)"
    )
    initial_yaw_std_rad: float = setting(0.001, unit="rad", above=0.0, help="start heading uncertainty in SLAM")


@dataclass(frozen=True, kw_only=True)
class LocalizationConfig(Settings):
    mode: str = setting(
        "known_map",
        choices=MODES,
        help='"known_map": match the cones against a map given at start (map_file);'
        ' "slam": build the map while driving (written to the run directory as cone_map.csv at the end)',
    )
    map_file: str = setting(
        COURSE_MAP,
        help='known_map: a cone-map file (CSV, avapp/pipeline/cone_map.py; avapp map export), or "course" for'
        " the course's own surveyed cones",
    )
    accel_noise_mps2: float = setting(3.0, unit="m/s^2", above=0.0, help="process noise: unmodelled acceleration")
    lateral_noise_mps2: float = setting(
        0.5, unit="m/s^2", above=0.0, help="process noise: lateral dynamics the tyre model misses"
    )
    yaw_accel_noise_radps2: float = setting(
        3.0, unit="rad/s^2", above=0.0, help="process noise: yaw dynamics the tyre model misses"
    )
    wheel_speed_noise_mps: float = setting(0.03, unit="m/s", above=0.0, help="wheel speed std at standstill")
    wheel_slip_fraction: float = setting(0.03, unit="1", min=0.0, help="wheel speed std per m/s (tyre slip)")
    motor_current: bool = setting(
        True,
        help="the VESC's motor current drives the speed between wheel readings, and readings of locked or"
        " spinning wheels are left out; false where the current does not move the car (avapp hil sets it:"
        " the wheels turn in the air)",
    )
    wheel_gate_chi2: float = setting(
        10.83,
        unit="1",
        above=0.0,
        help="a wheel speed this many squared std off the estimate is a wheel locking or spinning, not the car"
        " (10.83 = 99.9 %, 1 dof): not fused",
    )
    cone_noise_m: float = setting(0.01, unit="m", above=0.0, help="cone position std at zero range")
    cone_noise_per_m: float = setting(
        0.03, unit="m/m", min=0.0, help="cone position std per m of range, when perception gives none"
    )
    gate_chi2: float = setting(
        9.21, unit="1", above=0.0, help="association gate: squared Mahalanobis distance (9.21 = 99 %, 2 dof)"
    )
    history_s: float = setting(
        0.5, unit="s", above=0.0, max=5.0, help="how late a measurement may come and still be fused"
    )
    initial_position_std_m: float = setting(0.05, unit="m", above=0.0, help="start pose uncertainty")
    initial_yaw_std_rad: float = setting(0.03, unit="rad", above=0.0, help="start heading uncertainty")
    slam: SlamConfig = field(
        default_factory=SlamConfig, metadata=section('mode = "slam": how cones join and leave the map')
    )


@dataclass(frozen=True, slots=True)
class ConeObservation:
    """One cone seen at a capture: its position in ``base_link`` (m) and its 2x2 covariance (m^2)."""

    x_m: float
    y_m: float
    cov_m2: tuple[float, float, float]  # var_x, cov_xy, var_y


@dataclass(slots=True)
class _Measurement:
    time_s: float
    seq: int  # arrival order, so that equal times keep it
    kind: str  # "wheel" or "cones"
    wheel_speed_mps: float = 0.0
    # "wheel": the car's acceleration the motor current read with the speed drives (NaN: not known).
    accel_mps2: float = math.nan
    cones: tuple[ConeObservation, ...] = ()
    fused: bool = False  # once: a replay fuses it again without counting it again
    # SLAM: the cones this capture added to the map, (observation index, landmark id), decided at its first fusion.
    creates: list[tuple[int, int]] = field(default_factory=list)


@dataclass(slots=True)
class _Checkpoint:
    time_s: float
    state: Vector
    cov: Matrix
    steer_rad: float  # the steering angle reached at time_s (servo model)
    command_rad: float  # the command in force from time_s
    landmarks: tuple[int, ...] = ()  # SLAM: the id of each landmark in the state, in state order
    accel_mps2: float = 0.0  # the motor's push along the car in force from time_s (the last wheel reading's)


@dataclass(frozen=True, slots=True)
class Association:
    """What the last cone measurement did: matched map cones, and observations left out."""

    time_s: float
    matched: tuple[tuple[int, int], ...]  # (observation index, map cone index; SLAM: landmark id)
    rejected: int


@dataclass(slots=True)
class _Counters:
    cone_updates: int = 0
    matched: int = 0
    rejected: int = 0
    too_late: int = 0
    replays: int = 0
    wheel_slips: int = 0  # wheel speeds left out: the wheels locked or spun (wheel_gate_chi2)
    last: Association | None = None
    # SLAM
    landmarks_created: int = 0
    false_detections: int = 0  # tentative cones dropped unconfirmed
    retired: int = 0  # mapped cones no longer seen where they were
    map_full: int = 0  # confirmed cones left out: max_landmarks reached


@dataclass(slots=True)
class _Tentative:
    """A cone seen but not confirmed yet: its mean and covariance in map (information-weighted over sightings)."""

    xy: Vector
    cov: Matrix
    sightings: int
    last_seen_s: float


@dataclass(slots=True)
class _LandmarkInfo:
    sightings: int = 1
    misses: int = 0
    retired: bool = False


class ConeEkf:
    """The filter. ``advance(now_s, command_rad)`` each tick; ``add_wheel_speed`` and ``add_cones`` as they come.

    Known map: ``cone_map_xy`` (M, 2) and optionally ``cone_map_cov`` (M, 2, 2).
    SLAM (``slam=True``): the map starts empty and is built in the state.
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        config: LocalizationConfig,
        cone_map_xy: npt.ArrayLike,
        *,
        start_xy_yaw: tuple[float, float, float],
        start_s: float = 0.0,
        cone_map_cov: npt.ArrayLike | None = None,
        slam: bool = False,
    ) -> None:
        self.vehicle = vehicle
        self.config = config
        self.slam = slam
        self.cone_map_xy = np.zeros((0, 2)) if slam else np.asarray(cone_map_xy, dtype=float).reshape(-1, 2)
        if cone_map_cov is None or slam:
            self.cone_map_cov = np.zeros((len(self.cone_map_xy), 2, 2))
        else:
            self.cone_map_cov = np.asarray(cone_map_cov, dtype=float).reshape(-1, 2, 2)
            if len(self.cone_map_cov) != len(self.cone_map_xy):
                raise ValueError(f"{len(self.cone_map_cov)} covariances for {len(self.cone_map_xy)} map cones")
        state = np.zeros(N_STATE)
        state[X], state[Y], state[YAW] = start_xy_yaw
        position_std_m = config.slam.initial_position_std_m if slam else config.initial_position_std_m
        yaw_std_rad = config.slam.initial_yaw_std_rad if slam else config.initial_yaw_std_rad
        # The speed is not known at start: the car may be rolling (a restart at speed),
        # and the wheel-slip gate must take the first reading, not reject it as a lock.
        cov = np.diag(
            [
                position_std_m**2,
                position_std_m**2,
                yaw_std_rad**2,
                _START_SPEED_STD_MPS**2,
                0.02**2,
                0.05**2,
            ]
        )
        self._checkpoints: list[_Checkpoint] = [_Checkpoint(start_s, state, cov, 0.0, 0.0)]
        self._measurements: list[_Measurement] = []
        self._seq = 0
        self.counters = _Counters()
        self._max_fy_front_n, self._max_fy_rear_n = vehicle.axle_grip_n
        # The motor current's push on the car: the tread force through the drive's inertia,
        # at most what the rear tyres' grip passes on (braking hard, the rear wheels lock
        # and the car slows at the grip, not at the current).
        self._push_per_a = vehicle.motor_force_n_per_a / (
            vehicle.mass_kg + vehicle.drive_inertia_kgm2 / vehicle.wheel_radius_m**2
        )
        self._max_push_mps2 = vehicle.tire_friction_long_coeff * 9.81 * vehicle.cg_to_front_m / vehicle.wheelbase_m
        self._rolling_mps2 = vehicle.rolling_resistance_coeff * 9.81
        # SLAM bookkeeping beside the state, changed only at a capture's first fusion.
        self._tentative: list[_Tentative] = []
        self._landmark_info: dict[int, _LandmarkInfo] = {}
        self._next_landmark_id = 0

    # -- what the filter knows -------------------------------------------------

    @property
    def time_s(self) -> float:
        return self._checkpoints[-1].time_s

    @property
    def state(self) -> Vector:
        """The vehicle's six states (the landmarks are in ``landmarks``)."""
        return np.array(self._checkpoints[-1].state[:N_STATE], dtype=np.float64)

    @property
    def cov(self) -> Matrix:
        """The vehicle's 6 x 6 covariance."""
        return np.array(self._checkpoints[-1].cov[:N_STATE, :N_STATE], dtype=np.float64)

    @property
    def full_state(self) -> Vector:
        return np.array(self._checkpoints[-1].state, dtype=np.float64)

    @property
    def full_cov(self) -> Matrix:
        return np.array(self._checkpoints[-1].cov, dtype=np.float64)

    @property
    def landmark_ids(self) -> tuple[int, ...]:
        return self._checkpoints[-1].landmarks

    @property
    def tentative_count(self) -> int:
        return len(self._tentative)

    @property
    def steer_rad(self) -> float:
        return self._checkpoints[-1].steer_rad

    def cone_map(self) -> ConeMap:
        """The map the filter matches against: the known map, or the SLAM map without its retired cones."""
        if not self.slam:
            return ConeMap(
                tuple(
                    MapCone(i, float(x), float(y), float(c[0, 0]), float(c[0, 1]), float(c[1, 1]))
                    for i, ((x, y), c) in enumerate(zip(self.cone_map_xy, self.cone_map_cov, strict=True))
                )
            )
        last = self._checkpoints[-1]
        cones = []
        for k, lid in enumerate(last.landmarks):
            info = self._landmark_info[lid]
            if info.retired:
                continue
            i = N_STATE + 2 * k
            block = last.cov[i : i + 2, i : i + 2]
            cones.append(
                MapCone(
                    lid,
                    float(last.state[i]),
                    float(last.state[i + 1]),
                    float(block[0, 0]),
                    float(block[0, 1]),
                    float(block[1, 1]),
                    observations=info.sightings,
                )
            )
        return ConeMap(tuple(cones))

    # -- inputs ------------------------------------------------------------------

    def advance(self, now_s: float, command_rad: float) -> None:
        """Predict to ``now_s`` (fusing the measurements due meanwhile); ``command_rad`` holds from now on."""
        if now_s > self._checkpoints[-1].time_s:
            self._run(now_s)
        self._checkpoints[-1].command_rad = command_rad if math.isfinite(command_rad) else 0.0
        self._trim(now_s)

    def set_command(self, stamp_s: float, command_rad: float) -> None:
        """The steering command the servo got at ``stamp_s``: from the checkpoint at that time on.

        A command stamped at a checkpoint's time changes that checkpoint's
        command and replays the steps after it; one between checkpoints holds
        from the next one.
        """
        command_rad = command_rad if math.isfinite(command_rad) else 0.0
        times = [c.time_s for c in self._checkpoints]
        k = bisect.bisect_left(times, stamp_s - 1e-9)
        if k >= len(times) or self._checkpoints[k].command_rad == command_rad:
            if k >= len(times):
                self._checkpoints[-1].command_rad = command_rad
            return
        self._checkpoints[k].command_rad = command_rad
        if k < len(times) - 1:
            self._replay_from(k)

    def add_wheel_speed(self, time_s: float, speed_mps: float, motor_current_a: float | None = None) -> None:
        """The wheel speed at ``time_s``, and the motor current read with it (the car's acceleration
        from then on; None: not known, the speed is held)."""
        if math.isfinite(speed_mps):
            accel = math.nan
            if motor_current_a is not None and math.isfinite(motor_current_a):
                accel = max(-self._max_push_mps2, min(self._max_push_mps2, self._push_per_a * motor_current_a))
            self._add(_Measurement(time_s, self._next_seq(), "wheel", wheel_speed_mps=speed_mps, accel_mps2=accel))

    def add_cones(self, time_s: float, cones: Sequence[ConeObservation]) -> None:
        if cones:
            self._add(_Measurement(time_s, self._next_seq(), "cones", cones=tuple(cones)))

    # -- the machinery ---------------------------------------------------------
    # A checkpoint at t holds the estimate with every logged measurement up to
    # t fused; its command holds from t to the next checkpoint.

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _add(self, measurement: _Measurement) -> None:
        times = [c.time_s for c in self._checkpoints]
        if measurement.time_s <= times[0]:
            self.counters.too_late += 1
            return
        keys = [(m.time_s, m.seq) for m in self._measurements]
        self._measurements.insert(bisect.bisect_right(keys, (measurement.time_s, measurement.seq)), measurement)
        if measurement.time_s > times[-1]:
            return  # fused when the filter gets there
        # Late: back to the last checkpoint before it, then forward again
        # through the same steps with the same commands.
        self.counters.replays += 1
        self._replay_from(bisect.bisect_left(times, measurement.time_s) - 1)

    def _replay_from(self, k: int) -> None:
        """Recompute every checkpoint after ``k`` through the same steps and commands."""
        redo = self._checkpoints[k + 1 :]
        del self._checkpoints[k + 1 :]
        for old in redo:
            self._run(old.time_s)
            self._checkpoints[-1].command_rad = old.command_rad

    def _run(self, until_s: float) -> None:
        """From the last checkpoint to ``until_s``: predict to each measurement in between, fuse it."""
        base = self._checkpoints[-1]
        state, cov, steer, command = base.state, base.cov, base.steer_rad, base.command_rad
        accel = base.accel_mps2
        ids = base.landmarks
        t_s = base.time_s
        keys = [(m.time_s, m.seq) for m in self._measurements]
        i = bisect.bisect_right(keys, (t_s, math.inf))
        while i < len(self._measurements) and self._measurements[i].time_s <= until_s:
            m = self._measurements[i]
            state, cov, steer = self._predict(state, cov, steer, command, m.time_s - t_s, accel)
            t_s = m.time_s
            state, cov, ids = self._update(state, cov, ids, m)
            if m.kind == "wheel" and math.isfinite(m.accel_mps2):
                accel = m.accel_mps2
            i += 1
        state, cov, steer = self._predict(state, cov, steer, command, until_s - t_s, accel)
        self._checkpoints.append(_Checkpoint(until_s, state, cov, steer, command, ids, accel))

    def _trim(self, now_s: float) -> None:
        times = [c.time_s for c in self._checkpoints]
        cut = bisect.bisect_left(times, now_s - self.config.history_s) - 1
        if cut > 0:
            del self._checkpoints[:cut]
            # Older measurements are in every kept checkpoint already.
            oldest_s = self._checkpoints[0].time_s
            drop = bisect.bisect_right([m.time_s for m in self._measurements], oldest_s)
            del self._measurements[:drop]

    # -- model -----------------------------------------------------------------

    def _predict(
        self, state: Vector, cov: Matrix, steer: float, command: float, dt_s: float, accel_mps2: float = 0.0
    ) -> tuple[Vector, Matrix, float]:
        """The vehicle's states move, the landmarks stand still: only the vehicle's rows of P change.

        With the step's Jacobian ``F`` (the product of the sub-steps'),
        ``P_vv' = F P_vv F^T + Q`` and ``P_vm' = F P_vm``: O(n), not O(n^3).
        """
        if dt_s <= 0.0:
            return state, cov, steer
        p = self.vehicle
        c = self.config
        vehicle = state[:N_STATE]
        speed = max(abs(float(vehicle[VX])), _KINEMATIC_BELOW_MPS)
        fastest = (p.cornering_stiffness_front_n_per_rad + p.cornering_stiffness_rear_n_per_rad) / (p.mass_kg * speed)
        fastest = max(fastest, 1.0 / _KINEMATIC_RELAX_S)
        steps = max(1, math.ceil(dt_s * fastest / 0.5 - 1e-9))
        h = dt_s / steps
        target = max(-p.max_steer_rad, min(p.max_steer_rad, command))
        lag = -math.expm1(-h / p.steer_time_constant_s)
        max_change = p.max_steer_rate_radps * h
        vv = cov[:N_STATE, :N_STATE]
        jac_all = np.eye(N_STATE)
        # Braking or driving, the rear tyres have that much less grip left for cornering
        # (their friction ellipse): braked at its grip, the rear axle slides and the car yaws.
        fy_rear_max = self._max_fy_rear_n * math.sqrt(max(0.0, 1.0 - (accel_mps2 / self._max_push_mps2) ** 2))
        for _ in range(steps):
            steer = steer + max(-max_change, min(max_change, (target - steer) * lag))
            jac = self._jacobian(vehicle, steer, h, fy_rear_max)
            vehicle = self._f(vehicle, steer, h, fy_rear_max)
            vehicle[VX] += self._push(float(vehicle[VX]), accel_mps2) * h
            vv = jac @ vv @ jac.T
            jac_all = jac @ jac_all
        q = np.zeros(N_STATE)
        q[VX] = (c.accel_noise_mps2 * dt_s) ** 2
        q[VY] = (c.lateral_noise_mps2 * dt_s) ** 2
        q[R] = (c.yaw_accel_noise_radps2 * dt_s) ** 2
        vv = vv + np.diag(q)
        if len(state) == N_STATE:
            return vehicle, 0.5 * (vv + vv.T), steer
        new_state = state.copy()
        new_state[:N_STATE] = vehicle
        new_cov = cov.copy()
        new_cov[:N_STATE, :N_STATE] = 0.5 * (vv + vv.T)
        cross = jac_all @ cov[:N_STATE, N_STATE:]
        new_cov[:N_STATE, N_STATE:] = cross
        new_cov[N_STATE:, :N_STATE] = cross.T
        return new_state, new_cov, steer

    def _push(self, vx_mps: float, accel_mps2: float) -> float:
        """d(vx)/dt from the motor (m/s^2): its push less the rolling resistance, which never reverses the car."""
        if accel_mps2 == 0.0:
            return 0.0
        resist = math.copysign(self._rolling_mps2, vx_mps) if abs(vx_mps) > 0.05 else 0.0
        return accel_mps2 - resist

    def _derivatives(self, s: Vector, steer: float, fy_rear_max: float) -> tuple[float, float]:
        """d(vy)/dt and d(r)/dt (``fy_rear_max``: the rear axle's lateral force limit now, N)."""
        p = self.vehicle
        vx, vy, r = float(s[VX]), float(s[VY]), float(s[R])
        if abs(vx) < _KINEMATIC_BELOW_MPS:
            r_kin = vx * math.tan(steer) / p.wheelbase_m
            return (p.cg_to_rear_m * r_kin - vy) / _KINEMATIC_RELAX_S, (r_kin - r) / _KINEMATIC_RELAX_S
        cos_d, sin_d = math.cos(steer), math.sin(steer)
        vy_front = vy + p.cg_to_front_m * r
        alpha_f = math.atan2(-vx * sin_d + vy_front * cos_d, abs(vx * cos_d + vy_front * sin_d))
        alpha_r = math.atan2(vy - p.cg_to_rear_m * r, abs(vx))
        fy_f = max(-self._max_fy_front_n, min(self._max_fy_front_n, -p.cornering_stiffness_front_n_per_rad * alpha_f))
        fy_r = max(-fy_rear_max, min(fy_rear_max, -p.cornering_stiffness_rear_n_per_rad * alpha_r))
        vy_dot = (fy_f * cos_d + fy_r) / p.mass_kg - vx * r
        r_dot = (p.cg_to_front_m * fy_f * cos_d - p.cg_to_rear_m * fy_r) / p.yaw_inertia_kgm2
        return vy_dot, r_dot

    def _lateral_jacobian(
        self, s: Vector, steer: float, fy_rear_max: float
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """d(vy_dot, r_dot) / d(vx, vy, r) of ``_derivatives``, in the small-slip form.

        An axle at its friction limit passes no slip change on (its force is
        clipped); the kinematic blend below ``_KINEMATIC_BELOW_MPS`` has its own.
        """
        p = self.vehicle
        vx, vy, r = float(s[VX]), float(s[VY]), float(s[R])
        if abs(vx) < _KINEMATIC_BELOW_MPS:
            k = math.tan(steer) / (p.wheelbase_m * _KINEMATIC_RELAX_S)
            tau = 1.0 / _KINEMATIC_RELAX_S
            return (p.cg_to_rear_m * k, -tau, 0.0), (k, 0.0, -tau)
        lf, lr = p.cg_to_front_m, p.cg_to_rear_m
        cos_d, sin_d = math.cos(steer), math.sin(steer)
        vy_front = vy + lf * r
        alpha_f = math.atan2(-vx * sin_d + vy_front * cos_d, abs(vx * cos_d + vy_front * sin_d))
        alpha_r = math.atan2(vy - lr * r, abs(vx))
        cf = p.cornering_stiffness_front_n_per_rad * cos_d
        cr = p.cornering_stiffness_rear_n_per_rad
        if abs(p.cornering_stiffness_front_n_per_rad * alpha_f) >= self._max_fy_front_n:
            cf = 0.0
        if abs(cr * alpha_r) >= fy_rear_max:
            cr = 0.0
        m, iz = p.mass_kg, p.yaw_inertia_kgm2
        dvy = (
            (cf * vy_front + cr * (vy - lr * r)) / (m * vx * vx) - r,
            -(cf + cr) / (m * vx),
            -(cf * lf - cr * lr) / (m * vx) - vx,
        )
        dr = (
            (lf * cf * vy_front - lr * cr * (vy - lr * r)) / (iz * vx * vx),
            -(lf * cf - lr * cr) / (iz * vx),
            -(lf * lf * cf + lr * lr * cr) / (iz * vx),
        )
        return dvy, dr

    def _f(self, s: Vector, steer: float, h: float, fy_rear_max: float) -> Vector:
        yaw, vx, vy, r = float(s[YAW]), float(s[VX]), float(s[VY]), float(s[R])
        vy_dot, r_dot = self._derivatives(s, steer, fy_rear_max)
        cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
        out: Vector = s.copy()
        out[X] += (vx * cos_yaw - vy * sin_yaw) * h
        out[Y] += (vx * sin_yaw + vy * cos_yaw) * h
        out[YAW] += r * h
        out[VY] += vy_dot * h
        out[R] += r_dot * h
        return out

    def _jacobian(self, s: Vector, steer: float, h: float, fy_rear_max: float) -> Matrix:
        yaw, vx, vy = float(s[YAW]), float(s[VX]), float(s[VY])
        cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
        jac = np.eye(N_STATE)
        jac[X, YAW] = (-vx * sin_yaw - vy * cos_yaw) * h
        jac[X, VX] = cos_yaw * h
        jac[X, VY] = -sin_yaw * h
        jac[Y, YAW] = (vx * cos_yaw - vy * sin_yaw) * h
        jac[Y, VX] = sin_yaw * h
        jac[Y, VY] = cos_yaw * h
        jac[YAW, R] = h
        (dvy_dvx, dvy_dvy, dvy_dr), (dr_dvx, dr_dvy, dr_dr) = self._lateral_jacobian(s, steer, fy_rear_max)
        jac[VY, VX] += dvy_dvx * h
        jac[VY, VY] += dvy_dvy * h
        jac[VY, R] += dvy_dr * h
        jac[R, VX] += dr_dvx * h
        jac[R, VY] += dr_dvy * h
        jac[R, R] += dr_dr * h
        return jac

    def _update(
        self, state: Vector, cov: Matrix, ids: tuple[int, ...], m: _Measurement
    ) -> tuple[Vector, Matrix, tuple[int, ...]]:
        if m.kind == "wheel":
            c = self.config
            std = c.wheel_speed_noise_mps + c.wheel_slip_fraction * abs(m.wheel_speed_mps)
            innovation = m.wheel_speed_mps - float(state[VX])
            # Braking hard, the rear wheels lock well below the car's speed (and spin above
            # it at a launch): fused, that reading drags the speed and, through the yaw
            # model, the heading off (cone-track on cameras, lap 3: 0.05 rad, the cones
            # then fail the gate for good). The speed's own variance grows while the
            # readings are left out, so a lasting difference is taken again within ~0.5 s.
            # Without the motor current the filter cannot follow a brake, so every reading counts.
            gated = math.isfinite(m.accel_mps2)
            if gated and innovation * innovation > c.wheel_gate_chi2 * (float(cov[VX, VX]) + std * std):
                if not m.fused:
                    m.fused = True
                    self.counters.wheel_slips += 1
                return state, cov, ids
            m.fused = True
            h = np.zeros((1, len(state)))
            h[0, VX] = 1.0
            new_state, new_cov = _kalman(state, cov, h, np.array([innovation]), np.array([[std**2]]))
            return new_state, new_cov, ids
        return self._update_cones(state, cov, ids, m)

    def _landmarks(self, state: Vector, cov: Matrix, ids: tuple[int, ...]) -> tuple[Vector, Matrix, Matrix, Vector]:
        """What association matches against: positions (M, 2), covariances (M, 2, 2), pose cross-covariances
        (M, 3, 2) and whether each may be matched (M,)."""
        if not self.slam:
            n = len(self.cone_map_xy)
            return self.cone_map_xy, self.cone_map_cov, np.zeros((n, 3, 2)), np.ones(n, dtype=bool)
        n = len(ids)
        xy = state[N_STATE:].reshape(n, 2)
        k = np.arange(n)
        rows = N_STATE + 2 * k
        lm_cov = np.empty((n, 2, 2))
        lm_cov[:, 0, 0] = cov[rows, rows]
        lm_cov[:, 0, 1] = cov[rows, rows + 1]
        lm_cov[:, 1, 0] = cov[rows + 1, rows]
        lm_cov[:, 1, 1] = cov[rows + 1, rows + 1]
        cross = np.stack([cov[:3, rows], cov[:3, rows + 1]], axis=2)  # (3, n, 2) -> below (n, 3, 2)
        active = np.array([not self._landmark_info[i].retired for i in ids], dtype=bool)
        return xy, lm_cov, np.transpose(cross, (1, 0, 2)), active

    def _update_cones(
        self, state: Vector, cov: Matrix, ids: tuple[int, ...], m: _Measurement
    ) -> tuple[Vector, Matrix, tuple[int, ...]]:
        first = not m.fused
        m.fused = True
        if first:
            self.counters.cone_updates += 1
        lm_xy, lm_cov, lm_cross, active = self._landmarks(state, cov, ids)
        pairs: list[tuple[int, int]] = []
        x, y, yaw = float(state[X]), float(state[Y]), float(state[YAW])
        cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
        rot_t = np.array([[cos_yaw, sin_yaw], [-sin_yaw, cos_yaw]])  # R(yaw)^T: map -> base_link
        pred_x = pred_y = np.zeros(0)
        nearest_d2 = np.full(len(m.cones), np.inf)
        if len(lm_xy):
            dx = lm_xy[:, 0] - x
            dy = lm_xy[:, 1] - y
            pred_x = cos_yaw * dx + sin_yaw * dy
            pred_y = -sin_yaw * dx + cos_yaw * dy
            pairs, nearest_d2 = self._associate(m, cov, pred_x, pred_y, rot_t, lm_cov, lm_cross, active)
        rejected = len(m.cones) - len(pairs)
        if first:
            self.counters.matched += len(pairs)
            self.counters.rejected += rejected
        self.counters.last = Association(m.time_s, tuple((o, ids[j] if self.slam else j) for o, j in pairs), rejected)
        if pairs:
            # One stacked update with every matched cone of the capture.
            n = len(pairs)
            h = np.zeros((2 * n, len(state)))
            nu = np.zeros(2 * n)
            r_all = np.zeros((2 * n, 2 * n))
            for k, (obs_index, map_index) in enumerate(pairs):
                obs = m.cones[obs_index]
                rows = slice(2 * k, 2 * k + 2)
                h[rows, :3] = _cone_jacobian(float(pred_x[map_index]), float(pred_y[map_index]), cos_yaw, sin_yaw)
                nu[2 * k] = obs.x_m - pred_x[map_index]
                nu[2 * k + 1] = obs.y_m - pred_y[map_index]
                r_all[rows, rows] = _obs_cov(obs)
                if self.slam:
                    col = N_STATE + 2 * map_index
                    h[rows, col : col + 2] = rot_t
                else:
                    r_all[rows, rows] += rot_t @ lm_cov[map_index] @ rot_t.T
            state, cov = _kalman(state, cov, h, nu, r_all)
        if not self.slam:
            return state, cov, ids
        if first:
            self._bookkeep(state, ids, m, pairs, nearest_d2, pred_x, pred_y, active)
        return self._create_landmarks(state, cov, ids, m)

    def _associate(
        self,
        m: _Measurement,
        cov: Matrix,
        pred_x: Vector,
        pred_y: Vector,
        rot_t: Matrix,
        lm_cov: Matrix,
        lm_cross: Matrix,
        active: Vector,
    ) -> tuple[list[tuple[int, int]], Vector]:
        """Greedy nearest-neighbour pairs (observation, map index) under the Mahalanobis gate, and each
        observation's smallest squared Mahalanobis distance to any map cone (inf: none within 1 m)."""
        obs_xy = np.array([(o.x_m, o.y_m) for o in m.cones])
        obs_cov = np.array([_obs_cov(o) for o in m.cones])
        # Pairs that can pass the gate at all (within 1 m), then the
        # Mahalanobis test on all of them at once.
        near = np.hypot(obs_xy[:, None, 0] - pred_x[None, :], obs_xy[:, None, 1] - pred_y[None, :]) < 1.0
        near &= active[None, :].astype(bool)
        near_obs, near_map = np.nonzero(near)
        if not len(near_obs):
            return [], np.full(len(m.cones), np.inf)
        cos_yaw, sin_yaw = float(rot_t[0, 0]), float(rot_t[0, 1])
        px, py = pred_x[near_map], pred_y[near_map]
        h3 = np.zeros((len(near_obs), 2, 3))
        h3[:, 0, 0], h3[:, 0, 1], h3[:, 0, 2] = -cos_yaw, -sin_yaw, py
        h3[:, 1, 0], h3[:, 1, 1], h3[:, 1, 2] = sin_yaw, -cos_yaw, -px
        # S = Hp P_pp Hp^T + Hp P_pm Hm^T + (.)^T + Hm P_mm Hm^T + R, with Hm = R(yaw)^T.
        s_cov = np.einsum("kab,bc,kdc->kad", h3, cov[:3, :3], h3) + obs_cov[near_obs]
        cross = np.einsum("kab,kbc,dc->kad", h3, lm_cross[near_map], rot_t)
        s_cov += cross + np.transpose(cross, (0, 2, 1))
        s_cov += np.einsum("ab,kbc,dc->kad", rot_t, lm_cov[near_map], rot_t)
        nu_x = obs_xy[near_obs, 0] - px
        nu_y = obs_xy[near_obs, 1] - py
        a_, b_, d_ = s_cov[:, 0, 0], s_cov[:, 0, 1], s_cov[:, 1, 1]
        d2 = (d_ * nu_x * nu_x - 2 * b_ * nu_x * nu_y + a_ * nu_y * nu_y) / (a_ * d_ - b_ * b_)
        nearest_d2 = np.full(len(m.cones), np.inf)
        np.minimum.at(nearest_d2, near_obs, d2)
        passed = d2 <= self.config.gate_chi2
        if self.slam:
            # Far from the car the gate is wide: an unmapped cone's observation would pass it for its mapped
            # neighbour (seed 3: 26 cm off, pulling the car 9 cm). A match is nearer than two cones can stand.
            passed &= np.hypot(nu_x, nu_y) < self.config.slam.min_separation_m
        candidates = sorted((float(d2[k]), int(near_obs[k]), int(near_map[k])) for k in np.flatnonzero(passed))
        used_obs: set[int] = set()
        used_map: set[int] = set()
        pairs: list[tuple[int, int]] = []
        for _, obs_index, map_index in candidates:
            if obs_index in used_obs or map_index in used_map:
                continue
            used_obs.add(obs_index)
            used_map.add(map_index)
            pairs.append((obs_index, map_index))
        return pairs, nearest_d2

    # -- SLAM: cones joining and leaving the map -------------------------------------

    def _bookkeep(
        self,
        state: Vector,
        ids: tuple[int, ...],
        m: _Measurement,
        pairs: list[tuple[int, int]],
        nearest_d2: Vector,
        pred_x: Vector,
        pred_y: Vector,
        active: Vector,
    ) -> None:
        """A capture's first fusion: sightings and misses of mapped cones, tentative cones, which to confirm."""
        cfg = self.config.slam
        matched = {j for _, j in pairs}
        for j in matched:
            info = self._landmark_info[ids[j]]
            info.sightings += 1
            info.misses = 0
        if len(matched) >= 2:
            # Perception works (others match): a cone in range and unseen counts a miss.
            in_range = np.flatnonzero(np.hypot(pred_x, pred_y) < cfg.expected_range_m)
            for j in in_range.tolist():
                info = self._landmark_info[ids[j]]
                if j in matched or info.retired:
                    continue
                info.misses += 1
                if info.misses >= cfg.retire_after_misses:
                    info.retired = True
                    self.counters.retired += 1
        # Tentative cones not seen for too long were false detections.
        kept = [t for t in self._tentative if m.time_s - t.last_seen_s <= cfg.tentative_timeout_s]
        self.counters.false_detections += len(self._tentative) - len(kept)
        self._tentative = kept
        used_obs = {o for o, _ in pairs}
        yaw = float(state[YAW])
        rot = _rotation(yaw)
        mapped = state[N_STATE:].reshape(-1, 2)[active] if len(ids) else np.zeros((0, 2))
        seen: set[int] = set()
        for obs_index, obs in enumerate(m.cones):
            if obs_index in used_obs or math.hypot(obs.x_m, obs.y_m) > cfg.new_cone_range_m:
                continue
            xy = state[:2] + rot @ np.array([obs.x_m, obs.y_m])
            if len(mapped) and float(np.min(np.hypot(*(mapped - xy).T))) < cfg.min_separation_m:
                continue  # near a mapped cone: an outlier, or that cone pushed a little
            if nearest_d2[obs_index] < cfg.new_cone_chi2:
                continue  # outside the gate but not clearly apart: which cone it is, is not known
            cov_xy = rot @ _obs_cov(obs) @ rot.T
            best: tuple[float, int] | None = None
            for k, t in enumerate(self._tentative):
                if k in seen:
                    continue
                d = xy - t.xy
                d2 = float(d @ np.linalg.solve(t.cov + cov_xy, d))
                if d2 <= self.config.gate_chi2 and (best is None or d2 < best[0]):
                    best = (d2, k)
            if best is None:
                t = _Tentative(xy, cov_xy, 1, m.time_s)
                self._tentative.append(t)
                seen.add(len(self._tentative) - 1)
            else:
                t = self._tentative[best[1]]
                seen.add(best[1])
                info_sum = np.linalg.inv(t.cov) + np.linalg.inv(cov_xy)
                new_cov = np.linalg.inv(info_sum)
                t.xy = new_cov @ (np.linalg.solve(t.cov, t.xy) + np.linalg.solve(cov_xy, xy))
                t.cov = new_cov
                t.sightings += 1
                t.last_seen_s = m.time_s
            if t.sightings >= cfg.confirm_sightings:
                if len(self._landmark_info) >= cfg.max_landmarks:
                    self.counters.map_full += 1
                else:
                    lid = self._next_landmark_id
                    self._next_landmark_id += 1
                    self._landmark_info[lid] = _LandmarkInfo(sightings=t.sightings)
                    m.creates.append((obs_index, lid))
                    self.counters.landmarks_created += 1
                t.sightings = -(10**9)  # spent: removed below
        self._tentative = [t for t in self._tentative if t.sightings > 0]

    def _create_landmarks(
        self, state: Vector, cov: Matrix, ids: tuple[int, ...], m: _Measurement
    ) -> tuple[Vector, Matrix, tuple[int, ...]]:
        """Add the cones this capture confirmed (again, on a replay) to the state."""
        for obs_index, lid in m.creates:
            if lid in ids:
                continue
            state, cov = initialise_landmark(state, cov, m.cones[obs_index])
            ids = (*ids, lid)
        return state, cov, ids

    def observation_from(
        self, x_m: float, y_m: float, var: tuple[float, float, float] | None = None
    ) -> ConeObservation:
        """A cone observation with the configured range-dependent noise when perception gives no covariance."""
        if var is not None and all(math.isfinite(v) for v in var) and var[0] > 0 and var[2] > 0:
            return ConeObservation(x_m, y_m, var)
        std = self.config.cone_noise_m + self.config.cone_noise_per_m * math.hypot(x_m, y_m)
        return ConeObservation(x_m, y_m, (std**2, 0.0, std**2))


def _rotation(yaw_rad: float) -> Matrix:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


def initialise_landmark(state: Vector, cov: Matrix, obs: ConeObservation) -> tuple[Vector, Matrix]:
    """The state and covariance with one more landmark, seen once as ``obs`` (base_link) from the state's pose.

    ``m = p + R(yaw) z``; with ``G_x = dm/d(x, y, yaw)`` and ``G_z = R(yaw)``:
    ``P_mm = G_x P_pp G_x^T + G_z R_z G_z^T``, ``P_m* = G_x P_p*`` (p: the
    pose's three states, *: every state).
    """
    yaw = float(state[YAW])
    rot = _rotation(yaw)
    z = np.array([obs.x_m, obs.y_m])
    mean = state[:2] + rot @ z
    g_x = np.zeros((2, len(state)))
    g_x[0, 0] = g_x[1, 1] = 1.0
    g_x[0, YAW] = -math.sin(yaw) * z[0] - math.cos(yaw) * z[1]
    g_x[1, YAW] = math.cos(yaw) * z[0] - math.sin(yaw) * z[1]
    cross = g_x @ cov  # (2, n)
    p_mm = cross @ g_x.T + rot @ _obs_cov(obs) @ rot.T
    n = len(state)
    new_cov = np.zeros((n + 2, n + 2))
    new_cov[:n, :n] = cov
    new_cov[n:, :n] = cross
    new_cov[:n, n:] = cross.T
    new_cov[n:, n:] = 0.5 * (p_mm + p_mm.T)
    return np.concatenate([state, mean]), new_cov


def _obs_cov(obs: ConeObservation) -> Matrix:
    vx, cxy, vy = obs.cov_m2
    return np.array([[vx, cxy], [cxy, vy]])


def _cone_jacobian(pred_x: float, pred_y: float, cos_yaw: float, sin_yaw: float) -> Matrix:
    """d h / d (x, y, yaw) for h = R(yaw)^T (m - p)."""
    return np.array([[-cos_yaw, -sin_yaw, pred_y], [sin_yaw, -cos_yaw, -pred_x]])


def _kalman(state: Vector, cov: Matrix, h: Matrix, innovation: Vector, r: Matrix) -> tuple[Vector, Matrix]:
    """The EKF update: in Joseph form (keeps the covariance symmetric and positive) for the vehicle's six
    states; with landmarks in the state (O(n^3) for Joseph) in the standard form ``P - K H P``, symmetrised."""
    hp = h @ cov
    s = hp @ h.T + r
    gain = np.linalg.solve(s, hp).T
    new_state = state + gain @ innovation
    if len(state) == N_STATE:
        i_kh = np.eye(N_STATE) - gain @ h
        new_cov = i_kh @ cov @ i_kh.T + gain @ r @ gain.T
    else:
        new_cov = cov - gain @ hp
    return new_state, 0.5 * (new_cov + new_cov.T)


# -- the node -------------------------------------------------------------------

LOCALIZATION = TopicSpec(
    "localization",
    PoseEstimate,
    100.0,
    "estimator",
    "pose in map with its covariance, estimated sideslip and yaw rate, map -> odom, association counts",
)
ODOMETRY = TopicSpec(
    "odometry",
    VehicleState,
    100.0,
    "estimator",
    "dead reckoning on the same telemetry, in odom: what the car knows without cones",
)


class LocalizationNode(Node):
    """The EKF on the motor telemetry, the cones and the steering sent; a dead-reckoning twin beside it.

    It publishes the map it matches against on ``cone_map`` at the topic's
    rate (the known map, or the SLAM map as it grows), so that the run log
    holds it from the start to the end; ``map_out`` (SLAM) is where the map
    is written when the run ends.
    """

    name = "estimator"
    inputs = (MOTOR_TELEMETRY, CONES)
    feedback = (ACTUATOR_COMMAND,)
    outputs = (VEHICLE_STATE, LOCALIZATION, ODOMETRY, CONE_MAP)
    declares = (LOCALIZATION, ODOMETRY, CONE_MAP)
    assert VEHICLE_STATE.rate_hz is not None
    trigger = Rate(VEHICLE_STATE.rate_hz)

    def __init__(
        self, ekf: ConeEkf, odometry: OdometryEstimator, *, map_source: str = "course", map_out: FsPath | None = None
    ) -> None:
        self.ekf = ekf
        self.odometry = odometry
        self.map_source = "slam" if ekf.slam else map_source
        self.map_out = map_out
        self._telemetry_stamp_s = -math.inf
        self._cones_stamp_s = -math.inf
        self._next_map_s = -math.inf
        self._known_cones = () if ekf.slam else ekf.cone_map().cones

    def map_message(self, now_s: float) -> ConeMapMessage:
        ekf = self.ekf
        if not ekf.slam:
            return ConeMapMessage(now_s, self._known_cones, self.map_source)
        return ConeMapMessage(
            now_s, ekf.cone_map().cones, self.map_source, tentative=ekf.tentative_count, retired=ekf.counters.retired
        )

    def close(self) -> None:
        """SLAM: the map as it stands at the end, into ``map_out``."""
        if self.ekf.slam and self.map_out is not None:
            c = self.ekf.counters
            save_map(
                self.map_out,
                self.ekf.cone_map(),
                comments=[
                    f"built by SLAM until t = {self.ekf.time_s:.2f} s: {c.landmarks_created} cones confirmed,"
                    f" {c.retired} retired, {c.false_detections} tentative dropped"
                ],
            )

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        ekf = self.ekf
        sent = inputs.latest(ACTUATOR_COMMAND)
        if sent is not None:
            # The servo got this command when the gate sent it (last tick).
            ekf.set_command(sent.stamp_s, sent.steer_angle_rad)
        telemetry = inputs.fresh(MOTOR_TELEMETRY)
        if telemetry is not None and telemetry.stamp_s > self._telemetry_stamp_s:
            self._telemetry_stamp_s = telemetry.stamp_s
            speed_mps = speed_from_erpm(telemetry.erpm, self.odometry.vehicle.erpm_per_mps)
            current = telemetry.motor_current_a if ekf.config.motor_current else None
            ekf.add_wheel_speed(telemetry.stamp_s, speed_mps, current)
        cones = inputs.latest(CONES)
        if cones is not None and cones.stamp_s > self._cones_stamp_s:
            self._cones_stamp_s = cones.stamp_s
            ekf.add_cones(
                cones.stamp_s,
                [ekf.observation_from(c.x_m, c.y_m, (c.var_x_m2, c.cov_xy_m2, c.var_y_m2)) for c in cones.cones],
            )
        ekf.advance(now_s, sent.steer_angle_rad if sent is not None else 0.0)
        odom = self.odometry.step(telemetry, sent.steer_angle_rad if sent is not None else 0.0, now_s)
        out: dict[TopicSpec[Any], Any] = {}
        if now_s >= self._next_map_s:
            self._next_map_s = now_s + CONE_MAP.period_s - 1e-9
            out[CONE_MAP] = self.map_message(now_s)
        s, cov = ekf.state, ekf.cov
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(cov))):
            # A diverged filter must not steer the car: the controller and the
            # gate stop it on a non-finite state.
            nan_state = VehicleState(now_s, *(math.nan,) * 6, frame_id=FRAME_MAP)
            return {**out, VEHICLE_STATE: nan_state, ODOMETRY: odom}
        state = VehicleState(
            stamp_s=now_s,
            x_m=float(s[X]),
            y_m=float(s[Y]),
            yaw_rad=float(s[YAW]),
            vx_mps=float(s[VX]),
            vy_mps=float(s[VY]),
            yaw_rate_radps=float(s[R]),
            steer_angle_rad=ekf.steer_rad,
            frame_id=FRAME_MAP,
        )
        beta, beta_std = _sideslip(s, cov)
        # map -> odom: the transform T with T * odom_pose = map_pose.
        dyaw = float(s[YAW]) - odom.yaw_rad
        cos_d, sin_d = math.cos(dyaw), math.sin(dyaw)
        last = ekf.counters.last
        estimate = PoseEstimate(
            stamp_s=now_s,
            x_m=state.x_m,
            y_m=state.y_m,
            yaw_rad=state.yaw_rad,
            pose_cov=(
                float(cov[X, X]),
                float(cov[X, Y]),
                float(cov[X, YAW]),
                float(cov[Y, Y]),
                float(cov[Y, YAW]),
                float(cov[YAW, YAW]),
            ),
            vx_mps=state.vx_mps,
            vy_mps=state.vy_mps,
            yaw_rate_radps=state.yaw_rate_radps,
            yaw_rate_std_radps=math.sqrt(max(float(cov[R, R]), 0.0)),
            sideslip_rad=beta,
            sideslip_std_rad=beta_std,
            map_to_odom_x_m=state.x_m - (cos_d * odom.x_m - sin_d * odom.y_m),
            map_to_odom_y_m=state.y_m - (sin_d * odom.x_m + cos_d * odom.y_m),
            map_to_odom_yaw_rad=dyaw,
            cones_matched=len(last.matched) if last else 0,
            cones_rejected=last.rejected if last else 0,
            measurements_replayed=ekf.counters.replays,
        )
        return {**out, VEHICLE_STATE: state, LOCALIZATION: estimate, ODOMETRY: odom}


def _sideslip(s: Vector, cov: Matrix) -> tuple[float, float]:
    """beta = atan2(vy, vx) and its std by first-order propagation."""
    vx, vy = float(s[VX]), float(s[VY])
    speed2 = vx * vx + vy * vy
    if speed2 < 1e-6:
        return 0.0, 0.0
    grad = np.array([-vy / speed2, vx / speed2])
    var = float(grad @ cov[np.ix_([VX, VY], [VX, VY])] @ grad)
    return math.atan2(vy, vx), math.sqrt(max(var, 0.0))


def make_localization(ctx: BuildContext) -> Node:
    """The estimator in the configured mode: known map (the course's cones or a map file) or SLAM."""
    config = ctx.config.localization
    start = ctx.mission.start
    slam = config.mode == "slam"
    if slam and config.map_file != COURSE_MAP:
        raise ConfigError(
            f"localization.map_file = {config.map_file!r}: a map file is for mode known_map; slam starts empty"
        )
    if slam or config.map_file == COURSE_MAP:
        known = ConeMap.from_xy(ctx.mission.cone_map_xy)
        source = COURSE_MAP
    else:
        known = load_map(config.map_file)
        source = f"file:{config.map_file}"
    ekf = ConeEkf(
        ctx.vehicle,
        config,
        known.xy,
        cone_map_cov=known.cov,
        slam=slam,
        start_xy_yaw=(start.x_m, start.y_m, start.yaw_rad),
    )
    map_out = ctx.out_dir / MAP_OUT_NAME if slam and ctx.out_dir is not None else None
    return LocalizationNode(ekf, OdometryEstimator(ctx.vehicle, start), map_source=source, map_out=map_out)
