"""Degraded modes on cone-track: the envelope of each, as the module states it (avapp.safety.degraded).

- cones lost for 2 s: the car goes on at <= 0.5 m/s on odometry alone, then at speed again;
- cones lost for 10 s: it stops within 2 m (plus its braking) of the loss, and drives on once they are back;
- the rear camera lost: it goes on at <= 0.75 m/s (half the top speed);
- the front camera lost: it stops short of the floor it cannot see, and drives on once the camera is back.

Every run: 0 collisions, and the lap completed.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from avapp.camera import load_rig
from avapp.runlog import read_messages
from avapp.safety.degraded import CameraHealth, blind_edge
from tests.sim.conftest import sim_app

CAMERAS = (
    "sim.cameras.enabled=true",
    "sim.cameras.render_width_px=160",
    "sim.cameras.render_height_px=90",
)
START_S = 3.0
TOP_SPEED_MPS = 1.5


def _run(tmp_path: Path, fault: str, overrides: tuple[str, ...] = ()) -> tuple[list[Any], list[Any], dict[str, Any]]:
    app = sim_app(tmp_path, "cone-track", overrides=overrides, faults=(fault,))
    assert asyncio.run(app.run()) == 0
    assert app.summary is not None
    log = tmp_path / "log.mcap"
    truth = [m.message for m in read_messages(log, ["sim_truth"])]
    modes = [m.message for m in read_messages(log, ["degraded"])]
    return truth, modes, app.summary


def _speed(t: Any) -> float:
    return math.hypot(t.vx_mps, t.vy_mps)


def _entered(modes: list[Any], mode: str) -> float:
    return float(min(m.stamp_s for m in modes if m.mode == mode))


def test_cones_lost_for_2_s_the_car_goes_on_slowly_on_odometry(tmp_path: Path) -> None:
    truth, modes, summary = _run(tmp_path, f"cones_hidden@{START_S}+2")
    lost_s = _entered(modes, "cones_lost")
    assert START_S < lost_s <= START_S + 0.6  # cones_lost_after_s = 0.5
    assert "cones_lost_stop" not in {m.mode for m in modes}
    # Braked down to the cap within a second, then held to it until the cones came back.
    held = [_speed(t) for t in truth if lost_s + 1.0 <= t.stamp_s < START_S + 2.0]
    assert held and max(held) <= 0.5 + 0.06
    assert max(_speed(t) for t in truth if t.stamp_s > START_S + 3.0) > 1.4  # at speed again
    assert summary["collisions"] == 0 and summary["route_completed"]


def test_cones_lost_for_10_s_the_car_stops_after_2_m_and_drives_on_when_they_return(tmp_path: Path) -> None:
    truth, modes, summary = _run(tmp_path, f"cones_hidden@{START_S}+10")
    lost_s = _entered(modes, "cones_lost")
    stop_s = _entered(modes, "cones_lost_stop")
    at_loss = min((t for t in truth if t.stamp_s >= lost_s), key=lambda t: t.stamp_s)
    # Standing still a second after the stop, 2 m on odometry plus the braking from 0.5 m/s away.
    still = [t for t in truth if stop_s + 1.0 <= t.stamp_s < START_S + 10.0]
    assert still and max(_speed(t) for t in still) < 0.05
    travelled_m = math.hypot(still[0].x_m - at_loss.x_m, still[0].y_m - at_loss.y_m)
    assert 1.5 < travelled_m <= 2.0 + 0.2
    assert max(_speed(t) for t in truth if t.stamp_s > START_S + 11.0) > 1.4  # going again
    assert summary["collisions"] == 0 and summary["route_completed"]


def test_the_rear_camera_lost_the_car_goes_on_at_half_speed(tmp_path: Path) -> None:
    truth, modes, summary = _run(tmp_path, f"camera_dropout_rear@{START_S}+4", CAMERAS)
    lost_s = _entered(modes, "camera_lost")
    assert START_S < lost_s <= START_S + 0.6  # camera_deadline_s = 0.5 after the last frame
    assert {m.lost_cameras for m in modes if m.mode == "camera_lost"} == {("rear",)}
    held = [_speed(t) for t in truth if lost_s + 1.0 <= t.stamp_s < START_S + 4.0]
    assert held and max(held) <= 0.5 * TOP_SPEED_MPS + 0.06 and min(held) > 0.3  # slower, not stopped
    assert summary["collisions"] == 0 and summary["route_completed"]


def test_the_front_camera_lost_the_car_stops_short_of_what_it_cannot_see(tmp_path: Path) -> None:
    truth, modes, summary = _run(tmp_path, f"camera_dropout_front@{START_S}+4", CAMERAS)
    lost_s = _entered(modes, "camera_lost")
    at_loss = min((t for t in truth if t.stamp_s >= lost_s), key=lambda t: t.stamp_s)
    blind = [t for t in truth if lost_s <= t.stamp_s < START_S + 4.0]
    # The floor ahead that only the front camera saw begins about 0.6 m ahead of the car's centre:
    # the car stops before it, and stays.
    farthest_m = max(math.hypot(t.x_m - at_loss.x_m, t.y_m - at_loss.y_m) for t in blind)
    assert farthest_m < 0.6
    assert max(_speed(t) for t in blind if t.stamp_s > lost_s + 1.0) < 0.05
    assert max(_speed(t) for t in truth if t.stamp_s > START_S + 5.0) > 1.4  # going again with the camera back
    assert summary["collisions"] == 0 and summary["route_completed"]


# --- the parts -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("lost", "bearings_deg"),
    [("front", (-40.0, 40.0)), ("rear", (140.0, 220.0)), ("left", (35.0, 150.0)), ("right", (-150.0, -30.0))],
)
def test_the_blind_floor_of_a_lost_camera_is_the_floor_only_it_sees(
    lost: str, bearings_deg: tuple[float, float]
) -> None:
    rig = load_rig("r2g")
    edge = blind_edge(rig, frozenset({lost}), range_m=2.0, bearing_step_deg=3.0)
    assert len(edge) >= 10
    bearing = np.degrees(np.arctan2(edge[:, 1], edge[:, 0]))
    if lost == "rear":
        bearing = np.mod(bearing, 360.0)
    assert np.all((bearing >= bearings_deg[0]) & (bearing <= bearings_deg[1]))
    # Its near edge lies beyond the floor no camera sees even with all four working (round the body),
    # outside the body box (0.43 x 0.19 m about the centre) by more than the watchdog's 3 cm margin.
    outside = (np.abs(edge[:, 0]) > 0.215 + 0.03) | (np.abs(edge[:, 1]) > 0.095 + 0.03)
    assert np.all(outside)
    assert len(blind_edge(rig, frozenset(), range_m=2.0, bearing_step_deg=3.0)) == 0


def test_a_camera_is_lost_when_its_frames_stop_or_freeze_while_the_car_moves() -> None:
    health = CameraHealth(("front", "rear"), deadline_s=0.5, frozen_s=1.0)
    assert health.lost(0.0) == frozenset()  # the deadline runs from the start
    for k in range(30):
        t = 0.1 * k
        health.frame("front", k, b"same", t, moving=True)  # frozen: the same bytes, the car moving
        health.frame("rear", k, bytes([k]), t, moving=True)
    assert health.lost(2.95) == frozenset({"front"})
    assert health.lost(3.5) == frozenset({"front", "rear"})  # rear's frames stopped at 2.9 s
    standing = CameraHealth(("front",), deadline_s=0.5, frozen_s=1.0)
    for k in range(30):
        standing.frame("front", k, b"same", 0.1 * k, moving=False)  # a still car sees a still scene
    assert standing.lost(2.95) == frozenset()
