"""Median cone position error on rendered images: the cameras -> the detector -> the floor, against the sim.

A seeded drive of cone-track on camera perception (the shipped ONNX detector
on every eye's image, cones placed on the floor through the rig), each cone
reported within 2 m placed in the map through the true pose at its capture
time, against the nearest true cone. Goal (issue 7): median <= 5 cm.

    python -m benchmarks.cone_error [--seed 0] [--estimator truth|ekf] [--run RUN_DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from pathlib import Path

import numpy as np

from avapp import log
from avapp.app import build_app
from avapp.config import load_config
from avapp.platform import RunOptions
from avapp.report import cone_position_errors

GOAL_M = 0.05


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--estimator", default="truth", choices=("truth", "ekf"))
    parser.add_argument("--range", type=float, default=2.0, help="cones reported within this range, m")
    parser.add_argument("--run", type=Path, help="score this run's log instead of driving a new one")
    args = parser.parse_args(argv)
    log.configure("warning")
    with tempfile.TemporaryDirectory() as tmp:
        run = args.run
        wall_s = 0.0
        if run is None:
            run = Path(tmp)
            overrides = ['sim.perception="camera"', f'sim.estimator="{args.estimator}"']
            app = build_app(
                load_config(None, overrides), RunOptions(scenario="cone-track", fast=True, seed=args.seed, out_dir=run)
            )
            start_s = time.perf_counter()
            if asyncio.run(app.run()) != 0:
                raise SystemExit("the drive failed")
            wall_s = time.perf_counter() - start_s
        errors = cone_position_errors(run / "log.mcap", max_range_m=args.range)
    e = np.array(errors.errors_m)
    r = np.array(errors.ranges_m)
    bearing = np.array(errors.bearing_errors_rad)
    radial = np.array(errors.range_errors_m)
    print(f"cone-track on camera perception, seed {args.seed}: {errors.reports} cone reports,", end=" ")
    print(f"{len(e)} within {args.range:g} m")
    for lo, hi in ((0.0, 1.0), (1.0, 1.5), (1.5, 2.0)):
        inside = (r >= lo) & (r < hi)
        band = e[inside]
        if len(band):
            median_cm, p90_cm = np.median(band) * 100, np.percentile(band, 90) * 100
            print(
                f"  {lo:.1f}-{hi:.1f} m: n {len(band)}, median {median_cm:.1f} cm, p90 {p90_cm:.1f} cm;"
                f" bias: bearing {np.median(bearing[inside]) * 1000:+.1f} mrad,"
                f" range {np.median(radial[inside]) * 1000:+.1f} mm"
            )
    median = errors.percentile_m(50)
    print(
        f"median {median * 100:.1f} cm, p90 {errors.percentile_m(90) * 100:.1f} cm"
        f" (goal: median <= {GOAL_M * 100:.0f} cm)" + (f"; drive {wall_s:.0f} s" if wall_s else "")
    )
    return 0 if median <= GOAL_M else 1


if __name__ == "__main__":
    raise SystemExit(main())
