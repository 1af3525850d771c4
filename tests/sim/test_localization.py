"""Closed loop on the cone EKF (``sim.estimator = "ekf"``): the car drives on its own estimate.

The cones come from truth perception (the cameras' field of view, range,
noise, misses and latency); the camera pipeline replaces it once it exists.
Bounds from the localization issue, r2g on cone-track.
"""

from __future__ import annotations

import pytest

from tests.sim.conftest import RunSim

EKF = ('sim.estimator="ekf"',)


@pytest.mark.parametrize("controller", ["sliding", "pursuit"])
def test_cone_track_on_the_ekf(run_sim: RunSim, controller: str) -> None:
    s, _ = run_sim("cone-track", controller=controller, overrides=EKF)
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.05
    assert s["pose_rmse_m"] <= 0.03
    assert s["pose_rmse_m"] * 5 <= s["odometry_only_rmse_m"]
    assert s["yaw_rate_rmse_radps"] <= 0.05
    assert s["sideslip_rmse_rad"] <= 0.02
    assert s["pipeline_latency_ms"]["cones"]["p50"] >= 80.0  # the cones really came late


@pytest.mark.parametrize("controller", ["sliding", "pursuit"])
def test_an_extra_100_ms_of_camera_latency_still_drives_clean(run_sim: RunSim, controller: str) -> None:
    s, _ = run_sim("cone-track", controller=controller, overrides=(*EKF, "sim.timing.cones_latency_s=0.18"))
    assert s["route_completed"] and s["collisions"] == 0
    assert s["pose_rmse_m"] <= 0.03
    assert s["pipeline_latency_ms"]["cones"]["p50"] >= 180.0
