"""The README's results table: every scenario with each lateral law, seed 0, default config.

    python -m benchmarks.results > /tmp/results.md

Runs ``avapp --sim --fast`` in-process for each row and prints a Markdown table
of the summaries (the runs go to a temporary directory).
"""

from __future__ import annotations

import asyncio
import tempfile
from pathlib import Path
from typing import Any

from avapp import log
from avapp.app import build_app
from avapp.config import load_config
from avapp.platform import RunOptions

ROWS = (
    ("town02", "sliding", "sliding (kinematic ff, default)", ()),
    ("town02", "sliding", "sliding (study ff, as written)", ("control.model3.sliding.feedforward=study",)),
    ("town02", "pursuit", "pure pursuit", ()),
    ("cone-track", "sliding", "sliding (kinematic ff, default)", ()),
    ("cone-track", "sliding", "sliding (study ff)", ("control.r2g.sliding.feedforward=study",)),
    ("cone-track", "pursuit", "pure pursuit", ()),
    ("slalom", "sliding", "sliding (kinematic ff, default)", ()),
    ("slalom", "sliding", "sliding (study ff)", ("control.r2g.sliding.feedforward=study",)),
    ("slalom", "pursuit", "pure pursuit", ()),
)


def run(scenario: str, controller: str, overrides: tuple[str, ...], out: Path) -> dict[str, Any]:
    app = build_app(
        load_config(None, list(overrides)), RunOptions(scenario=scenario, fast=True, controller=controller, out_dir=out)
    )
    if asyncio.run(app.run()) != 0 or app.summary is None:
        raise SystemExit(f"{scenario} {controller}: the run failed")
    return app.summary


def main() -> None:
    log.configure("error")
    print(
        "| scenario | controller | success | completed | lap s | CTE RMS m | CTE max m | margin m "
        "| collisions | min clearance m | steer saturated |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for i, (scenario, controller, label, overrides) in enumerate(ROWS):
            s = run(scenario, controller, overrides, Path(tmp) / str(i))
            lap = f"{s['lap_time_s']:.1f}" if s["lap_time_s"] is not None else "-"
            print(
                f"| {scenario} | {label} | {'yes' if s['success'] else 'no'} | "
                f"{'yes' if s['route_completed'] else 'no'} | {lap} | {s['cte_rms_m']:.3f} | "
                f"{s['cte_max_m']:.3f} | {s['course_margin_m']} | {s['collisions']} | "
                f"{s['min_clearance_m']:.3f} | {100 * s['steer_saturation_share']:.1f} % |"
            )


if __name__ == "__main__":
    main()
