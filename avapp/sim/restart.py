"""A process restart on the simulated car: killed at speed, left to the VESC, started again.

On the car the service runs with ``Restart=on-failure``: after a crash or a
SIGKILL (an out-of-memory kill, say) systemd starts a new process about 2 s
later. What the car does meanwhile is the VESC's: with no command for
``drivers.vesc_timeout_s`` it brakes at ``drivers.vesc_timeout_brake_current_a``.
The new process knows nothing of the old one; it must not drive off by
itself, but wait until the driver arms it again.

``run_restart`` acts this out in one simulated world: the first process runs
with ``--fault process_kill@T+D`` and is killed at ``T`` (nothing brakes,
nothing is closed: ``avapp.app.App.request_stop``); the world then goes on
alone for ``D`` s; a second process, a new ``App`` with its own clock from
zero, its own run log (``OUT/restarted``) and a fresh pad, takes over the
same world, the car where the first one left it. The scripted driver presses
arm again once the new process runs, as a driver who saw the car stop would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

from avapp.app import App
from avapp.config import Config
from avapp.errors import ConfigError
from avapp.platform import RunOptions
from avapp.sim.faults import parse_fault
from avapp.sim.platform import SimPlatform
from avapp.sim.world import SimWorld


@dataclass(frozen=True)
class Sample:
    """The car in the world's time: where it is and how fast it goes."""

    time_s: float
    x_m: float
    y_m: float
    speed_mps: float
    vesc_braking: bool  # the VESC's command timeout holds its brake


@dataclass
class RestartRun:
    first: App  # killed at kill_at_s
    second: App  # the restarted process, on the same world
    kill_at_s: float  # in the first process's time (= the world's)
    down_s: float  # no process ran for this long
    gap: list[Sample]  # the car while no process ran
    exit_codes: tuple[int, int]

    @property
    def restarted_at_s(self) -> float:
        """When the second process started, in the world's time."""
        return self.kill_at_s + self.down_s

    def world(self) -> SimWorld:
        platform = self.second.platform
        assert isinstance(platform, SimPlatform) and platform.world is not None
        return platform.world


def kill_window(options: RunOptions) -> tuple[float, float]:
    """The ``process_kill`` window of ``options.faults``: (at_s, down_s); a ConfigError without one."""
    windows = [parse_fault(text) for text in options.faults]
    kills = [w for w in windows if w.name == "process_kill"]
    if len(kills) != 1 or kills[0].duration_s is None:
        raise ConfigError("--fault process_kill@T+D: one kill, with the time D until the process is started again")
    return kills[0].start_s, kills[0].duration_s


def wants_restart(options: RunOptions) -> bool:
    return any(text.partition("@")[0] == "process_kill" for text in options.faults)


def check_restart(options: RunOptions) -> tuple[float, float]:
    """The kill's (at_s, down_s); a ConfigError (one line) where a restart cannot be acted out."""
    if options.vesc != "sim" or not options.fast:
        raise ConfigError("--fault process_kill: acted out in lock-step runs on the simulated VESC only (--fast)")
    return kill_window(options)


async def run_restart(config: Config, options: RunOptions) -> RestartRun:
    """Run, be killed, let the world go on for the window's duration, and run again (see the module)."""
    kill_at_s, down_s = check_restart(options)
    out = options.out_dir or Path(config.logging.run_dir) / "restart"
    first = App(config, replace(options, out_dir=out), SimPlatform(config, replace(options, out_dir=out)))
    code_first = await first.run()
    platform = first.platform
    assert isinstance(platform, SimPlatform) and platform.world is not None
    world = platform.world
    gap: list[Sample] = []
    # Nothing runs: the VESC holds the last command until its timeout, then brakes; the world moves on.
    step_s = config.sim.physics_substep_s  # each substep seen: when the VESC's timeout brakes
    for _ in range(round(down_s / step_s)):
        world.step(step_s)
        car = world.state
        speed_mps = math.hypot(car.vx_mps, car.vy_mps)
        gap.append(Sample(world.time_s, car.x_m, car.y_m, speed_mps, world.motor_timed_out))
    rest = replace(
        options,
        out_dir=out / "restarted",
        faults=tuple(f for f in options.faults if not f.startswith("process_kill")),
        duration_s=None if options.duration_s is None else max(options.duration_s - kill_at_s - down_s, 0.0),
    )
    second = App(config, rest, SimPlatform(config, rest, world=world))
    code_second = await second.run()
    return RestartRun(first, second, kill_at_s, down_s, gap, (code_first, code_second))


async def restart_main(config: Config, options: RunOptions) -> int:
    """``avapp --sim --fast --fault process_kill@T+D``: the two processes, one line on what the car did."""
    from avapp import log

    run = await run_restart(config, options)
    braked = next((g for g in run.gap if g.vesc_braking), None)
    still = next((g for g in run.gap if g.speed_mps < 0.05), None)
    log.get_logger("avapp").info(
        "process killed and started again",
        killed_at_s=run.kill_at_s,
        vesc_brake_after_ms=None if braked is None else round((braked.time_s - run.kill_at_s) * 1e3),
        standstill_after_s=None if still is None else round(still.time_s - run.kill_at_s, 2),
        restarted_at_s=run.restarted_at_s,
        exit_codes=list(run.exit_codes),
        collisions=len(run.world().collision_events),
        out=str(run.second.out_dir),
    )
    return run.exit_codes[1]
