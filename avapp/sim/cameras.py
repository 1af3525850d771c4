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

Rendering is CPU-bound, and numpy's and OpenCV's small steps hold the GIL
often enough that threads do not add up; ``RenderWorkers`` renders the eyes
in worker processes instead (``make_sim_cameras(..., render_workers=2)``):
each builds its own ``SceneRenderer`` from the scene's recipe (scenario,
seed, style, sensor, rig), gets only the pose, the cone layout and the frame
number per frame, and leaves the images in a shared memory block. The
images are byte for byte those rendered in-process. The processes start at
the first frame and end when the last camera using them is closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import multiprocessing
import threading
import weakref
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.camera import Rig, StereoPair
from avapp.drivers.base import Camera, CameraFrame
from avapp.errors import DriverOperationError
from avapp.sim.render import ConeLayout, EyeView, SceneRenderer, SceneStyle, SensorStyle
from avapp.sim.scenario import Pose2D, Scenario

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


# --- rendering in worker processes ---------------------------------------------------------------

# How often a wait for a worker looks whether it is still alive (s).
_POLL_S = 0.2
# How long close() waits for a worker to finish its frame and exit before ending it (s).
_STOP_WAIT_S = 5.0


def _bytes_of(block: shared_memory.SharedMemory) -> npt.NDArray[np.uint8]:
    """The block's bytes as an array (release it before ``block.close()``)."""
    if block.buf is None:
        raise DriverOperationError(f"render workers: shared block {block.name} is closed")
    return np.frombuffer(block.buf, dtype=np.uint8)


@dataclass(frozen=True)
class _Recipe:
    """What a worker rebuilds its renderer from (the same inputs give the same images)."""

    scenario: Scenario
    seed: int
    style: SceneStyle
    sensor: SensorStyle
    rig: Rig  # at the render size


def _worker_main(conn: Connection, recipe: _Recipe, shm_name: str) -> None:
    """A render worker's loop: ("render", names, pose, sequence, blur_from, cones) requests,
    each eye's image into its slot of the shared block, then ("ok",) or ("error", line)."""
    # One OpenCV thread per worker: the workers are the parallelism.
    cv2.setNumThreads(1)
    block = shared_memory.SharedMemory(name=shm_name)
    try:
        try:
            renderer = SceneRenderer(recipe.scenario, seed=recipe.seed, style=recipe.style, sensor=recipe.sensor)
        except Exception as exc:  # the parent reports it as the camera's error
            conn.send(("error", f"building the scene failed: {type(exc).__name__}: {exc}"))
            return
        models = {eye.name: eye for eye in recipe.rig.eyes}
        views: dict[str, EyeView] = {}
        conn.send(("ready",))
        while True:
            try:
                message = conn.recv()
            except EOFError:  # the parent is gone
                return
            if message[0] != "render":
                return
            _, names, pose, sequence, blur_from, cones = message
            try:
                offset = 0
                for name in names:
                    view = views.get(name)
                    if view is None:
                        view = views[name] = renderer.eye(models[name])
                    image = renderer.render(view, pose, sequence=sequence, blur_from=blur_from, cones=cones)
                    slots = _bytes_of(block)
                    slots[offset : offset + image.nbytes] = image.reshape(-1)
                    del slots  # no view of the block may outlive it
                    offset += image.nbytes
            except Exception as exc:
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
            else:
                conn.send(("ok",))
    finally:
        block.close()


@dataclass(eq=False)
class _Worker:
    process: BaseProcess
    conn: Connection
    block: shared_memory.SharedMemory
    lock: threading.Lock


def _stop_workers(workers: list[_Worker]) -> None:
    """Ask every worker to stop, end those that do not, free the shared blocks (idempotent)."""
    while workers:
        worker = workers.pop()
        held = worker.lock.acquire(timeout=_STOP_WAIT_S)  # let a frame in flight finish
        try:
            with contextlib.suppress(OSError, ValueError):
                worker.conn.send(("stop",))
            if worker.process.pid is not None:  # started
                worker.process.join(_STOP_WAIT_S)
                if worker.process.is_alive():
                    worker.process.terminate()
                    worker.process.join(_STOP_WAIT_S)
                if worker.process.is_alive():
                    worker.process.kill()
                    worker.process.join()
            worker.conn.close()
            worker.block.close()
            with contextlib.suppress(FileNotFoundError):
                worker.block.unlink()
        finally:
            if held:
                worker.lock.release()


class RenderWorkers:
    """``count`` worker processes rendering the eyes of ``rig_renderer``'s rig (see the module docstring).

    Eye k of a request goes to worker k % count, so both eyes of a pair
    render at once; each worker builds a pose's floor atlas once for all its
    eyes. Thread-safe: requests from several threads (the cameras' executor
    tasks) take the workers in index order. The processes start at the first
    request (or ``start()``) and end at ``close()``, when the last user
    (``acquire``/``release``) lets go, or when this object is collected.
    """

    def __init__(self, rig_renderer: RigRenderer, count: int = 2) -> None:
        if count < 1:
            raise ValueError(f"render workers: count must be >= 1, got {count}")
        renderer = rig_renderer.renderer
        self.rig_renderer = rig_renderer
        self.count = count
        self._recipe = _Recipe(renderer.scenario, renderer.seed, renderer.style, renderer.sensor, rig_renderer.rig)
        self._shapes = {eye.name: (eye.height_px, eye.width_px, 3) for eye in rig_renderer.rig.eyes}
        # Room for every eye of the rig in each block (a whole rig frame in one request).
        slots = -(-len(self._shapes) // count)
        self._block_bytes = slots * max(h * w * c for h, w, c in self._shapes.values())
        self._workers: list[_Worker] = []
        self._lock = threading.Lock()
        self._closed = False
        self._failed: str | None = None
        self._users = 0
        self._finalizer = weakref.finalize(self, _stop_workers, self._workers)

    @property
    def processes(self) -> list[BaseProcess]:
        """The worker processes running now (none before the first frame and after close)."""
        return [w.process for w in self._workers]

    def acquire(self) -> None:
        """One more user (a camera); ``release`` by each closes the workers after the last."""
        with self._lock:
            self._users += 1

    def release(self) -> None:
        with self._lock:
            self._users -= 1
            last = self._users <= 0
        if last:
            self.close()

    def start(self) -> None:
        """Start the workers and wait until each has built its scene (done by the first request anyway)."""
        with self._lock:
            if self._closed:
                raise DriverOperationError("render workers: used after close")
            if self._failed is not None:
                raise DriverOperationError(self._failed)
            if self._workers:
                return
            # "spawn": a fresh interpreter, nothing inherited from the parent's threads (the
            # event loop, executors, OpenCV's pool), which a fork would copy mid-state.
            context = multiprocessing.get_context("spawn")
            try:
                for k in range(self.count):
                    block = shared_memory.SharedMemory(create=True, size=self._block_bytes)
                    parent, child = context.Pipe()
                    process = context.Process(
                        target=_worker_main, args=(child, self._recipe, block.name), name=f"render-{k}", daemon=True
                    )
                    self._workers.append(_Worker(process, parent, block, threading.Lock()))
                    process.start()
                    child.close()
                for worker in self._workers:
                    reply = self._reply(worker)
                    if reply[0] != "ready":
                        raise DriverOperationError(f"render worker {worker.process.name}: {reply[1]}")
            except BaseException as exc:
                self._failed = str(exc) or type(exc).__name__
                _stop_workers(self._workers)
                raise

    @staticmethod
    def _lost(worker: _Worker, exc: BaseException | None = None) -> DriverOperationError:
        worker.process.join(_POLL_S)  # a worker that died: its exit code
        if not worker.process.is_alive():
            return DriverOperationError(f"render worker {worker.process.name} exited (code {worker.process.exitcode})")
        return DriverOperationError(f"render worker {worker.process.name}: connection lost ({exc})")

    def _send(self, worker: _Worker, message: tuple[Any, ...]) -> None:
        try:
            worker.conn.send(message)
        except (OSError, ValueError) as exc:
            raise self._lost(worker, exc) from exc

    def _reply(self, worker: _Worker) -> tuple[Any, ...]:
        """The worker's next message; a one-line error if it died instead."""
        try:
            while not worker.conn.poll(_POLL_S):
                if not worker.process.is_alive():
                    raise self._lost(worker)
            reply: tuple[Any, ...] = worker.conn.recv()
        except (EOFError, OSError) as exc:
            raise self._lost(worker, exc) from exc
        return reply

    def render_into(
        self,
        names: Sequence[str],
        outs: Sequence[Image],
        pose: Pose2D,
        *,
        sequence: int = 0,
        blur_from: Pose2D | None = None,
        cones: ConeLayout | None = None,
    ) -> None:
        """Render the eyes ``names`` at ``pose`` into ``outs`` (arrays (H, W, 3) uint8, e.g. the halves of a frame)."""
        for name, out in zip(names, outs, strict=True):
            if self._shapes.get(name) != out.shape:
                raise ValueError(f"render workers: eye {name!r} unknown or out of shape {out.shape}")
        self.start()
        workers = list(self._workers)
        if not workers:  # closed while this request started
            raise DriverOperationError("render workers: used after close")
        jobs = [(w, list(range(k, len(names), self.count))) for k, w in enumerate(workers[: len(names)])]
        taken: list[_Worker] = []
        error: str | None = None
        try:
            for worker, idx in jobs:  # index order: no two requests wait on each other's workers
                worker.lock.acquire()
                taken.append(worker)
                self._send(worker, ("render", [names[i] for i in idx], pose, sequence, blur_from, cones))
            for worker, idx in jobs:
                reply = self._reply(worker)
                if reply[0] != "ok":
                    error = f"render worker {worker.process.name}: {reply[1]}"
                    continue
                offset = 0
                for i in idx:
                    out = outs[i]
                    out[...] = _bytes_of(worker.block)[offset : offset + out.size].reshape(out.shape)
                    offset += out.nbytes
        except (DriverOperationError, OSError, ValueError) as exc:
            # A worker died or its link broke: the others may hold unread replies, so no
            # request can follow; the cameras report it until closed.
            self._failed = f"render workers: {exc}" if not isinstance(exc, DriverOperationError) else str(exc)
            for worker in taken:
                worker.lock.release()
            taken.clear()
            raise DriverOperationError(self._failed) from exc
        finally:
            for worker in taken:
                worker.lock.release()
        if error is not None:
            raise DriverOperationError(error)

    def render_eyes(
        self,
        names: Sequence[str],
        pose: Pose2D,
        *,
        sequence: int = 0,
        blur_from: Pose2D | None = None,
        cones: ConeLayout | None = None,
    ) -> dict[str, Image]:
        """The images of the eyes ``names`` at ``pose``, by name (as ``RigRenderer.render_eye`` renders them)."""
        outs = [np.empty(self._shapes[name], dtype=np.uint8) for name in names]
        self.render_into(names, outs, pose, sequence=sequence, blur_from=blur_from, cones=cones)
        return dict(zip(names, outs, strict=True))

    def render_pair(
        self,
        pair_name: str,
        pose: Pose2D,
        *,
        sequence: int = 0,
        blur_from: Pose2D | None = None,
        cones: ConeLayout | None = None,
    ) -> Image:
        """A pair's side-by-side frame (H, 2W, 3), as ``RigRenderer.render_pair``; the eyes go straight into it."""
        pair = self.rig_renderer.rig.pair(pair_name)
        h, w, c = self._shapes[pair.left.name]
        frame: Image = np.empty((h, 2 * w, c), dtype=np.uint8)
        self.render_into(
            [pair.left.name, pair.right.name],
            [frame[:, :w], frame[:, w:]],
            pose,
            sequence=sequence,
            blur_from=blur_from,
            cones=cones,
        )
        return frame

    def close(self) -> None:
        """Stop the workers and free their shared memory (idempotent)."""
        with self._lock:
            self._closed = True
        self._finalizer()


class SimStereoCamera(Camera):
    """One stereo camera of the rig in the simulator (see the module docstring).

    ``exposure_time_s`` > 0 with ``SensorStyle.motion_blur_subframes`` > 1
    blurs each frame over the motion of the exposure, extrapolated from the
    last two poses read. ``executor`` runs the rendering (None: the loop's
    default executor). ``cone_source``: where the cones are at each frame.
    ``workers``: render in these processes (shared by the rig's cameras; the
    camera is one of their users, and ``close()`` lets go of them).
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
        workers: RenderWorkers | None = None,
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
        self.workers = workers
        if workers is not None:
            if workers.rig_renderer is not rig_renderer:
                raise ValueError(f"camera {pair_name}: the render workers render another rig renderer")
            workers.acquire()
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
        render = self.workers.render_pair if self.workers is not None else self.rig_renderer.render_pair
        image = render(self.name, pose, sequence=sequence, blur_from=blur_from, cones=cones)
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
        if not self._closed and self.workers is not None:
            self.workers.release()
        self._closed = True


def make_sim_cameras(
    rig_renderer: RigRenderer,
    pose_source: PoseSource,
    *,
    pairs: Iterable[str] | None = None,
    executor: Executor | None = None,
    render_workers: int = 0,
    **options: Any,
) -> dict[str, Camera]:
    """One ``SimStereoCamera`` per pair of the rig (or of ``pairs``), by pair name, for ``Devices.cameras``.

    ``render_workers`` > 0: the cameras share that many render processes
    (``RenderWorkers``), started at the first frame, ended when the last camera closes.
    """
    if render_workers < 0:
        raise ValueError(f"render_workers must be >= 0, got {render_workers}")
    names = list(pairs) if pairs is not None else [p.name for p in rig_renderer.rig.pairs]
    workers = RenderWorkers(rig_renderer, render_workers) if render_workers > 0 else None
    return {
        name: SimStereoCamera(rig_renderer, name, pose_source, executor=executor, workers=workers, **options)
        for name in names
    }
