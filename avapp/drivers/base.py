"""One interface per device kind.

Each base class does the shared work in its public methods (validation,
clipping, zeroing of non-finite values, the safe state on ``close()``) and
calls one backend hook (``_send_*``). Backends are the hardware drivers in
this package and the simulator's drivers in ``avapp.sim.drivers``; both are
picked by name through ``avapp.drivers.registry``.

Commands are plain non-blocking calls (a VESC command is a few bytes written
to a serial port); readings are ``async`` so that fd-based devices can wait
with ``loop.add_reader`` instead of blocking the event loop.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy.typing as npt

from avapp.messages import MotorTelemetry


def finite_or(value: float, fallback: float) -> float:
    """``value`` if it is a finite number, else ``fallback`` (the safe value)."""
    return value if math.isfinite(value) else fallback


class MotorController(ABC):
    """A VESC-like brushless motor controller.

    Units are the VESC's: duty fraction -1..1, currents in A, speed in
    electrical RPM. The firmware brakes or coasts if no motor command arrives
    within its timeout (1 s by default), so callers send one every control tick.
    """

    def __init__(self, *, max_duty: float = 1.0, max_current_a: float = 60.0) -> None:
        self.max_duty = max_duty
        self.max_current_a = max_current_a
        self._closed = False

    def set_duty(self, duty: float) -> None:
        duty = finite_or(duty, 0.0)
        self._send_duty(min(self.max_duty, max(-self.max_duty, duty)))

    def set_current(self, current_a: float) -> None:
        current_a = finite_or(current_a, 0.0)
        self._send_current(min(self.max_current_a, max(-self.max_current_a, current_a)))

    def set_current_brake(self, current_a: float) -> None:
        # A brake current is a magnitude; a non-finite one still brakes a little.
        current_a = abs(finite_or(current_a, 0.0))
        self._send_current_brake(min(self.max_current_a, current_a))

    def set_rpm(self, erpm: float) -> None:
        self._send_rpm(finite_or(erpm, 0.0))

    def close(self) -> None:
        """Command zero throttle, then release the device. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send_duty(0.0)
        finally:
            self._release()

    @abstractmethod
    async def read_telemetry(self) -> MotorTelemetry:
        """The controller's latest values (COMM_GET_VALUES)."""

    @abstractmethod
    def _send_duty(self, duty: float) -> None: ...

    @abstractmethod
    def _send_current(self, current_a: float) -> None: ...

    @abstractmethod
    def _send_current_brake(self, current_a: float) -> None: ...

    @abstractmethod
    def _send_rpm(self, erpm: float) -> None: ...

    def _release(self) -> None:
        """Free the device (close the port); nothing to do by default."""


class SteeringServo(ABC):
    """A steering servo driven by a position 0..1 (VESC servo output: 1..2 ms pulses)."""

    NEUTRAL_POSITION = 0.5

    def __init__(self, *, neutral_position: float = NEUTRAL_POSITION) -> None:
        self.neutral_position = neutral_position
        self._closed = False

    def set_position(self, position: float) -> None:
        position = finite_or(position, self.neutral_position)
        self._send_position(min(1.0, max(0.0, position)))

    def close(self) -> None:
        """Centre the steering, then release the device. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send_position(self.neutral_position)
        finally:
            self._release()

    @abstractmethod
    def _send_position(self, position: float) -> None: ...

    def _release(self) -> None:
        """Free the device; nothing to do by default."""


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One image of one camera, BGR uint8 (H, W, 3)."""

    stamp_s: float
    camera: str
    image: npt.NDArray[Any]
    sequence: int


class Camera(ABC):
    """A camera (V4L2 USB, CSI through GStreamer, or the simulator's renderer)."""

    def __init__(self, name: str) -> None:
        self.name = name

    @abstractmethod
    async def read(self) -> CameraFrame:
        """The next frame; raises DriverTimeoutError if none arrives in time."""

    def close(self) -> None:
        """Release the device."""


@dataclass(frozen=True, slots=True)
class GamepadState:
    """Normalised gamepad reading: axes -1..1, buttons by action name."""

    stamp_s: float
    steer: float
    throttle: float
    buttons: frozenset[str]
    connected: bool


class Gamepad(ABC):
    """A driver's gamepad (Linux joystick events, or a scripted one in the simulator)."""

    @abstractmethod
    async def read(self) -> GamepadState:
        """The next state change; a disconnect yields ``connected=False``."""

    @abstractmethod
    def snapshot(self, now_s: float) -> GamepadState:
        """The latest reading at once (a pad held still sends nothing new: the app samples it)."""

    def rumble(self, strong: float, weak: float, duration_s: float) -> bool:
        """Rumble the pad (magnitudes 0..1) for ``duration_s``; False where it cannot (no force feedback)."""
        return False

    def close(self) -> None:
        """Release the device."""
