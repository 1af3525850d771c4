"""The app: one process, one event loop, one supervised task per node.

``App`` takes a platform (the car or the simulator), asks it for the mission,
the devices and its own nodes, adds the pipeline's nodes (estimator,
controller), the safety gate and the device nodes, wires them through one
``Bus`` and runs them until the run ends. Every message published goes to
``RUN/log.mcap``; at the end ``summary.json``, ``trajectory.csv`` and
``trajectory.png`` are computed from that log (``avapp.report``).

The run ends on the platform's referee (route completed, duration), a
signal (SIGINT, SIGTERM, SIGHUP, SIGQUIT: exit 0) or a crash (any task that
ends on its own: exit 1). Every way out stops the car: the gate latches
shutdown and every device is closed (zero throttle, steering centred), each
in its own ``try``.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
import sys
import time
from dataclasses import asdict
from pathlib import Path as FsPath
from typing import Any

from avapp import __version__, log
from avapp.addons import build_addons
from avapp.clock import Clock, LockstepClock, PeriodStats, RealClock
from avapp.config import Config
from avapp.drivers.nodes import ActuationNode, CameraNode, Devices, MotorTelemetryNode
from avapp.errors import ConfigError
from avapp.messages import AppEvent, GateState, Route, RunInfo
from avapp.pipeline.nodes import ESTIMATORS, BuildContext, Mission, make_controller
from avapp.platform import Parts, Platform, RunOptions, platform_class
from avapp.report import IN_PROGRESS_NAME, LOG_NAME, report_run
from avapp.runtime import (
    KILLED,
    Crash,
    Inputs,
    Node,
    Outputs,
    Rate,
    StopRun,
    Supervisor,
    check_wiring,
    order_nodes,
    run_node,
)
from avapp.safety.degraded import DEGRADED
from avapp.safety.gate import SafetyGate
from avapp.safety.liveness import GuardThread, LoopGuard, LoopGuardNode
from avapp.topics import (
    ACTUATOR_COMMAND,
    ALL_TOPICS,
    CONTROL_COMMAND,
    EVENTS,
    OBSTACLES,
    ROUTE,
    RUN_INFO,
    VEHICLE_STATE,
    Bus,
    TopicSpec,
)

logger = log.get_logger("avapp")

# What a shell reports for a process killed by SIGKILL (128 + 9).
KILLED_EXIT_CODE = 137
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
_EVENT_LEVELS = {"device_fault": "error", "crash": "error", "warning": "warning"}


class StatusLine(Node):
    """One line on a terminal: time, speed, CTE, gate state, real-time factor."""

    name = "status_line"
    feedback = (VEHICLE_STATE, CONTROL_COMMAND, ACTUATOR_COMMAND)

    def __init__(self, label: str, rate_hz: float) -> None:
        self.label = label
        self.trigger = Rate(rate_hz)
        self._wall_start_s = time.monotonic()

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        state = inputs.latest(VEHICLE_STATE)
        control = inputs.latest(CONTROL_COMMAND)
        gate = inputs.latest(ACTUATOR_COMMAND)
        rtf = now_s / max(time.monotonic() - self._wall_start_s, 1e-9)
        sys.stdout.write(
            f"\r{self.label} t={now_s:6.1f}s v={(state.vx_mps if state else 0.0):5.2f}m/s "
            f"cte={(control.cross_track_error_m if control else 0.0):+.3f}m "
            f"gate={(gate.gate_state.value if gate else '-'):8s} rtf={rtf:5.1f}x \x1b[K"
        )
        sys.stdout.flush()
        return {}


# Stops that brake the car to a standstill before the devices are released: a stop signal (the
# service stopping) and a task's crash (the others brake; a crashed gate's brake is the loop guard's).
# The route's end finds the car stopped already; at the simulation's duration the simulated world ends
# too. A crash during the braking stop, or of the node that ends it, stops at once: the devices are
# released, and the VESC's own command timeout brakes the motor (drivers.vesc_timeout_s).
BRAKE_FIRST = frozenset({"signal", "crash"})


class StopBrake(Node):
    """Ends a braking stop once the gate has the car standing still, or after ``timeout_s``."""

    name = "stop_brake"
    feedback = (ACTUATOR_COMMAND, VEHICLE_STATE)
    trigger = Rate(100.0)

    def __init__(self, app: App, *, timeout_s: float) -> None:
        self.app = app
        self.timeout_s = timeout_s

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        since_s = self.app._stop_brake_since_s
        if since_s is None:
            return {}
        sent = inputs.latest(ACTUATOR_COMMAND)
        state = inputs.latest(VEHICLE_STATE)
        # Still by the wheels (the gate) and by the estimate: a braked wheel stops before the car.
        # Without a gate (it crashed; the loop guard brakes) the estimate alone tells.
        if self.app.gate_crashed:
            still = state is not None and state.stamp_s > since_s and abs(state.speed_mps) < 0.05
        else:
            still = sent is not None and sent.stamp_s > since_s and sent.gate_state is GateState.STOPPED
            still = still and (state is None or not abs(state.speed_mps) >= 0.05)
        if still or now_s - since_s >= self.timeout_s:
            raise StopRun(self.app._stop_brake_reason or "signal")
        return {}


class App:
    """One run of the car's software on a platform."""

    def __init__(self, config: Config, options: RunOptions, platform: Platform) -> None:
        self.config = config
        self.options = options
        self.platform = platform
        self.vehicle, self.control = config.vehicle_profile(platform.vehicle_name)
        self.vehicle.validate()
        self.mission: Mission = platform.mission()
        # Made here, not in run(): the simulator's devices keep its world in step with it.
        self.clock: Clock = LockstepClock() if options.fast else RealClock()
        self.out_dir = options.out_dir or FsPath(config.logging.run_dir) / time.strftime(
            f"{self.mission.name}-%Y%m%d-%H%M%S", time.gmtime()
        )
        self.ctx = BuildContext(
            config=config,
            vehicle=self.vehicle,
            control=self.control,
            mission=self.mission,
            controller=options.controller,
            seed=options.seed,
            clock=self.clock,
            out_dir=self.out_dir,
        )
        self.parts: Parts = platform.build(self.ctx)
        self.devices: Devices = self.parts.devices
        live = config.liveness
        self.guard = LoopGuard(
            self.devices.motor,
            deadline_s=live.deadline_s,
            brake_current_a=live.brake_share * self.vehicle.max_brake_current_a,
        )
        self.gate = SafetyGate(
            config.safety,
            max_steer_rad=self.vehicle.max_steer_rad,
            max_brake_current_a=self.vehicle.max_brake_current_a,
            erpm_per_mps=self.vehicle.erpm_per_mps,
            arming=config.safety.require_arming,
            top_speed_mps=self.mission.top_speed_mps,
            watchdog=config.watchdog.enabled,
            guard=self.guard,
        )
        estimator = self.parts.estimator or ESTIMATORS["odometry"](self.ctx)
        timeout_s = config.drivers.lockstep_read_timeout_s if options.fast else config.drivers.read_timeout_s
        own: list[Node] = [
            MotorTelemetryNode(self.devices.motor, timeout_s=timeout_s),
            estimator,
            make_controller(self.ctx),
            self.gate,
            ActuationNode(self.devices.motor, self.devices.servo, self.vehicle),
        ]
        cameras = [
            CameraNode(
                camera,
                rate_hz=config.drivers.camera_rate_hz,
                timeout_s=timeout_s,
                jpeg_quality=config.drivers.camera_jpeg_quality,
                start_timeout_s=config.drivers.camera_start_timeout_s,
            )
            for camera in self.devices.cameras.values()
        ]
        own.extend(cameras)
        own.extend(self._driver_nodes())
        addons = build_addons(self.ctx, self.devices)
        own.extend(addons)
        producers = [*self.parts.nodes, *addons]
        own.extend(
            self._watchdog_nodes(
                stereo=any(OBSTACLES in node.outputs for node in producers),
                degraded=any(DEGRADED in node.outputs for node in producers),
            )
        )
        if options.status_line:
            own.append(StatusLine(self.mission.name, config.logging.status_line_hz))
        wrap = self.parts.wrap_node
        self._nodes: list[Node] = [*self.parts.nodes, *(wrap(node) if wrap else node for node in own)]
        # A stop brakes first: this node ends it once the car stands still; no fault wraps it.
        self._stop_brake_since_s: float | None = None
        self._bus: Bus | None = None
        self.killed = False
        self._stop_brake_reason: str | None = None
        self._nodes.append(StopBrake(self, timeout_s=config.safety.stop_brake_s))
        # In lock-step the guard's thread is this node, on the run's clock; no fault wraps it.
        self._guard_thread: GuardThread | None = None
        if not live.enabled:
            self.gate.guard = None
        elif options.fast:
            self._nodes.append(LoopGuardNode(self.guard, period_s=live.period_s))
        else:
            self._guard_thread = GuardThread(self.guard, period_s=live.period_s, clock=self.clock.now)
        self._topics: list[TopicSpec[Any]] = [*ALL_TOPICS, *self.parts.topics, *(c.topic for c in cameras)]
        for node in [*self.parts.nodes, *own]:
            self._declare(node.declares)
        self.control_stats = PeriodStats("controller", CONTROL_COMMAND.period_s)
        self.exit_reason = "running"
        self.summary: dict[str, Any] | None = None
        # Wall seconds of the run loop and of writing the outputs (benchmarks read them).
        self.loop_wall_s = math.nan
        self.outputs_wall_s = math.nan
        self._supervisor: Supervisor | None = None

    def _driver_nodes(self) -> list[Node]:
        """The pad's node (when there is a pad) and the driver modes (when the gate requires arming).

        Without a pad the modes see it lost: the car stays disarmed.
        """
        nodes: list[Node] = []
        pad = self.devices.gamepad
        if pad is not None:
            from avapp.drivers.gamepad import GamepadNode

            nodes.append(GamepadNode(pad.snapshot))
        if self.config.safety.require_arming:
            from avapp.safety.modes import DriverModes
            from avapp.safety.modes_node import DriverModesNode

            modes = DriverModes(
                self.config.gamepad.modes,
                max_steer_rad=self.vehicle.max_steer_rad,
                max_duty=self.config.safety.max_duty,
            )
            nodes.append(DriverModesNode(modes))
        return nodes

    def _watchdog_nodes(self, *, stereo: bool, degraded: bool) -> list[Node]:
        """The collision watchdog, on the mission's map and the configured map file."""
        wd = self.config.watchdog
        if not wd.enabled:
            return []
        from avapp.safety.obstacle_map import load_obstacle_map
        from avapp.safety.watchdog import CollisionWatchdog

        cones, outlines = self.mission.cone_map_xy, tuple(self.mission.obstacle_outlines)
        if wd.map_file != "none":
            extra = load_obstacle_map(wd.map_file)
            cones = [*list(cones), *extra.cones_xy]
            outlines = (*outlines, *extra.outlines)
        return [
            CollisionWatchdog(
                wd,
                self.vehicle,
                top_speed_mps=self.mission.top_speed_mps,
                cone_map_xy=cones,
                obstacle_outlines=outlines,
                arming=self.config.safety.require_arming,
                stereo=stereo,
                degraded=degraded,
            )
        ]

    def add_node(self, node: Node, *, topics: tuple[TopicSpec[Any], ...] = ()) -> None:
        """Add a node (and any topics it declares) before ``run()``: nothing else to edit."""
        self._nodes.append(node)
        self._declare((*topics, *node.declares))

    def _declare(self, topics: tuple[TopicSpec[Any], ...]) -> None:
        # The same declaration twice is one topic; two different ones of one
        # name are refused by the bus.
        self._topics.extend(spec for spec in topics if spec not in self._topics)

    @property
    def nodes(self) -> list[Node]:
        """Every node, in tick order (producers before consumers)."""
        return order_nodes(self._nodes)

    def node(self, name: str) -> Node:
        for node in self._nodes:
            if node.name == name:
                return node
        raise KeyError(f"no node {name!r} (nodes: {', '.join(n.name for n in self._nodes)})")

    def request_stop(self, reason: str) -> None:
        """Stop the run; a stop signal first brakes the car to a standstill (``StopBrake``)."""
        supervisor = self._supervisor
        if supervisor is None:
            return
        if reason == KILLED:
            # A simulated SIGKILL: every task ends now, and nothing brakes or closes a device after it.
            self.killed = True
            supervisor.request_stop(reason)
            return
        if (
            reason in BRAKE_FIRST
            and self._stop_brake_since_s is None
            and not supervisor.stopping
            and self.config.safety.stop_brake_s > 0.0
        ):
            self._stop_brake_since_s = self.clock.now()
            self._stop_brake_reason = reason
            logger.info("stopping: braking to a standstill first", reason=reason)
            self.gate.request_shutdown()
            return
        reason = self._stop_brake_reason or reason
        if not supervisor.stopping:
            logger.info("stopping", reason=reason)
        supervisor.request_stop(reason)

    @property
    def gate_crashed(self) -> bool:
        supervisor = self._supervisor
        return supervisor is not None and any(c.task == self.gate.name for c in supervisor.crashes)

    def _on_crash(self, crash: Crash) -> None:
        """A task crashed: brake to a standstill, then stop (at once if the stop is already braking)."""
        now_s = self.clock.now()
        if self._bus is not None:
            self._bus.publish(EVENTS, AppEvent(now_s, "crash", crash.task, crash.cause), now_s)
        if crash.error is not None:
            logger.error("task crashed", task=crash.task, error=crash.cause, exc_info=crash.error)
        if crash.task == self.gate.name and self.gate.guard is not None:
            # The gate is gone: nothing judges a command any more; the guard brakes now, not 90 ms later.
            self.gate.guard.brake_now(now_s)
            if self._bus is not None:
                event = AppEvent(now_s, "warning", "loop_guard", "braked: the safety gate's task crashed")
                self._bus.publish(EVENTS, event, now_s)
        if crash.task == StopBrake.name or self._stop_brake_since_s is not None:
            self.request_stop("error")
            return
        self.request_stop("crash")

    def _run_info(self) -> RunInfo:
        sliding = self.control.sliding
        return RunInfo(
            stamp_s=0.0,
            version=__version__,
            platform=self.platform.name,
            scenario=self.mission.name,
            vehicle=self.vehicle.name,
            controller=self.options.controller,
            feedforward=sliding.feedforward,
            seed=self.options.seed,
            lockstep=self.options.fast,
            duration_limit_s=self.mission.duration_s,
            max_steer_rad=self.vehicle.max_steer_rad,
            config_json=json.dumps(asdict(self.config), default=str, sort_keys=True),
            course_margin_m=self.parts.course_margin_m,
        )

    def _open_log(self, bus: Bus) -> Any:
        from avapp.runlog import RecordingLimits, open_run_log

        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / IN_PROGRESS_NAME).write_text("the run has not written its summary yet\n", encoding="utf-8")
        writer = open_run_log(
            self.out_dir / LOG_NAME,
            limits=RecordingLimits.of(self.config.logging),
            metadata={
                "platform": self.platform.name,
                "scenario": self.mission.name,
                "vehicle": self.vehicle.name,
                "controller": self.options.controller,
                "seed": str(self.options.seed),
                "version": __version__,
            },
        )
        for spec in bus.specs:
            writer.add_topic(spec.name, spec.msg_type)
        wall_start_s = time.monotonic()
        failed = False

        def to_log(spec: TopicSpec[Any], message: Any, now_s: float) -> None:
            nonlocal failed
            if failed:
                return
            try:
                # log time: the app's clock; publish time: wall time since start.
                writer.write(spec.name, message, log_time_s=now_s, publish_time_s=time.monotonic() - wall_start_s)
            except OSError as error:
                # A full or vanished disk must not stop the car: drive on without the log.
                failed = True
                logger.error("run log write failed; the run goes on unlogged", error=f"{error.strerror or error}")

        bus.add_hook(to_log)
        return writer

    @staticmethod
    def _log_event(spec: TopicSpec[Any], message: Any, now_s: float) -> None:
        if spec is not EVENTS and spec.name != EVENTS.name:
            return
        event: AppEvent = message
        level = _EVENT_LEVELS.get(event.kind, "info")
        emit = getattr(logger, level)
        emit(event.kind.replace("_", " "), source=event.source, detail=event.detail, t_s=round(now_s, 3))

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        clock = self.clock
        bus = Bus(self._topics)
        nodes = self.nodes
        check_wiring(nodes, bus)
        writer = self._open_log(bus)
        bus.add_hook(self._log_event)
        self._bus = bus
        supervisor = self._supervisor = Supervisor()
        supervisor.on_crash = self._on_crash
        for signum in STOP_SIGNALS:
            loop.add_signal_handler(signum, self.request_stop, "signal")
        exit_code = 0
        try:
            now_s = clock.now()
            bus.publish(RUN_INFO, self._run_info(), now_s)
            xs, ys = self.mission.route_xy[:, 0], self.mission.route_xy[:, 1]
            route = Route(
                now_s,
                tuple(float(x) for x in xs),
                tuple(float(y) for y in ys),
                self.mission.goal_tolerance_m,
                self.mission.top_speed_mps,
                laps=self.mission.laps,
                lap_length_m=self.mission.lap_length_m,
            )
            bus.publish(ROUTE, route, now_s)
            for spec, message in self.parts.once:
                bus.publish(spec, message, now_s)
            feedforward = self.control.sliding.feedforward if self.options.controller == "sliding" else None
            detail = (
                f"{self.platform.name} {self.mission.name} ({self.vehicle.name}), {self.options.controller}"
                + (f", feedforward {feedforward}" if feedforward else "")
                + f", seed {self.options.seed}{', lock-step' if self.options.fast else ''}"
            )
            bus.publish(EVENTS, AppEvent(now_s, "start", "app", detail), now_s)
            wall_start_s = time.perf_counter()
            if self._guard_thread is not None:
                self._guard_thread.start()
            for node in nodes:
                stats = self.control_stats if node.timed else None
                supervisor.start(node.name, run_node(node, bus, clock, on_stop=self.request_stop, stats=stats))
            await supervisor.wait()
            self.loop_wall_s = time.perf_counter() - wall_start_s
            for name in supervisor.stuck:
                bus.publish(
                    EVENTS, AppEvent(clock.now(), "warning", name, "task did not end when stopped"), clock.now()
                )
            if supervisor.crashes:  # each in the log as it happened (_on_crash)
                exit_code = 1
            if self.killed:
                exit_code = KILLED_EXIT_CODE
            self.exit_reason = "error" if exit_code else (supervisor.stop_reason or "error")
            if self.killed:
                self.exit_reason = KILLED
        finally:
            # Signals stay handled (as "stop") until the outputs are written, so
            # a second SIGTERM cannot cut them short.
            self.safe_stop(bus, clock)
            bus.publish(EVENTS, AppEvent(clock.now(), "stop", "app", self.exit_reason), clock.now())
            outputs_start_s = time.perf_counter()
            try:
                writer.close()
            except OSError as error:
                logger.error("run log not closed", error=f"{error.strerror or error}")
            self._write_outputs()
            self.outputs_wall_s = time.perf_counter() - outputs_start_s
            for signum in STOP_SIGNALS:
                loop.remove_signal_handler(signum)
        return exit_code

    def safe_stop(self, bus: Bus, clock: Clock) -> None:
        """Latch shutdown, then zero throttle and centred steering on every device.

        Killed: the devices keep what they were last sent (the VESC's timeout
        is what stops the motor); only their links close, as the kernel closes
        a killed process's files.
        """
        if self._guard_thread is not None:
            self._guard_thread.stop()
        if self.killed:
            for close in self.devices.shared_closers:
                close()
        else:
            self.gate.request_shutdown()
            for error in self.devices.close_all():
                now_s = clock.now()
                bus.publish(EVENTS, AppEvent(now_s, "device_fault", "shutdown", f"close failed: {error}"), now_s)
        for node in self._nodes:
            try:
                node.close()
            except Exception as error:  # a node's close must not keep the rest from closing
                logger.error("node close failed", node=node.name, error=f"{type(error).__name__}: {error}")

    def _write_outputs(self) -> None:
        if self.options.status_line:
            sys.stdout.write("\n")
        try:
            summary = report_run(self.out_dir)
        except (OSError, ValueError) as error:
            logger.error("outputs not written", out=str(self.out_dir), error=f"{type(error).__name__}: {error}")
            return
        self.summary = summary
        cte = summary["cte_rms_m"]
        logger.info(
            "outputs written",
            out=str(self.out_dir),
            success=summary["success"],
            route_completed=summary["route_completed"],
            cte_rms_m=round(cte, 4) if isinstance(cte, float) and math.isfinite(cte) else None,
            collisions=summary["collisions"],
            exit_reason=summary["exit_reason"],
        )


def check_out_dir(path: FsPath) -> None:
    """Fail at start, not after the run, when ``path`` cannot hold a run's outputs."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".avapp-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise ConfigError(f"--out {path}: cannot write there: {error.strerror or error}") from error


def build_app(config: Config, options: RunOptions, *, platform: str = "sim") -> App:
    """The app on the platform named ``platform`` ("sim" or "car")."""
    return App(config, options, platform_class(platform)(config, options))
