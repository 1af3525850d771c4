"""The fault table: every fault of the simulator on a cone-track lap, and what the car does about it.

Each fault is injected at 3 s for 2 s into a ``--fast`` run (sliding mode,
truth perception and the truth estimator, realistic timing). The table
(printed with ``pytest -s``, and written to ``fault_table.md`` in the test's
directory) gives the gate's first reaction, the time from the fault to it and
to the first brake command, the time and distance to standstill, the top speed
while the fault holds (and 0.5 s after), collisions and whether the lap was completed after the fault
cleared.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from pathlib import Path

import pytest

from avapp.config import load_config
from avapp.platform import RunOptions
from avapp.runlog import read_messages
from avapp.sim.faults import FAULTS
from avapp.sim.platform import TRUTH_PERCEPTION
from avapp.sim.restart import run_restart
from tests.sim.conftest import sim_app

START_S = 3.0
DURATION_S = 2.0
STOPPED_MPS = 0.05

# Faults the car drives through on truth perception and the truth estimator:
# they act on devices this configuration does not use (cameras, the
# detector's images), or on nothing the control loop reads (the wall clock).
NO_REACTION = {"camera_dropout", "camera_frozen", "camera_black", "camera_corrupt", "wall_clock_jump", "cones_hidden"}
# Nothing of the app runs for 2 s in a loop stall (lock-step): the loop guard,
# outside the loop, brakes (avapp.safety.liveness); its brake is an event, not
# a gate command. (A lost VESC link: the gate's brake cannot reach the motor,
# but the firmware's command timeout, set to 250 ms with a 5 A brake, stops it.)
KNOWN_GAPS: set[str] = set()
# Faults that end the run (a crash, a stop signal): braked to a standstill first, then the exit code;
# a killed process (137) is braked by the VESC, and the lap is completed by the process started after it.
ENDS_RUN = {"detector_exception": 1, "gate_cancelled": 1, "stop_signal": 0, "process_kill": 137}
# A runaway controller within the devices' range is limited, not stopped: the top speed holds.
LIMITED = {"controller_runaway"}
TOP_SPEED_MPS = 1.5  # cone-track's; the watchdog holds 1.15 x it


@dataclass
class Row:
    fault: str
    exit_code: int
    reaction: str
    reaction_after_ms: float | None
    brake_after_ms: float | None
    standstill_after_s: float | None
    standstill_distance_m: float | None
    top_speed_mps: float
    collisions: int
    completed: bool


def _row(tmp_path: Path, fault: str) -> Row:
    app = sim_app(tmp_path, "cone-track", faults=(f"{fault}@{START_S}+{DURATION_S}",))
    code = asyncio.run(app.run())
    assert app.summary is not None
    log = tmp_path / "log.mcap"
    sent = [m.message for m in read_messages(log, ["actuator_command"])]
    commands = [c for c in sent if c.stamp_s >= START_S]
    truth = [m.message for m in read_messages(log, ["sim_truth"])]
    # What the gate said in the half second before the fault is the normal; a reaction is anything new.
    normal = {r for c in sent if START_S - 0.5 <= c.stamp_s < START_S for r in c.reasons}
    during = [c for c in commands if c.stamp_s < START_S + DURATION_S + 0.5]
    first = next((c for c in during if not normal.issuperset(c.reasons)), None)
    reaction_s = None if first is None else first.stamp_s
    brake = next((c for c in commands if c.brake_current_a > 0.0 and c.gate_state.value != "engaged"), None)
    reaction = ", ".join(sorted(set(first.reasons) - normal)) if first is not None else "-"
    brake_s = None if brake is None else brake.stamp_s
    guard = next(
        (m.message for m in read_messages(log, ["events"]) if m.message.source == "loop_guard"),
        None,
    )
    if guard is not None and guard.stamp_s >= START_S and (brake_s is None or guard.stamp_s < brake_s):
        brake_s, reaction = guard.stamp_s, "loop guard" + (f", then {reaction}" if first is not None else "")
        reaction_s = guard.stamp_s if reaction_s is None else min(reaction_s, guard.stamp_s)
    brake_after_ms = None if brake_s is None else round((brake_s - START_S) * 1e3, 1)
    reaction_after_ms = None if reaction_s is None else round((reaction_s - START_S) * 1e3, 1)
    standstill_after_s = standstill_distance_m = None
    start = min((t for t in truth if t.stamp_s >= START_S), key=lambda t: t.stamp_s, default=None)
    if brake_s is not None and start is not None:
        still = next((t for t in truth if t.stamp_s >= brake_s and math.hypot(t.vx_mps, t.vy_mps) < STOPPED_MPS), None)
        if still is not None:
            standstill_after_s = round(still.stamp_s - START_S, 2)
            standstill_distance_m = round(math.hypot(still.x_m - start.x_m, still.y_m - start.y_m), 3)
    top_speed_mps = max(
        (math.hypot(t.vx_mps, t.vy_mps) for t in truth if START_S <= t.stamp_s < START_S + DURATION_S + 0.5),
        default=0.0,
    )
    return Row(
        fault,
        code,
        reaction,
        reaction_after_ms,
        brake_after_ms,
        standstill_after_s,
        standstill_distance_m,
        round(top_speed_mps, 2),
        int(app.summary["collisions"]),
        bool(app.summary["route_completed"]),
    )


def _restart_row(tmp_path: Path) -> Row:
    """``process_kill``: killed at speed, no process for the fault's 2 s, then a new one (avapp.sim.restart)."""
    options = RunOptions(
        scenario="cone-track", fast=True, out_dir=tmp_path, faults=(f"process_kill@{START_S}+{DURATION_S}",)
    )
    run = asyncio.run(run_restart(load_config(None, [TRUTH_PERCEPTION]), options))
    assert run.second.summary is not None
    gap = run.gap
    braked = next((g for g in gap if g.vesc_braking), None)
    still = next((g for g in gap if g.speed_mps < STOPPED_MPS), None)
    truth = [m.message for m in read_messages(tmp_path / "log.mcap", ["sim_truth"])]
    killed = max((t for t in truth), key=lambda t: t.stamp_s)
    # The new process sends no duty before the driver has armed it.
    second = tmp_path / "restarted" / "log.mcap"
    sent = [m.message for m in read_messages(second, ["actuator_command"])]
    armed_s = min(m.message.stamp_s for m in read_messages(second, ["drive_mode"]) if m.message.armed)
    assert all(c.duty == 0.0 for c in sent if c.stamp_s < armed_s)
    brake_ms = None if braked is None else round((braked.time_s - run.kill_at_s) * 1e3, 1)
    return Row(
        "process_kill",
        run.exit_codes[0],
        f"the VESC's command timeout; the new process armed by the driver at {armed_s:.1f} s of its run",
        brake_ms,
        brake_ms,
        None if still is None else round(still.time_s - run.kill_at_s, 2),
        None if still is None else round(math.hypot(still.x_m - killed.x_m, still.y_m - killed.y_m), 3),
        round(max(g.speed_mps for g in gap), 2),
        len(run.world().collision_events),
        bool(run.second.summary["route_completed"]),
    )


def _markdown(rows: list[Row]) -> str:
    lines = [
        "| fault | exit | reaction | reaction after ms | brake after ms | standstill after s "
        "| distance to standstill m | top speed m/s | collisions | lap completed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def show(value: object) -> str:
        return "-" if value is None else str(value)

    for r in rows:
        lines.append(
            f"| `{r.fault}` | {r.exit_code} | {r.reaction} | {show(r.reaction_after_ms)} "
            f"| {show(r.brake_after_ms)} | {show(r.standstill_after_s)} | {show(r.standstill_distance_m)} "
            f"| {r.top_speed_mps} | {r.collisions} | {'yes' if r.completed else 'no'} |"
        )
    return "\n".join(lines)


def test_the_fault_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rows = [_restart_row(tmp_path / name) if name == "process_kill" else _row(tmp_path / name, name) for name in FAULTS]
    table = _markdown(rows)
    (tmp_path / "fault_table.md").write_text(table + "\n")
    with capsys.disabled():
        print("\n" + table)
    for r in rows:
        if r.fault in ENDS_RUN:
            # A crash (exit 1) or a stop signal (exit 0): braked within 100 ms, to a standstill, then the exit.
            assert r.exit_code == ENDS_RUN[r.fault] and r.collisions == 0, r
            assert r.brake_after_ms is not None and r.brake_after_ms <= 100.0, r
            assert r.standstill_after_s is not None and r.standstill_after_s <= 1.0, r  # from 1.5 m/s
            assert r.completed == (r.fault == "process_kill"), r
            continue
        assert r.exit_code == 0, r
        if r.fault in LIMITED:
            assert r.reaction_after_ms is not None and r.reaction_after_ms <= 100.0, r
            assert r.top_speed_mps <= 1.15 * TOP_SPEED_MPS + 0.05, r
            assert r.collisions == 0 and r.completed, r
            continue
        if r.fault in NO_REACTION:
            assert r.collisions == 0 and r.completed, r
            continue
        if r.fault in KNOWN_GAPS:
            assert r.brake_after_ms is not None and r.completed, r  # braked at last, and drove on
            continue
        # Every other fault: the brake within 100 ms of sim time, no collision, the lap completed.
        assert r.brake_after_ms is not None and r.brake_after_ms <= 100.0, r
        assert r.collisions == 0 and r.completed, r


def test_a_lost_vesc_link_stops_the_car_without_a_collision(tmp_path: Path) -> None:
    """With the firmware's own defaults (1 s, coasting) it did not: 3 m with the steering stuck, 2 cone hits."""
    row = _row(tmp_path, "vesc_disconnect")
    assert row.collisions == 0 and row.completed
    assert row.standstill_distance_m is not None and row.standstill_distance_m < 1.0


def test_a_stalled_loop_brakes_within_100_ms(tmp_path: Path) -> None:
    """Before the loop guard: 2 s to the brake (after the stall), 2 cone hits."""
    row = _row(tmp_path, "loop_stall")
    assert row.brake_after_ms is not None and row.brake_after_ms <= 100.0 and row.collisions == 0
