"""The closed loop recovers from control stalls like the ones a loaded event loop causes.

Three 70 ms stalls of the controller each make the safety gate brake
(stale command), then re-engage; the car must settle back on its path
instead of entering a steering limit cycle.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from avapp.runtime import Inputs, Outputs
from tests.sim.conftest import sim_app

STALLS_S = (3.4, 7.0, 10.0)
STALL_LENGTH_S = 0.07


def _run_with_stalls(tmp_path: Path, scenario: str, controller: str) -> dict[str, Any]:
    app = sim_app(tmp_path, scenario, controller=controller)
    node = app.node("controller")
    controller_step = node.step

    def stalling_controller(inputs: Inputs, now_s: float) -> Outputs | None:
        if any(t <= now_s < t + STALL_LENGTH_S for t in STALLS_S):
            return None
        result = controller_step(inputs, now_s)
        assert not hasattr(result, "__await__")
        return result

    node.step = stalling_controller  # type: ignore[method-assign]
    assert asyncio.run(app.run()) == 0
    assert app.summary is not None
    return app.summary


@pytest.mark.parametrize("controller", ["sliding", "pursuit"])
def test_cone_track_recovers_from_control_stalls(tmp_path: Path, controller: str) -> None:
    s = _run_with_stalls(tmp_path, "cone-track", controller)
    assert s["route_completed"] and s["collisions"] == 0
    assert s["gate_stops"] >= len(STALLS_S)  # each stall did make the gate brake
    assert s["cte_rms_m"] <= 0.04
    assert s["steer_saturation_share"] < 0.15


def test_town02_recovers_from_control_stalls(tmp_path: Path) -> None:
    s = _run_with_stalls(tmp_path, "town02", "sliding")
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.25
