"""``avapp --sim --vesc emulator``: the car's serial driver over a pty to an emulated VESC.

Every command and every telemetry reading crosses the pty in the firmware's
bytes; the emulator drives the simulated motor and servo.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

from avapp.app import App
from avapp.config import load_config
from avapp.drivers.vesc.driver import VescMotorController
from avapp.main import main
from avapp.platform import RunOptions
from avapp.sim.platform import SimPlatform


def _run(out: Path, vesc: str) -> tuple[dict[str, Any], App]:
    config = load_config(None, [])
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
    argv = ["--sim", "--fast", "--vesc", "emulator", "--scenario", "cone-track", "--duration", "2"]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_reason"] == "duration" and summary["messages"]["motor_telemetry"] >= 90
