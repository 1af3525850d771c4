"""The car on its own eyes: rendered cameras -> the shipped ONNX detector -> the floor -> the EKF -> control.

The default perception (``sim.perception = "camera"``, the estimator "auto"
resolving to the EKF): nothing of the simulator's truth reaches the car but
the images and the VESC's telemetry. The localization issue's closed loops,
one lap each (``python -m benchmarks.camera_loops`` runs them for three
laps): each law, the cameras 100 ms later, the cones hidden for 2 s, and
SLAM driving the path from the cones it maps. The slowest tests of the suite
(every eye rendered at 10 Hz, four images detected per cycle).
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from avapp.messages import AppEvent
from avapp.pipeline.cone_map import compare_maps, last_logged_map
from avapp.report import cone_position_errors, state_position_errors
from avapp.runlog import read_messages
from avapp.sim.scenario import load_scenario
from benchmarks.camera_loops import HIDE_AT_S, HIDE_FOR_S, LATE_CAMERAS, SLAM, blind_and_after_m
from tests.sim.conftest import RunSim, sim_app

CAMERAS = ('sim.perception="camera"',)


def test_cone_track_on_cameras_alone(run_sim: RunSim) -> None:
    s, run = run_sim("cone-track", overrides=CAMERAS)
    # The cones placed on the floor from the images, against the simulator's (issue 7: median <= 5 cm
    # within 2 m; python -m benchmarks.cone_error prints it by range band).
    errors = cone_position_errors(run / "log.mcap", max_range_m=2.0)
    assert len(errors.errors_m) > 1000 and errors.percentile_m(50) <= 0.05
    assert s["messages"]["cone_boxes"] > 100 and s["messages"]["cones"] > 100
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.05
    assert s["pose_rmse_m"] <= 0.03
    assert s["pose_rmse_m"] * 5 <= s["odometry_only_rmse_m"]
    # The state the sliding law needs, estimated (no IMU), against the truth.
    assert s["yaw_rate_rmse_radps"] <= 0.05 and s["sideslip_rmse_rad"] <= 0.02
    # Capture to command: the frames come through their cameras and the detector.
    assert s["pipeline_latency_ms"]["cones"]["p50"] >= 60.0


def test_pursuit_with_the_cameras_100_ms_later_still_drives_clean(run_sim: RunSim) -> None:
    s, _ = run_sim("cone-track", controller="pursuit", overrides=(*CAMERAS, LATE_CAMERAS))
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.05
    assert s["pose_rmse_m"] <= 0.03
    assert s["pipeline_latency_ms"]["cones"]["p50"] >= 160.0  # the frames really came 100 ms later


def test_two_seconds_without_cones_on_cameras_stay_bounded_and_recover(tmp_path: Path) -> None:
    """The detector sees cones, the fault hides what the floor node reports; the EKF dead-reckons meanwhile."""
    duration_s = HIDE_AT_S + HIDE_FOR_S + 4.5
    faults = (f"cones_hidden@{HIDE_AT_S}+{HIDE_FOR_S}",)
    app = sim_app(tmp_path, "cone-track", overrides=CAMERAS, faults=faults, duration_s=duration_s)
    assert asyncio.run(app.run()) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["collisions"] == 0 and summary["exit_reason"] == "duration"
    blind_m, after_m = blind_and_after_m(state_position_errors(tmp_path / "log.mcap"))
    assert blind_m <= 0.05
    assert after_m <= 0.03  # recovered within 1 s of the cones' return


def test_slam_on_cameras_maps_the_course_while_driving_the_path_from_its_cones(run_sim: RunSim) -> None:
    """No map given: the car builds it from its images and drives the centre line of what it has mapped,
    exploring at ``cone_path.explore_speed_mps`` until the map closes the course."""
    s, run = run_sim("cone-track", overrides=(*CAMERAS, *SLAM))
    assert s["route_completed"] and s["collisions"] == 0
    result = compare_maps(last_logged_map(run).xy, load_scenario("cone-track").cones_xy)
    assert result.missing == 0 and result.extra == 0
    assert result.median_m <= 0.03
    plans = [
        m.message.detail
        for m in read_messages(run / "log.mcap", ["events"])
        if isinstance(m.message, AppEvent) and m.message.kind == "plan"
    ]
    assert plans and plans[0].startswith("exploring")
