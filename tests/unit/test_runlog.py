"""The run log (MCAP): round trips, schemas, files cut short, flushing, errors."""

from __future__ import annotations

import base64
import dataclasses
import enum
import json
import math
import os
import select
import signal
import struct
import subprocess
import sys
import types
import typing
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NewType

import pytest
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, MessageIndex
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

import avapp
from avapp import messages, runlog
from avapp.errors import AvappError
from avapp.messages import (
    ActuatorCommand,
    Cone,
    ConeDetections,
    ControlCommand,
    GateState,
    MotorTelemetry,
    VehicleState,
)
from avapp.runlog import (
    CHUNK_SIZE_BYTES,
    LoggedMessage,
    RunLogError,
    RunLogWriter,
    json_schema,
    read_messages,
    read_metadata,
    topic_counts,
)

REPO = Path(__file__).resolve().parents[2]

# --- test-local message types (outside avapp: read back with types=...) ---------------------


@dataclass(frozen=True, slots=True)
class Image:
    """A camera frame as later topics will carry it: numpy pixels as bytes."""

    stamp_s: float
    format: str
    width: int
    height: int
    data: bytes


class Level(enum.IntEnum):
    LOW = 1
    HIGH = 2


Meters = NewType("Meters", float)


@dataclass(frozen=True, slots=True)
class Everything:
    """Every supported field shape that avapp.messages does not use today."""

    pair: tuple[float, float]
    maybe_cone: Cone | None
    maybe_x: float | None
    level: Level
    distance: Meters
    blobs: bytes = b""
    names: tuple[str, ...] = ()
    optional_text: typing.Optional[str] = None  # noqa: UP045 (the typing spelling is supported too)


@dataclass(frozen=True, slots=True)
class Leaf:
    xs: tuple[float, ...]
    maybe: Cone | None = None


@dataclass(frozen=True, slots=True)
class Branch:
    leaves: tuple[Leaf, ...]
    first: Leaf | None
    pair: tuple[float, float]
    direct: Cone


@dataclass(frozen=True, slots=True)
class Tree:
    """Arrays of objects that hold arrays and optional objects, three levels deep."""

    stamp_s: float
    branches: tuple[Branch, ...]
    maybe_branch: Branch | None
    labels: tuple[str, ...]
    levels: tuple[Level, ...]
    counts: tuple[int, ...]
    flags: tuple[bool, ...]
    maybe_cones: tuple[Cone | None, ...]
    maybe_count: int | None = None


@dataclass(frozen=True)
class ListField:
    xs: list[float]


@dataclass(frozen=True)
class DictField:
    d: dict[str, float]


@dataclass(frozen=True)
class AnyField:
    a: Any


@dataclass(frozen=True)
class UnionField:
    v: int | str


@dataclass(frozen=True)
class MixedTuple:
    t: tuple[int, str]


@dataclass(frozen=True)
class NestedArrays:
    t: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class BytesArray:
    t: tuple[bytes, ...]


@dataclass(frozen=True)
class ObjectField:
    o: object


@dataclass(frozen=True)
class BareTuple:
    t: tuple  # type: ignore[type-arg]


@dataclass(frozen=True)
class SelfRef:
    child: SelfRef | None


class Mixed(enum.Enum):
    ONE = 1
    A = "a"


@dataclass(frozen=True)
class MixedEnumField:
    e: Mixed


@dataclass(frozen=True)
class BadNested:
    inner: ListField


Unresolved = dataclasses.make_dataclass("Unresolved", [("x", "NoSuchName")])

UNSUPPORTED: list[type] = [
    ListField,
    DictField,
    AnyField,
    UnionField,
    MixedTuple,
    NestedArrays,
    BytesArray,
    ObjectField,
    BareTuple,
    SelfRef,
    MixedEnumField,
    BadNested,
    Unresolved,
]

# --- sample messages -----------------------------------------------------------------------

FLOATS = (1.25, math.nan, math.inf, -math.inf, -0.0, 5e-324, 123456.789012345, 1e300)
INTS = (0, -7, 2**40, 1)
STRS = ("", "odom", 'é "quoted" \\ and\nnew line', "base_link")
BYTES = (b"", bytes(range(256)), b"\x00\xff" * 10)


def sample(tp: Any, seed: int) -> Any:
    """A value of type ``tp``, varied by ``seed``: every float special comes up across seeds."""
    if tp is float:
        return FLOATS[seed % len(FLOATS)]
    if tp is bool:
        return seed % 2 == 0
    if tp is int:
        return INTS[seed % len(INTS)]
    if tp is str:
        return STRS[seed % len(STRS)]
    if tp is bytes:
        return BYTES[seed % len(BYTES)]
    if getattr(tp, "__supertype__", None) is not None:
        return sample(tp.__supertype__, seed)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        members = list(tp)
        return members[seed % len(members)]
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return instance(tp, seed)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(sample(args[0], seed + k) for k in range(seed % 4))
        return tuple(sample(arg, seed + k) for k, arg in enumerate(args))
    if origin is typing.Union or origin is types.UnionType:
        (inner,) = [arg for arg in args if arg is not type(None)]
        return None if seed % 3 == 0 else sample(inner, seed)
    raise AssertionError(f"no sample for {tp!r}")


def instance(cls: type, seed: int) -> Any:
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    return cls(**{f.name: sample(hints[f.name], seed + k) for k, f in enumerate(fields) if f.init})


def message_types() -> list[type]:
    """Every message dataclass defined in avapp.messages, today's and tomorrow's."""
    found = [
        obj
        for obj in vars(messages).values()
        if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == messages.__name__
    ]
    return sorted(found, key=lambda cls: cls.__qualname__)


def same(a: Any, b: Any) -> bool:
    """Equal, with NaN equal to NaN and -0.0 told from 0.0 (repr shows both)."""
    return type(a) is type(b) and repr(a) == repr(b)


def topic_of(cls: type) -> str:
    return cls.__qualname__.lower()


# --- round trips ---------------------------------------------------------------------------


def test_every_message_type_round_trips_nan_inf_enums_tuples_and_none(tmp_path: Path) -> None:
    types_found = message_types()
    assert {VehicleState, MotorTelemetry, Cone, ConeDetections, ControlCommand, ActuatorCommand} <= set(types_found)
    written: list[tuple[str, Any]] = [
        ("vehicle_state", VehicleState(0.0, math.nan, math.inf, -math.inf, -0.0, 1e-310, 2.5, 0.1, "map")),
        ("actuator_command", ActuatorCommand(1.0, 0.1, 0.0, 3.5, GateState.STOPPING, ("stale:vehicle_state", "x"))),
        ("cones", ConeDetections(2.0, (Cone(1.0, -0.3), Cone(math.nan, 0.3, 0.25)), "truth")),
        ("cones", ConeDetections(2.1, (), "truth")),
    ]
    for cls in types_found:
        written += [(topic_of(cls), instance(cls, seed)) for seed in range(12)]
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("vehicle_state", VehicleState)
        log.add_topic("actuator_command", ActuatorCommand)
        log.add_topic("cones", ConeDetections)
        for cls in types_found:
            log.add_topic(topic_of(cls), cls)
        for k, (topic, message) in enumerate(written):
            log.write(topic, message, log_time_s=k * 0.01)
        assert log.message_count == len(written)

    got = list(read_messages(path))
    assert len(got) == len(written)
    for k, (logged, (topic, message)) in enumerate(zip(got, written, strict=True)):
        assert logged.topic == topic
        assert same(logged.message, message), (logged.message, message)
        assert logged.log_time_s == round(k * 0.01 * 1e9) / 1e9 == logged.publish_time_s
    # NaN and infinities come back as floats, not strings
    state = got[0].message
    assert math.isnan(state.x_m) and state.y_m == math.inf and state.yaw_rad == -math.inf
    assert math.copysign(1.0, state.vx_mps) == -1.0
    assert got[1].message.gate_state is GateState.STOPPING


def test_bytes_fields_are_base64_strings_and_round_trip(tmp_path: Path) -> None:
    frames = [
        Image(0.5, "jpeg", 2, 1, bytes(range(256)) * 3),
        Image(0.6, "rgb8", 0, 0, b""),
        Image(0.7, "mono8", 1, 1, b"\x00"),
    ]
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("camera_front", Image)
        for frame in frames:
            log.write("camera_front", frame, log_time_s=frame.stamp_s)
    assert [m.message for m in read_messages(path, types=[Image])] == frames
    with path.open("rb") as f:
        raw = [json.loads(message.data) for _, _, message in make_reader(f).iter_messages()]
    assert raw[0]["data"] == base64.b64encode(frames[0].data).decode("ascii")
    assert json_schema(Image)["properties"]["data"] == {"type": "string", "contentEncoding": "base64"}


def test_other_supported_field_shapes_round_trip(tmp_path: Path) -> None:
    written = [instance(Everything, seed) for seed in range(12)]
    written.append(Everything((1.0, 2.0), Cone(1.0, 2.0), None, Level.HIGH, Meters(3.0), b"\x01", ("a",), "x"))
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("everything", Everything)
        for k, message in enumerate(written):
            log.write("everything", message, log_time_s=float(k))
    got = [m.message for m in read_messages(path, types=[Everything])]
    assert all(same(a, b) for a, b in zip(got, written, strict=True))
    schema = json_schema(Everything)["properties"]
    assert schema["pair"] == {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
    assert schema["level"] == {"type": "integer", "enum": [1, 2]}
    assert schema["maybe_cone"]["type"] == "object"


def test_nested_arrays_and_objects_round_trip(tmp_path: Path) -> None:
    written = [instance(Tree, seed) for seed in range(16)]
    assert any(len(branch.leaves) > 1 for tree in written for branch in tree.branches)
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("tree", Tree)
        for k, message in enumerate(written):
            log.write("tree", message, log_time_s=float(k))
    got = [m.message for m in read_messages(path, types=[Tree])]
    assert all(same(a, b) for a, b in zip(got, written, strict=True))


@pytest.mark.parametrize("cls", [*message_types(), Image, Everything, Tree], ids=lambda cls: cls.__qualname__)
def test_the_message_text_is_what_the_json_encoder_makes_of_to_json(cls: type) -> None:
    """The compiled text encoder and the JSON module, on the same values, write the same bytes."""
    codec = runlog._message_codec(cls)
    for seed in range(16):
        message = instance(cls, seed)
        expected = json.dumps(codec.to_json(message), ensure_ascii=False, separators=(",", ":"), allow_nan=False)
        assert codec.to_bytes(message) == expected.encode(), message
        assert codec.to_text(message) == expected


def test_float_like_values_inside_arrays_and_objects_are_written_as_floats() -> None:
    class Real(float):
        pass

    codec = runlog._message_codec(Tree)
    leaf = Leaf((Real(0.5), 2, math.nan), Cone(Real(1.5), 1, -math.inf))
    tree = Tree(
        Real(3.0),
        (Branch((leaf,), leaf, (1, Real(-0.0)), Cone(0, 0)),),
        None,
        ("é",),
        (Level.LOW,),
        (7,),
        (True,),
        (None,),
    )
    text = json.loads(codec.to_bytes(tree))
    assert text["stamp_s"] == 3.0 and isinstance(text["stamp_s"], float)
    branch = text["branches"][0]
    assert branch["leaves"][0] == {
        "xs": [0.5, 2.0, "nan"],
        "maybe": {"x_m": 1.5, "y_m": 1.0, "confidence": "-inf", "var_x_m2": 0.0, "cov_xy_m2": 0.0, "var_y_m2": 0.0},
    }
    assert branch["pair"] == [1.0, -0.0] and math.copysign(1.0, branch["pair"][1]) == -1.0
    assert (text["maybe_branch"], text["maybe_cones"], text["maybe_count"]) == (None, [None], None)
    with pytest.raises(TypeError, match="float"):
        codec.to_bytes(dataclasses.replace(tree, branches=(Branch((Leaf((True,)),), None, (0, 0), Cone(0, 0)),)))
    with pytest.raises(TypeError, match="int"):
        codec.to_bytes(dataclasses.replace(tree, counts=(1.5,)))  # type: ignore[arg-type]


def test_numpy_like_scalars_and_ints_in_float_fields_are_written_as_floats(tmp_path: Path) -> None:
    class Real(float):
        """A float subclass, as numpy.float64 is; written as a plain float."""

    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("vehicle_state", VehicleState)
        log.write("vehicle_state", VehicleState(Real(1.5), 0, 2, 0.0, 0.0, 0.0, 0.0), log_time_s=0)
    (logged,) = read_messages(path)
    assert same(logged.message, VehicleState(1.5, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0))
    assert logged.log_time_s == 0.0


def test_times_are_integer_nanoseconds_and_publish_time_is_kept(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("vehicle_state", VehicleState)
        state = VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        log.write("vehicle_state", state, log_time_s=123.456789123456)
        log.write("vehicle_state", state, log_time_s=124.0, publish_time_s=123.9)
    first, second = read_messages(path)
    assert first.log_time_s == first.publish_time_s == 123456789123 / 1e9
    assert (second.log_time_s, second.publish_time_s) == (124.0, 123.9)
    with path.open("rb") as f:
        records = [message for _, _, message in make_reader(f).iter_messages()]
    assert [(m.log_time, m.publish_time, m.sequence) for m in records] == [
        (123456789123, 123456789123, 1),
        (124000000000, 123900000000, 2),
    ]


def test_read_messages_filters_topics(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("a", VehicleState)
        log.add_topic("b", MotorTelemetry)
        for k in range(5):
            log.write("a", VehicleState(k, 0, 0, 0, 0, 0, 0), log_time_s=k)
            log.write("b", MotorTelemetry(k, 0.0, 0.0, 0.0, 7.4, k), log_time_s=k)
    assert [m.topic for m in read_messages(path, topics={"b"})] == ["b"] * 5
    assert list(read_messages(path, topics=["nothing"])) == []


# --- schemas -------------------------------------------------------------------------------

FOXGLOVE_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def assert_foxglove_reads(schema: dict[str, Any], where: str) -> None:
    """The rules of Foxglove's jsonschema reader: one JSON type per field, arrays of scalars or objects."""
    assert schema["type"] == "object", where
    for name, prop in schema["properties"].items():
        kind = prop.get("type")
        assert kind in FOXGLOVE_TYPES, f"{where}.{name}: {prop}"
        assert prop.get("contentEncoding") in (None, "base64"), f"{where}.{name}"
        if kind == "object":
            assert_foxglove_reads(prop, f"{where}.{name}")
        elif kind == "array":
            items = prop["items"]
            assert items["type"] in FOXGLOVE_TYPES - {"array"}, f"{where}.{name}[]"
            assert "contentEncoding" not in items, f"{where}.{name}[]"
            if items["type"] == "object":
                assert_foxglove_reads(items, f"{where}.{name}[]")


@pytest.mark.parametrize("cls", [*message_types(), Image, Everything], ids=lambda cls: cls.__qualname__)
def test_schemas_have_the_json_schema_shape_and_open_in_foxglove(cls: type) -> None:
    schema = json_schema(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    assert schema["type"] == "object"
    assert schema["title"] == f"{cls.__module__}.{cls.__qualname__}"
    assert list(schema["properties"]) == names
    assert schema["required"] == names
    assert "nan" in schema["description"]
    json.dumps(schema, allow_nan=False)  # plain JSON
    assert_foxglove_reads(schema, cls.__qualname__)


def test_schemas_map_each_field_type() -> None:
    vehicle = json_schema(VehicleState)["properties"]
    assert vehicle["x_m"] == {"type": "number"}
    assert vehicle["frame_id"] == {"type": "string"}
    assert json_schema(MotorTelemetry)["properties"]["tachometer"] == {"type": "integer"}
    assert json_schema(MotorTelemetry)["properties"]["timed_out"] == {"type": "boolean"}
    actuator = json_schema(ActuatorCommand)["properties"]
    assert actuator["gate_state"] == {"type": "string", "enum": [s.value for s in GateState]}
    assert actuator["reasons"] == {"type": "array", "items": {"type": "string"}}
    cones = json_schema(ConeDetections)["properties"]["cones"]
    assert cones["type"] == "array"
    assert cones["items"]["type"] == "object"
    cone_fields = ["x_m", "y_m", "confidence", "var_x_m2", "cov_xy_m2", "var_y_m2"]
    assert list(cones["items"]["properties"]) == cone_fields
    assert cones["items"]["required"] == cone_fields


# --- the file is MCAP ----------------------------------------------------------------------


def test_a_closed_log_is_valid_indexed_mcap(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    options = {"scenario": "cone-track", "seed": "7", "config": "[control]\nkp = 1.0\n"}
    with RunLogWriter(path, metadata=options) as log:
        log.add_topic("vehicle_state", VehicleState)
        log.add_topic("cones", ConeDetections)
        log.add_topic("unused", MotorTelemetry)
        for k in range(300):
            log.write("vehicle_state", VehicleState(k * 0.01, k, 0, 0, 1, 0, 0), log_time_s=k * 0.01)
            if k % 7 == 0:
                log.write("cones", ConeDetections(k * 0.01, (Cone(1, 2),), "truth"), log_time_s=k * 0.01)
            if k == 150:
                log.flush()
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        header = reader.get_header()
        assert (header.profile, header.library) == ("", f"avapp {avapp.__version__}")
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 300 + 43
        assert sorted(c.topic for c in summary.channels.values()) == ["cones", "unused", "vehicle_state"]
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {s.name for s in summary.schemas.values()} == {
            "avapp.messages.VehicleState",
            "avapp.messages.ConeDetections",
            "avapp.messages.MotorTelemetry",
        }
        for s in summary.schemas.values():
            stored = json.loads(s.data)
            assert stored["title"] == s.name and stored["type"] == "object"
        assert len(summary.chunk_indexes) >= 2  # flush() closed a chunk
        assert len(summary.metadata_indexes) == 1
        decoded = [(channel.topic, json.loads(message.data)) for _, channel, message in reader.iter_messages()]
        assert len(decoded) == 343
        assert decoded[0] == ("vehicle_state", {**dataclasses.asdict(VehicleState(0.0, 0, 0, 0, 1.0, 0, 0))})
        (metadata,) = reader.iter_metadata()
        assert (metadata.name, metadata.metadata) == ("avapp.run", options)
    assert read_metadata(path) == options
    assert topic_counts(path) == {"vehicle_state": 300, "cones": 43, "unused": 0}


def write_many_chunks(path: Path, monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, int]]:
    """A log of 3 topics in about 60 chunks, one topic added after messages; (topic, log ns) written."""
    monkeypatch.setattr(runlog, "CHUNK_SIZE_BYTES", 8192)
    written: list[tuple[str, int]] = []
    with RunLogWriter(path, flush_interval_s=math.inf, metadata={"scenario": "slalom"}) as log:
        log.add_topic("vehicle_state", VehicleState)
        log.add_topic("unused", MotorTelemetry)
        for k in range(2000):
            t = k * 0.01
            log.write("vehicle_state", VehicleState(t, math.cos(t), math.sin(t), 0, 1, 0, 0), log_time_s=t)
            written.append(("vehicle_state", round(t * 1e9)))
            if k == 700:
                log.add_topic("cones", ConeDetections)
            if k > 700 and k % 3 == 0:
                log.write("cones", ConeDetections(t, (Cone(1, 2),) * (k % 5), "truth"), log_time_s=t, publish_time_s=t)
                written.append(("cones", round(t * 1e9)))
            if k == 1500:
                log.flush()
    return written


def chunk_messages(f: typing.BinaryIO, chunk_index: Any) -> dict[int, tuple[int, int]]:
    """The Message records of a chunk: offset in its records to (channel id, log time)."""
    f.seek(chunk_index.chunk_start_offset)
    head = f.read(9)
    assert head[0] == 0x06  # a Chunk record
    assert 9 + int.from_bytes(head[1:], "little") == chunk_index.chunk_length
    chunk = Chunk.read(ReadDataStream(f))
    assert (chunk.compression, len(chunk.data), chunk.uncompressed_size) == (
        chunk_index.compression,
        chunk_index.compressed_size,
        chunk_index.uncompressed_size,
    )
    data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    assert zlib.crc32(data) == chunk.uncompressed_crc
    messages: dict[int, tuple[int, int]] = {}
    offset = 0
    while offset < len(data):
        opcode, length = struct.unpack_from("<BQ", data, offset)
        assert opcode == 0x05  # only messages in chunks
        channel_id, _sequence, log_time, _publish_time = struct.unpack_from("<HIQQ", data, offset + 9)
        messages[offset] = (channel_id, log_time)
        offset += 9 + length
    assert offset == len(data)
    times = [log_time for _, log_time in messages.values()]
    assert (chunk.message_start_time, chunk.message_end_time) == (min(times), max(times))
    assert (chunk_index.message_start_time, chunk_index.message_end_time) == (min(times), max(times))
    return messages


def test_message_indexes_and_chunk_indexes_point_at_every_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "log.mcap"
    written = write_many_chunks(path, monkeypatch)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        assert len(summary.chunk_indexes) > 50
        ids = {channel.topic: channel_id for channel_id, channel in summary.channels.items()}
        found: list[tuple[int, int]] = []
        end_of_last = None
        for chunk_index in summary.chunk_indexes:
            assert end_of_last is None or chunk_index.chunk_start_offset >= end_of_last
            messages = chunk_messages(f, chunk_index)
            found += messages.values()
            # the message indexes follow the chunk, one per channel in it
            first_index = position = chunk_index.chunk_start_offset + chunk_index.chunk_length
            assert set(chunk_index.message_index_offsets) == {channel_id for channel_id, _ in messages.values()}
            indexed: dict[int, tuple[int, int]] = {}
            for channel_id, offset in chunk_index.message_index_offsets.items():
                assert offset == position
                f.seek(offset)
                head = f.read(9)
                assert head[0] == 0x07  # a MessageIndex record
                index = MessageIndex.read(ReadDataStream(f))
                assert index.channel_id == channel_id
                for log_time, message_offset in index.records:
                    assert messages[message_offset] == (channel_id, log_time)
                    indexed[message_offset] = (channel_id, log_time)
                position += 9 + int.from_bytes(head[1:], "little")
            assert indexed == messages  # every message of the chunk, once
            assert chunk_index.message_index_length == position - first_index
            end_of_last = position
    assert found == [(ids[topic], log_time) for topic, log_time in written]


def test_statistics_count_the_messages_chunks_and_records(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "log.mcap"
    written = write_many_chunks(path, monkeypatch)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    statistics = summary.statistics
    ids = {channel.topic: channel_id for channel_id, channel in summary.channels.items()}
    assert statistics.message_count == len(written)
    assert statistics.channel_message_counts == {
        ids["vehicle_state"]: sum(1 for topic, _ in written if topic == "vehicle_state"),
        ids["cones"]: sum(1 for topic, _ in written if topic == "cones"),
    }  # a channel without messages is left out, as mcap's own writer does
    assert statistics.chunk_count == len(summary.chunk_indexes)
    assert (statistics.schema_count, statistics.channel_count) == (3, 3)
    assert (statistics.metadata_count, statistics.attachment_count) == (1, 0)
    times = [log_time for _, log_time in written]
    assert (statistics.message_start_time, statistics.message_end_time) == (min(times), max(times))
    assert topic_counts(path) == {"vehicle_state": 2000, "unused": 0, "cones": statistics.channel_message_counts[3]}


def test_mcap_reader_reads_many_chunks_in_order_reversed_by_topic_and_by_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "log.mcap"
    written = write_many_chunks(path, monkeypatch)
    by_time = sorted(written, key=lambda w: w[1])  # stable: file order within one time
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)

        def read(**options: Any) -> list[tuple[str, int]]:
            return [(channel.topic, message.log_time) for _, channel, message in reader.iter_messages(**options)]

        assert read(log_time_order=False) == written
        assert read() == by_time
        assert read(reverse=True) == by_time[::-1]
        assert read(topics=["cones"]) == [w for w in by_time if w[0] == "cones"]
        start, end = 5 * 10**9, 12 * 10**9
        assert read(starting_at=start, ending_before=end) == [w for w in by_time if start <= w[1] < end]
        sequences = [m.sequence for _, c, m in reader.iter_messages(log_time_order=False) if c.topic == "cones"]
        assert sequences == list(range(1, len(sequences) + 1))
    with path.open("rb") as f:  # read straight through, without the summary
        records = list(StreamReader(f, validate_crcs=True).records)
    kinds = [type(record).__name__ for record in records]
    assert kinds.count("Message") == len(written)
    assert kinds[:2] == ["Header", "Metadata"]
    # every schema and channel is in the data section before the first message that needs it
    assert kinds.index("Channel") < kinds.index("Message")
    first_cone = next(i for i, r in enumerate(records) if isinstance(r, McapMessage) and r.channel_id == 3)
    assert any(isinstance(r, McapChannel) and r.topic == "cones" for r in records[:first_cone])
    assert next(iter(read_messages(path, topics={"cones"}))).publish_time_s == 7.02


def test_the_summary_is_indexed_by_summary_offsets_and_its_crc_checks(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with RunLogWriter(path, metadata={"a": "b"}) as log:
        log.add_topic("vehicle_state", VehicleState)
        log.write("vehicle_state", VehicleState(0, 0, 0, 0, 0, 0, 0), log_time_s=0.5)
    data = path.read_bytes()
    assert data.endswith(b"\x89MCAP0\r\n") and data[-37] == 0x02  # the footer
    summary_start, summary_offset_start, crc = struct.unpack_from("<QQI", data, len(data) - 8 - 20)
    assert zlib.crc32(data[summary_start : len(data) - 8 - 4]) == crc
    groups: dict[int, tuple[int, int]] = {}
    offset = summary_offset_start
    while offset < len(data) - 8 - 29:
        opcode, length, group_opcode, start, size = struct.unpack_from("<BQBQQ", data, offset)
        assert (opcode, length) == (0x0E, 17)
        groups[group_opcode] = (start, size)
        offset += 9 + length
    assert sorted(groups) == [0x03, 0x04, 0x08, 0x0B, 0x0D]  # schemas, channels, chunk indexes, statistics, metadata
    for group_opcode, (start, size) in groups.items():
        position = start
        while position < start + size:
            opcode, length = struct.unpack_from("<BQ", data, position)
            assert opcode == group_opcode
            position += 9 + length
        assert position == start + size
    assert summary_start == min(start for start, _ in groups.values())


def test_the_sequence_counts_each_topic_and_wraps_at_32_bits(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    state = VehicleState(0, 0, 0, 0, 0, 0, 0)
    with RunLogWriter(path) as log:
        log.add_topic("a", VehicleState)
        log.add_topic("b", VehicleState)
        log.write("a", state, log_time_s=0.0)
        log.write("b", state, log_time_s=0.0)
        log._topics["a"].count = 2**32 - 2  # as after four billion messages
        log.write("a", state, log_time_s=0.0)
        log.write("a", state, log_time_s=0.0)
        log.write("b", state, log_time_s=0.0)
    with path.open("rb") as f:
        got = [(c.topic, m.sequence) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == [("a", 1), ("b", 1), ("a", 2**32 - 1), ("a", 0), ("b", 2)]


def test_times_other_than_floats_are_exact_nanoseconds(tmp_path: Path) -> None:
    import numpy as np

    path = tmp_path / "log.mcap"
    state = VehicleState(0, 0, 0, 0, 0, 0, 0)
    numpy_times: list[Any] = [np.float64(2.5), np.float32(0.25)]
    with RunLogWriter(path) as log:
        log.add_topic("a", VehicleState)
        log.write("a", state, log_time_s=3, publish_time_s=numpy_times[0])
        log.write("a", state, log_time_s=numpy_times[1], publish_time_s=0)
        log.write("a", state, log_time_s=1.5e10)  # beyond 1e10 s: still in range of the u64 nanoseconds
    with path.open("rb") as f:
        got = [(m.log_time, m.publish_time) for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == [(3 * 10**9, 2_500_000_000), (250_000_000, 0), (15 * 10**18, 15 * 10**18)]


def test_metadata_is_empty_when_none_was_given(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with RunLogWriter(path):
        pass
    assert read_metadata(path) == {}
    assert topic_counts(path) == {}
    assert list(read_messages(path)) == []


# --- flushing, files cut short, kill -9 ----------------------------------------------------


def mixed_messages(n: int) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k in range(n):
        t = k * 0.01
        out.append(("vehicle_state", VehicleState(t, math.cos(t), math.sin(t), t, 1.5, 0.0, 0.2)))
        if k % 3 == 0:
            out.append(("cones", ConeDetections(t, tuple(Cone(j, -j) for j in range(k % 4)), "truth")))
        if k % 5 == 0:
            out.append(("actuator_command", ActuatorCommand(t, 0.1, 0.2, 0.0, GateState.ENGAGED, ("a",) * (k % 2))))
    return out


def add_mixed_topics(log: RunLogWriter) -> None:
    log.add_topic("vehicle_state", VehicleState)
    log.add_topic("cones", ConeDetections)
    log.add_topic("actuator_command", ActuatorCommand)


def read_pairs(path: Path) -> list[tuple[str, Any]]:
    return [(m.topic, m.message) for m in read_messages(path)]


def test_a_file_cut_at_any_byte_yields_a_prefix_of_what_was_written(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    written: list[tuple[str, Any]] = []
    ends: list[tuple[int, int]] = []  # (file size, messages on disk) after each flush
    log = RunLogWriter(path, flush_interval_s=math.inf, metadata={"scenario": "slalom"})
    add_mixed_topics(log)
    for group in range(4):
        for topic, message in mixed_messages(25 + group):
            log.write(topic, message, log_time_s=message.stamp_s)
            written.append((topic, message))
        log.flush()
        ends.append((path.stat().st_size, len(written)))
    flushed = path.read_bytes()
    log.close()
    closed = path.read_bytes()
    assert closed.startswith(flushed)

    cut_path = tmp_path / "cut.mcap"
    offsets = set(range(0, 120)) | set(range(120, len(flushed), 23)) | {len(flushed)}
    offsets |= {end + d for end, _ in ends for d in (-1, 0, 1) if end + d <= len(flushed)}
    offsets |= set(range(len(flushed), len(closed) + 1, 13)) | {len(closed) - 1, len(closed)}
    for cut in sorted(offsets):
        data = flushed[:cut] if cut <= len(flushed) else closed[:cut]
        cut_path.write_bytes(data)
        got = read_pairs(cut_path)
        assert got == written[: len(got)], cut  # a prefix (NaN-free messages compare with ==)
        assert sum(topic_counts(cut_path).values()) == len(got), cut
        assert read_metadata(cut_path) in ({}, {"scenario": "slalom"}), cut
        for end, count in ends:
            if cut >= end:
                assert len(got) >= count, cut  # everything flushed before the cut is there
    assert read_metadata(cut_path) == {"scenario": "slalom"}
    assert len(read_pairs(cut_path)) == len(written)


def test_a_cut_inside_a_big_chunk_keeps_its_complete_messages(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    states = [VehicleState(k * 0.01, math.cos(k), math.sin(k), k * 1e-3, 1.5, 0.0, 0.2) for k in range(4000)]
    with RunLogWriter(path, flush_interval_s=math.inf) as log:
        log.add_topic("vehicle_state", VehicleState)
        for state in states:
            log.write("vehicle_state", state, log_time_s=state.stamp_s)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    (chunk,) = summary.chunk_indexes  # one chunk, several compression blocks
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(path.read_bytes()[: chunk.chunk_start_offset + int(chunk.chunk_length * 0.7)])
    got = [m.message for m in read_messages(cut_path)]
    assert 0 < len(got) < len(states)
    assert got == states[: len(got)]


def test_write_flushes_once_the_interval_has_passed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    now = [100.0]
    monkeypatch.setattr(runlog, "_monotonic", lambda: now[0])
    path = tmp_path / "log.mcap"
    with RunLogWriter(path, flush_interval_s=1.0) as log:
        log.add_topic("vehicle_state", VehicleState)
        state = VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        for _ in range(10):
            log.write("vehicle_state", state, log_time_s=0.0)
        now[0] += 0.999
        log.write("vehicle_state", state, log_time_s=0.0)
        assert topic_counts(path) == {}  # still in the chunk in memory
        now[0] += 0.002
        log.write("vehicle_state", state, log_time_s=0.0)
        assert topic_counts(path) == {"vehicle_state": 12}
        log.write("vehicle_state", state, log_time_s=0.0)
        assert topic_counts(path) == {"vehicle_state": 12}
        log.flush()
        assert topic_counts(path) == {"vehicle_state": 13}


def test_a_full_chunk_goes_to_disk_without_waiting_for_the_interval(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with RunLogWriter(path, flush_interval_s=math.inf) as log:
        log.add_topic("vehicle_state", VehicleState)
        written = 0
        for k in range(3 * CHUNK_SIZE_BYTES // 150):
            log.write("vehicle_state", VehicleState(k, math.cos(k), math.sin(k), 0, 0, 0, 0), log_time_s=k)
            written += 1
        on_disk = topic_counts(path).get("vehicle_state", 0)
        assert 0 < on_disk < written  # memory holds at most one chunk


CHILD = """
import sys, time
from pathlib import Path
from avapp.messages import VehicleState
from avapp.runlog import RunLogWriter

log = RunLogWriter(Path(sys.argv[1]), flush_interval_s=0.2)
log.add_topic("vehicle_state", VehicleState)
count = 0

def write():
    global count
    state = VehicleState(count * 0.01, float(count), 0.0, 0.0, 1.0, 0.0, 0.0)
    log.write("vehicle_state", state, log_time_s=count * 0.01)
    count += 1

for _ in range(500):
    write()
time.sleep(0.3)  # longer than the flush interval: the next write flushes everything
write()
print(count, flush=True)
while count < 300_000:
    write()
time.sleep(60)
"""


def test_a_writer_killed_with_sigkill_keeps_what_it_flushed(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        text=True,
    ) as child:
        try:
            assert child.stdout is not None
            ready, _, _ = select.select([child.stdout], [], [], 60.0)
            assert ready, "the child printed nothing in 60 s"
            flushed = int(child.stdout.readline())
        finally:
            child.send_signal(signal.SIGKILL)
            child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    got = [m.message for m in read_messages(path)]
    assert len(got) >= flushed == 501
    assert [m.x_m for m in got] == [float(k) for k in range(len(got))]
    assert topic_counts(path) == {"vehicle_state": len(got)}


# --- errors --------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", UNSUPPORTED, ids=lambda cls: cls.__qualname__)
def test_an_unsupported_field_type_raises_type_error_at_add_topic(tmp_path: Path, cls: type) -> None:
    with RunLogWriter(tmp_path / "log.mcap") as log:
        with pytest.raises(TypeError, match=cls.__qualname__):
            log.add_topic("bad", cls)
        with pytest.raises(KeyError):
            log.write("bad", object(), log_time_s=0.0)
        log.add_topic("bad", VehicleState)  # nothing was registered for it


def test_a_message_type_must_be_a_dataclass(tmp_path: Path) -> None:
    with RunLogWriter(tmp_path / "log.mcap") as log, pytest.raises(TypeError, match="dataclass"):
        log.add_topic("x", int)


def test_add_topic_again_is_a_no_op_with_the_same_type_and_an_error_with_another(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("vehicle_state", VehicleState)
        log.add_topic("vehicle_state", VehicleState)
        log.add_topic("truth", VehicleState)  # the same type on another topic shares the schema
        with pytest.raises(ValueError, match="VehicleState"):
            log.add_topic("vehicle_state", MotorTelemetry)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert sorted(c.topic for c in summary.channels.values()) == ["truth", "vehicle_state"]
    assert len(summary.schemas) == 1


def test_write_checks_the_topic_the_type_the_values_and_the_time(tmp_path: Path) -> None:
    state = VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    with RunLogWriter(tmp_path / "log.mcap") as log:
        log.add_topic("vehicle_state", VehicleState)
        with pytest.raises(KeyError, match="not_added"):
            log.write("not_added", state, log_time_s=0.0)
        with pytest.raises(TypeError, match="VehicleState"):
            log.write("vehicle_state", MotorTelemetry(0, 0, 0, 0, 0, 0), log_time_s=0.0)
        with pytest.raises(TypeError, match="float"):
            log.write("vehicle_state", VehicleState("0", 0, 0, 0, 0, 0, 0), log_time_s=0.0)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="cannot encode"):
            log.write(
                "vehicle_state",
                VehicleState(0, 0, 0, 0, 0, 0, 0, frame_id=None),  # type: ignore[arg-type]
                log_time_s=0.0,
            )
        for bad_time in (-1.0, math.nan, math.inf):
            with pytest.raises(ValueError, match="log_time_s"):
                log.write("vehicle_state", state, log_time_s=bad_time)
        with pytest.raises(ValueError, match="publish_time_s"):
            log.write("vehicle_state", state, log_time_s=0.0, publish_time_s=-0.5)
        assert log.message_count == 0
    assert list(read_messages(tmp_path / "log.mcap")) == []


def test_close_is_idempotent_and_a_closed_log_refuses_writes(tmp_path: Path) -> None:
    log = RunLogWriter(tmp_path / "log.mcap")
    log.add_topic("vehicle_state", VehicleState)
    log.close()
    log.close()
    with pytest.raises(ValueError, match="closed"):
        log.write("vehicle_state", VehicleState(0, 0, 0, 0, 0, 0, 0), log_time_s=0.0)
    with pytest.raises(ValueError, match="closed"):
        log.flush()


def one_line_error(error: pytest.ExceptionInfo[RunLogError]) -> str:
    message = str(error.value)
    assert "\n" not in message
    assert isinstance(error.value, AvappError)
    return message


def test_reading_a_missing_or_foreign_file_raises_one_line(tmp_path: Path) -> None:
    with pytest.raises(RunLogError) as missing:
        read_messages(tmp_path / "nope.mcap")
    assert "nope.mcap" in one_line_error(missing)
    text = tmp_path / "notes.txt"
    text.write_text("a text file, not a log\n")
    for reader in (read_messages, topic_counts, read_metadata):
        with pytest.raises(RunLogError) as foreign:
            reader(text)
        assert "not an MCAP file" in one_line_error(foreign)
    with pytest.raises(RunLogError):
        RunLogWriter(tmp_path / "no" / "such" / "dir" / "log.mcap")


def test_an_unknown_schema_raises_one_line_unless_its_topic_is_not_read(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with RunLogWriter(path) as log:
        log.add_topic("vehicle_state", VehicleState)
        log.add_topic("camera_front", Image)
        log.write("vehicle_state", VehicleState(0, 0, 0, 0, 0, 0, 0), log_time_s=0.0)
        log.write("camera_front", Image(0.0, "jpeg", 1, 1, b"\xff"), log_time_s=0.0)
    with pytest.raises(RunLogError) as unknown:
        list(read_messages(path))
    assert "tests.unit.test_runlog.Image" in one_line_error(unknown)
    assert [m.topic for m in read_messages(path, topics={"vehicle_state"})] == ["vehicle_state"]
    assert topic_counts(path) == {"vehicle_state": 1, "camera_front": 1}


@pytest.mark.parametrize("schema_name", ["builtins.object", "avapp.messages.NoSuchMessage", "avapp.nosuch.Thing"])
def test_schema_names_resolve_only_to_avapp_dataclasses(tmp_path: Path, schema_name: str) -> None:
    path = tmp_path / "foreign.mcap"
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        schema_id = writer.register_schema(schema_name, "jsonschema", b'{"type":"object","properties":{}}')
        channel_id = writer.register_channel("x", "json", schema_id)
        writer.add_message(channel_id, 0, b"{}", 0)
        writer.finish()  # type: ignore[no-untyped-call]
    with pytest.raises(RunLogError) as unknown:
        list(read_messages(path))
    assert schema_name in one_line_error(unknown)


def test_logged_message_is_a_frozen_record() -> None:
    logged = LoggedMessage("t", 1.0, 1.0, None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        logged.topic = "u"  # type: ignore[misc]


def test_a_log_written_before_a_field_with_a_default_existed_still_reads() -> None:
    codec = runlog._message_codec(ActuatorCommand)
    old = {"stamp_s": 1.0, "steer_angle_rad": 0.0, "duty": 0.0, "brake_current_a": 0.0, "gate_state": "stopped"}
    assert codec.from_json(old) == ActuatorCommand(1.0, 0.0, 0.0, 0.0, GateState.STOPPED)
