"""``avapp replay``: a recorded run through the pipeline again, in lock-step time.

Replaying a run with its own config gives its commands back exactly; a
changed key changes them from the first tick it matters; the committed
reference run replays within the stated tolerances.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from avapp.main import main
from avapp.replay import RecordedRun, TopicDiff, compare_logs, replay_run
from avapp.runlog import read_messages, run_log_segments
from tests.sim.conftest import RunSim

REFERENCE = Path(__file__).resolve().parent.parent / "data" / "replay" / "cone-track-ekf"
COMMANDS = ("control_command", "drive_mode", "actuator_command")

# The regression bounds for the reference run (regenerate it with
# ``python -m benchmarks.replay_reference`` when a change is meant to move them).
STEER_TOL_RAD = 1e-3
DUTY_TOL = 1e-3
BRAKE_TOL_A = 1e-2
POSE_TOL_M = 1e-3


def _by_topic(diffs: list[TopicDiff]) -> dict[str, TopicDiff]:
    return {d.topic: d for d in diffs}


@pytest.mark.parametrize("estimator", ["truth", "ekf"])
def test_replay_with_the_same_config_reproduces_the_commands_exactly(
    run_sim: RunSim, tmp_path: Path, estimator: str
) -> None:
    _, run = run_sim("cone-track", duration_s=2.5, seed=2, overrides=(f"sim.estimator={estimator}",))
    result = replay_run(run, tmp_path / "replay")
    assert result.exit_code == 0
    assert result.recomputed == [
        "estimator",
        "controller",
        "driver_modes",
        "degraded_modes",
        "collision_watchdog",
        "safety_gate",
        "haptic_warning",
    ]
    diffs = _by_topic(compare_logs(run / "log.mcap", result.out_dir / "log.mcap"))
    for topic in (*COMMANDS, "vehicle_state"):
        assert diffs[topic].identical, diffs[topic]
        assert diffs[topic].recorded > 200
    # Not just equal figures: the very same messages, at the same log times.
    recorded = [(m.log_time_s, m.message) for m in read_messages(run / "log.mcap", topics={"actuator_command"})]
    replayed = [
        (m.log_time_s, m.message) for m in read_messages(result.out_dir / "log.mcap", topics={"actuator_command"})
    ]
    assert recorded == replayed
    assert any(m.duty > 0.0 for _, m in recorded)  # the car drove: the commands are not all zero


def test_a_changed_key_changes_the_commands_downstream_of_from(run_sim: RunSim, tmp_path: Path) -> None:
    _, run = run_sim("cone-track", duration_s=2.0, overrides=("sim.estimator=ekf",))
    result = replay_run(
        run, tmp_path / "replay", from_node="controller", overrides=("control.r2g.sliding.lookahead_m=0.5",)
    )
    # Downstream of the controller; the degraded modes (perception, state, telemetry) are replayed.
    assert result.recomputed == ["controller", "driver_modes", "collision_watchdog", "safety_gate", "haptic_warning"]
    diffs = _by_topic(compare_logs(run / "log.mcap", result.out_dir / "log.mcap"))
    assert diffs["vehicle_state"].identical  # replayed: the estimator is upstream of --from
    control = diffs["control_command"]
    assert not control.identical
    assert control.first_difference_s is not None and control.first_difference_s < 1.0
    assert control.max_abs["steer_angle_rad"] > 0.01
    assert not diffs["actuator_command"].identical
    assert RecordedRun.load(result.out_dir).config.control["r2g"].sliding.lookahead_m == 0.5


def test_the_reference_run_replays_within_tolerance(tmp_path: Path) -> None:
    log = REFERENCE / "log.mcap"
    assert log.stat().st_size < 1_000_000
    result = replay_run(REFERENCE, tmp_path / "replay")
    assert result.exit_code == 0
    diffs = _by_topic(compare_logs(log, result.out_dir / "log.mcap"))
    for topic in COMMANDS:
        d = diffs[topic]
        assert d.recorded == d.replayed > 300, d
        assert not d.other, d  # gate states, modes and reasons the same
    assert diffs["control_command"].max_abs.get("steer_angle_rad", 0.0) <= STEER_TOL_RAD
    assert diffs["actuator_command"].max_abs.get("steer_angle_rad", 0.0) <= STEER_TOL_RAD
    assert diffs["actuator_command"].max_abs.get("duty", 0.0) <= DUTY_TOL
    assert diffs["actuator_command"].max_abs.get("brake_current_a", 0.0) <= BRAKE_TOL_A
    for name in ("x_m", "y_m"):
        assert diffs["vehicle_state"].max_abs.get(name, 0.0) <= POSE_TOL_M
    summary = result.summary
    assert summary is not None and summary["exit_reason"] == "duration"
    assert math.isclose(summary["duration_s"], 4.0, abs_tol=0.011)


def test_replay_command_line(run_sim: RunSim, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, run = run_sim("cone-track", duration_s=1.0)
    assert main(["replay", str(run), "--out", str(tmp_path / "r"), "--compare", "--from", "controller"]) == 0
    out = capsys.readouterr().out
    assert "recomputed controller, driver_modes, collision_watchdog, safety_gate" in out
    assert "actuator_command" in out and "identical" in out
    assert (tmp_path / "r" / "summary.json").is_file()
    assert main(["replay", str(run), "--out", str(tmp_path / "r2"), "--from", "plant"]) == 2
    err = capsys.readouterr().err
    assert "--from 'plant'" in err and len(err.strip().splitlines()) == 1
    assert main(["replay", str(tmp_path / "nothing")]) == 2
    assert "no log.mcap" in capsys.readouterr().err


def test_a_rotated_run_reports_and_replays_as_one(run_sim: RunSim, tmp_path: Path) -> None:
    plain, a = run_sim("cone-track", duration_s=3.0, name="plain")
    rotated, b = run_sim(
        "cone-track", duration_s=3.0, overrides=("logging.max_file_age_s=1", "logging.max_file_mb=0.05"), name="rot"
    )
    assert len(run_log_segments(b / "log.mcap")) >= 3
    assert (a / "trajectory.csv").read_bytes() == (b / "trajectory.csv").read_bytes()
    for summary in (plain, rotated):
        summary.pop("realtime_factor")
    assert plain == rotated and rotated["messages"]["run_info"] == 1
    result = replay_run(b, tmp_path / "replay", overrides=("logging.max_file_age_s=0", "logging.max_file_mb=0"))
    assert len(run_log_segments(result.out_dir / "log.mcap")) == 1
    diffs = _by_topic(compare_logs(b / "log.mcap", result.out_dir / "log.mcap"))
    assert all(diffs[t].identical for t in COMMANDS)
