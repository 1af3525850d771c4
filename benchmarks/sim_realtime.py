"""Real-time factor of the headless simulator with truth perception.

Runs the whole app (plant, perception, estimator, controller, safety gate,
actuation, referee, every message into the run log) in lock-step time on
each scenario and prints how many simulated seconds one wall-clock second of
the run loop buys; the goal is >= 30x. Writing the outputs from the log
(summary, CSV, plot) is timed separately. Also prints the cost of the two
hottest steps.

    python -m benchmarks.sim_realtime [--repeat N]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import tempfile
import timeit
from pathlib import Path

from avapp import log
from avapp.app import build_app
from avapp.config import load_config
from avapp.messages import VehicleState
from avapp.pipeline.nodes import ControllerNode
from avapp.platform import RunOptions
from avapp.sim.platform import SimPlatform

GOAL_REALTIME_FACTOR = 30.0


def run_once(scenario: str) -> tuple[float, float, float]:
    """Simulated seconds, run-loop wall seconds and output wall seconds of one run."""
    with tempfile.TemporaryDirectory() as out:
        app = build_app(load_config(), RunOptions(scenario=scenario, fast=True, out_dir=Path(out)))
        code = asyncio.run(app.run())
        if code != 0 or app.summary is None:
            raise SystemExit(f"{scenario}: run failed with exit code {code}")
        return float(app.summary["duration_s"]), app.loop_wall_s, app.outputs_wall_s


def step_costs_us(scenario: str) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as out:
        app = build_app(load_config(), RunOptions(scenario=scenario, fast=True, out_dir=Path(out)))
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
    args = parser.parse_args()
    log.configure("warning")
    print(
        f"{'scenario':12s} {'sim s':>8s} {'loop s':>8s} {'realtime x':>11s} {'outputs s':>10s}"
        f"   (goal >= {GOAL_REALTIME_FACTOR:.0f}x)"
    )
    for name, _ in SimPlatform.list_scenarios():
        runs = [run_once(name) for _ in range(args.repeat)]
        sim_s = runs[0][0]
        loop_s = statistics.median(r[1] for r in runs)
        outputs_s = statistics.median(r[2] for r in runs)
        print(f"{name:12s} {sim_s:8.2f} {loop_s:8.3f} {sim_s / loop_s:10.1f}x {outputs_s:10.3f}")
    world_us, follower_us = step_costs_us("cone-track")
    print(f"SimWorld.step(0.01 s, 4 substeps): {world_us:.1f} us; PathFollower.step: {follower_us:.1f} us")


if __name__ == "__main__":
    main()
