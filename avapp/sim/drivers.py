"""Simulator backends of the device interfaces, driving a ``SimWorld``.

They implement the same ``avapp.drivers.base`` interfaces as the hardware
drivers, so the app above them cannot tell the difference.
"""

from __future__ import annotations

from dataclasses import dataclass

from avapp.config import DriversConfig
from avapp.drivers.base import MotorController, SteeringServo
from avapp.messages import MotorTelemetry
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import SimWorld
from avapp.vehicle import VehicleParams

# A 3-cell LiPo under light load; reported like the VESC's input voltage.
_SIM_INPUT_VOLTAGE_V = 11.4


class SimMotorController(MotorController):
    """A VESC in the simulator: commands set the world's motor model."""

    def __init__(self, world: SimWorld, params: VehicleParams, *, max_duty: float = 1.0) -> None:
        super().__init__(max_duty=max_duty, max_current_a=params.max_brake_current_a)
        self.world = world
        self._duty = 0.0

    def _send_duty(self, duty: float) -> None:
        self._duty = duty
        self.world.set_motor_command(MotorMode.DUTY, duty)

    def _send_current(self, current_a: float) -> None:
        self.world.set_motor_command(MotorMode.CURRENT, current_a)

    def _send_current_brake(self, current_a: float) -> None:
        self._duty = 0.0
        self.world.set_motor_command(MotorMode.BRAKE, current_a)

    def _send_rpm(self, erpm: float) -> None:
        self.world.set_motor_command(MotorMode.RPM, erpm)

    async def read_telemetry(self) -> MotorTelemetry:
        state = self.world.state
        return MotorTelemetry(
            stamp_s=state.time_s,
            erpm=state.erpm,
            duty=state.duty_applied,
            motor_current_a=0.0,
            input_voltage_v=_SIM_INPUT_VOLTAGE_V,
            tachometer=state.tachometer,
        )


class SimSteeringServo(SteeringServo):
    """The steering servo in the simulator: position 0..1 -> steering angle."""

    def __init__(self, world: SimWorld, params: VehicleParams) -> None:
        super().__init__(neutral_position=params.servo_offset)
        self.world = world
        self.params = params

    def _send_position(self, position: float) -> None:
        angle_rad = (position - self.params.servo_offset) / self.params.servo_gain_per_rad
        self.world.set_steer_command(angle_rad)


@dataclass(frozen=True)
class SimResources:
    """What the simulated devices share: the world they act on, the car's parameters."""

    world: SimWorld
    vehicle: VehicleParams
    max_duty: float


# Typed factories, one signature for every device: its config section and the
# shared resources (the car's drivers take the serial link instead of the world).
def sim_motor(section: DriversConfig, shared: SimResources) -> MotorController:
    del section  # the twin of any motor driver
    return SimMotorController(shared.world, shared.vehicle, max_duty=shared.max_duty)


def sim_servo(section: DriversConfig, shared: SimResources) -> SteeringServo:
    del section
    return SimSteeringServo(shared.world, shared.vehicle)
