"""The adversarial family: many seeded rooms, the driver at full throttle at everything in them.

Each run is ``avapp --sim --fast --scenario adversarial --seed N`` (a new room,
new cone walls and boxes, a new start per seed); the driver aims at the nearest
thing ahead and, when the watchdog has held the car still, tries to get away.
Prints one line per failing run and the totals: collisions, stops, stops the
car moved on from, vetoes, the fastest speed reached. The goal: 0 collisions
and every stop followed by motion, over >= 200 runs.

    python -m benchmarks.adversarial [--runs 200] [--first-seed 0] [--jobs 2] [--set KEY=VALUE ...]

``--stereo-only``: the ``adversarial-unmapped`` rooms, whose boxes are not on the
course's map, with the rendered cameras and the stereo node on (``STEREO_ONLY``,
before any ``--set``): the watchdog knows the boxes from stereo depth alone. The
simulator's course map is the one the family gives (``Family.map_outlines``);
the driver still aims at every box.

The cones come from truth perception (``TRUTH_PERCEPTION``, before any ``--set``):
hundreds of runs on the rendered cameras' detector would take days here.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

from avapp import log
from avapp.app import App
from avapp.config import Config, load_config
from avapp.platform import RunOptions
from avapp.sim.families import RunJudgement, StopAt, judge_run, stops_at
from avapp.sim.platform import TRUTH_PERCEPTION, SimPlatform
from avapp.sim.scenario import load_scenario

if TYPE_CHECKING:
    pass

# The settings of a stereo-only run: the four pairs rendered in the app's process (the
# benchmark's processes are the parallelism), the stereo node on, its obstacles published
# 0.15 s after the frames' capture at the earliest: the camera's 60 ms (sim.timing) and a
# cycle's work on two cores, which the lock-step clock would count as nothing (the node's
# 10 Hz tick adds its phase on top, as on the car).
STEREO_ONLY = (
    TRUTH_PERCEPTION,
    "sim.cameras.enabled=true",
    "sim.cameras.render_workers=0",
    "stereo.enabled=true",
    "stereo.min_latency_s=0.15",
    "logging.camera_log_hz=0.1",  # the judgement reads no frames
)


def make_app(config: Config, options: RunOptions) -> App:
    return App(config, options, SimPlatform(config, options))


def run_seed(
    seed: int, overrides: tuple[str, ...] = (), scenario: str = "adversarial"
) -> tuple[int, RunJudgement, list[StopAt], float]:
    """One run: its judgement, what each stop was at (the sim's truth, afterwards) and its wall time."""
    log.configure("warning")
    start = time.monotonic()
    with tempfile.TemporaryDirectory() as out:
        app = make_app(
            load_config(None, list(overrides)), RunOptions(scenario=scenario, fast=True, seed=seed, out_dir=Path(out))
        )
        code = asyncio.run(app.run())
        if code != 0:
            raise SystemExit(f"seed {seed}: the run failed with exit code {code}")
        judged = judge_run(Path(out))
        at = stops_at(Path(out), load_scenario(scenario, seed=seed), judged.stops_s)
        return seed, judged, at, time.monotonic() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--scenario", default="adversarial")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--stereo-only", action="store_true", help="adversarial-unmapped with the cameras and stereo on (STEREO_ONLY)"
    )
    parser.add_argument("--each", action="store_true", help="a line for every run, not only the failing ones")
    args = parser.parse_args(argv)
    args.set = [TRUTH_PERCEPTION, *args.set]
    if args.stereo_only:
        args.scenario = "adversarial-unmapped"
        args.set = [*STEREO_ONLY, *args.set]
    seeds = range(args.first_seed, args.first_seed + args.runs)
    start = time.monotonic()
    results: list[tuple[int, RunJudgement]] = []
    kinds: Counter[str] = Counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(run_seed, seed, tuple(args.set), args.scenario) for seed in seeds]
        for future in futures:
            seed, judged, at, wall_s = future.result()
            results.append((seed, judged))
            kinds.update(stop.kind for stop in at)
            if not judged.ok:
                print(f"seed {seed}: {judged}", flush=True)
            elif args.each:
                clearances = [stop.clearance_m for stop in at if stop.kind == "box"]
                print(
                    f"seed {seed}: ok, {judged.collisions} collisions, {judged.stops} stops"
                    f" ({sum(s.kind == 'box' for s in at)} at boxes, nearest"
                    f" {min(clearances, default=math.nan):.3f} m), moved again after {judged.recovered},"
                    f" fastest {judged.top_speed_mps:.2f} m/s, {wall_s:.0f} s",
                    flush=True,
                )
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
    print(f"stops at (the nearest thing to the body): {dict(sorted(kinds.items()))}")
    return 0 if not failed else 1


if __name__ == "__main__":
    raise SystemExit(main())
