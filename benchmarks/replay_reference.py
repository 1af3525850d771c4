"""Regenerate the replay regression test's reference run, ``tests/data/replay/cone-track-ekf/log.mcap``.

Only this command writes it; the tests only read it. Run it when a change
to the pipeline is meant to change its commands (the regression test then
fails until the reference follows), and commit the new log with the change:

    python -m benchmarks.replay_reference [--out DIR]

The reference: cone-track, 4 s, seed 0, lock-step, the EKF on truth
perception's cones and the VESC's telemetry (so a replay runs localization,
control, the driver modes and the gate), about 300 kB.
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import tempfile
from pathlib import Path

from avapp.app import build_app
from avapp.config import load_config
from avapp.platform import RunOptions
from avapp.runlog import topic_counts
from avapp.sim.platform import TRUTH_PERCEPTION

REFERENCE_DIR = Path(__file__).resolve().parent.parent / "tests" / "data" / "replay" / "cone-track-ekf"
SCENARIO = "cone-track"
DURATION_S = 4.0
SEED = 0
OVERRIDES = (TRUTH_PERCEPTION, "sim.estimator=ekf")


def record(out_dir: Path) -> Path:
    """Run the reference and keep its log in ``out_dir``; returns the log's path."""
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        options = RunOptions(scenario=SCENARIO, fast=True, duration_s=DURATION_S, seed=SEED, out_dir=run)
        app = build_app(load_config(None, list(OVERRIDES)), options)
        code = asyncio.run(app.run())
        if code != 0:
            raise SystemExit(f"the reference run ended with exit code {code}")
        out_dir.mkdir(parents=True, exist_ok=True)
        target = out_dir / "log.mcap"
        shutil.copyfile(run / "log.mcap", target)
    return target


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=REFERENCE_DIR, help=f"directory of the log (default {REFERENCE_DIR})"
    )
    args = parser.parse_args()
    target = record(args.out)
    counts = topic_counts(target)
    print(f"{target}: {target.stat().st_size / 1e3:.0f} kB, {sum(counts.values())} messages")


if __name__ == "__main__":
    main()
