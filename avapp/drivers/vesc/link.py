"""The serial link to a VESC: one port, one I/O thread, shared by the motor and the servo.

The thread owns the port (pyserial): it writes the queued frames, reads and
decodes the replies, hands each reply to the event loop that asked for it
(``call_soon_threadsafe``), and when the port fails (unplugged, hung up) it
fails every waiting request, closes the port and opens it again every
``reconnect_interval_s``, checking the firmware version each time. Nothing
here blocks the event loop: commands are queued, requests are futures.

The keep-alive (COMM_ALIVE) rides on the event loop, sent with a telemetry
request when no motor command went out for ``keepalive_s``: a thread of its
own would keep the motor running under a hung loop, which is exactly what
the firmware's command timeout is there to stop.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import os
import select
import threading
import time
from collections.abc import Callable
from typing import Any

import serial

from avapp import log
from avapp.drivers.vesc.protocol import (
    RESETS_TIMEOUT,
    Alive,
    CommandId,
    FirmwareVersion,
    FrameDecoder,
    frame,
    request,
)
from avapp.errors import DriverInitError, DriverOperationError

logger = log.get_logger("avapp.drivers.vesc")

# Firmware whose COMM_GET_VALUES layout this driver decodes (the fact sheet
# compared 5.03, 6.05 and 6.06).
SUPPORTED_MAJOR_VERSIONS = (5, 6)

_READ_CHUNK = 4096


class UnsupportedFirmware(Exception):
    """The VESC answered with a firmware version whose layout is not decoded here."""


def check_firmware(version: FirmwareVersion) -> None:
    """Raise ``UnsupportedFirmware`` (one line) unless the driver decodes this firmware."""
    if version.major not in SUPPORTED_MAJOR_VERSIONS:
        supported = " or ".join(f"{major}.x" for major in SUPPORTED_MAJOR_VERSIONS)
        raise UnsupportedFirmware(
            f"VESC firmware {version} is not supported (needs {supported}, whose COMM_GET_VALUES layout this "
            "driver decodes)"
        )


SerialFactory = Callable[..., Any]


class VescLink:
    """A VESC on a serial port: framed commands out, replies back to their requests."""

    def __init__(
        self,
        port: str,
        baudrate: int,
        *,
        keepalive_s: float = 0.1,
        handshake_timeout_s: float = 0.5,
        reconnect_interval_s: float = 0.2,
        write_timeout_s: float = 0.2,
        serial_factory: SerialFactory = serial.Serial,
    ) -> None:
        self.port = port
        self.baudrate = baudrate
        self.keepalive_s = keepalive_s
        self.handshake_timeout_s = handshake_timeout_s
        self.reconnect_interval_s = reconnect_interval_s
        self.write_timeout_s = write_timeout_s
        self._serial_factory = serial_factory
        self.firmware: FirmwareVersion | None = None
        self.loop: asyncio.AbstractEventLoop | None = None  # the loop of the last request
        self._decoder = FrameDecoder()
        self._lock = threading.Lock()
        self._outgoing: collections.deque[bytes] = collections.deque()
        self._pending: dict[int, collections.deque[tuple[asyncio.AbstractEventLoop, asyncio.Future[bytes]]]] = {
            CommandId.GET_VALUES: collections.deque(),
        }
        self._fault: str | None = f"VESC on {port}: not connected yet"
        self._last_reset_s = -float("inf")
        self._stop = threading.Event()
        self._first_attempt = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._port: Any = None
        self._thread: threading.Thread | None = None
        self._users = 0
        self._last_attempt: str | None = None
        self.reconnects = 0

    # --- life cycle (called from the building thread) ---------------------------------------

    def start(self) -> None:
        """Open the port and check the firmware, or raise ``DriverInitError`` with one line."""
        self._note_loop()
        self._thread = threading.Thread(target=self._run, name=f"vesc-link {self.port}", daemon=True)
        self._thread.start()
        self._first_attempt.wait()
        if self._fault is not None:
            reason = self._fault
            self.close()
            raise DriverInitError(reason)

    def acquire(self) -> None:
        """One more device uses this link; ``release`` closes it after the last one."""
        self._users += 1

    def release(self) -> None:
        self._users -= 1
        if self._users <= 0:
            self.close()

    def close(self) -> None:
        """Send what is queued (the safe commands of the devices' ``close``), then close the port."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._fault = f"VESC on {self.port}: the link is closed"
        self._close_port()
        fds, self._wake_r, self._wake_w = (self._wake_r, self._wake_w), -1, -1
        for fd in fds:
            with contextlib.suppress(OSError):
                os.close(fd)

    # --- what the devices call (from the event loop's thread) -------------------------------

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    @property
    def fault(self) -> str | None:
        """Why the link is down, or None while it is up."""
        return self._fault

    def send(self, payload: bytes) -> None:
        """Queue one command; ``DriverOperationError`` while the link is down."""
        fault = self._fault
        if fault is not None:
            raise DriverOperationError(fault)
        self._note_loop()
        if payload[0] in RESETS_TIMEOUT:
            self._last_reset_s = time.monotonic()
        with self._lock:
            self._outgoing.append(frame(payload))
        self._wake()

    async def get_values(self) -> bytes:
        """The payload of the next COMM_GET_VALUES reply (a keep-alive goes first when one is due)."""
        loop = self.loop = asyncio.get_running_loop()
        fault = self._fault
        if fault is not None:
            raise DriverOperationError(fault)
        future: asyncio.Future[bytes] = loop.create_future()
        now_s = time.monotonic()
        with self._lock:
            if self._fault is not None:  # lost since the check above: nobody would answer
                raise DriverOperationError(self._fault)
            waiting = self._pending[CommandId.GET_VALUES]
            while waiting and waiting[0][1].done():
                waiting.popleft()  # requests given up on (timed out) whose reply never came
            waiting.append((loop, future))
            if now_s - self._last_reset_s >= self.keepalive_s:
                self._last_reset_s = now_s
                self._outgoing.append(frame(Alive().payload()))
            self._outgoing.append(request(CommandId.GET_VALUES))
        self._wake()
        return await future

    def _note_loop(self) -> None:
        """Remember the caller's event loop (an emulated VESC runs its world work there)."""
        with contextlib.suppress(RuntimeError):  # called outside a loop (closing after the run)
            self.loop = asyncio.get_running_loop()

    # --- the I/O thread -----------------------------------------------------------------------

    def _wake(self) -> None:
        if self._wake_w < 0:
            return  # closed
        with contextlib.suppress(OSError):  # already woken: the pipe is full
            os.write(self._wake_w, b"\0")

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self._port is None:
                    self._connect()
                    self._first_attempt.set()
                    if self._port is None:
                        self._stop.wait(self.reconnect_interval_s)
                    continue
                try:
                    self._serve_once()
                except (OSError, serial.SerialException) as error:
                    self._lost(f"VESC link lost on {self.port}: {error}; reconnecting")
            self._flush_quietly()
        finally:
            self._first_attempt.set()

    def _serve_once(self) -> None:
        port = self._port
        ready, _, _ = select.select([port.fileno(), self._wake_r], [], [], 0.05)
        if self._wake_r in ready:
            os.read(self._wake_r, 4096)
        self._flush()
        if port.fileno() in ready:
            data = port.read(_READ_CHUNK)
            if not data:
                raise serial.SerialException("the port reports data but returns none (unplugged)")
            self._dispatch(data)

    def _flush(self) -> None:
        while True:
            with self._lock:
                if not self._outgoing:
                    return
                data = self._outgoing.popleft()
            self._port.write(data)

    def _flush_quietly(self) -> None:
        if self._port is None or self._fault is not None:
            return
        try:
            self._flush()
            self._port.flush()
        except (OSError, serial.SerialException):
            pass

    def _dispatch(self, data: bytes) -> None:
        for payload in self._decoder.feed(data, time.monotonic()):
            with self._lock:
                waiting = self._pending.get(payload[0])
                while waiting:
                    loop, future = waiting.popleft()
                    if not future.done():
                        _resolve(loop, future, payload, None)
                        break

    def _connect(self) -> None:
        """One attempt: open the port, ask the firmware version, check it."""
        try:
            port = self._serial_factory(
                self.port, self.baudrate, timeout=0, write_timeout=self.write_timeout_s, exclusive=True
            )
        except (OSError, serial.SerialException, ValueError) as error:
            self._attempt_failed(f"VESC on {self.port}: cannot open the port: {error}")
            return
        try:
            port.reset_input_buffer()
            self._decoder.reset()
            version = self._handshake(port)
            check_firmware(version)
        except (OSError, serial.SerialException, TimeoutError, UnsupportedFirmware) as error:
            _close(port)
            text = str(error) if isinstance(error, UnsupportedFirmware) else f"{type(error).__name__}: {error}"
            self._attempt_failed(f"VESC on {self.port}: {text}")
            return
        with self._lock:
            self._outgoing.clear()  # commands queued before the loss are stale
        self._port = port
        was_down = self.firmware is not None
        self.firmware = version
        self._fault = self._last_attempt = None
        if was_down:
            self.reconnects += 1
            logger.info("vesc_reconnected", port=self.port, firmware=str(version))

    def _handshake(self, port: Any) -> FirmwareVersion:
        port.write(request(CommandId.FW_VERSION))
        deadline = time.monotonic() + self.handshake_timeout_s
        decoder = FrameDecoder()
        while (left_s := deadline - time.monotonic()) > 0.0:
            ready, _, _ = select.select([port.fileno()], [], [], left_s)
            if not ready:
                break
            data = port.read(_READ_CHUNK)
            if not data:
                raise serial.SerialException("the port reports data but returns none (unplugged)")
            for payload in decoder.feed(data, time.monotonic()):
                version = FirmwareVersion.parse(payload)
                if version is not None:
                    return version
        raise TimeoutError(f"no answer to COMM_FW_VERSION within {self.handshake_timeout_s * 1e3:.0f} ms")

    def _set_fault(self, text: str) -> None:
        if text != self._fault:
            logger.warning("vesc_link_down", detail=text)
        self._fault = text

    def _attempt_failed(self, text: str) -> None:
        """A failed open: the fault at start; after a loss the fault stays the loss (one event), logged once."""
        if self.firmware is None:
            self._set_fault(text)
        elif text != self._last_attempt:
            logger.info("vesc_reconnect_failed", detail=text)
        self._last_attempt = text

    def _lost(self, text: str) -> None:
        self._set_fault(text)
        self._close_port()
        error = DriverOperationError(text)
        with self._lock:
            self._outgoing.clear()
            for waiting in self._pending.values():
                while waiting:
                    loop, future = waiting.popleft()
                    _resolve(loop, future, None, error)

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            _close(port)


def _close(port: Any) -> None:
    with contextlib.suppress(OSError, serial.SerialException):
        port.close()


def _resolve(
    loop: asyncio.AbstractEventLoop,
    future: asyncio.Future[bytes],
    payload: bytes | None,
    error: Exception | None,
) -> None:
    def settle() -> None:
        if future.done():  # given up on meanwhile (the caller's timeout)
            return
        if error is not None:
            future.set_exception(error)
        else:
            assert payload is not None
            future.set_result(payload)

    with contextlib.suppress(RuntimeError):  # that loop is closed: nobody waits any more
        loop.call_soon_threadsafe(settle)
