"""The whole app boots on the simulator and behaves at its edges: duration, crashes, signals, hung devices."""

from __future__ import annotations

import asyncio
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from avapp import log
from avapp.errors import DriverTimeoutError
from avapp.main import main
from avapp.messages import GateState, MotorTelemetry
from avapp.runlog import read_messages, topic_counts
from avapp.runtime import Inputs, Node, Outputs, Rate, StopRun
from avapp.sim.vehicle_model import MotorMode
from avapp.topics import ALL_TOPICS, CONTROL_COMMAND, TopicSpec
from tests.sim.conftest import TRUTH_ARGS, sim_app, world_of

# Run alone, after the parallel part of the suite (make test): real-time runs, signals, stalls.
pytestmark = pytest.mark.realtime

REPO = Path(__file__).resolve().parents[2]


def _json_logs(err: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in err.splitlines() if line.startswith("{")]


def _start(out: Path, *extra: str) -> subprocess.Popen[str]:
    """The app on the simulator in real time, in a child process; returns once it drives."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "avapp", "--sim", "--scenario", "cone-track", *TRUTH_ARGS, "--out", str(out), *extra],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    deadline = time.monotonic() + 30
    assert proc.stderr is not None
    for line in proc.stderr:  # wait until it drives
        if '"engaged"' in line or time.monotonic() > deadline:
            break
    return proc


def test_boot_for_n_ticks_drives_and_records(tmp_path: Path) -> None:
    code = main(["--sim", "--fast", "--scenario", "cone-track", "--duration", "2", "--out", str(tmp_path)])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_reason"] == "duration" and not summary["route_completed"] and not summary["success"]
    with open(tmp_path / "trajectory.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 201  # 100 Hz for 2 s, both ends included
    assert rows[-1]["gate_state"] == "engaged"
    assert float(rows[-1]["progress_m"]) > 1.0  # it drove along the route
    assert summary["control_period_ms"]["p50"] == pytest.approx(10.0)
    assert summary["collisions"] == 0
    assert not (tmp_path / "IN_PROGRESS").exists()


def test_run_log_holds_every_message_at_the_declared_rates(tmp_path: Path) -> None:
    duration_s = 3.0
    # Ideal sensing: a late sensor's first message comes its latency after the
    # start (tests/sim/test_latency.py checks those times).
    argv = ["--sim", "--fast", *TRUTH_ARGS, "--duration", str(duration_s), "--set", 'sim.timing.profile="ideal"']
    assert main([*argv, "--out", str(tmp_path)]) == 0
    counts = topic_counts(tmp_path / "log.mcap")
    periodic = [spec for spec in ALL_TOPICS if spec.rate_hz is not None] + [_sim_truth()]
    for spec in periodic:
        assert spec.rate_hz is not None
        # Ticks at 0, 1/rate, ... up to the duration, both ends included.
        assert counts[spec.name] == math.floor(duration_s * spec.rate_hz + 1e-9) + 1, spec.name
    assert counts["run_info"] == 1 and counts["route"] == 1 and counts["sim_scene"] == 1
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["messages"] == dict(sorted(counts.items()))
    # The log reads back as typed messages; the commands are the ones that were sent.
    commands = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["control_command"])]
    assert len(commands) == counts["control_command"] and all(c.controller == "sliding" for c in commands)


def _sim_truth() -> TopicSpec[Any]:
    from avapp.sim.topics import SIM_TRUTH

    return SIM_TRUTH


def test_report_redoes_the_outputs_from_the_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--sim", "--fast", *TRUTH_ARGS, "--duration", "2", "--out", str(tmp_path)]) == 0
    before = {name: (tmp_path / name).read_bytes() for name in ("summary.json", "trajectory.csv", "trajectory.png")}
    for name in before:
        (tmp_path / name).unlink()
    assert main(["report", str(tmp_path)]) == 0
    assert "duration" in capsys.readouterr().out
    for name, content in before.items():
        if name == "summary.json":  # same figures; only the file was rewritten
            assert json.loads((tmp_path / name).read_text()) == json.loads(content)
        else:
            assert (tmp_path / name).read_bytes() == content, name


def test_report_of_a_missing_run_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "log.mcap" in err


class _Exploding(Node):
    name = "exploding"
    trigger = Rate(15.0)

    def __init__(self, error: BaseException) -> None:
        self.error = error

    def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        if now_s > 1.0:
            raise self.error
        return None


@pytest.mark.parametrize(
    ("error", "cause"),
    [(RuntimeError("camera pipeline exploded"), "RuntimeError"), (asyncio.CancelledError(), "cancelled")],
)
def test_a_node_that_crashes_or_is_cancelled_stops_safely_and_exits_1(
    tmp_path: Path, error: BaseException, cause: str, capsys: pytest.CaptureFixture[str]
) -> None:
    log.configure("info", json=True)
    app = sim_app(tmp_path, duration_s=5.0)
    app.add_node(_Exploding(error))
    assert asyncio.run(app.run()) == 1
    assert app.exit_reason == "error"
    # Safe stop: braked to a standstill first (the crash was at 1.07 s), then zero duty, steering centred.
    assert world_of(app).commanded == (0.0, MotorMode.DUTY, 0.0)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_reason"] == "error" and 1.07 < summary["duration_s"] < 1.07 + 1.0
    sent = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["actuator_command"])]
    assert any(c.brake_current_a > 0.0 and c.stamp_s > 1.07 for c in sent)
    assert sent[-1].gate_state is GateState.STOPPED
    truth = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["sim_truth"])]
    assert abs(truth[-1].vx_mps) < 0.05
    crashes = [e for e in _json_logs(capsys.readouterr().err) if e["event"] == "crash"]
    assert len(crashes) == 1 and crashes[0]["source"] == "exploding" and cause in crashes[0]["detail"]
    events = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["events"])]
    assert any(e.kind == "crash" and cause in e.detail for e in events)


class _Signal(Node):
    """Ends the run at ``at_s`` the way a stop signal does."""

    name = "signal"
    trigger = Rate(100.0)

    def __init__(self, at_s: float) -> None:
        self.at_s = at_s
        self.sent = False

    def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        if now_s >= self.at_s and not self.sent:  # once: a second signal stops at once
            self.sent = True
            raise StopRun("signal")
        return None


def test_a_stop_signal_at_speed_brakes_to_a_standstill_with_the_steering_held(tmp_path: Path) -> None:
    """Before: zero duty and centred steering at once, the car rolled on (10 m at 4.95 m/s on town02)."""
    app = sim_app(tmp_path, "cone-track", duration_s=20.0)
    app.add_node(_Signal(4.0))  # in the first curve, at 1.5 m/s
    assert asyncio.run(app.run()) == 0
    assert app.exit_reason == "signal"
    sent = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["actuator_command"])]
    # The signal comes at the end of the 4 s instant: the gate's command of that instant is the last one driven.
    before = [c for c in sent if c.stamp_s <= 4.0]
    after = [c for c in sent if c.stamp_s > 4.0]
    assert after and all(c.brake_current_a > 0.0 and "shutdown" in c.reasons for c in after)
    held_rad = before[-1].steer_angle_rad
    assert held_rad > 0.1 and all(c.steer_angle_rad == held_rad for c in after)  # the curve's steering, held
    truth = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["sim_truth"])]
    at_stop = next(t for t in truth if t.stamp_s >= 4.0)
    assert math.hypot(at_stop.vx_mps, at_stop.vy_mps) > 1.0
    assert math.hypot(truth[-1].vx_mps, truth[-1].vy_mps) < 0.05  # standing still at the end
    assert truth[-1].stamp_s - 4.0 < 1.0
    assert math.hypot(truth[-1].x_m - at_stop.x_m, truth[-1].y_m - at_stop.y_m) < 0.5
    # Then released: zero duty, the steering centred.
    assert world_of(app).commanded == (0.0, MotorMode.DUTY, 0.0)


def test_a_node_added_through_the_public_api_runs_and_is_logged(tmp_path: Path) -> None:
    """A new node and its topic: declared, handed to the app, nothing else edited."""
    from dataclasses import dataclass

    @dataclass(frozen=True, slots=True)
    class Odometer:
        stamp_s: float
        distance_m: float

    odometer_topic = TopicSpec("odometer", Odometer, 10.0, "odometer", "distance along the route")

    class OdometerNode(Node):
        name = "odometer"
        inputs = (CONTROL_COMMAND,)
        outputs = (odometer_topic,)
        trigger = Rate(10.0)

        def step(self, inputs: Inputs, now_s: float) -> Outputs:
            command = inputs.latest(CONTROL_COMMAND)
            return {odometer_topic: Odometer(now_s, command.path_progress_m if command else 0.0)}

    app = sim_app(tmp_path, duration_s=2.0)
    app.add_node(OdometerNode(), topics=(odometer_topic,))
    assert [n.name for n in app.nodes].index("odometer") > [n.name for n in app.nodes].index("controller")
    assert asyncio.run(app.run()) == 0
    assert topic_counts(tmp_path / "log.mcap")["odometer"] == 21
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["messages"]["odometer"] == 21


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT])
def test_stop_signals_stop_with_zero_commands_and_exit_0(tmp_path: Path, signum: int) -> None:
    proc = _start(tmp_path)
    time.sleep(0.5)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    stops = [e for e in _json_logs(err) if e["event"] == "stop"]
    assert len(stops) == 1 and stops[0]["detail"] == "signal"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_reason"] == "signal"
    for name in ("trajectory.csv", "trajectory.png", "log.mcap"):
        assert (tmp_path / name).stat().st_size > 0
    assert not (tmp_path / "IN_PROGRESS").exists()
    # Real time: the control period is measured from the clock (no timing bound
    # is asserted: that is the jitter benchmark's job).
    period = summary["control_period_ms"]
    assert 0.0 < period["p50"] <= period["p99"] <= period["max"]


def test_two_sigterms_1_ms_apart_still_give_complete_outputs(tmp_path: Path) -> None:
    proc = _start(tmp_path)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.001)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_reason"] == "signal"
    with open(tmp_path / "trajectory.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) > 50
    assert not (tmp_path / "IN_PROGRESS").exists()


def test_kill_9_leaves_a_log_that_report_turns_into_a_summary(tmp_path: Path) -> None:
    proc = _start(tmp_path)
    time.sleep(2.5)  # past at least two log flushes (every second)
    proc.kill()
    proc.communicate(timeout=30)
    assert (tmp_path / "IN_PROGRESS").exists() and not (tmp_path / "summary.json").exists()
    assert main(["report", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["exit_reason"] == "killed"
    assert summary["duration_s"] > 1.0 and summary["messages"]["sim_truth"] > 100
    with open(tmp_path / "trajectory.csv") as handle:
        assert len(list(csv.DictReader(handle))) == summary["messages"]["sim_truth"]
    assert not (tmp_path / "IN_PROGRESS").exists()


def test_list_scenarios(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--list-scenarios"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert {"town02", "cone-track", "slalom"} <= set(names)


def test_the_car_without_its_drivers_names_the_missing_device(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--set", "drivers.motor=stepper"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "drivers.motor" in err and "stepper" in err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--seed", "-1"], "--seed"),
        (["--seed", "abc"], "--seed"),
        (["--duration", "0"], "--duration"),
        (["--duration", "soon"], "--duration"),
        (["--controller", "mpc"], "--controller"),
        (["--start", "1,2"], "--start"),
        (["--out", "/proc/avapp-cannot-write-here"], "--out"),
        (["--controller", "sliding", "--set", "app.controller=mpc"], "app.controller"),
        (["--set", "app.vehicle"], "--set"),
    ],
)
def test_bad_options_exit_2_with_one_line(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--sim", "--fast", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_read_only_out_fails_before_the_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o500)
    if os.access(out, os.W_OK):  # root writes anywhere: make the path a file's child instead
        out = tmp_path / "file"
        out.write_text("x")
    started = time.monotonic()
    assert main(["--sim", "--fast", "--scenario", "town02", "--out", str(out / "run")]) == 2
    assert time.monotonic() - started < 5.0  # refused at start, not after a 65 s run
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--out" in err


def test_motor_timeouts_stop_the_car_then_it_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A device that stops answering is a safety event, not a crash."""
    log.configure("info", json=True)
    app = sim_app(tmp_path)
    world = world_of(app)
    read = app.devices.motor.read_telemetry

    async def flaky_read() -> MotorTelemetry:
        if 3.0 <= world.time_s < 3.5:
            raise DriverTimeoutError("no COMM_GET_VALUES reply within 20 ms")
        return await read()

    app.devices.motor.read_telemetry = flaky_read  # type: ignore[method-assign]
    assert asyncio.run(app.run()) == 0
    summary = app.summary
    assert summary is not None and summary["route_completed"] and summary["collisions"] == 0
    assert summary["gate_stops"] == 1
    logs = _json_logs(capsys.readouterr().err)
    faults = [entry for entry in logs if entry["event"] == "device fault"]
    recoveries = [entry for entry in logs if entry["event"] == "device recovered"]
    assert len(faults) == 1 and "DriverTimeoutError" in faults[0]["detail"]
    assert len(recoveries) == 1 and recoveries[0]["t_s"] >= 3.5
    stops = [e for e in logs if e["event"] == "gate" and "telemetry_stale" in e["detail"]]
    assert stops, "the gate stopped the car on stale telemetry"


def test_a_hung_device_call_in_lockstep_is_a_device_fault_not_a_hang(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log.configure("info", json=True)
    app = sim_app(tmp_path, overrides=("drivers.lockstep_read_timeout_s=0.05",), duration_s=6.0)
    world = world_of(app)
    read = app.devices.motor.read_telemetry

    async def hanging_read() -> MotorTelemetry:
        if 3.0 <= world.time_s < 3.2:
            await asyncio.Event().wait()  # never answers
        return await read()

    app.devices.motor.read_telemetry = hanging_read  # type: ignore[method-assign]
    assert asyncio.run(asyncio.wait_for(app.run(), timeout=60)) == 0
    logs = _json_logs(capsys.readouterr().err)
    faults = [e for e in logs if e["event"] == "device fault"]
    assert len(faults) == 1 and "DriverTimeoutError" in faults[0]["detail"] and "motor telemetry" in faults[0]["detail"]
    assert any(e["event"] == "device recovered" for e in logs)
    assert app.summary is not None and app.summary["exit_reason"] == "duration"
    assert app.summary["gate_stops"] == 1 and app.summary["collisions"] == 0


def test_scenario_values_from_the_command_line(tmp_path: Path) -> None:
    """--top-speed, then --set of the profile's top speed, then the scenario's."""

    def top_speed(*argv: str) -> float:
        out = tmp_path / str(len(list(tmp_path.iterdir())))
        assert main(["--sim", "--fast", *TRUTH_ARGS, "--duration", "0.1", "--out", str(out), *argv]) == 0
        (route,) = [m.message for m in read_messages(out / "log.mcap", topics=["route"])]
        return float(route.top_speed_mps)

    assert top_speed() == 1.5  # cone-track's
    assert top_speed("--set", "control.r2g.speed.top_speed_mps=1.2") == 1.2
    assert top_speed("--top-speed", "1.1", "--set", "control.r2g.speed.top_speed_mps=1.2") == 1.1


def test_a_failing_close_still_closes_the_rest_and_writes_the_outputs(tmp_path: Path) -> None:
    app = sim_app(tmp_path, duration_s=1.0)
    world = world_of(app)

    def broken_release() -> None:
        raise OSError("port vanished")

    app.devices.motor._release = broken_release  # type: ignore[method-assign]
    assert asyncio.run(app.run()) == 0
    assert world.commanded[0] == 0.0  # the steering was still centred
    assert (tmp_path / "summary.json").exists()
    events = [m.message for m in read_messages(tmp_path / "log.mcap", topics=["events"])]
    assert any(e.kind == "device_fault" and "port vanished" in e.detail for e in events)


@pytest.mark.parametrize(
    ("make_args", "needle"),
    [
        (lambda d: ["--config", str(d)], "directory"),
        (lambda d: ["--config", str(_write(d / "latin1.toml", "x = 'caf\xe9'".encode("latin-1")))], "UTF-8"),
        (lambda d: ["--scenario", str(d)], "directory"),
        (
            lambda d: [
                "--scenario",
                str(
                    _write(
                        d / "huge.toml",
                        b'description = "x"\nvehicle = "r2g"\ntop_speed_mps = 1.0\nmax_duration_s = 10.0\n'
                        b"goal_tolerance_m = 0.3\nroute_spacing_m = 0.05\n"
                        b"[route]\nwaypoints = [[0.0, 0.0], [1e6, 0.0]]\n",
                    )
                ),
            ],
            "huge.toml",
        ),
    ],
)
def test_bad_files_exit_2_with_one_line(
    tmp_path: Path, make_args: Any, needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--sim", "--fast", *make_args(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_a_failing_run_log_does_not_stop_the_car(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A full disk mid-run: one error line, the run drives on to its end."""
    import avapp.runlog

    log.configure("info", json=True)
    app = sim_app(tmp_path, duration_s=2.0)
    real_write = avapp.runlog.RunLogWriter.write
    calls = 0

    def full_disk(self: avapp.runlog.RunLogWriter, *args: Any, **kwargs: Any) -> None:
        nonlocal calls
        calls += 1
        if calls > 100:
            raise OSError(28, "No space left on device")
        real_write(self, *args, **kwargs)

    avapp.runlog.RunLogWriter.write = full_disk  # type: ignore[method-assign]
    try:
        assert asyncio.run(app.run()) == 0
    finally:
        avapp.runlog.RunLogWriter.write = real_write  # type: ignore[method-assign]
    errors = [e for e in _json_logs(capsys.readouterr().err) if e["event"].startswith("run log write failed")]
    assert len(errors) == 1 and "No space left" in errors[0]["error"]
    assert app.exit_reason == "duration"
