"""How the safety gate reacts to the simulator's faults: the brake within one tick, no collision, recovery.

Each fault of the findings that the foundation's gate let through, on a
--fast cone-track run with the fault from 3 s for 2 s.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from avapp.runlog import read_messages
from tests.sim.conftest import sim_app

START_S = 3.0
DURATION_S = 2.0


def _run(tmp_path: Path, fault: str) -> tuple[dict[str, object], list[object]]:
    app = sim_app(tmp_path, "cone-track", faults=(f"{fault}@{START_S}+{DURATION_S}",))
    assert asyncio.run(app.run()) == 0
    assert app.summary is not None
    commands = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["actuator_command"])]
    return app.summary, commands


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        ("servo_write_failure", "servo_fault"),
        ("estimator_frozen", "state_frozen"),
        ("estimator_nan", "non_finite_command"),
        ("telemetry_nan", "non_finite_telemetry"),
    ],
)
def test_the_gate_brakes_on_the_fault_and_the_car_drives_on_after_it(tmp_path: Path, fault: str, reason: str) -> None:
    summary, commands = _run(tmp_path, fault)
    stops = [c for c in commands if reason in c.reasons]  # type: ignore[attr-defined]
    assert stops, f"{fault}: the gate never said {reason}"
    first = stops[0]
    # The brake is commanded within 100 ms of sim time (a frozen estimate is told
    # within two thirds of the gate's 120 ms plausibility window).
    assert START_S <= first.stamp_s <= START_S + 0.1  # type: ignore[attr-defined]
    assert first.brake_current_a > 0.0 and first.duty == 0.0  # type: ignore[attr-defined]
    # No collision, and the run goes on to complete the route once the fault clears.
    assert summary["collisions"] == 0 and summary["route_completed"]
