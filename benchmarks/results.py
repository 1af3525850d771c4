"""The README's results tables: every scenario with each lateral law, seed 0, default config.

    python -m benchmarks.results > /tmp/results.md

Runs ``avapp --sim --fast`` in-process for each row and prints Markdown
tables of the summaries (the runs go to a temporary directory):

1. the courses with each law, on the default sensing (``realistic``: every
   sensor late by its latency, the controller predicting over it);
2. the state delayed by 50 ms and 150 ms (the truth estimator's latency),
   with the latency compensation on (the default) and off;
3. driving on the cone EKF (``sim.estimator = "ekf"``) instead of the truth.
"""

from __future__ import annotations

import asyncio
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from avapp import log
from avapp.app import build_app
from avapp.config import load_config
from avapp.platform import RunOptions
from avapp.sim.platform import TRUTH_PERCEPTION


@dataclass(frozen=True)
class Row:
    scenario: str
    controller: str
    label: str
    overrides: tuple[str, ...] = ()
    laps: int = 1


COURSES = (
    Row("town02", "sliding", "sliding (kinematic ff, default)"),
    Row("town02", "sliding", "sliding (study ff, as written)", ("control.model3.sliding.feedforward=study",)),
    Row("town02", "pursuit", "pure pursuit"),
    Row("cone-track", "sliding", "sliding (kinematic ff, default)"),
    Row("cone-track", "sliding", "sliding (study ff)", ("control.r2g.sliding.feedforward=study",)),
    Row("cone-track", "pursuit", "pure pursuit"),
    Row("slalom", "sliding", "sliding (kinematic ff, default)"),
    Row("slalom", "sliding", "sliding (study ff)", ("control.r2g.sliding.feedforward=study",)),
    Row("slalom", "pursuit", "pure pursuit"),
)

DELAYS = tuple(
    Row(
        scenario,
        controller,
        f"{controller}, state {round(delay_s * 1e3)} ms late, {'predicted' if predicted else 'not compensated'}",
        (f"sim.timing.state_latency_s={delay_s}", f"prediction.enabled={'true' if predicted else 'false'}"),
    )
    for scenario in ("cone-track", "town02")
    for delay_s in (0.05, 0.15)
    for controller in ("sliding", "pursuit")
    for predicted in (True, False)
)

LOCALIZATION = (
    Row("cone-track", "sliding", "sliding on the EKF, 3 laps", ('sim.estimator="ekf"',), laps=3),
    Row("cone-track", "pursuit", "pursuit on the EKF, 3 laps", ('sim.estimator="ekf"',), laps=3),
    Row(
        "cone-track",
        "sliding",
        "sliding on the EKF, cones 100 ms later",
        ('sim.estimator="ekf"', "sim.timing.cones_latency_s=0.18"),
    ),
    Row("town02", "sliding", "sliding on the EKF (no cones: odometry only)", ('sim.estimator="ekf"',)),
)


def run(row: Row, out: Path) -> dict[str, Any]:
    options = RunOptions(scenario=row.scenario, fast=True, controller=row.controller, out_dir=out, laps=row.laps)
    app = build_app(load_config(None, [TRUTH_PERCEPTION, *row.overrides]), options)
    if asyncio.run(app.run()) != 0 or app.summary is None:
        raise SystemExit(f"{row.scenario} {row.label}: the run failed")
    return app.summary


def _yes(value: bool) -> str:
    return "yes" if value else "no"


def _lap(s: dict[str, Any]) -> str:
    return f"{s['lap_time_s']:.1f}" if s["lap_time_s"] is not None else "-"


def _m(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def course_table(rows: tuple[Row, ...], tmp: Path) -> None:
    print(
        "| scenario | controller | success | completed | lap s | CTE RMS m | CTE max m | margin m "
        "| collisions | min clearance m | steer saturated |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for i, row in enumerate(rows):
        s = run(row, tmp / f"c{i}")
        print(
            f"| {row.scenario} | {row.label} | {_yes(s['success'])} | {_yes(s['route_completed'])} | {_lap(s)} | "
            f"{s['cte_rms_m']:.3f} | {s['cte_max_m']:.3f} | {s['course_margin_m']} | {s['collisions']} | "
            f"{s['min_clearance_m']:.3f} | {100 * s['steer_saturation_share']:.1f} % |"
        )


def localization_table(rows: tuple[Row, ...], tmp: Path) -> None:
    print(
        "| scenario | run | success | laps | CTE RMS m | collisions | pose RMSE m | odometry only m "
        "| yaw rate RMSE rad/s | sideslip RMSE rad | cones capture to command ms (p50) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for i, row in enumerate(rows):
        s = run(row, tmp / f"l{i}")
        cones = s["pipeline_latency_ms"]["cones"]
        print(
            f"| {row.scenario} | {row.label} | {_yes(s['success'])} | {s['laps']} | {s['cte_rms_m']:.3f} | "
            f"{s['collisions']} | {_m(s['pose_rmse_m'])} | {_m(s['odometry_only_rmse_m'])} | "
            f"{_m(s['yaw_rate_rmse_radps'])} | {_m(s['sideslip_rmse_rad'])} | "
            f"{cones['p50'] if cones else '-'} |"
        )


def main() -> None:
    log.configure("error")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        print("Courses, default sensing (realistic latencies, predicted):\n")
        course_table(COURSES, tmp)
        print("\nState delays, truth estimator (the study's pipeline is about 150 ms):\n")
        course_table(DELAYS, tmp)
        print("\nOn the cone EKF (truth perception's cones, 80 ms late by default):\n")
        localization_table(LOCALIZATION, tmp)


if __name__ == "__main__":
    main()
