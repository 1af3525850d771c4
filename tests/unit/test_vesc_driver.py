"""The car's VESC driver over a real pty against the emulated VESC (avapp.sim.vesc_emulator).

Every exchange is the firmware's byte protocol through the kernel's pty. The
tests are ordered by the protocol, not by wall time: a telemetry reply comes
after every command sent before its request, so awaiting one is the barrier
before the world is stepped, and the link's state changes are awaited with a
deadline.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import math
import os
from collections.abc import Awaitable, Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

import pytest

from avapp.config import DriversConfig
from avapp.drivers.base import MotorController
from avapp.drivers.car import CarResources
from avapp.drivers.nodes import ActuationNode, MotorTelemetryNode
from avapp.drivers.registry import driver_factory
from avapp.drivers.vesc.driver import LIMIT_READINGS, LimitWatch, VescLimits, VescMotorController, VescSteeringServo
from avapp.drivers.vesc.protocol import CommandId, FirmwareVersion, Values
from avapp.errors import DriverInitError, DriverOperationError
from avapp.messages import ActuatorCommand, ControlCommand, GateState, MotorTelemetry
from avapp.profiles import R2G
from avapp.runtime import Inputs
from avapp.safety.gate import SafetyConfig, SafetyGate
from avapp.sim.drivers import SimMotorController, SimSteeringServo
from avapp.sim.faults import FaultPlan, FaultWindow
from avapp.sim.scenario import load_scenario
from avapp.sim.vehicle_model import MotorMode, motor_current
from avapp.sim.vesc_emulator import VescEmulator, connect_driver, open_emulated_vesc
from avapp.sim.world import SimWorld
from avapp.topics import EVENTS, MOTOR_TELEMETRY, Bus

T = TypeVar("T")
DT_S = 0.01
DEADLINE_S = 3.0


def make_world(*, command_timeout_s: float = 0.0) -> SimWorld:
    return SimWorld(load_scenario("cone-track"), R2G, command_timeout_s=command_timeout_s)


@contextmanager
def emulated(
    world: SimWorld, *, command_timeout_s: float = 1.0, firmware: FirmwareVersion | None = None
) -> Iterator[tuple[VescEmulator, VescMotorController, VescSteeringServo]]:
    emulator = VescEmulator(world, R2G, command_timeout_s=command_timeout_s)
    if firmware is not None:
        emulator.firmware = firmware
    try:
        motor, servo, close = connect_driver(emulator, DriversConfig())
        # The keep-alive is wall-timed; the tests that need it switch it on.
        motor.link.keepalive_s = math.inf
        try:
            yield emulator, motor, servo
        finally:
            close()
    finally:
        emulator.close()


def assert_motor(world: SimWorld, mode: MotorMode, value: float) -> None:
    _, got_mode, got_value = world.commanded
    assert got_mode is mode and got_value == pytest.approx(value, abs=1e-6)


def run(test: Callable[[], Awaitable[T]]) -> T:
    return asyncio.run(asyncio.wait_for(test(), 20.0))


async def until(condition: Callable[[], bool], what: str) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + DEADLINE_S
    while not condition():
        if loop.time() > deadline:
            raise AssertionError(f"not within {DEADLINE_S} s: {what}")
        await asyncio.sleep(0.005)


async def drive(motor: MotorController, world: SimWorld, steps: int) -> MotorTelemetry:
    """Read telemetry (the barrier), step the world, ``steps`` times; the last reading."""
    telemetry = await asyncio.wait_for(motor.read_telemetry(), 1.0)
    for _ in range(steps):
        world.step(DT_S)
        telemetry = await asyncio.wait_for(motor.read_telemetry(), 1.0)
    return telemetry


def test_commands_reach_the_world_and_telemetry_comes_back_like_the_sim_driver() -> None:
    async def body() -> None:
        # The twin gets the same commands at the same world time: the wheel
        # speed depends on the steering too (the tyres' cornering drag).
        world, twin_world = make_world(), make_world()
        twin, twin_servo = SimMotorController(twin_world, R2G), SimSteeringServo(twin_world, R2G)
        with emulated(world) as (emulator, motor, servo):
            assert motor.link.firmware == emulator.firmware
            motor.set_duty(0.3)
            servo.set_position(0.62)
            twin.set_duty(0.3)
            twin_servo.set_position(0.62)
            telemetry = await drive(motor, world, 100)
            for _ in range(100):
                twin_world.step(DT_S)
            expected = await twin.read_telemetry()
            assert_motor(world, MotorMode.DUTY, 0.3)
            steer_rad = (0.62 - R2G.servo_offset) / R2G.servo_gain_per_rad
            assert world.commanded[0] == pytest.approx(steer_rad, abs=1e-3 / abs(R2G.servo_gain_per_rad))
            # The VESC's integer units: ERPM 1, duty 1/1000, voltage 1/10 V.
            assert expected.erpm > 1000.0
            assert telemetry.erpm == pytest.approx(expected.erpm, abs=1.0)
            assert telemetry.duty == pytest.approx(0.3, abs=1e-3)
            assert telemetry.tachometer == expected.tachometer
            assert telemetry.input_voltage_v == pytest.approx(11.4)
            assert telemetry.fault_code == 0 and not telemetry.timed_out
            assert motor.values is not None and motor.values.temp_fet_c == pytest.approx(30.0)

            motor.set_current_brake(5.0)
            await drive(motor, world, 1)
            assert_motor(world, MotorMode.BRAKE, 5.0)
            motor.set_current(2.5)
            await drive(motor, world, 1)
            assert_motor(world, MotorMode.CURRENT, 2.5)
            motor.set_rpm(5000.0)
            await drive(motor, world, 1)
            assert_motor(world, MotorMode.RPM, 5000.0)
            assert emulator.bad_packets == 0
            # close(): zero throttle and neutral steering go out before the port closes.
            motor.close()
            servo.close()
            assert motor.link.closed
            await until(lambda: world.commanded[1] is MotorMode.DUTY, "the last command arrives")
            assert_motor(world, MotorMode.DUTY, 0.0)
            assert world.commanded[0] == pytest.approx(0.0, abs=1e-3 / abs(R2G.servo_gain_per_rad))

    run(body)


def test_duty_now_is_the_applied_duty_held_back_by_the_current_limit() -> None:
    """A VESC in duty mode reports the duty it applies: under a tight current limit it ramps up."""
    limited = dataclasses.replace(R2G, max_motor_current_a=20.0, max_battery_current_a=15.0)

    async def body() -> None:
        world = SimWorld(load_scenario("cone-track"), limited)
        twin_world = SimWorld(load_scenario("cone-track"), limited)
        twin = SimMotorController(twin_world, limited)
        with emulated(world) as (_, motor, _):
            motor.set_duty(0.5)
            twin.set_duty(0.5)
            duties = [(await drive(motor, world, 0)).duty]
            expected = [(await twin.read_telemetry()).duty]
            for _ in range(10):
                duties.append((await drive(motor, world, 1)).duty)
                twin_world.step(DT_S)
                expected.append((await twin.read_telemetry()).duty)
            assert_motor(world, MotorMode.DUTY, 0.5)
        assert duties == pytest.approx(expected, abs=1e-3)  # duty_now in 1/1000
        assert duties[0] < 0.4  # at a standstill the limit holds the duty back
        assert all(b >= a - 1e-3 for a, b in itertools.pairwise(duties))
        assert duties[-1] == pytest.approx(0.5, abs=1e-3)

    run(body)


def test_the_firmware_command_timeout_and_the_keep_alive() -> None:
    async def body() -> None:
        world = make_world()
        with emulated(world, command_timeout_s=1.0) as (emulator, motor, servo):
            motor.set_duty(0.4)
            await drive(motor, world, 50)
            # Steering alone does not reset the timeout: the motor coasts after 1 s.
            for _ in range(60):
                servo.set_position(0.5)
                world.step(DT_S * 2)
            telemetry = await drive(motor, world, 0)
            assert telemetry.timed_out and emulator.timed_out
            assert_motor(world, MotorMode.BRAKE, 0.0)
            # A keep-alive clears the flag; the motor keeps braking until the next motor command.
            motor.link.keepalive_s = 0.0
            telemetry = await drive(motor, world, 0)
            assert not telemetry.timed_out and emulator.received[CommandId.ALIVE] >= 1
            assert_motor(world, MotorMode.BRAKE, 0.0)
            # With keep-alives the 1 s passes without a timeout.
            await drive(motor, world, 150)
            assert not emulator.timed_out
            motor.set_duty(0.2)
            await drive(motor, world, 1)
            assert_motor(world, MotorMode.DUTY, 0.2)

    run(body)


@pytest.mark.parametrize(
    ("setup", "code"),
    [
        (lambda e: setattr(e, "input_voltage_v", 9.4), 2),  # low battery: under-voltage
        (lambda e: setattr(e, "temp_fet_c", 92.0), 5),  # MOSFETs over temperature
        (lambda e: setattr(e, "temp_motor_c", 95.0), 6),  # motor over temperature
        (lambda e: setattr(e, "fault_code", 4), 4),  # the firmware's own fault, at once
    ],
)
def test_low_battery_and_over_temperature_are_motor_faults(setup: Callable[[VescEmulator], None], code: int) -> None:
    async def body() -> None:
        world = make_world()
        with emulated(world) as (emulator, motor, _):
            setup(emulator)
            codes = [(await motor.read_telemetry()).fault_code for _ in range(LIMIT_READINGS)]
            if code == 4:
                assert codes == [4] * LIMIT_READINGS
            else:  # a limit counts once it held for LIMIT_READINGS polls (a sag under load does not)
                assert codes == [0] * (LIMIT_READINGS - 1) + [code]

    run(body)


def test_unplug_and_reconnect_mid_drive() -> None:
    """Through the app's device-edge nodes and the safety gate: the fault, the stop, the recovery."""

    async def body() -> None:
        world = make_world(command_timeout_s=1.0)
        with emulated(world) as (emulator, motor, servo):
            telemetry_node = MotorTelemetryNode(motor, timeout_s=0.2)
            actuation = ActuationNode(motor, servo, R2G)
            inputs = Inputs(Bus(), telemetry_node)
            gate = SafetyGate(
                SafetyConfig(),
                max_steer_rad=R2G.max_steer_rad,
                max_brake_current_a=R2G.max_brake_current_a,
                erpm_per_mps=R2G.erpm_per_mps,
            )
            control = ControlCommand(0.0, 0.05, 0.3, 1.0, 0.0, 0.0, False, False, "test")

            async def tick(now_s: float) -> tuple[ActuatorCommand, list[str]]:
                """One tick of telemetry, gate and actuation; the event kinds it raised."""
                out = await telemetry_node.step(inputs, now_s)
                telemetry = out.get(MOTOR_TELEMETRY)
                kinds = [out[EVENTS].kind] if EVENTS in out else []
                speed_mps = telemetry.erpm / R2G.erpm_per_mps if telemetry else math.nan
                command = gate.judge(control, state_fresh=True, telemetry=telemetry, speed_mps=speed_mps, now_s=now_s)
                kinds += [e.kind for e in actuation.actuate(command, now_s)[0] if e is not None]
                return command, kinds

            now_s = 0.0
            for _ in range(80):  # engage (after recover_after_s) and drive
                command, kinds = await tick(now_s)
                assert kinds == []
                world.step(DT_S)
                now_s += DT_S
            assert command.gate_state is GateState.ENGAGED and world.state.erpm > 1000.0

            emulator.unplug()
            await until(lambda: motor.link.fault is not None, "the driver notices the unplugged port")
            command, kinds = await tick(now_s)
            # One fault per device path (telemetry, servo, motor command), named once, not every tick.
            assert kinds == ["device_fault", "device_fault", "device_fault"]
            assert telemetry_node.health._faults["motor"] is not None
            assert "VESC link lost" in str(telemetry_node.health._faults["motor"])
            with pytest.raises(DriverOperationError, match="VESC link lost"):
                motor.set_duty(0.1)
            for i in range(140):  # the topic goes stale: the gate brakes (it cannot reach the motor)
                world.step(DT_S)
                now_s += DT_S
                command, kinds = await tick(now_s)
                assert kinds == []
                if i == 20:
                    assert command.gate_state is GateState.STOPPING and command.brake_current_a > 0.0
                    assert "telemetry_stale" in command.reasons
            # The firmware's timeout (in the world) stopped the motor meanwhile.
            assert world.commanded[1] is MotorMode.BRAKE

            emulator.plug()
            await until(lambda: motor.link.fault is None, "the driver reconnects")
            assert motor.link.reconnects == 1
            command, kinds = await tick(now_s)
            assert kinds == ["device_recovered", "device_recovered", "device_recovered"]
            # Fresh telemetry again, but the gate re-engages only after recover_after_s of health.
            assert command.gate_state is not GateState.ENGAGED
            await drive(motor, world, 0)
            assert_motor(world, MotorMode.BRAKE, command.brake_current_a)
            for _ in range(80):
                world.step(DT_S)
                now_s += DT_S
                command, kinds = await tick(now_s)
            assert command.gate_state is GateState.ENGAGED
            await drive(motor, world, 0)
            assert_motor(world, MotorMode.DUTY, 0.3)

    run(body)


def test_unsupported_firmware_is_one_line_at_start() -> None:
    world = make_world()
    emulator = VescEmulator(world, R2G)
    emulator.firmware = FirmwareVersion(3, 40, "410")
    try:
        with pytest.raises(DriverInitError) as error:
            connect_driver(emulator, DriversConfig())
    finally:
        emulator.close()
    text = str(error.value)
    assert "\n" not in text and "firmware 3.40" in text and "not supported" in text and emulator.port in text


def test_a_missing_port_and_a_silent_one_are_one_line_at_start(tmp_path: os.PathLike[str]) -> None:
    with pytest.raises(DriverInitError, match="cannot open the port"):
        driver_factory("motor", "vesc")(DriversConfig(), CarResources(os.path.join(tmp_path, "ttyACM9"), 115200))
    master, slave = os.openpty()  # a serial port on which nothing answers
    try:
        with pytest.raises(DriverInitError, match="no answer to COMM_FW_VERSION"):
            driver_factory("motor", "vesc")(DriversConfig(), CarResources(os.ttyname(slave), 115200))
    finally:
        os.close(master)
        os.close(slave)


def test_the_registry_builds_motor_and_servo_on_one_link() -> None:
    async def body() -> None:
        world = make_world()
        emulator = VescEmulator(world, R2G)
        try:
            shared = CarResources(emulator.port, 115200)
            motor = driver_factory("motor", "vesc")(DriversConfig(), shared)
            servo = driver_factory("servo", "vesc")(DriversConfig(), shared)
            assert isinstance(motor, VescMotorController) and isinstance(servo, VescSteeringServo)
            assert motor.link is servo.link
            emulator.loop_source = lambda: motor.link.loop
            servo.set_position(0.7)
            await motor.read_telemetry()
            assert world.commanded[0] != 0.0
            motor.close()
            assert not motor.link.closed  # the servo still uses it
            servo.close()
            assert motor.link.closed
        finally:
            emulator.close()

    run(body)


def test_open_emulated_vesc_for_the_sim_platform() -> None:
    async def body() -> None:
        world = make_world()
        motor, servo, close = open_emulated_vesc(world, R2G, DriversConfig(), max_duty=0.5)
        try:
            assert motor.max_duty == 0.5
            motor.set_duty(0.9)  # clipped by the driver's interface
            servo.set_position(0.5)
            telemetry = await motor.read_telemetry()
            assert_motor(world, MotorMode.DUTY, 0.5)
            # duty_now is the duty the firmware applies: at a standstill the
            # current limit may hold it below the command (the motor's model says by how much).
            standstill = motor_current(MotorMode.DUTY, 0.5, 0.0, R2G)
            assert telemetry.duty == pytest.approx(standstill.duty, abs=1e-3)
            # Once the wheel has spun up (0.2 s) the whole command is applied; the command is
            # sent again every 50 ms, within the firmware's command timeout (90 ms), as the loop does.
            for _ in range(4):
                motor.set_duty(0.9)
                telemetry = await drive(motor, world, 5)
            assert telemetry.duty == pytest.approx(0.5, abs=1e-3)
            assert telemetry.erpm > 1000.0
        finally:
            close()
        close()  # twice is harmless

    run(body)


@pytest.mark.parametrize(
    ("fault", "code"),
    [("vesc_low_battery", 2), ("vesc_over_temperature", 5)],  # under-voltage; MOSFETs first (then the motor, 6)
)
def test_the_emulator_acts_out_low_battery_and_over_temperature_from_the_fault_plan(fault: str, code: int) -> None:
    async def body() -> None:
        world = make_world()
        plan = FaultPlan([FaultWindow(fault, 0.5, 1.0)])
        emulator = VescEmulator(world, R2G, faults=plan)
        try:
            motor, _, close = connect_driver(emulator, DriversConfig())
            try:
                before = await motor.read_telemetry()
                assert (before.input_voltage_v, before.temp_fet_c, before.temp_motor_c) == (11.4, 30.0, 30.0)
                assert before.fault_code == 0
                world.step(0.6)
                readings = [await motor.read_telemetry() for _ in range(LIMIT_READINGS)]
                if fault == "vesc_low_battery":
                    assert readings[0].input_voltage_v == pytest.approx(9.3) and readings[0].temp_fet_c == 30.0
                else:
                    assert (readings[0].temp_fet_c, readings[0].temp_motor_c) == (92.0, 95.0)
                    assert readings[0].input_voltage_v == pytest.approx(11.4)
                assert [r.fault_code for r in readings] == [0] * (LIMIT_READINGS - 1) + [code]
                world.step(1.0)  # the window is over: the readings are back, the code clears after it
                after = await motor.read_telemetry()
                assert after.input_voltage_v == pytest.approx(11.4)
                assert (after.temp_fet_c, after.fault_code) == (30.0, 0)
            finally:
                close()
        finally:
            emulator.close()

    run(body)


def test_a_failed_reading_forgets_the_last_values() -> None:
    async def body() -> None:
        world = make_world()
        with emulated(world) as (emulator, motor, _):
            await motor.read_telemetry()
            assert motor.values is not None
            emulator.unplug()
            await until(lambda: motor.link.fault is not None, "the driver notices the unplugged port")
            with pytest.raises(DriverOperationError):
                await motor.read_telemetry()
            assert motor.values is None  # no reading from before the loss passes for a fresh one

    run(body)


def test_a_flagged_limit_clears_only_well_inside_it() -> None:
    watch = LimitWatch(VescLimits(low_battery_v=9.9, max_fet_temp_c=80.0, max_motor_temp_c=80.0), readings=3)

    def codes(count: int, *, input_voltage_v: float = 11.4, temp_fet_c: float = 30.0) -> list[int]:
        reading = Values(input_voltage_v=input_voltage_v, temp_fet_c=temp_fet_c, temp_motor_c=30.0)
        return [watch.fault_code(reading) for _ in range(count)]

    assert codes(3, temp_fet_c=85.0) == [0, 0, 5]
    assert codes(2, temp_fet_c=75.0) == [5, 5]  # cooler, but not by the margin: still hot
    assert codes(1, temp_fet_c=70.0) == [0]
    assert codes(3, input_voltage_v=9.5) == [0, 0, 2]
    assert codes(1, input_voltage_v=10.2) == [2]  # a pack resting back above the limit is still low
    assert codes(1, input_voltage_v=10.4) == [0]
    assert codes(2, input_voltage_v=9.5) == [0, 0]  # a sag shorter than the count is not a low pack
