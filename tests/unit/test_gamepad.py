"""The joystick driver on byte streams of real ``struct js_event``s, written through a FIFO or a pty.

The streams are what joydev writes: 8-byte events in the machine's byte
order, and on open the INIT burst (every button, then every axis, flagged
``JS_EVENT_INIT``) with the pad's state at that moment.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import errno
import os
import pty
import shutil
import struct
import subprocess
import sys
import tty
from collections.abc import Awaitable, Iterator
from pathlib import Path
from typing import TypeVar

import pytest
from hypothesis import given
from hypothesis import strategies as st

from avapp.config import Config, load_config
from avapp.drivers.base import GamepadState
from avapp.drivers.gamepad import (
    EV_FF,
    EVIOCRMFF,
    EVIOCSFF,
    FF_RUMBLE,
    GAMEPAD,
    INPUT_EVENT,
    JS_EVENT_AXIS,
    JS_EVENT_BUTTON,
    JS_EVENT_INIT,
    MAPPINGS,
    FfEffect,
    GamepadMessage,
    GamepadNode,
    GamepadSettings,
    JoystickGamepad,
    JsEvent,
    RawPad,
    Rumble,
    decode_events,
    decode_pad,
    format_raw,
    play_event,
    rumble_effect,
)
from avapp.errors import ConfigError
from avapp.safety.modes import ACTIONS

T = TypeVar("T")
REST = -32767  # joydev's value of a released trigger
FULL = 32767


def js(time_ms: int, value: int, type_: int, number: int) -> bytes:
    """One event exactly as the kernel writes it (linux/joystick.h, native byte order)."""
    return struct.pack("=IhBB", time_ms, value, type_, number)


def init_burst(buttons: list[int], axes: list[int], time_ms: int = 4_000_123) -> bytes:
    """joydev's startup events: every button, then every axis, with JS_EVENT_INIT."""
    out = [js(time_ms, v, JS_EVENT_BUTTON | JS_EVENT_INIT, n) for n, v in enumerate(buttons)]
    out += [js(time_ms, v, JS_EVENT_AXIS | JS_EVENT_INIT, n) for n, v in enumerate(axes)]
    return b"".join(out)


# An Xbox 360 pad at rest as xpad reports it: 11 buttons, 8 axes, the sticks a little off centre.
XPAD_AT_REST = init_burst([0] * 11, [-1203, 844, REST, 312, -95, REST, 0, 0])
# A DualShock 4 / DualSense at rest (hid-playstation): 13 buttons, 8 axes.
PS_AT_REST = init_burst([0] * 13, [129, -129, REST, 0, 257, REST, 0, 0])


def run(coro: Awaitable[T], timeout_s: float = 5.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


# --- the wire format ---


def test_js_event_bytes_are_the_kernels() -> None:
    event = JsEvent(1000, -32767, JS_EVENT_AXIS | JS_EVENT_INIT, 2)
    assert len(bytes(event)) == 8
    if sys.byteorder == "little":  # x86-64 and the Jetson's aarch64
        assert bytes(event) == b"\xe8\x03\x00\x00\x01\x80\x82\x02"
    assert JsEvent.parse(bytes(event)) == event
    assert event.is_init and event.kind == JS_EVENT_AXIS


def test_decode_keeps_a_cut_event_for_the_next_read() -> None:
    stream = js(1, 1, JS_EVENT_BUTTON, 3) + js(2, -5, JS_EVENT_AXIS, 1)
    events, rest = decode_events(stream[:11])
    assert events == [JsEvent(1, 1, JS_EVENT_BUTTON, 3)] and rest == stream[8:11]
    events, rest = decode_events(rest + stream[11:])
    assert events == [JsEvent(2, -5, JS_EVENT_AXIS, 1)] and rest == b""


@given(
    st.lists(
        st.tuples(
            st.integers(0, 2**32 - 1),
            st.integers(-32768, 32767),
            st.sampled_from([1, 2, 0x81, 0x82]),
            st.integers(0, 255),
        ),
        max_size=40,
    ),
    st.integers(0, 7),
)
def test_any_stream_decodes_to_the_events_written(fields: list[tuple[int, int, int, int]], cut: int) -> None:
    stream = b"".join(js(*f) for f in fields) + b"\x00" * cut
    events, rest = decode_events(stream)
    assert [(e.time_ms, e.value, e.type, e.number) for e in events] == fields
    assert len(rest) == cut


def test_unknown_event_types_are_ignored_and_the_stream_stays_aligned() -> None:
    raw = RawPad()
    events, _ = decode_events(js(0, 77, 0x04, 0) + js(0, 1, JS_EVENT_BUTTON, 7))
    for event in events:
        raw.apply(event)
    assert raw.axes == {} and raw.buttons == {7: 1}


# --- mappings: the kernel drivers' numbers ---

# Independently written from xpad.c and hid-playstation.c key and ABS codes through joydev's numbering.
BUTTON_NUMBERS = {
    "xbox": {"arm": 7, "disarm": 6, "estop": 1, "reset": 8, "deadman": 5, "manual": 2, "assist": 3, "auto": 0},
    "f710": {"arm": 7, "disarm": 6, "estop": 1, "reset": 8, "deadman": 5, "manual": 2, "assist": 3, "auto": 0},
    "dualshock4": {"arm": 9, "disarm": 8, "estop": 1, "reset": 10, "deadman": 5, "manual": 3, "assist": 2, "auto": 0},
    "dualsense": {"arm": 9, "disarm": 8, "estop": 1, "reset": 10, "deadman": 5, "manual": 3, "assist": 2, "auto": 0},
}
BUTTON_LABELS = {
    "xbox": {7: "Start", 6: "Back", 1: "B", 8: "Xbox", 5: "RB", 2: "X", 3: "Y", 0: "A", 4: "LB"},
    "dualshock4": {9: "options", 8: "share/create", 1: "circle", 10: "PS", 5: "R1", 3: "square", 2: "triangle"},
}


def _raw(burst: bytes, *more: bytes) -> RawPad:
    raw = RawPad()
    events, rest = decode_events(burst + b"".join(more))
    assert rest == b""
    for event in events:
        raw.apply(event)
    return raw


@pytest.mark.parametrize("name", sorted(MAPPINGS))
def test_each_pad_decodes_sticks_triggers_and_buttons(name: str) -> None:
    mapping = MAPPINGS[name]
    burst = XPAD_AT_REST if name in ("xbox", "f710") else PS_AT_REST

    def state(*events: bytes) -> GamepadState:
        return decode_pad(_raw(burst, *events), mapping, deadzone=0.08, stamp_s=1.0)

    at_rest = state()
    assert (at_rest.steer, at_rest.throttle, at_rest.buttons, at_rest.connected) == (0.0, 0.0, frozenset(), True)
    # Left stick x is axis 0 on every pad; right is positive there, steer +1 is full left.
    assert state(js(1, FULL, JS_EVENT_AXIS, 0)).steer == -1.0
    assert state(js(1, -32768, JS_EVENT_AXIS, 0)).steer == 1.0
    assert state(js(1, 16384, JS_EVENT_AXIS, 0)).steer == pytest.approx(-(16384 / 32767 - 0.08) / 0.92)
    # Right trigger (axis 5: ABS_RZ) drives, left trigger (axis 2: ABS_Z) brakes, the brake wins.
    assert state(js(1, FULL, JS_EVENT_AXIS, 5)).throttle == 1.0
    assert state(js(1, 0, JS_EVENT_AXIS, 5)).throttle == pytest.approx(0.5, abs=1e-4)
    assert state(js(1, FULL, JS_EVENT_AXIS, 2)).throttle == -1.0
    assert state(js(1, FULL, JS_EVENT_AXIS, 5), js(2, FULL, JS_EVENT_AXIS, 2)).throttle == -1.0
    # Right stick and d-pad drive nothing.
    assert state(js(1, FULL, JS_EVENT_AXIS, 3), js(1, 1, JS_EVENT_AXIS, 6)).steer == 0.0
    for action, number in BUTTON_NUMBERS[name].items():
        assert state(js(5, 1, JS_EVENT_BUTTON, number)).buttons == {action}, (name, action)
        assert state(js(5, 1, JS_EVENT_BUTTON, number), js(6, 0, JS_EVENT_BUTTON, number)).buttons == set()
    for number, label in BUTTON_LABELS.get(name, {}).items():
        assert mapping.button_names[number] == label


def test_every_mapping_binds_every_action_to_its_own_button() -> None:
    for name, mapping in MAPPINGS.items():
        actions = [action for action, _ in mapping.buttons]
        numbers = [number for _, number in mapping.buttons]
        assert sorted(actions) == sorted(ACTIONS), name
        assert len(set(numbers)) == len(numbers) and max(numbers) < len(mapping.button_names), name
        assert len({mapping.steer_axis, mapping.throttle_axis, mapping.brake_axis}) == 3, name
        assert mapping.button("arm") is not None and mapping.button("jump") is None


@given(
    st.sampled_from(sorted(MAPPINGS)),
    st.lists(st.tuples(st.integers(-32768, 32767), st.integers(0, 255), st.integers(0, 20)), max_size=60),
    st.floats(0.0, 0.49),
)
def test_any_event_stream_decodes_within_range(name: str, events: list[tuple[int, int, int]], deadzone: float) -> None:
    raw = RawPad()
    for value, type_, number in events:
        raw.apply(JsEvent(0, value, type_, number))
    state = decode_pad(raw, MAPPINGS[name], deadzone=deadzone, stamp_s=0.0)
    assert -1.0 <= state.steer <= 1.0 and -1.0 <= state.throttle <= 1.0
    assert state.buttons <= set(ACTIONS)


def test_a_trigger_counts_only_once_seen_at_rest() -> None:
    # A driver that reports an untouched trigger as 0 (half way) must not read as half throttle.
    raw = _raw(init_burst([0] * 11, [0, 0, 0, 0, 0, 0, 0, 0]))
    assert decode_pad(raw, MAPPINGS["xbox"], deadzone=0.08, stamp_s=0.0).throttle == 0.0
    raw.apply(JsEvent(1, REST, JS_EVENT_AXIS, 5))
    raw.apply(JsEvent(2, FULL, JS_EVENT_AXIS, 5))
    assert decode_pad(raw, MAPPINGS["xbox"], deadzone=0.08, stamp_s=0.0).throttle == 1.0


def test_format_raw_names_the_numbers() -> None:
    raw = _raw(XPAD_AT_REST, js(1, 1, JS_EVENT_BUTTON, 7))
    line = format_raw(raw, MAPPINGS["xbox"])
    assert "2:LT=-32767" in line and "buttons 7:Start" in line
    assert "buttons 7" in format_raw(raw)


# --- the driver on a FIFO and on a pty ---


def _settings(path: Path) -> GamepadSettings:
    return GamepadSettings(device=str(path), reconnect_interval_s=0.02)


async def _open_writer(path: Path, timeout_s: float = 3.0) -> int:
    """Open the writing end once the driver has the FIFO open (ENXIO until then)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        try:
            return os.open(path, os.O_WRONLY | os.O_NONBLOCK)
        except OSError as error:
            if error.errno != errno.ENXIO or loop.time() > deadline:
                raise
        await asyncio.sleep(0.005)


async def _read_until(pad: JoystickGamepad, done: object) -> GamepadState:
    while True:
        state = await asyncio.wait_for(pad.read(), 3.0)
        if callable(done) and done(state):
            return state


def test_fifo_stream_init_burst_live_events_disconnect_and_reconnect(tmp_path: Path) -> None:
    path = tmp_path / "js0"
    os.mkfifo(path)
    ticks = 0

    async def ticker() -> None:
        nonlocal ticks
        while True:
            await asyncio.sleep(0.001)
            ticks += 1

    async def scenario() -> None:
        pad = JoystickGamepad(_settings(path), clock=lambda: 12.5)
        pad.start()
        ticking = asyncio.ensure_future(ticker())
        writer = await _open_writer(path)
        # A pad that is silent does not hold the loop: the ticker runs while read() waits.
        pending = asyncio.ensure_future(pad.read())
        await asyncio.sleep(0.05)
        assert not pending.done() and ticks > 5
        # Opened with the arm button held and the right trigger half pressed: the INIT burst says so.
        os.write(writer, init_burst([0] * 7 + [1] + [0] * 3, [-1203, 844, REST, 312, -95, 0, 0, 0]))
        first = await asyncio.wait_for(pending, 3.0)
        assert first.connected and first.buttons == {"arm"} and first.stamp_s == 12.5
        assert first.throttle == 0.0  # the trigger was never seen at rest
        assert pad.events_read == 19 and pad.snapshot() == first
        # Live events, one of them split across two writes.
        live = js(4_000_200, REST, JS_EVENT_AXIS, 5) + js(4_000_210, FULL, JS_EVENT_AXIS, 5)
        live += js(4_000_220, 0, JS_EVENT_BUTTON, 7) + js(4_000_230, FULL, JS_EVENT_AXIS, 0)
        os.write(writer, live[:13])
        await asyncio.sleep(0.02)
        os.write(writer, live[13:])
        state = await _read_until(pad, lambda s: s.steer == -1.0)
        assert state.throttle == 1.0 and state.buttons == frozenset() and state.connected
        # The writer goes away (the pad is unplugged): a reading with connected=False.
        os.close(writer)
        lost = await _read_until(pad, lambda s: not s.connected)
        assert (lost.steer, lost.throttle, lost.buttons) == (0.0, 0.0, frozenset())
        assert pad.snapshot().connected is False and "closed" in (pad.last_error or "")
        # It comes back: the driver has reopened the device and resumes from the new INIT burst.
        writer = await _open_writer(path)
        os.write(writer, XPAD_AT_REST)
        back = await _read_until(pad, lambda s: s.connected)
        assert (back.steer, back.throttle, back.buttons) == (0.0, 0.0, frozenset())
        os.write(writer, js(4_100_000, 1, JS_EVENT_BUTTON, 1))
        assert (await _read_until(pad, lambda s: bool(s.buttons))).buttons == {"estop"}
        os.close(writer)
        pad.close()
        ticking.cancel()

    run(scenario(), 10.0)


def test_a_disconnect_is_never_merged_away_for_a_late_reader(tmp_path: Path) -> None:
    path = tmp_path / "js0"
    os.mkfifo(path)

    async def scenario() -> list[bool]:
        pad = JoystickGamepad(_settings(path))
        pad.start()
        writer = await _open_writer(path)
        os.write(writer, XPAD_AT_REST)
        await asyncio.sleep(0.05)
        os.close(writer)
        await asyncio.sleep(0.05)
        writer = await _open_writer(path)
        os.write(writer, XPAD_AT_REST)
        await asyncio.sleep(0.05)
        # Nothing was read so far: the reader still gets connected, lost, connected.
        seen = [(await asyncio.wait_for(pad.read(), 1.0)).connected for _ in range(3)]
        os.close(writer)
        pad.close()
        return seen

    assert run(scenario()) == [True, False, True]


@contextlib.contextmanager
def _pty_pad(link: Path) -> Iterator[int]:
    """A pty in raw mode with ``link`` pointing at its slave, like a /dev/input/by-id link; yields the master."""
    master, slave = pty.openpty()
    tty.setraw(slave)
    with contextlib.suppress(FileNotFoundError):
        link.unlink()
    link.symlink_to(os.ttyname(slave))
    os.close(slave)
    try:
        yield master
    finally:
        with contextlib.suppress(OSError):
            os.close(master)


def test_pty_stream_hangup_is_a_fault_and_a_new_device_is_picked_up(tmp_path: Path) -> None:
    link = tmp_path / "usb-pad-joystick"

    async def scenario() -> None:
        pad = JoystickGamepad(_settings(link), mapping=MAPPINGS["dualsense"])
        with _pty_pad(link) as master:
            pad.start()
            await asyncio.sleep(0.02)
            os.write(master, PS_AT_REST + js(4_000_500, 1, JS_EVENT_BUTTON, 9))
            state = await _read_until(pad, lambda s: bool(s.buttons))
            assert state.buttons == {"arm"} and state.connected
        # The master closed: the slave hangs up (EIO or end of file), a fault.
        lost = await _read_until(pad, lambda s: not s.connected)
        assert not lost.connected
        with _pty_pad(link) as master:
            for _ in range(100):  # until the driver has reopened the link
                await asyncio.sleep(0.02)
                if pad._fd is not None:
                    break
            os.write(master, PS_AT_REST + js(4_000_900, FULL, JS_EVENT_AXIS, 5))
            back = await _read_until(pad, lambda s: s.connected and s.throttle == 1.0)
            assert back.buttons == frozenset()
        pad.close()

    run(scenario(), 10.0)


def test_a_missing_device_reads_as_disconnected_and_is_looked_for_again(tmp_path: Path) -> None:
    path = tmp_path / "js7"

    async def scenario() -> None:
        pad = JoystickGamepad(_settings(path))
        first = await asyncio.wait_for(pad.read(), 1.0)
        assert not first.connected and "cannot open" in (pad.last_error or "")
        await asyncio.sleep(0.1)  # several retries: still one reading, not one per retry
        assert not pad._pending
        os.mkfifo(path)
        writer = await _open_writer(path)
        os.write(writer, XPAD_AT_REST)
        assert (await asyncio.wait_for(pad.read(), 2.0)).connected
        os.close(writer)
        pad.close()

    run(scenario())


def test_close_stops_the_retries_and_releases_the_device(tmp_path: Path) -> None:
    path = tmp_path / "js0"
    os.mkfifo(path)

    async def scenario() -> None:
        pad = JoystickGamepad(_settings(path))
        assert pad.snapshot().connected is False and pad._fd is not None  # opened from the loop
        waiting = asyncio.ensure_future(pad.read())
        await asyncio.sleep(0.01)
        pad.close()
        assert pad._fd is None
        assert (await asyncio.wait_for(waiting, 1.0)).connected is False
        assert (await asyncio.wait_for(pad.read(), 1.0)).connected is False
        await asyncio.sleep(0.05)
        assert pad._fd is None and pad._retry is None

    run(scenario())


# --- the gamepad topic ---


def test_node_samples_the_pad_onto_the_gamepad_topic() -> None:
    state = GamepadState(3.0, 0.25, -0.5, frozenset({"deadman", "arm"}), True)
    node = GamepadNode(lambda now_s: state)
    out = node.step(None, 4.0)  # type: ignore[arg-type]  # the node reads no topic
    assert out == {GAMEPAD: GamepadMessage(4.0, 0.25, -0.5, ("arm", "deadman"), True)}
    assert GAMEPAD.max_age_s == pytest.approx(0.1)


# --- rumble (force feedback) ---


def test_ff_structs_match_the_kernel_headers(tmp_path: Path) -> None:
    if ctypes.sizeof(ctypes.c_void_p) == 8:  # LP64: x86-64 and aarch64 (linux/input.h)
        assert ctypes.sizeof(FfEffect) == 48 and EVIOCSFF == 0x40304580
        assert EVIOCRMFF == 0x40044581 and INPUT_EVENT.size == 24
    compiler = shutil.which("cc")
    if compiler is None or not Path("/usr/include/linux/input.h").exists():
        pytest.skip("no C compiler or kernel headers to compare with")
    source = tmp_path / "ff.c"
    source.write_text(
        "#include <stdio.h>\n#include <stddef.h>\n#include <linux/input.h>\n"
        'int main(void) { printf("%zu %lu %lu %zu %zu\\n", sizeof(struct ff_effect), (unsigned long)EVIOCSFF,'
        " (unsigned long)EVIOCRMFF, sizeof(struct input_event), offsetof(struct ff_effect, u)); return 0; }\n"
    )
    subprocess.run([compiler, str(source), "-o", str(tmp_path / "ff")], check=True, capture_output=True)
    out = subprocess.run([str(tmp_path / "ff")], check=True, capture_output=True, text=True).stdout.split()
    expected = [ctypes.sizeof(FfEffect), EVIOCSFF, EVIOCRMFF, INPUT_EVENT.size, FfEffect.u.offset]
    assert [int(x) for x in out] == expected


def test_rumble_effect_and_play_event() -> None:
    effect = rumble_effect(1.0, 0.5, 0.25)
    assert (effect.type, effect.id, effect.replay.length) == (FF_RUMBLE, -1, 250)
    assert (effect.u.rumble.strong_magnitude, effect.u.rumble.weak_magnitude) == (0xFFFF, 0x7FFF)
    clipped = rumble_effect(float("nan"), -3.0, 1e9)
    assert (clipped.u.rumble.strong_magnitude, clipped.u.rumble.weak_magnitude, clipped.replay.length) == (
        0,
        0,
        65535,
    )
    _, _, type_, code, value = INPUT_EVENT.unpack(play_event(3))
    assert (type_, code, value) == (EV_FF, 3, 1)


def test_rumble_without_force_feedback_turns_itself_off(tmp_path: Path) -> None:
    not_evdev = tmp_path / "event0"
    not_evdev.write_bytes(b"")
    rumble = Rumble(not_evdev)
    assert rumble.play(1.0, 1.0, 0.2) is False  # the ioctl fails: ENOTTY
    assert rumble.error is not None and "event0" in rumble.error
    assert rumble.play(1.0, 1.0, 0.2) is False
    assert Rumble(tmp_path / "missing").play(1.0, 1.0, 0.2) is False


def test_pad_rumble_needs_a_connected_pad_and_the_setting(tmp_path: Path) -> None:
    pad = JoystickGamepad(_settings(tmp_path / "js0"), rumble_device=tmp_path / "event0")
    assert pad.rumble(1.0, 1.0, 0.1) is False  # not connected
    off = JoystickGamepad(GamepadSettings(device=str(tmp_path / "js0"), rumble=False))
    off.connected = True
    assert off.rumble(1.0, 1.0, 0.1) is False


# --- config and the subcommand ---


def test_config_section_and_its_checks() -> None:
    assert Config().gamepad == GamepadSettings()
    config = load_config(overrides=["gamepad.mapping=dualsense", "gamepad.modes.takeover_threshold=0.3"])
    assert config.gamepad.mapping == "dualsense" and config.gamepad.modes.takeover_threshold == 0.3
    with pytest.raises(ConfigError, match=r"gamepad\.mapping"):
        load_config(overrides=["gamepad.mapping=joycon"])
    with pytest.raises(ConfigError, match="deadzone"):
        load_config(overrides=["gamepad.deadzone=0.7"])


def test_avapp_gamepad_prints_live_axes_and_buttons(tmp_path: Path) -> None:
    path = tmp_path / "js0"
    os.mkfifo(path)
    burst = XPAD_AT_REST + js(4_000_200, 1, JS_EVENT_BUTTON, 7)
    count = len(burst) // 8
    process = subprocess.Popen(
        [sys.executable, "-m", "avapp", "gamepad", "--device", str(path), "--mapping", "xbox", "--events", str(count)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )

    async def feed() -> None:
        writer = await _open_writer(path, timeout_s=20.0)
        os.write(writer, burst)
        os.close(writer)

    try:
        run(feed(), 25.0)
        out, err = process.communicate(timeout=20.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, err
    assert "axis  5 = -32767 (init)" in out and "button  7 =     +1" in out
    assert "buttons 7:Start" in out and "actions arm" in out
