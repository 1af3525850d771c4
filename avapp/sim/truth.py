"""Ground-truth sources, simulator only (``perception = "truth"``, ``estimator = "truth"``).

They stand where the camera pipeline and cone localization will stand, and
read the simulator's true state, degraded to look like the real thing:

- ``TruthConeSource``: cones within the range and field of view of four
  cameras (front, rear, left, right), with position noise that grows with
  distance (as inverse perspective projection's does) and random misses.
- ``TruthStateEstimator``: the car's true pose and velocities with small
  white noise.

Both take a seeded ``numpy.random.Generator``, so runs are reproducible.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from avapp.config import TruthEstimatorConfig, TruthPerceptionConfig
from avapp.messages import FRAME_MAP, Cone, ConeDetections, VehicleState

if TYPE_CHECKING:
    from avapp.sim.topics import SimTruth

# Camera yaw in base_link: front, left, rear, right.
CAMERA_YAWS_RAD: dict[str, float] = {
    "front": 0.0,
    "left": math.pi / 2,
    "rear": math.pi,
    "right": -math.pi / 2,
}


class TruthConeSource:
    """Cones the four cameras would see, in base_link."""

    def __init__(
        self,
        cones_xy: npt.NDArray[Any],
        config: TruthPerceptionConfig,
        rng: np.random.Generator,
        *,
        positions: Callable[[], npt.NDArray[np.float64]] | None = None,
    ) -> None:
        self.cones_xy = np.asarray(cones_xy, dtype=float).reshape(-1, 2)
        self.config = config
        self.rng = rng
        # Where the cones are now (a pushed or knocked cone is seen where it lies).
        self._positions = positions
        self._half_fov_rad = math.radians(config.camera_fov_deg) / 2
        self._camera_yaws_rad = np.array(list(CAMERA_YAWS_RAD.values()), dtype=np.float64)[:, None]

    def step(self, car: SimTruth, now_s: float) -> ConeDetections:
        if self._positions is not None:
            self.cones_xy = np.asarray(self._positions(), dtype=float).reshape(-1, 2)
        if not len(self.cones_xy):
            return ConeDetections(now_s, (), "truth")
        cos_yaw, sin_yaw = math.cos(car.yaw_rad), math.sin(car.yaw_rad)
        dx = self.cones_xy[:, 0] - car.x_m
        dy = self.cones_xy[:, 1] - car.y_m
        x_body = cos_yaw * dx + sin_yaw * dy
        y_body = -sin_yaw * dx + cos_yaw * dy
        distance = np.hypot(x_body, y_body)
        # The cameras' fields of view, for the cones in range only (an element's
        # value does not depend on which others are in the array).
        near = (distance <= self.config.max_range_m).nonzero()[0]
        bearing = np.arctan2(y_body[near], x_body[near])
        # All four cameras at once, a row each.
        turned = np.exp(1j * (bearing - self._camera_yaws_rad))
        off_axis = np.abs(np.arctan2(turned.imag, turned.real))  # np.angle, without its wrapper
        seen = np.logical_or.reduce(off_axis <= self._half_fov_rad, axis=0)  # ``any``, without its wrapper
        # Draw the same number of random values every cycle so that the noise
        # sequence does not depend on how many cones happen to be in view.
        misses = self.rng.random(len(distance)) < self.config.miss_probability
        noise = self.rng.standard_normal((len(distance), 2)) * (self.config.noise_per_m * distance)[:, None]
        keep = near[seen & ~misses[near]]  # in view and not missed, in the cones' order
        # The sums as whole arrays, then Python floats: the same values as element by element.
        xs = (x_body[keep] + noise[keep, 0]).tolist()
        ys = (y_body[keep] + noise[keep, 1]).tolist()
        cones = tuple([Cone(x, y) for x, y in zip(xs, ys, strict=True)])
        return ConeDetections(now_s, cones, "truth")


# The truth estimator's steps whose noise is drawn at once.
_DRAW_BLOCK_STEPS = 64


class TruthStateEstimator:
    """The simulator's true state, with small white noise, in the map frame."""

    def __init__(self, config: TruthEstimatorConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        # The normal draws, taken from the generator a block at a time: the same values in the same
        # order as six per step (a generator fills an array one value after the other), at less cost.
        self._draws: list[float] = []
        self._next_draw = 0

    def step(self, car: SimTruth, now_s: float) -> VehicleState:
        c = self.config
        i = self._next_draw
        if i + 6 > len(self._draws):
            self._draws, i = self.rng.standard_normal(6 * _DRAW_BLOCK_STEPS).tolist(), 0
        n0, n1, n2, n3, n4, n5 = self._draws[i : i + 6]
        self._next_draw = i + 6
        return VehicleState(
            stamp_s=now_s,
            x_m=car.x_m + c.position_noise_m * n0,
            y_m=car.y_m + c.position_noise_m * n1,
            yaw_rad=car.yaw_rad + c.yaw_noise_rad * n2,
            vx_mps=car.vx_mps + c.velocity_noise_mps * n3,
            vy_mps=car.vy_mps + c.velocity_noise_mps * n4,
            yaw_rate_radps=car.yaw_rate_radps + c.yaw_rate_noise_radps * n5,
            steer_angle_rad=car.steer_angle_rad,
            frame_id=FRAME_MAP,
        )
