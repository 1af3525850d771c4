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
import subprocess
import sys
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NewType

import pytest
from mcap.reader import make_reader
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
    assert list(cones["items"]["properties"]) == ["x_m", "y_m", "confidence"]
    assert cones["items"]["required"] == ["x_m", "y_m", "confidence"]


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
