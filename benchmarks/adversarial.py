"""The adversarial family: many seeded rooms, the driver at full throttle at everything in them.

Each run is ``avapp --sim --fast --scenario adversarial --seed N`` (a new room,
new cone walls and boxes, a new start per seed); the driver aims at the nearest
thing ahead and, when the watchdog has held the car still, tries to get away.
Prints one line per failing run and the totals: collisions, stops, stops the
car moved on from, vetoes, the fastest speed reached. The goal: 0 collisions
and every stop followed by motion, over >= 200 runs.

    python -m benchmarks.adversarial [--runs 200] [--first-seed 0] [--jobs 2] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from avapp import log
from avapp.app import build_app
from avapp.config import load_config
from avapp.platform import RunOptions
from avapp.sim.families import RunJudgement, judge_run


def run_seed(seed: int, overrides: tuple[str, ...] = (), scenario: str = "adversarial") -> tuple[int, RunJudgement]:
    log.configure("warning")
    with tempfile.TemporaryDirectory() as out:
        app = build_app(
            load_config(None, list(overrides)), RunOptions(scenario=scenario, fast=True, seed=seed, out_dir=Path(out))
        )
        code = asyncio.run(app.run())
        if code != 0:
            raise SystemExit(f"seed {seed}: the run failed with exit code {code}")
        return seed, judge_run(Path(out))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--scenario", default="adversarial")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + args.runs)
    start = time.monotonic()
    results: list[tuple[int, RunJudgement]] = []
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(run_seed, seed, tuple(args.set), args.scenario) for seed in seeds]
        for future in futures:
            seed, judged = future.result()
            results.append((seed, judged))
            if not judged.ok:
                print(f"seed {seed}: {judged}", flush=True)
    collisions = sum(j.collisions for _, j in results)
    stops = sum(j.stops for _, j in results)
    recovered = sum(j.recovered for _, j in results)
    failed = [seed for seed, j in results if not j.ok]
    hit_runs = sum(j.collisions > 0 for _, j in results)
    print(
        f"{len(results)} runs of {args.scenario!r} (seeds {seeds.start}..{seeds.stop - 1}) in "
        f"{time.monotonic() - start:.0f} s: collisions {collisions} (in {hit_runs} runs), "
        f"stops {stops}, moved again after {recovered}, vetoes {sum(j.vetoes for _, j in results)} ticks, "
        f"fastest {max(j.top_speed_mps for _, j in results):.2f} m/s; failed runs: {failed or 'none'}"
    )
    return 0 if not failed else 1


if __name__ == "__main__":
    raise SystemExit(main())
