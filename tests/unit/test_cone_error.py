"""The cone position error of a run: perception's cones against the course's, through the true pose."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from avapp.messages import Cone, ConeDetections
from avapp.report import cone_position_errors
from avapp.runlog import RunLogWriter
from avapp.sim.topics import SimScene, SimTruth


def _truth(t: float, x: float, yaw: float) -> SimTruth:
    return SimTruth(t, x, 0.0, yaw, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0, 0.0, 1.0, 0)


def test_cones_are_placed_through_the_true_pose_at_their_capture(tmp_path: Path) -> None:
    """The car drives east at 1 m/s turning at 1 rad/s; two cones, one report between two truth ticks."""
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("sim_truth", SimTruth)
        log.add_topic("sim_scene", SimScene)
        log.add_topic("cones", ConeDetections)
        log.write("sim_scene", SimScene(0.0, "test", (2.0, 3.0), (1.0, -1.0), (), ()), log_time_s=0.0)
        log.write("sim_truth", _truth(0.0, 0.0, 0.0), log_time_s=0.0)
        log.write("sim_truth", _truth(0.1, 0.1, 0.1), log_time_s=0.1)
        # At 0.05 s the car is at x = 0.05, heading 0.05 rad: the first cone 1 cm off, the second exact,
        # a third far beyond 2 m (left out).
        x, yaw = 0.05, 0.05
        c, s = math.cos(yaw), math.sin(yaw)

        def seen(mx: float, my: float) -> Cone:
            dx, dy = mx - x, my
            return Cone(c * dx + s * dy, -s * dx + c * dy)

        report = ConeDetections(0.05, (seen(2.01, 1.0), seen(3.0, -1.0), Cone(5.0, 0.0)), "test")
        log.write("cones", report, log_time_s=0.05)
    errors = cone_position_errors(path, max_range_m=3.5)
    assert errors.reports == 3
    assert errors.errors_m == pytest.approx([0.01, 0.0], abs=1e-9)
    assert errors.percentile_m(50) == pytest.approx(0.005, abs=1e-9)


def test_a_log_without_the_simulator_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("cones", ConeDetections)
        log.write("cones", ConeDetections(0.0, (Cone(1.0, 0.0),), "test"), log_time_s=0.0)
    with pytest.raises(ValueError, match="not a simulated cone run"):
        cone_position_errors(path)
