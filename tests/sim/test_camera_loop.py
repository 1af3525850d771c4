"""The car on its own eyes: rendered cameras -> the shipped ONNX detector -> the floor -> the EKF -> control.

One lap of cone-track with ``sim.perception = "camera"`` and ``sim.estimator
= "ekf"``: nothing of the simulator's truth reaches the car but the images
and the VESC's telemetry. The slowest test of the suite (every eye rendered
at 10 Hz, four images detected per cycle).
"""

from __future__ import annotations

from tests.sim.conftest import RunSim


def test_cone_track_on_cameras_alone(run_sim: RunSim) -> None:
    s, _ = run_sim("cone-track", overrides=('sim.perception="camera"', 'sim.estimator="ekf"'))
    assert s["messages"]["cone_boxes"] > 100 and s["messages"]["cones"] > 100
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.05
    assert s["pose_rmse_m"] <= 0.03
    assert s["pose_rmse_m"] * 5 <= s["odometry_only_rmse_m"]
    # Capture to command: the frames come through their cameras and the detector.
    assert s["pipeline_latency_ms"]["cones"]["p50"] > 0.0
