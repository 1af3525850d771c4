"""The whole app boots on sim drivers and behaves at its edges: duration, crash, signals."""

from __future__ import annotations

import asyncio
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from avapp import log
from avapp.config import load_config
from avapp.errors import DriverTimeoutError
from avapp.main import RunOptions, SimApp, main
from avapp.messages import MotorTelemetry
from avapp.sim.vehicle_model import MotorMode

REPO = Path(__file__).resolve().parents[2]


def test_boot_for_n_ticks_drives_and_records(tmp_path: Path) -> None:
    code = main(["--sim", "--fast", "--scenario", "cone-track", "--duration", "2", "--out", str(tmp_path)])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_reason"] == "duration" and not summary["route_completed"]
    with open(tmp_path / "trajectory.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 201  # 100 Hz for 2 s, both ends included
    assert rows[-1]["gate_state"] == "engaged"
    assert float(rows[-1]["progress_m"]) > 1.0  # it drove along the route
    assert summary["control_period_ms"]["p50"] == pytest.approx(10.0)
    assert summary["collisions"] == 0


def test_crashed_task_stops_safely_and_exits_1(tmp_path: Path) -> None:
    app = SimApp(load_config(), RunOptions(scenario="cone-track", fast=True, duration_s=5.0, out_dir=tmp_path))
    ticks = 0

    def failing_perception(now_s: float) -> None:
        nonlocal ticks
        ticks += 1
        if now_s > 1.0:
            raise RuntimeError("camera pipeline exploded")

    app._perception = failing_perception  # type: ignore[method-assign]
    assert asyncio.run(app.run()) == 1
    assert app.exit_reason == "error"
    # Safe stop: the last motor command is zero duty, the steering is centred.
    assert app.world.commanded == (0.0, MotorMode.DUTY, 0.0)
    assert json.loads((tmp_path / "summary.json").read_text())["exit_reason"] == "error"


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_with_zero_commands_and_exit_0(tmp_path: Path, signum: int) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "avapp", "--sim", "--scenario", "cone-track", "--out", str(tmp_path)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    deadline = time.monotonic() + 20
    assert proc.stderr is not None
    for line in proc.stderr:  # wait until it drives
        if '"engaged"' in line or time.monotonic() > deadline:
            break
    time.sleep(0.5)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    logs = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    stopped = [entry for entry in logs if entry["event"] == "stopped"]
    assert len(stopped) == 1 and stopped[0]["reason"] == "signal"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_reason"] == "signal"
    # Real time: the control period is measured from the clock (no timing bound
    # is asserted: that is the jitter benchmark's job).
    period = summary["control_period_ms"]
    assert 0.0 < period["p50"] <= period["p99"] <= period["max"]


def test_list_scenarios(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--list-scenarios"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert {"town02", "cone-track", "slalom"} <= set(names)


def test_without_sim_explains_itself(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--sim" in err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--seed", "-1"], "--seed"),
        (["--duration", "0"], "--duration"),
        (["--out", "/proc/avapp-cannot-write-here"], "--out"),
        (["--controller", "sliding", "--set", "app.controller=mpc"], "app.controller"),
    ],
)
def test_bad_options_exit_2_with_one_line(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--sim", "--fast", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_motor_timeouts_stop_the_car_then_it_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A device that stops answering is a safety event, not a crash."""
    log.configure("info", json=True)
    app = SimApp(load_config(), RunOptions(scenario="cone-track", fast=True, out_dir=tmp_path))
    read = app.motor.read_telemetry

    async def flaky_read() -> MotorTelemetry:
        if 3.0 <= app.world.time_s < 3.5:
            raise DriverTimeoutError("no COMM_GET_VALUES reply within 20 ms")
        return await read()

    app.motor.read_telemetry = flaky_read  # type: ignore[method-assign]
    assert asyncio.run(app.run()) == 0
    summary = app.summary(1.0)
    assert summary["route_completed"] and summary["collisions"] == 0
    assert summary["gate_stops"] == 1
    logs = [json.loads(line) for line in capsys.readouterr().err.splitlines() if line.startswith("{")]
    faults = [entry for entry in logs if entry["event"] == "device fault"]
    recoveries = [entry for entry in logs if entry["event"] == "device recovered"]
    assert len(faults) == 1 and "DriverTimeoutError" in faults[0]["error"]
    assert len(recoveries) == 1 and recoveries[0]["t_s"] >= 3.5
    stops = [e for e in logs if e["event"] == "gate" and "telemetry_stale" in e["reasons"]]
    assert stops, "the gate stopped the car on stale telemetry"
