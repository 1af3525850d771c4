"""The study's test and the 1:10 courses, closed loop, with thresholds from the issue.

Each runs under both sensing profiles: ``realistic`` (the default: every
sensor late by its latency, the controller predicting over it) and ``ideal``
(zero latency). The same bounds hold for both.
"""

from __future__ import annotations

import pytest

from tests.sim.conftest import RunSim

TIMING = pytest.mark.parametrize("timing", ["realistic", "ideal"])


def _timing(profile: str) -> tuple[str, ...]:
    return (f'sim.timing.profile="{profile}"',)


@TIMING
def test_town02_model3_sliding_mode(run_sim: RunSim, timing: str) -> None:
    s, out = run_sim("town02", overrides=_timing(timing))
    assert s["route_completed"] and s["exit_reason"] == "route_completed"
    assert s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.25
    assert s["cte_max_m"] <= 0.6
    assert s["vehicle"] == "model3" and s["controller"] == "sliding"
    assert (out / "trajectory.png").stat().st_size > 10_000


@TIMING
def test_cone_track_r2g_sliding_mode(run_sim: RunSim, timing: str) -> None:
    s, _ = run_sim("cone-track", overrides=_timing(timing))
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.03
    assert s["min_clearance_m"] > 0.05
    assert s["steer_saturation_share"] < 0.01


@TIMING
@pytest.mark.parametrize(("scenario", "rms_limit_m"), [("town02", 0.25), ("cone-track", 0.03), ("slalom", 0.05)])
def test_pure_pursuit_baseline(run_sim: RunSim, scenario: str, rms_limit_m: float, timing: str) -> None:
    s, _ = run_sim(scenario, controller="pursuit", overrides=_timing(timing))
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= rms_limit_m


@TIMING
def test_slalom_sliding_mode(run_sim: RunSim, timing: str) -> None:
    s, _ = run_sim("slalom", overrides=_timing(timing))
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.05


def test_study_feedforward_as_written_saturates_and_tracks_worse(run_sim: RunSim) -> None:
    """Eq. 5.3's ``v dpsi_d/dt`` is not an angle: at 5 m/s in a 9 m curve it asks
    for ~2.5 rad and the steering saturates. The kinematic variant does not."""
    study, _ = run_sim("town02", overrides=('control.model3.sliding.feedforward="study"',), name="study")
    kinematic, _ = run_sim("town02", name="kinematic")
    assert study["feedforward"] == "study" and kinematic["feedforward"] == "kinematic"
    assert study["steer_saturation_share"] > 0.1 > kinematic["steer_saturation_share"]
    assert study["cte_rms_m"] > 2 * kinematic["cte_rms_m"]
