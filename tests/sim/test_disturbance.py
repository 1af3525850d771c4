"""The closed loop recovers from control stalls like the ones a loaded event loop causes.

Three 70 ms stalls of the controller each make the safety gate brake
(stale command), then re-engage; the car must settle back on its path
instead of entering a steering limit cycle.
"""

from __future__ import annotations

import asyncio

import pytest

from avapp.config import load_config
from avapp.main import RunOptions, SimApp

STALLS_S = (3.4, 7.0, 10.0)
STALL_LENGTH_S = 0.07


def _run_with_stalls(scenario: str, controller: str) -> dict[str, float]:
    app = SimApp(load_config(), RunOptions(scenario=scenario, fast=True, controller=controller))
    controller_step = app._controller

    def stalling_controller(now_s: float) -> None:
        if not any(t <= now_s < t + STALL_LENGTH_S for t in STALLS_S):
            controller_step(now_s)

    app._controller = stalling_controller  # type: ignore[method-assign]
    assert asyncio.run(app.run()) == 0
    return app.summary(1.0)


@pytest.mark.parametrize("controller", ["sliding", "pursuit"])
def test_cone_track_recovers_from_control_stalls(controller: str) -> None:
    s = _run_with_stalls("cone-track", controller)
    assert s["route_completed"] and s["collisions"] == 0
    assert s["gate_stops"] >= len(STALLS_S)  # each stall did make the gate brake
    assert s["cte_rms_m"] <= 0.04
    assert s["steer_saturation_share"] < 0.15


def test_town02_recovers_from_control_stalls() -> None:
    s = _run_with_stalls("town02", "sliding")
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.25
