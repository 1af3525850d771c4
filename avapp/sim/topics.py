"""The simulator's own topics: ground truth and the scene, for scoring and plots.

No node of the car reads them: the truth estimator and the truth cone source
stand in for the car's sensors only on the ``sim`` platform, and the report
scores a run against them.
"""

from __future__ import annotations

from dataclasses import dataclass

from avapp.messages import FRAME_MAP
from avapp.topics import TopicSpec


@dataclass(frozen=True, slots=True)
class SimTruth:
    """The true state of the simulated car (see ``avapp.sim.world.CarState``).

    Pose at the CG in map, velocities in base_link; ``clearance_m`` is the
    distance from the car's body to the nearest thing, ``collisions`` the
    contacts counted since the start.
    """

    stamp_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    yaw_rate_radps: float
    steer_angle_rad: float
    wheel_speed_mps: float
    erpm: float
    tachometer: int
    duty_applied: float
    clearance_m: float
    collisions: int
    frame_id: str = FRAME_MAP


@dataclass(frozen=True, slots=True)
class Polygon:
    x_m: tuple[float, ...]
    y_m: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class SimScene:
    """What the simulated world holds besides the car; published once at start."""

    stamp_s: float
    scenario: str
    cones_x_m: tuple[float, ...]
    cones_y_m: tuple[float, ...]
    obstacles: tuple[Polygon, ...]
    walls: tuple[Polygon, ...]
    frame_id: str = FRAME_MAP


SIM_TRUTH = TopicSpec("sim_truth", SimTruth, 100.0, "plant", "true state of the simulated car")
SIM_SCENE = TopicSpec("sim_scene", SimScene, None, "sim", "cones, obstacles and walls of the scenario; once")
