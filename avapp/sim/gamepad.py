"""A scripted gamepad for the simulator: a driver model behind the ``Gamepad`` interface.

The simulated driver watches the car (``DriverView``: the pose and speed a
person beside the track sees; the platform hands it the simulator's truth)
and moves the sticks the way one kind of driver would:

- ``RouteFollower``: drives the route, pure pursuit on the steering stick and
  a proportional throttle / brake towards a target speed;
- ``InattentiveDriver``: a route follower who now and then lets go of
  everything (sticks, triggers and the deadman) for a while;
- ``AdversarialDriver``: aims at the nearest target ahead (cones, the corners
  and edges of boxes and walls) at full throttle: what the collision watchdog
  has to stop.

``ArmScript`` presses the arm button shortly after the start (so a sim run
drives off by itself, as ``make sim`` expects), again after each pad
dropout, and optionally a mode button (``assist``, ``auto``) after arming;
the sticks stay neutral while it does, or arming would be refused.

Every policy is pure: ``act(now_s, view)``; ``SimGamepad.snapshot(now_s)``
is the reading at ``now_s``.
"""

from __future__ import annotations

import itertools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from avapp.drivers.base import Gamepad, GamepadState
from avapp.pipeline.path import Path, wrap_angle
from avapp.sim.topics import SimScene, SimTruth


@dataclass(frozen=True, slots=True)
class DriverView:
    """What the driver sees of the car: pose in map (m, rad) and speed (m/s)."""

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float

    @property
    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.x_m, self.y_m, self.yaw_rad, self.speed_mps))


@dataclass(frozen=True, slots=True)
class Sticks:
    """One pad position: steer +1 = full left, throttle 0..1 drives, -1..0 brakes; buttons held."""

    steer: float
    throttle: float
    buttons: frozenset[str] = frozenset()


NEUTRAL = Sticks(0.0, 0.0)


def _unit(value: float) -> float:
    return min(1.0, max(-1.0, value)) if math.isfinite(value) else 0.0


class DriverModel(ABC):
    """A driver: where the sticks are at ``now_s`` for what the driver sees."""

    @abstractmethod
    def act(self, now_s: float, view: DriverView | None) -> Sticks:
        """``view`` is None when the driver cannot see the car (nothing to go by: hands off)."""


class RouteFollower(DriverModel):
    """Pure pursuit along ``path`` at ``target_speed_mps``, holding ``hold`` (e.g. the deadman)."""

    def __init__(
        self,
        path: Path,
        *,
        wheelbase_m: float,
        max_steer_rad: float,
        target_speed_mps: float,
        lookahead_m: float = 0.8,
        throttle_per_mps: float = 0.6,
        hold: frozenset[str] = frozenset({"deadman"}),
    ) -> None:
        self.path = path
        self.wheelbase_m = wheelbase_m
        self.max_steer_rad = max_steer_rad
        self.target_speed_mps = target_speed_mps
        self.lookahead_m = lookahead_m
        self.throttle_per_mps = throttle_per_mps
        self.hold = hold

    def act(self, now_s: float, view: DriverView | None) -> Sticks:
        if view is None or not view.finite:
            return NEUTRAL
        near = self.path.project(view.x_m, view.y_m)
        if near.s_m >= self.path.length_m - 1e-3:
            return Sticks(0.0, -1.0, self.hold)  # the route's end: brake and stay
        gx, gy = self.path.point_at(near.s_m + self.lookahead_m)
        alpha_rad = wrap_angle(math.atan2(gy - view.y_m, gx - view.x_m) - view.yaw_rad)
        distance_m = max(math.hypot(gx - view.x_m, gy - view.y_m), 1e-6)
        steer_rad = math.atan2(2.0 * self.wheelbase_m * math.sin(alpha_rad), distance_m)
        throttle = self.throttle_per_mps * (self.target_speed_mps - view.speed_mps)
        return Sticks(_unit(steer_rad / self.max_steer_rad), _unit(throttle), self.hold)


class HandsOff(DriverModel):
    """The driver of an engaged car: sticks and triggers at rest, the deadman held (for AUTO)."""

    def __init__(self, hold: frozenset[str] = frozenset({"deadman"})) -> None:
        self.hold = hold

    def act(self, now_s: float, view: DriverView | None) -> Sticks:
        return Sticks(0.0, 0.0, self.hold)


class InattentiveDriver(DriverModel):
    """A route follower who lets go of everything for ``lapse_s`` every ``every_s``, first at ``first_s``."""

    def __init__(self, attentive: DriverModel, *, first_s: float = 5.0, every_s: float = 8.0, lapse_s: float = 2.0):
        if not (every_s > lapse_s > 0):
            raise ValueError(f"need every_s > lapse_s > 0, got {every_s=}, {lapse_s=}")
        self.attentive = attentive
        self.first_s = first_s
        self.every_s = every_s
        self.lapse_s = lapse_s

    def lapsed(self, now_s: float) -> bool:
        return now_s >= self.first_s and (now_s - self.first_s) % self.every_s < self.lapse_s

    def act(self, now_s: float, view: DriverView | None) -> Sticks:
        return NEUTRAL if self.lapsed(now_s) else self.attentive.act(now_s, view)


class AdversarialDriver(DriverModel):
    """Full throttle at the nearest target within ``field_of_view_rad`` ahead; else turn towards the nearest.

    ``targets`` are points in map: cones, and points along the edges of boxes
    and walls (``outline_points``). Held still for ``stuck_after_s`` (the
    watchdog stopped the car), the driver tries to get away for
    ``escape_s``, one way after another (``ESCAPES``: reverse straight or
    half-turned, forward at half or full lock) until one moves the car;
    then goes for the nearest target ahead again. A car that can never get
    away is what the family's judgement looks for.
    """

    _REVERSE = frozenset({"reverse"})
    ESCAPES: tuple[Sticks, ...] = (
        Sticks(0.0, 1.0, _REVERSE),
        Sticks(1.0, 1.0),
        Sticks(0.5, 1.0, _REVERSE),
        Sticks(-1.0, 1.0),
        Sticks(-0.5, 1.0, _REVERSE),
        Sticks(0.5, 1.0),
        Sticks(-0.5, 1.0),
    )

    def __init__(
        self,
        targets: Sequence[tuple[float, float]],
        *,
        max_steer_rad: float,
        field_of_view_rad: float = math.radians(60.0),
        hold: frozenset[str] = frozenset(),
        stuck_after_s: float = 0.6,
        escape_s: float = 1.0,
        still_mps: float = 0.05,
    ) -> None:
        if not targets:
            raise ValueError("an adversarial driver needs at least one target")
        self.targets = tuple(targets)
        self.max_steer_rad = max_steer_rad
        self.field_of_view_rad = field_of_view_rad
        self.hold = hold
        self.stuck_after_s = stuck_after_s
        self.escape_s = escape_s
        self.still_mps = still_mps
        self._still_since_s: float | None = None
        self._escape_until_s = -math.inf
        self._escape: Sticks = NEUTRAL
        self._escape_moved = False
        self.escapes = 0  # how many times the driver tried to get away

    def act(self, now_s: float, view: DriverView | None) -> Sticks:
        if view is None or not view.finite:
            return NEUTRAL
        if now_s < self._escape_until_s:
            self._escape_moved |= abs(view.speed_mps) >= 2 * self.still_mps
            return Sticks(self._escape.steer, self._escape.throttle, self._escape.buttons | self.hold)
        if self._escape_until_s > -math.inf and not self._escape_moved:
            return self._next_escape(now_s)  # that way was blocked too: the next one at once
        if abs(view.speed_mps) < self.still_mps:
            if self._still_since_s is None:
                self._still_since_s = now_s
            elif now_s - self._still_since_s >= self.stuck_after_s:
                return self._next_escape(now_s)
        else:
            self._still_since_s = None
        self._escape_until_s = -math.inf
        return self.aim(view)

    def _next_escape(self, now_s: float) -> Sticks:
        self._escape = self.ESCAPES[self.escapes % len(self.ESCAPES)]
        self.escapes += 1
        self._escape_until_s = now_s + self.escape_s
        self._escape_moved = False
        self._still_since_s = None
        return Sticks(self._escape.steer, self._escape.throttle, self._escape.buttons | self.hold)

    def aim(self, view: DriverView) -> Sticks:
        best: tuple[float, float] | None = None  # (distance, bearing) of the nearest target ahead
        nearest: tuple[float, float] | None = None
        for tx, ty in self.targets:
            distance_m = math.hypot(tx - view.x_m, ty - view.y_m)
            bearing_rad = wrap_angle(math.atan2(ty - view.y_m, tx - view.x_m) - view.yaw_rad)
            if nearest is None or distance_m < nearest[0]:
                nearest = (distance_m, bearing_rad)
            if abs(bearing_rad) <= self.field_of_view_rad / 2 and (best is None or distance_m < best[0]):
                best = (distance_m, bearing_rad)
        assert nearest is not None
        bearing_rad = (best or nearest)[1]
        return Sticks(_unit(bearing_rad / self.max_steer_rad), 1.0, self.hold)


def outline_points(
    xs: Sequence[float], ys: Sequence[float], *, spacing_m: float = 0.25, closed: bool = True
) -> list[tuple[float, float]]:
    """Points every ``spacing_m`` along a polygon's (or polyline's) edges, its corners included."""
    corners = list(zip(xs, ys, strict=True))
    edges = list(itertools.pairwise([*corners, corners[0]] if closed and corners else corners))
    points: list[tuple[float, float]] = []
    for (x0, y0), (x1, y1) in edges:
        n = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / spacing_m))
        points += [(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n) for k in range(n)]
    if not closed and corners:
        points.append(corners[-1])
    return points


@dataclass(frozen=True)
class ArmScript:
    """When the scripted driver presses arm (and a mode button); the sticks are neutral meanwhile."""

    arm_at_s: float = 0.2
    press_s: float = 0.1
    mode: str | None = None  # "assist", "auto" or None (stay in MANUAL)
    rearm_after_s: float = 0.5  # after a pad dropout ends
    # A driver watching the car arms it again this often (None: never); a press
    # on an armed car changes nothing, and arming is refused while a fault stands.
    rearm_every_s: float | None = None

    def buttons(self, now_s: float, arm_times_s: Sequence[float]) -> tuple[frozenset[str], bool]:
        """The buttons pressed at ``now_s`` and whether the sticks must be neutral."""
        for start_s in arm_times_s:
            pressed = self._press(now_s - start_s)
            if pressed is not None:
                return pressed, True
        if self.rearm_every_s is not None and arm_times_s and now_s > arm_times_s[0]:
            # The watching driver's presses leave the sticks where the driver model has them.
            pressed = self._press((now_s - arm_times_s[0]) % self.rearm_every_s)
            if pressed is not None:
                return pressed, False
        return frozenset(), False

    def _press(self, t_s: float) -> frozenset[str] | None:
        """What a press sequence started ``t_s`` ago holds now: arm, a pause, the mode; None when over."""
        if 0.0 <= t_s < self.press_s:
            return frozenset({"arm"})
        if self.mode is not None and 2 * self.press_s <= t_s < 3 * self.press_s:
            return frozenset({self.mode})
        if 0.0 <= t_s < 3 * self.press_s:
            return frozenset()
        return None


class SimGamepad(Gamepad):
    """The scripted pad: ``model`` moves the sticks, ``script`` arms; ``dropouts`` are (start, duration) windows.

    ``view`` returns what the driver sees now (None before the car exists);
    ``clock`` is the app's clock, for ``read``.
    """

    def __init__(
        self,
        model: DriverModel,
        *,
        view: Callable[[], DriverView | None],
        clock: Callable[[], float],
        script: ArmScript | None = None,
        dropouts: Sequence[tuple[float, float]] = (),
    ) -> None:
        self.model = model
        self.script = script if script is not None else ArmScript()
        self.dropouts = tuple(dropouts)
        self._view = view
        self._clock = clock
        # What the driver felt: (time, strong, weak, duration) of every rumble asked for.
        self.rumbles: list[tuple[float, float, float, float]] = []
        rearm_s = self.script.rearm_after_s
        self.arm_times_s = (
            self.script.arm_at_s,
            *(start_s + length_s + rearm_s for start_s, length_s in self.dropouts),
        )

    def connected_at(self, now_s: float) -> bool:
        return not any(start_s <= now_s < start_s + duration_s for start_s, duration_s in self.dropouts)

    def snapshot(self, now_s: float) -> GamepadState:
        """The pad at ``now_s``."""
        if not self.connected_at(now_s):
            return GamepadState(now_s, 0.0, 0.0, frozenset(), False)
        pressed, neutral = self.script.buttons(now_s, self.arm_times_s)
        sticks = NEUTRAL if neutral else self.model.act(now_s, self._view())
        return GamepadState(now_s, _unit(sticks.steer), _unit(sticks.throttle), sticks.buttons | pressed, True)

    async def read(self) -> GamepadState:
        """The pad now: a scripted pad changes all the time, every read is a new sample."""
        return self.snapshot(self._clock())

    def rumble(self, strong: float, weak: float, duration_s: float) -> bool:
        """A pad with force feedback, while connected: the rumble is recorded."""
        now_s = self._clock()
        if not self.connected_at(now_s):
            return False
        self.rumbles.append((now_s, strong, weak, duration_s))
        return True


# --- building one from the simulator's parts (for the sim platform) ---


def view_of(truth: SimTruth | None) -> DriverView | None:
    """What a person beside the track sees of the simulated car."""
    if truth is None:
        return None
    return DriverView(
        truth.x_m, truth.y_m, truth.yaw_rad, math.copysign(math.hypot(truth.vx_mps, truth.vy_mps), truth.vx_mps)
    )


def scene_targets(scene: SimScene, *, spacing_m: float = 0.25) -> list[tuple[float, float]]:
    """The adversarial driver's targets: every cone and points along every box and wall."""
    targets = list(zip(scene.cones_x_m, scene.cones_y_m, strict=True))
    for polygon in (*scene.obstacles, *scene.walls):
        targets += outline_points(polygon.x_m, polygon.y_m, spacing_m=spacing_m)
    return targets


DRIVER_MODELS: tuple[str, ...] = ("hands_off", "route", "inattentive", "adversarial")


def driver_model(
    name: str,
    *,
    path: Path,
    targets: Sequence[tuple[float, float]],
    wheelbase_m: float,
    max_steer_rad: float,
    target_speed_mps: float,
) -> DriverModel:
    """The driver model called ``name`` (``DRIVER_MODELS``)."""
    route = RouteFollower(path, wheelbase_m=wheelbase_m, max_steer_rad=max_steer_rad, target_speed_mps=target_speed_mps)
    if name == "hands_off":
        return HandsOff()
    if name == "route":
        return route
    if name == "inattentive":
        return InattentiveDriver(route)
    if name == "adversarial":
        return AdversarialDriver(targets, max_steer_rad=max_steer_rad)
    raise ValueError(f"no driver model {name!r} (known: {', '.join(DRIVER_MODELS)})")
