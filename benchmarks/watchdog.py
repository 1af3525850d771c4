"""Cost of the collision watchdog's check per tick, with 100 cones in view (goal: <= 2 ms).

The R2-G at 1.5 m/s among 100 cones within 1.5 m (50 on the cone map, 50
remembered from perception), plus a walled room on the map; each tick judges
one command (its sweep, and on half the ticks the search for a clear steering
that a brake needs). Prints the mean and the 99th percentile per tick, and the
process's CPU time per tick.

    python -m benchmarks.watchdog [--ticks 2000]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from avapp.profiles import R2G
from avapp.safety.obstacle_map import wall_outline
from avapp.safety.watchdog import CollisionWatchdog, WatchdogConfig

GOAL_MS = 2.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=2000)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    # 100 cones in an annulus 0.4..1.5 m round the car at the origin.
    r = rng.uniform(0.4, 1.5, 100)
    a = rng.uniform(-math.pi, math.pi, 100)
    cones = np.column_stack([r * np.cos(a), r * np.sin(a)])
    room = [wall_outline(-3, -3, 3, -3, 0.1), wall_outline(3, -3, 3, 3, 0.1), wall_outline(3, 3, -3, 3, 0.1)]
    wd = CollisionWatchdog(WatchdogConfig(), R2G, top_speed_mps=2.0, cone_map_xy=cones[:50], obstacle_outlines=room)
    wd._cones.add(cones[50:], np.full(50, 0.01**2), 0.0)
    wd._cones.add(cones[50:], np.full(50, 0.01**2), 0.0)  # seen twice: confirmed
    times_ms = []
    considered = 0
    cpu_start_s = time.process_time()
    for k in range(args.ticks):
        steer = 0.3 * math.sin(k / 50.0)
        speed = 1.5 if k % 2 else 0.5  # at 1.5 m/s the cones are in the stop zone: brake and steering search
        start = time.perf_counter()
        verdict = wd.judge(steer, 0.3, 0.0, speed, 0.005, (0.0, 0.0, 0.0), 0.0, steer)
        times_ms.append((time.perf_counter() - start) * 1e3)
        considered = max(considered, verdict.obstacles_considered)
    # The process's CPU time as well: the steadier figure on a shared machine.
    cpu_ms = (time.process_time() - cpu_start_s) * 1e3 / args.ticks
    times_ms.sort()
    p99 = times_ms[int(0.99 * (len(times_ms) - 1))]
    print(
        f"collision watchdog, {considered} obstacle points in view ({args.ticks} ticks): "
        f"mean {statistics.fmean(times_ms):.3f} ms, p99 {p99:.3f} ms, max {times_ms[-1]:.3f} ms per tick "
        f"(goal <= {GOAL_MS} ms); CPU {cpu_ms:.3f} ms per tick"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
