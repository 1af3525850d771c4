"""The simulator's stereo cameras: the rig's pairs rendered from the car's true pose.

One ``Camera`` per stereo pair, not per eye: an ELP stereo module is one
USB device that exposes both eyes together and delivers them as one
side-by-side frame (left eye in the left half), and the app's devices and
frames are per camera (``Devices.cameras["front"]``, frame ``camera_front``).
``SimStereoCamera.read()`` returns what the V4L2 driver will: a
``CameraFrame`` of shape (H, 2W, 3) stamped with the capture time;
``avapp.camera.split_side_by_side`` gives the two eyes.

A *pose source* is a callable returning the car's true pose (map frame) and
the capture time on the app's clock, e.g. ``lambda: (Pose2D(s.x_m, s.y_m,
s.yaw_rad), clock.now_s())`` over ``SimWorld.state``. ``read()`` calls it on
the event loop's thread (the world is never read from another thread), then
renders in an executor; ``capture()`` is the same synchronous work for
callers that manage threads themselves. Rendering makes no event-loop call.
A *cone source* (optional) returns where the cones are now, a
``ConeLayout`` (``ConeLayout.of(xy, knocked, yaw)`` from the world's cone
positions and knocked flags); it is read with the pose, on the loop's
thread. Without one the cones stand where the scenario put them.
``read()`` does not pace itself: the node that reads a camera sets the frame
rate (a ``Rate`` trigger), as the car's clock-free drivers leave timing to
the app.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Iterable
from concurrent.futures import Executor
from typing import Any

import numpy as np
import numpy.typing as npt

from avapp.camera import Rig, StereoPair
from avapp.drivers.base import Camera, CameraFrame
from avapp.errors import DriverOperationError
from avapp.sim.render import ConeLayout, EyeView, SceneRenderer
from avapp.sim.scenario import Pose2D

PoseSource = Callable[[], tuple[Pose2D, float]]
ConeSource = Callable[[], ConeLayout]
Image = npt.NDArray[np.uint8]


class RigRenderer:
    """A rig's eyes prepared for rendering in one scene, at the calibrated or a lower resolution.

    ``render_size`` (width, height) renders every eye at that size with its
    camera matrix scaled (``CameraModel.scaled``); the lens and pose stay
    those of the rig files. Preparing an eye intersects its pixel rays with
    the floor (about a second per 1280 x 720 eye).
    """

    def __init__(self, renderer: SceneRenderer, rig: Rig, *, render_size: tuple[int, int] | None = None) -> None:
        self.renderer = renderer
        self.calibrated = rig
        self.rig = rig if render_size is None else rig.scaled(*render_size)
        self.views: dict[str, EyeView] = {eye.name: renderer.eye(eye) for eye in self.rig.eyes}

    def render_eye(
        self,
        name: str,
        pose: Pose2D,
        *,
        sequence: int = 0,
        blur_from: Pose2D | None = None,
        cones: ConeLayout | None = None,
    ) -> Image:
        """One eye's image (H, W, 3) BGR uint8 (``cones``: where the cones are now)."""
        return self.renderer.render(self.views[name], pose, sequence=sequence, blur_from=blur_from, cones=cones)

    def render_pair(
        self,
        pair_name: str,
        pose: Pose2D,
        *,
        sequence: int = 0,
        blur_from: Pose2D | None = None,
        cones: ConeLayout | None = None,
    ) -> Image:
        """A pair's side-by-side frame (H, 2W, 3): both eyes exposed at the same pose."""
        pair = self.rig.pair(pair_name)
        left = self.render_eye(pair.left.name, pose, sequence=sequence, blur_from=blur_from, cones=cones)
        right = self.render_eye(pair.right.name, pose, sequence=sequence, blur_from=blur_from, cones=cones)
        return np.concatenate([left, right], axis=1)


def render_rig(
    rig_renderer: RigRenderer,
    pose: Pose2D,
    *,
    sequence: int = 0,
    executor: Executor | None = None,
    cones: ConeLayout | None = None,
) -> dict[str, Image]:
    """Every eye of the rig at one pose, by eye name (rig order). With ``executor`` the eyes
    render concurrently (each eye's view is used by one task only); the images are the same."""
    names = [eye.name for eye in rig_renderer.rig.eyes]
    if executor is None:
        return {name: rig_renderer.render_eye(name, pose, sequence=sequence, cones=cones) for name in names}
    futures = [executor.submit(rig_renderer.render_eye, name, pose, sequence=sequence, cones=cones) for name in names]
    return {name: future.result() for name, future in zip(names, futures, strict=True)}


class SimStereoCamera(Camera):
    """One stereo camera of the rig in the simulator (see the module docstring).

    ``exposure_time_s`` > 0 with ``SensorStyle.motion_blur_subframes`` > 1
    blurs each frame over the motion of the exposure, extrapolated from the
    last two poses read. ``executor`` runs the rendering (None: the loop's
    default executor). ``cone_source``: where the cones are at each frame.
    """

    def __init__(
        self,
        rig_renderer: RigRenderer,
        pair_name: str,
        pose_source: PoseSource,
        *,
        executor: Executor | None = None,
        exposure_time_s: float = 0.0,
        cone_source: ConeSource | None = None,
    ) -> None:
        super().__init__(pair_name)
        if not (math.isfinite(exposure_time_s) and exposure_time_s >= 0.0):
            raise ValueError(f"exposure_time_s must be finite and >= 0, got {exposure_time_s}")
        self.pair: StereoPair = rig_renderer.rig.pair(pair_name)
        self.rig_renderer = rig_renderer
        self.pose_source = pose_source
        self.executor = executor
        self.exposure_time_s = exposure_time_s
        self.cone_source = cone_source
        self._sequence = 0
        self._last: tuple[Pose2D, float] | None = None
        self._closed = False

    def capture(
        self,
        pose: Pose2D,
        stamp_s: float,
        *,
        sequence: int = 0,
        blur_from: Pose2D | None = None,
        cones: ConeLayout | None = None,
    ) -> CameraFrame:
        """Render the frame of ``pose`` (synchronous; safe in an executor thread)."""
        image = self.rig_renderer.render_pair(self.name, pose, sequence=sequence, blur_from=blur_from, cones=cones)
        return CameraFrame(stamp_s=stamp_s, camera=self.name, image=image, sequence=sequence)

    def _next(self) -> tuple[Pose2D, float, int, Pose2D | None, ConeLayout | None]:
        """Read the pose and cone sources (on the caller's thread) and number the frame."""
        if self._closed:
            raise DriverOperationError(f"camera {self.name}: read after close")
        pose, stamp_s = self.pose_source()
        cones = self.cone_source() if self.cone_source is not None else None
        blur_from = self._exposure_start(pose, stamp_s)
        self._last = (pose, stamp_s)
        sequence = self._sequence
        self._sequence += 1
        return pose, stamp_s, sequence, blur_from, cones

    def _exposure_start(self, pose: Pose2D, stamp_s: float) -> Pose2D | None:
        if self.exposure_time_s <= 0.0 or self._last is None:
            return None
        last_pose, last_stamp_s = self._last
        dt_s = stamp_s - last_stamp_s
        if not dt_s > 0.0:
            return None
        f = self.exposure_time_s / dt_s
        dyaw = math.remainder(pose.yaw_rad - last_pose.yaw_rad, 2.0 * math.pi)
        return Pose2D(
            pose.x_m - f * (pose.x_m - last_pose.x_m),
            pose.y_m - f * (pose.y_m - last_pose.y_m),
            pose.yaw_rad - f * dyaw,
        )

    def grab(self) -> CameraFrame:
        """Read the pose source and render on this thread."""
        pose, stamp_s, sequence, blur_from, cones = self._next()
        return self.capture(pose, stamp_s, sequence=sequence, blur_from=blur_from, cones=cones)

    async def read(self) -> CameraFrame:
        pose, stamp_s, sequence, blur_from, cones = self._next()
        loop = asyncio.get_running_loop()

        def work() -> CameraFrame:
            return self.capture(pose, stamp_s, sequence=sequence, blur_from=blur_from, cones=cones)

        return await loop.run_in_executor(self.executor, work)

    def close(self) -> None:
        self._closed = True


def make_sim_cameras(
    rig_renderer: RigRenderer,
    pose_source: PoseSource,
    *,
    pairs: Iterable[str] | None = None,
    executor: Executor | None = None,
    **options: Any,
) -> dict[str, Camera]:
    """One ``SimStereoCamera`` per pair of the rig (or of ``pairs``), by pair name, for ``Devices.cameras``."""
    names = list(pairs) if pairs is not None else [p.name for p in rig_renderer.rig.pairs]
    return {name: SimStereoCamera(rig_renderer, name, pose_source, executor=executor, **options) for name in names}
