"""Device interfaces on the simulator backends: sanitizing, safe close, registry."""

from __future__ import annotations

import asyncio
import math

import pytest

from avapp.drivers.registry import backend_class
from avapp.errors import ConfigError
from avapp.sim.drivers import SimMotorController, SimSteeringServo
from avapp.sim.scenario import load_scenario
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import SimWorld
from avapp.vehicle import R2G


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


def test_registry_picks_sim_backends_and_names_unknown_ones() -> None:
    assert backend_class("motor", "sim") is SimMotorController
    assert backend_class("servo", "sim") is SimSteeringServo
    with pytest.raises(ConfigError, match=r"drivers.motor: unknown backend 'warp' \(available: sim\)"):
        backend_class("motor", "warp")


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
