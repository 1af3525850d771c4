"""The car on its own eyes, the localization issue's list: three laps of cone-track on the cameras.

    python -m benchmarks.camera_loops [--laps 3] [--only NAME ...] > /tmp/camera_loops.md

Every run is ``avapp --sim --fast`` on the default perception (the rendered
cameras -> the ONNX detector -> the floor -> the EKF -> control), r2g on
cone-track, seed 0, the default latencies: nothing of the simulator's truth
reaches the car but the images and the VESC's telemetry. Rows:

- each lateral law, ``--laps`` laps;
- each law with the cameras 100 ms later (``sim.timing.camera_latency_s``);
- the cones hidden for 2 s (``--fault cones_hidden``): the largest position
  error while blind and from 1 s after their return;
- SLAM (``localization.mode = "slam"``) on the path from the cones it has
  mapped (``cone_path.enabled``), each law: the map's median error against
  the course (the first lap at the exploring speed,
  ``cone_path.explore_speed_mps``).

Each run takes about 1.5x its simulated time on a 2-core machine (eight eyes
rendered at 10 Hz, four images detected per cycle), so this is a command, not
a test; ``tests/sim/test_camera_loop.py`` runs the short versions.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from avapp import log
from avapp.app import build_app
from avapp.config import load_config
from avapp.pipeline.cone_map import compare_maps, last_logged_map
from avapp.platform import RunOptions
from avapp.report import state_position_errors
from avapp.sim.scenario import load_scenario

SCENARIO = "cone-track"
# When the cones vanish, and for how long (the 2 s).
HIDE_AT_S = 5.0
HIDE_FOR_S = 2.0
# After the cones return the error must be back within this long.
RECOVER_S = 1.0
LATE_CAMERAS = "sim.timing.camera_latency_s=0.16"  # the default 60 ms + 100 ms
SLAM = ('localization.mode="slam"', "cone_path.enabled=true")


@dataclass(frozen=True)
class Row:
    name: str
    controller: str
    label: str
    overrides: tuple[str, ...] = ()
    faults: tuple[str, ...] = ()


ROWS = (
    Row("sliding", "sliding", "sliding"),
    Row("pursuit", "pursuit", "pure pursuit"),
    Row("sliding-late", "sliding", "sliding, cameras 100 ms later", (LATE_CAMERAS,)),
    Row("pursuit-late", "pursuit", "pure pursuit, cameras 100 ms later", (LATE_CAMERAS,)),
    Row(
        "hidden",
        "sliding",
        f"sliding, cones hidden {HIDE_FOR_S:g} s",
        faults=(f"cones_hidden@{HIDE_AT_S}+{HIDE_FOR_S}",),
    ),
    Row("slam", "sliding", "sliding, SLAM, path from the cones", SLAM),
    Row("slam-pursuit", "pursuit", "pure pursuit, SLAM, path from the cones", SLAM),
)


def blind_and_after_m(errors: list[tuple[float, float]]) -> tuple[float, float]:
    """The largest error while the cones are hidden, and from ``RECOVER_S`` after they return to 3 s later."""
    end_s = HIDE_AT_S + HIDE_FOR_S
    blind = [e for t, e in errors if HIDE_AT_S <= t <= end_s]
    after = [e for t, e in errors if end_s + RECOVER_S <= t <= end_s + RECOVER_S + 3.0]
    return max(blind), max(after)


def run(row: Row, out: Path, laps: int) -> tuple[dict[str, Any], float]:
    options = RunOptions(
        scenario=SCENARIO, fast=True, controller=row.controller, out_dir=out, laps=laps, faults=row.faults
    )
    start = time.monotonic()
    app = build_app(load_config(None, list(row.overrides)), options)
    if asyncio.run(app.run()) != 0 or app.summary is None:
        raise SystemExit(f"{row.name}: the run failed")
    return app.summary, time.monotonic() - start


def _m(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--laps", type=int, default=3)
    parser.add_argument("--only", nargs="+", choices=[r.name for r in ROWS], help="these rows only")
    parser.add_argument("--out", type=Path, help="keep the runs here, one directory per row (default: discarded)")
    args = parser.parse_args(argv)
    log.configure("error")
    rows = [r for r in ROWS if args.only is None or r.name in args.only]
    print(
        "| run | completed | laps | collisions | CTE RMS m | pose RMSE m | odometry only m | yaw rate RMSE rad/s "
        "| sideslip RMSE rad | capture to command ms p50/p95 | other | wall s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp_name:
        for row in rows:
            out = (args.out or Path(tmp_name)) / row.name
            s, wall_s = run(row, out, args.laps)
            other = ""
            if row.faults:
                blind_m, after_m = blind_and_after_m(state_position_errors(out / "log.mcap"))
                other = f"error blind {blind_m:.3f} m, from {RECOVER_S:g} s after {after_m:.3f} m"
            if row.overrides == SLAM:
                result = compare_maps(last_logged_map(out).xy, load_scenario(SCENARIO).cones_xy)
                other = (
                    f"map median {1e3 * result.median_m:.1f} mm, p95 {1e3 * result.p95_m:.1f} mm, "
                    f"{result.missing} missing, {result.extra} extra"
                )
            cones = s["pipeline_latency_ms"]["cones"]
            print(
                f"| {row.label} | {'yes' if s['route_completed'] else 'no'} | {s['laps']} | {s['collisions']} | "
                f"{s['cte_rms_m']:.3f} | {_m(s['pose_rmse_m'])} | {_m(s['odometry_only_rmse_m'])} | "
                f"{_m(s['yaw_rate_rmse_radps'])} | {_m(s['sideslip_rmse_rad'])} | "
                f"{cones['p50'] if cones else '-'}/{cones['p95'] if cones else '-'} | {other} | {wall_s:.0f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
