"""``avapp hil``: the stack on the car's VESC driver, here over a pty to the VESC emulator on a stand.

The plant's driven wheel turns at the ERPM the driver reads back; the same
scenario in pure simulation is printed beside it.
"""

from __future__ import annotations

import bisect
import json
import statistics
from pathlib import Path

import pytest

from avapp.hil import wheels_up
from avapp.main import main
from avapp.profiles import R2G
from avapp.runlog import read_messages
from avapp.sim.scenario import load_scenario
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import SimWorld
from tests.sim.conftest import TRUTH_ARGS


def test_hil_against_the_emulator_completes_cone_track_and_prints_the_comparison(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["hil", "--vesc", "emulator", "--fast", "--scenario", "cone-track", *TRUTH_ARGS]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "| | hil (emulator) | pure sim |" in printed
    for row in ("route completed | yes | yes", "CTE RMS m", "lap time s", "collisions | 0 | 0", "control period p99"):
        assert row in printed
    hil = json.loads((tmp_path / "hil" / "summary.json").read_text())
    sim = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert hil["route_completed"] and sim["route_completed"] and hil["collisions"] == 0
    assert f"| CTE RMS m | {hil['cte_rms_m']:.3f} | {sim['cte_rms_m']:.3f} |" in printed
    # The same closed loop through the car's actuator path: close, not bit-identical.
    assert abs(hil["cte_rms_m"] - sim["cte_rms_m"]) < 0.1 * sim["cte_rms_m"]
    assert abs(hil["lap_time_s"] - sim["lap_time_s"]) < 0.3

    log = tmp_path / "hil" / "log.mcap"
    assert [m.message.platform for m in read_messages(log, ["run_info"])] == ["hil"]
    # The plant's wheel is the measured one: the simulated car's ERPM is the last reading's.
    readings = [(m.log_time_s, m.message.erpm) for m in read_messages(log, ["motor_telemetry"])]
    times = [t for t, _ in readings]
    gaps = []
    for m in read_messages(log, ["sim_truth"]):
        i = bisect.bisect_right(times, m.log_time_s) - 1
        if i >= 0:
            gaps.append(abs(m.message.erpm - readings[i][1]))
    assert len(gaps) > 1000 and max(erpm for _, erpm in readings) > 2500.0
    assert statistics.median(gaps) < 1.0 and sorted(gaps)[int(0.95 * len(gaps))] < 100.0


def test_the_emulated_motor_stands_with_its_wheels_off_the_ground() -> None:
    world = wheels_up(SimWorld(load_scenario("cone-track"), R2G), R2G)
    start = world.state
    world.set_motor_command(MotorMode.DUTY, 0.5)
    world.step(0.3)
    spun = world.state
    # Unloaded, the wheel runs at the duty's share of the no-load speed; the car does not move.
    assert spun.wheel_speed_mps == pytest.approx(0.5 * R2G.no_load_speed_mps, rel=0.02)
    assert (spun.x_m, spun.y_m, spun.yaw_rad) == (start.x_m, start.y_m, start.yaw_rad) and spun.vx_mps == 0.0
    world.set_motor_command(MotorMode.DUTY, 0.0)  # released: the drivetrain's drag runs it down in about 1 s
    world.step(1.0)
    assert world.state.wheel_speed_mps == pytest.approx(spun.wheel_speed_mps * 0.368, rel=0.05)
    world.set_motor_command(MotorMode.BRAKE, 6.0)  # a brake stops the light wheel, never turns it back
    speeds = []
    for _ in range(20):
        world.step(0.01)
        speeds.append(world.state.wheel_speed_mps)
    assert min(speeds) >= 0.0 and speeds[-1] == 0.0


def test_hil_on_the_car_names_a_missing_port_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = tmp_path / "ttyACM9"
    assert main(["hil", "--port", str(port), "--out", str(tmp_path / "run")]) == 2  # not without the stand
    assert "--wheels-up" in capsys.readouterr().err
    assert main(["hil", "--wheels-up", "--port", str(port), "--out", str(tmp_path / "run")]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]  # after the driver's log lines
    assert line.startswith("avapp hil: VESC on ") and "cannot open the port" in line and str(port) in line
    assert main(["hil", "--fast", "--wheels-up", "--out", str(tmp_path / "run")]) == 2  # the car's VESC: real time
    assert "--fast needs --vesc emulator" in capsys.readouterr().err
    assert main(["hil", "--wheels-up", "--fault", "vesc_disconnect@3", "--out", str(tmp_path / "run")]) == 2
    assert "the car's VESC is real" in capsys.readouterr().err
