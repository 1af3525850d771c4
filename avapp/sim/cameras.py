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
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor, Future, wait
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

# Shared floor atlases: one per pose being rendered (the four cameras read one pose a tick).
_ATLAS_SLOTS = 4
# Requests in flight per worker: one rendering, one on its way.
_DEPTH = 2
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
    views: dict[str, EyeView]  # the eyes prepared at the render size (any worker may render any eye)


def _atlas_at(block: shared_memory.SharedMemory, slot: int, shape: tuple[int, int, int]) -> Image:
    """Slot ``slot`` of the shared floor atlases, as the atlas image (a view: drop it before ``block.close()``)."""
    size = shape[0] * shape[1] * shape[2]
    return _bytes_of(block)[slot * size : (slot + 1) * size].reshape(shape)


class _WorkerState:
    """A worker's renderer, the eyes' views (the parent's, sent once) and the shared blocks."""

    def __init__(
        self, recipe: _Recipe, out: shared_memory.SharedMemory, atlases: shared_memory.SharedMemory, slot_bytes: int
    ) -> None:
        self.slot_bytes = slot_bytes
        self.renderer = SceneRenderer(recipe.scenario, seed=recipe.seed, style=recipe.style, sensor=recipe.sensor)
        self.views = recipe.views
        self.out = out
        self.atlases = atlases

    def render(
        self,
        names: list[str],
        slots: list[int],
        pose: Pose2D,
        sequence: int,
        blur_from: Pose2D | None,
        cones: ConeLayout | None,
        atlas_slot: int | None,
    ) -> None:
        """Each eye's image into its slot of the output block, one after another."""
        renderer = self.renderer
        atlas = None if atlas_slot is None else _atlas_at(self.atlases, atlas_slot, renderer.atlas.shape)
        data = _bytes_of(self.out)
        for name, slot in zip(names, slots, strict=True):
            view = self.views[name]
            shape = (view.model.height_px, view.model.width_px, 3)
            start = slot * self.slot_bytes
            # Straight into the slot: no image of its own to copy there.
            into = data[start : start + shape[0] * shape[1] * 3].reshape(shape)
            renderer.render(view, pose, sequence=sequence, blur_from=blur_from, cones=cones, atlas=atlas, out=into)


def _worker_main(conn: Connection, recipe: _Recipe, out_name: str, atlas_name: str, slot_bytes: int) -> None:
    """A render worker's loop: ("render", names, slots, pose, sequence, blur_from, cones, atlas_slot)
    requests, each eye's image into its slot of the shared output block, then ("ok",) or ("error", line)."""
    # One OpenCV thread per worker: the workers are the parallelism.
    cv2.setNumThreads(1)
    out = shared_memory.SharedMemory(name=out_name)
    atlases = shared_memory.SharedMemory(name=atlas_name)
    try:
        try:
            state = _WorkerState(recipe, out, atlases, slot_bytes)
        except Exception as exc:  # the parent reports it as the camera's error
            conn.send(("error", f"building the scene failed: {type(exc).__name__}: {exc}"))
            return
        conn.send(("ready",))
        while True:
            try:
                message = conn.recv()
            except EOFError:  # the parent is gone
                return
            if message[0] != "render":
                return
            try:
                state.render(*message[1:])
            except Exception as exc:
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
            else:
                conn.send(("ok",))
    finally:
        out.close()
        atlases.close()


@dataclass(eq=False)
class _Request:
    """One eye of a frame: rendered by whichever worker is free first."""

    name: str
    out: Image
    frame: tuple[Any, ...]  # pose, sequence, blur_from, cones, atlas slot
    done: Future[None]
    slot: int = -1


class _Worker:
    """One render process, its link and output block, and the requests it has not answered yet.

    Up to ``_DEPTH`` requests wait in the worker's pipe (it is not idle
    while the next one is on its way); a reader thread takes the replies in
    order, copies each image out of its slot of the block and asks the pool
    for more (``on_idle``).
    """

    def __init__(
        self, process: BaseProcess, conn: Connection, block: shared_memory.SharedMemory, slot_bytes: int, slots: int
    ) -> None:
        self.process = process
        self.name = process.name
        self.conn = conn
        self.block = block
        self.slot_bytes = slot_bytes
        self.send_lock = threading.Lock()  # a request's place in ``pending`` is its place in the pipe
        self.state = threading.Condition()  # guards free_slots, pending, failed
        self.free_slots = list(range(slots))
        self.pending: deque[_Request] = deque()
        self.failed: str | None = None
        self.reader: threading.Thread | None = None
        self.on_idle: Callable[[], None] = lambda: None

    def lost(self, exc: BaseException | None = None) -> str:
        """What a broken link means, in one line: the worker exited (its pipe's far end closed)."""
        self.process.join(_POLL_S)  # a worker that died: its exit code (another thread may reap it)
        code = self.process.exitcode
        if code is not None or exc is None or isinstance(exc, (EOFError, BrokenPipeError, ConnectionResetError)):
            return f"render worker {self.name} exited" + (f" (code {code})" if code is not None else "")
        return f"render worker {self.name}: connection lost ({exc})"

    def wait_ready(self) -> None:
        """The worker's first message, once it has built its scene; a one-line error if it failed or died."""
        try:
            while not self.conn.poll(_POLL_S):
                if not self.process.is_alive():
                    raise DriverOperationError(self.lost())
            reply: tuple[Any, ...] = self.conn.recv()
        except (EOFError, OSError) as exc:
            raise DriverOperationError(self.lost(exc)) from exc
        if reply[0] != "ready":
            raise DriverOperationError(f"render worker {self.name}: {reply[1]}")
        self.reader = threading.Thread(target=self._read, name=f"{self.name}-replies", daemon=True)
        self.reader.start()

    def _read(self) -> None:
        while True:
            try:
                reply: tuple[Any, ...] = self.conn.recv()
            except (EOFError, OSError) as exc:  # stopped, or died
                self._fail(self.lost(exc))
                return
            with self.state:
                request = self.pending.popleft()
            if reply[0] == "ok":
                out, start = request.out, request.slot * self.slot_bytes
                out[...] = _bytes_of(self.block)[start : start + out.size].reshape(out.shape)
                request.done.set_result(None)
            else:
                request.done.set_exception(DriverOperationError(f"render worker {self.name}: {reply[1]}"))
            with self.state:
                self.free_slots.append(request.slot)
            self.on_idle()

    def _fail(self, message: str) -> None:
        with self.state:
            if self.failed is None:
                self.failed = message
            pending = list(self.pending)
            self.pending.clear()
            self.state.notify_all()
        for request in pending:
            request.done.set_exception(DriverOperationError(message))

    def busy(self) -> int | None:
        """Requests in flight, None if the worker has failed."""
        with self.state:
            return None if self.failed is not None else len(self.pending)

    def send(self, request: _Request) -> None:
        """Send ``request`` (the caller keeps fewer than ``_DEPTH`` <= slots in flight)."""
        with self.send_lock:
            with self.state:
                if self.failed is not None:
                    request.done.set_exception(DriverOperationError(self.failed))
                    return
                request.slot = self.free_slots.pop()
                self.pending.append(request)
            try:
                self.conn.send(("render", [request.name], [request.slot], *request.frame))
            except (OSError, ValueError) as exc:
                self._fail(self.lost(exc))

    def stop(self) -> None:
        """End the process (after the requests queued before) and free the block."""
        with self.send_lock, contextlib.suppress(OSError, ValueError):
            self.conn.send(("stop",))
        if self.process.pid is not None:  # started
            self.process.join(_STOP_WAIT_S)
            if self.process.is_alive():
                self.process.terminate()
                self.process.join(_STOP_WAIT_S)
            if self.process.is_alive():
                self.process.kill()
                self.process.join()
        if self.reader is not None and self.reader is not threading.current_thread():
            self.reader.join(_STOP_WAIT_S)
        self._fail(f"render worker {self.name}: stopped")
        self.conn.close()
        _free(self.block)


def _stop_workers(
    workers: list[_Worker], blocks: list[shared_memory.SharedMemory], blocks_lock: threading.Lock
) -> None:
    """Stop every worker, free the shared blocks (idempotent)."""
    while workers:
        workers.pop().stop()
    with blocks_lock:  # after the workers: none of them maps a block any more, nor does a build here
        while blocks:
            _free(blocks.pop())


def _call(method: weakref.WeakMethod[Callable[[], None]]) -> None:
    """Call a weakly held method if its object is alive (a worker's reader thread keeps no pool alive)."""
    bound = method()
    if bound is not None:
        bound()


def _free(block: shared_memory.SharedMemory) -> None:
    block.close()
    with contextlib.suppress(FileNotFoundError):
        block.unlink()


class RenderWorkers:
    """``count`` worker processes rendering the eyes of ``rig_renderer``'s rig (see the module docstring).

    Each eye of a request goes to the least busy worker (both eyes of a pair
    render at once; a worker slowed by other load takes fewer); the floor
    atlas of a pose is built here once, into shared memory, for every worker.
    Thread-safe: requests from several threads (the cameras' executor tasks)
    queue up for the workers. A failed worker fails every frame after it. The processes start at the first
    request (or ``start()``) and end at ``close()``, when the last user
    (``acquire``/``release``) lets go, or when this object is collected.
    """

    def __init__(self, rig_renderer: RigRenderer, count: int = 2) -> None:
        if count < 1:
            raise ValueError(f"render workers: count must be >= 1, got {count}")
        renderer = rig_renderer.renderer
        self.rig_renderer = rig_renderer
        self.count = count
        self._recipe = _Recipe(renderer.scenario, renderer.seed, renderer.style, renderer.sensor, rig_renderer.views)
        renderer.cover(rig_renderer.views.values())  # the atlases built here serve these views
        self._shapes = {eye.name: (eye.height_px, eye.width_px, 3) for eye in rig_renderer.rig.eyes}
        # Room in each block for as many eyes as the rig has (a whole rig frame, or
        # every camera's pair, in flight at once).
        self._slots = len(self._shapes)
        self._slot_bytes = max(h * w * c for h, w, c in self._shapes.values())
        self._workers: list[_Worker] = []
        # The floor atlas of a pose, built once here (not once per worker) into a
        # shared slot; a slot is reused once no request in flight reads it.
        self._atlases: list[shared_memory.SharedMemory] = []
        self._atlas_lock = threading.Lock()
        self._atlas_keys: list[tuple[float, float, float] | None] = [None] * _ATLAS_SLOTS
        self._atlas_readers = [0] * _ATLAS_SLOTS
        self._atlas_used = [0] * _ATLAS_SLOTS
        self._atlas_clock = 0
        self._queue: deque[_Request] = deque()
        self._dispatch = threading.Lock()
        self._lock = threading.Lock()
        self._closed = False
        self._failed: str | None = None
        self._users = 0
        self._finalizer = weakref.finalize(self, _stop_workers, self._workers, self._atlases, self._atlas_lock)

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
                shape = self.rig_renderer.renderer.atlas.shape
                atlases = shared_memory.SharedMemory(create=True, size=_ATLAS_SLOTS * shape[0] * shape[1] * shape[2])
                self._atlases.append(atlases)
                for k in range(self.count):
                    block = shared_memory.SharedMemory(create=True, size=self._slots * self._slot_bytes)
                    parent, child = context.Pipe()
                    process = context.Process(
                        target=_worker_main,
                        args=(child, self._recipe, block.name, atlases.name, self._slot_bytes),
                        name=f"render-{k}",
                        daemon=True,
                    )
                    self._workers.append(_Worker(process, parent, block, self._slot_bytes, self._slots))
                    process.start()
                    child.close()
                pump = weakref.WeakMethod(self._pump)
                for worker in self._workers:
                    worker.on_idle = lambda: _call(pump)
                    worker.wait_ready()
            except BaseException as exc:
                self._failed = str(exc) or type(exc).__name__
                _stop_workers(self._workers, self._atlases, self._atlas_lock)
                raise

    def _pump(self) -> None:
        """Hand queued eyes to the least busy workers, up to ``_DEPTH`` each (a fast worker takes more)."""
        with self._dispatch:
            while self._queue:
                busy = [(b, k) for k, w in enumerate(self._workers) if (b := w.busy()) is not None]
                if not busy:  # every worker has failed (or the pool is closed)
                    for request in self._queue:
                        request.done.set_exception(DriverOperationError(self._failed or "render workers: closed"))
                    self._queue.clear()
                    return
                least, k = min(busy)
                if least >= _DEPTH:
                    return
                self._workers[k].send(self._queue.popleft())

    def _take_atlas(self, pose: Pose2D, blur_from: Pose2D | None) -> int | None:
        """The shared slot holding ``pose``'s floor atlas, built now if new (None: the workers build their own,
        for motion blur's sub-frames or when every slot is being read)."""
        renderer = self.rig_renderer.renderer
        if blur_from is not None and renderer.sensor.motion_blur_subframes > 1:
            return None
        key = (pose.x_m, pose.y_m, pose.yaw_rad)
        with self._atlas_lock:  # held while building: a request for the same pose waits for it
            self._atlas_clock += 1
            if key in self._atlas_keys:
                slot = self._atlas_keys.index(key)
            else:
                free = [k for k in range(_ATLAS_SLOTS) if self._atlas_readers[k] == 0]
                if not free or not self._atlases:
                    return None
                slot = min(free, key=lambda k: self._atlas_used[k])
                self._atlas_keys[slot] = None
                into = _atlas_at(self._atlases[0], slot, renderer.atlas.shape)
                renderer.build_atlas(pose, out=into)
                del into  # no view of the block may outlive it
                self._atlas_keys[slot] = key
            self._atlas_readers[slot] += 1
            self._atlas_used[slot] = self._atlas_clock
            return slot

    def _drop_atlas(self, slot: int | None) -> None:
        if slot is not None:
            with self._atlas_lock:
                self._atlas_readers[slot] -= 1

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
        atlas = self._take_atlas(pose, blur_from)
        frame = (pose, sequence, blur_from, cones, atlas)
        requests = [_Request(name, out, frame, Future()) for name, out in zip(names, outs, strict=True)]
        futures = [r.done for r in requests]
        try:
            with self._dispatch:
                self._queue.extend(requests)
            self._pump()
        finally:
            wait(futures)  # the atlas slot is read until every request is answered
            self._drop_atlas(atlas)
        errors = [f.exception() for f in futures if f.exception() is not None]
        failed = next((w.failed for w in workers if w.failed is not None), None)
        if failed is not None:
            # A worker died: no frame from half a pool (even one the others finished);
            # the cameras report it until closed.
            self._failed = failed
            raise DriverOperationError(failed)
        if errors:
            raise DriverOperationError(str(errors[0]))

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
        self._pump()  # fails what is still queued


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
