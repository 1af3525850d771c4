"""The VESC as the car's motor controller and steering servo, over one serial link.

``open_vesc`` opens the link (and checks the firmware) and builds both
devices on it; the registry's per-kind factories (``vesc_motor``,
``vesc_servo``) share that one pair for the same port, so that the motor and
the servo never open the port twice. The link closes when both are closed.

Low battery and over-temperature are reported in ``MotorTelemetry.fault_code``
with the firmware's own codes (under-voltage 2, MOSFET 5, motor 6) once a
reading passes the limits of ``[drivers]`` for ``LIMIT_READINGS`` polls in a
row, before the firmware's own cut-off: the safety gate stops the car on any
non-zero code. ``MotorTelemetry`` also carries the measured values behind
them: input voltage and current, the hottest MOSFET's and the motor's temperature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from avapp.config import DriversConfig
from avapp.drivers.base import MotorController, SteeringServo
from avapp.drivers.vesc.link import SerialFactory, VescLink
from avapp.drivers.vesc.protocol import (
    FaultCode,
    SetCurrent,
    SetCurrentBrake,
    SetDuty,
    SetRpm,
    SetServoPos,
    Values,
)
from avapp.errors import DriverOperationError
from avapp.messages import MotorTelemetry

if TYPE_CHECKING:  # the car platform imports this module, not the other way round
    from avapp.drivers.car import CarResources

# Consecutive telemetry readings (50 Hz) past a limit before it counts: a
# battery sags for a moment under a hard acceleration, a real low one stays low.
LIMIT_READINGS = 10


@dataclass(frozen=True)
class VescLimits:
    """Where the car stops before the firmware's own protection cuts in."""

    low_battery_v: float
    max_fet_temp_c: float
    max_motor_temp_c: float

    @classmethod
    def from_config(cls, section: DriversConfig) -> VescLimits:
        return cls(section.vesc_low_battery_v, section.vesc_max_fet_temp_c, section.vesc_max_motor_temp_c)


# A flagged limit clears only this far back inside it: a pack resting at the limit, or a
# controller cooling by a degree, must not flap the code (the car could be armed on it).
RELEASE_MARGIN_V = 0.5
RELEASE_MARGIN_C = 10.0


class LimitWatch:
    """Pure step: a firmware fault code, or the code of a limit held for ``readings`` polls.

    A limit's code stands, once flagged, until a reading is back inside the
    limit by ``RELEASE_MARGIN_V`` (the pack) or ``RELEASE_MARGIN_C`` (the temperatures).
    """

    def __init__(self, limits: VescLimits, *, readings: int = LIMIT_READINGS) -> None:
        self.limits = limits
        self.readings = readings
        self._counts: dict[FaultCode, int] = {}
        self._flagged: set[FaultCode] = set()

    def fault_code(self, values: Values) -> int:
        if values.fault_code != FaultCode.NONE:
            return values.fault_code
        lim = self.limits
        fet_c = max(values.temp_fet_c, values.temp_fet1_c, values.temp_fet2_c, values.temp_fet3_c)
        # (past the limit, back inside it by the margin) per limit
        readings = {
            FaultCode.UNDER_VOLTAGE: (
                values.input_voltage_v < lim.low_battery_v,
                values.input_voltage_v >= lim.low_battery_v + RELEASE_MARGIN_V,
            ),
            FaultCode.OVER_TEMP_FET: (fet_c > lim.max_fet_temp_c, fet_c <= lim.max_fet_temp_c - RELEASE_MARGIN_C),
            FaultCode.OVER_TEMP_MOTOR: (
                values.temp_motor_c > lim.max_motor_temp_c,
                values.temp_motor_c <= lim.max_motor_temp_c - RELEASE_MARGIN_C,
            ),
        }
        code = FaultCode.NONE
        for fault, (breached, released) in readings.items():
            self._counts[fault] = self._counts.get(fault, 0) + 1 if breached else 0
            if self._counts[fault] >= self.readings:
                self._flagged.add(fault)
            elif released:
                self._flagged.discard(fault)
            if code == FaultCode.NONE and fault in self._flagged:
                code = fault
        return int(code)


class VescMotorController(MotorController):
    """Duty, current, brake and RPM commands and COMM_GET_VALUES telemetry on a ``VescLink``."""

    def __init__(
        self, link: VescLink, limits: VescLimits, *, max_duty: float = 1.0, max_current_a: float = 60.0
    ) -> None:
        super().__init__(max_duty=max_duty, max_current_a=max_current_a)
        self.link = link
        self.watch = LimitWatch(limits)
        # The whole last reading (temperatures, currents, status); None before one and after a failed one.
        self.values: Values | None = None
        link.acquire()

    def _send_duty(self, duty: float) -> None:
        self.link.send(SetDuty(duty).payload())

    def _send_current(self, current_a: float) -> None:
        self.link.send(SetCurrent(current_a).payload())

    def _send_current_brake(self, current_a: float) -> None:
        self.link.send(SetCurrentBrake(current_a).payload())

    def _send_rpm(self, erpm: float) -> None:
        self.link.send(SetRpm(erpm).payload())

    async def read_telemetry(self) -> MotorTelemetry:
        try:
            payload = await self.link.get_values()
        except DriverOperationError:
            self.values = None  # the last reading went with the link: nobody may take it for a fresh one
            raise
        values = Values.parse(payload)
        if values is None:
            self.values = None
            raise DriverOperationError(f"COMM_GET_VALUES reply of {len(payload)} bytes: not the 5.x/6.x layout")
        self.values = values
        return MotorTelemetry(
            stamp_s=0.0,  # the telemetry node stamps it with the app's clock
            erpm=values.erpm,
            duty=values.duty,
            motor_current_a=values.motor_current_a,
            input_voltage_v=values.input_voltage_v,
            tachometer=values.tachometer,
            fault_code=self.watch.fault_code(values),
            timed_out=values.timed_out,
            input_current_a=values.input_current_a,
            temp_fet_c=max(values.temp_fet_c, values.temp_fet1_c, values.temp_fet2_c, values.temp_fet3_c),
            temp_motor_c=values.temp_motor_c,
        )

    def _release(self) -> None:
        self.link.release()


class VescSteeringServo(SteeringServo):
    """The VESC's servo output (COMM_SET_SERVO_POS, position 0..1)."""

    def __init__(self, link: VescLink, *, neutral_position: float = SteeringServo.NEUTRAL_POSITION) -> None:
        super().__init__(neutral_position=neutral_position)
        self.link = link
        link.acquire()

    def _send_position(self, position: float) -> None:
        self.link.send(SetServoPos(position).payload())

    def _release(self) -> None:
        self.link.release()


@dataclass(frozen=True)
class VescPair:
    """The two devices of one VESC and the link they share."""

    link: VescLink
    motor: VescMotorController
    servo: VescSteeringServo


def open_vesc(
    section: DriversConfig,
    port: str,
    baudrate: int,
    *,
    max_duty: float = 1.0,
    max_current_a: float = 60.0,
    servo_neutral: float = SteeringServo.NEUTRAL_POSITION,
    serial_factory: SerialFactory | None = None,
) -> VescPair:
    """Open the VESC on ``port`` (``DriverInitError``, one line, if it cannot) and build both devices."""
    # Keep-alive at a tenth of the firmware's command timeout, 0.1 s when that is off.
    keepalive_s = section.vesc_timeout_s / 10.0 if section.vesc_timeout_s > 0.0 else 0.1
    if serial_factory is None:
        link = VescLink(port, baudrate, keepalive_s=keepalive_s)
    else:
        link = VescLink(port, baudrate, keepalive_s=keepalive_s, serial_factory=serial_factory)
    link.start()
    motor = VescMotorController(link, VescLimits.from_config(section), max_duty=max_duty, max_current_a=max_current_a)
    servo = VescSteeringServo(link, neutral_position=servo_neutral)
    return VescPair(link, motor, servo)


# The registry's factories: the motor and the servo of one port come from one pair.
_PAIRS: dict[tuple[str, int], VescPair] = {}


def _shared_pair(section: DriversConfig, shared: CarResources) -> VescPair:
    key = (shared.serial_port, shared.serial_baudrate)
    pair = _PAIRS.get(key)
    if pair is None or pair.link.closed:
        pair = _PAIRS[key] = open_vesc(section, *key)
    return pair


def vesc_motor(section: DriversConfig, shared: CarResources) -> MotorController:
    return _shared_pair(section, shared).motor


def vesc_servo(section: DriversConfig, shared: CarResources) -> SteeringServo:
    return _shared_pair(section, shared).servo
