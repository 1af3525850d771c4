"""The pipeline's nodes: pure steps wrapped with their topics.

``ESTIMATORS`` and ``CONTROLLERS`` name what config and the command line can
pick (``sim.estimator``, ``--controller``); a platform may offer more (the
simulator's ground-truth estimator). A factory takes the ``BuildContext``
and returns the node.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path as FsPath
from typing import Any

from avapp.clock import Clock
from avapp.config import Config, ControlProfile
from avapp.messages import ControlCommand, GateState, VehicleState
from avapp.pipeline.estimation import OdometryEstimator
from avapp.pipeline.follower import PathFollower
from avapp.pipeline.lateral import LATERAL_CONTROLLERS, make_lateral_controller
from avapp.pipeline.longitudinal import SpeedPid
from avapp.pipeline.odometry import Pose2D
from avapp.pipeline.path import Path
from avapp.pipeline.prediction import StatePredictor
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import ACTUATOR_COMMAND, CONTROL_COMMAND, MOTOR_TELEMETRY, VEHICLE_STATE
from avapp.vehicle import VehicleParams


@dataclass(frozen=True)
class Mission:
    """What the car is to do: follow ``route_xy`` from ``start`` at up to ``top_speed_mps``."""

    name: str
    route_xy: Any  # (N, 2) array, map frame, m
    start: Pose2D
    top_speed_mps: float
    goal_tolerance_m: float
    duration_s: float  # the run ends after this long (s of the app's clock)
    # The course's surveyed cones (M, 2), map frame, m: what "known map"
    # localization matches against. Empty: none known.
    cone_map_xy: Any = ()
    laps: int = 1  # the route goes this many times round a closed course
    lap_length_m: float = 0.0  # one lap, closing stretch included (0: not a lap course)
    # Mapped obstacles (boxes, walls): closed outlines, each (K, 2) in map, m; the collision watchdog's map.
    obstacle_outlines: Any = ()
    # The car follows the centre line of the cones it knows, not route_xy (the scenario's route = "cones").
    route_from_cones: bool = False


@dataclass(frozen=True)
class BuildContext:
    """Everything a node factory may need."""

    config: Config
    vehicle: VehicleParams
    control: ControlProfile
    mission: Mission
    controller: str
    seed: int
    clock: Clock  # the run's clock (the simulator syncs its world to it)
    # The run's directory, for what a node writes when the run ends (the SLAM map); None: nothing written.
    out_dir: FsPath | None = None


class OdometryNode(Node):
    """Dead reckoning from the motor's ERPM and the steering the gate sent."""

    name = "estimator"
    inputs = (MOTOR_TELEMETRY,)
    feedback = (ACTUATOR_COMMAND,)
    outputs = (VEHICLE_STATE,)
    assert VEHICLE_STATE.rate_hz is not None
    trigger = Rate(VEHICLE_STATE.rate_hz)

    def __init__(self, estimator: OdometryEstimator) -> None:
        self.estimator = estimator

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        sent = inputs.latest(ACTUATOR_COMMAND)
        state = self.estimator.step(inputs.fresh(MOTOR_TELEMETRY), sent.steer_angle_rad if sent else 0.0, now_s)
        return {VEHICLE_STATE: state}


def make_odometry(ctx: BuildContext) -> Node:
    return OdometryNode(OdometryEstimator(ctx.vehicle, ctx.mission.start))


def make_ekf(ctx: BuildContext) -> Node:
    from avapp.pipeline.localization import make_localization

    return make_localization(ctx)


ESTIMATORS: dict[str, Callable[[BuildContext], Node]] = {"odometry": make_odometry, "ekf": make_ekf}

# The study's traffic cones: 50 mm base, 70 mm high.
CONE_HEIGHT_M = 0.07


def camera_perception(ctx: BuildContext, cameras: Iterable[str], *, cone_height_m: float = CONE_HEIGHT_M) -> list[Node]:
    """The detector on the cameras' frames and the floor projection after it: [detector, floor_cones].

    The same on the car and in the simulator (whose cones may be drawn at another scale).
    """
    from avapp.camera import load_rig
    from avapp.drivers.nodes import camera_topic
    from avapp.pipeline.detector import DetectorNode, make_detector
    from avapp.pipeline.ground import FloorConesNode

    config = ctx.config
    topics = [camera_topic(name, config.drivers.camera_rate_hz) for name in cameras]
    detector = DetectorNode(make_detector(config.detector), topics, rate_hz=config.detector.rate_hz)
    floor = FloorConesNode(
        load_rig(ctx.vehicle.name),
        detector.topic,
        cone_height_m=cone_height_m,
        min_score=config.detector.confidence,
        box_offset_x=config.detector.box_offset_x if config.detector.kind == "onnx" else 0.0,
    )
    return [detector, floor]


class ControllerNode(Node):
    """The path follower: lateral law plus speed PID, on the estimated state."""

    name = "controller"
    inputs = (VEHICLE_STATE,)
    # What the gate sent last tick: while it brakes instead of us, the speed
    # loop restarts from the measured speed so its integral does not wind up.
    feedback = (ACTUATOR_COMMAND,)
    outputs = (CONTROL_COMMAND,)
    assert CONTROL_COMMAND.rate_hz is not None
    trigger = Rate(CONTROL_COMMAND.rate_hz)
    timed = True

    def __init__(self, follower: PathFollower, controller: str, predictor: StatePredictor | None = None) -> None:
        self.follower = follower
        self.controller = controller
        self.predictor = predictor

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        state = inputs.fresh(VEHICLE_STATE)
        if state is None:
            return {}  # nothing to act on; the gate sees the command go stale
        if not _finite_state(state):
            # A non-finite estimate must not reach the follower: its filters and
            # its place on the route would keep the NaN after the estimate
            # recovers. The command says so, and the gate stops the car on it.
            return {CONTROL_COMMAND: _non_finite_command(now_s, self.controller)}
        sent = inputs.latest(ACTUATOR_COMMAND)
        if sent is not None and sent.gate_state is not GateState.ENGAGED:
            self.follower.speed.reset()
        if self.predictor is not None:
            if sent is not None:
                self.predictor.record_command(sent.stamp_s, sent.steer_angle_rad)
            state = self.predictor.predict(state, now_s)
        out = self.follower.step(state, now_s)
        return {
            CONTROL_COMMAND: ControlCommand(
                stamp_s=now_s,
                steer_angle_rad=out.steer_angle_rad,
                duty=out.duty,
                target_speed_mps=out.target_speed_mps,
                cross_track_error_m=out.cross_track_error_m,
                path_progress_m=out.progress_m,
                steer_saturated=out.steer_saturated,
                route_done=out.route_done,
                controller=self.controller,
            )
        }


def _finite_state(state: VehicleState) -> bool:
    return all(
        math.isfinite(v)
        for v in (state.x_m, state.y_m, state.yaw_rad, state.vx_mps, state.vy_mps, state.yaw_rate_radps)
    )


def _non_finite_command(now_s: float, controller: str) -> ControlCommand:
    return ControlCommand(
        stamp_s=now_s,
        steer_angle_rad=math.nan,
        duty=math.nan,
        target_speed_mps=0.0,
        cross_track_error_m=math.nan,
        path_progress_m=math.nan,
        steer_saturated=False,
        route_done=False,
        controller=controller,
    )


def make_controller(ctx: BuildContext) -> Node:
    if ctx.controller not in LATERAL_CONTROLLERS:
        from avapp.errors import ConfigError

        raise ConfigError(f"controller {ctx.controller!r}: must be one of {', '.join(LATERAL_CONTROLLERS)}")
    speed = replace(ctx.control.speed, top_speed_mps=ctx.mission.top_speed_mps)
    lateral = make_lateral_controller(
        ctx.controller,
        ctx.control.sliding,
        ctx.control.pursuit,
        wheelbase_m=ctx.vehicle.wheelbase_m,
        max_steer_rad=ctx.vehicle.max_steer_rad,
    )
    follower = PathFollower(
        Path(ctx.mission.route_xy), lateral, SpeedPid(speed), speed, goal_tolerance_m=ctx.mission.goal_tolerance_m
    )
    prediction = ctx.config.prediction
    predictor = StatePredictor(ctx.vehicle, prediction) if prediction.enabled else None
    node = ControllerNode(follower, ctx.controller, predictor)
    if ctx.mission.route_from_cones or ctx.config.cone_path.enabled:
        from avapp.pipeline.cone_path import make_cone_path_controller

        return make_cone_path_controller(ctx, node)
    return node
