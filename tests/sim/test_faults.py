"""Every injectable fault: it is injected, it shows in the run log, and it does what it says.

What the app then does about it is the safety gate's business; these tests
pin the injection itself (and the simulated VESC's command timeout).
"""

from __future__ import annotations

import asyncio
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from avapp.main import main
from avapp.runlog import read_messages
from avapp.sim.faults import FAULTS, FaultPlan, FaultWindow, parse_fault
from avapp.sim.scenario import load_scenario
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import SimWorld
from avapp.vehicle import VehicleParams
from tests.sim.conftest import sim_app

REPO = Path(__file__).resolve().parents[2]
START_S, DURATION_S = 3.0, 0.5


def _run(tmp_path: Path, *faults: str, duration_s: float = 5.0) -> list[Any]:
    app = sim_app(tmp_path, duration_s=duration_s, faults=faults)
    assert asyncio.run(app.run()) == 0
    return list(read_messages(tmp_path / "log.mcap"))


def _events(log: list[Any], kind: str) -> list[Any]:
    return [m.message for m in log if m.topic == "events" and m.message.kind == kind]


def _in_window(item: Any) -> bool:
    return bool(START_S <= item.log_time_s < START_S + DURATION_S)


@pytest.mark.parametrize("name", sorted(FAULTS))
def test_every_fault_shows_its_start_and_end_in_the_run_log(tmp_path: Path, name: str) -> None:
    log = _run(tmp_path, f"{name}@{START_S}+{DURATION_S}")
    faults = _events(log, "fault")
    assert [(e.source, e.detail.split(":")[0], e.stamp_s) for e in faults] == [
        (name, "injected", START_S),
        (name, "cleared", START_S + DURATION_S),
    ]


def test_vesc_disconnect_fails_readings_and_commands_then_recovers(tmp_path: Path) -> None:
    log = _run(tmp_path, f"vesc_disconnect@{START_S}+{DURATION_S}")
    faults = _events(log, "device_fault")
    assert {e.source for e in faults} == {"motor_telemetry", "actuation"}
    assert all("VESC link lost" in e.detail and START_S <= e.stamp_s < START_S + 0.03 for e in faults)
    assert len(_events(log, "device_recovered")) >= 2
    assert not [m for m in log if m.topic == "motor_telemetry" and _in_window(m)]


def test_vesc_garbage_is_an_operation_error_on_every_reading(tmp_path: Path) -> None:
    log = _run(tmp_path, f"vesc_garbage@{START_S}+{DURATION_S}")
    (fault,) = _events(log, "device_fault")
    assert "CRC mismatch" in fault.detail and fault.source == "motor_telemetry"
    assert not [m for m in log if m.topic == "motor_telemetry" and _in_window(m)]
    # Commands still arrive: the gate's brake commands reach the motor.
    assert not [e for e in _events(log, "device_fault") if e.source == "actuation"]


def test_telemetry_nan_reaches_the_log(tmp_path: Path) -> None:
    log = _run(tmp_path, f"telemetry_nan@{START_S}+{DURATION_S}")
    telemetry = [m.message for m in log if m.topic == "motor_telemetry"]
    inside = [t for t in telemetry if START_S <= t.stamp_s < START_S + DURATION_S]
    assert inside and all(math.isnan(t.erpm) and math.isnan(t.duty) for t in inside)
    assert all(math.isfinite(t.erpm) for t in telemetry if t.stamp_s >= START_S + DURATION_S)


def test_servo_write_failure_is_a_device_fault_and_the_servo_holds(tmp_path: Path) -> None:
    log = _run(tmp_path, f"servo_write_failure@{START_S}+{DURATION_S}")
    (fault,) = _events(log, "device_fault")
    assert fault.source == "actuation" and "servo command not acknowledged" in fault.detail
    (recovered,) = _events(log, "device_recovered")
    assert recovered.stamp_s == pytest.approx(START_S + DURATION_S)


def test_estimator_nan_and_frozen_change_the_published_state(tmp_path: Path) -> None:
    log = _run(tmp_path / "nan", f"estimator_nan@{START_S}+{DURATION_S}")
    states = [m for m in log if m.topic == "vehicle_state"]
    assert all(math.isnan(m.message.x_m) for m in states if _in_window(m))
    assert all(math.isfinite(m.message.x_m) for m in states if m.log_time_s < START_S)

    log = _run(tmp_path / "frozen", f"estimator_frozen@{START_S}+{DURATION_S}")
    inside = [m.message for m in log if m.topic == "vehicle_state" and _in_window(m)]
    assert len({(s.x_m, s.y_m, s.yaw_rad) for s in inside}) == 1  # the same pose ...
    assert [s.stamp_s for s in inside] == sorted({s.stamp_s for s in inside})  # ... with fresh stamps


def test_loop_stall_in_lockstep_stops_every_node_but_the_plant(tmp_path: Path) -> None:
    log = _run(tmp_path, f"loop_stall@{START_S}+{DURATION_S}")
    by_topic: dict[str, list[Any]] = {}
    for item in log:
        if _in_window(item):
            by_topic.setdefault(item.topic, []).append(item)
    assert set(by_topic) == {"sim_truth", "events"}  # only the plant (and the fault's own event)
    assert len(by_topic["sim_truth"]) == 50


def test_world_applies_the_vesc_command_timeout(r2g: VehicleParams) -> None:
    world = SimWorld(load_scenario("cone-track"), r2g, command_timeout_s=1.0, timeout_brake_current_a=2.0)
    world.set_motor_command(MotorMode.DUTY, 0.3)
    world.step(0.99)
    assert not world.motor_timed_out and world.commanded[1] is MotorMode.DUTY
    world.step(0.02)
    assert world.motor_timed_out and world.commanded[1:] == (MotorMode.BRAKE, 2.0)
    world.set_motor_command(MotorMode.DUTY, 0.1)  # any command re-arms it
    assert not world.motor_timed_out


@pytest.fixture
def r2g() -> VehicleParams:
    from avapp.profiles import R2G

    return R2G


def test_a_2_s_stall_in_real_time_the_car_rolls_on_until_the_vesc_timeout(tmp_path: Path) -> None:
    """The plant integrates the whole stall; the motor drives for the VESC's 1 s timeout, then coasts."""
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "avapp", "--sim", "--duration", "6", "--fault", "loop_stall@3+2", "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert result.returncode == 0, result.stderr
    truth = [m.message for m in read_messages(out / "log.mcap", topics=["sim_truth"])]
    before = max((t for t in truth if t.stamp_s < START_S), key=lambda t: t.stamp_s)
    after = min((t for t in truth if t.stamp_s >= START_S + 1.9), key=lambda t: t.stamp_s)
    assert after.stamp_s - before.stamp_s > 1.9  # the plant saw the whole stall as one interval
    moved_m = math.hypot(after.x_m - before.x_m, after.y_m - before.y_m)
    assert moved_m > 1.5  # a real car rolls on: it did not stop with the software
    # 1 s of drive, then the timeout cut the motor: the wheels lost speed (coasting on drag).
    assert after.wheel_speed_mps < 0.8 * before.wheel_speed_mps


@pytest.mark.parametrize(
    ("text", "window"),
    [
        ("vesc_disconnect", FaultWindow("vesc_disconnect", 0.0, None)),
        ("vesc_disconnect@3", FaultWindow("vesc_disconnect", 3.0, None)),
        ("loop_stall@2.5+0.2", FaultWindow("loop_stall", 2.5, 0.2)),
    ],
)
def test_fault_syntax(text: str, window: FaultWindow) -> None:
    assert parse_fault(text) == window


def test_a_plan_knows_what_holds_when() -> None:
    plan = FaultPlan([FaultWindow("telemetry_nan", 1.0, 0.5), FaultWindow("loop_stall", 2.0)])
    assert not plan.active("telemetry_nan", 0.99) and plan.active("telemetry_nan", 1.0)
    assert not plan.active("telemetry_nan", 1.5)
    assert plan.active("loop_stall", 2.4) and not plan.active("loop_stall", 2.5)  # a stall defaults to 0.5 s


@pytest.mark.parametrize(
    "argv",
    [
        ["--sim", "--fault", "warp_drive@1"],
        ["--sim", "--fault", "vesc_disconnect@soon"],
        ["--sim", "--fault", "vesc_disconnect@1+0"],
        ["--sim", "--fault", "vesc_disconnect@-1"],
        ["--fault", "vesc_disconnect"],  # the car has no injectable faults
    ],
)
def test_bad_faults_are_one_line_and_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--fast", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fault" in err


def test_list_faults(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--list-faults"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert names == list(FAULTS)


def test_a_scenario_file_can_carry_faults(tmp_path: Path) -> None:
    text = (REPO / "avapp" / "sim" / "scenarios" / "cone-track.toml").read_text(encoding="utf-8")
    path = tmp_path / "faulty.toml"
    path.write_text(text + '\n[[faults]]\nname = "vesc_garbage"\nat_s = 1.0\nduration_s = 0.2\n', encoding="utf-8")
    assert load_scenario(path).faults == (("vesc_garbage", 1.0, 0.2),)
    out = tmp_path / "run"
    assert main(["--sim", "--fast", "--scenario", str(path), "--duration", "2", "--out", str(out)]) == 0
    faults = [m.message for m in read_messages(out / "log.mcap", topics=["events"]) if m.message.kind == "fault"]
    assert [e.source for e in faults] == ["vesc_garbage", "vesc_garbage"]


def test_a_nan_estimate_stops_the_car_at_once_and_the_run_recovers(tmp_path: Path) -> None:
    """The controller keeps NaN out of its filters: once the estimate is back, the car drives on."""
    app = sim_app(tmp_path, faults=(f"estimator_nan@{START_S}+{DURATION_S}",))
    assert asyncio.run(app.run()) == 0
    log = list(read_messages(tmp_path / "log.mcap", topics=["events"]))
    stops = [m.message for m in log if m.message.kind == "gate" and "non_finite_command" in m.message.detail]
    assert stops and stops[0].stamp_s == START_S  # the brake is commanded in the fault's first tick
    assert app.summary is not None
    assert app.summary["route_completed"] and app.summary["collisions"] == 0


def test_nan_telemetry_stops_the_car_and_the_run_recovers(tmp_path: Path) -> None:
    app = sim_app(tmp_path, faults=(f"telemetry_nan@{START_S}+{DURATION_S}",))
    assert asyncio.run(app.run()) == 0
    events = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["events"])]
    stops = [e for e in events if e.kind == "gate" and "non_finite_telemetry" in e.detail]
    assert stops and stops[0].stamp_s == START_S
    assert app.summary is not None and app.summary["route_completed"] and app.summary["collisions"] == 0
