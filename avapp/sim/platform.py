"""The ``sim`` platform: a scenario's world, simulated devices, ground-truth nodes.

Its nodes, in tick order:

- ``plant`` (100 Hz): integrates the world from the last tick to now with
  the commands the simulated devices hold, publishes ``sim_truth``;
- ``truth_perception`` (captures at 15 Hz, ticks at 100 Hz to deliver on time): the cones the cameras see
  (``sim.perception = "truth"``), on ``cones``;
- ``estimator`` when the state source is the truth (``sim.estimator = "truth"``, or "auto" on truth
  perception): the true state with noise;
- ``referee`` (100 Hz, after the gate): ends the run once the route is
  completed and the car has settled, or at the duration.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Coroutine
from typing import Any

import numpy as np
import numpy.typing as npt

from avapp.config import Config
from avapp.drivers.base import Camera, Gamepad
from avapp.drivers.nodes import Devices
from avapp.errors import ScenarioError
from avapp.messages import ConeDetections, VehicleState
from avapp.pipeline.nodes import ESTIMATORS, BuildContext, Mission
from avapp.pipeline.odometry import Pose2D
from avapp.pipeline.path import Path
from avapp.platform import Parts, Platform, RunOptions
from avapp.report import Completion
from avapp.runtime import Inputs, Node, Outputs, Rate, StopRun
from avapp.sim.drivers import SimResources, sim_motor, sim_servo
from avapp.sim.families import all_outlines, course_map_outlines
from avapp.sim.faults import FAULTS, FaultEvents, FaultPlan, FaultWindow, check_window, parse_fault
from avapp.sim.scenario import Scenario, load_scenario, start_conflicts
from avapp.sim.timing import DelayLine, History
from avapp.sim.topics import SIM_SCENE, SIM_TRUTH, Polygon, SimScene, SimTruth
from avapp.sim.truth import TruthConeSource, TruthStateEstimator
from avapp.sim.world import CarState, SimWorld
from avapp.topics import CONES, VEHICLE_STATE, TopicSpec

# The documented key of the fast path: cones from the simulator's truth instead of
# the rendered cameras (and, with sim.estimator = "auto", the true state), for
# tests, sweeps and benchmarks that need many runs.
TRUTH_PERCEPTION = 'sim.perception="truth"'

# After the route end is reached the run waits for the car to stop, at most this long.
SETTLE_AFTER_DONE_S = 3.0


class PlantNode(Node):
    """Moves the world to ``now_s`` and publishes the truth.

    It integrates the whole interval since its last tick, however long: after
    a stalled event loop the car has moved on as a real one would (the VESC's
    command timeout, modelled in the world, stops its motor meanwhile).
    """

    name = "plant"
    outputs = (SIM_TRUTH,)
    trigger = Rate(100.0)

    def __init__(self, world: SimWorld, *, history_s: float = 1.0) -> None:
        self.world = world
        self._last_s: float | None = None
        self._lock = threading.Lock()
        # The state as it was, for sensors that report it late (telemetry).
        self.history: History[CarState] = History(history_s)

    def advance_to(self, now_s: float) -> None:
        """Integrate the world up to ``now_s`` under the commands it holds.

        The simulated devices call this before every command and reading, so
        that a command takes effect at the time it is sent, not at the next
        plant tick (after a stall the gate may step before the plant does).
        """
        # In real time the loop guard's thread brakes through a simulated device too: one caller at a
        # time, and a caller whose clock reading is older than the last step's takes the world as it is.
        with self._lock:
            dt_s = 0.0 if self._last_s is None else now_s - self._last_s
            if self._last_s is None or dt_s > 0.0:
                self._last_s = now_s
            if dt_s > 0.0:
                self.world.step(dt_s)
            self.history.record(self._last_s, self.world.state)

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        del inputs
        self.advance_to(now_s)
        car = self.world.state
        truth = SimTruth(
            stamp_s=now_s,
            x_m=car.x_m,
            y_m=car.y_m,
            yaw_rad=car.yaw_rad,
            vx_mps=car.vx_mps,
            vy_mps=car.vy_mps,
            yaw_rate_radps=car.yaw_rate_radps,
            steer_angle_rad=car.steer_angle_rad,
            wheel_speed_mps=car.wheel_speed_mps,
            erpm=car.erpm,
            tachometer=car.tachometer,
            duty_applied=car.duty_applied,
            clearance_m=self.world.clearance_m(),
            collisions=self.world.collisions,
        )
        return {SIM_TRUTH: truth}


class TruthPerceptionNode(Node):
    """The cones the cameras see at each capture, delivered ``latency_s`` later with the capture stamp.

    It ticks with the plant so that a delivery comes when it is due, not at
    the next capture; it captures at the ``cones`` topic's rate.
    """

    name = "truth_perception"
    inputs = (SIM_TRUTH,)
    outputs = (CONES,)
    assert CONES.rate_hz is not None
    trigger = Rate(100.0)

    def __init__(self, source: TruthConeSource, *, latency_s: float = 0.0) -> None:
        self.source = source
        self._pending: DelayLine[ConeDetections] = DelayLine(latency_s)
        assert CONES.rate_hz is not None
        self._capture_period_s = 1.0 / CONES.rate_hz
        self._next_capture_s: float | None = None

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        truth = inputs.latest(SIM_TRUTH)
        if truth is not None and (self._next_capture_s is None or now_s >= self._next_capture_s - 1e-9):
            self._pending.push(now_s, self.source.step(truth, now_s))
            start_s = now_s if self._next_capture_s is None else self._next_capture_s
            self._next_capture_s = start_s + self._capture_period_s
        due = self._pending.pop_due(now_s)
        return {CONES: due} if due is not None else {}


class TruthEstimatorNode(Node):
    """The true state with noise, delivered ``latency_s`` after its capture, with the capture stamp."""

    name = "estimator"
    inputs = (SIM_TRUTH,)
    outputs = (VEHICLE_STATE,)
    assert VEHICLE_STATE.rate_hz is not None
    trigger = Rate(VEHICLE_STATE.rate_hz)

    def __init__(self, estimator: TruthStateEstimator, *, latency_s: float = 0.0) -> None:
        self.estimator = estimator
        self._pending: DelayLine[VehicleState] = DelayLine(latency_s)

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        # The state of the capture instant, stamped with it, out once its
        # latency has passed: the controller sees how old it is.
        truth = inputs.latest(SIM_TRUTH)
        if truth is not None:
            self._pending.push(now_s, self.estimator.step(truth, now_s))
        state = self._pending.pop_due(now_s)
        return {VEHICLE_STATE: state} if state is not None else {}


class RefereeNode(Node):
    """Ends the run: route completed and settled, or the duration is up.

    The run ends after the tick in which it decides (``StopRun``): every node
    due then still steps, so the last tick is complete in the log.
    """

    name = "referee"
    inputs = (SIM_TRUTH,)
    trigger = Rate(100.0)

    def __init__(self, completion: Completion, *, duration_s: float, stopped_speed_mps: float) -> None:
        self.completion = completion
        self.duration_s = duration_s
        self.stopped_speed_mps = stopped_speed_mps

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        truth = inputs.latest(SIM_TRUTH)
        if truth is None:
            return {}
        if self.completion.reached(truth.x_m, truth.y_m, now_s):
            done_at = self.completion.completed_at_s
            assert done_at is not None
            if abs(truth.vx_mps) < self.stopped_speed_mps or now_s - done_at >= SETTLE_AFTER_DONE_S:
                raise StopRun("route_completed")
        elif now_s >= self.duration_s:
            raise StopRun("duration")
        return {}


class SimPlatform(Platform):
    name = "sim"

    def __init__(self, config: Config, options: RunOptions, *, world: SimWorld | None = None) -> None:
        """``world``: go on in that world, as it is (a restarted process on the same car, ``avapp.sim.restart``)."""
        super().__init__(config, options)
        self._resumed = world
        scenario = load_scenario(options.scenario or config.sim.scenario, seed=options.seed)
        if options.start is not None:
            from avapp.sim.scenario import Pose2D as ScenarioPose

            start = options.start
            scenario = dataclasses.replace(scenario, start=ScenarioPose(start.x_m, start.y_m, start.yaw_rad))
        self.scenario: Scenario = scenario
        windows = [
            check_window(FaultWindow(*fault), f"scenario {scenario.name!r}: faults") for fault in scenario.faults
        ]
        windows += [parse_fault(text) for text in options.faults]
        self.faults = FaultPlan(windows, real_time=not options.fast)
        self.world: SimWorld | None = None  # made by build()

    def own_run(self) -> Coroutine[Any, Any, int] | None:
        """With ``--fault process_kill@T+D``: the killed process and the one started after it (avapp.sim.restart)."""
        from avapp.sim.restart import check_restart, restart_main, wants_restart

        if not wants_restart(self.options):
            return None
        check_restart(self.options)  # a ConfigError (one line) where it cannot be acted out
        return restart_main(self.config, self.options)

    @classmethod
    def list_scenarios(cls) -> list[tuple[str, str]]:
        from avapp.sim.scenario import list_scenarios

        return list_scenarios()

    @classmethod
    def list_faults(cls) -> list[tuple[str, str, str]]:
        return [(f.name, f.target, f.description) for f in FAULTS.values()]

    @property
    def vehicle_name(self) -> str:
        return self.scenario.vehicle

    def mission(self) -> Mission:
        s = self.scenario
        top_speed = self.options.top_speed_mps if self.options.top_speed_mps is not None else s.top_speed_mps
        laps = self.options.laps
        duration = self.options.duration_s if self.options.duration_s is not None else s.max_duration_s * laps
        route_xy = s.laps_route_xy(laps)
        lap_length_m = 0.0
        if s.closed:
            lap_length_m = s.route_length_m + float(np.hypot(*(s.route_xy[0] - s.route_xy[-1])))
        return Mission(
            name=s.name,
            route_xy=route_xy,
            start=Pose2D(s.start.x_m, s.start.y_m, s.start.yaw_rad),
            top_speed_mps=top_speed,
            goal_tolerance_m=s.goal_tolerance_m,
            duration_s=duration,
            cone_map_xy=s.cones_xy,
            laps=laps,
            lap_length_m=lap_length_m,
            route_from_cones=s.route_from_cones,
            # The course's map, as surveyed: where the boxes and walls stand (not where the sim has them now);
            # a family may leave some off it (adversarial-unmapped: the boxes, for stereo alone to find).
            obstacle_outlines=course_map_outlines(s),
        )

    def build(self, ctx: BuildContext) -> Parts:
        s = self.scenario
        config = self.config
        if self._resumed is None:
            self._check_start(ctx)
        world = self.world = self._resumed or SimWorld(
            s,
            ctx.vehicle,
            substep_s=config.sim.physics_substep_s,
            command_timeout_s=config.drivers.vesc_timeout_s,
            timeout_brake_current_a=config.drivers.vesc_timeout_brake_current_a,
        )
        plant = PlantNode(world)
        clock = ctx.clock
        timing = config.sim.timing
        shared = SimResources(
            world=world,
            vehicle=ctx.vehicle,
            max_duty=config.safety.max_duty,
            faults=self.faults,
            sync=lambda: plant.advance_to(clock.now()),
            history=plant.history.at,
            telemetry_latency_s=timing.latency_s("telemetry_latency_s"),
            quantise_telemetry=timing.quantised,
        )
        if self.options.vesc == "emulator":
            # The car's serial driver, speaking the VESC protocol over a pty
            # to an emulator that drives the simulated motor and servo.
            from avapp.sim.vesc_emulator import open_emulated_vesc

            motor, servo, close_link = open_emulated_vesc(
                world,
                ctx.vehicle,
                config.drivers,
                sync=shared.sync,
                max_duty=config.safety.max_duty,
                faults=self.faults,
            )
            devices = Devices(motor=motor, servo=servo, shared_closers=[close_link])
        else:
            devices = Devices(motor=sim_motor(config.drivers, shared), servo=sim_servo(config.drivers, shared))
        if config.sim.cameras.enabled or config.sim.perception == "camera":
            devices.cameras = self._cameras(ctx, world, plant, timing.latency_s("camera_latency_s"))
        devices.gamepad = self._gamepad(ctx, world)
        perception_seed, estimator_seed = np.random.SeedSequence(ctx.seed).spawn(2)
        perception = TruthConeSource(
            s.cones_xy,
            config.sim.truth_perception,
            np.random.default_rng(perception_seed),
            positions=lambda: world.cone_positions_xy,
        )
        if config.sim.state_source == "truth":
            estimator: Node = TruthEstimatorNode(
                TruthStateEstimator(config.sim.truth_estimator, np.random.default_rng(estimator_seed)),
                latency_s=timing.latency_s("state_latency_s"),
            )
        else:
            estimator = ESTIMATORS[config.sim.state_source](ctx)
        referee = RefereeNode(
            Completion(Path(ctx.mission.route_xy), s.goal_tolerance_m),
            duration_s=ctx.mission.duration_s,
            stopped_speed_mps=config.safety.stopped_speed_mps,
        )
        scene = SimScene(
            stamp_s=0.0,
            scenario=s.name,
            cones_x_m=tuple(float(x) for x in s.cones_xy[:, 0]),
            cones_y_m=tuple(float(y) for y in s.cones_xy[:, 1]),
            obstacles=tuple(_polygon(box.corners_xy()) for box in s.obstacles),
            walls=tuple(Polygon((w.x1_m, w.x2_m), (w.y1_m, w.y2_m)) for w in s.walls),
        )
        extra_topics: list[TopicSpec[Any]] = []
        if config.sim.perception == "camera":
            # The car's own pipeline: rendered images, the detector, the floor.
            perception_nodes = self._camera_perception(ctx, devices)
            extra_topics.append(perception_nodes[0].outputs[0])
        else:
            perception_nodes = [TruthPerceptionNode(perception, latency_s=timing.latency_s("cones_latency_s"))]
        nodes: list[Node] = [plant, *(self.faults.wrap_node(n) for n in perception_nodes), referee]
        if self.faults:
            nodes.append(FaultEvents(self.faults))
        return Parts(
            devices=devices,
            nodes=nodes,
            topics=[SIM_TRUTH, SIM_SCENE, *extra_topics],
            once=[(SIM_SCENE, scene)],
            estimator=estimator,
            course_margin_m=s.margin_m,
            wrap_node=self.faults.wrap_node if self.faults else None,
        )

    def _cameras(self, ctx: BuildContext, world: SimWorld, plant: PlantNode, latency_s: float) -> dict[str, Camera]:
        """The rig's stereo cameras, rendered from the true pose at the clock's time."""
        from avapp.camera import load_rig
        from avapp.sim.cameras import RigRenderer, make_sim_cameras
        from avapp.sim.render import SceneRenderer
        from avapp.sim.scenario import Pose2D as ScenarioPose

        c = self.config.sim.cameras
        renderer = RigRenderer(
            SceneRenderer(self.scenario, seed=ctx.seed),
            load_rig(ctx.vehicle.name),
            render_size=(c.render_width_px, c.render_height_px),
        )
        clock = ctx.clock

        def pose_source() -> tuple[ScenarioPose, float]:
            # The frame read now was exposed ``latency_s`` ago: the car as it was then, with that stamp.
            now_s = clock.now()
            car = world.state
            if latency_s > 0.0:
                car = plant.history.at(now_s - latency_s) or car
                now_s = max(now_s - latency_s, 0.0)
            return ScenarioPose(car.x_m, car.y_m, car.yaw_rad), now_s

        from avapp.sim.render import ConeLayout

        def cone_source() -> ConeLayout:
            # The cones where they lie now: pushed, or knocked over on their side.
            return ConeLayout.of(world.cone_positions_xy, world.cone_knocked, world.cone_yaws_rad)

        return make_sim_cameras(renderer, pose_source, cone_source=cone_source, render_workers=c.render_workers)

    def _camera_perception(self, ctx: BuildContext, devices: Devices) -> list[Node]:
        """The car's camera perception (``camera_perception``), for the cones as this scenario draws them."""
        from avapp.pipeline.nodes import camera_perception
        from avapp.sim.render import style_for

        return camera_perception(ctx, devices.cameras, cone_height_m=style_for(self.scenario).cone_height_m)

    def _gamepad(self, ctx: BuildContext, world: SimWorld) -> Gamepad:
        """The scripted driver's pad: it arms the car, selects the mode, and drives as its model says."""
        from avapp.sim.gamepad import ArmScript, DriverView, SimGamepad, driver_model, outline_points

        c = self.config.sim
        s = self.scenario
        targets = [(float(x), float(y)) for x, y in s.cones_xy]
        # The driver sees everything in the room, mapped or not.
        for outline in all_outlines(s):
            targets += outline_points(outline[:, 0].tolist(), outline[:, 1].tolist(), spacing_m=0.25)
        model = driver_model(
            s.driver or c.driver,
            path=Path(ctx.mission.route_xy),
            targets=targets,
            wheelbase_m=ctx.vehicle.wheelbase_m,
            max_steer_rad=ctx.vehicle.max_steer_rad,
            target_speed_mps=ctx.mission.top_speed_mps,
        )
        driver_mode = s.driver_mode or c.driver_mode
        mode = None if driver_mode == "manual" else driver_mode

        def view() -> DriverView:
            car = world.state
            speed = math.copysign(math.hypot(car.vx_mps, car.vy_mps), car.vx_mps)
            return DriverView(car.x_m, car.y_m, car.yaw_rad, speed)

        return SimGamepad(
            model,
            view=view,
            clock=ctx.clock.now,
            script=ArmScript(mode=mode, rearm_every_s=c.driver_rearm_s),
            dropouts=self.faults.gamepad_dropouts(),
        )

    def _check_start(self, ctx: BuildContext) -> None:
        # The scenario loader checks the start with the profile's default body;
        # this checks the body the run actually drives (config may change it).
        conflict = start_conflicts(self.scenario, ctx.vehicle.body_length_m, ctx.vehicle.body_width_m)
        if conflict:
            raise ScenarioError(f"scenario {self.scenario.name!r}: start: {conflict}")


def _polygon(corners: npt.NDArray[np.float64]) -> Polygon:
    return Polygon(tuple(float(x) for x in corners[:, 0]), tuple(float(y) for y in corners[:, 1]))
