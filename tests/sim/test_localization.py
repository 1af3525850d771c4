"""Closed loop on the cone EKF (``sim.estimator = "ekf"``): the car drives on its own estimate.

The cones come from truth perception (the cameras' field of view, range,
noise, misses and latency); the camera pipeline replaces it once it exists.
Bounds from the localization issue, r2g on cone-track. SLAM mode builds the
map while it drives the path from the cones it has mapped so far.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from avapp.pipeline.cone_map import CONE_MAP, compare_maps, last_logged_map, save_map
from avapp.report import state_position_errors
from avapp.runlog import read_messages
from avapp.sim.scenario import load_scenario
from tests.sim.conftest import RunSim, sim_app

EKF = ('sim.estimator="ekf"',)


@pytest.mark.parametrize("controller", ["sliding", "pursuit"])
def test_three_laps_of_cone_track_on_the_ekf(run_sim: RunSim, controller: str) -> None:
    s, _ = run_sim("cone-track", controller=controller, overrides=EKF, laps=3)
    assert s["route_completed"] and s["laps"] == 3 and s["collisions"] == 0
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


def test_two_seconds_without_cones_stay_bounded_and_recover(tmp_path: Path) -> None:
    """Dead reckoning on the filter's model while blind; the first cones pull it back."""
    app = sim_app(tmp_path, "cone-track", overrides=EKF, faults=("cones_hidden@5+2",))
    assert asyncio.run(app.run()) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["route_completed"] and summary["collisions"] == 0
    errors = state_position_errors(tmp_path / "log.mcap")
    blind = [e for t, e in errors if 5.0 <= t <= 7.0]
    after = [e for t, e in errors if 8.0 <= t <= 10.0]
    assert len(blind) > 150 and len(after) > 150
    assert max(blind) <= 0.05
    assert max(after) <= 0.03  # recovered within 1 s of the cones' return


SLAM_ON_CONES = (*EKF, 'localization.mode="slam"', "cone_path.enabled=true")


def test_slam_maps_cone_track_while_driving_the_path_from_its_cones(run_sim: RunSim, tmp_path: Path) -> None:
    """One lap on the map being built, then the map reused as a known map; three laps are a reported command."""
    s, out = run_sim("cone-track", overrides=SLAM_ON_CONES, name="slam")
    assert s["route_completed"] and s["laps"] == 1 and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.05  # against the hand-written route the cones were laid along
    maps = [m.message for m in read_messages(out / "log.mcap", [CONE_MAP.name])]
    assert maps[0].source == "slam" and maps[0].stamp_s == 0.0 and len(maps[0].cones) == 0
    assert CONE_MAP.rate_hz is not None and len(maps) >= CONE_MAP.rate_hz * s["duration_s"] * 0.9  # to the end
    built = last_logged_map(out)
    result = compare_maps(built.xy, load_scenario("cone-track").cones_xy)
    assert len(built) == 102 and result.missing == 0 and result.extra == 0
    assert result.median_m <= 0.03 and result.p95_m <= 0.03
    assert all(c.observations >= 3 for c in built.cones)
    # The map in known-map mode.
    map_file = tmp_path / "built.csv"
    save_map(map_file, built)
    known, _ = run_sim(
        "cone-track", overrides=(*EKF, f'localization.map_file="{map_file}"', "cone_path.enabled=true"), name="known"
    )
    assert known["route_completed"] and known["collisions"] == 0
    assert known["pose_rmse_m"] <= 0.03
