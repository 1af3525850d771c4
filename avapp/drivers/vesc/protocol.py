"""The VESC packet protocol (UART/USB), as firmware 5.x and 6.x speak it.

Pure code, no I/O: framing with CRC-16/XMODEM, an incremental decoder that
survives any byte stream, and the messages the car uses as frozen
dataclasses with ``payload()`` (command id + data) and ``parse(payload)``.
All numbers on the wire are big-endian; scaled values are integers
(value x scale), as the firmware's ``buffer_append_float*`` helpers write them.

pyvesc 1.0.5 agrees with this for the framing and the four motor setters
(which it takes already scaled); it lacks SET_SERVO_POS and ALIVE and
decodes GET_VALUES and FW_VERSION in layouts the firmware no longer sends
(tests/unit/test_vesc_protocol.py compares the bytes).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, fields
from enum import IntEnum
from typing import ClassVar

START_SHORT = 0x02
START_LONG = 0x03
END_BYTE = 0x03
# PACKET_MAX_PL_LEN in the firmware: longer packets are neither sent nor accepted.
MAX_PAYLOAD = 512
_SHORT_MAX_PAYLOAD = 255


class CommandId(IntEnum):
    """``COMM_PACKET_ID`` of the firmware (the ones used here)."""

    FW_VERSION = 0
    GET_VALUES = 4
    SET_DUTY = 5
    SET_CURRENT = 6
    SET_CURRENT_BRAKE = 7
    SET_RPM = 8
    SET_SERVO_POS = 12
    ALIVE = 30


class FaultCode(IntEnum):
    """``mc_fault_code`` values the car reacts to by name (any non-zero code is a fault)."""

    NONE = 0
    OVER_VOLTAGE = 1
    UNDER_VOLTAGE = 2
    DRV = 3
    ABS_OVER_CURRENT = 4
    OVER_TEMP_FET = 5
    OVER_TEMP_MOTOR = 6


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM: polynomial 0x1021, initial value 0, no reflection, no final XOR."""
    crc = 0
    for byte in data:
        crc = (crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]
        crc &= 0xFFFF
    return crc


def _crc_table() -> tuple[int, ...]:
    table = []
    for n in range(256):
        crc = n << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def frame(payload: bytes) -> bytes:
    """One packet around ``payload``: short (1..255 bytes) or long (256..MAX_PAYLOAD)."""
    n = len(payload)
    if not 1 <= n <= MAX_PAYLOAD:
        raise ValueError(f"VESC payload of {n} bytes: must be 1..{MAX_PAYLOAD}")
    header = bytes((START_SHORT, n)) if n <= _SHORT_MAX_PAYLOAD else bytes((START_LONG, n >> 8, n & 0xFF))
    return header + payload + struct.pack(">HB", crc16_xmodem(payload), END_BYTE)


class FrameDecoder:
    """Turns a byte stream into payloads; never raises, whatever the bytes.

    The receiver rules of the firmware's ``packet.c``: a packet starts at a
    start byte, a zero-length short packet and a long one announcing fewer
    than 256 bytes are invalid, and a wrong end byte or CRC drops one byte and
    the search goes on from the next possible start byte. A packet left
    incomplete for ``partial_timeout_s`` is dropped the same way, so that a
    stray start byte announcing a long packet cannot hold up the good ones
    behind it; the wait is counted from when the decoder began to wait on
    what it holds (bytes behind a dropped stray are no younger), and starts
    afresh after each packet. Time is passed in (``now_s``): a pure step.
    """

    def __init__(self, *, max_payload: int = MAX_PAYLOAD, partial_timeout_s: float = 0.1) -> None:
        self.max_payload = max_payload
        self.partial_timeout_s = partial_timeout_s
        self._buffer = bytearray()
        self._partial_since_s: float | None = None
        # Counters for the log: bytes skipped while searching, packets refused.
        self.skipped_bytes = 0
        self.bad_packets = 0

    def feed(self, data: bytes, now_s: float = 0.0) -> list[bytes]:
        """Append ``data`` (may be empty) and return every payload now complete."""
        self._buffer += data
        out: list[bytes] = []
        buf = self._buffer
        while True:
            start = self._skip_to_start()
            if start is None:
                break
            kind = buf[0]
            header_len = 2 if kind == START_SHORT else 3
            if len(buf) < header_len:
                break
            length = buf[1] if kind == START_SHORT else (buf[1] << 8) | buf[2]
            if length == 0 or length > self.max_payload or (kind == START_LONG and length <= _SHORT_MAX_PAYLOAD):
                self._drop_one()
                continue
            total = header_len + length + 3
            if len(buf) < total:
                if self._partial_since_s is None:
                    self._partial_since_s = now_s
                if now_s - self._partial_since_s >= self.partial_timeout_s:
                    self._drop_one()
                    continue
                break
            payload = bytes(buf[header_len : header_len + length])
            crc = (buf[header_len + length] << 8) | buf[header_len + length + 1]
            if buf[total - 1] != END_BYTE or crc != crc16_xmodem(payload):
                self._drop_one()
                continue
            del buf[:total]
            self._partial_since_s = None
            out.append(payload)
        return out

    def reset(self) -> None:
        """Forget buffered bytes (after a reconnect the stream starts afresh)."""
        self._buffer.clear()
        self._partial_since_s = None

    @property
    def buffered(self) -> int:
        return len(self._buffer)

    def _skip_to_start(self) -> int | None:
        buf = self._buffer
        if not buf:
            self._partial_since_s = None
            return None
        if buf[0] in (START_SHORT, START_LONG):
            return 0
        short, long_ = buf.find(START_SHORT), buf.find(START_LONG)
        found = [i for i in (short, long_) if i >= 0]
        skip = min(found) if found else len(buf)
        del buf[:skip]
        self.skipped_bytes += skip
        if not buf:
            self._partial_since_s = None
            return None
        return 0

    def _drop_one(self) -> None:
        del self._buffer[:1]
        self.bad_packets += 1
        self.skipped_bytes += 1


def _scaled(value: float, scale: float, lo: int, hi: int, what: str) -> int:
    if not math.isfinite(value):
        raise ValueError(f"{what}: {value} is not a finite number")
    return max(lo, min(hi, round(value * scale)))


_INT32 = (-(2**31), 2**31 - 1)
_INT16 = (-(2**15), 2**15 - 1)


# --- commands (car -> VESC) ---------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SetDuty:
    """COMM_SET_DUTY: duty cycle -1..1, int32 x 100000."""

    COMMAND: ClassVar[CommandId] = CommandId.SET_DUTY
    SCALE: ClassVar[float] = 100_000.0
    duty: float

    def payload(self) -> bytes:
        return struct.pack(">Bi", self.COMMAND, _scaled(self.duty, self.SCALE, *_INT32, what="duty"))

    @classmethod
    def parse(cls, payload: bytes) -> SetDuty | None:
        raw = _parse_int32(payload, cls.COMMAND)
        return None if raw is None else cls(raw / cls.SCALE)


@dataclass(frozen=True, slots=True)
class SetCurrent:
    """COMM_SET_CURRENT: motor current, A, int32 in mA."""

    COMMAND: ClassVar[CommandId] = CommandId.SET_CURRENT
    SCALE: ClassVar[float] = 1000.0
    current_a: float

    def payload(self) -> bytes:
        return struct.pack(">Bi", self.COMMAND, _scaled(self.current_a, self.SCALE, *_INT32, what="current"))

    @classmethod
    def parse(cls, payload: bytes) -> SetCurrent | None:
        raw = _parse_int32(payload, cls.COMMAND)
        return None if raw is None else cls(raw / cls.SCALE)


@dataclass(frozen=True, slots=True)
class SetCurrentBrake:
    """COMM_SET_CURRENT_BRAKE: brake current, A, int32 in mA."""

    COMMAND: ClassVar[CommandId] = CommandId.SET_CURRENT_BRAKE
    SCALE: ClassVar[float] = 1000.0
    current_a: float

    def payload(self) -> bytes:
        return struct.pack(">Bi", self.COMMAND, _scaled(self.current_a, self.SCALE, *_INT32, what="brake current"))

    @classmethod
    def parse(cls, payload: bytes) -> SetCurrentBrake | None:
        raw = _parse_int32(payload, cls.COMMAND)
        return None if raw is None else cls(raw / cls.SCALE)


@dataclass(frozen=True, slots=True)
class SetRpm:
    """COMM_SET_RPM: electrical RPM, int32, unscaled."""

    COMMAND: ClassVar[CommandId] = CommandId.SET_RPM
    erpm: float

    def payload(self) -> bytes:
        return struct.pack(">Bi", self.COMMAND, _scaled(self.erpm, 1.0, *_INT32, what="erpm"))

    @classmethod
    def parse(cls, payload: bytes) -> SetRpm | None:
        raw = _parse_int32(payload, cls.COMMAND)
        return None if raw is None else cls(float(raw))


@dataclass(frozen=True, slots=True)
class SetServoPos:
    """COMM_SET_SERVO_POS: position 0..1 (1..2 ms pulses), int16 x 1000; clamped as the firmware does.

    It does not reset the firmware's command timeout."""

    COMMAND: ClassVar[CommandId] = CommandId.SET_SERVO_POS
    SCALE: ClassVar[float] = 1000.0
    position: float

    def payload(self) -> bytes:
        return struct.pack(">Bh", self.COMMAND, _scaled(self.position, self.SCALE, 0, 1000, what="servo position"))

    @classmethod
    def parse(cls, payload: bytes) -> SetServoPos | None:
        if len(payload) != 3 or payload[0] != cls.COMMAND:
            return None
        (raw,) = struct.unpack_from(">h", payload, 1)
        return cls(min(1.0, max(0.0, raw / cls.SCALE)))


@dataclass(frozen=True, slots=True)
class Alive:
    """COMM_ALIVE: no data; only resets the firmware's command timeout."""

    COMMAND: ClassVar[CommandId] = CommandId.ALIVE

    def payload(self) -> bytes:
        return bytes((self.COMMAND,))

    @classmethod
    def parse(cls, payload: bytes) -> Alive | None:
        return cls() if payload == bytes((cls.COMMAND,)) else None


def _parse_int32(payload: bytes, command: CommandId) -> int | None:
    if len(payload) != 5 or payload[0] != command:
        return None
    raw: int = struct.unpack_from(">i", payload, 1)[0]
    return raw


Command = SetDuty | SetCurrent | SetCurrentBrake | SetRpm | SetServoPos | Alive
_COMMANDS: dict[int, type[Command]] = {
    cls.COMMAND: cls for cls in (SetDuty, SetCurrent, SetCurrentBrake, SetRpm, SetServoPos, Alive)
}
# Commands that reset the firmware's command timeout (timeout.c): every motor command and ALIVE.
RESETS_TIMEOUT: frozenset[CommandId] = frozenset(
    {CommandId.SET_DUTY, CommandId.SET_CURRENT, CommandId.SET_CURRENT_BRAKE, CommandId.SET_RPM, CommandId.ALIVE}
)


def parse_command(payload: bytes) -> Command | None:
    """The command in ``payload``, or None for another id or a malformed one."""
    cls = _COMMANDS.get(payload[0]) if payload else None
    return None if cls is None else cls.parse(payload)


def request(command: CommandId) -> bytes:
    """The framed request for a reply-bearing command without data (GET_VALUES, FW_VERSION)."""
    return frame(bytes((command,)))


# --- replies (VESC -> car) ------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FirmwareVersion:
    """COMM_FW_VERSION reply: id, major, minor, NUL-terminated hardware name, 12-byte MCU UID, flags."""

    COMMAND: ClassVar[CommandId] = CommandId.FW_VERSION
    major: int
    minor: int
    hardware: str = ""
    uuid: bytes = bytes(12)
    test_version: int = 0

    def payload(self) -> bytes:
        name = self.hardware.encode("ascii", "replace") + b"\0"
        uuid = self.uuid[:12].ljust(12, b"\0")
        # pairing_done, test version, hardware type (0: VESC), custom configurations
        return bytes((self.COMMAND, self.major, self.minor)) + name + uuid + bytes((0, self.test_version, 0, 0))

    @classmethod
    def parse(cls, payload: bytes) -> FirmwareVersion | None:
        if len(payload) < 3 or payload[0] != cls.COMMAND:
            return None
        end = payload.find(b"\0", 3)
        if end < 0:  # a reply without its name: the numbers are all we need
            return cls(payload[1], payload[2], payload[3:].decode("ascii", "replace"))
        hardware = payload[3:end].decode("ascii", "replace")
        uuid = payload[end + 1 : end + 13]
        test_version = payload[end + 14] if len(payload) > end + 14 else 0
        return cls(payload[1], payload[2], hardware, uuid.ljust(12, b"\0"), test_version)

    def __str__(self) -> str:
        test = f" test {self.test_version}" if self.test_version else ""
        return f"{self.major}.{self.minor:02d}{test}" + (f" ({self.hardware})" if self.hardware else "")


# field name -> (struct code, divisor); the 22 groups of COMM_GET_VALUES in order.
_VALUES_LAYOUT: tuple[tuple[str, str, float], ...] = (
    ("temp_fet_c", "h", 10.0),
    ("temp_motor_c", "h", 10.0),
    ("motor_current_a", "i", 100.0),
    ("input_current_a", "i", 100.0),
    ("id_current_a", "i", 100.0),
    ("iq_current_a", "i", 100.0),
    ("duty", "h", 1000.0),
    ("erpm", "i", 1.0),
    ("input_voltage_v", "h", 10.0),
    ("drawn_ah", "i", 10000.0),
    ("charged_ah", "i", 10000.0),
    ("drawn_wh", "i", 10000.0),
    ("charged_wh", "i", 10000.0),
    ("tachometer", "i", 0.0),
    ("tachometer_abs", "i", 0.0),
    ("fault_code", "B", 0.0),
    ("pid_pos_deg", "i", 1_000_000.0),
    ("controller_id", "B", 0.0),
    ("temp_fet1_c", "h", 10.0),
    ("temp_fet2_c", "h", 10.0),
    ("temp_fet3_c", "h", 10.0),
    ("vd_v", "i", 1000.0),
    ("vq_v", "i", 1000.0),
    ("status", "B", 0.0),
)
_VALUES_STRUCT = struct.Struct(">B" + "".join(code for _, code, _ in _VALUES_LAYOUT))
_RANGES = {"h": _INT16, "i": _INT32, "B": (0, 255)}
VALUES_PAYLOAD_LEN = _VALUES_STRUCT.size  # 74: the id and 73 data bytes
STATUS_TIMEOUT = 0x01  # the command timeout has fired
STATUS_KILL_SWITCH = 0x02


@dataclass(frozen=True, slots=True)
class Values:
    """COMM_GET_VALUES reply, firmware 5.x/6.x layout (74 bytes); integers where the wire has no scale.

    Averaged currents are since the previous read (reading resets them).
    """

    COMMAND: ClassVar[CommandId] = CommandId.GET_VALUES
    temp_fet_c: float = 0.0
    temp_motor_c: float = 0.0
    motor_current_a: float = 0.0
    input_current_a: float = 0.0
    id_current_a: float = 0.0
    iq_current_a: float = 0.0
    duty: float = 0.0
    erpm: float = 0.0
    input_voltage_v: float = 0.0
    drawn_ah: float = 0.0
    charged_ah: float = 0.0
    drawn_wh: float = 0.0
    charged_wh: float = 0.0
    tachometer: int = 0
    tachometer_abs: int = 0
    fault_code: int = 0
    pid_pos_deg: float = 0.0
    controller_id: int = 0
    temp_fet1_c: float = 0.0
    temp_fet2_c: float = 0.0
    temp_fet3_c: float = 0.0
    vd_v: float = 0.0
    vq_v: float = 0.0
    status: int = 0

    @property
    def timed_out(self) -> bool:
        return bool(self.status & STATUS_TIMEOUT)

    def payload(self) -> bytes:
        raws: list[int] = [int(self.COMMAND)]
        for name, code, divisor in _VALUES_LAYOUT:
            value = getattr(self, name)
            lo, hi = _RANGES[code]
            if divisor:
                raws.append(_scaled(value, divisor, lo, hi, what=name))
            else:
                raws.append(max(lo, min(hi, int(value))))
        return _VALUES_STRUCT.pack(*raws)

    @classmethod
    def parse(cls, payload: bytes) -> Values | None:
        """None unless ``payload`` is a GET_VALUES reply of at least 74 bytes (later bytes are ignored)."""
        if len(payload) < VALUES_PAYLOAD_LEN or payload[0] != cls.COMMAND:
            return None
        raws = _VALUES_STRUCT.unpack_from(payload, 0)[1:]
        kwargs: dict[str, float | int] = {}
        for (name, _, divisor), raw in zip(_VALUES_LAYOUT, raws, strict=True):
            kwargs[name] = raw / divisor if divisor else int(raw)
        return cls(**kwargs)  # type: ignore[arg-type]


assert [f.name for f in fields(Values)] == [name for name, _, _ in _VALUES_LAYOUT]
