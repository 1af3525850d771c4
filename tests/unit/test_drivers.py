"""Device interfaces on the simulator backends: sanitizing, safe close, registry."""

from __future__ import annotations

import asyncio
import math

import pytest

from avapp.config import DriversConfig
from avapp.drivers.nodes import Devices
from avapp.drivers.registry import driver_factory
from avapp.errors import ConfigError
from avapp.profiles import R2G
from avapp.sim.drivers import SimMotorController, SimResources, SimSteeringServo, sim_motor, sim_servo
from avapp.sim.scenario import load_scenario
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import SimWorld


class _RecordingWorld(SimWorld):
    def __init__(self) -> None:
        super().__init__(load_scenario("cone-track"), R2G)
        self.motor_log: list[tuple[MotorMode, float]] = []
        self.steer_log: list[float] = []

    def set_motor_command(self, mode: MotorMode, value: float) -> None:
        self.motor_log.append((mode, value))
        super().set_motor_command(mode, value)

    def set_steer_command(self, steer_angle_rad: float) -> None:
        self.steer_log.append(steer_angle_rad)
        super().set_steer_command(steer_angle_rad)


def test_sim_factories_build_the_twins_on_the_shared_world() -> None:
    world = _RecordingWorld()
    shared = SimResources(world=world, vehicle=R2G, max_duty=0.5)
    motor, servo = sim_motor(DriversConfig(), shared), sim_servo(DriversConfig(), shared)
    assert isinstance(motor, SimMotorController) and isinstance(servo, SimSteeringServo)
    assert motor.world is world and servo.world is world and motor.max_duty == 0.5


def test_car_registry_names_a_driver_missing_from_this_build() -> None:
    with pytest.raises(ConfigError, match=r"drivers.motor = 'stepper': no such motor driver in this build"):
        driver_factory("motor", "stepper")
    with pytest.raises(ConfigError, match="unknown device kind"):
        driver_factory("teleporter", "x")


def test_closing_all_devices_closes_each_even_when_one_fails() -> None:
    world = _RecordingWorld()
    motor, servo = SimMotorController(world, R2G), SimSteeringServo(world, R2G)

    def broken_release() -> None:
        raise OSError("port vanished")

    motor._release = broken_release  # type: ignore[method-assign]
    errors = Devices(motor=motor, servo=servo).close_all()
    assert len(errors) == 1 and "motor" in errors[0] and "port vanished" in errors[0]
    assert world.motor_log[-1] == (MotorMode.DUTY, 0.0)  # zero throttle was still sent
    assert world.steer_log[-1] == 0.0  # and the steering centred


def test_motor_commands_are_clipped_and_non_finite_zeroed() -> None:
    world = _RecordingWorld()
    motor = SimMotorController(world, R2G, max_duty=0.5)
    motor.set_duty(0.9)
    motor.set_duty(math.nan)
    motor.set_current_brake(-3.0)
    motor.set_current_brake(math.inf)
    assert world.motor_log == [
        (MotorMode.DUTY, 0.5),
        (MotorMode.DUTY, 0.0),
        (MotorMode.BRAKE, 3.0),
        (MotorMode.BRAKE, 0.0),
    ]


def test_servo_maps_angle_and_centres_on_nan() -> None:
    world = _RecordingWorld()
    servo = SimSteeringServo(world, R2G)
    servo.set_position(R2G.servo_offset + R2G.servo_gain_per_rad * 0.2)
    servo.set_position(math.nan)
    servo.set_position(7.0)  # clipped to 1.0
    assert world.steer_log[0] == pytest.approx(0.2)
    assert world.steer_log[1] == 0.0
    assert world.steer_log[2] == pytest.approx((1.0 - R2G.servo_offset) / R2G.servo_gain_per_rad)


def test_close_commands_zero_throttle_and_neutral_steering_once() -> None:
    world = _RecordingWorld()
    motor, servo = SimMotorController(world, R2G), SimSteeringServo(world, R2G)
    motor.set_duty(0.3)
    servo.set_position(0.9)
    motor.close()
    servo.close()
    motor.close()
    servo.close()
    assert world.motor_log == [(MotorMode.DUTY, 0.3), (MotorMode.DUTY, 0.0)]
    assert world.steer_log[-1] == 0.0 and len(world.steer_log) == 2


def test_telemetry_reports_erpm_like_a_vesc() -> None:
    world = SimWorld(load_scenario("cone-track"), R2G)
    motor = SimMotorController(world, R2G)
    motor.set_duty(0.2)
    for _ in range(200):
        world.step(0.01)
    telemetry = asyncio.run(motor.read_telemetry())
    assert telemetry.erpm == pytest.approx(world.state.wheel_speed_mps * R2G.erpm_per_mps)
    assert telemetry.erpm / R2G.erpm_per_mps == pytest.approx(0.2 * R2G.no_load_speed_mps, rel=0.05)
    assert telemetry.tachometer > 0 and telemetry.fault_code == 0
