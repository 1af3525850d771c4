"""The study's findings on its CARLA test (town02, Model 3), reproduced.

The study reports figures, not numbers: the six curves show as six
disturbances in delta(t); L = 2.0 m did better than 1.0 m and 5.0 m; a
boundary layer Phi of 0.2 or 0.4 rad removes chattering without hurting
tracking much. These tests pin each finding to measured figures.
"""

from __future__ import annotations

import csv
from pathlib import Path

from tests.sim.conftest import RunSim

SLIDING = "control.model3.sliding"


def _steer_segments(out: Path, threshold_rad: float = 0.1) -> list[int]:
    """Signs of the successive stretches where |delta| exceeds the threshold."""
    signs: list[int] = []
    current = 0
    with open(out / "trajectory.csv") as handle:
        for row in csv.DictReader(handle):
            delta = float(row["steer_rad"])
            sign = (delta > threshold_rad) - (delta < -threshold_rad)
            if sign and sign != current:
                signs.append(sign)
            current = sign
    return signs


def test_six_curves_are_six_steering_disturbances(run_sim: RunSim) -> None:
    _, out = run_sim("town02")
    # REP 103: right turns steer negative (the study's plot has them positive).
    assert _steer_segments(out) == [-1, -1, -1, 1, 1, 1]


def test_boundary_layer_removes_chattering_without_hurting_tracking(run_sim: RunSim) -> None:
    wide, _ = run_sim("town02", name="phi04")
    narrow, _ = run_sim("town02", overrides=(f"{SLIDING}.boundary_layer=0.2",), name="phi02")
    sign_like, _ = run_sim("town02", overrides=(f"{SLIDING}.boundary_layer=0.02",), name="phi002")
    for s in (wide, narrow):
        assert s["route_completed"] and s["collisions"] == 0
        assert s["steer_cmd_rate_rms_radps"] < 2.5
    assert abs(wide["cte_rms_m"] - narrow["cte_rms_m"]) < 0.1 * wide["cte_rms_m"]
    # Without a real boundary layer (close to the pure sign law, eq. 5.1) the
    # steering bangs between its limits and the car leaves the road.
    assert sign_like["steer_saturation_share"] > 0.5
    assert not sign_like["success"] and sign_like["cte_max_m"] > sign_like["course_margin_m"]
    assert sign_like["cte_rms_m"] > 3 * wide["cte_rms_m"]


def test_lookahead_two_metres_is_the_compromise(run_sim: RunSim) -> None:
    short, _ = run_sim("town02", overrides=(f"{SLIDING}.lookahead_m=1.0",), name="l1")
    mid, _ = run_sim("town02", name="l2")
    long, _ = run_sim("town02", overrides=(f"{SLIDING}.lookahead_m=5.0",), name="l5")
    assert all(s["route_completed"] and s["collisions"] == 0 for s in (short, mid, long))
    # 1 m tracks tighter but steers twice as busily; 5 m cuts the corners.
    assert short["cte_rms_m"] < 0.6 * mid["cte_rms_m"]
    assert short["steer_cmd_rate_rms_radps"] > 2 * mid["steer_cmd_rate_rms_radps"]
    assert long["cte_rms_m"] > 3 * mid["cte_rms_m"]


def test_the_busier_steering_of_a_short_lookahead_is_estimator_noise_amplified(run_sim: RunSim) -> None:
    """The study's "1 m steers more" comes from the estimate's noise, not from the geometry.

    The truth estimator adds white noise (1 mm, 1 mrad, 5 mm/s, 5 mrad/s per
    sample); the law differentiates it, and the shorter look-ahead amplifies
    it more (above: more than twice the rate). On the EKF's estimate, which
    is smooth (town02 has no cones: the filter dead-reckons on its model),
    both look-aheads steer at about the same rate; the tighter tracking of
    1 m holds on both.
    """
    ekf = ('sim.estimator="ekf"',)
    short, _ = run_sim("town02", overrides=(*ekf, f"{SLIDING}.lookahead_m=1.0"), name="ekf-l1")
    mid, _ = run_sim("town02", overrides=ekf, name="ekf-l2")
    assert short["route_completed"] and mid["route_completed"]
    assert short["steer_cmd_rate_rms_radps"] < 1.2 * mid["steer_cmd_rate_rms_radps"]
    assert short["cte_rms_m"] < mid["cte_rms_m"]
