"""Builds the app from config and runs it: ``python -m avapp --sim``.

One process, one event loop (uvloop), one task per stage, all in a task
group. Each task is a loop of: read the latest messages -> pure step ->
publish. Tasks run at the rate of the topic they produce and are registered
in data-flow order, so within one tick of a lock-step run the plant moves
first and the recorder reads last.

Exit codes: 0 after a normal end or SIGINT/SIGTERM, 1 when a task crashed
(systemd restarts the service), 2 for a bad config or scenario.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
import sys
import time
from collections.abc import Coroutine
from dataclasses import dataclass, replace
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from avapp import __version__, log
from avapp.clock import Clock, LockstepClock, PeriodStats, RealClock, StepFn, run_periodic
from avapp.config import Config, load_config
from avapp.drivers.base import MotorController, SteeringServo
from avapp.drivers.registry import backend_class
from avapp.errors import AvappError, ConfigError, DriverOperationError, DriverTimeoutError
from avapp.messages import ActuatorCommand, ControlCommand, GateState
from avapp.pipeline.estimation import OdometryEstimator
from avapp.pipeline.follower import PathFollower
from avapp.pipeline.lateral import make_lateral_controller
from avapp.pipeline.longitudinal import SpeedPid
from avapp.pipeline.odometry import Pose2D, speed_from_erpm
from avapp.pipeline.path import Path
from avapp.report import RunRecorder, write_plot, write_summary, write_trajectory_csv
from avapp.safety.gate import SafetyGate
from avapp.topics import (
    ACTUATOR_COMMAND,
    CONES,
    CONTROL_COMMAND,
    MOTOR_TELEMETRY,
    VEHICLE_STATE,
    Bus,
)

if sys.version_info >= (3, 11):
    from asyncio import TaskGroup
else:  # pragma: no cover - exercised on the 3.10 pins
    from exceptiongroup import BaseExceptionGroup
    from taskgroup import TaskGroup

# The plant integrates the physics between control ticks; it is not a topic.
PLANT_RATE_HZ = 100.0
# Longest real-time gap the plant integrates in one go (a stalled loop must
# not teleport the car).
MAX_PLANT_STEP_S = 0.05
# After the route end is reached the run waits for the car to stop, at most this long.
SETTLE_AFTER_DONE_S = 3.0

logger = log.get_logger("avapp")


class _Stop(Exception):
    """Raised inside the task group to end the run in an orderly way."""


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """How to run the simulator: the command line's choices."""

    scenario: str
    fast: bool = False  # lock-step virtual time
    duration_s: float | None = None  # None: the scenario's max_duration_s
    seed: int = 0
    controller: str = "sliding"
    out_dir: FsPath | None = None
    status_line: bool = False


class SimApp:
    """The whole app on simulator drivers."""

    def __init__(self, config: Config, options: RunOptions) -> None:
        # Imported here so that the car's process never loads the simulator.
        from avapp.sim.scenario import load_scenario
        from avapp.sim.truth import TruthConeSource, TruthStateEstimator
        from avapp.sim.world import SimWorld

        self.config = config
        self.options = options
        self.scenario = load_scenario(options.scenario)
        vehicle, control = config.vehicle_profile(self.scenario.vehicle)
        vehicle.validate()
        self.vehicle = vehicle
        self.world = SimWorld(self.scenario, vehicle, substep_s=config.sim.physics_substep_s)
        self.motor: MotorController = backend_class("motor", config.drivers.motor)(
            self.world, vehicle, max_duty=config.safety.max_duty
        )
        self.servo: SteeringServo = backend_class("servo", config.drivers.servo)(self.world, vehicle)

        perception_seed, estimator_seed = np.random.SeedSequence(options.seed).spawn(2)
        self.perception = TruthConeSource(
            self.scenario.cones_xy, config.sim.truth_perception, np.random.default_rng(perception_seed)
        )
        self.truth_estimator: TruthStateEstimator | None = None
        self.odometry: OdometryEstimator | None = None
        if config.sim.estimator == "truth":
            self.truth_estimator = TruthStateEstimator(
                config.sim.truth_estimator, np.random.default_rng(estimator_seed)
            )
        else:
            start = self.scenario.start
            self.odometry = OdometryEstimator(vehicle, Pose2D(start.x_m, start.y_m, start.yaw_rad))
        self.path = Path(self.scenario.route_xy)
        # The scenario sets the speed of its course; the profile sets how to reach it.
        speed_params = replace(control.speed, top_speed_mps=self.scenario.top_speed_mps)
        self.feedforward = control.sliding.feedforward
        lateral = make_lateral_controller(
            options.controller, control.sliding.params(vehicle), control.pursuit.params(vehicle)
        )
        self.follower = PathFollower(
            self.path,
            lateral,
            SpeedPid(speed_params),
            speed_params,
            goal_tolerance_m=self.scenario.goal_tolerance_m,
        )
        self.gate = SafetyGate(
            config.safety,
            max_steer_rad=vehicle.max_steer_rad,
            max_brake_current_a=vehicle.max_brake_current_a,
        )
        self.bus = Bus()
        self.recorder = RunRecorder(self.path, self.scenario.goal_tolerance_m)
        self.control_stats = PeriodStats("controller", 1.0 / CONTROL_COMMAND.rate_hz)
        self.duration_s = options.duration_s if options.duration_s is not None else self.scenario.max_duration_s
        self.exit_reason = "running"
        self._stop_event: asyncio.Event | None = None
        self._last_plant_s: float | None = None
        self._last_gate: tuple[GateState, tuple[str, ...]] | None = None
        self._device_faults: dict[str, str | None] = {}
        self._wall_start_s = 0.0
        self._last_status_wall_s = 0.0
        self._sim_time_s = 0.0

    # --- stages: each is a step(now_s) called by run_periodic ----------------

    def _plant(self, now_s: float) -> None:
        dt_s = 0.0 if self._last_plant_s is None else now_s - self._last_plant_s
        self._last_plant_s = now_s
        if dt_s > 0.0:
            self.world.step(min(dt_s, MAX_PLANT_STEP_S))

    async def _telemetry(self, now_s: float) -> None:
        try:
            telemetry = await self.motor.read_telemetry()
        except (DriverOperationError, DriverTimeoutError) as error:
            # Not a crash: the topic goes stale and the safety gate stops the car.
            self._device_status("motor", error, now_s)
            return
        self._device_status("motor", None, now_s)
        self.bus[MOTOR_TELEMETRY].publish(replace(telemetry, stamp_s=now_s), now_s)

    def _perception(self, now_s: float) -> None:
        self.bus[CONES].publish(self.perception.step(self.world.state, now_s), now_s)

    def _estimator(self, now_s: float) -> None:
        if self.truth_estimator is not None:
            state = self.truth_estimator.step(self.world.state, now_s)
        else:
            assert self.odometry is not None
            sent = self.bus[ACTUATOR_COMMAND].latest
            state = self.odometry.step(
                self.bus[MOTOR_TELEMETRY].fresh(now_s), sent.steer_angle_rad if sent else 0.0, now_s
            )
        self.bus[VEHICLE_STATE].publish(state, now_s)

    def _controller(self, now_s: float) -> None:
        state = self.bus[VEHICLE_STATE].fresh(now_s)
        if state is None:
            return  # nothing to act on; the gate sees the command go stale
        sent = self.bus[ACTUATOR_COMMAND].latest
        if sent is not None and sent.gate_state is not GateState.ENGAGED:
            # The gate is braking instead of us: restart the speed loop from the
            # measured speed so that the integral does not wind up meanwhile.
            self.follower.speed.reset()
        out = self.follower.step(state, now_s)
        self.bus[CONTROL_COMMAND].publish(
            ControlCommand(
                stamp_s=now_s,
                steer_angle_rad=out.steer_angle_rad,
                duty=out.duty,
                target_speed_mps=out.target_speed_mps,
                cross_track_error_m=out.cross_track_error_m,
                path_progress_m=out.progress_m,
                steer_saturated=out.steer_saturated,
                route_done=out.route_done,
                controller=self.options.controller,
            ),
            now_s,
        )

    def _gate(self, now_s: float) -> None:
        telemetry = self.bus[MOTOR_TELEMETRY].fresh(now_s)
        # The gate judges speed from the motor controller, independent of the
        # estimator, so that one failing source does not blind it.
        speed_mps = speed_from_erpm(telemetry.erpm, self.vehicle.erpm_per_mps) if telemetry else math.nan
        command = self.gate.step(
            self.bus[CONTROL_COMMAND].fresh(now_s),
            state_fresh=self.bus[VEHICLE_STATE].alive(now_s),
            telemetry=telemetry,
            speed_mps=speed_mps,
            now_s=now_s,
        )
        self._actuate(command, now_s)
        self.bus[ACTUATOR_COMMAND].publish(command, now_s)
        key = (command.gate_state, command.reasons)
        if key != self._last_gate:
            logger.info("gate", state=command.gate_state.value, reasons=list(command.reasons), t_s=round(now_s, 3))
            self._last_gate = key

    def _actuate(self, command: ActuatorCommand, now_s: float) -> None:
        v = self.vehicle
        try:
            self.servo.set_position(v.servo_offset + v.servo_gain_per_rad * command.steer_angle_rad)
            self._device_status("servo", None, now_s)
        except (DriverOperationError, DriverTimeoutError) as error:
            self._device_status("servo", error, now_s)
        # A motor that cannot be written to is stopped by its own firmware
        # timeout; keep trying every tick meanwhile.
        try:
            if command.brake_current_a > 0.0:
                self.motor.set_current_brake(command.brake_current_a)
            else:
                self.motor.set_duty(command.duty)
            self._device_status("motor_command", None, now_s)
        except (DriverOperationError, DriverTimeoutError) as error:
            self._device_status("motor_command", error, now_s)

    def _device_status(self, device: str, error: Exception | None, now_s: float) -> None:
        """Log a device fault and its recovery once each, not every tick."""
        text = None if error is None else f"{type(error).__name__}: {error}"
        if text == self._device_faults.get(device):
            return
        if text is None:
            logger.info("device recovered", device=device, t_s=round(now_s, 3))
        else:
            logger.error("device fault", device=device, error=text, t_s=round(now_s, 3))
        self._device_faults[device] = text

    def _record(self, now_s: float) -> None:
        self._sim_time_s = now_s
        self.recorder.record(
            self.world.state,
            control=self.bus[CONTROL_COMMAND].fresh(now_s),
            actuator=self.bus[ACTUATOR_COMMAND].latest,
            clearance_m=self.world.clearance_m(),
            now_s=now_s,
        )
        done_at = self.recorder.completed_at_s
        if done_at is not None:
            still = abs(self.world.state.vx_mps) < self.config.safety.stopped_speed_mps
            if still or now_s - done_at >= SETTLE_AFTER_DONE_S:
                self.request_stop("route_completed")
        elif now_s >= self.duration_s:
            self.request_stop("duration")
        if self.options.status_line:
            self._status_line(now_s)

    def _status_line(self, now_s: float) -> None:
        wall_s = time.monotonic()
        if wall_s - self._last_status_wall_s < 1.0 / self.config.logging.status_line_hz:
            return
        self._last_status_wall_s = wall_s
        car = self.world.state
        control = self.bus[CONTROL_COMMAND].latest
        gate = self.bus[ACTUATOR_COMMAND].latest
        rtf = now_s / max(wall_s - self._wall_start_s, 1e-9)
        sys.stdout.write(
            f"\r{self.scenario.name} t={now_s:6.1f}s v={car.vx_mps:5.2f}m/s "
            f"cte={(control.cross_track_error_m if control else 0.0):+.3f}m "
            f"gate={(gate.gate_state.value if gate else '-'):8s} "
            f"collisions={self.world.collisions} rtf={rtf:5.1f}x \x1b[K"
        )
        sys.stdout.flush()

    # --- lifecycle --------------------------------------------------------

    def request_stop(self, reason: str) -> None:
        if self.exit_reason == "running":
            self.exit_reason = reason
        if self._stop_event is not None:
            self._stop_event.set()

    async def _wait_for_stop(self) -> None:
        assert self._stop_event is not None
        await self._stop_event.wait()
        raise _Stop

    def _stages(self) -> list[tuple[str, float, StepFn]]:
        """(name, rate, step) in data-flow order; rates from the topic table."""
        return [
            ("plant", PLANT_RATE_HZ, self._plant),
            ("motor_telemetry", MOTOR_TELEMETRY.rate_hz, self._telemetry),
            ("perception", CONES.rate_hz, self._perception),
            ("estimator", VEHICLE_STATE.rate_hz, self._estimator),
            ("controller", CONTROL_COMMAND.rate_hz, self._controller),
            ("safety_gate", ACTUATOR_COMMAND.rate_hz, self._gate),
            ("recorder", CONTROL_COMMAND.rate_hz, self._record),
        ]

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        clock: Clock = LockstepClock() if self.options.fast else RealClock()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, self.request_stop, "signal")
        logger.info(
            "start",
            version=__version__,
            scenario=self.scenario.name,
            vehicle=self.vehicle.name,
            controller=self.options.controller,
            feedforward=self.feedforward,
            fast=self.options.fast,
            seed=self.options.seed,
        )
        self._wall_start_s = time.monotonic()
        exit_code = 0
        try:
            async with TaskGroup() as group:
                for name, rate_hz, step in self._stages():
                    stats = self.control_stats if name == "controller" else None
                    group.create_task(run_periodic(clock, name, rate_hz, step, stats=stats), name=name)
                group.create_task(self._wait_for_stop(), name="supervisor")
        except BaseExceptionGroup as group_error:
            crashes = [e for e in _leaves(group_error) if not isinstance(e, _Stop)]
            if crashes:
                exit_code = 1
                self.exit_reason = "error"
                for error in crashes:
                    logger.error("task crashed", error=f"{type(error).__name__}: {error}", exc_info=error)
        finally:
            for signum in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(signum)
            self.safe_stop()
        wall_s = time.monotonic() - self._wall_start_s
        self._write_outputs(wall_s)
        return exit_code

    def safe_stop(self) -> None:
        """Zero throttle and neutral steering; every path out of run() comes here."""
        self.gate.request_shutdown()
        self.motor.close()
        self.servo.close()
        logger.info("stopped", reason=self.exit_reason, t_s=round(self._sim_time_s, 3))

    def summary(self, wall_s: float) -> dict[str, Any]:
        r = self.recorder
        return {
            "schema": 1,
            "scenario": self.scenario.name,
            "vehicle": self.vehicle.name,
            "controller": self.options.controller,
            "feedforward": self.feedforward if self.options.controller == "sliding" else None,
            "seed": self.options.seed,
            "route_completed": r.completed_at_s is not None,
            "lap_time_s": r.completed_at_s,
            "duration_s": self._sim_time_s,
            "route_length_m": self.path.length_m,
            "cte_rms_m": r.cte_rms_m,
            "cte_max_m": r.cte_max_m,
            "collisions": self.world.collisions,
            "min_clearance_m": r.min_clearance_m,
            "steer_saturation_share": r.saturated_ticks / r.control_ticks if r.control_ticks else 0.0,
            "steer_cmd_rate_rms_radps": r.steer_cmd_rate_rms_radps,
            "control_period_ms": self.control_stats.percentiles_ms(),
            "control_overruns": self.control_stats.overruns,
            "realtime_factor": self._sim_time_s / wall_s if wall_s > 0 else math.inf,
            "gate_stops": r.gate_stops,
            "exit_reason": self.exit_reason,
        }

    def _write_outputs(self, wall_s: float) -> None:
        summary = self.summary(wall_s)
        if self.options.status_line:
            sys.stdout.write("\n")
        out = self.options.out_dir
        if out is None:
            logger.info("summary", **{k: v for k, v in summary.items() if not isinstance(v, dict)})
            return
        out.mkdir(parents=True, exist_ok=True)
        write_summary(out / "summary.json", summary)
        write_trajectory_csv(out / "trajectory.csv", self.recorder.rows)
        write_plot(
            out / "trajectory.png",
            route_xy=self.scenario.route_xy,
            cones_xy=self.scenario.cones_xy,
            obstacles=[box.corners_xy() for box in self.scenario.obstacles],
            walls=[np.array([[w.x1_m, w.y1_m], [w.x2_m, w.y2_m]]) for w in self.scenario.walls],
            rows=self.recorder.rows,
            title=(
                f"{self.scenario.name} ({self.vehicle.name}), {self.options.controller}: "
                f"cte rms {summary['cte_rms_m']:.3f} m, collisions {summary['collisions']}"
            ),
        )
        logger.info(
            "outputs written",
            out=str(out),
            route_completed=summary["route_completed"],
            cte_rms_m=round(summary["cte_rms_m"], 4),
            collisions=summary["collisions"],
        )


def _leaves(group: BaseException) -> list[BaseException]:
    if isinstance(group, BaseExceptionGroup):
        return [leaf for e in group.exceptions for leaf in _leaves(e)]
    return [group]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m avapp", description=__doc__.splitlines()[0])
    parser.add_argument("--sim", action="store_true", help="run on the simulator instead of the car")
    parser.add_argument("--scenario", help="simulator scenario name or file (default: sim.scenario)")
    parser.add_argument(
        "--fast", action="store_true", help="lock-step virtual time, as fast as possible, deterministic"
    )
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S simulated seconds")
    parser.add_argument("--seed", type=int, help="random seed (default: sim.seed)")
    parser.add_argument(
        "--out", type=FsPath, metavar="DIR", help="write summary.json, trajectory.csv and trajectory.png here"
    )
    parser.add_argument(
        "--controller", choices=("sliding", "pursuit"), help="lateral controller (default: app.controller)"
    )
    parser.add_argument("--config", type=FsPath, metavar="PATH", help="config file (default: config.toml)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override one config key (repeatable)"
    )
    parser.add_argument("--list-scenarios", action="store_true", help="list the simulator scenarios")
    parser.add_argument("--version", action="version", version=f"avapp {__version__}")
    return parser.parse_args(argv)


def _run_loop(coro: Coroutine[Any, Any, int]) -> int:
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a dependency; keep running without it
        return int(asyncio.run(coro))
    return int(uvloop.run(coro))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    log.configure("info")
    if args.list_scenarios:
        from avapp.sim.scenario import list_scenarios

        for name, description in list_scenarios():
            print(f"{name:14s} {description}")
        return 0
    try:
        config = load_config(args.config, args.set)
        log.configure(config.logging.level)
        if not args.sim:
            raise ConfigError(
                f"no hardware drivers in this build yet (drivers.motor = {config.drivers.motor!r}): run with --sim"
            )
        options = RunOptions(
            scenario=args.scenario or config.sim.scenario,
            fast=args.fast,
            duration_s=args.duration,
            seed=args.seed if args.seed is not None else config.sim.seed,
            controller=args.controller or config.app.controller,
            out_dir=args.out,
            status_line=sys.stdout.isatty(),
        )
        if options.duration_s is not None and not options.duration_s > 0:
            raise ConfigError(f"--duration: must be > 0 s, got {options.duration_s}")
        if options.seed < 0:
            raise ConfigError(f"--seed: must be >= 0, got {options.seed}")
        if options.out_dir is not None:
            try:  # fail now, not after the run
                options.out_dir.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise ConfigError(f"--out {options.out_dir}: cannot create it: {error.strerror}") from error
        app = SimApp(config, options)
    except ConfigError as error:
        print(f"avapp: {error}", file=sys.stderr)
        return 2
    except AvappError as error:
        print(f"avapp: {error}", file=sys.stderr)
        return 1
    return _run_loop(app.run())
