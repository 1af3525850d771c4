"""``avapp smoke [--spin] [--sim]``: is every device of the car there and working?

Run on the car before a drive (wheels off the ground for ``--spin``). Checks,
each a row of a pass/fail table, exit 1 if any fails:

- every configured camera opens and delivers frames at its camera file's
  resolution, with the measured frame rate and capture-to-read latency;
- the motor controller answers: firmware (where the driver reports it),
  input voltage, fault code;
- a servo sweep over the profile's steering range and back to neutral;
- ``--spin``: a short low-duty spin and the measured ERPM;
- the gamepad is present (its joystick device sends its initial state);
- the detector model loads and runs one batch (skipped, with a line
  saying so, when no model is configured);
- the pipeline's timing beside the study's Table 1: four camera images
  through the detector in one batch, four stereo pairs through matching
  and the floor, and meanwhile a 100 Hz task's lateness on the event loop
  (it fails past the loop guard's deadline).

A device that is missing fails its row with one line naming it; the other
checks still run. ``--sim`` runs the same checks on simulated devices: the
simulator's motor and servo, file cameras replaying frames rendered from the
simulated world, and a joystick device fed the events a real one sends.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib
import math
import os
import select
import statistics
import struct
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable, Sequence
from contextlib import ExitStack, suppress
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from avapp import log
from avapp.config import Config, load_config
from avapp.drivers.base import Camera, MotorController, SteeringServo
from avapp.errors import AvappError, ConfigError
from avapp.vehicle import VehicleParams

T = TypeVar("T")

# A VESC's input range; outside it the battery is not connected or not the car's.
MIN_INPUT_VOLTAGE_V = 6.0
MAX_INPUT_VOLTAGE_V = 60.0
# A camera passes at this fraction of the frame rate asked of it.
MIN_FPS_FRACTION = 0.8
# ERPM a spin must reach (a motor that turns at all at low duty does).
MIN_SPIN_ERPM = 200.0
SERVO_STEP_S = 0.05
# struct js_event (linux/joystick.h): u32 time_ms, s16 value, u8 type, u8 number.
JS_EVENT = struct.Struct("<IhBB")
JS_EVENT_BUTTON, JS_EVENT_AXIS, JS_EVENT_INIT = 0x01, 0x02, 0x80


@dataclass(frozen=True)
class Check:
    """One row: ``ok`` True (pass), False (fail) or None (skipped), and one line of detail."""

    name: str
    ok: bool | None
    detail: str

    @property
    def result(self) -> str:
        return {True: "PASS", False: "FAIL", None: "SKIP"}[self.ok]


def table(checks: Sequence[Check]) -> str:
    width = max(len("check"), *(len(c.name) for c in checks))
    lines = [f"{'check':{width}s}  result  detail"]
    lines += [f"{c.name:{width}s}  {c.result:6s}  {c.detail}" for c in checks]
    failed = sum(c.ok is False for c in checks)
    lines.append(f"{len(checks)} checks: {failed} failed" if failed else f"{len(checks)} checks: all passed")
    return "\n".join(lines)


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return text if isinstance(error, AvappError) else f"{type(error).__name__}: {text}"


async def _bounded(call: Awaitable[T], timeout_s: float, what: str) -> T:
    try:
        return await asyncio.wait_for(call, timeout_s)
    except asyncio.TimeoutError:
        raise TimeoutError(f"{what}: no answer within {timeout_s:.1f} s") from None


# --- cameras ---------------------------------------------------------------------


async def check_camera(
    camera: Camera, size: tuple[int, int], rate_hz: float, seconds: float, wait_s: float = 3.0
) -> Check:
    """Frames for ``seconds`` after the first (waited for up to ``wait_s``): size, frame rate, latency."""
    from avapp.drivers.capture import ThreadedCamera

    name = f"camera {camera.name}"
    width, height = size
    first_s = max(wait_s, 5.0 / rate_hz)
    deadline_s = time.monotonic() + first_s
    while True:  # the first frame, through the device's reconnects
        try:
            frame = await _bounded(camera.read(), first_s, f"camera {camera.name}")
            break
        except (AvappError, TimeoutError) as error:
            if time.monotonic() >= deadline_s:
                return Check(name, False, _one_line(error))
            await asyncio.sleep(0.05)
    first = frame
    stamps = [frame.stamp_s]
    shapes = {frame.image.shape}
    end_s = time.monotonic() + seconds
    try:
        while time.monotonic() < end_s:
            frame = await _bounded(camera.read(), max(1.0, 5.0 / rate_hz), f"camera {camera.name}")
            stamps.append(frame.stamp_s)
            shapes.add(frame.image.shape)
    except (AvappError, TimeoutError) as error:
        return Check(name, False, f"lost after {len(stamps)} frames: {_one_line(error)}")
    # The device's rate: frames captured (sequence numbers) over their capture times, so that
    # frames a slow reader skipped still count; the reader's drops are reported beside it.
    span_s = frame.stamp_s - first.stamp_s
    fps = (frame.sequence - first.sequence) / span_s if span_s > 0.0 else 0.0
    detail = f"{width}x{height} (both eyes), {fps:.1f} fps of {rate_hz:g}"
    if isinstance(camera, ThreadedCamera):
        stats = camera.stats()
        detail += f", latency {stats.latency_mean_s * 1e3:.1f} ms mean {stats.latency_max_s * 1e3:.1f} max"
        detail += f", {stats.dropped} dropped, {stats.missed} missed"
    wrong = sorted(f"{s[1]}x{s[0]}" for s in shapes if s[:2] != (height, width))
    if wrong:
        return Check(name, False, f"frames of {', '.join(wrong)}, expected {width}x{height}")
    if fps < MIN_FPS_FRACTION * rate_hz:
        return Check(name, False, detail + f": below {MIN_FPS_FRACTION * rate_hz:.1f} fps")
    return Check(name, True, detail)


# --- motor controller and servo ----------------------------------------------------


def _firmware(motor: MotorController) -> str | None:
    """The firmware version a driver reports (the VESC's link holds it), if any."""
    for owner in (motor, getattr(motor, "link", None)):
        version = getattr(owner, "firmware", None)
        if version is not None:
            return str(version)
    return None


async def check_motor(motor: MotorController, timeout_s: float) -> Check:
    try:
        telemetry = await _bounded(motor.read_telemetry(), timeout_s, "motor telemetry")
    except (AvappError, OSError, TimeoutError) as error:
        return Check("motor controller", False, _one_line(error))
    firmware = _firmware(motor)
    volts = telemetry.input_voltage_v
    detail = (
        f"firmware {firmware}" if firmware else f"firmware not reported by {type(motor).__name__}"
    ) + f", input {volts:.1f} V, fault code {telemetry.fault_code}"
    if not (math.isfinite(volts) and MIN_INPUT_VOLTAGE_V <= volts <= MAX_INPUT_VOLTAGE_V):
        return Check("motor controller", False, detail + f": input voltage outside {MIN_INPUT_VOLTAGE_V:g}..60 V")
    if telemetry.fault_code != 0:
        return Check("motor controller", False, detail + ": the controller reports a fault")
    return Check("motor controller", True, detail)


def sweep_positions(vehicle: VehicleParams, step: float = 0.1) -> list[float]:
    """Neutral, to one steering limit, to the other, back to neutral: servo positions 0..1."""
    neutral = vehicle.servo_offset
    reach = abs(vehicle.servo_gain_per_rad) * vehicle.max_steer_rad
    low, high = max(0.0, neutral - reach), min(1.0, neutral + reach)

    def ramp(a: float, b: float) -> list[float]:
        n = max(1, math.ceil(abs(b - a) / step))
        return [a + (b - a) * k / n for k in range(1, n + 1)]

    return [neutral, *ramp(neutral, high), *ramp(high, low), *ramp(low, neutral)]


async def check_servo(servo: SteeringServo, vehicle: VehicleParams) -> Check:
    positions = sweep_positions(vehicle)
    try:
        for position in positions:
            servo.set_position(position)
            await asyncio.sleep(SERVO_STEP_S)
    except (AvappError, OSError) as error:
        return Check("servo sweep", False, _one_line(error))
    finally:
        with suppress(AvappError, OSError):
            servo.set_position(vehicle.servo_offset)
    return Check(
        "servo sweep",
        True,
        f"{min(positions):.2f}..{max(positions):.2f} and back to {vehicle.servo_offset:.2f}, "
        f"{len(positions)} positions in {len(positions) * SERVO_STEP_S:.1f} s",
    )


async def check_spin(motor: MotorController, duty: float, seconds: float, timeout_s: float) -> Check:
    """Low duty for ``seconds``, commanded every 50 ms (inside the firmware's timeout); the ERPM reached."""
    erpm: list[float] = []
    try:
        end_s = time.monotonic() + seconds
        while time.monotonic() < end_s:
            motor.set_duty(duty)
            telemetry = await _bounded(motor.read_telemetry(), timeout_s, "motor telemetry")
            erpm.append(telemetry.erpm)
            await asyncio.sleep(0.05)
    except (AvappError, OSError, TimeoutError) as error:
        return Check("motor spin", False, _one_line(error))
    finally:
        with suppress(AvappError, OSError):
            motor.set_duty(0.0)
    late = [e for e in erpm[len(erpm) // 2 :] if math.isfinite(e)] or [0.0]
    reached = statistics.median(late)
    detail = f"duty {duty:.2f} for {seconds:.1f} s: {reached:.0f} ERPM (median of the second half)"
    if math.copysign(1.0, duty) * reached < MIN_SPIN_ERPM:
        return Check("motor spin", False, detail + f", below {MIN_SPIN_ERPM:.0f}: the motor does not turn")
    return Check("motor spin", True, detail)


# --- gamepad and detector ---------------------------------------------------------------


def check_gamepad(path: str, timeout_s: float = 1.0) -> Check:
    """The joystick device opens and sends its initial state (the kernel sends it on open)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as error:
        return Check("gamepad", False, f"gamepad: {path}: {error.strerror or error} (not plugged in or paired?)")
    axes: set[int] = set()
    buttons: set[int] = set()
    try:
        deadline_s = time.monotonic() + timeout_s
        data = b""
        while (remaining_s := deadline_s - time.monotonic()) > 0:
            if not select.select([fd], [], [], remaining_s)[0]:
                break
            chunk = os.read(fd, 64 * JS_EVENT.size)
            if not chunk:
                break
            data += chunk
            usable = len(data) - len(data) % JS_EVENT.size
            for _, _, kind, number in JS_EVENT.iter_unpack(data[:usable]):
                if kind & JS_EVENT_INIT:
                    (axes if kind & JS_EVENT_AXIS else buttons).add(number)
            data = data[usable:]
            if axes and buttons:
                break
    except OSError as error:
        return Check("gamepad", False, f"gamepad: {path}: {error.strerror or error}")
    finally:
        os.close(fd)
    if not (axes and buttons):
        return Check("gamepad", False, f"gamepad: {path}: no initial state within {timeout_s:g} s (not a joystick?)")
    return Check("gamepad", True, f"{path}: {len(axes)} axes, {len(buttons)} buttons")


def configured_model(config: Config) -> Path | None:
    """The detector model of ``[detector]`` where this build has that section, else the shipped one.

    None (the check is skipped) when no model is configured or the shipped one is not in this build.
    """
    detector: Any = getattr(config, "detector", None)
    if detector is not None:
        if getattr(detector, "kind", "onnx") != "onnx" or (detector.model == "shipped" and not _shipped_model()):
            return None
        return Path(detector.model_path())
    return _shipped_model()


def _shipped_model() -> Path | None:
    try:
        module: Any = importlib.import_module("avapp.pipeline.detector")
        path = Path(module.shipped_model_path())
    except (ImportError, AttributeError):
        return None
    return path if path.is_file() else None


def check_detector(model: Path | None) -> Check:
    """Load the model with ONNX Runtime (GPU providers first) and time one batch of camera-sized input."""
    if model is None:
        return Check(
            "detector",
            None,
            "no model to load (none configured with --model or detector.model, none shipped): not checked",
        )
    if not model.is_file():
        return Check("detector", False, f"detector: {model}: no such file")
    import numpy as np

    ort: Any = importlib.import_module("onnxruntime")

    preferred = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
    providers = [p for p in preferred if p in ort.get_available_providers()]
    try:
        start_s = time.perf_counter()
        session = ort.InferenceSession(str(model), providers=providers)
        load_s = time.perf_counter() - start_s
        feeds = {}
        for spec in session.get_inputs():
            dtype = {"tensor(float16)": np.float16, "tensor(uint8)": np.uint8}.get(spec.type, np.float32)
            # Dynamic dims: one image, three channels, 640 px sides (the usual detector input).
            shape = [
                d if isinstance(d, int) and d > 0 else (1, 3)[i] if i < 2 else 640 for i, d in enumerate(spec.shape)
            ]
            feeds[spec.name] = np.zeros(shape, dtype=dtype)
        session.run(None, feeds)  # the first run builds the providers' kernels
        start_s = time.perf_counter()
        session.run(None, feeds)
        run_s = time.perf_counter() - start_s
    except Exception as error:  # ONNX Runtime raises its own exception types
        return Check("detector", False, f"detector: {model.name}: {_one_line(error)}")
    shapes = ", ".join("x".join(map(str, a.shape)) for a in feeds.values())
    return Check(
        "detector",
        True,
        f"{model.name} on {session.get_providers()[0]}: loaded in {load_s:.2f} s, one batch ({shapes}) "
        f"in {run_s * 1e3:.1f} ms",
    )


# --- the devices -----------------------------------------------------------------------


@dataclass
class SmokeDevices:
    """What the checks run on; a device that could not be made is its error line."""

    motor: MotorController | str
    servo: SteeringServo | str
    cameras: dict[str, Camera | str]
    sizes: dict[str, tuple[int, int]]
    rates: dict[str, float]
    gamepad: str
    vehicle: VehicleParams
    # Run after the devices are closed (the VESC emulator behind the sim's driver).
    after_close: Callable[[], None] | None = None

    def close(self) -> None:
        closers = [d.close for d in (self.motor, self.servo, *self.cameras.values()) if not isinstance(d, str)]
        if self.after_close is not None:
            closers.append(self.after_close)
        for close in closers:
            try:
                close()
            except Exception as error:  # one failing close must not keep the others open
                print(f"avapp smoke: close failed: {_one_line(error)}", file=sys.stderr)


def _build(make: Callable[[], T]) -> T | str:
    try:
        return make()
    except (AvappError, OSError) as error:
        return _one_line(error)


def _cameras(config: Config) -> tuple[dict[str, Camera | str], dict[str, tuple[int, int]], dict[str, float]]:
    from avapp.drivers.cameras import camera_specs
    from avapp.drivers.registry import driver_factory

    cameras: dict[str, Camera | str] = {}
    sizes: dict[str, tuple[int, int]] = {}
    rates: dict[str, float] = {}
    for spec in camera_specs(config.cameras):
        sizes[spec.name] = (2 * spec.width_px, spec.height_px)
        rates[spec.name] = spec.device.frame_rate_hz
        factory = driver_factory("camera", spec.device.driver)
        cameras[spec.name] = _build(partial(factory, spec, None))
    return cameras, sizes, rates


def car_devices(config: Config, gamepad: str) -> SmokeDevices:
    from avapp.drivers.car import CarResources
    from avapp.drivers.registry import driver_factory

    vehicle, _ = config.vehicle_profile(config.app.vehicle)
    shared = CarResources(config.drivers.serial_port, config.drivers.serial_baudrate)
    drivers = config.drivers
    motor = _build(lambda: driver_factory("motor", drivers.motor)(drivers, shared))
    servo = _build(lambda: driver_factory("servo", drivers.servo)(drivers, shared))
    cameras, sizes, rates = _cameras(config)
    return SmokeDevices(motor, servo, cameras, sizes, rates, gamepad, vehicle)


# The events a joystick sends on open: its state, each marked JS_EVENT_INIT (8 axes, 11 buttons).
_SIM_PAD = b"".join(JS_EVENT.pack(0, 0, JS_EVENT_INIT | JS_EVENT_BUTTON, n) for n in range(11)) + b"".join(
    JS_EVENT.pack(0, 0, JS_EVENT_INIT | JS_EVENT_AXIS, n) for n in range(8)
)


def sim_gamepad(folder: Path, stack: ExitStack) -> str:
    """A FIFO that delivers a joystick's initial events to whoever opens it (``check_gamepad``)."""
    path = folder / "js0"
    os.mkfifo(path)
    # Open both ends here (the reader first, non-blocking), so the events wait in the pipe.
    reader = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    writer = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
    os.write(writer, _SIM_PAD)
    stack.callback(os.close, writer)
    stack.callback(os.close, reader)
    return str(path)


def sim_devices(
    config: Config, folder: Path, stack: ExitStack, gamepad: str | None, *, emulator: bool = False
) -> SmokeDevices:
    """The simulator's motor and servo on a world kept in real time (or the car's VESC driver on the
    VESC emulator over a pty, ``emulator``); file cameras of rendered frames."""
    import cv2

    from avapp.camera import load_rig, write_rig
    from avapp.drivers.cameras import CameraDeviceConfig
    from avapp.sim.cameras import RigRenderer
    from avapp.sim.drivers import SimResources, sim_motor, sim_servo
    from avapp.sim.platform import PlantNode
    from avapp.sim.render import SceneRenderer
    from avapp.sim.scenario import Pose2D, load_scenario
    from avapp.sim.world import SimWorld

    vehicle, _ = config.vehicle_profile(config.app.vehicle)
    scenario = load_scenario(config.sim.scenario)
    world = SimWorld(
        scenario,
        vehicle,
        substep_s=config.sim.physics_substep_s,
        command_timeout_s=config.drivers.vesc_timeout_s,
        timeout_brake_current_a=config.drivers.vesc_timeout_brake_current_a,
    )
    plant = PlantNode(world)
    origin_s = time.monotonic()
    shared = SimResources(
        world=world,
        vehicle=vehicle,
        max_duty=config.safety.max_duty,
        sync=lambda: plant.advance_to(time.monotonic() - origin_s),
    )
    motor: MotorController | str
    servo: SteeringServo | str
    after_close: Callable[[], None] | None = None
    if emulator:
        try:
            emulated: Any = importlib.import_module("avapp.sim.vesc_emulator")
        except ImportError:
            raise ConfigError("--vesc emulator: the VESC emulator is not in this build") from None
        opened = _build(
            lambda: emulated.open_emulated_vesc(
                world, vehicle, config.drivers, sync=shared.sync, max_duty=config.safety.max_duty
            )
        )
        if isinstance(opened, str):
            motor = servo = opened
        else:
            motor, servo, after_close = opened
    else:
        motor = _build(lambda: sim_motor(config.drivers, shared))
        servo = _build(lambda: sim_servo(config.drivers, shared))
    # Each fitted camera replays frames rendered along the start of the route at the
    # render size; a camera configured as a file keeps its file (a recorded drive).
    size = (config.sim.cameras.render_width_px, config.sim.cameras.render_height_px)
    rendered = load_rig(config.cameras.rig).scaled(*size)
    renderer = RigRenderer(SceneRenderer(scenario), rendered)
    start = scenario.start
    entries: dict[str, CameraDeviceConfig] = {}
    for name, device in config.cameras.devices.items():
        if device.driver == "file":
            entries[name] = device
            continue
        frames = folder / f"camera_{name}"
        frames.mkdir()
        for k in range(6):
            ahead_m = 0.05 * k
            pose = Pose2D(
                start.x_m + ahead_m * math.cos(start.yaw_rad),
                start.y_m + ahead_m * math.sin(start.yaw_rad),
                start.yaw_rad,
            )
            cv2.imwrite(str(frames / f"{k:03d}.png"), renderer.render_pair(name, pose, sequence=k))
        entries[name] = replace(device, driver="file", device=str(frames))
    rig_file = write_rig(rendered, folder / "rig")
    cameras_config = replace(config.cameras, rig=str(rig_file), **entries)  # type: ignore[arg-type]
    cameras, sizes, rates = _cameras(replace(config, cameras=cameras_config))
    pad = gamepad if gamepad is not None else sim_gamepad(folder, stack)
    return SmokeDevices(motor, servo, cameras, sizes, rates, pad, vehicle, after_close)


# --- the command --------------------------------------------------------------------------


async def run_checks(devices: SmokeDevices, args: argparse.Namespace, config: Config) -> list[Check]:
    timeout_s = max(config.drivers.read_timeout_s, 0.5)
    camera_names = list(devices.cameras)

    async def camera(name: str) -> Check:
        device = devices.cameras[name]
        if isinstance(device, str):
            return Check(f"camera {name}", False, device)
        return await check_camera(device, devices.sizes[name], devices.rates[name], args.seconds, args.wait)

    checks = list(await asyncio.gather(*(camera(name) for name in camera_names)))
    if isinstance(devices.motor, str):
        checks.append(Check("motor controller", False, devices.motor))
    else:
        checks.append(await check_motor(devices.motor, timeout_s))
    if isinstance(devices.servo, str):
        checks.append(Check("servo sweep", False, devices.servo))
    else:
        checks.append(await check_servo(devices.servo, devices.vehicle))
    if not args.spin:
        checks.append(Check("motor spin", None, "add --spin, wheels off the ground"))
    elif isinstance(devices.motor, str):
        checks.append(Check("motor spin", False, devices.motor))
    else:
        checks.append(await check_spin(devices.motor, args.duty, args.spin_seconds, timeout_s))
    checks.append(check_gamepad(devices.gamepad))
    model = args.model if args.model is not None else configured_model(config)
    checks.append(await asyncio.get_running_loop().run_in_executor(None, check_detector, model))
    # The pipeline's timing beside the study's Table 1: perception in an executor, the loop's lateness meanwhile.
    loop = asyncio.get_running_loop()
    lateness, perception = await asyncio.gather(
        check_loop_lateness(deadline_s=config.liveness.deadline_s),
        loop.run_in_executor(None, check_perception_time, config),
    )
    checks += [perception, await loop.run_in_executor(None, check_stereo_time, config), lateness]
    return checks


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


def _duty(text: str) -> float:
    value = float(text)
    if not 0.0 < abs(value) <= 0.2:
        raise argparse.ArgumentTypeError(f"a low duty: 0 < |duty| <= 0.2, got {text}")
    return value


def _seconds(text: str) -> float:
    value = float(text)
    if not 0.0 < value <= 60.0:
        raise argparse.ArgumentTypeError(f"seconds in (0, 60], got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="avapp smoke", description="Is every device of the car there and working? A pass/fail table.")
    parser.add_argument("--sim", action="store_true", help="the same checks on simulated devices")
    parser.add_argument(
        "--vesc", choices=("emulator",), help="with --sim: the car's VESC driver on the VESC emulator (a pty)"
    )
    parser.add_argument("--spin", action="store_true", help="also spin the motor at low duty (wheels off the ground!)")
    parser.add_argument("--duty", type=_duty, default=0.06, help="duty of the spin (default 0.06)")
    parser.add_argument(
        "--spin-seconds", type=_seconds, default=1.0, metavar="S", help="length of the spin (default 1)"
    )
    parser.add_argument(
        "--seconds", type=_seconds, default=2.0, metavar="S", help="frames counted per camera (default 2)"
    )
    parser.add_argument(
        "--wait", type=_seconds, default=3.0, metavar="S", help="for a camera's first frame (default 3)"
    )
    parser.add_argument("--model", type=Path, metavar="PATH", help="detector ONNX model (default: detector.model)")
    parser.add_argument("--gamepad", metavar="PATH", help="joystick device (default: gamepad.device)")
    parser.add_argument("--config", type=Path, metavar="PATH", help="config file on top of the typed defaults")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    return parser


def main(argv: Sequence[str]) -> int:
    log.configure("error")
    try:
        args = build_parser().parse_args(list(argv))
        config = load_config(args.config, args.set)
        with ExitStack() as stack:
            if args.sim:
                folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="avapp-smoke-")))
                devices = sim_devices(config, folder, stack, args.gamepad, emulator=args.vesc == "emulator")
            elif args.vesc is not None:
                raise ConfigError("--vesc is for the simulator: add --sim")
            else:
                devices = car_devices(config, args.gamepad or config.gamepad.device)
            try:
                checks = asyncio.run(run_checks(devices, args, config))
            finally:
                devices.close()
    except ConfigError as error:
        print(f"avapp smoke: {error}", file=sys.stderr)
        return 2
    print(table(checks))
    return 1 if any(c.ok is False for c in checks) else 0


# --- the pipeline's timing, beside the study's Table 1 ------------------------------------

# Table 1 of the study: YOLOv7-tiny (PyTorch) on the Jetson Xavier NX, one 640 x 480 image.
STUDY_MS_PER_IMAGE = 36.0
CAMERAS = 4


def check_perception_time(config: Config, repeats: int = 5) -> Check:
    """The configured detector on four camera-sized images in one batch, as the car runs it."""
    import numpy as np

    from avapp.camera import load_rig
    from avapp.pipeline.detector import make_detector

    try:
        detector = make_detector(config.detector)
    except ConfigError as error:
        return Check("perception time", None, f"no detector to time: {error}")
    try:
        eye = load_rig(config.app.vehicle).pairs[0].eyes[0]
        rng = np.random.default_rng(0)
        images = [rng.integers(0, 256, (eye.height_px, eye.width_px, 3), dtype=np.uint8) for _ in range(CAMERAS)]
        detector.detect(images)  # the first batch builds the providers' kernels
        runs_s = []
        for _ in range(repeats):
            start_s = time.perf_counter()
            detector.detect(images)
            runs_s.append(time.perf_counter() - start_s)
    except Exception as error:  # ONNX Runtime raises its own exception types
        return Check("perception time", False, f"perception: {_one_line(error)}")
    finally:
        detector.close()
    batch_ms = 1e3 * sorted(runs_s)[len(runs_s) // 2]
    study_ms = CAMERAS * STUDY_MS_PER_IMAGE
    return Check(
        "perception time",
        True,
        f"four {eye.width_px}x{eye.height_px} images in one batch: {batch_ms:.0f} ms ({1e3 / batch_ms:.1f} Hz); "
        f"the study's Table 1, one image at a time on the Xavier NX: {study_ms:.0f} ms ({study_ms / batch_ms:.1f}x)",
    )


def check_stereo_time(config: Config, repeats: int = 5) -> Check:
    """Four pairs through rectification, matching and the floor, on textured frames of the rig's size."""
    import numpy as np

    from avapp.camera import load_rig
    from avapp.pipeline.stereo import StereoObstacles

    try:
        rig = load_rig(config.app.vehicle)
        eye = rig.pairs[0].eyes[0]
        work = StereoObstacles.for_rig(rig, config.app.vehicle, (eye.width_px, eye.height_px), config.stereo)
        rng = np.random.default_rng(0)
        grey = rng.integers(0, 256, (eye.height_px, eye.width_px), dtype=np.uint8)
        frames = {name: (grey, np.roll(grey, -8, axis=1)) for name in work.processors}
        work.process(frames, 0.0)
        runs_s = []
        for k in range(repeats):
            start_s = time.perf_counter()
            work.process(frames, 0.1 * (k + 1))
            runs_s.append(time.perf_counter() - start_s)
    except (ConfigError, OSError, ValueError) as error:
        return Check("stereo time", False, f"stereo: {_one_line(error)}")
    cycle_ms = 1e3 * sorted(runs_s)[len(runs_s) // 2]
    return Check(
        "stereo time",
        True,
        f"{len(frames)} pairs at {config.stereo.width_px}x{config.stereo.height_px}: {cycle_ms:.0f} ms a cycle "
        f"({1e3 / cycle_ms:.1f} Hz; the study's stereo matching did not work, so no figure to compare)",
    )


async def check_loop_lateness(seconds: float = 2.0, rate_hz: float = 100.0, deadline_s: float = 0.09) -> Check:
    """A 100 Hz periodic task on this event loop, as the control loop runs: how late its ticks come.

    It fails where a tick came later than the loop guard's deadline (``liveness.deadline_s``): the guard
    would have braked the car.
    """
    from avapp.clock import RealClock, run_periodic

    clock = RealClock()
    late_s: list[float] = []
    start_s = clock.now()

    def step(now_s: float) -> None:
        tick = round((now_s - start_s) * rate_hz)
        late_s.append(max(now_s - (start_s + tick / rate_hz), 0.0))

    task = asyncio.ensure_future(run_periodic(clock, "smoke_loop", rate_hz, step))
    await asyncio.sleep(seconds)
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    ordered = sorted(late_s)
    p50, p99 = ordered[len(ordered) // 2], ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return Check(
        "control loop lateness",
        ordered[-1] < deadline_s,
        f"{len(ordered)} ticks at {rate_hz:g} Hz beside the perception: late by p50 {p50 * 1e3:.2f} ms,"
        f" p99 {p99 * 1e3:.2f} ms, max {ordered[-1] * 1e3:.1f} ms (fails past the loop guard's"
        f" {deadline_s * 1e3:.0f} ms)",
    )
