"""Command line: ``avapp [--sim] ...`` runs the car's software; ``avapp COMMAND ...`` runs a tool (``SUBCOMMANDS``).

Without ``--sim`` the app runs on the car's devices (the ``car`` platform),
with it on the simulator; everything above the devices is the same. This
module knows platforms, not device backends.

Exit codes: 0 after a normal end or a stop signal, 1 when a task crashed
(systemd restarts the service), 2 for a bad option, config or scenario (one
line naming it).
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import sys
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import replace
from pathlib import Path as FsPath
from typing import Any, NoReturn, cast

from avapp import __version__, log
from avapp.config import load_config
from avapp.errors import AvappError, ConfigError
from avapp.pipeline.odometry import Pose2D
from avapp.platform import RunOptions, platform_class

CONTROLLER_CHOICES = ("sliding", "pursuit")


class UsageError(ConfigError):
    """A malformed command line."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad option in one line (and exit code 2), without the usage block."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _laps(text: str) -> int:
    value = _seed(text)
    if not 1 <= value <= 1000:
        raise argparse.ArgumentTypeError(f"must be 1..1000, got {value}")
    return value


def _pose(text: str) -> Pose2D:
    try:
        x, y, yaw = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW (m, m, rad), got {text!r}") from None
    return Pose2D(x, y, yaw)


def build_parser() -> argparse.ArgumentParser:
    doc = (__doc__ or "avapp").splitlines()[0]
    parser = _Parser(prog="avapp", description=doc)
    parser.add_argument("--sim", action="store_true", help="run on the simulator instead of the car")
    parser.add_argument("--scenario", help="simulator scenario name or file (default: sim.scenario)")
    parser.add_argument(
        "--fast", action="store_true", help="lock-step virtual time, as fast as possible, deterministic"
    )
    parser.add_argument("--duration", type=_positive_float, metavar="S", help="stop after S seconds of run time")
    parser.add_argument("--seed", type=_seed, help="random seed (default: sim.seed)")
    parser.add_argument("--top-speed", type=_positive_float, metavar="MPS", help="top speed, over the scenario's (m/s)")
    parser.add_argument(
        "--vesc",
        choices=("sim", "emulator"),
        default="sim",
        help="simulator: sim devices, or the car's VESC serial driver on an emulated VESC over a pty",
    )
    parser.add_argument("--laps", type=_laps, metavar="N", help="drive a closed course N times (simulator; default 1)")
    parser.add_argument("--start", type=_pose, metavar="X,Y,YAW", help="start pose in the simulator (m, m, rad)")
    parser.add_argument("--out", type=FsPath, metavar="DIR", help="run directory (default: logging.run_dir/NAME-TIME)")
    parser.add_argument("--controller", choices=CONTROLLER_CHOICES, help="lateral controller (default: app.controller)")
    parser.add_argument(
        "--config", type=FsPath, metavar="PATH", help="config file on top of the typed defaults (default: none)"
    )
    parser.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override one config key (repeatable)"
    )
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="NAME[@T_S[+DUR_S]]",
        help="inject a fault in the simulator from T_S for DUR_S seconds (repeatable; see --list-faults)",
    )
    parser.add_argument("--list-scenarios", action="store_true", help="list the simulator scenarios")
    parser.add_argument("--list-faults", action="store_true", help="list the faults the simulator can inject")
    parser.add_argument("--version", action="version", version=f"avapp {__version__}")
    return parser


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def _run_loop(coro: Coroutine[Any, Any, int]) -> int:
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a dependency; keep running without it
        return int(asyncio.run(coro))
    return int(uvloop.run(coro))


def report_main(argv: Sequence[str]) -> int:
    """``avapp report RUN``: summary.json, trajectory.csv and trajectory.png again from RUN/log.mcap."""
    parser = _Parser(prog="avapp report", description=report_main.__doc__)
    parser.add_argument("run", type=FsPath, metavar="RUN", help="a run directory holding log.mcap")
    from avapp.report import LOG_NAME, report_run

    try:
        args = parser.parse_args(argv)
        if not (args.run / LOG_NAME).is_file():
            raise ConfigError(f"{args.run}: no {LOG_NAME} there")
        summary = report_run(args.run)
    except AvappError as error:
        print(f"avapp report: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"avapp report: {args.run}: {error.strerror or error}", file=sys.stderr)
        return 2
    print(
        f"{args.run}: {summary['exit_reason']}, completed {summary['route_completed']}, "
        f"collisions {summary['collisions']}, duration {summary['duration_s']:.2f} s"
    )
    return 0


# Subcommands: name -> "module:function", imported only when used, so a tool's
# dependencies (OpenCV's calibration, a serial port) never load for a drive.
# The function takes the remaining arguments and returns the exit code.
SUBCOMMANDS: dict[str, str] = {
    "report": "avapp.report:main",
    "calibrate": "avapp.calibration:main",
    "gamepad": "avapp.drivers.gamepad:main",
    "smoke": "avapp.smoke:main",
    "train": "avapp.training.cli:main",
    "evaluate": "avapp.evaluate:main",
    "topview-calibrate": "avapp.view.calibrate:main",
    "replay": "avapp.replay:main",
    "sweep": "avapp.sweep:main",
    "hil": "avapp.hil:main",
    # Cone maps (CSV, map frame): export a scenario's or a run's, show one, compare two.
    "map": "avapp.pipeline.cone_map:main",
}


def _subcommand(name: str) -> Callable[[Sequence[str]], int]:
    module_name, _, function = SUBCOMMANDS[name].partition(":")
    return cast("Callable[[Sequence[str]], int]", getattr(importlib.import_module(module_name), function))


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] and argv[0] in SUBCOMMANDS:
        return _subcommand(argv[0])(argv[1:])
    log.configure("info")
    try:
        args = parse_args(argv)
        if args.list_scenarios:
            for name, description in platform_class("sim").list_scenarios():
                print(f"{name:14s} {description}")
            return 0
        if args.list_faults:
            for name, target, description in platform_class("sim").list_faults():
                print(f"{name:20s} {target:17s} {description}")
            return 0
        config = load_config(args.config, args.set)
        log.configure(config.logging.level)
        options = RunOptions(
            scenario=args.scenario,
            fast=args.fast,
            duration_s=args.duration,
            seed=args.seed if args.seed is not None else config.sim.seed,
            controller=args.controller or config.app.controller,
            out_dir=args.out,
            status_line=sys.stdout.isatty(),
            top_speed_mps=args.top_speed,
            start=args.start,
            faults=tuple(args.fault),
            laps=args.laps or 1,
            vesc=args.vesc,
        )
        if options.out_dir is not None:
            from avapp.app import check_out_dir

            check_out_dir(options.out_dir)
        platform = platform_class("sim" if args.sim else "car")(config, options)
        # Precedence of the top speed: --top-speed, then --set of the profile's
        # top_speed_mps, then the scenario's, then the config file's.
        key = f"control.{platform.vehicle_name}.speed.top_speed_mps"
        if options.top_speed_mps is None and any(text.partition("=")[0].strip() == key for text in args.set):
            options = replace(options, top_speed_mps=config.control[platform.vehicle_name].speed.top_speed_mps)
            platform.options = options
        own_run = platform.own_run()  # the simulator's process restart: two apps, one after the other
        if own_run is not None:
            return _run_loop(own_run)
        from avapp import service
        from avapp.app import App

        app = App(config, options, platform)
        # Under systemd (NOTIFY_SOCKET): READY once the devices are up, WATCHDOG while the loop lives.
        service.attach(app)
    except ConfigError as error:
        print(f"avapp: {error}", file=sys.stderr)
        return 2
    except AvappError as error:
        print(f"avapp: {error}", file=sys.stderr)
        return 1
    return _run_loop(app.run())


def cli() -> None:
    """The ``avapp`` console script."""
    sys.exit(main())
