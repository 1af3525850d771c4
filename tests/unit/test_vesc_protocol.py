"""The VESC protocol codec: golden frames, pyvesc's bytes, and a decoder that survives any input."""

from __future__ import annotations

import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avapp.drivers.vesc.protocol import (
    MAX_PAYLOAD,
    VALUES_PAYLOAD_LEN,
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
    crc16_xmodem,
    frame,
    parse_command,
    request,
)

# The fact sheet's test frames (vesc-protocol.md, section 1).
FACT_SHEET_FRAMES = {
    "get_values": (request(CommandId.GET_VALUES), "02 01 04 40 84 03"),
    "alive": (frame(Alive().payload()), "02 01 1E F3 FF 03"),
    "fw_version": (request(CommandId.FW_VERSION), "02 01 00 00 00 03"),
    "duty 0.10": (frame(SetDuty(0.10).payload()), "02 05 05 00 00 27 10 AE 17 03"),
    "current 1.5 A": (frame(SetCurrent(1.5).payload()), "02 05 06 00 00 05 DC 38 81 03"),
    "brake 2.0 A": (frame(SetCurrentBrake(2.0).payload()), "02 05 07 00 00 07 D0 35 3E 03"),
    "rpm 3000": (frame(SetRpm(3000).payload()), "02 05 08 00 00 0B B8 F8 04 03"),
    "servo 0.0": (frame(SetServoPos(0.0).payload()), "02 03 0C 00 00 75 61 03"),
    "servo 0.5": (frame(SetServoPos(0.5).payload()), "02 03 0C 01 F4 E9 CB 03"),
    "servo 1.0": (frame(SetServoPos(1.0).payload()), "02 03 0C 03 E8 5C 14 03"),
}


@pytest.mark.parametrize("name", sorted(FACT_SHEET_FRAMES))
def test_the_fact_sheet_frames_are_reproduced(name: str) -> None:
    ours, expected = FACT_SHEET_FRAMES[name]
    assert ours == bytes.fromhex(expected)
    assert FrameDecoder().feed(ours) == [ours[2:-3]]


def test_crc_is_xmodem() -> None:
    assert crc16_xmodem(b"123456789") == 0x31C3
    assert crc16_xmodem(b"") == 0


# --- pyvesc, for what it has ----------------------------------------------------------------

pyvesc = pytest.importorskip("pyvesc", reason="pyvesc 1.0.5 is a dev tool (make installs it with --no-deps)")


@pytest.mark.parametrize(
    ("ours", "theirs"),
    [
        # pyvesc 1.0.5 takes the setters' values already scaled (duty x 100000, mA).
        (SetDuty(0.1), lambda: pyvesc.SetDutyCycle(10000)),
        (SetDuty(-0.95), lambda: pyvesc.SetDutyCycle(-95000)),
        (SetDuty(0.0), lambda: pyvesc.SetDutyCycle(0)),
        (SetCurrent(1.5), lambda: pyvesc.SetCurrent(1500)),
        (SetCurrent(-12.25), lambda: pyvesc.SetCurrent(-12250)),
        (SetCurrentBrake(2.0), lambda: pyvesc.SetCurrentBrake(2000)),
        (SetCurrentBrake(30.0), lambda: pyvesc.SetCurrentBrake(30000)),
        (SetRpm(3000), lambda: pyvesc.SetRPM(3000)),
        (SetRpm(-45000), lambda: pyvesc.SetRPM(-45000)),
    ],
)
def test_setter_bytes_equal_pyvesc(ours: SetDuty | SetCurrent | SetCurrentBrake | SetRpm, theirs: object) -> None:
    theirs_frame = pyvesc.encode(theirs())  # type: ignore[operator]
    assert frame(ours.payload()) == theirs_frame
    # and each side decodes the other's frame
    payload, consumed = pyvesc.decode(frame(ours.payload()))
    assert consumed == len(theirs_frame) and payload is not None
    assert FrameDecoder().feed(theirs_frame) == [ours.payload()]
    assert parse_command(ours.payload()) == type(ours).parse(ours.payload())


def test_requests_equal_pyvesc() -> None:
    assert request(CommandId.GET_VALUES) == pyvesc.encode_request(pyvesc.GetValues)


@pytest.mark.parametrize("size", [1, 5, 255, 256, 300, MAX_PAYLOAD])
def test_framing_equals_pyvesc_short_and_long(size: int) -> None:
    payload = bytes(random.Random(size).randrange(256) for _ in range(size))
    ours = frame(payload)
    assert ours == pyvesc.packet.codec.frame(payload)
    assert ours[0] == (0x02 if size <= 255 else 0x03)
    assert FrameDecoder().feed(ours) == [payload]


def test_pyvesc_misreads_the_current_get_values_layout() -> None:
    """The fact sheet's warning, checked: pyvesc 1.0.5 decodes an older layout."""
    values = Values(temp_fet_c=41.5, temp_motor_c=55.2, erpm=12000, input_voltage_v=11.7, tachometer=-42)
    message, _ = pyvesc.decode(frame(values.payload()))
    assert message.temp_mos1 == pytest.approx(41.5) and message.temp_mos2 == pytest.approx(55.2)
    assert message.rpm != 12000  # misaligned from its third field on
    assert Values.parse(values.payload()) == values


# --- our messages ---------------------------------------------------------------------------


def test_values_layout_is_the_firmware_one() -> None:
    values = Values(
        temp_fet_c=35.2,
        temp_motor_c=-4.1,
        motor_current_a=12.34,
        input_current_a=-1.5,
        id_current_a=0.01,
        iq_current_a=12.3,
        duty=-0.512,
        erpm=-23456,
        input_voltage_v=11.6,
        drawn_ah=0.1234,
        charged_ah=0.0012,
        drawn_wh=1.5,
        charged_wh=0.01,
        tachometer=-123456,
        tachometer_abs=7654321,
        fault_code=5,
        pid_pos_deg=123.456789,
        controller_id=7,
        temp_fet1_c=35.0,
        temp_fet2_c=36.0,
        temp_fet3_c=0.0,
        vd_v=-0.5,
        vq_v=9.876,
        status=0x01,
    )
    payload = values.payload()
    assert len(payload) == VALUES_PAYLOAD_LEN == 74
    # Byte offsets of the fact sheet, section 3.
    assert payload[0] == 4
    assert struct.unpack_from(">h", payload, 1)[0] == 352
    assert struct.unpack_from(">h", payload, 3)[0] == -41
    assert struct.unpack_from(">i", payload, 5)[0] == 1234
    assert struct.unpack_from(">h", payload, 21)[0] == -512
    assert struct.unpack_from(">i", payload, 23)[0] == -23456
    assert struct.unpack_from(">h", payload, 27)[0] == 116
    assert struct.unpack_from(">i", payload, 45)[0] == -123456
    assert payload[53] == 5
    assert struct.unpack_from(">i", payload, 54)[0] == 123456789
    assert payload[58] == 7
    assert struct.unpack_from(">hhh", payload, 59) == (350, 360, 0)
    assert struct.unpack_from(">i", payload, 69)[0] == 9876
    assert payload[73] == 0x01
    parsed = Values.parse(payload)
    assert parsed == values and parsed.timed_out
    # Trailing bytes (a later firmware) are ignored; a short reply is refused.
    assert Values.parse(payload + b"\x00\x01") == values
    assert Values.parse(payload[:-1]) is None
    assert Values.parse(b"\x05" + payload[1:]) is None


def test_firmware_version_reply() -> None:
    version = FirmwareVersion(6, 5, "60", bytes(range(12)), test_version=0)
    payload = version.payload()
    assert payload[:3] == bytes((0, 6, 5)) and payload[3:6] == b"60\0"
    assert FirmwareVersion.parse(payload) == version
    assert str(version) == "6.05 (60)"
    # The two bytes after the id are major and minor (pyvesc's GitHub code reads them one off).
    assert FirmwareVersion.parse(bytes((0, 5, 3)) + b"410\0") == FirmwareVersion(5, 3, "410")
    assert FirmwareVersion.parse(bytes((0, 5))) is None
    assert FirmwareVersion.parse(bytes((4, 5, 3))) is None


def test_commands_round_trip_and_malformed_ones_are_refused() -> None:
    for command in (SetDuty(0.25), SetCurrent(-3.5), SetCurrentBrake(4.0), SetRpm(-1000), SetServoPos(0.75), Alive()):
        assert parse_command(command.payload()) == command
    assert parse_command(b"") is None
    assert parse_command(bytes((5, 0, 0))) is None  # SET_DUTY cut short
    assert parse_command(bytes((12, 0, 0, 0))) is None  # servo with a byte too many
    assert parse_command(bytes((99,))) is None
    assert SetServoPos(1.7).payload() == SetServoPos(1.0).payload()  # clamped as the firmware does
    assert SetDuty(0.29).payload()[1:] == struct.pack(">i", 29000)  # rounded, not truncated to 28999
    with pytest.raises(ValueError, match="not a finite"):
        SetDuty(float("nan")).payload()
    with pytest.raises(ValueError, match="payload"):
        frame(b"")


# --- the decoder on bad input ---------------------------------------------------------------


def test_decoder_resynchronises_after_bad_crc_truncation_and_wrong_lengths() -> None:
    good = frame(SetDuty(0.1).payload())
    bad_crc = bytearray(good)
    bad_crc[-2] ^= 0xFF
    wrong_end = bytearray(good)
    wrong_end[-1] = 0x00
    stream = (
        b"\xff\x00garbage"
        + bytes(bad_crc)
        + good[:5]  # truncated
        + bytes((0x02, 0x00))  # zero-length short packet
        + bytes((0x03, 0x00, 0x10))  # long packet announcing 16 bytes
        + bytes(wrong_end)
        + good
        + frame(Alive().payload())
    )
    decoder = FrameDecoder()
    assert decoder.feed(stream) == [good[2:-3], bytes((30,))]
    assert decoder.bad_packets > 0 and decoder.buffered == 0


def test_decoder_takes_bytes_one_at_a_time() -> None:
    stream = frame(SetRpm(123).payload()) + frame(bytes(300)) + frame(SetServoPos(0.5).payload())
    decoder = FrameDecoder()
    out = [payload for byte in stream for payload in decoder.feed(bytes((byte,)))]
    assert out == [SetRpm(123).payload(), bytes(300), SetServoPos(0.5).payload()]


def test_a_stray_start_byte_announcing_a_long_packet_times_out() -> None:
    good = frame(Alive().payload())
    decoder = FrameDecoder(partial_timeout_s=0.1)
    # 0x03 0x01 0xF0 announces 496 bytes: the good frame waits behind it ...
    assert decoder.feed(bytes((0x03, 0x01, 0xF0)) + good, now_s=0.0) == []
    assert decoder.feed(b"", now_s=0.05) == []
    # ... until the stray packet is given up on.
    assert decoder.feed(b"", now_s=0.1) == [bytes((30,))]


def test_100k_random_inputs_never_raise_out_of_the_decoder() -> None:
    """100 000 seeded random chunks: garbage, bit-flipped and cut frames, all through one decoder."""
    rng = random.Random(20261215)
    decoder = FrameDecoder()
    templates = [frame(SetDuty(0.3).payload()), frame(Values(erpm=100).payload()), frame(bytes(260))]
    decoded = 0
    for i in range(100_000):
        kind = rng.randrange(4)
        if kind == 0:
            chunk = rng.randbytes(rng.randrange(1, 64))
        elif kind == 1:  # a frame with one byte flipped
            flipped = bytearray(rng.choice(templates))
            flipped[rng.randrange(len(flipped))] ^= 1 << rng.randrange(8)
            chunk = bytes(flipped)
        elif kind == 2:  # a frame cut short
            whole = rng.choice(templates)
            chunk = whole[: rng.randrange(1, len(whole))]
        else:  # mostly start bytes and lengths
            chunk = bytes(rng.choice((0x02, 0x03, 0x00, 0xFF, 0x01)) for _ in range(rng.randrange(1, 8)))
        payloads = decoder.feed(chunk, now_s=i * 0.001)
        decoded += len(payloads)
        assert decoder.buffered <= 3 * MAX_PAYLOAD
    # After all of it, a good frame still comes through.
    decoder.feed(b"", now_s=1e9)
    assert decoder.feed(frame(Alive().payload()), now_s=1e9)[-1:] == [bytes((30,))]
    assert decoded > 0


@settings(max_examples=300, deadline=None, derandomize=True)
@given(garbage=st.binary(max_size=600), cut=st.integers(min_value=0, max_value=12))
def test_any_garbage_then_a_good_frame_decodes_that_frame(garbage: bytes, cut: int) -> None:
    good = frame(SetCurrentBrake(2.0).payload())
    decoder = FrameDecoder(partial_timeout_s=0.1)
    decoder.feed(garbage + good[:cut], now_s=0.0)
    out = decoder.feed(good, now_s=0.0) + decoder.feed(b"", now_s=1.0) + decoder.feed(b"", now_s=2.0)
    assert good[2:-3] in out


@settings(max_examples=300, deadline=None, derandomize=True)
@given(data=st.binary(max_size=2000))
def test_random_bytes_never_raise_out_of_any_parser(data: bytes) -> None:
    for payload in [*FrameDecoder().feed(data), data]:
        parse_command(payload)
        Values.parse(payload)
        FirmwareVersion.parse(payload)
