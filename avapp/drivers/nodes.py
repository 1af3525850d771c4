"""The nodes at the device edge: sensors onto topics, the gate's command onto actuators.

They are the only nodes that call devices. Every device call is bounded:
a reading that does not come back within its timeout is a
``DriverTimeoutError``, in real time and in lock-step time alike (a hung
call holds a lock-step clock still, so the bound is wall time). A driver's
operation or timeout error is a device fault, never a crash: it is
published once on ``events`` (and ``device_recovered`` once it clears), the
sensor's topic goes stale, and the safety gate stops the car.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

import cv2

from avapp import log
from avapp.drivers.base import Camera, Gamepad, MotorController, SteeringServo
from avapp.errors import DriverOperationError, DriverTimeoutError
from avapp.messages import ActuatorCommand, ActuatorStatus, AppEvent, CompressedImage, camera_frame
from avapp.runtime import Inputs, Node, OnMessage, Outputs, Rate
from avapp.topics import ACTUATOR_COMMAND, ACTUATOR_STATUS, EVENTS, MOTOR_TELEMETRY, TopicSpec
from avapp.vehicle import VehicleParams

T = TypeVar("T")
logger = log.get_logger("avapp.drivers")


@dataclass
class Devices:
    """What a platform hands the app: one object per device, closed by ``close_all``."""

    motor: MotorController
    servo: SteeringServo
    cameras: dict[str, Camera] = field(default_factory=dict)
    gamepad: Gamepad | None = None
    # What the devices share (a serial link, an emulator behind it): closed after them.
    shared_closers: list[Callable[[], None]] = field(default_factory=list)

    def close_all(self) -> list[str]:
        """Close every device, then what they share, each in its own ``try``; the errors, one line each."""
        errors: list[str] = []
        closers: list[tuple[str, Any]] = [("motor", self.motor), ("servo", self.servo)]
        closers += [(f"camera {name}", camera) for name, camera in self.cameras.items()]
        if self.gamepad is not None:
            closers.append(("gamepad", self.gamepad))
        for name, device in closers:
            try:
                device.close()
            except Exception as error:  # one failing close must not keep the others open
                errors.append(f"{name}: {type(error).__name__}: {error}")
        for close in self.shared_closers:
            try:
                close()
            except Exception as error:
                errors.append(f"shared link: {type(error).__name__}: {error}")
        return errors


async def bounded(call: Awaitable[T], timeout_s: float, what: str) -> T:
    """Await a device call; past ``timeout_s`` (wall time) it is a ``DriverTimeoutError``."""
    try:
        return await asyncio.wait_for(call, timeout_s)
    except asyncio.TimeoutError:
        raise DriverTimeoutError(f"{what}: no answer within {timeout_s * 1e3:.0f} ms") from None


class DeviceHealth:
    """Turns driver errors into events, once per change (not every tick)."""

    def __init__(self, source: str) -> None:
        self.source = source
        self._faults: dict[str, str | None] = {}

    def update(self, device: str, error: Exception | None, now_s: float) -> AppEvent | None:
        text = None if error is None else f"{device}: {type(error).__name__}: {error}"
        if text == self._faults.get(device):
            return None  # unchanged (a device never faulted counts as healthy)
        self._faults[device] = text
        if text is None:
            return AppEvent(now_s, "device_recovered", self.source, device)
        return AppEvent(now_s, "device_fault", self.source, text)


class MotorTelemetryNode(Node):
    """Reads the motor controller's values (COMM_GET_VALUES) at the topic's rate."""

    name = "motor_telemetry"
    outputs = (MOTOR_TELEMETRY, EVENTS)

    def __init__(self, motor: MotorController, *, timeout_s: float) -> None:
        assert MOTOR_TELEMETRY.rate_hz is not None
        self.trigger = Rate(MOTOR_TELEMETRY.rate_hz)
        self.motor = motor
        self.timeout_s = timeout_s
        self.health = DeviceHealth(self.name)

    async def step(self, inputs: Inputs, now_s: float) -> Outputs:
        del inputs
        try:
            telemetry = await bounded(self.motor.read_telemetry(), self.timeout_s, "motor telemetry")
        except (DriverOperationError, DriverTimeoutError) as error:
            # Not a crash: the topic goes stale and the safety gate stops the car.
            event = self.health.update("motor", error, now_s)
            return {EVENTS: event} if event else {}
        out: dict[TopicSpec[Any], Any] = {MOTOR_TELEMETRY: replace(telemetry, stamp_s=now_s)}
        if (event := self.health.update("motor", None, now_s)) is not None:
            out[EVENTS] = event
        return out


class ActuationNode(Node):
    """Sends every command of the safety gate to the servo and the motor, at once."""

    name = "actuation"
    inputs = (ACTUATOR_COMMAND,)
    outputs = (ACTUATOR_STATUS, EVENTS)
    trigger = OnMessage(ACTUATOR_COMMAND)

    def __init__(self, motor: MotorController, servo: SteeringServo, vehicle: VehicleParams) -> None:
        self.motor = motor
        self.servo = servo
        self.vehicle = vehicle
        self.health = DeviceHealth(self.name)
        self._last_status: tuple[bool, bool, str] | None = None

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        command = inputs.latest(ACTUATOR_COMMAND)
        if command is None:
            return {}
        events, status = self.actuate(command, now_s)
        out: dict[TopicSpec[Any], Any] = {}
        key = (status.servo_ok, status.motor_ok, status.detail)
        if key != self._last_status:  # on change only: the gate reads the latest
            self._last_status = key
            out[ACTUATOR_STATUS] = status
        # Two faults in one tick are rare; the second is reported on the next change.
        reported = [event for event in events if event is not None]
        if reported:
            out[EVENTS] = reported[0]
        return out

    def actuate(self, command: ActuatorCommand, now_s: float) -> tuple[list[AppEvent | None], ActuatorStatus]:
        """Write the command; the events of changed device health, and whether each write went through."""
        v = self.vehicle
        steer = command.steer_angle_rad if math.isfinite(command.steer_angle_rad) else 0.0
        events: list[AppEvent | None] = []
        failures: list[str] = []
        try:
            self.servo.set_position(v.servo_offset + v.servo_gain_per_rad * steer)
            events.append(self.health.update("servo", None, now_s))
        except (DriverOperationError, DriverTimeoutError) as error:
            events.append(self.health.update("servo", error, now_s))
            failures.append(f"servo: {error}")
        # A motor that cannot be written to is stopped by its own firmware
        # timeout; keep trying every tick meanwhile.
        try:
            if command.brake_current_a > 0.0:
                self.motor.set_current_brake(command.brake_current_a)
            else:
                self.motor.set_duty(command.duty)
            events.append(self.health.update("motor_command", None, now_s))
        except (DriverOperationError, DriverTimeoutError) as error:
            events.append(self.health.update("motor_command", error, now_s))
            failures.append(f"motor: {error}")
        servo_ok = not any(f.startswith("servo") for f in failures)
        motor_ok = not any(f.startswith("motor") for f in failures)
        return events, ActuatorStatus(now_s, servo_ok, motor_ok, "; ".join(failures))


def camera_topic(name: str, rate_hz: float) -> TopicSpec[CompressedImage]:
    """The topic of camera ``name``'s frames (``camera_<name>``)."""
    return TopicSpec(f"camera_{name}", CompressedImage, rate_hz, f"camera_{name}", f"frames of camera {name}, JPEG")


class CameraNode(Node):
    """Reads one camera at a rate and publishes its frames, JPEG-encoded off the event loop."""

    def __init__(
        self,
        camera: Camera,
        *,
        rate_hz: float,
        timeout_s: float,
        jpeg_quality: int,
        start_timeout_s: float | None = None,
    ) -> None:
        self.camera = camera
        # The first frame may take the device's start-up; after one has come, every read the timeout.
        self.start_timeout_s = timeout_s if start_timeout_s is None else max(start_timeout_s, timeout_s)
        self._started = False
        self.name = f"camera_{camera.name}"
        self.topic = camera_topic(camera.name, rate_hz)
        self.outputs = (self.topic, EVENTS)
        self.trigger = Rate(rate_hz)
        self.timeout_s = timeout_s
        self.jpeg_quality = jpeg_quality
        self.health = DeviceHealth(self.name)

    async def step(self, inputs: Inputs, now_s: float) -> Outputs:
        del inputs
        timeout_s = self.timeout_s if self._started else self.start_timeout_s
        try:
            frame = await bounded(self.camera.read(), timeout_s, f"camera {self.camera.name}")
        except (DriverOperationError, DriverTimeoutError) as error:
            event = self.health.update(self.camera.name, error, now_s)
            return {EVENTS: event} if event else {}
        self._started = True
        quality = self.jpeg_quality

        def encode() -> bytes:
            ok, data = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, quality])
            if not ok:
                raise DriverOperationError(f"camera {self.camera.name}: frame {frame.sequence} does not encode")
            return bytes(data)

        data = await asyncio.get_running_loop().run_in_executor(None, encode)
        image = CompressedImage(frame.stamp_s, camera_frame(self.camera.name), "jpeg", data, frame.sequence)
        out: dict[TopicSpec[Any], Any] = {self.topic: image}
        if (event := self.health.update(self.camera.name, None, now_s)) is not None:
            out[EVENTS] = event
        return out
