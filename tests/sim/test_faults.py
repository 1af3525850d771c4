"""Every injectable fault: it is injected, it shows in the run log, and it does what it says.

What the app then does about it is the safety gate's business; these tests
pin the injection itself (and the simulated VESC's command timeout).
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import pytest

from avapp.camera import load_rig
from avapp.drivers.gamepad import GamepadNode
from avapp.main import main
from avapp.messages import CompressedImage
from avapp.pipeline.classical import ClassicalDetector
from avapp.pipeline.detector import ConeBoxes, DetectorNode
from avapp.pipeline.path import Path as Route
from avapp.runlog import read_messages
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.sim.faults import FAULTS, FaultPlan, FaultWindow, GamepadFault, corrupt_jpeg, parse_fault
from avapp.sim.gamepad import DriverView, RouteFollower, SimGamepad
from avapp.sim.render import SceneRenderer
from avapp.sim.scenario import load_scenario
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import SimWorld
from avapp.topics import EVENTS, TopicSpec
from avapp.vehicle import VehicleParams
from tests.sim.conftest import TRUTH_ARGS, sim_app, world_of

# Run alone, after the parallel part of the suite (make test): real-time stall and clock-jump runs.
pytestmark = pytest.mark.realtime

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


# Faults that end the run at their start: a crash (exit 1) or a stop signal (exit 0), braked first.
ENDING = {"detector_exception": 1, "gate_cancelled": 1, "stop_signal": 0}


@pytest.mark.parametrize("name", sorted(ENDING))
def test_a_fault_that_ends_the_run_shows_its_start_and_the_braked_stop(tmp_path: Path, name: str) -> None:
    app = sim_app(tmp_path, duration_s=5.0, faults=(f"{name}@{START_S}+{DURATION_S}",))
    assert asyncio.run(app.run()) == ENDING[name]
    log = list(read_messages(tmp_path / "log.mcap"))
    faults = _events(log, "fault")
    assert [(e.source, e.detail.split(":")[0], e.stamp_s) for e in faults] == [(name, "injected", START_S)]
    (stop,) = _events(log, "stop")
    truth = [m.message for m in log if m.topic == "sim_truth"]
    # Standing still at the end, within a second of the fault (from 1.5 m/s).
    assert START_S < stop.stamp_s < START_S + 1.0 and abs(truth[-1].vx_mps) < 0.05


def test_a_killed_process_stops_at_once_and_leaves_the_devices_as_they_were(tmp_path: Path) -> None:
    """SIGKILL: nothing runs on, nothing brakes, nothing is closed (avapp.sim.restart starts the next one)."""
    app = sim_app(tmp_path, duration_s=5.0, faults=(f"process_kill@{START_S}+{DURATION_S}",))
    assert asyncio.run(app.run()) == 137 and app.exit_reason == "killed"
    log = list(read_messages(tmp_path / "log.mcap"))
    (stop,) = _events(log, "stop")
    assert (stop.detail, stop.stamp_s) == ("killed", START_S)
    last = [m.message for m in log if m.topic == "actuator_command"][-1]
    assert last.stamp_s <= START_S and last.duty > 0.0  # driving when killed (at the end of its instant)
    steer_rad, mode, value = world_of(app).commanded  # not released, not braked: the VESC holds it
    assert mode is MotorMode.DUTY and value == pytest.approx(last.duty)
    assert steer_rad == pytest.approx(last.steer_angle_rad)


@pytest.mark.parametrize("name", sorted(set(FAULTS) - set(ENDING) - {"process_kill"}))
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


def _stall_in_real_time(out: Path, *extra: str) -> tuple[Any, Any]:
    """A 6 s real-time run with a 2 s loop stall at 3 s: the truth just before and just after it."""
    argv = ["--sim", *TRUTH_ARGS, "--duration", "6", "--fault", "loop_stall@3+2", "--out", str(out), *extra]
    result = subprocess.run(
        [sys.executable, "-m", "avapp", *argv],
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
    return before, after


def test_a_2_s_stall_in_real_time_the_car_rolls_on_until_the_vesc_timeout(tmp_path: Path) -> None:
    """The plant integrates the whole stall; the motor drives for the VESC's 1 s timeout, then coasts.

    Beside it the same stall with the firmware's timeout off: the motor drives
    through the whole stall and the wheels keep their speed.
    """
    # The firmware's own defaults (1 s, coasting), not the shorter timeout and
    # the brake avapp asks the VESC to be set to.
    # The loop guard (which brakes from outside the stalled loop) is off: this is the plant's honesty.
    firmware = ("--set", "drivers.vesc_timeout_s=1.0", "--set", "drivers.vesc_timeout_brake_current_a=0")
    unguarded = ("--set", "liveness.enabled=false")
    before, after = _stall_in_real_time(tmp_path / "timeout", *firmware, *unguarded)
    held_before, held_after = _stall_in_real_time(
        tmp_path / "no-timeout", "--set", "drivers.vesc_timeout_s=0", *unguarded
    )
    for start, end in ((before, after), (held_before, held_after)):
        moved_m = math.hypot(end.x_m - start.x_m, end.y_m - start.y_m)
        assert moved_m > 1.5  # a real car rolls on: it did not stop with the software
    assert held_after.wheel_speed_mps > 0.95 * held_before.wheel_speed_mps  # driven all along
    # 1 s of drive, then the timeout cut the motor: the wheels lost speed coasting
    # (about 0.3 m/s in that second on rolling resistance and drag).
    assert after.wheel_speed_mps < held_after.wheel_speed_mps - 0.15


def test_a_2_s_stall_in_real_time_is_braked_by_the_loop_guard(tmp_path: Path) -> None:
    """The guard's thread brakes while the loop sleeps: the car stops within a car length, not 3 m on."""
    before, after = _stall_in_real_time(tmp_path / "guarded", "--set", "drivers.vesc_timeout_s=0")
    assert math.hypot(after.x_m - before.x_m, after.y_m - before.y_m) < 0.5
    assert abs(after.wheel_speed_mps) < 0.05
    events = [m.message for m in read_messages(tmp_path / "guarded" / "log.mcap", topics=["events"])]
    assert any(e.kind == "gate" and "loop_stalled" in e.detail for e in events)


@pytest.mark.parametrize(
    ("text", "window"),
    [
        ("vesc_disconnect", FaultWindow("vesc_disconnect", 0.0, None)),
        ("vesc_disconnect@3", FaultWindow("vesc_disconnect", 3.0, None)),
        ("loop_stall@2.5+0.2", FaultWindow("loop_stall", 2.5, 0.2)),
        ("camera_dropout_front@1+0.5", FaultWindow("camera_dropout_front", 1.0, 0.5)),
        ("camera_corrupt", FaultWindow("camera_corrupt", 0.0, None)),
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
        ["--sim", "--fault", "camera_dropout_roof@1"],  # no such camera
        ["--sim", "--fault", "vesc_disconnect_front@1"],  # not a camera fault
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
    assert main(["--sim", "--fast", *TRUTH_ARGS, "--scenario", str(path), "--duration", "2", "--out", str(out)]) == 0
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


# --- perception ---------------------------------------------------------------------------------


def test_cones_hidden_empties_the_cones_topic_with_fresh_stamps(tmp_path: Path) -> None:
    log = _run(tmp_path, f"cones_hidden@{START_S}+{DURATION_S}")
    cones = [m for m in log if m.topic == "cones"]
    inside = [m.message for m in cones if _in_window(m)]
    assert len(inside) >= 5 and all(c.cones == () for c in inside)
    assert [c.stamp_s for c in inside] == sorted({c.stamp_s for c in inside})
    assert all(m.message.cones for m in cones if START_S - 1.0 <= m.log_time_s < START_S)  # cones in view before
    assert any(m.message.cones for m in cones if m.log_time_s >= START_S + DURATION_S)  # and after


def test_a_detector_exception_stops_the_car_as_a_crash(tmp_path: Path) -> None:
    """The node that publishes cones raises: the app stops as after any crash, braking."""
    app = sim_app(tmp_path, duration_s=5.0, faults=(f"detector_exception@{START_S}+{DURATION_S}",))
    assert asyncio.run(app.run()) == 1
    log = list(read_messages(tmp_path / "log.mcap"))
    (injected,) = _events(log, "fault")
    assert (injected.source, injected.stamp_s) == ("detector_exception", START_S)
    (crash,) = _events(log, "crash")
    assert crash.source == "truth_perception" and "injected detector_exception" in crash.detail
    assert [e.detail for e in _events(log, "stop")] == ["error"]
    assert crash.stamp_s == pytest.approx(START_S + 0.01)  # the perception's next tick
    assert not [m for m in log if m.topic == "cones" and m.log_time_s > START_S]
    assert app.summary is not None and app.summary["exit_reason"] == "error"


# --- cameras ------------------------------------------------------------------------------------

CAMERAS_ON = (
    'sim.timing.profile="ideal"',  # frames stamped when read: the windows line up with the reads
    "sim.cameras.enabled=true",
    "sim.cameras.render_width_px=160",
    "sim.cameras.render_height_px=90",
    "drivers.camera_rate_hz=10",
)
CAM_START_S, CAM_DURATION_S = 0.5, 0.5


def _camera_run(tmp_path: Path, *faults: str) -> list[Any]:
    app = sim_app(tmp_path, duration_s=1.5, overrides=CAMERAS_ON, faults=faults)
    assert asyncio.run(app.run()) == 0
    return list(read_messages(tmp_path / "log.mcap"))


def _frames(log: list[Any], camera: str) -> list[Any]:
    return [m for m in log if m.topic == f"camera_{camera}"]


def _in_camera_window(item: Any) -> bool:
    return bool(CAM_START_S <= item.log_time_s < CAM_START_S + CAM_DURATION_S - 1e-9)


def _decode(frame: Any) -> Any:
    return cv2.imdecode(np.frombuffer(frame.message.data, np.uint8), cv2.IMREAD_COLOR)


def test_one_camera_drops_out_one_freezes_one_goes_black_one_is_corrupt(tmp_path: Path) -> None:
    window = f"@{CAM_START_S}+{CAM_DURATION_S}"
    log = _camera_run(
        tmp_path,
        f"camera_dropout_front{window}",
        f"camera_frozen_rear{window}",
        f"camera_black_left{window}",
        f"camera_corrupt_right{window}",
    )
    assert sorted(e.source for e in _events(log, "fault")) == sorted(
        2 * ["camera_dropout_front", "camera_frozen_rear", "camera_black_left", "camera_corrupt_right"]
    )
    # Front: no frames in the window, a device fault at its start, recovered at its end.
    front = _frames(log, "front")
    assert not [m for m in front if _in_camera_window(m)]
    assert [m.log_time_s for m in front if not _in_camera_window(m)] == pytest.approx(
        [0.0, 0.1, 0.2, 0.3, 0.4, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5]
    )
    faults = [e for e in _events(log, "device_fault") if e.source == "camera_front"]
    assert [(e.stamp_s, "dropped out" in e.detail) for e in faults] == [(CAM_START_S, True)]
    recovered = [e for e in _events(log, "device_recovered") if e.source == "camera_front"]
    assert [e.stamp_s for e in recovered] == pytest.approx([CAM_START_S + CAM_DURATION_S])
    # Rear: the same image throughout the window, with fresh stamps and numbers.
    rear = [m for m in _frames(log, "rear") if _in_camera_window(m)]
    assert len(rear) == 5 and len({m.message.data for m in rear}) == 1
    assert [m.message.stamp_s for m in rear] == pytest.approx([0.5, 0.6, 0.7, 0.8, 0.9])
    assert [m.message.sequence for m in rear] == [5, 6, 7, 8, 9]
    before = next(m for m in _frames(log, "rear") if m.log_time_s == pytest.approx(0.4))
    assert before.message.data != rear[0].message.data  # noise and exposure change frame to frame
    # Left: black frames (JPEG leaves them within a level of zero).
    left = [m for m in _frames(log, "left") if _in_camera_window(m)]
    assert len(left) == 5 and all(int(_decode(m).max()) <= 2 for m in left)
    assert all(float(_decode(m).mean()) > 20.0 for m in _frames(log, "left") if not _in_camera_window(m))
    # Right: every frame in the window is either garbled or a read error.
    right = [m for m in _frames(log, "right") if _in_camera_window(m)]
    errors = [e for e in _events(log, "device_fault") if e.source == "camera_right"]
    assert all("corrupt MJPEG" in e.detail for e in errors)
    clean = next(m for m in _frames(log, "right") if m.log_time_s == pytest.approx(0.4))
    for frame in right:
        difference = np.abs(_decode(frame).astype(np.int16) - _decode(clean).astype(np.int16))
        assert float(difference.mean()) > 3.0  # far beyond frame-to-frame noise
    assert right or errors


def test_every_camera_drops_out(tmp_path: Path) -> None:
    log = _camera_run(tmp_path, f"camera_dropout@{CAM_START_S}+{CAM_DURATION_S}")
    for camera in ("front", "rear", "left", "right"):
        frames = _frames(log, camera)
        assert frames and not [m for m in frames if _in_camera_window(m)], camera
    assert sorted(e.source for e in _events(log, "device_fault")) == [
        "camera_front",
        "camera_left",
        "camera_rear",
        "camera_right",
    ]


def test_corrupt_mjpeg_decodes_garbled_or_not_at_all() -> None:
    scenario = load_scenario("cone-track")
    renderer = SceneRenderer(scenario, seed=0)
    image = renderer.render(renderer.eye(load_rig("r2g").eyes[0].scaled(320, 180)), scenario.start)
    results = [corrupt_jpeg(image, [7, k]) for k in range(12)]
    assert [r is None for r in results] == [r is None for r in (corrupt_jpeg(image, [7, k]) for k in range(12))]
    garbled = [r for r in results if r is not None]
    assert garbled and len(garbled) < len(results)  # both happen
    for r in garbled:
        assert r.shape == image.shape and float(np.abs(r.astype(np.int16) - image).mean()) > 3.0


# --- gamepad ------------------------------------------------------------------------------------


def test_gamepad_loss_disconnects_the_pad_node_and_the_sim_gamepad() -> None:
    plan = FaultPlan([FaultWindow("gamepad_loss", 1.0, 0.5)])
    assert plan.gamepad_dropouts() == [(1.0, 0.5)]
    driver = RouteFollower(Route([(0.0, 0.0), (20.0, 0.0)]), wheelbase_m=0.26, max_steer_rad=0.4, target_speed_mps=1.5)

    def pad(dropouts: list[tuple[float, float]]) -> SimGamepad:
        return SimGamepad(driver, view=lambda: DriverView(2.0, 0.3, 0.0, 1.0), clock=lambda: 0.0, dropouts=dropouts)

    # The sim gamepad honours the windows itself (and re-arms after them) ...
    honouring = pad(plan.gamepad_dropouts())
    assert honouring.snapshot(0.9).connected and not honouring.snapshot(1.2).connected
    assert honouring.snapshot(1.5).connected and honouring.arm_times_s[1] > 1.5
    # ... and the gamepad node reports any pad disconnected through the fault.
    node = plan.wrap_node(GamepadNode(pad([]).snapshot))
    assert isinstance(node, GamepadFault) and node.name == "gamepad"

    def sample(now_s: float) -> Any:
        result = asyncio.run(node.step(Inputs.__new__(Inputs), now_s))
        assert result is not None
        return next(iter(result.values()))

    assert sample(0.9).connected and sample(1.5).connected
    lost = sample(1.2)
    assert (lost.connected, lost.steer, lost.throttle, lost.buttons, lost.stamp_s) == (False, 0.0, 0.0, (), 1.2)


# --- the wall clock -----------------------------------------------------------------------------


def test_a_wall_clock_jump_is_seen_by_the_wall_clock_and_changes_nothing_else(tmp_path: Path) -> None:
    class WallProbe(Node):
        name = "wall_probe"
        trigger = Rate(10.0)

        def __init__(self) -> None:
            self.seen: list[tuple[float, float]] = []

        def step(self, inputs: Inputs, now_s: float) -> Outputs:
            self.seen.append((now_s, time.time() - time.monotonic()))
            return {}

    def run(out: Path, *faults: str) -> tuple[WallProbe, bytes]:
        app = sim_app(out, duration_s=4.0, faults=faults)
        probe = WallProbe()
        app.add_node(probe)
        assert asyncio.run(app.run()) == 0
        return probe, (out / "trajectory.csv").read_bytes()

    probe, jumped = run(tmp_path / "jump", "wall_clock_jump@1+2")
    offsets = dict(probe.seen)
    base = offsets[0.5]
    assert offsets[1.5] - base == pytest.approx(-3600.0, abs=1.0)
    assert offsets[3.5] - base == pytest.approx(0.0, abs=1.0)
    assert abs(time.time() - time.monotonic() - base) < 60.0  # restored after the run
    (injected, cleared) = _events(list(read_messages(tmp_path / "jump" / "log.mcap")), "fault")
    assert "stepped by -3600 s" in injected.detail and "stepped by +3600 s" in cleared.detail
    _, plain = run(tmp_path / "plain")
    assert jumped == plain


def test_a_wall_clock_jump_in_real_time_keeps_the_loop_on_time(tmp_path: Path) -> None:
    app = sim_app(tmp_path, duration_s=1.5, fast=False, faults=("wall_clock_jump@0.5+0.5",))
    assert asyncio.run(app.run()) == 0
    assert app.summary is not None and app.summary["exit_reason"] != "error"
    stamps = [m.log_time_s for m in read_messages(tmp_path / "log.mcap", topics=["control_command"])]
    periods = [b - a for a, b in itertools.pairwise(stamps)]
    assert stamps[-1] > 1.4 and max(periods) < 0.1  # the control loop ran on through both steps


def test_gamepad_loss_in_a_run_disarms_the_car_and_the_pad_re_arms_after(tmp_path: Path) -> None:
    log = _run(tmp_path, f"gamepad_loss@{START_S}+{DURATION_S}", duration_s=6.0)
    pads = [m for m in log if m.topic == "gamepad"]
    assert all(not m.message.connected for m in pads if _in_window(m))
    assert all(m.message.connected for m in pads if START_S - 1.0 <= m.log_time_s < START_S)
    modes = [(e.stamp_s, e.detail) for e in _events(log, "mode")]
    assert (START_S, "disarmed") in modes
    assert any(s >= START_S + DURATION_S and d == "assist" for s, d in modes)  # armed again by the driver
    assert any(e.stamp_s == START_S and "disarmed" in e.detail for e in _events(log, "gate"))


def test_a_detector_exception_inside_an_image_detector_is_the_nodes_device_fault() -> None:
    """The detector node catches what inference raises: a device fault, no boxes, then recovery."""
    scenario = load_scenario("cone-track")
    renderer = SceneRenderer(scenario, seed=0)
    rig = load_rig("r2g").scaled(320, 180)
    pair = np.concatenate([renderer.render(renderer.eye(eye), scenario.start) for eye in rig.eyes[:2]], axis=1)
    ok, data = cv2.imencode(".jpg", pair)
    assert ok
    topic = TopicSpec("camera_front", CompressedImage, 10.0, "camera_front", "")
    plan = FaultPlan([FaultWindow("detector_exception", 1.0, 0.5)])
    inner = DetectorNode(ClassicalDetector(), [topic], rate_hz=10.0)
    node = plan.wrap_node(inner)

    class Latest:
        def __init__(self, sequence: int) -> None:
            self.frame = CompressedImage(0.1 * sequence, "camera_front", "jpeg", bytes(data), sequence)

        def latest(self, spec: Any) -> Any:
            return self.frame

    async def steps() -> list[Any]:
        return [await node.step(cast("Inputs", Latest(k)), t) for k, t in enumerate((0.9, 1.0, 1.1, 1.6))]  # type: ignore[misc]

    before, failed, quiet, after = asyncio.run(steps())
    assert isinstance(before[inner.topic], ConeBoxes) and before[inner.topic].images[0].xyxy  # cones found
    assert set(failed) == {EVENTS} and failed[EVENTS].kind == "device_fault"
    assert "injected detector_exception" in failed[EVENTS].detail
    assert quiet == {}  # still failing: no boxes, no second fault event
    assert after[EVENTS].kind == "device_recovered" and isinstance(after[inner.topic], ConeBoxes)
