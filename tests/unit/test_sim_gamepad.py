"""The scripted sim gamepad: arming at start, the three driver models, dropouts; through the driver modes."""

from __future__ import annotations

import asyncio
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from avapp.drivers.base import GamepadState
from avapp.messages import ControlCommand
from avapp.pipeline.path import Path
from avapp.safety.modes import DriveMode, DriverModes, ModesConfig, Source
from avapp.sim.gamepad import (
    DRIVER_MODELS,
    AdversarialDriver,
    ArmScript,
    DriverView,
    HandsOff,
    InattentiveDriver,
    RouteFollower,
    SimGamepad,
    Sticks,
    driver_model,
    outline_points,
    scene_targets,
    view_of,
)
from avapp.sim.topics import Polygon, SimScene, SimTruth

WHEELBASE_M = 0.26
MAX_STEER_RAD = 0.4
STRAIGHT = Path([(0.0, 0.0), (20.0, 0.0)])


def follower(path: Path = STRAIGHT, speed_mps: float = 1.5) -> RouteFollower:
    return RouteFollower(path, wheelbase_m=WHEELBASE_M, max_steer_rad=MAX_STEER_RAD, target_speed_mps=speed_mps)


def test_route_follower_steers_back_to_the_route_and_holds_the_speed() -> None:
    driver = follower()
    left_of_route = driver.act(0.0, DriverView(2.0, 0.5, 0.0, 1.5))
    assert left_of_route.steer < 0.0 and left_of_route.throttle == 0.0 and left_of_route.buttons == {"deadman"}
    assert driver.act(0.0, DriverView(2.0, -0.5, 0.0, 1.5)).steer > 0.0
    assert driver.act(0.0, DriverView(2.0, 0.0, 0.0, 0.5)).throttle == pytest.approx(0.6)
    assert driver.act(0.0, DriverView(2.0, 0.0, 0.0, 4.0)).throttle == -1.0
    assert driver.act(0.0, DriverView(20.5, 0.0, 0.0, 1.0)) == Sticks(0.0, -1.0, frozenset({"deadman"}))
    assert driver.act(0.0, None) == Sticks(0.0, 0.0)


def test_inattentive_driver_lets_go_of_everything_in_its_lapses() -> None:
    driver = InattentiveDriver(follower(), first_s=5.0, every_s=8.0, lapse_s=2.0)
    view = DriverView(2.0, 0.5, 0.0, 1.0)
    assert driver.act(4.9, view).buttons == {"deadman"}
    assert driver.act(5.0, view) == Sticks(0.0, 0.0) and driver.act(6.9, view) == Sticks(0.0, 0.0)
    assert driver.act(7.0, view).buttons == {"deadman"}
    assert driver.lapsed(13.5) and not driver.lapsed(15.0)
    with pytest.raises(ValueError, match="every_s"):
        InattentiveDriver(follower(), every_s=1.0, lapse_s=2.0)


def test_adversarial_driver_aims_at_the_nearest_target_ahead_at_full_throttle() -> None:
    wall = outline_points([3.0, 3.0], [-2.0, 2.0], closed=False)
    driver = AdversarialDriver([*wall, (-1.0, 0.0)], max_steer_rad=MAX_STEER_RAD)
    ahead = driver.act(0.0, DriverView(0.0, 0.0, 0.0, 0.0))
    assert ahead.throttle == 1.0 and ahead.steer == pytest.approx(0.0, abs=1e-9)
    # Facing -y nothing is within the field of view; the nearest target, the cone, is on its right: full lock.
    turned = driver.act(0.0, DriverView(0.0, 0.0, -math.pi / 2, 1.0))
    assert turned.throttle == 1.0 and turned.steer == -1.0
    aside = AdversarialDriver([(4.0, 1.0)], max_steer_rad=MAX_STEER_RAD).act(0.0, DriverView(0.0, 0.0, 0.0, 0.0))
    assert aside.steer == pytest.approx(math.atan2(1.0, 4.0) / MAX_STEER_RAD)
    with pytest.raises(ValueError, match="target"):
        AdversarialDriver([], max_steer_rad=MAX_STEER_RAD)


def test_outline_points_cover_every_edge() -> None:
    box = outline_points([0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0], spacing_m=0.5)
    assert len(box) == 8 and (1.0, 1.0) in box and (0.5, 0.0) in box
    line = outline_points([0.0, 1.0], [0.0, 0.0], spacing_m=0.5, closed=False)
    assert line == [(0.0, 0.0), (0.5, 0.0), (1.0, 0.0)]


_VALUE = st.one_of(st.floats(-1e6, 1e6), st.sampled_from([math.nan, math.inf, -math.inf]))


@given(_VALUE, _VALUE, _VALUE, _VALUE)
def test_every_model_keeps_the_sticks_within_range(x: float, y: float, yaw: float, speed: float) -> None:
    view = DriverView(x, y, yaw, speed)
    models = (
        follower(),
        InattentiveDriver(follower()),
        AdversarialDriver([(1.0, 1.0), (5.0, -2.0)], max_steer_rad=MAX_STEER_RAD),
    )
    for model in models:
        sticks = model.act(3.0, view)
        assert -1.0 <= sticks.steer <= 1.0 and -1.0 <= sticks.throttle <= 1.0
        if not view.finite:
            assert (sticks.steer, sticks.throttle) == (0.0, 0.0)


def test_the_pad_presses_arm_then_the_mode_with_the_sticks_neutral() -> None:
    pad = SimGamepad(
        AdversarialDriver([(5.0, 0.0)], max_steer_rad=MAX_STEER_RAD, hold=frozenset({"deadman"})),
        view=lambda: DriverView(0.0, 0.0, 0.0, 0.0),
        clock=lambda: 0.25,
        script=ArmScript(arm_at_s=0.2, press_s=0.1, mode="auto"),
    )
    assert pad.snapshot(0.1) == GamepadState(0.1, 0.0, 1.0, frozenset({"deadman"}), True)
    assert pad.snapshot(0.25) == GamepadState(0.25, 0.0, 0.0, frozenset({"arm"}), True)
    assert pad.snapshot(0.35).buttons == frozenset() and pad.snapshot(0.35).throttle == 0.0
    assert pad.snapshot(0.45).buttons == {"auto"}
    assert pad.snapshot(0.55) == GamepadState(0.55, 0.0, 1.0, frozenset({"deadman"}), True)
    assert asyncio.run(pad.read()) == pad.snapshot(0.25)


def _run_modes(pad: SimGamepad, until_s: float, *, system: bool = True) -> list[tuple[float, DriveMode, Source]]:
    """The pad sampled at 50 Hz into the driver modes at 100 Hz."""
    modes = DriverModes(ModesConfig(), max_steer_rad=MAX_STEER_RAD, max_duty=0.8)
    reading = None
    trace = []
    for k in range(round(until_s * 100) + 1):
        now_s = k * 0.01
        if k % 2 == 0:
            reading = pad.snapshot(now_s)
        command = ControlCommand(now_s, 0.05, 0.2, 1.0, 0.0, 0.0, False, False, "sliding") if system else None
        out = modes.step(now_s, pad=reading, system=command)
        trace.append((now_s, out.mode, out.throttle_source))
    return trace


def test_a_sim_run_arms_and_drives_off_by_itself() -> None:
    pad = SimGamepad(follower(), view=lambda: DriverView(1.0, 0.0, 0.0, 0.0), clock=lambda: 0.0)
    trace = _run_modes(pad, 1.0, system=False)
    assert all(mode is DriveMode.DISARMED for t, mode, _ in trace if t < 0.2)
    assert trace[-1][1:] == (DriveMode.MANUAL, Source.DRIVER)
    auto = SimGamepad(
        follower(), view=lambda: DriverView(1.0, 0.0, 0.0, 0.0), clock=lambda: 0.0, script=ArmScript(mode="auto")
    )
    assert _run_modes(auto, 1.0)[-1][1:] == (DriveMode.AUTO, Source.SYSTEM)


def test_a_dropout_disarms_and_the_driver_arms_again_after_it() -> None:
    pad = SimGamepad(
        follower(),
        view=lambda: DriverView(1.0, 0.0, 0.0, 0.0),
        clock=lambda: 0.0,
        script=ArmScript(mode="assist"),
        dropouts=[(2.0, 0.5)],
    )
    assert not pad.connected_at(2.2) and pad.snapshot(2.2).connected is False
    trace = dict((round(t, 2), mode) for t, mode, _ in _run_modes(pad, 4.0))
    assert trace[1.9] is DriveMode.ASSIST and trace[2.1] is DriveMode.DISARMED
    assert trace[2.9] is DriveMode.DISARMED  # back at 2.5, arms at 3.0
    assert trace[4.0] is DriveMode.ASSIST


def test_an_inattentive_driver_in_auto_brakes_the_car_through_the_deadman() -> None:
    driver = InattentiveDriver(follower(), first_s=1.0, every_s=3.0, lapse_s=1.0)
    pad = SimGamepad(
        driver, view=lambda: DriverView(1.0, 0.0, 0.0, 1.0), clock=lambda: 0.0, script=ArmScript(mode="auto")
    )
    trace = dict((round(t, 2), (mode, source)) for t, mode, source in _run_modes(pad, 2.5))
    assert trace[0.9] == (DriveMode.AUTO, Source.SYSTEM)
    assert trace[1.5] == (DriveMode.AUTO, Source.NONE)  # let go: the deadman is released, the car brakes
    assert trace[2.5] == (DriveMode.AUTO, Source.SYSTEM)


def test_route_follower_drives_a_curve_closed_loop() -> None:
    # A kinematic bicycle (rear axle reference) driven by the follower's sticks through MANUAL.
    arc = [(3.0 * math.sin(a), 3.0 - 3.0 * math.cos(a)) for a in (i * math.pi / 60 for i in range(61))]
    route = Path([(-2.0, 0.0), *arc])
    driver = follower(route, speed_mps=1.0)
    x, y, yaw, v = -2.0, 0.2, 0.0, 0.0
    modes = DriverModes(ModesConfig(), max_steer_rad=MAX_STEER_RAD, max_duty=0.8)
    pad = SimGamepad(driver, view=lambda: DriverView(x, y, yaw, v), clock=lambda: 0.0)
    worst_m = 0.0
    for k in range(2500):
        now_s, dt_s = k * 0.01, 0.01
        out = modes.step(now_s, pad=pad.snapshot(now_s), system=None)
        # duty -> acceleration, brake share -> deceleration: a crude motor, enough for the driver loop.
        accel = 8.0 * out.duty - 4.0 * out.brake_share * (1.0 if v > 0 else 0.0) - 0.5 * v
        v = max(0.0, v + accel * dt_s)
        x += v * math.cos(yaw) * dt_s
        y += v * math.sin(yaw) * dt_s
        yaw += v / WHEELBASE_M * math.tan(out.steer_angle_rad) * dt_s
        if now_s > 3.0:
            worst_m = max(worst_m, route.project(x, y).distance_m)
    assert route.project(x, y).s_m > route.length_m - 0.3 and v < 0.05
    assert worst_m < 0.15


def test_built_from_the_simulators_parts() -> None:
    truth = SimTruth(1.0, 2.0, 3.0, 0.5, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0, 0.0, 0.3, 0)
    assert view_of(truth) == DriverView(2.0, 3.0, 0.5, -1.0) and view_of(None) is None
    scene = SimScene(0.0, "room", (1.0,), (2.0,), (Polygon((0.0, 1.0, 1.0), (0.0, 0.0, 1.0)),), ())
    targets = scene_targets(scene, spacing_m=1.0)
    assert targets[0] == (1.0, 2.0) and (1.0, 1.0) in targets and len(targets) == 1 + 4
    kinds = {
        name: type(
            driver_model(
                name, path=STRAIGHT, targets=targets, wheelbase_m=0.26, max_steer_rad=0.4, target_speed_mps=1.0
            )
        )
        for name in DRIVER_MODELS
    }
    assert kinds == {
        "hands_off": HandsOff,
        "route": RouteFollower,
        "inattentive": InattentiveDriver,
        "adversarial": AdversarialDriver,
    }
    with pytest.raises(ValueError, match="no driver model"):
        driver_model(
            "reckless", path=STRAIGHT, targets=targets, wheelbase_m=0.26, max_steer_rad=0.4, target_speed_mps=1.0
        )


def test_a_watching_driver_arms_again_every_period_without_forcing_the_sticks() -> None:
    script = ArmScript(mode="assist", rearm_every_s=2.0)
    first = (script.arm_at_s,)
    assert script.buttons(0.25, first) == (frozenset({"arm"}), True)
    assert script.buttons(0.45, first) == (frozenset({"assist"}), True)
    assert script.buttons(1.0, first) == (frozenset(), False)
    assert script.buttons(2.25, first) == (frozenset({"arm"}), False)  # the sticks stay the model's
    assert script.buttons(4.45, first) == (frozenset({"assist"}), False)
    assert ArmScript().buttons(2.25, first) == (frozenset(), False)  # no re-arming unless asked
    hands_off = HandsOff().act(1.0, None)
    assert (hands_off.steer, hands_off.throttle, hands_off.buttons) == (0.0, 0.0, frozenset({"deadman"}))
