"""The driver's gamepad on Linux: the joystick API (``/dev/input/jsN``), rumble through evdev.

The kernel's joydev writes one ``struct js_event`` per change
(``linux/joystick.h``): ``__u32 time`` (ms), ``__s16 value``, ``__u8 type``,
``__u8 number``, in the machine's byte order. On open it first sends the
state of every button, then of every axis, each flagged ``JS_EVENT_INIT``.
Axes are scaled by joydev to -32767..32767; a trigger rests at -32767.

Reading never blocks the event loop: the device is opened non-blocking and
read from a ``loop.add_reader`` callback. A disconnect (end of file,
``ENODEV`` when the pad is unplugged, any read error) is reported as a
reading with ``connected=False``: the consumer stops the car. The driver
then tries to open the device again every ``reconnect_interval_s`` and is
connected again once the pad's first events arrive.

Mappings (``MAPPINGS``, picked by ``gamepad.mapping``): joydev numbers axes
in the order of their ``ABS_*`` codes and buttons in the order of their key
codes from ``BTN_JOYSTICK`` up, then ``BTN_MISC`` up (joydev_connect in
``drivers/input/joydev.c``), so the numbers follow from the codes each
kernel driver declares:

- ``xbox``: ``drivers/input/joystick/xpad.c`` (Xbox 360 / One / Series pads):
  axes ABS_X, ABS_Y, ABS_Z (LT), ABS_RX, ABS_RY, ABS_RZ (RT), ABS_HAT0X/Y;
  buttons BTN_A, B, X, Y, TL (LB), TR (RB), SELECT (Back), START, MODE (Xbox),
  THUMBL, THUMBR.
- ``f710``: the Logitech F710 with its switch on X (``Logitech Gamepad F710``,
  046d:c21f) is an xpad pad: the same numbers. On D it is a generic HID pad
  with button triggers and no analog triggers; build a mapping for it with
  ``avapp gamepad``.
- ``dualshock4``, ``dualsense``: ``drivers/hid/hid-playstation.c``
  (``ps_gamepad_create``; DualSense from Linux 5.12, DualShock 4 from 6.2, the
  same layout as hid-sony's DualShock 4 before): axes ABS_X, ABS_Y, ABS_Z (L2),
  ABS_RX, ABS_RY, ABS_RZ (R2), ABS_HAT0X/Y; buttons BTN_SOUTH (cross), EAST
  (circle), NORTH (triangle), WEST (square), TL (L1), TR (R1), TL2 (L2), TR2
  (R2), SELECT (Share/Create), START (Options), MODE (PS), THUMBL, THUMBR.

Rumble uses force feedback on the pad's event device (``/dev/input/eventM``
next to ``jsN`` in sysfs): an ``FF_RUMBLE`` effect uploaded with
``EVIOCSFF`` and played by writing an ``EV_FF`` event, with the standard
library only (``fcntl``, ``ctypes``). A pad without force feedback, or an
event device the user may not write, just does not rumble.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import errno
import math
import os
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from avapp import log
from avapp.configload import Settings, section, setting
from avapp.drivers.base import Gamepad, GamepadState
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.safety.modes import ModesConfig
from avapp.topics import TopicSpec

logger = log.get_logger("avapp.drivers.gamepad")

JS_EVENT_BUTTON = 0x01
JS_EVENT_AXIS = 0x02
JS_EVENT_INIT = 0x80
# struct js_event: __u32 time, __s16 value, __u8 type, __u8 number; native byte order, no padding.
JS_EVENT = struct.Struct("=IhBB")
AXIS_MAX = 32767  # joydev scales every axis to -32767..32767


@dataclass(frozen=True, slots=True)
class JsEvent:
    """One ``struct js_event``."""

    time_ms: int
    value: int
    type: int
    number: int

    @property
    def is_init(self) -> bool:
        return bool(self.type & JS_EVENT_INIT)

    @property
    def kind(self) -> int:
        """``JS_EVENT_BUTTON`` or ``JS_EVENT_AXIS`` (the INIT flag removed)."""
        return self.type & ~JS_EVENT_INIT

    def __bytes__(self) -> bytes:
        return JS_EVENT.pack(self.time_ms & 0xFFFFFFFF, self.value, self.type, self.number)

    @classmethod
    def parse(cls, data: bytes) -> JsEvent:
        time_ms, value, type_, number = JS_EVENT.unpack(data)
        return cls(time_ms, value, type_, number)


def decode_events(data: bytes) -> tuple[list[JsEvent], bytes]:
    """The whole events in ``data`` and the bytes left over (a read may end inside one)."""
    size = JS_EVENT.size
    whole = len(data) - len(data) % size
    events = [JsEvent(*fields) for fields in JS_EVENT.iter_unpack(data[:whole])]
    return events, data[whole:]


@dataclass(frozen=True)
class PadMapping:
    """Which joystick axis and button numbers are which control on one kind of pad.

    ``steer_axis`` is a stick's x axis (right positive, as the kernel reports
    it); ``throttle_axis`` and ``brake_axis`` are triggers (rest at -32767).
    ``buttons`` binds the modes' actions (``avapp.safety.modes.ACTIONS``) to
    button numbers; ``axis_names`` and ``button_names`` label the numbers in
    ``avapp gamepad``.
    """

    name: str
    source: str
    steer_axis: int
    throttle_axis: int
    brake_axis: int
    buttons: tuple[tuple[str, int], ...]
    axis_names: tuple[str, ...]
    button_names: tuple[str, ...]

    def button(self, action: str) -> int | None:
        return next((number for name, number in self.buttons if name == action), None)


_XPAD_AXES = ("left x", "left y", "LT", "right x", "right y", "RT", "d-pad x", "d-pad y")
_XPAD_BUTTONS = ("A", "B", "X", "Y", "LB", "RB", "Back", "Start", "Xbox", "left stick", "right stick")
# B (red) stops; Start arms; Back disarms; the Xbox button resets an e-stop; RB is the deadman.
_XPAD_ACTIONS = (
    ("arm", 7),
    ("disarm", 6),
    ("estop", 1),
    ("reset", 8),
    ("deadman", 5),
    ("manual", 2),
    ("assist", 3),
    ("auto", 0),
    ("reverse", 4),
)
_PS_AXES = ("left x", "left y", "L2", "right x", "right y", "R2", "d-pad x", "d-pad y")
_PS_BUTTONS = (
    "cross",
    "circle",
    "triangle",
    "square",
    "L1",
    "R1",
    "L2",
    "R2",
    "share/create",
    "options",
    "PS",
    "left stick",
    "right stick",
)
# The same places as on the Xbox pads: circle stops, Options arms, Share disarms, PS resets, R1 deadman.
_PS_ACTIONS = (
    ("arm", 9),
    ("disarm", 8),
    ("estop", 1),
    ("reset", 10),
    ("deadman", 5),
    ("manual", 3),
    ("assist", 2),
    ("auto", 0),
    ("reverse", 4),
)

MAPPINGS: dict[str, PadMapping] = {
    "xbox": PadMapping(
        "xbox", "xpad (drivers/input/joystick/xpad.c)", 0, 5, 2, _XPAD_ACTIONS, _XPAD_AXES, _XPAD_BUTTONS
    ),
    "f710": PadMapping("f710", "xpad, F710 switch on X (046d:c21f)", 0, 5, 2, _XPAD_ACTIONS, _XPAD_AXES, _XPAD_BUTTONS),
    "dualshock4": PadMapping("dualshock4", "hid-playstation / hid-sony", 0, 5, 2, _PS_ACTIONS, _PS_AXES, _PS_BUTTONS),
    "dualsense": PadMapping("dualsense", "hid-playstation (Linux 5.12+)", 0, 5, 2, _PS_ACTIONS, _PS_AXES, _PS_BUTTONS),
}


@dataclass(frozen=True, kw_only=True)
class GamepadSettings(Settings):
    device: str = setting(
        "/dev/input/js0", help="the pad's joystick device (a /dev/input/by-id/...-joystick link keeps one pad)"
    )
    mapping: str = setting(
        "xbox", choices=tuple(MAPPINGS), help="which pad: xbox, f710 (switch on X), dualshock4, dualsense"
    )
    deadzone: float = setting(0.08, unit="1", min=0.0, below=0.5, help="stick travel around the centre read as 0")
    reconnect_interval_s: float = setting(
        0.5, unit="s", above=0.0, max=10.0, help="how often a lost pad is looked for again"
    )
    rumble: bool = setting(True, help="haptic warnings through the pad's force feedback, where it has it")
    takeover_after_s: float = setting(
        2.0,
        unit="s",
        above=0.0,
        help="while the system drives, the watchdog holding the car this long asks the driver to take over"
        " (a full-strength rumble and an event: the path is blocked)",
    )
    modes: ModesConfig = field(
        default_factory=ModesConfig,
        metadata=section("driver modes: MANUAL, ASSIST, AUTO, E-STOP and arming (avapp/safety/modes.py)"),
    )


def stick(value: int, deadzone: float) -> float:
    """A stick axis as -1..1, 0 within ``deadzone`` of the centre, rescaled beyond it."""
    x = min(1.0, max(-1.0, value / AXIS_MAX))
    if abs(x) <= deadzone:
        return 0.0
    return math.copysign((abs(x) - deadzone) / (1.0 - deadzone), x)


def trigger(value: int) -> float:
    """A trigger axis as 0 (released, -32767) .. 1 (fully pressed)."""
    return min(1.0, max(0.0, (value + AXIS_MAX) / (2 * AXIS_MAX)))


# A trigger counts only once it has been seen near rest: some drivers report
# a trigger as 0 (half way) until it is first moved, which would read as half throttle.
_TRIGGER_REST = -AXIS_MAX + 2048


@dataclass
class RawPad:
    """The joystick's axes and buttons by number, as last reported."""

    axes: dict[int, int] = field(default_factory=dict)
    buttons: dict[int, int] = field(default_factory=dict)
    triggers_at_rest: set[int] = field(default_factory=set)

    def apply(self, event: JsEvent) -> None:
        if event.kind == JS_EVENT_AXIS:
            self.axes[event.number] = event.value
            if event.value <= _TRIGGER_REST:
                self.triggers_at_rest.add(event.number)
        elif event.kind == JS_EVENT_BUTTON:
            self.buttons[event.number] = event.value
        # Other types do not exist in the joystick API: ignored, the stream stays aligned.


def decode_pad(
    raw: RawPad, mapping: PadMapping, *, deadzone: float, stamp_s: float, connected: bool = True
) -> GamepadState:
    """The normalised reading: steer +1 = full left, throttle 0..1 drives, -1..0 brakes (the brake wins)."""

    def trigger_of(axis: int) -> float:
        return trigger(raw.axes[axis]) if axis in raw.triggers_at_rest and axis in raw.axes else 0.0

    steer = -stick(raw.axes.get(mapping.steer_axis, 0), deadzone)
    brake = trigger_of(mapping.brake_axis)
    throttle = -brake if brake > deadzone else trigger_of(mapping.throttle_axis)
    if abs(throttle) <= deadzone:
        throttle = 0.0
    pressed = frozenset(action for action, number in mapping.buttons if raw.buttons.get(number, 0))
    return GamepadState(stamp_s, steer, throttle, pressed, connected)


# --- force feedback (linux/input.h), laid out by ctypes as the C compiler would ---


class _FfTrigger(ctypes.Structure):
    _fields_ = (("button", ctypes.c_uint16), ("interval", ctypes.c_uint16))


class _FfReplay(ctypes.Structure):
    _fields_ = (("length", ctypes.c_uint16), ("delay", ctypes.c_uint16))


class _FfEnvelope(ctypes.Structure):
    _fields_ = (
        ("attack_length", ctypes.c_uint16),
        ("attack_level", ctypes.c_uint16),
        ("fade_length", ctypes.c_uint16),
        ("fade_level", ctypes.c_uint16),
    )


class _FfPeriodic(ctypes.Structure):
    _fields_ = (
        ("waveform", ctypes.c_uint16),
        ("period", ctypes.c_uint16),
        ("magnitude", ctypes.c_int16),
        ("offset", ctypes.c_int16),
        ("phase", ctypes.c_uint16),
        ("envelope", _FfEnvelope),
        ("custom_len", ctypes.c_uint32),
        ("custom_data", ctypes.c_void_p),
    )


class _FfCondition(ctypes.Structure):
    _fields_ = (
        ("right_saturation", ctypes.c_uint16),
        ("left_saturation", ctypes.c_uint16),
        ("right_coeff", ctypes.c_int16),
        ("left_coeff", ctypes.c_int16),
        ("deadband", ctypes.c_uint16),
        ("center", ctypes.c_int16),
    )


class _FfRumble(ctypes.Structure):
    _fields_ = (("strong_magnitude", ctypes.c_uint16), ("weak_magnitude", ctypes.c_uint16))


class _FfUnion(ctypes.Union):
    # Every member of the kernel's union, so that its size and alignment are the kernel's.
    _fields_ = (("periodic", _FfPeriodic), ("condition", _FfCondition * 2), ("rumble", _FfRumble))


class FfEffect(ctypes.Structure):
    """``struct ff_effect``."""

    _fields_ = (
        ("type", ctypes.c_uint16),
        ("id", ctypes.c_int16),
        ("direction", ctypes.c_uint16),
        ("trigger", _FfTrigger),
        ("replay", _FfReplay),
        ("u", _FfUnion),
    )


def _ioc_write(kind: str, number: int, size: int) -> int:
    """``_IOW(kind, number, size)`` (asm-generic/ioctl.h)."""
    return (1 << 30) | (size << 16) | (ord(kind) << 8) | number


EVIOCSFF = _ioc_write("E", 0x80, ctypes.sizeof(FfEffect))
EVIOCRMFF = _ioc_write("E", 0x81, ctypes.sizeof(ctypes.c_int))
EV_FF = 0x15
FF_RUMBLE = 0x50
# struct input_event: struct timeval (two longs), __u16 type, __u16 code, __s32 value.
INPUT_EVENT = struct.Struct("@llHHi")


def rumble_effect(strong: float, weak: float, duration_s: float, effect_id: int = -1) -> FfEffect:
    """An ``FF_RUMBLE`` effect: magnitudes 0..1 of the strong (low) and weak (high) motors."""
    effect = FfEffect()
    effect.type = FF_RUMBLE
    effect.id = effect_id

    def unit(value: float) -> float:  # 0..1; a non-finite magnitude is no rumble
        return min(max(value, 0.0), 1.0) if math.isfinite(value) else 0.0

    # At least 1 ms: a length of 0 is an effect that never ends.
    effect.replay.length = max(1, round(unit(duration_s / 65.535) * 65535))
    effect.u.rumble.strong_magnitude = int(unit(strong) * 0xFFFF)
    effect.u.rumble.weak_magnitude = int(unit(weak) * 0xFFFF)
    return effect


def play_event(effect_id: int, *, play: bool = True) -> bytes:
    """The ``EV_FF`` event that starts (or stops) an uploaded effect."""
    return INPUT_EVENT.pack(0, 0, EV_FF, effect_id, 1 if play else 0)


def event_device_of(joystick: str) -> Path | None:
    """The evdev node (``/dev/input/eventM``) of the input device behind ``/dev/input/jsN``, if any."""
    name = Path(os.path.realpath(joystick)).name
    device_dir = Path("/sys/class/input") / name / "device"
    with contextlib.suppress(OSError):
        for entry in sorted(device_dir.iterdir()):
            if entry.name.startswith("event"):
                return Path("/dev/input") / entry.name
    return None


class Rumble:
    """One rumble effect on one event device; every failure turns rumble off, never raises."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self._fd: int | None = None
        self._effect_id = -1
        self.error: str | None = None

    def play(self, strong: float, weak: float, duration_s: float) -> bool:
        if self.error is not None:
            return False
        try:
            if self._fd is None:
                self._fd = os.open(self.path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)
            import fcntl  # Linux only; the module imports on any platform

            effect = rumble_effect(strong, weak, duration_s, self._effect_id)
            fcntl.ioctl(self._fd, EVIOCSFF, effect, True)  # the kernel writes the effect's id back
            self._effect_id = effect.id
            os.write(self._fd, play_event(self._effect_id))
            return True
        except OSError as error:
            self.error = f"rumble on {self.path}: {error.strerror or error}"
            logger.warning("gamepad_rumble_off", detail=self.error)
            self.close()
            return False

    def close(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None
            self._effect_id = -1


class JoystickGamepad(Gamepad):
    """A pad on the Linux joystick API, read from the event loop without blocking it.

    ``read()`` (the interface) waits for the next change; ``snapshot()``
    returns the latest reading at once, for a node that samples the pad at a
    rate. Changes of ``connected`` are never merged away: a consumer sees
    every disconnect even if it reads late.
    """

    def __init__(
        self,
        settings: GamepadSettings,
        *,
        mapping: PadMapping | None = None,
        clock: Callable[[], float] = time.monotonic,
        rumble_device: str | Path | None = None,
    ) -> None:
        self.settings = settings
        self.mapping = mapping if mapping is not None else MAPPINGS[settings.mapping]
        self.path = settings.device
        self._clock = clock
        self._rumble_device = rumble_device
        self.raw = RawPad()
        self.connected = False
        self.last_error: str | None = None
        self.events_read = 0
        self._fd: int | None = None
        self._buffer = b""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._retry: asyncio.TimerHandle | None = None
        self._pending: deque[GamepadState] = deque()
        self._changed = asyncio.Event()
        self._latest = GamepadState(0.0, 0.0, 0.0, frozenset(), False)
        self._rumble: Rumble | None = None
        self._closed = False
        self._reported_lost = False
        self.on_events: Callable[[list[JsEvent]], None] | None = None  # for ``avapp gamepad``

    # --- the interface ---

    async def read(self) -> GamepadState:
        self.start()
        while not self._pending:
            if self._closed:
                return GamepadState(self._clock(), 0.0, 0.0, frozenset(), False)
            self._changed.clear()
            await self._changed.wait()
        return self._pending.popleft()

    def close(self) -> None:
        """Release the device; a reader waiting in ``read`` gets a disconnected reading."""
        self._closed = True
        if self._retry is not None:
            self._retry.cancel()
            self._retry = None
        self._close_fd()
        self.connected = False
        self._latest = GamepadState(self._clock(), 0.0, 0.0, frozenset(), False)
        self._changed.set()

    # --- beyond the interface ---

    def start(self) -> None:
        """Open the device (or schedule the retries) on the running loop; idempotent."""
        if self._loop is not None or self._closed:
            return
        self._loop = asyncio.get_running_loop()
        self._try_open()

    def snapshot(self, now_s: float | None = None) -> GamepadState:
        """The latest reading (``connected=False`` before the first events and after a loss).

        ``now_s`` is accepted for the same call as the sim pad's; the reading keeps its own stamp.
        Called from the event loop, the first call opens the device.
        """
        if self._loop is None:
            with contextlib.suppress(RuntimeError):  # no running loop: nothing to read with yet
                self.start()
        return self._latest

    def rumble(self, strong: float, weak: float, duration_s: float) -> bool:
        """Rumble the pad; False where it cannot (no force feedback, no access, no pad)."""
        if not self.settings.rumble or not self.connected:
            return False
        if self._rumble is None:
            device = self._rumble_device or event_device_of(self.path)
            if device is None:
                return False
            self._rumble = Rumble(device)
        return self._rumble.play(strong, weak, duration_s)

    def _try_open(self) -> None:
        self._retry = None
        if self._closed:
            return
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError as error:
            hint = " (the user needs the 'input' group)" if error.errno == errno.EACCES else ""
            self._lost(f"cannot open {self.path}: {error.strerror}{hint}")
            return
        self._fd = fd
        self._buffer = b""
        self.raw = RawPad()
        assert self._loop is not None
        self._loop.add_reader(fd, self._on_readable)

    def _on_readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        chunks: list[bytes] = []
        lost: str | None = None
        while True:
            try:
                data = os.read(fd, 64 * JS_EVENT.size)
            except BlockingIOError:
                break
            except OSError as error:  # ENODEV: unplugged
                lost = f"{self.path}: {error.strerror}"
                break
            if not data:
                lost = f"{self.path}: closed"
                break
            chunks.append(data)
        if chunks:
            events, self._buffer = decode_events(self._buffer + b"".join(chunks))
            for event in events:
                self.raw.apply(event)
            self.events_read += len(events)
            if events:
                if not self.connected:
                    logger.info("gamepad_connected", device=self.path, mapping=self.mapping.name)
                self.connected = True
                self._reported_lost = False
                self.last_error = None
                self._push(self._decode())
                if self.on_events is not None:
                    self.on_events(events)
        if lost is not None:
            self._lost(lost)

    def _decode(self) -> GamepadState:
        return decode_pad(
            self.raw,
            self.mapping,
            deadzone=self.settings.deadzone,
            stamp_s=self._clock(),
            connected=self.connected,
        )

    def _lost(self, why: str) -> None:
        was_connected = self.connected
        self._close_fd()
        self.connected = False
        self.raw = RawPad()
        # Once per loss (and once at a start without the pad), not on every retry.
        if was_connected or not self._reported_lost:
            if was_connected:
                logger.warning("gamepad_lost", detail=why)
            self._reported_lost = True
            self._push(GamepadState(self._clock(), 0.0, 0.0, frozenset(), False))
        self.last_error = why
        if self._loop is not None and not self._closed:
            self._retry = self._loop.call_later(self.settings.reconnect_interval_s, self._try_open)

    def _close_fd(self) -> None:
        if self._fd is None:
            return
        if self._loop is not None:
            self._loop.remove_reader(self._fd)
        with contextlib.suppress(OSError):
            os.close(self._fd)
        self._fd = None
        self._buffer = b""
        if self._rumble is not None:
            self._rumble.close()
            self._rumble = None

    def _push(self, state: GamepadState) -> None:
        self._latest = state
        # Merge readings of the same connectedness (a slow reader gets the latest),
        # never a connect or disconnect.
        if self._pending and self._pending[-1].connected == state.connected:
            self._pending[-1] = state
        else:
            self._pending.append(state)
        self._changed.set()


def joystick_gamepad(settings: GamepadSettings, shared: object = None) -> JoystickGamepad:
    """The driver factory (``factory(section, shared)``, as in ``avapp.drivers.registry``)."""
    return JoystickGamepad(settings)


# --- the gamepad topic and the node that samples a pad onto it ---


@dataclass(frozen=True, slots=True)
class GamepadMessage:
    """The pad's reading as the app saw it: steer +1 = full left, throttle 0..1 drives, -1..0 brakes."""

    stamp_s: float
    steer: float
    throttle: float
    buttons: tuple[str, ...]
    connected: bool
    frame_id: str = ""

    @classmethod
    def of(cls, state: GamepadState, stamp_s: float) -> GamepadMessage:
        return cls(stamp_s, state.steer, state.throttle, tuple(sorted(state.buttons)), state.connected)


GAMEPAD = TopicSpec(
    "gamepad",
    GamepadMessage,
    50.0,
    "gamepad",
    "the driver's pad: sticks, triggers, buttons by action, connected",
)


class GamepadNode(Node):
    """Samples a pad at the topic's rate (a pad held still sends no events, the topic still shows it alive).

    ``snapshot`` is the pad's ``snapshot`` method (``JoystickGamepad`` and
    ``avapp.sim.gamepad.SimGamepad`` have one), called with ``now_s``.
    """

    name = "gamepad"
    outputs = (GAMEPAD,)
    declares = (GAMEPAD,)
    assert GAMEPAD.rate_hz is not None
    trigger = Rate(GAMEPAD.rate_hz)

    def __init__(self, snapshot: Callable[[float], GamepadState]) -> None:
        self._snapshot = snapshot

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        return {GAMEPAD: GamepadMessage.of(self._snapshot(now_s), now_s)}


# --- avapp gamepad: live axes and buttons, to build a mapping ---


def format_raw(raw: RawPad, mapping: PadMapping | None = None) -> str:
    """One line: every axis and button by number (with the mapping's names where it has them)."""

    def label(names: Sequence[str], number: int) -> str:
        return f"{number}:{names[number]}" if mapping is not None and number < len(names) else str(number)

    axes = " ".join(f"{label(mapping.axis_names if mapping else (), n)}={v:+6d}" for n, v in sorted(raw.axes.items()))
    pressed = [label(mapping.button_names if mapping else (), n) for n, v in sorted(raw.buttons.items()) if v]
    return f"axes {axes or '-'} | buttons {' '.join(pressed) or '-'}"


def format_events(events: Iterable[JsEvent]) -> list[str]:
    """One line per event, as joydev sent it."""
    lines = []
    for event in events:
        what = {JS_EVENT_AXIS: "axis", JS_EVENT_BUTTON: "button"}.get(event.kind, f"type {event.kind:#x}")
        init = " (init)" if event.is_init else ""
        lines.append(f"{event.time_ms:10d} ms  {what} {event.number:2d} = {event.value:+6d}{init}")
    return lines


def main(argv: Sequence[str]) -> int:
    """``avapp gamepad [--device PATH] [--mapping NAME] [--events N]``: print what the pad sends."""
    parser = argparse.ArgumentParser(prog="avapp gamepad", description="print a pad's live axes and buttons")
    parser.add_argument("--device", default=GamepadSettings().device, help="joystick device (default %(default)s)")
    parser.add_argument(
        "--mapping", choices=tuple(MAPPINGS), help="also show the decoded steer, throttle and actions of a mapping"
    )
    parser.add_argument("--events", type=int, default=0, metavar="N", help="stop after N events (default: Ctrl-C)")
    args = parser.parse_args(list(argv))
    settings = GamepadSettings(device=args.device, mapping=args.mapping or "xbox", rumble=False)
    mapping = MAPPINGS[args.mapping] if args.mapping else None

    async def run() -> None:
        pad = JoystickGamepad(settings, mapping=mapping or MAPPINGS["xbox"])
        seen = 0
        done = asyncio.Event()

        def show(events: list[JsEvent]) -> None:
            nonlocal seen
            for line in format_events(events):
                print(line)
            print("  " + format_raw(pad.raw, mapping))
            seen += len(events)
            if args.events and seen >= args.events:
                done.set()

        pad.on_events = show
        print(f"reading {settings.device}; move every stick and press every button (Ctrl-C ends)", flush=True)
        pad.start()
        reader = asyncio.ensure_future(_report_states(pad, decoded=mapping is not None))
        try:
            await done.wait()
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reader
            pad.close()

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(run())
    return 0


async def _report_states(pad: JoystickGamepad, *, decoded: bool) -> None:
    while True:
        state = await pad.read()
        if not state.connected:
            print(f"not connected: {pad.last_error or 'waiting'}", file=sys.stderr, flush=True)
        elif decoded:
            actions = " ".join(sorted(state.buttons)) or "-"
            print(f"  steer {state.steer:+.2f} throttle {state.throttle:+.2f} actions {actions}", flush=True)
