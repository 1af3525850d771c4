"""Real-time factor of the headless simulator with truth perception.

Runs the whole app (plant, perception, estimator, controller, safety gate,
actuation, referee, every message into the run log) in lock-step time on
each scenario, on the event loop ``avapp --sim --fast`` runs on (uvloop), and
prints how many simulated seconds one second of the run loop buys; the goal
is >= 30x. Two measures: wall-clock (what a user waits; it suffers from
whatever else the machine runs) and the process's CPU time (what the run
itself costs, the steadier figure on a shared machine), each the median of
the runs; and ``best x``, the CPU figure of the cheapest run, which a busy
neighbour on a shared machine disturbs the least. Writing the outputs from
the log (summary, CSV, plot) is timed separately. Also prints the cost
of the two hottest steps.

    python -m benchmarks.sim_realtime [--repeat N] [--scenario NAME ...]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import tempfile
import timeit
from collections.abc import Coroutine
from pathlib import Path
from typing import Any

from avapp import log
from avapp.app import App, build_app
from avapp.config import load_config
from avapp.messages import VehicleState
from avapp.pipeline.nodes import ControllerNode
from avapp.platform import RunOptions
from avapp.sim.platform import TRUTH_PERCEPTION, SimPlatform

GOAL_REALTIME_FACTOR = 30.0


def _run_loop(coro: Coroutine[Any, Any, int]) -> int:
    """As ``avapp.main`` runs the app: on uvloop when it is installed."""
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a dependency
        return asyncio.run(coro)
    return int(uvloop.run(coro))


def run_once(scenario: str) -> tuple[float, float, float, float]:
    """Simulated seconds, run-loop wall and CPU seconds, output wall seconds of one run."""
    with tempfile.TemporaryDirectory() as out:
        app: App = build_app(
            load_config(None, [TRUTH_PERCEPTION]), RunOptions(scenario=scenario, fast=True, out_dir=Path(out))
        )
        code = _run_loop(app.run())
        if code != 0 or app.summary is None or app._supervisor is None:
            raise SystemExit(f"{scenario}: run failed with exit code {code}")
        return float(app.summary["duration_s"]), app.loop_wall_s, app._supervisor.cpu_s, app.outputs_wall_s


def step_costs_us(scenario: str) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as out:
        app = build_app(
            load_config(None, [TRUTH_PERCEPTION]), RunOptions(scenario=scenario, fast=True, out_dir=Path(out))
        )
    assert isinstance(app.platform, SimPlatform) and app.platform.world is not None
    world = app.platform.world
    n = 2000
    world_us = min(timeit.repeat(lambda: world.step(0.01), number=n, repeat=3)) / n * 1e6
    car = world.state
    state = VehicleState(0.0, car.x_m, car.y_m, car.yaw_rad, car.vx_mps, car.vy_mps, car.yaw_rate_radps)
    controller = app.node("controller")
    assert isinstance(controller, ControllerNode)
    t = [0.0]

    def follower_step() -> None:
        t[0] += 0.01
        controller.follower.step(state, t[0])

    follower_us = min(timeit.repeat(follower_step, number=n, repeat=3)) / n * 1e6
    return world_us, follower_us


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--scenario", action="append", help="only this scenario (repeatable; default: all)")
    args = parser.parse_args()
    log.configure("warning")
    scenarios = args.scenario or [name for name, _ in SimPlatform.list_scenarios()]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.2f} on {os.cpu_count()} CPUs; median of {args.repeat} runs each")
    print(
        f"{'scenario':12s} {'sim s':>8s} {'loop s':>8s} {'cpu s':>8s} {'realtime x':>11s} {'cpu x':>8s}"
        f" {'outputs s':>10s} {'best x':>7s}   (goal >= {GOAL_REALTIME_FACTOR:.0f}x)"
    )
    for name in scenarios:
        runs = [run_once(name) for _ in range(args.repeat)]
        sim_s = runs[0][0]
        loop_s = statistics.median(r[1] for r in runs)
        cpu_s = statistics.median(r[2] for r in runs)
        outputs_s = statistics.median(r[3] for r in runs)
        best_cpu_s = min(r[2] for r in runs)
        print(
            f"{name:12s} {sim_s:8.2f} {loop_s:8.3f} {cpu_s:8.3f} {sim_s / loop_s:10.1f}x"
            f" {sim_s / cpu_s:7.1f}x {outputs_s:10.3f} {sim_s / best_cpu_s:6.1f}x"
        )
    world_us, follower_us = step_costs_us("cone-track")
    print(f"SimWorld.step(0.01 s, 4 substeps): {world_us:.1f} us; PathFollower.step: {follower_us:.1f} us")


if __name__ == "__main__":
    main()
