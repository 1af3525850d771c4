"""The car on its own eyes: rendered cameras -> the shipped ONNX detector -> the floor -> the EKF -> control.

One lap of cone-track with ``sim.perception = "camera"`` and ``sim.estimator
= "ekf"``: nothing of the simulator's truth reaches the car but the images
and the VESC's telemetry. The slowest test of the suite (every eye rendered
at 10 Hz, four images detected per cycle).
"""

from __future__ import annotations

from avapp.report import cone_position_errors
from tests.sim.conftest import RunSim


def test_cone_track_on_cameras_alone(run_sim: RunSim) -> None:
    s, run = run_sim("cone-track", overrides=('sim.perception="camera"', 'sim.estimator="ekf"'))
    # The cones placed on the floor from the images, against the simulator's (issue 7: median <= 5 cm
    # within 2 m; python -m benchmarks.cone_error prints it by range band).
    errors = cone_position_errors(run / "log.mcap", max_range_m=2.0)
    assert len(errors.errors_m) > 1000 and errors.percentile_m(50) <= 0.05
    assert s["messages"]["cone_boxes"] > 100 and s["messages"]["cones"] > 100
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.05
    assert s["pose_rmse_m"] <= 0.03
    assert s["pose_rmse_m"] * 5 <= s["odometry_only_rmse_m"]
    # Capture to command: the frames come through their cameras and the detector.
    assert s["pipeline_latency_ms"]["cones"]["p50"] > 0.0
