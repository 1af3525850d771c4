"""A VESC that speaks the real protocol on a pseudo-terminal, backed by the simulator's world.

The car's serial driver (``avapp.drivers.vesc``) opens the emulator's port
as it opens ``/dev/ttyACM0``: the bytes it sends and the replies it decodes
are the firmware's (``avapp.drivers.vesc.protocol``). The port is a symlink
to the pty's slave, as udev gives a VESC a stable name, so that ``unplug()``
then ``plug()`` is a new device node behind the same path, as when the USB
cable is pulled and put back.

Threads: the emulator's own thread reads the pty and answers COMM_FW_VERSION
(which needs no world: the driver asks for it while the app is still being
built). Everything that touches the world runs on the event loop that owns
it (``loop_source``), which also drives the world's physics; without a
running loop it runs on the emulator's thread.

The firmware's command timeout is kept here as the firmware keeps it (motor
commands and COMM_ALIVE reset it, COMM_SET_SERVO_POS does not; on expiry the
motor brakes with ``timeout_brake_current_a`` and status bit 0 is set), in
world time. The world, if built with the same timeout, applies it between
two packets as well.

Faults of the run's plan (``avapp.sim.faults``) it acts out: ``vesc_disconnect``
pulls the cable (``unplug`` at the window's start, ``plug`` at its end, on the
fault events' tick), ``vesc_low_battery`` and ``vesc_over_temperature`` change
the pack voltage and the temperatures it reports.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import os
import select
import shutil
import tempfile
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable

from avapp.config import DriversConfig
from avapp.drivers.base import MotorController, SteeringServo
from avapp.drivers.vesc.driver import VescMotorController, VescSteeringServo, open_vesc
from avapp.drivers.vesc.protocol import (
    STATUS_TIMEOUT,
    Alive,
    CommandId,
    FirmwareVersion,
    FrameDecoder,
    SetCurrent,
    SetCurrentBrake,
    SetDuty,
    SetRpm,
    SetServoPos,
    Values,
    frame,
    parse_command,
)
from avapp.errors import DriverError
from avapp.sim.faults import HOT_FET_C, HOT_MOTOR_C, LOW_BATTERY_V, FaultPlan
from avapp.sim.vehicle_model import MotorMode
from avapp.sim.world import SimWorld
from avapp.vehicle import VehicleParams

EMULATED_FIRMWARE = FirmwareVersion(6, 5, "avapp_sim", b"avapp-sim-01")
# A 3-cell LiPo under light load, and a cool controller and motor.
INPUT_VOLTAGE_V = 11.4
TEMPERATURE_C = 30.0


class VescEmulator:
    """One emulated VESC: a pty, its symlinked port name and the world behind it."""

    def __init__(
        self,
        world: SimWorld,
        vehicle: VehicleParams,
        *,
        sync: Callable[[], None] = lambda: None,
        command_timeout_s: float = 1.0,
        timeout_brake_current_a: float = 0.0,
        firmware: FirmwareVersion = EMULATED_FIRMWARE,
        loop_source: Callable[[], asyncio.AbstractEventLoop | None] = lambda: None,
        faults: FaultPlan | None = None,
    ) -> None:
        self.world = world
        self.faults = faults or FaultPlan()
        self.vehicle = vehicle
        self.sync = sync
        self.command_timeout_s = command_timeout_s
        self.timeout_brake_current_a = timeout_brake_current_a
        self.firmware = firmware
        self.loop_source = loop_source
        # What the emulated controller measures beside the world's motion; tests change them.
        self.input_voltage_v = INPUT_VOLTAGE_V
        self.temp_fet_c = TEMPERATURE_C
        self.temp_motor_c = TEMPERATURE_C
        self.fault_code = 0
        # What arrived, by command id (tests read it).
        self.received: Counter[int] = Counter()
        self.bad_packets = 0
        self._standing: tuple[MotorMode, float] = (MotorMode.DUTY, 0.0)
        self._last_reset_s = 0.0
        self.timed_out = False
        self._last_tacho: int | None = None
        self._tacho_abs = 0
        self._dir = tempfile.mkdtemp(prefix="avapp-vesc-")
        self.port = os.path.join(self._dir, "ttyVESC")
        self._write_lock = threading.Lock()
        self._session = 0  # one per plug: a reply to an unplugged session is dropped
        self._master: int | None = None
        self._slave: int | None = None
        self._stop_r: int | None = None
        self._stop_w: int | None = None
        self._thread: threading.Thread | None = None
        self.plug()
        if self.faults:
            # vesc_disconnect is the cable pulled out over its window and put back after it.
            self.faults.on_change("vesc_disconnect", lambda on: self.unplug() if on else self.plug())

    # --- the cable ------------------------------------------------------------------------

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def plug(self) -> None:
        """A new pty behind ``port``, served by a new thread."""
        if self._master is not None:
            return
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: a byte pipe, as the driver sets it too
        os.set_blocking(master, False)
        tmp_link = self.port + ".new"
        os.symlink(os.ttyname(slave), tmp_link)
        os.replace(tmp_link, self.port)
        with self._write_lock:
            self._session += 1
            self._master, self._slave = master, slave
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(
            target=self._serve, args=(self._session, master, self._stop_r), name="vesc-emulator"
        )
        self._thread.daemon = True
        self._thread.start()

    def unplug(self) -> None:
        """Pull the cable: the pty goes away, the driver's reads and writes fail."""
        if self._master is None:
            return
        assert self._stop_w is not None and self._thread is not None
        os.write(self._stop_w, b"\0")
        self._thread.join(timeout=2.0)
        with self._write_lock:
            fds = (self._master, self._slave, self._stop_r, self._stop_w)
            self._master = self._slave = self._stop_r = self._stop_w = None
            self._session += 1
            for fd in fds:
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.port)

    def close(self) -> None:
        self.unplug()
        shutil.rmtree(self._dir, ignore_errors=True)

    # --- the emulator's thread ------------------------------------------------------------

    def _serve(self, session: int, master: int, stop_r: int) -> None:
        decoder = FrameDecoder()
        while True:
            ready, _, _ = select.select([master, stop_r], [], [])
            if stop_r in ready:
                return
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                continue
            except OSError:
                return  # the other end is gone for good
            before = decoder.bad_packets
            for payload in decoder.feed(data, time.monotonic()):
                if payload == bytes((CommandId.FW_VERSION,)):
                    self._reply(session, self.firmware.payload())
                else:
                    self._post(functools.partial(self._handle, session, payload))
            self.bad_packets += decoder.bad_packets - before

    def _post(self, work: Callable[[], None]) -> None:
        loop = self.loop_source()
        if loop is not None and loop.is_running():
            try:
                loop.call_soon_threadsafe(work)
                return
            except RuntimeError:
                pass  # closed meanwhile: nothing else touches the world now
        work()

    def _reply(self, session: int, payload: bytes) -> None:
        with self._write_lock:
            if session != self._session or self._master is None:
                return  # unplugged since the request came in
            with contextlib.suppress(OSError):  # nobody reads (buffer full) or gone: a real VESC drops it too
                os.write(self._master, frame(payload))

    # --- the firmware, on the world's thread ----------------------------------------------

    def _handle(self, session: int, payload: bytes) -> None:
        self.received[payload[0]] += 1
        self.sync()
        now_s = self.world.state.time_s
        self._check_timeout(now_s)
        if payload == bytes((CommandId.GET_VALUES,)):
            values = self.values()
            if values is not None:
                self._reply(session, values.payload())
            return
        command = parse_command(payload)
        if command is None:
            return  # a command this firmware does not know, or malformed: ignored, as the firmware does
        if isinstance(command, SetServoPos):
            angle_rad = (command.position - self.vehicle.servo_offset) / self.vehicle.servo_gain_per_rad
            self.world.set_steer_command(angle_rad)
            return
        self._last_reset_s = now_s
        self.timed_out = False
        if isinstance(command, SetDuty):
            self._standing = (MotorMode.DUTY, max(-1.0, min(1.0, command.duty)))
        elif isinstance(command, SetCurrent):
            self._standing = (MotorMode.CURRENT, command.current_a)
        elif isinstance(command, SetCurrentBrake):
            self._standing = (MotorMode.BRAKE, abs(command.current_a))
        elif isinstance(command, SetRpm):
            self._standing = (MotorMode.RPM, command.erpm)
        else:
            assert isinstance(command, Alive)  # the motor keeps its standing command
        self.world.set_motor_command(*self._standing)

    def _check_timeout(self, now_s: float) -> None:
        if self.command_timeout_s > 0.0 and not self.timed_out and now_s - self._last_reset_s >= self.command_timeout_s:
            self.timed_out = True
            self._standing = (MotorMode.BRAKE, self.timeout_brake_current_a)
            self.world.set_motor_command(*self._standing)

    def values(self) -> Values | None:
        """COMM_GET_VALUES from the world's state; None if it holds a non-finite number."""
        state = self.world.state
        mode, value = self._standing
        if mode is MotorMode.CURRENT:
            motor_current_a = value
        elif mode is MotorMode.BRAKE and state.erpm != 0.0:
            motor_current_a = -math.copysign(value, state.erpm)
        else:
            motor_current_a = 0.0
        if self._last_tacho is not None:
            self._tacho_abs += abs(state.tachometer - self._last_tacho)
        self._last_tacho = state.tachometer
        input_voltage_v, temp_fet_c, temp_motor_c = self.input_voltage_v, self.temp_fet_c, self.temp_motor_c
        if self.faults:
            now_s = round(state.time_s, 6)
            if self.faults.active("vesc_low_battery", now_s):
                input_voltage_v = min(input_voltage_v, LOW_BATTERY_V)
            if self.faults.active("vesc_over_temperature", now_s):
                temp_fet_c, temp_motor_c = max(temp_fet_c, HOT_FET_C), max(temp_motor_c, HOT_MOTOR_C)
        try:
            values = Values(
                temp_fet_c=temp_fet_c,
                temp_motor_c=temp_motor_c,
                motor_current_a=motor_current_a,
                input_current_a=motor_current_a * abs(state.duty_applied),
                duty=state.duty_applied,
                erpm=state.erpm,
                input_voltage_v=input_voltage_v,
                tachometer=state.tachometer,
                tachometer_abs=self._tacho_abs,
                fault_code=self.fault_code,
                temp_fet1_c=temp_fet_c,
                temp_fet2_c=temp_fet_c,
                temp_fet3_c=temp_fet_c,
                status=STATUS_TIMEOUT if self.timed_out else 0,
            )
            values.payload()
        except ValueError:
            return None
        return values


def open_emulated_vesc(
    world: SimWorld,
    vehicle: VehicleParams,
    drivers: DriversConfig,
    *,
    sync: Callable[[], None] = lambda: None,
    max_duty: float = 1.0,
    faults: FaultPlan | None = None,
) -> tuple[MotorController, SteeringServo, Callable[[], None]]:
    """The car's VESC driver on an emulated VESC: (motor, servo, close).

    ``faults``: the run's plan, for the faults the emulator acts out (the
    cable of ``vesc_disconnect``, low battery, over-temperature).

    ``close`` closes both devices (zero throttle, neutral steering; a no-op
    if the app closed them already) and then the emulator.
    """
    emulator = VescEmulator(
        world,
        vehicle,
        sync=sync,
        command_timeout_s=drivers.vesc_timeout_s,
        timeout_brake_current_a=drivers.vesc_timeout_brake_current_a,
        faults=faults,
    )
    motor, servo, close_devices = connect_driver(emulator, drivers, max_duty=max_duty)

    def close() -> None:
        try:
            close_devices()
        finally:
            emulator.close()

    return motor, servo, close


def connect_driver(
    emulator: VescEmulator, drivers: DriversConfig, *, max_duty: float = 1.0
) -> tuple[VescMotorController, VescSteeringServo, Callable[[], None]]:
    """The real serial driver opened on ``emulator``'s port; the world work follows the driver's loop."""
    vehicle = emulator.vehicle
    try:
        pair = open_vesc(
            drivers,
            emulator.port,
            drivers.serial_baudrate,
            max_duty=max_duty,
            max_current_a=vehicle.max_brake_current_a,
            servo_neutral=vehicle.servo_offset,
        )
    except Exception:
        emulator.close()
        raise
    emulator.loop_source = lambda: pair.link.loop

    def close() -> None:
        # Each in its own try, as the app closes its devices: with the link down
        # the safe commands cannot go out (the firmware's timeout stops the motor).
        for device in (pair.motor, pair.servo):
            with contextlib.suppress(DriverError):
                device.close()

    return pair.motor, pair.servo, close
