"""The haptic warning: the driver's pad rumbles half a second before the watchdog brakes a steady approach.

The sim pad (``SimGamepad``, the fake in the package) records every rumble it is asked for.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from pathlib import Path
from typing import Any

import pytest

from avapp.messages import CollisionVerdict
from avapp.runlog import read_messages
from avapp.safety.haptic import MIN_STRENGTH, strength
from avapp.sim.gamepad import SimGamepad
from tests.sim.conftest import sim_app

MANUAL = ('sim.driver_mode="manual"', 'sim.driver="route"')


def _run(tmp_path: Path, scenario: str, overrides: tuple[str, ...]) -> tuple[Any, list[Any], list[Any]]:
    app = sim_app(tmp_path, scenario, overrides=overrides)
    assert asyncio.run(app.run()) == 0
    pad = app.devices.gamepad
    assert isinstance(pad, SimGamepad)
    verdicts = [m.message for m in read_messages(tmp_path / "log.mcap", ["collision_verdict"])]
    events = [m.message for m in read_messages(tmp_path / "log.mcap", ["events"]) if m.message.kind == "haptic"]
    return app, pad.rumbles, [verdicts, events]


def test_the_pad_rumbles_half_a_second_before_the_watchdog_brakes_a_driver_at_a_box(tmp_path: Path) -> None:
    """The driver steers the route in MANUAL, straight at the box on it; the watchdog stops the car."""
    app, rumbles, (verdicts, events) = _run(tmp_path, "boxes", MANUAL)
    first_brake_s = min(v.stamp_s for v in verdicts if v.brake)
    first_rumble_s = rumbles[0][0]
    assert first_brake_s - first_rumble_s >= 0.45  # warn_time_s = 0.5, on 10 ms ticks
    # Renewed all along until the brake, stronger as the room goes; full strength while braking.
    before = [r for r in rumbles if r[0] < first_brake_s]
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(before)]
    assert gaps and max(gaps) <= 0.2  # each pulse (0.2 s) renewed before it ends
    assert before[0][1] < before[-1][1] and any(r[1] == 1.0 for r in rumbles if r[0] >= first_brake_s)
    assert events[0].detail.startswith("rumble: the watchdog warns") and events[0].stamp_s == first_rumble_s
    assert app.summary is not None and app.summary["collisions"] == 0


@pytest.mark.parametrize("overrides", [MANUAL, ()], ids=["manual", "assist"])
def test_a_normal_lap_does_not_rumble(tmp_path: Path, overrides: tuple[str, ...]) -> None:
    """No false alarm on cone-track, the driver at the stick or the system driving."""
    app, rumbles, _ = _run(tmp_path, "cone-track", overrides)
    assert rumbles == []
    assert app.summary is not None and app.summary["route_completed"] and app.summary["collisions"] == 0


def _verdict(**fields: Any) -> CollisionVerdict:
    base: dict[str, Any] = {
        "stamp_s": 0.0,
        "speed_mps": 1.0,
        "curvature_1pm": 0.0,
        "direction": 1,
        "stopping_distance_m": 0.2,
        "contact_distance_m": 0.7,
        "allowed_speed_mps": 2.0,
        "brake": False,
        "warn": True,
        "reasons": (),
    }
    return CollisionVerdict(**{**base, **fields})


def test_the_rumble_grows_as_the_room_goes() -> None:
    assert strength(_verdict(contact_distance_m=0.7), 0.5) == pytest.approx(MIN_STRENGTH)  # 0.5 s of room
    assert strength(_verdict(contact_distance_m=0.45), 0.5) == pytest.approx(MIN_STRENGTH + 0.7 * 0.5)
    assert strength(_verdict(contact_distance_m=0.2), 0.5) == pytest.approx(1.0)
    assert strength(_verdict(brake=True), 0.5) == 1.0
    assert strength(_verdict(contact_distance_m=math.inf), 0.5) == MIN_STRENGTH


def test_the_system_held_at_a_box_on_its_route_asks_the_driver_to_take_over(tmp_path: Path) -> None:
    """ASSIST on the boxes course: the watchdog holds the car before the box on the route; 2 s later the
    pad rumbles at full strength, once a second, and an event asks the driver to take over."""
    app = sim_app(tmp_path, "boxes", duration_s=20.0)
    assert asyncio.run(app.run()) == 0
    pad = app.devices.gamepad
    assert isinstance(pad, SimGamepad)
    log = tmp_path / "log.mcap"
    verdicts = [m.message for m in read_messages(log, ["collision_verdict"])]
    asks = [
        m.message
        for m in read_messages(log, ["events"])
        if m.message.source == "haptic_warning" and m.message.detail.startswith("take over")
    ]
    assert len(asks) == 1 and "the path is blocked" in asks[0].detail
    held = [v.stamp_s for v in verdicts if abs(v.speed_mps) < 0.05 and v.allowed_speed_mps < 0.05]
    assert held and asks[0].stamp_s >= held[0] + 2.0
    pulses = [r for r in pad.rumbles if r[0] >= asks[0].stamp_s]
    assert pulses and all(r[1] == 1.0 and r[3] == 0.6 for r in pulses)
    assert all(b[0] - a[0] >= 0.99 for a, b in itertools.pairwise(pulses))
    assert app.summary is not None and app.summary["collisions"] == 0
