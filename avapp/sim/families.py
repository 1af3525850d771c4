"""Scenario families: scenarios drawn from a seed, one family name, a new layout per ``--seed``.

``adversarial``: a walled room (5 m x 4 m) with walls of cones and boxes
at random places and headings, the car at a random pose clear of them, and
the adversarial driver at the pad in MANUAL (``avapp.sim.gamepad``): full
throttle at the nearest thing ahead, and when the car has been held still,
a try to get away (full lock one way or the other, or reverse). Everything
in the room is on the course's map, as a surveyed room would be; the
collision watchdog has to stop the car before each of them, every time, and
let it go again.

``adversarial-unmapped``: the same rooms (one seed, one room), but only
the room's outer walls are on the course's map, as a surveyed room's walls
would be (they stand where the survey put them); the boxes were put there
after the survey. Only stereo depth (``[stereo]``, on the rendered cameras)
can tell the watchdog where they are (``map_outlines``: what a family's
room has on the map). The cones are perceived as in ``adversarial``.

Runs of a family are judged by ``judge_run``: collisions, the stops, and
whether the car moved again after each.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from avapp.sim.scenario import Box, Pose2D, Scenario, Wall, resample_polyline

FloatArray = npt.NDArray[np.float64]


def all_outlines(scenario: Scenario) -> tuple[FloatArray, ...]:
    """Every box and wall of a scenario (the surveyed room of ``adversarial``; what its driver sees)."""
    from avapp.safety.obstacle_map import wall_outline

    return (
        *(box.corners_xy() for box in scenario.obstacles),
        *(wall_outline(w.x1_m, w.y1_m, w.x2_m, w.y2_m, w.thickness_m) for w in scenario.walls),
    )


@dataclass(frozen=True)
class Family:
    description: str
    build: Callable[[int], Scenario]
    # What of a room is on the course's map (the watchdog's): closed outlines in map, m.
    map_outlines: Callable[[Scenario], tuple[FloatArray, ...]] = all_outlines


ROOM_M = (5.0, 4.0)
WALL_THICKNESS_M = 0.1
# The r2g's body box: 0.43 x 0.19 m (avapp.profiles); the start keeps this much clear of anything.
START_CLEARANCE_M = 0.6


def _points_of(cones: FloatArray, boxes: list[Box], walls: list[Wall]) -> FloatArray:
    """Everything in the room as points every 5 cm (for the clearance checks)."""
    from avapp.safety.obstacle_map import wall_outline
    from avapp.safety.watchdog import outline_samples

    parts = [cones.reshape(-1, 2)]
    parts += [outline_samples(b.corners_xy(), 0.05) for b in boxes]
    parts += [outline_samples(wall_outline(w.x1_m, w.y1_m, w.x2_m, w.y2_m, w.thickness_m), 0.05) for w in walls]
    return np.vstack(parts)


def _clear(points: FloatArray, x_m: float, y_m: float, radius_m: float) -> bool:
    return bool(len(points) == 0 or np.min(np.hypot(points[:, 0] - x_m, points[:, 1] - y_m)) >= radius_m)


def adversarial(seed: int) -> Scenario:
    """One room of the adversarial family, drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    w, h = ROOM_M
    t = WALL_THICKNESS_M
    walls = [
        Wall(0.0, -t / 2, w, -t / 2, t),
        Wall(w + t / 2, 0.0, w + t / 2, h, t),
        Wall(w, h + t / 2, 0.0, h + t / 2, t),
        Wall(-t / 2, h, -t / 2, 0.0, t),
    ]
    cones: list[tuple[float, float]] = []
    boxes: list[Box] = []
    placed: list[tuple[float, float]] = []  # centres of what is in the room, kept apart

    def free_spot(margin_m: float, apart_m: float) -> tuple[float, float] | None:
        for _ in range(200):
            x, y = rng.uniform(margin_m, w - margin_m), rng.uniform(margin_m, h - margin_m)
            if all(math.hypot(x - px, y - py) >= apart_m for px, py in placed):
                placed.append((x, y))
                return x, y
        return None  # the room is full: one thing fewer

    for _ in range(int(rng.integers(2, 4))):  # walls of cones, 5 to 8 cones 12 cm apart
        n = int(rng.integers(5, 9))
        spot = free_spot(0.8, 1.2)
        if spot is None:
            continue
        cx, cy = spot
        yaw = rng.uniform(0.0, math.pi)
        offsets = (np.arange(n) - (n - 1) / 2) * 0.12
        cones += [(cx + o * math.cos(yaw), cy + o * math.sin(yaw)) for o in offsets]
    for _ in range(int(rng.integers(2, 4))):  # boxes of 25 to 50 cm
        spot = free_spot(0.7, 1.2)
        if spot is None:
            continue
        cx, cy = spot
        boxes.append(
            Box(cx, cy, float(rng.uniform(0.25, 0.5)), float(rng.uniform(0.25, 0.5)), float(rng.uniform(0, math.pi)))
        )
    cones_xy = np.array(cones, dtype=np.float64)
    points = _points_of(cones_xy, boxes, walls)
    for _ in range(500):
        sx, sy = rng.uniform(0.5, w - 0.5), rng.uniform(0.5, h - 0.5)
        if _clear(points, sx, sy, START_CLEARANCE_M):
            break
    else:  # pragma: no cover - the room is roomy
        raise RuntimeError(f"seed {seed}: no clear start")
    start = Pose2D(float(sx), float(sy), float(rng.uniform(-math.pi, math.pi)))
    # A loop round the room: the scenario's route (the adversarial driver ignores it; ASSIST would follow it).
    inset = 0.6
    loop = np.array([[inset, inset], [w - inset, inset], [w - inset, h - inset], [inset, h - inset], [inset, inset]])
    route_xy = resample_polyline(loop, 0.05)
    route_xy.setflags(write=False)
    cones_xy.setflags(write=False)
    return Scenario(
        name="adversarial",
        description="full throttle at cone walls, boxes and walls in a room",
        vehicle="r2g",
        top_speed_mps=2.0,
        start=start,
        route_xy=route_xy,
        cones_xy=cones_xy,
        obstacles=tuple(boxes),
        walls=tuple(walls),
        max_duration_s=20.0,
        goal_tolerance_m=0.3,
        route_spacing_m=0.05,
        driver="adversarial",
        driver_mode="manual",
    )


def adversarial_unmapped(seed: int) -> Scenario:
    """The room of ``adversarial(seed)``, its boxes off the map (``outer_walls_only``)."""
    room = adversarial(seed)
    return replace(
        room,
        name="adversarial-unmapped",
        description="full throttle at cone walls and boxes off the map (stereo sees them) in a mapped room",
    )


def outer_walls_only(scenario: Scenario) -> tuple[FloatArray, ...]:
    """The room's four outer walls (the first four, as ``adversarial`` builds them): nothing in the room."""
    from avapp.safety.obstacle_map import wall_outline

    return tuple(wall_outline(w.x1_m, w.y1_m, w.x2_m, w.y2_m, w.thickness_m) for w in scenario.walls[:4])


FAMILIES: dict[str, Family] = {
    "adversarial": Family(
        "full throttle at cone walls, mapped boxes and walls in a room; a new room and start per --seed", adversarial
    ),
    "adversarial-unmapped": Family(
        "the adversarial rooms with their boxes off the map, seen by stereo alone (benchmarks.adversarial"
        " --stereo-only); a new room and start per --seed",
        adversarial_unmapped,
        outer_walls_only,
    ),
}


def course_map_outlines(scenario: Scenario) -> tuple[FloatArray, ...]:
    """What the course's map (the watchdog's) has of a scenario: its family's ``map_outlines``, else everything."""
    family = FAMILIES.get(scenario.name)
    return (family.map_outlines if family is not None else all_outlines)(scenario)


@dataclass(frozen=True)
class RunJudgement:
    """What a family's run shows: collisions, stops, and how long the car stood after each."""

    collisions: int
    stops: int  # the watchdog braked or capped the car to standstill
    recovered: int  # stops after which the car moved again
    unrecovered_s: tuple[float, ...]  # the stops it did not move on from: when they began (s)
    vetoes: int  # ticks on which the watchdog changed the command
    top_speed_mps: float
    stops_s: tuple[float, ...] = ()  # when each stop began (s)

    @property
    def ok(self) -> bool:
        return self.collisions == 0 and not self.unrecovered_s


def judge_run(run_dir: Path, *, moving_mps: float = 0.1, still_mps: float = 0.02, grace_s: float = 3.0) -> RunJudgement:
    """Read a run's log: each standstill the watchdog caused, and whether the car moved again after it.

    A stop that began within ``grace_s`` of the run's end counts as recovered
    (the run ended before the driver could try again).
    """
    import json

    from avapp.runlog import read_messages

    summary = json.loads((run_dir / "summary.json").read_text())
    speeds: list[tuple[float, float]] = []
    vetoed: list[float] = []
    for m in read_messages(run_dir / "log.mcap", topics={"sim_truth", "collision_verdict"}):
        msg = m.message
        if m.topic == "sim_truth":
            speeds.append((m.log_time_s, math.hypot(msg.vx_mps, msg.vy_mps)))
        elif any(r in ("collision_brake", "collision_limited", "collision_steer") for r in msg.reasons):
            vetoed.append(m.log_time_s)
    end_s = speeds[-1][0] if speeds else 0.0
    stops: list[float] = []
    recovered = 0
    unrecovered: list[float] = []
    moving = False
    veto_i = 0
    last_veto_s = -math.inf
    for t_s, v in speeds:
        while veto_i < len(vetoed) and vetoed[veto_i] <= t_s:
            last_veto_s = vetoed[veto_i]
            veto_i += 1
        if v >= moving_mps:
            if stops and len(stops) > recovered + len(unrecovered):
                recovered += 1
            moving = True
        elif moving and v <= still_mps and t_s - last_veto_s <= 0.5:
            stops.append(t_s)
            moving = False
    pending = len(stops) - recovered
    if pending:
        # At most the last stop can be open: every earlier one was followed by motion.
        if end_s - stops[-1] <= grace_s:
            recovered += 1
        else:
            unrecovered.append(stops[-1])
    return RunJudgement(
        collisions=int(summary["collisions"]),
        stops=len(stops),
        recovered=recovered,
        unrecovered_s=tuple(unrecovered),
        vetoes=len(vetoed),
        top_speed_mps=max((v for _, v in speeds), default=0.0),
        stops_s=tuple(stops),
    )


@dataclass(frozen=True)
class StopAt:
    """What a stop was made at: the nearest thing in the room to the car's body when it began."""

    stamp_s: float
    kind: str  # "box", "cone" or "wall"
    index: int  # into the scenario's obstacles, cones or walls
    clearance_m: float  # from the body box to it


def stops_at(run_dir: Path, scenario: Scenario, stops_s: tuple[float, ...]) -> list[StopAt]:
    """The nearest box, cone or wall to the body at each stop (``judge_run``'s ``stops_s``), from the sim's truth."""
    from avapp.profiles import PROFILES
    from avapp.runlog import read_messages
    from avapp.safety.obstacle_map import wall_outline
    from avapp.safety.watchdog import outline_samples

    vehicle = PROFILES[scenario.vehicle]
    half_l, half_w = vehicle.body_length_m / 2.0, vehicle.body_width_m / 2.0
    things: list[tuple[str, int, FloatArray, float]] = [
        ("box", i, outline_samples(b.corners_xy(), 0.01), 0.0) for i, b in enumerate(scenario.obstacles)
    ]
    things += [("cone", i, c.reshape(1, 2), 0.025) for i, c in enumerate(scenario.cones_xy)]
    things += [
        ("wall", i, outline_samples(wall_outline(w.x1_m, w.y1_m, w.x2_m, w.y2_m, w.thickness_m), 0.01), 0.0)
        for i, w in enumerate(scenario.walls)
    ]
    poses: list[tuple[float, float, float, float]] = [
        (m.log_time_s, m.message.x_m, m.message.y_m, m.message.yaw_rad)
        for m in read_messages(run_dir / "log.mcap", topics={"sim_truth"})
    ]
    out = []
    for stop_s in stops_s:
        _, x, y, yaw = min(poses, key=lambda p: abs(p[0] - stop_s))
        c, s = math.cos(yaw), math.sin(yaw)
        best = (math.inf, "", -1)
        for kind, index, xy, radius in things:
            dx, dy = xy[:, 0] - x, xy[:, 1] - y
            bx, by = c * dx + s * dy, -s * dx + c * dy
            gap = np.hypot(np.maximum(np.abs(bx) - half_l, 0.0), np.maximum(np.abs(by) - half_w, 0.0)) - radius
            best = min(best, (float(gap.min()), kind, index))
        out.append(StopAt(stop_s, best[1], best[2], best[0]))
    return out
