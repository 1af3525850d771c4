"""Injectable faults of the simulated car: ``--fault NAME[@T_S[+DUR_S]]``.

A fault is active from ``T_S`` (default 0) for ``DUR_S`` seconds of the
run's clock (default: to the end). Faults come from the command line
(repeatable) or a scenario file (``[[faults]]`` tables with ``name``,
``at_s``, ``duration_s``), and each start and end is an ``events`` message
(kind ``fault``) in the run log.

Where a fault acts:

- the simulated VESC (``avapp.sim.drivers``): ``vesc_disconnect``,
  ``vesc_garbage``, ``telemetry_nan``, ``servo_write_failure``;
- the app's nodes, through the platform's node wrapper (``wrap_node``):
  ``estimator_nan``, ``estimator_inf``, ``estimator_frozen``, ``loop_stall``;
  the node that publishes ``control_command``: ``controller_runaway``,
  ``controller_reverse``; the gate: ``gate_cancelled``; the node that
  publishes ``cones`` (truth perception, or a detector): ``detector_exception``,
  ``cones_hidden``; a node with an image ``detector`` (``avapp.pipeline.detector.DetectorNode``):
  ``detector_exception`` raised inside its inference; the node that publishes
  ``gamepad``: ``gamepad_loss``;
- the cameras, behind each camera node (``FaultyCamera``): ``camera_dropout``,
  ``camera_frozen``, ``camera_black``, ``camera_corrupt``, on every camera or,
  with the camera's name appended (``camera_dropout_front``), on one;
- the sim gamepad itself: ``SimGamepad(..., dropouts=plan.gamepad_dropouts())``
  disconnects it over the ``gamepad_loss`` windows (and re-arms after them);
- the process's wall clock (``FaultEvents``): ``wall_clock_jump``; the
  process's stop signal (``FaultEvents`` ends the run as the loop's signal
  handler does): ``stop_signal``;
- the VESC emulator (``avapp.sim.vesc_emulator``, with ``--vesc emulator`` and
  ``avapp hil --vesc emulator``): ``vesc_disconnect`` pulls its pty (the USB
  cable) over the window, through ``FaultPlan.on_change``; the limit faults
  (``LIMIT_FAULTS``: ``vesc_low_battery``, ``vesc_over_temperature``) change
  what it measures, and need it.

``avapp --list-faults`` prints the table.
"""

from __future__ import annotations

import asyncio
import math
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from avapp.drivers.base import Camera, CameraFrame
from avapp.errors import ConfigError, DriverOperationError
from avapp.messages import AppEvent, VehicleState
from avapp.runtime import KILLED, Inputs, Node, Outputs, Rate, StopRun
from avapp.topics import ACTUATOR_COMMAND, CONES, CONTROL_COMMAND, EVENTS, MOTOR_TELEMETRY, VEHICLE_STATE

# What the VESC emulator reports under vesc_low_battery and vesc_over_temperature:
# a 3-cell pack at 3.1 V a cell; a controller and a motor past the firmware's derating.
LOW_BATTERY_V = 9.3
HOT_FET_C = 92.0
HOT_MOTOR_C = 95.0


# What controller_runaway and controller_reverse command instead of the controller's duty.
RUNAWAY_DUTY = 0.8
REVERSE_DUTY = -5.0


@dataclass(frozen=True)
class FaultSpec:
    name: str
    target: str
    description: str


FAULTS: dict[str, FaultSpec] = {
    spec.name: spec
    for spec in (
        FaultSpec(
            "vesc_disconnect",
            "motor controller",
            "the VESC's USB link is gone: readings and commands fail; the VESC's own command timeout "
            "then stops the motor, the servo holds its last position",
        ),
        FaultSpec(
            "vesc_garbage",
            "motor controller",
            "the VESC's replies are corrupt (bad CRC): every reading is an operation error; commands still arrive",
        ),
        FaultSpec("telemetry_nan", "motor controller", "the VESC reports NaN ERPM, duty and current"),
        FaultSpec("servo_write_failure", "steering servo", "servo commands fail; the servo holds its last position"),
        FaultSpec("estimator_nan", "estimator", "the state estimate's pose, heading and yaw rate are NaN"),
        FaultSpec("estimator_inf", "estimator", "the state estimate's heading and yaw rate are +inf"),
        FaultSpec(
            "estimator_frozen",
            "estimator",
            "the state estimate repeats the pose of the fault's start with fresh stamps",
        ),
        FaultSpec(
            "controller_runaway",
            "controller",
            f"the controller commands duty {RUNAWAY_DUTY:g} (about 6 m/s on the r2g), whatever the course's speed",
        ),
        FaultSpec(
            "controller_reverse",
            "controller",
            f"the controller commands duty {REVERSE_DUTY:g}, an impossible value, backwards at speed",
        ),
        FaultSpec(
            "gate_cancelled",
            "safety gate",
            "the safety gate's task is cancelled (CancelledError in its step) at the fault's start: "
            "the gate is gone; the app stops as after any task's crash",
        ),
        FaultSpec(
            "stop_signal",
            "process",
            "the process gets a stop signal (SIGTERM, as `systemctl stop` sends) at the fault's start, "
            "whatever the car is doing",
        ),
        FaultSpec(
            "process_kill",
            "process",
            "the process is killed (SIGKILL, an out-of-memory kill) at the fault's start: nothing of the app runs "
            "on, nothing is closed, the VESC's command timeout brakes; `avapp.sim.restart` then starts a new "
            "process on the same car after the fault's duration, as systemd's Restart=on-failure does",
        ),
        FaultSpec(
            "loop_stall",
            "event loop",
            "the event loop stalls for the fault's duration (default 0.5 s): no node but the plant runs; "
            "in real time the loop is blocked for real",
        ),
        FaultSpec(
            "camera_dropout",
            "cameras",
            "every camera's reads fail, as when the USB device is gone (camera_dropout_front, _rear, _left, "
            "_right: that camera only)",
        ),
        FaultSpec(
            "camera_frozen",
            "cameras",
            "frames repeat the image of the fault's start with fresh stamps (camera_frozen_CAMERA: one camera)",
        ),
        FaultSpec("camera_black", "cameras", "frames are black, with fresh stamps (camera_black_CAMERA: one camera)"),
        FaultSpec(
            "camera_corrupt",
            "cameras",
            "MJPEG frames arrive truncated or with a burst of garbage bytes: the decoder gives a garbled image, "
            "or a read error where nothing decodes (camera_corrupt_CAMERA: one camera)",
        ),
        FaultSpec(
            "detector_exception",
            "perception",
            "the node that publishes cones raises at its first step once the injection is in the log: the app "
            "stops as after any node's crash (the end of the run is the fault's end); an image detector node's "
            "detector raises inside inference instead (the node reports a device fault, its boxes go stale)",
        ),
        FaultSpec("cones_hidden", "perception", "the node that publishes cones reports no cones, with fresh stamps"),
        FaultSpec(
            "gamepad_loss",
            "gamepad",
            "the driver's pad is disconnected: the gamepad topic says connected = false, sticks neutral, no "
            "buttons (the sim gamepad takes the windows as its dropouts)",
        ),
        FaultSpec(
            "wall_clock_jump",
            "wall clock",
            f"the process's wall clock (time.time, time.time_ns) steps by {-3600:+d} s at the fault's start and "
            "back at its end, as an NTP step would: the app times everything on its monotonic clock",
        ),
    )
}

# The VESC's limits, acted out by the VESC emulator (--vesc emulator, avapp hil --vesc emulator) in what it
# measures: the car's driver flags them and the gate stops the car for good (a latched stop). They are not in
# FAULTS, whose table grades the faults a lap drives through.
LIMIT_FAULTS: dict[str, FaultSpec] = {
    spec.name: spec
    for spec in (
        FaultSpec(
            "vesc_low_battery",
            "motor controller",
            f"the VESC emulator reports a pack of {LOW_BATTERY_V:g} V, below drivers.vesc_low_battery_v",
        ),
        FaultSpec(
            "vesc_over_temperature",
            "motor controller",
            f"the VESC emulator reports its MOSFETs at {HOT_FET_C:g} degC and the motor at {HOT_MOTOR_C:g} degC, "
            "above drivers.vesc_max_fet_temp_c and vesc_max_motor_temp_c",
        ),
    )
}

# Camera faults act on every camera, or with a camera's name appended on that one.
CAMERA_FAULTS = ("camera_dropout", "camera_frozen", "camera_black", "camera_corrupt")
CAMERA_NAMES = ("front", "rear", "left", "right")  # the pairs of the shipped rigs
# A wall-clock jump steps the wall clock by this much (s): backwards, the harder case.
WALL_CLOCK_JUMP_S = -3600.0

# A stall without a stated duration lasts this long (s).
DEFAULT_STALL_S = 0.5


@dataclass(frozen=True)
class FaultWindow:
    """One injection: ``name`` active over ``[start_s, start_s + duration_s)``."""

    name: str
    start_s: float = 0.0
    duration_s: float | None = None  # None: to the end of the run

    @property
    def end_s(self) -> float:
        if self.duration_s is None:
            return DEFAULT_STALL_S + self.start_s if self.name == "loop_stall" else math.inf
        return self.start_s + self.duration_s

    def active(self, now_s: float) -> bool:
        return self.start_s <= now_s < self.end_s

    def describe(self) -> str:
        end = "the end" if math.isinf(self.end_s) else f"{self.end_s:g} s"
        return f"{self.name} from {self.start_s:g} s to {end}"


def fault_spec(name: str) -> FaultSpec | None:
    """The fault ``name`` names (a camera fault with a camera appended names the camera fault)."""
    if name in FAULTS:
        return FAULTS[name]
    if name in LIMIT_FAULTS:
        return LIMIT_FAULTS[name]
    base, _, camera = name.rpartition("_")
    if base in CAMERA_FAULTS and camera in CAMERA_NAMES:
        return FAULTS[base]
    return None


def check_window(window: FaultWindow, where: str) -> FaultWindow:
    if fault_spec(window.name) is None:
        known = ", ".join([*FAULTS, *LIMIT_FAULTS])
        cameras = "|".join(CAMERA_NAMES)
        raise ConfigError(
            f"{where}: unknown fault {window.name!r} (avapp --list-faults: {known}; "
            f"camera faults also as NAME_{{{cameras}}})"
        )
    if not (math.isfinite(window.start_s) and window.start_s >= 0):
        raise ConfigError(f"{where}: fault start must be a finite time >= 0 s, got {window.start_s!r}")
    if window.duration_s is not None and not (math.isfinite(window.duration_s) and window.duration_s > 0):
        raise ConfigError(f"{where}: fault duration must be a finite time > 0 s, got {window.duration_s!r}")
    return window


def parse_fault(text: str) -> FaultWindow:
    """``NAME[@T_S[+DUR_S]]``, e.g. ``vesc_disconnect@3+0.5``; a ConfigError names ``--fault``."""
    where = f"--fault {text!r}"
    name, _, timing = text.strip().partition("@")
    start_text, plus, duration_text = timing.partition("+")
    try:
        start_s = float(start_text) if start_text else 0.0
        duration_s = float(duration_text) if plus else None
    except ValueError:
        raise ConfigError(f"{where}: expected NAME[@T_S[+DUR_S]], e.g. vesc_disconnect@3+0.5") from None
    return check_window(FaultWindow(name.strip(), start_s, duration_s), where)


class FaultPlan:
    """The faults of one run, asked by the devices and node wrappers whether they hold now."""

    def __init__(self, windows: Sequence[FaultWindow] = (), *, real_time: bool = False) -> None:
        self.windows = tuple(windows)
        self.real_time = real_time
        self._names = frozenset(w.name for w in self.windows)
        self.stalls_done: set[int] = set()  # windows whose real-time stall has happened
        self.announced: set[int] = set()  # windows whose injection is in the log (FaultEvents)
        # Called with True at a window's start and False at its end (FaultEvents' tick), by fault name.
        self.hooks: dict[str, list[Callable[[bool], None]]] = {}

    def on_change(self, name: str, hook: Callable[[bool], None]) -> None:
        """Call ``hook(True)`` when a ``name`` window starts and ``hook(False)`` when it ends (the VESC's cable)."""
        self.hooks.setdefault(name, []).append(hook)

    def __bool__(self) -> bool:
        return bool(self.windows)

    def active(self, name: str, now_s: float) -> bool:
        return name in self._names and any(w.name == name and w.active(now_s) for w in self.windows)

    def window(self, name: str, now_s: float) -> FaultWindow | None:
        for w in self.windows:
            if w.name == name and w.active(now_s):
                return w
        return None

    def announced_active(self, name: str, now_s: float) -> bool:
        """Whether ``name`` holds now and its injection has been logged (for faults that end the run)."""
        return any(w.name == name and w.active(now_s) and i in self.announced for i, w in enumerate(self.windows))

    def camera_fault(self, kind: str, camera: str, now_s: float) -> bool:
        """Whether camera fault ``kind`` holds for ``camera`` now (on every camera, or on that one)."""
        return self.active(kind, now_s) or self.active(f"{kind}_{camera}", now_s)

    def _has_camera_faults(self) -> bool:
        return any(w.name.startswith(CAMERA_FAULTS) for w in self.windows)

    def gamepad_dropouts(self) -> list[tuple[float, float]]:
        """The ``gamepad_loss`` windows as (start_s, duration_s), for ``SimGamepad(dropouts=...)``."""
        return [(w.start_s, w.end_s - w.start_s) for w in self.windows if w.name == "gamepad_loss"]

    def wrap_node(self, node: Node) -> Node:
        """The node with the faults that act on it (the node itself when none do).

        Several may: the estimator's or the perception's fault inside, a
        loop stall outside. A camera node keeps its identity and reads its
        camera through a ``FaultyCamera``.
        """
        names = self._names
        if node.name == "estimator" and names & {"estimator_nan", "estimator_inf", "estimator_frozen"}:
            node = EstimatorFault(node, self)
        if CONES in node.outputs and names & {"detector_exception", "cones_hidden"}:
            node = PerceptionFault(node, self)
        detector = getattr(node, "detector", None)
        if "detector_exception" in names and callable(getattr(detector, "detect", None)):
            node = DetectorFault(node, self, detector)
        if CONTROL_COMMAND in node.outputs and names & {"controller_runaway", "controller_reverse"}:
            node = ControllerFault(node, self)
        if ACTUATOR_COMMAND in node.outputs and "gate_cancelled" in names:
            node = GateCancelFault(node, self)
        if "gamepad_loss" in names and any(spec.name == "gamepad" for spec in node.outputs):
            node = GamepadFault(node, self)
        camera = getattr(node, "camera", None)
        if isinstance(camera, Camera) and not isinstance(camera, FaultyCamera) and self._has_camera_faults():
            node = CameraFault(node, self, camera)
        if "loop_stall" in names:
            node = StallFault(node, self)
        if names & LIMIT_FAULTS.keys() and MOTOR_TELEMETRY in node.outputs:
            check_limit_faults(node, sorted(names & LIMIT_FAULTS.keys()))
        return node


def check_limit_faults(node: Node, names: Sequence[str]) -> None:
    """The limit faults need the VESC emulator behind the car's driver: a ConfigError (one line) without it."""
    from avapp.drivers.vesc.driver import VescMotorController

    if not isinstance(getattr(node, "motor", None), VescMotorController):
        raise ConfigError(f"--fault {', '.join(names)}: acted out by the VESC emulator only; add --vesc emulator")


class FaultEvents(Node):
    """Publishes the start and the end of every injection on ``events``."""

    name = "fault_events"
    outputs = (EVENTS,)
    trigger = Rate(100.0)

    def __init__(self, plan: FaultPlan) -> None:
        self.plan = plan
        self._active: set[int] = set()
        self._signalled = False
        self.wall_clock = WallClockJump()

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        del inputs
        if self.plan.announced_active("stop_signal", now_s) and not self._signalled:
            # The tick after the injection's event: what the loop's SIGTERM handler does.
            self._signalled = True
            raise StopRun("signal")
        if any(w.name == "process_kill" and w.active(now_s) for w in self.plan.windows):
            # At once, not a tick after an event: a killed process logs nothing (the app's stop event says it).
            raise StopRun(KILLED)
        for index, window in enumerate(self.plan.windows):
            on = window.active(now_s)
            if on != (index in self._active):
                if on:
                    self._active.add(index)
                    self.plan.announced.add(index)
                else:
                    self._active.discard(index)
                    self.plan.announced.discard(index)
                for hook in self.plan.hooks.get(window.name, ()):
                    hook(on)
                kind = "injected" if on else "cleared"
                detail = f"{kind}: {window.describe()}"
                if window.name == "wall_clock_jump":
                    step_s = WALL_CLOCK_JUMP_S if on else -WALL_CLOCK_JUMP_S
                    self.wall_clock.shift(step_s)
                    detail += f"; the wall clock stepped by {step_s:+g} s"
                # One event per tick: a second change shows on the next tick, 10 ms later.
                return {EVENTS: AppEvent(now_s, "fault", window.name, detail)}
        return {}

    def close(self) -> None:
        self.wall_clock.restore()


class WallClockJump:
    """Steps the process's wall clock (``time.time``, ``time.time_ns``) by an offset until restored.

    Only Python's wall-clock calls see it (the system clock is the
    machine's, not the run's): the app reads ``time.monotonic`` for all its
    timing, and the wall clock only to name the run directory and stamp log lines.
    """

    def __init__(self) -> None:
        self.offset_s = 0.0
        self._real: tuple[Callable[[], float], Callable[[], int]] | None = None

    def shift(self, step_s: float) -> None:
        if self._real is None:
            self._real = (time.time, time.time_ns)
        real_s, real_ns = self._real
        self.offset_s += step_s
        offset_s, offset_ns = self.offset_s, round(self.offset_s * 1e9)
        setattr(time, "time", lambda: real_s() + offset_s)  # noqa: B010 (the module attribute is the clock)
        setattr(time, "time_ns", lambda: real_ns() + offset_ns)  # noqa: B010
        if self.offset_s == 0.0:
            self.restore()

    def restore(self) -> None:
        if self._real is not None:
            setattr(time, "time", self._real[0])  # noqa: B010
            setattr(time, "time_ns", self._real[1])  # noqa: B010
            self._real = None
        self.offset_s = 0.0


class _Wrapper(Node):
    """A node seen through a fault: same name, topics and trigger."""

    def __init__(self, inner: Node, plan: FaultPlan) -> None:
        self.inner = inner
        self.plan = plan
        self.name = inner.name
        self.inputs = inner.inputs
        self.feedback = inner.feedback
        self.outputs = inner.outputs
        self.trigger = inner.trigger
        self.timed = inner.timed

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> Any:
        # Whatever else the node offers (the app and tests look nodes up by name).
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


async def _inner_step(node: Node, inputs: Inputs, now_s: float) -> Outputs | None:
    result: Any = node.step(inputs, now_s)
    if hasattr(result, "__await__"):
        result = await result
    return result  # type: ignore[no-any-return]


class InjectedFault(RuntimeError):
    """What an injected ``detector_exception`` raises."""


class PerceptionFault(_Wrapper):
    """The node that publishes ``cones`` raises (``detector_exception``) or sees none (``cones_hidden``)."""

    async def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        # Once the injection is logged: the crash ends the run at once.
        if self.plan.announced_active("detector_exception", now_s):
            raise InjectedFault(f"{self.name}: the detector raised (injected detector_exception at {now_s:g} s)")
        result = await _inner_step(self.inner, inputs, now_s)
        if result and CONES in result and self.plan.active("cones_hidden", now_s):
            result = {**result, CONES: replace(result[CONES], cones=())}
        return result


class DetectorFault(_Wrapper):
    """An image detector node whose detector raises inside inference while ``detector_exception`` holds."""

    def __init__(self, inner: Node, plan: FaultPlan, detector: Any) -> None:
        super().__init__(inner, plan)
        self.faulty = FaultyDetector(detector, plan)
        setattr(inner, "detector", self.faulty)  # noqa: B010 (the node calls self.detector)

    async def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        self.faulty.now_s = now_s
        return await _inner_step(self.inner, inputs, now_s)


class FaultyDetector:
    """An ``ImageDetector`` that raises ``InjectedFault`` from ``detect`` while the fault holds at ``now_s``."""

    def __init__(self, inner: Any, plan: FaultPlan) -> None:
        self.inner = inner
        self.plan = plan
        self.name: str = inner.name
        self.now_s = 0.0

    def detect(self, images: Sequence[Any]) -> Any:
        if self.plan.active("detector_exception", self.now_s):
            # The same words every time: the node's health reports a changed error as a new fault.
            raise InjectedFault(f"{self.name}: inference raised (injected detector_exception)")
        return self.inner.detect(images)

    def close(self) -> None:
        self.inner.close()


class GamepadFault(_Wrapper):
    """The node that publishes ``gamepad`` reports the pad disconnected while ``gamepad_loss`` holds."""

    async def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        result = await _inner_step(self.inner, inputs, now_s)
        if not (result and self.plan.active("gamepad_loss", now_s)):
            return result
        return {
            spec: (
                replace(message, steer=0.0, throttle=0.0, buttons=(), connected=False)
                if spec.name == "gamepad"
                else message
            )
            for spec, message in result.items()
        }


class CameraFault(_Wrapper):
    """A camera node reading its camera through a ``FaultyCamera`` that knows the step's time."""

    def __init__(self, inner: Node, plan: FaultPlan, camera: Camera) -> None:
        super().__init__(inner, plan)
        self.faulty = FaultyCamera(camera, plan)
        setattr(inner, "camera", self.faulty)  # noqa: B010 (the node reads self.camera)

    async def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        self.faulty.now_s = now_s
        return await _inner_step(self.inner, inputs, now_s)


class FaultyCamera(Camera):
    """A camera as the camera faults leave it; ``now_s`` is the run's time of the next read.

    Dropout: the read fails at once (the device is gone). Frozen: the image
    of the window's first frame again, with each frame's stamp and number.
    Black: a black image. Corrupt: the frame as a driver decodes its MJPEG
    after a USB transfer went wrong, off the event loop (``corrupt_jpeg``).
    """

    def __init__(self, inner: Camera, plan: FaultPlan) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.plan = plan
        self.now_s = 0.0
        self._held: npt.NDArray[Any] | None = None

    async def read(self) -> CameraFrame:
        now_s, name = self.now_s, self.name
        if self.plan.camera_fault("camera_dropout", name, now_s):
            raise DriverOperationError(f"camera {name}: no frames, the device dropped out")
        frame = await self.inner.read()
        if self.plan.camera_fault("camera_frozen", name, now_s):
            if self._held is None:
                self._held = frame.image
            return replace(frame, image=self._held)
        self._held = None
        if self.plan.camera_fault("camera_black", name, now_s):
            return replace(frame, image=np.zeros_like(frame.image))
        if self.plan.camera_fault("camera_corrupt", name, now_s):
            image = frame.image
            seed = [zlib.crc32(name.encode()), frame.sequence]
            garbled = await asyncio.get_running_loop().run_in_executor(None, lambda: corrupt_jpeg(image, seed))
            if garbled is None:
                raise DriverOperationError(f"camera {name}: frame {frame.sequence}: corrupt MJPEG, nothing decodes")
            return replace(frame, image=garbled)
        return frame

    def close(self) -> None:
        self.inner.close()


def corrupt_jpeg(image: npt.NDArray[Any], seed: Sequence[int], *, quality: int = 80) -> npt.NDArray[Any] | None:
    """``image`` through a broken MJPEG transfer: encoded, then cut short (half the frames) or
    overwritten by a burst of random bytes in its scan data, then decoded as a driver would
    (None where nothing decodes). Deterministic for ``seed``."""
    import cv2

    rng = np.random.default_rng(list(seed))
    ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        return None
    data = bytearray(encoded.tobytes())
    scan = data.find(b"\xff\xda") + 2  # start of scan: what follows is entropy-coded image data
    scan = max(scan, 2)
    if rng.random() < 0.5:
        data = data[: int(scan + (len(data) - scan) * rng.uniform(0.1, 0.8))]
    else:
        at = int(rng.integers(scan, max(scan + 1, len(data) - 66)))
        burst = int(rng.integers(8, 64))
        data[at : at + burst] = rng.integers(0, 256, size=burst, dtype=np.uint8).tobytes()
    decoded = cv2.imdecode(np.frombuffer(bytes(data), dtype=np.uint8), cv2.IMREAD_COLOR)
    if decoded is None or decoded.shape != image.shape:
        return None
    out: npt.NDArray[Any] = decoded
    return out


class EstimatorFault(_Wrapper):
    """NaN or frozen state estimates while the fault holds."""

    def __init__(self, inner: Node, plan: FaultPlan) -> None:
        super().__init__(inner, plan)
        self._frozen: VehicleState | None = None

    def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        result: Any = self.inner.step(inputs, now_s)
        state = result.get(VEHICLE_STATE) if result else None
        if state is None:
            return result  # type: ignore[no-any-return]
        if self.plan.active("estimator_nan", now_s):
            state = replace(state, x_m=math.nan, y_m=math.nan, yaw_rad=math.nan, yaw_rate_radps=math.nan)
        if self.plan.active("estimator_inf", now_s):
            state = replace(state, yaw_rad=math.inf, yaw_rate_radps=math.inf)
        if self.plan.active("estimator_frozen", now_s):
            if self._frozen is None:
                self._frozen = state
            state = replace(self._frozen, stamp_s=now_s)
        else:
            self._frozen = None
        return {**result, VEHICLE_STATE: state}


class ControllerFault(_Wrapper):
    """The controller's command with the duty of ``controller_runaway`` or ``controller_reverse``."""

    def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        result: Any = self.inner.step(inputs, now_s)
        command = result.get(CONTROL_COMMAND) if result else None
        if command is None:
            return result  # type: ignore[no-any-return]
        if self.plan.active("controller_runaway", now_s):
            command = replace(command, duty=RUNAWAY_DUTY)
        if self.plan.active("controller_reverse", now_s):
            command = replace(command, duty=REVERSE_DUTY)
        return {**result, CONTROL_COMMAND: command}


class GateCancelFault(_Wrapper):
    """The gate's step raises ``CancelledError`` once the ``gate_cancelled`` injection is in the log."""

    def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        if self.plan.announced_active("gate_cancelled", now_s):
            raise asyncio.CancelledError(f"{self.name}: cancelled (injected gate_cancelled at {now_s:g} s)")
        result: Outputs | None = self.inner.step(inputs, now_s)  # type: ignore[assignment]
        return result


class StallFault(_Wrapper):
    """While the loop stalls, the node does not step; in real time the first one blocks the loop for real."""

    async def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        window = self.plan.window("loop_stall", now_s)
        if window is not None:
            key = self.plan.windows.index(window)
            if self.plan.real_time and key not in self.plan.stalls_done:
                self.plan.stalls_done.add(key)
                time.sleep(window.end_s - now_s)  # the stall itself: nothing else runs meanwhile
            return None
        result: Any = self.inner.step(inputs, now_s)
        if hasattr(result, "__await__"):
            result = await result
        return result  # type: ignore[no-any-return]
