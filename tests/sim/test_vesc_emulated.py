"""``avapp --sim --vesc emulator``: the car's serial driver over a pty to an emulated VESC.

Every command and every telemetry reading crosses the pty in the firmware's
bytes; the emulator drives the simulated motor and servo.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest

from avapp.app import App
from avapp.config import load_config
from avapp.drivers.vesc.driver import VescMotorController
from avapp.main import main
from avapp.platform import RunOptions
from avapp.runlog import read_messages
from avapp.sim.platform import TRUTH_PERCEPTION, SimPlatform
from tests.sim.conftest import TRUTH_ARGS


def _run(out: Path, vesc: str) -> tuple[dict[str, Any], App]:
    config = load_config(None, [TRUTH_PERCEPTION])
    options = RunOptions(scenario="cone-track", out_dir=out, fast=True, vesc=vesc)
    app = App(config, options, SimPlatform(config, options))
    assert asyncio.run(app.run()) == 0
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return summary, app


def test_cone_track_through_the_emulated_vesc_completes_as_the_plain_sim(tmp_path: Path) -> None:
    plain, _ = _run(tmp_path / "plain", "sim")
    emulated, app = _run(tmp_path / "emulated", "emulator")
    assert isinstance(app.devices.motor, VescMotorController)
    # The app closed the devices and then the link and the emulator.
    assert app.devices.motor.link.closed and app.devices.motor.values is not None
    assert plain["route_completed"] and emulated["route_completed"]
    assert emulated["collisions"] == plain["collisions"] == 0
    # The same closed loop: a command reaches the world a little later over the pty than
    # in the plain sim (asynchronously to the lock-step clock), so not bit-identical.
    assert abs(emulated["cte_rms_m"] - plain["cte_rms_m"]) < 0.1 * plain["cte_rms_m"]
    assert abs(emulated["duration_s"] - plain["duration_s"]) < 0.2


def test_the_command_line_option(tmp_path: Path) -> None:
    argv = ["--sim", "--fast", *TRUTH_ARGS, "--vesc", "emulator", "--scenario", "cone-track", "--duration", "2"]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_reason"] == "duration" and summary["messages"]["motor_telemetry"] >= 90


def _unplugged_run(out: Path, *overrides: str) -> tuple[dict[str, Any], list[tuple[float, str, str]], list[Any]]:
    """cone-track through the emulated VESC, its pty pulled at 3 s and put back at 4 s: summary, events, truth."""
    config = load_config(None, [TRUTH_PERCEPTION, *overrides])
    options = RunOptions(
        scenario="cone-track", out_dir=out, fast=True, vesc="emulator", duration_s=12.0, faults=("vesc_disconnect@3+1",)
    )
    app = App(config, options, SimPlatform(config, options))
    assert asyncio.run(app.run()) == 0
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    assert isinstance(app.devices.motor, VescMotorController) and app.devices.motor.link.reconnects == 1
    events = [
        (m.log_time_s, m.message.kind, m.message.detail)
        for m in read_messages(out / "log.mcap", ["events"])
        if m.message.kind in ("gate", "mode", "fault")
    ]
    truth = [m.message for m in read_messages(out / "log.mcap", ["sim_truth"])]
    return summary, events, truth


def test_unplugged_mid_drive_the_car_stops_and_drives_on_once_re_armed(tmp_path: Path) -> None:
    """The USB cable out for 1 s at full speed, over the real pty: the car stops; reconnected, it drives on."""
    summary, events, truth = _unplugged_run(tmp_path)
    assert max(t.vx_mps for t in truth if 2.5 <= t.stamp_s < 3.0) > 1.2
    # Stopped within 0.7 s of the loss (the gate's brake cannot reach the motor: the VESC's timeout brakes).
    assert max(abs(t.vx_mps) for t in truth if 3.7 <= t.stamp_s < 4.0) < 0.05
    assert any(kind == "gate" and detail.startswith("stopping: motor_write_fault") for _, kind, detail in events)
    engaged_again = [t for t, kind, detail in events if kind == "gate" and detail == "engaged" and t > 4.0]
    assert engaged_again and max(t.vx_mps for t in truth if t.stamp_s > engaged_again[0]) > 1.2
    assert summary["collisions"] == 0


def test_after_a_reconnect_the_car_stays_stopped_until_the_driver_re_arms(tmp_path: Path) -> None:
    # The scripted driver does not press arm again within the run.
    summary, events, truth = _unplugged_run(tmp_path, "sim.driver_rearm_s=1000")
    assert any(kind == "mode" and detail.startswith("disarmed") and t >= 3.0 for t, kind, detail in events)
    assert not any(kind == "gate" and detail.startswith("engaged") and t > 3.0 for t, kind, detail in events)
    assert max(abs(t.vx_mps) for t in truth if t.stamp_s >= 3.7) < 0.05
    assert summary["exit_reason"] == "duration"


@pytest.mark.parametrize(
    ("fault", "reasons"),
    [
        ("vesc_low_battery", {"motor_fault", "low_battery"}),
        ("vesc_over_temperature", {"motor_fault", "over_temperature"}),
    ],
)
def test_a_low_battery_or_a_hot_vesc_stops_the_car_for_good(tmp_path: Path, fault: str, reasons: set[str]) -> None:
    """The emulator reports the low pack or the hot controller; the driver flags it after 10 polls (0.2 s)."""
    config = load_config(None, [TRUTH_PERCEPTION])
    options = RunOptions(
        scenario="cone-track", out_dir=tmp_path, fast=True, vesc="emulator", duration_s=6.0, faults=(f"{fault}@3",)
    )
    assert asyncio.run(App(config, options, SimPlatform(config, options)).run()) == 0
    log = tmp_path / "log.mcap"
    stops = [
        (m.log_time_s, m.message.detail)
        for m in read_messages(log, ["events"])
        if m.message.kind == "gate" and m.message.detail.startswith("stopping") and m.log_time_s >= 3.0
    ]
    assert stops and 3.15 <= stops[0][0] <= 3.3
    assert reasons & set(stops[0][1].partition(": ")[2].split(", "))
    truth = [m.message for m in read_messages(log, ["sim_truth"])]
    assert max(t.vx_mps for t in truth if 2.5 <= t.stamp_s < 3.0) > 1.2
    assert max(abs(t.vx_mps) for t in truth if t.stamp_s >= 4.5) < 0.05  # stopped, and it stays so


def test_the_limit_faults_need_the_emulator(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--sim", "--fast", "--fault", "vesc_low_battery@3", "--duration", "1", "--out", str(tmp_path)]
    assert main(argv) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line == "avapp: --fault vesc_low_battery: acted out by the VESC emulator only; add --vesc emulator"
