"""``avapp hil``: the controller on the car's VESC and servo, the course simulated around them.

The car stands with its wheels off the ground. The whole stack runs as in
the simulator (the scenario's course, its perception and estimator, the
scripted driver who arms the car), except that every motor and servo
command goes to the car's VESC over its serial link, and the simulated
car's driven wheel turns at the speed the VESC measures (its ERPM, polled
at 50 Hz) while its front wheels follow the commanded steering through the
servo model. So the controller runs at the car's real actuator latencies
(serial round trip, the VESC's own current loop, the motor spinning up).
The same scenario is then driven in pure simulation, and the two are
printed side by side: CTE RMS, lap time, collisions, control period p99.

``--vesc emulator`` puts the VESC emulator (``avapp.sim.vesc_emulator``, a
pty) in the car's place, backed by a motor on a stand (no tyre or road
force, the drivetrain's drag): CI runs the command this way, and with
``--fast`` in lock-step time.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path as FsPath
from typing import Any, NoReturn

from avapp import log
from avapp.config import Config, load_config
from avapp.drivers.base import SteeringServo
from avapp.drivers.vesc.driver import VescMotorController, open_vesc
from avapp.errors import AvappError, ConfigError, DriverInitError
from avapp.pipeline.nodes import BuildContext
from avapp.platform import Parts, RunOptions
from avapp.sim.platform import TRUTH_PERCEPTION, SimPlatform
from avapp.sim.vehicle_model import MotorMode, VehicleModel
from avapp.sim.world import SimWorld
from avapp.vehicle import VehicleParams

# A spun-up wheel in the air runs down against the drivetrain's drag with this time constant.
COAST_DOWN_S = 1.0


class MeasuredWheelModel(VehicleModel):
    """The plant's physics with the driven wheel at the measured speed instead of the motor model's.

    The tyres, the body and the steering are the simulator's; the wheel's
    speed is ``measured()`` (m/s of tread, from the VESC's ERPM). While that
    is unknown (no reading yet, the link down) the wheel follows the model's
    own motor, which the world's command timeout has braked.
    """

    __slots__ = ("measured",)

    def __init__(self, params: VehicleParams, measured: Callable[[], float | None]) -> None:
        super().__init__(params)
        self.measured = measured

    def wheel(
        self, wheel_speed_mps: float, drive_n: float, ddrive_dw: float, tire_n: float, dtire_dw: float, dt_s: float
    ) -> float:
        speed_mps = self.measured()
        if speed_mps is None or not math.isfinite(speed_mps):
            return super().wheel(wheel_speed_mps, drive_n, ddrive_dw, tire_n, dtire_dw, dt_s)
        return speed_mps


class WheelsUpModel(VehicleModel):
    """The car on a stand: no tyre or road force; the wheel spins against the drivetrain's drag.

    The drag is folded into the motor's current (the VESC measures the
    current that turns the drivetrain), so the body feels nothing and stays put.
    """

    __slots__ = ("drag_a_per_mps",)

    def __init__(self, params: VehicleParams, *, coast_down_s: float = COAST_DOWN_S) -> None:
        super().__init__(params)
        # m_w dw/dt = -k c w: a time constant of m_w / (k c).
        self.drag_a_per_mps = self.wheel_mass_kg / (self.k * coast_down_s)

    def tires(
        self,
        vx_mps: float,
        vy_mps: float,
        yaw_rate_radps: float,
        cos_d: float,
        sin_d: float,
        wheel_speed_mps: float,
        loads: tuple[float, float, float, float],
    ) -> tuple[float, float, float, float, float]:
        return 0.0, 0.0, 0.0, 0.0, 0.0

    def resistance(self, vx_mps: float, rear_n: float) -> float:
        return 0.0

    def motor(self, mode: MotorMode, value: float, wheel_speed_mps: float) -> tuple[float, float, float, float]:
        current_a, slope, duty, battery_v = super().motor(mode, value, wheel_speed_mps)
        return current_a - self.drag_a_per_mps * wheel_speed_mps, slope - self.drag_a_per_mps, duty, battery_v

    def wheel(
        self, wheel_speed_mps: float, drive_n: float, ddrive_dw: float, tire_n: float, dtire_dw: float, dt_s: float
    ) -> float:
        new_mps = super().wheel(wheel_speed_mps, drive_n, ddrive_dw, tire_n, dtire_dw, dt_s)
        # Without a tyre on the ground nothing stiffens the light wheel against a
        # braking current: a step past standstill is a wheel that stopped, not one reversing.
        if new_mps * wheel_speed_mps < 0.0 and drive_n * wheel_speed_mps < 0.0:
            return 0.0
        return new_mps


def wheels_up(world: SimWorld, params: VehicleParams) -> SimWorld:
    """``world`` with its car on a stand (``WheelsUpModel``): the VESC emulator's motor for ``--vesc emulator``."""
    world._model = WheelsUpModel(params)  # the world's physics hook: a VehicleModel
    return world


class HilSteeringServo(SteeringServo):
    """The car's servo, and the same command to the simulated car's steering.

    The car's servo goes first: a command that fails there (the link is
    down) does not reach the plant either, whose steering then holds as the
    real servo does.
    """

    def __init__(self, inner: SteeringServo, world: SimWorld, vehicle: VehicleParams, sync: Callable[[], None]) -> None:
        super().__init__(neutral_position=inner.neutral_position)
        self.inner = inner
        self.world = world
        self.vehicle = vehicle
        self.sync = sync

    def _send_position(self, position: float) -> None:
        self.inner.set_position(position)
        self.sync()
        self.world.set_steer_command((position - self.vehicle.servo_offset) / self.vehicle.servo_gain_per_rad)

    def _release(self) -> None:
        self.inner.close()


def measured_wheel_speed(motor: VescMotorController, erpm_per_mps: float) -> Callable[[], float | None]:
    """The tread speed of the VESC's last reading (m/s); None before one, or while its link is down."""

    def speed() -> float | None:
        values = motor.values
        if values is None or motor.link.fault is not None:
            return None
        return values.erpm / erpm_per_mps

    return speed


class HilPlatform(SimPlatform):
    """The simulator's platform with the car's VESC for motor and servo, its plant driven by the measured ERPM.

    ``port`` is the VESC's serial port, or None for the VESC emulator on a stand.
    """

    name = "hil"

    def __init__(self, config: Config, options: RunOptions, *, port: str | None) -> None:
        if options.vesc != "sim":
            raise ConfigError("hil: the platform opens the VESC itself (RunOptions.vesc must be 'sim')")
        super().__init__(config, options)
        self.port = port
        self.emulator: Any = None  # the VESC emulator, with --vesc emulator (tests read it)
        self.vesc_motor: VescMotorController | None = None

    def build(self, ctx: BuildContext) -> Parts:
        parts = super().build(ctx)  # the plant, perception, the scripted driver; sim devices to replace
        world = self.world
        assert world is not None
        plant = next(node for node in parts.nodes if node.name == "plant")
        clock = ctx.clock
        advance_to: Callable[[float], None] = plant.advance_to  # type: ignore[attr-defined]
        motor, servo, closers = self._open_vesc(ctx)
        self.vesc_motor = motor
        world._model = MeasuredWheelModel(ctx.vehicle, measured_wheel_speed(motor, ctx.vehicle.erpm_per_mps))
        parts.devices.motor = motor
        parts.devices.servo = HilSteeringServo(servo, world, ctx.vehicle, lambda: advance_to(clock.now()))
        parts.devices.shared_closers.extend(closers)
        return parts

    def _open_vesc(self, ctx: BuildContext) -> tuple[VescMotorController, SteeringServo, list[Callable[[], None]]]:
        config, vehicle = self.config, ctx.vehicle
        drivers = config.drivers
        if self.port is not None:
            pair = open_vesc(
                drivers,
                self.port,
                drivers.serial_baudrate,
                max_duty=config.safety.max_duty,
                max_current_a=vehicle.max_brake_current_a,
                servo_neutral=vehicle.servo_offset,
            )
            return pair.motor, pair.servo, [pair.link.close]
        from avapp.sim.vesc_emulator import VescEmulator, connect_driver

        bench = wheels_up(
            SimWorld(
                self.scenario,
                vehicle,
                substep_s=config.sim.physics_substep_s,
                command_timeout_s=drivers.vesc_timeout_s,
                timeout_brake_current_a=drivers.vesc_timeout_brake_current_a,
            ),
            vehicle,
        )
        clock = ctx.clock

        def bench_sync() -> None:
            # The stand's motor runs on the app's clock (lock-step time in --fast).
            dt_s = clock.now() - bench.time_s
            if dt_s > 1e-9:
                bench.step(dt_s)

        emulator = self.emulator = VescEmulator(
            bench,
            vehicle,
            sync=bench_sync,
            command_timeout_s=drivers.vesc_timeout_s,
            timeout_brake_current_a=drivers.vesc_timeout_brake_current_a,
            faults=self.faults,  # the cable (vesc_disconnect), low battery, over-temperature
        )
        motor, servo, _ = connect_driver(emulator, drivers, max_duty=config.safety.max_duty)
        return motor, servo, [emulator.close]


# --- the command ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Row:
    label: str
    key: str
    unit_format: str


ROWS = (
    Row("route completed", "route_completed", "{}"),
    Row("CTE RMS m", "cte_rms_m", "{:.3f}"),
    Row("lap time s", "lap_time_s", "{:.2f}"),
    Row("collisions", "collisions", "{}"),
    Row("control period p99 ms", "control_period_ms.p99", "{:.1f}"),
    Row("control overruns", "control_overruns", "{}"),
    Row("gate stops", "gate_stops", "{}"),
    Row("exit reason", "exit_reason", "{}"),
)


def _value(summary: dict[str, Any], key: str) -> Any:
    value: Any = summary
    for part in key.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return value


def comparison_table(hil: dict[str, Any], sim: dict[str, Any], *, hil_label: str) -> str:
    """The two runs' summaries side by side, one row per figure (a Markdown table)."""
    lines = [f"| | {hil_label} | pure sim |", "|---|---|---|"]
    for row in ROWS:
        cells = []
        for summary in (hil, sim):
            value = _value(summary, row.key)
            if value is None or (isinstance(value, float) and not math.isfinite(value)):
                cells.append("-")
            elif isinstance(value, bool):
                cells.append("yes" if value else "no")
            else:
                cells.append(row.unit_format.format(value))
        lines.append(f"| {row.label} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


def build_parser() -> argparse.ArgumentParser:
    doc = (__doc__ or "").splitlines()[0]
    parser = _Parser(prog="avapp hil", description=doc)
    parser.add_argument(
        "--vesc",
        choices=("serial", "emulator"),
        default="serial",
        help="the car's VESC on its serial port (drivers.serial_port, or --port), or the VESC emulator (CI)",
    )
    parser.add_argument("--port", help="the VESC's serial port (default: drivers.serial_port)")
    parser.add_argument(
        "--wheels-up",
        action="store_true",
        help="the car stands with its wheels off the ground (needed with the car's VESC: the scripted driver arms it)",
    )
    parser.add_argument("--scenario", default="cone-track", help="simulator scenario name or file (default cone-track)")
    parser.add_argument("--fast", action="store_true", help="lock-step virtual time (--vesc emulator only)")
    parser.add_argument("--seed", type=int, help="random seed (default: sim.seed)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop each run after S seconds")
    parser.add_argument("--laps", type=int, default=1, metavar="N", help="times round a closed course (default 1)")
    parser.add_argument("--controller", choices=("sliding", "pursuit"), help="lateral controller (default: app's)")
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="NAME[@T_S[+DUR_S]]",
        help="inject a fault in both runs (avapp --list-faults; with --vesc emulator vesc_disconnect pulls its pty)",
    )
    parser.add_argument("--out", type=FsPath, metavar="DIR", help="DIR/hil and DIR/sim (default logging.run_dir/...)")
    parser.add_argument("--config", type=FsPath, metavar="PATH", help="config file on top of the typed defaults")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    return parser


def _run_app(config: Config, options: RunOptions, platform: SimPlatform) -> int:
    from avapp.app import App
    from avapp.main import _run_loop

    return _run_loop(App(config, options, platform).run())


def _is_limit_fault(text: str) -> bool:
    from avapp.sim.faults import LIMIT_FAULTS

    return text.partition("@")[0].strip() in LIMIT_FAULTS


def run_comparison(
    config: Config, options: RunOptions, *, port: str | None
) -> tuple[int, dict[str, Any], dict[str, Any]]:
    """The HIL run into OUT/hil, then pure sim into OUT/sim: (exit code, hil summary, sim summary)."""
    import json

    assert options.out_dir is not None
    summaries: list[dict[str, Any]] = []
    codes: list[int] = []
    for name in ("hil", "sim"):
        run_options = replace(options, out_dir=options.out_dir / name)
        if name == "sim":
            # The VESC's limits are acted out by the VESC (emulator) only: pure sim drives without them.
            run_options = replace(run_options, faults=tuple(f for f in options.faults if not _is_limit_fault(f)))
        platform = HilPlatform(config, run_options, port=port) if name == "hil" else SimPlatform(config, run_options)
        codes.append(_run_app(config, run_options, platform))
        summary_path = run_options.out_dir / "summary.json" if run_options.out_dir else None
        summaries.append(json.loads(summary_path.read_text()) if summary_path and summary_path.is_file() else {})
    code = max(codes)
    if code == 0 and not all(s.get("route_completed") for s in summaries):
        code = 1
    return code, summaries[0], summaries[1]


def main(argv: Sequence[str]) -> int:
    """``avapp hil``: exit 0 when both runs completed their route, 1 when one did not or failed, 2 for bad input."""
    log.configure("info")
    try:
        args = build_parser().parse_args(list(argv))
        if args.fast and args.vesc == "serial":
            raise ConfigError("--fast needs --vesc emulator: the car's VESC runs in real time")
        if args.vesc == "serial" and not args.wheels_up:
            raise ConfigError(
                "the car's motor will drive (the scripted driver arms it): put the car on a stand, wheels off the "
                "ground, and pass --wheels-up"
            )
        if args.laps < 1 or (args.duration is not None and not args.duration > 0):
            raise ConfigError("--laps must be >= 1 and --duration > 0")
        # On the stand the VESC's current spins wheels in the air, not the simulated car:
        # localization takes the wheel speed alone. The course is seen through truth
        # perception: hil measures the car's actuators, and in real time the rendered
        # cameras cost about two cores beside the app. A --set may say otherwise.
        config = load_config(args.config, ["localization.motor_current=false", TRUTH_PERCEPTION, *args.set])
        log.configure(config.logging.level)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        out = args.out or FsPath(config.logging.run_dir) / f"hil-{FsPath(args.scenario).stem}-{stamp}"
        from avapp.app import check_out_dir

        for name in ("hil", "sim"):
            check_out_dir(out / name)
        options = RunOptions(
            scenario=args.scenario,
            fast=args.fast,
            duration_s=args.duration,
            seed=args.seed if args.seed is not None else config.sim.seed,
            controller=args.controller or config.app.controller,
            out_dir=out,
            status_line=sys.stdout.isatty(),
            laps=args.laps,
            faults=tuple(args.fault),
        )
        port = None if args.vesc == "emulator" else (args.port or config.drivers.serial_port)
        vesc_faults = [f for f in args.fault if f.strip().startswith("vesc_")]
        if port is not None and vesc_faults:
            raise ConfigError(
                f"--fault {', '.join(vesc_faults)}: the car's VESC is real (pull its cable, or use --vesc emulator)"
            )
        code, hil, sim = run_comparison(config, options, port=port)
    except ConfigError as error:
        print(f"avapp hil: {error}", file=sys.stderr)
        return 2
    except DriverInitError as error:
        print(f"avapp hil: {error}", file=sys.stderr)
        return 1
    except AvappError as error:
        print(f"avapp hil: {error}", file=sys.stderr)
        return 1
    label = "hil (emulator)" if port is None else f"hil ({port})"
    print(f"{options.scenario}: {label} against pure sim, runs in {out}")
    print(comparison_table(hil, sim, hil_label=label))
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
