"""Real-time factor of the headless simulator with truth perception.

Runs the whole app (plant, perception, estimator, controller, safety gate,
recorder) in lock-step time on each scenario and prints how many simulated
seconds one wall-clock second buys; the goal is >= 30x. Also prints the cost
of the two hottest steps.

    python -m benchmarks.sim_realtime [--repeat N]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time
import timeit

from avapp import log
from avapp.config import load_config
from avapp.main import RunOptions, SimApp
from avapp.sim.scenario import list_scenarios

GOAL_REALTIME_FACTOR = 30.0


def run_once(scenario: str) -> tuple[float, float]:
    """Simulated and wall seconds of one run, without writing the output files."""
    app = SimApp(load_config(), RunOptions(scenario=scenario, fast=True))
    start = time.perf_counter()
    code = asyncio.run(app.run())
    wall_s = time.perf_counter() - start
    if code != 0:
        raise SystemExit(f"{scenario}: run failed with exit code {code}")
    return app.summary(wall_s)["duration_s"], wall_s


def step_costs_us(scenario: str) -> tuple[float, float]:
    app = SimApp(load_config(), RunOptions(scenario=scenario, fast=True))
    n = 2000
    world_us = min(timeit.repeat(lambda: app.world.step(0.01), number=n, repeat=3)) / n * 1e6
    assert app.truth_estimator is not None
    state = app.truth_estimator.step(app.world.state, 0.0)
    t = [0.0]

    def follower_step() -> None:
        t[0] += 0.01
        app.follower.step(state, t[0])

    follower_us = min(timeit.repeat(follower_step, number=n, repeat=3)) / n * 1e6
    return world_us, follower_us


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    log.configure("warning")
    print(f"{'scenario':12s} {'sim s':>8s} {'wall s':>8s} {'realtime x':>11s}   (goal >= {GOAL_REALTIME_FACTOR:.0f}x)")
    for name, _ in list_scenarios():
        runs = [run_once(name) for _ in range(args.repeat)]
        sim_s = runs[0][0]
        wall_s = statistics.median(w for _, w in runs)
        print(f"{name:12s} {sim_s:8.2f} {wall_s:8.3f} {sim_s / wall_s:10.1f}x")
    world_us, follower_us = step_costs_us("cone-track")
    print(f"SimWorld.step(0.01 s, 4 substeps): {world_us:.1f} us; PathFollower.step: {follower_us:.1f} us")


if __name__ == "__main__":
    main()
