"""The physics step is converged near the friction limit: halving it barely changes the run.

Cone-track at 3 m/s with pure pursuit (the speed gain doubled so that the
car reaches 3 m/s) corners at about 1 g, the tyres' friction. On the old
linear-clip tyre and stiff drive this run gave CTE RMS 0.043 m at 0.25 ms,
0.069 m at 2.5 ms and 0.156 m at 5 ms (0, 5 and 13 cone hits); the
magic-formula tyre and the implicit wheel step make the default step
converge.
"""

from __future__ import annotations

import asyncio
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from avapp.config import Config
from avapp.profiles import R2G
from avapp.sim.vehicle_model import GRAVITY_MPS2
from tests.sim.conftest import sim_app

# The controller alone, at the tyres' limit: the watchdog would cap the lateral acceleration well below it.
FAST = ("control.r2g.speed.gamma_p_per_s=12", "watchdog.enabled=false")


def run_at(tmp_path: Path, substep_s: float) -> tuple[dict[str, Any], float]:
    """Summary and peak lateral acceleration (m/s^2) of the 3 m/s run at one physics step."""
    out = tmp_path / f"h{substep_s}"
    overrides = (*FAST, f"sim.physics_substep_s={substep_s}")
    app = sim_app(out, "cone-track", overrides=overrides, controller="pursuit", top_speed_mps=3.0)
    assert asyncio.run(app.run()) == 0
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    with (out / "trajectory.csv").open() as f:
        rows = list(csv.DictReader(f))
    speed = np.array([float(r["vx_mps"]) for r in rows])
    yaw_rate = np.array([float(r["yaw_rate_radps"]) for r in rows])
    return summary, float(np.max(np.abs(speed * yaw_rate)))


def test_halving_the_default_step_changes_cte_rms_by_under_5_percent(tmp_path: Path) -> None:
    default_s = Config().sim.physics_substep_s
    full, lateral_mps2 = run_at(tmp_path, default_s)
    half, _ = run_at(tmp_path, default_s / 2)
    # Near the limit: the peak lateral acceleration is at least 90 % of mu g.
    assert lateral_mps2 >= 0.9 * R2G.tire_friction_coeff * GRAVITY_MPS2
    assert full["route_completed"] and half["route_completed"]
    assert abs(full["cte_rms_m"] - half["cte_rms_m"]) < 0.05 * half["cte_rms_m"]
    assert full["collisions"] == half["collisions"]
