"""Control-loop timing in real time: the app on the simulator against a bare loop.

Runs a bare uvloop task paced at 100 Hz, then the whole app (``--sim``, real
time) for the same time, and prints the tick-interval percentiles of both.
Where the two agree, the jitter comes from the machine (scheduler, virtual
machine host), not from avapp's tasks.

    python -m benchmarks.control_jitter [--seconds S] [--scenario NAME]
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from pathlib import Path

import uvloop

from avapp import log
from avapp.app import build_app
from avapp.clock import PeriodStats
from avapp.config import load_config
from avapp.platform import RunOptions
from avapp.sim.platform import TRUTH_PERCEPTION

PERIOD_S = 0.01


async def bare_loop(seconds: float) -> PeriodStats:
    stats = PeriodStats("bare", PERIOD_S)
    start = time.monotonic()
    for tick in range(int(seconds / PERIOD_S)):
        delay = start + tick * PERIOD_S - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        stats.record(time.monotonic())
    return stats


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--scenario", default="cone-track")
    args = parser.parse_args()
    log.configure("error")
    bare = uvloop.run(bare_loop(args.seconds))
    with tempfile.TemporaryDirectory() as out:
        options = RunOptions(scenario=args.scenario, duration_s=args.seconds, out_dir=Path(out))
        app = build_app(load_config(None, [TRUTH_PERCEPTION]), options)
        uvloop.run(app.run())
    print(f"{'100 Hz loop':34s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'overruns':>9s}")
    for name, stats in (("bare uvloop task", bare), (f"avapp controller ({args.scenario})", app.control_stats)):
        p = stats.percentiles_ms()
        print(f"{name:34s} {p['p50']:8.2f} {p['p99']:8.2f} {p['max']:8.2f} {stats.overruns:9d}")
    print(f"gate stops in the app run: {app.summary['gate_stops'] if app.summary else '-'}")


if __name__ == "__main__":
    main()
