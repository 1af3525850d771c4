"""Simulator backends of the device interfaces, driving a ``SimWorld``.

They implement the same ``avapp.drivers.base`` interfaces as the hardware
drivers, so the app above them cannot tell the difference, and fail the way
the hardware drivers do while a fault of the run's ``FaultPlan`` holds
(``avapp.sim.faults``): a gone or garbled VESC is a ``DriverOperationError``.
The VESC firmware's command timeout is modelled in the world (``SimWorld``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from avapp.config import DriversConfig
from avapp.drivers.base import MotorController, SteeringServo
from avapp.errors import DriverOperationError
from avapp.messages import MotorTelemetry
from avapp.sim.faults import FaultPlan
from avapp.sim.timing import quantise
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import CarState, SimWorld
from avapp.vehicle import VehicleParams


def _now(world: SimWorld) -> float:
    """The world's time on the app's clock: the sum of physics substeps, freed of its rounding error."""
    return round(world.time_s, 6)


class SimMotorController(MotorController):
    """A VESC in the simulator: commands set the world's motor model."""

    def __init__(
        self,
        world: SimWorld,
        params: VehicleParams,
        *,
        max_duty: float = 1.0,
        faults: FaultPlan | None = None,
        sync: Callable[[], None] | None = None,
        history: Callable[[float], CarState | None] | None = None,
        telemetry_latency_s: float = 0.0,
        quantise_telemetry: bool = False,
    ) -> None:
        super().__init__(max_duty=max_duty, max_current_a=params.max_brake_current_a)
        self.world = world
        self.faults = faults or FaultPlan()
        self._sync = sync or (lambda: None)
        self._history = history
        self.telemetry_latency_s = telemetry_latency_s
        self.quantise_telemetry = quantise_telemetry
        self._duty = 0.0

    def _link(self) -> None:
        self._sync()
        if self.faults and self.faults.active("vesc_disconnect", _now(self.world)):
            raise DriverOperationError("VESC link lost: the serial port is gone")

    def _send_duty(self, duty: float) -> None:
        self._link()
        self._duty = duty
        self.world.set_motor_command(MotorMode.DUTY, duty)

    def _send_current(self, current_a: float) -> None:
        self._link()
        self.world.set_motor_command(MotorMode.CURRENT, current_a)

    def _send_current_brake(self, current_a: float) -> None:
        self._link()
        self._duty = 0.0
        self.world.set_motor_command(MotorMode.BRAKE, current_a)

    def _send_rpm(self, erpm: float) -> None:
        self._link()
        self.world.set_motor_command(MotorMode.RPM, erpm)

    async def read_telemetry(self) -> MotorTelemetry:
        self._link()
        now_s = _now(self.world)
        if self.faults and self.faults.active("vesc_garbage", now_s):
            raise DriverOperationError("corrupt COMM_GET_VALUES reply: CRC mismatch")
        # The VESC samples when the request arrives; the reply describes that
        # instant (its stamp), however late it is read.
        state = self.world.state
        if self._history is not None and self.telemetry_latency_s > 0.0:
            state = self._history(now_s - self.telemetry_latency_s) or state
        erpm, duty, current_a = state.erpm, state.duty_applied, state.motor_current_a
        voltage_v = state.input_voltage_v
        if self.quantise_telemetry:
            erpm, duty, current_a = quantise(erpm, 1.0), quantise(duty, 1e-3), quantise(current_a, 1e-2)
            voltage_v = quantise(voltage_v, 0.1)
        nan = bool(self.faults) and self.faults.active("telemetry_nan", now_s)
        return MotorTelemetry(
            stamp_s=round(state.time_s, 6),
            erpm=math.nan if nan else erpm,
            duty=math.nan if nan else duty,
            motor_current_a=math.nan if nan else current_a,
            input_voltage_v=voltage_v,
            tachometer=state.tachometer,
            timed_out=self.world.motor_timed_out,
        )


class SimSteeringServo(SteeringServo):
    """The steering servo in the simulator: position 0..1 -> steering angle."""

    def __init__(
        self,
        world: SimWorld,
        params: VehicleParams,
        *,
        faults: FaultPlan | None = None,
        sync: Callable[[], None] | None = None,
    ) -> None:
        super().__init__(neutral_position=params.servo_offset)
        self.world = world
        self.params = params
        self.faults = faults or FaultPlan()
        self._sync = sync or (lambda: None)

    def _send_position(self, position: float) -> None:
        self._sync()
        if self.faults:
            now_s = _now(self.world)
            if self.faults.active("vesc_disconnect", now_s):
                raise DriverOperationError("VESC link lost: the serial port is gone")
            if self.faults.active("servo_write_failure", now_s):
                raise DriverOperationError("servo command not acknowledged")
        angle_rad = (position - self.params.servo_offset) / self.params.servo_gain_per_rad
        self.world.set_steer_command(angle_rad)


@dataclass(frozen=True)
class SimResources:
    """What the simulated devices share: the world they act on, the car's parameters."""

    world: SimWorld
    vehicle: VehicleParams
    max_duty: float
    faults: FaultPlan = field(default_factory=FaultPlan)
    # Brings the world up to the app's clock before a command or a reading.
    sync: Callable[[], None] = lambda: None
    # The world's state as it was at a time (telemetry reports a past instant).
    history: Callable[[float], CarState | None] | None = None
    telemetry_latency_s: float = 0.0
    quantise_telemetry: bool = False


# Typed factories, one signature for every device: its config section and the
# shared resources (the car's drivers take the serial link instead of the world).
def sim_motor(section: DriversConfig, shared: SimResources) -> MotorController:
    del section  # the twin of any motor driver
    return SimMotorController(
        shared.world,
        shared.vehicle,
        max_duty=shared.max_duty,
        faults=shared.faults,
        sync=shared.sync,
        history=shared.history,
        telemetry_latency_s=shared.telemetry_latency_s,
        quantise_telemetry=shared.quantise_telemetry,
    )


def sim_servo(section: DriversConfig, shared: SimResources) -> SteeringServo:
    del section
    return SimSteeringServo(shared.world, shared.vehicle, faults=shared.faults, sync=shared.sync)
