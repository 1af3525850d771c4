"""Typed messages exchanged between tasks.

Every message is a frozen dataclass with a monotonic timestamp ``stamp_s``
(seconds on the app's clock, see ``avapp.clock``) and a ``frame_id`` naming
the coordinate frame its geometry is expressed in, as in ROS REP 105:

- ``map``: fixed world frame (the scenario's frame in the simulator);
- ``odom``: fixed, continuous frame of the odometry estimate;
- ``base_link``: attached to the car at its centre of gravity, x forward,
  y left, z up;
- ``camera_<name>``: one per camera (front, rear, left, right).

Conventions (REP 103): SI units, angles in radians, yaw counter-clockwise
positive, steering angle positive to the left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

FRAME_MAP = "map"
FRAME_ODOM = "odom"
FRAME_BASE_LINK = "base_link"


def camera_frame(name: str) -> str:
    """Frame id of the camera called ``name`` (front, rear, left, right)."""
    return f"camera_{name}"


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Estimated planar state of the car at its centre of gravity.

    Pose in ``frame_id`` (odom or map); velocities in base_link.
    """

    stamp_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    yaw_rate_radps: float
    steer_angle_rad: float = 0.0
    frame_id: str = FRAME_ODOM

    @property
    def speed_mps(self) -> float:
        """Signed speed along the body x axis sign, magnitude of the velocity vector."""
        return math.copysign(math.hypot(self.vx_mps, self.vy_mps), self.vx_mps)

    @property
    def sideslip_rad(self) -> float:
        """Vehicle sideslip angle beta: angle between heading and velocity.

        Defined as atan(vy / |vx|) so that it stays bounded when reversing and
        is zero at standstill.
        """
        if abs(self.vx_mps) < 1e-6 and abs(self.vy_mps) < 1e-6:
            return 0.0
        return math.atan2(self.vy_mps, abs(self.vx_mps))


@dataclass(frozen=True, slots=True)
class MotorTelemetry:
    """What a VESC-like motor controller reports (COMM_GET_VALUES subset)."""

    stamp_s: float
    erpm: float
    duty: float
    motor_current_a: float
    input_voltage_v: float
    tachometer: int
    fault_code: int = 0
    timed_out: bool = False
    frame_id: str = FRAME_BASE_LINK
    # What the VESC measures beside the motion (0: not reported, e.g. the simulated motor):
    # the pack current, and the MOSFETs' (the hottest of them) and the motor's temperature.
    input_current_a: float = 0.0
    temp_fet_c: float = 0.0
    temp_motor_c: float = 0.0


@dataclass(frozen=True, slots=True)
class Cone:
    """One cone seen by perception, position in the message's frame."""

    x_m: float
    y_m: float
    confidence: float = 1.0
    # The position's covariance (m^2) where perception knows it; variances of
    # 0 (not given): the consumer's own range-dependent model.
    var_x_m2: float = 0.0
    cov_xy_m2: float = 0.0
    var_y_m2: float = 0.0


@dataclass(frozen=True, slots=True)
class ConeDetections:
    """All cones seen in one perception cycle."""

    stamp_s: float
    cones: tuple[Cone, ...]
    source: str
    frame_id: str = FRAME_BASE_LINK


@dataclass(frozen=True, slots=True)
class Obstacle:
    """Something in the way that is not a cone (a box, a wall, a shoe): its footprint as a circle and its height."""

    x_m: float
    y_m: float
    radius_m: float
    height_m: float
    track_id: int = -1  # the same id over frames while the producer tracks it; -1: untracked


@dataclass(frozen=True, slots=True)
class ObstacleList:
    """Every obstacle one sensor cycle saw (stereo depth), positions in the message's frame."""

    stamp_s: float
    obstacles: tuple[Obstacle, ...]
    source: str
    frame_id: str = FRAME_BASE_LINK


@dataclass(frozen=True, slots=True)
class CollisionVerdict:
    """The collision watchdog's judgement of this tick's command (``avapp.safety.watchdog``).

    The footprint of the car swept along ``curvature_1pm`` for ``stopping_distance_m`` is the stop
    zone; ``contact_distance_m`` is how far along that arc the footprint first touches a known
    obstacle (inf: nothing within range). ``allowed_speed_mps`` is the speed from which the car can
    still stop before contact; ``brake`` asks the gate to brake now. The top view draws the zones.
    """

    stamp_s: float
    speed_mps: float
    curvature_1pm: float
    direction: int  # +1 forward, -1 reverse: the way the command moves the car
    stopping_distance_m: float
    contact_distance_m: float
    allowed_speed_mps: float
    brake: bool
    warn: bool  # a veto is near (haptic warning): the car would have to brake within the warning time
    reasons: tuple[str, ...] = field(default_factory=tuple)
    obstacles_considered: int = 0
    duty_limit: float = math.inf  # the largest |duty| the gate may send now
    steer_limit_rad: float = math.inf  # the largest |steering| at this speed (lateral acceleration)
    steer_override_rad: float = math.nan  # the steering that replaces the command's (its path is clear); nan: none
    frame_id: str = FRAME_BASE_LINK


@dataclass(frozen=True, slots=True)
class ControlCommand:
    """What the controller asks for; the safety gate decides what is sent."""

    stamp_s: float
    steer_angle_rad: float
    duty: float
    target_speed_mps: float
    cross_track_error_m: float
    path_progress_m: float
    steer_saturated: bool
    route_done: bool
    controller: str
    frame_id: str = FRAME_BASE_LINK


class GateState(Enum):
    """States of the safety gate (see ``avapp.safety.gate``)."""

    ENGAGED = "engaged"
    STOPPING = "stopping"
    STOPPED = "stopped"


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """What the safety gate sent to the actuators.

    Exactly one of ``duty`` or ``brake_current_a`` drives the motor: when
    ``brake_current_a`` > 0 the motor brakes and ``duty`` is zero.
    """

    stamp_s: float
    steer_angle_rad: float
    duty: float
    brake_current_a: float
    gate_state: GateState
    reasons: tuple[str, ...] = field(default_factory=tuple)
    frame_id: str = FRAME_BASE_LINK


@dataclass(frozen=True, slots=True)
class AppEvent:
    """Something that happened to the run: start, stop, a device fault, a crash.

    ``kind`` is one of ``EVENT_KINDS``; ``detail`` says what, in one line. Events
    are rare (on change), so the run log tells the story of a run next to
    its data.
    """

    stamp_s: float
    kind: str
    source: str
    detail: str = ""
    frame_id: str = ""


EVENT_KINDS = (
    "start",
    "stop",
    "device_fault",
    "device_recovered",
    "crash",
    "gate",
    "mode",
    "degraded",
    "haptic",
    "plan",
    "fault",
    "warning",
)


@dataclass(frozen=True, slots=True)
class RunInfo:
    """What a run is: published once at start, so that its log explains itself.

    ``config_json`` is the effective configuration (file plus ``--set``) as JSON.
    """

    stamp_s: float
    version: str
    platform: str
    scenario: str
    vehicle: str
    controller: str
    feedforward: str
    seed: int
    lockstep: bool
    duration_limit_s: float
    max_steer_rad: float
    config_json: str
    course_margin_m: float | None = None  # the largest CTE the course allows (None: none given)
    frame_id: str = ""


@dataclass(frozen=True, slots=True)
class ActuatorStatus:
    """Whether the last command reached the servo and the motor controller (the actuation node's)."""

    stamp_s: float
    servo_ok: bool
    motor_ok: bool
    detail: str = ""  # the failing write, one line
    frame_id: str = FRAME_BASE_LINK


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """A localization estimate with its uncertainty (REP 105: pose in ``map``, and ``map -> odom``).

    ``pose_cov`` is the upper triangle of the (x, y, yaw) covariance, row by
    row: xx, xy, xyaw, yy, yyaw, yawyaw (m^2, m rad, rad^2). The sideslip and
    the yaw rate are estimated, not measured; their standard deviations come
    from the filter. ``map_to_odom_*`` is the correction that takes the
    dead-reckoning pose (``odom``) to the map estimate.
    """

    stamp_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    pose_cov: tuple[float, float, float, float, float, float]
    vx_mps: float
    vy_mps: float
    yaw_rate_radps: float
    yaw_rate_std_radps: float
    sideslip_rad: float
    sideslip_std_rad: float
    map_to_odom_x_m: float
    map_to_odom_y_m: float
    map_to_odom_yaw_rad: float
    cones_matched: int  # in the last cone measurement fused
    cones_rejected: int  # outside the association gate: false, unmapped or moved cones
    measurements_replayed: int  # late measurements fused at their capture time, so far
    frame_id: str = FRAME_MAP


@dataclass(frozen=True, slots=True)
class Route:
    """The route the car follows, a polyline in ``frame_id``; published once at start."""

    stamp_s: float
    x_m: tuple[float, ...]
    y_m: tuple[float, ...]
    goal_tolerance_m: float
    top_speed_mps: float
    frame_id: str = FRAME_MAP
    laps: int = 1  # times round a closed course the route goes
    lap_length_m: float = 0.0  # one lap's length, closing stretch included (0: not a lap course)


@dataclass(frozen=True, slots=True)
class CompressedImage:
    """One camera frame, JPEG-encoded: a stereo camera's two eyes side by side (left eye left).

    ``stamp_s`` is the capture time; ``frame_id`` the camera's frame.
    """

    stamp_s: float
    frame_id: str
    format: str
    data: bytes
    sequence: int
