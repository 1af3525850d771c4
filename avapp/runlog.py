"""The run log: every message the app publishes, in ``RUN/log.mcap``.

What the file holds
-------------------
An MCAP file (the log format of ROS 2 and Foxglove), profile ``""``, library
``"avapp <version>"``:

- a Metadata record named ``"avapp.run"``: the run's options (scenario, seed,
  controller, config text...), string to string;
- one Schema per message dataclass, named ``f"{module}.{qualname}"`` (for
  example ``avapp.messages.VehicleState``), encoding ``jsonschema``, derived
  from the dataclass's type hints when its topic is added;
- one Channel per topic, message encoding ``json``;
- one Message per published message, in the order written. Its log time is
  the app clock (``avapp.clock``) in integer nanoseconds,
  ``round(log_time_s * 1e9)``; its publish time the same unless given; its
  sequence counts the messages of its topic.

Messages are grouped in zstd-compressed chunks, each followed by its message
indexes. ``close()`` writes the summary (schemas, channels, statistics, chunk
and metadata indexes) and the footer, so a finished file opens indexed; a
file cut short by a crash has neither, and is still read (below).

Encoding
--------
Each message is one JSON object, keys in field order:

- ``float``: a JSON number. JSON has no NaN or infinity, so a non-finite float
  is the string ``"nan"``, ``"inf"`` or ``"-inf"``; ``float()`` of the JSON
  value gives back the exact float either way.
- ``int``, ``bool``, ``str``: as they are. An ``Enum``: its value (the schema
  lists the values). ``bytes``: a base64 string (``contentEncoding: base64``,
  as ``data`` in Foxglove's JSON ``CompressedImage``).
- ``tuple[X, ...]`` and ``tuple[X, X]``: an array. A nested dataclass: an
  object. ``X | None``: ``null`` or the encoding of ``X``.

Any other field type (lists, dicts, ``Any``, unions of two types, arrays of
arrays or of bytes) raises ``TypeError`` in ``add_topic``. The schema of every
field is a single JSON type: float fields are ``"type": "number"`` (the
strings above are noted in the root schema's description) and ``X | None``
has the schema of ``X``, because Foxglove's jsonschema reader rejects a field
whose ``type`` is a list or absent.

Flush guarantee
---------------
``write()`` flushes the file (closes the chunk in progress and hands it to the
operating system; no fsync) when ``flush_interval_s`` of wall-clock time
(``time.monotonic``) has passed since the last flush, and a chunk is closed
anyway when it reaches 1 MiB. A process killed with ``kill -9`` loses at most
the messages written since the last flush, about a second's worth by
default; nothing is flushed while nothing is written (``flush()`` forces it).
Memory holds at most one chunk of messages; what grows with the run is the
index that the summary will need, about 0.5 KB per chunk (2 MB for an hour
of flushes every second).

Reading
-------
``read_messages`` gives back the dataclass instances that were written (equal
to them, NaN and infinities included), in file order, with their times::

    from pathlib import Path
    from avapp.runlog import read_messages, read_metadata, topic_counts

    run = Path("runs/cone-track/log.mcap")
    print(read_metadata(run)["scenario"], topic_counts(run))
    for logged in read_messages(run, topics={"vehicle_state"}):
        print(logged.log_time_s, logged.message.x_m, logged.message.y_m)

Message classes are found from the schema name, by importing the module, for
modules under ``avapp.`` only; pass other classes with ``types=``. The three
readers accept a file cut off at any byte (a run killed with ``kill -9``,
a full disk): they return every message that reached the file whole (all of
the complete chunks, and of a cut chunk its complete compression blocks)
and stop quietly. A missing file, a file that is not MCAP and a schema
without a class raise ``RunLogError``, one line.

Foxglove
--------
Open the file in Foxglove Studio (or Lichtblick, its open-source fork): each
topic comes with its schema, so the Raw Messages, Plot and State Transitions
panels find every field by message path (``vehicle_state.x_m``). A file cut
short opens as an unindexed file (read whole into memory), or indexed after
``mcap recover``. The ``mcap`` command line tool reads it as well (``mcap
info``, ``mcap cat --json``).
"""

from __future__ import annotations

import base64
import binascii
import copy
import dataclasses
import enum
import importlib
import io
import json
import keyword
import numbers
import operator
import os
import struct
import time
import types
import typing
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping
from json.encoder import encode_basestring
from pathlib import Path
from typing import Any, BinaryIO, TypeAlias

import zstandard
from mcap.opcode import Opcode
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType, Writer

from avapp import __version__
from avapp.errors import AvappError

METADATA_NAME = "avapp.run"
LIBRARY = f"avapp {__version__}"
CHUNK_SIZE_BYTES = 1 << 20

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQII")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MAX_NS = (1 << 64) - 1
_monotonic = time.monotonic  # the wall clock of the flush interval (tests replace it)
_FLOAT_NOTE = 'floats that are not finite are the strings "nan", "inf" and "-inf"'


class RunLogError(AvappError):
    """A run log cannot be read (missing, not an MCAP file, a message type unknown here) or created.

    The message is one line that names the file.
    """


# --- encoding: one codec per field type, compiled once per dataclass -------------------------

_Convert: TypeAlias = "Callable[[Any], Any] | None"  # None: the value is its own JSON, both ways


@dataclasses.dataclass(frozen=True, slots=True)
class _Codec:
    schema: dict[str, Any]
    encode: _Convert
    decode: _Convert


@dataclasses.dataclass(frozen=True, slots=True)
class _MessageCodec:
    """The JSON codec of one message dataclass, its fields compiled into one function each way."""

    name: str
    cls: type
    schema: dict[str, Any]
    to_json: Callable[[Any], dict[str, Any]]
    from_json: Callable[[dict[str, Any]], Any]
    to_bytes: Callable[[Any], bytes]  # the message's JSON text, UTF-8


_DATACLASS_CODECS: dict[type, _MessageCodec] = {}
_json_dumps = json.JSONEncoder(ensure_ascii=False, check_circular=False, allow_nan=False, separators=(",", ":")).encode
_json_loads = json.JSONDecoder().decode
_BOOL_TEXT = {True: "true", False: "false"}


def _nonfinite(x: float) -> str:
    if x != x:
        return "nan"
    return "inf" if x > 0 else "-inf"


def _float_slow(x: Any) -> float | str:
    """A float field's value that is not a finite ``float``: numpy scalars, ints, non-finite."""
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise TypeError(f"expected a float, got {type(x).__name__} {x!r}")
    f = float(x)
    return f if f - f == 0.0 else _nonfinite(f)


def _float_text_slow(x: Any) -> str:
    f = _float_slow(x)
    return repr(f) if isinstance(f, float) else f'"{f}"'


def _encode_float(x: Any) -> float | str:
    return x if x.__class__ is float and x - x == 0.0 else _float_slow(x)


def _int_slow(x: Any) -> int:
    if isinstance(x, bool):
        raise TypeError(f"expected an int, got bool {x!r}")
    return operator.index(x)  # numpy integers; a float raises TypeError


def _encode_int(x: Any) -> int:
    return x if x.__class__ is int else _int_slow(x)


def _encode_bytes(x: bytes) -> str:
    return base64.b64encode(x).decode("ascii")


def _decode_bytes(x: str) -> bytes:
    return binascii.a2b_base64(x)


def _type_name(tp: Any) -> str:
    return tp.__qualname__ if isinstance(tp, type) else repr(tp)


def _schema_name(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def _codec(tp: Any, where: str, stack: tuple[type, ...]) -> _Codec:
    """The codec of a field of type ``tp``; ``where`` names the field for errors."""
    supertype = getattr(tp, "__supertype__", None)  # typing.NewType
    if supertype is not None:
        return _codec(supertype, where, stack)
    if tp is float:
        return _Codec({"type": "number"}, _encode_float, float)
    if tp is bool:
        return _Codec({"type": "boolean"}, None, None)
    if tp is int:
        return _Codec({"type": "integer"}, _encode_int, None)
    if tp is str:
        return _Codec({"type": "string"}, None, None)
    if tp is bytes:
        return _Codec({"type": "string", "contentEncoding": "base64"}, _encode_bytes, _decode_bytes)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return _enum_codec(tp, where)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        try:
            nested = _message_codec(tp, stack)
        except TypeError as exc:
            raise TypeError(f"{where}: {exc}") from exc
        return _Codec(nested.schema, nested.to_json, nested.from_json)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is tuple:
        return _tuple_codec(tp, args, where, stack)
    if origin is typing.Union or origin is types.UnionType:
        others = [arg for arg in args if arg is not type(None)]
        if len(args) == 2 and len(others) == 1:
            return _optional_codec(_codec(others[0], where, stack))
    raise TypeError(
        f"{where}: field type {_type_name(tp)} is not supported in the run log "
        "(float, int, bool, str, bytes, Enum, dataclass, tuple[X, ...] or X | None)"
    )


def _enum_codec(tp: type[enum.Enum], where: str) -> _Codec:
    values = [member.value for member in tp]
    if values and all(type(value) is str for value in values):
        schema: dict[str, Any] = {"type": "string", "enum": values}
    elif values and all(type(value) is int for value in values):
        schema = {"type": "integer", "enum": values}
    else:
        raise TypeError(f"{where}: enum {tp.__qualname__} needs values that are all str or all int")
    return _Codec(schema, operator.attrgetter("value"), tp)


def _tuple_codec(tp: Any, args: tuple[Any, ...], where: str, stack: tuple[type, ...]) -> _Codec:
    if len(args) == 2 and args[1] is Ellipsis:
        item, length = args[0], None
    elif args and Ellipsis not in args and all(arg == args[0] for arg in args):
        item, length = args[0], len(args)
    else:
        raise TypeError(
            f"{where}: {_type_name(tp)} is not supported: a tuple holds one item type "
            "(tuple[X, ...] or tuple[X, X]); group mixed values in a nested dataclass"
        )
    inner = _codec(item, where, stack)
    if inner.schema.get("type") == "array" or inner.schema.get("contentEncoding"):
        raise TypeError(
            f"{where}: {_type_name(tp)} is not supported: Foxglove reads no arrays of arrays or of bytes; "
            "put the items in a nested dataclass"
        )
    schema: dict[str, Any] = {"type": "array", "items": inner.schema}
    if length is not None:
        schema["minItems"] = schema["maxItems"] = length
    encode, decode = inner.encode, inner.decode
    if encode is None:
        to_json = None  # the JSON encoder writes a tuple as an array
    else:

        def to_json(value: tuple[Any, ...]) -> list[Any]:
            return [encode(x) for x in value]

    if decode is None:
        from_json: _Convert = tuple
    else:

        def from_json(value: list[Any]) -> tuple[Any, ...]:
            return tuple([decode(x) for x in value])

    return _Codec(schema, to_json, from_json)


def _optional_codec(inner: _Codec) -> _Codec:
    encode, decode = inner.encode, inner.decode
    to_json: _Convert = None
    from_json: _Convert = None
    if encode is not None:

        def to_json(value: Any) -> Any:
            return None if value is None else encode(value)

    if decode is not None:

        def from_json(value: Any) -> Any:
            return None if value is None else decode(value)

    return _Codec(inner.schema, to_json, from_json)


def _message_codec(cls: type, stack: tuple[type, ...] = ()) -> _MessageCodec:
    """Compile (once per class) the JSON encoder, decoder and JSON schema of a dataclass."""
    cached = _DATACLASS_CODECS.get(cls)
    if cached is not None:
        return cached
    name = _schema_name(cls)
    if cls in stack:
        raise TypeError(f"{name}: a dataclass that contains itself is not supported in the run log")
    try:
        hints = typing.get_type_hints(cls)
    except Exception as exc:  # NameError, TypeError, ...: whatever evaluating the annotations raised
        raise TypeError(f"{name}: cannot resolve the field types: {exc}") from exc
    namespace: dict[str, Any] = {
        "_cls": cls,
        "_float": float,
        "_int": int,
        "_float_slow": _float_slow,
        "_float_text": _float_text_slow,
        "_int_slow": _int_slow,
        "_bool_text": _BOOL_TEXT,
        "_str_text": encode_basestring,
        "_dumps": _json_dumps,
    }
    items: list[str] = []  # to_json: the field's JSON value
    texts: list[str] = []  # to_bytes: the field's JSON text, or a float or int that formats as it
    template: list[str] = []
    arguments: list[str] = []
    properties: dict[str, Any] = {}
    for i, field in enumerate(dataclasses.fields(cls)):
        fname = field.name
        if not fname.isidentifier() or keyword.iskeyword(fname):
            raise TypeError(f"{name}: field name {fname!r} is not an identifier")
        tp = hints[fname]
        codec = _codec(tp, f"{name}.{fname}", (*stack, cls))
        properties[fname] = codec.schema
        key = repr(fname)
        if tp is float:  # inline: the hot path of most messages
            value = f"(v if (v := m.{fname}).__class__ is _float and v - v == 0.0 else _float_slow(v))"
        elif tp is int:
            value = f"(v if (v := m.{fname}).__class__ is _int else _int_slow(v))"
        elif isinstance(tp, type) and issubclass(tp, enum.Enum):
            value = f"m.{fname}.value"
        elif codec.encode is None:
            value = f"m.{fname}"
        else:
            namespace[f"_e{i}"] = codec.encode
            value = f"_e{i}(m.{fname})"
        items.append(f"{key}: {value}")
        template.append(json.dumps(fname, ensure_ascii=False).replace("%", "%%") + ":%s")
        if tp is float:
            texts.append(f"(v if (v := m.{fname}).__class__ is _float and v - v == 0.0 else _float_text(v))")
        elif tp is int:
            texts.append(value)
        elif tp is bool:
            texts.append(f"_bool_text[m.{fname}]")
        elif tp is str:
            texts.append(f"_str_text(m.{fname})")
        elif isinstance(tp, type) and issubclass(tp, enum.Enum):
            namespace[f"_t{i}"] = {member: _json_dumps(member.value) for member in tp}
            texts.append(f"_t{i}[m.{fname}]")
        else:
            texts.append(f"_dumps({value})")
        if not field.init:
            continue
        if codec.decode is None:
            argument = f"d[{key}]"
        else:
            namespace[f"_d{i}"] = codec.decode
            argument = f"_d{i}(d[{key}])"
        # A field with a default may be absent from a log written before the field existed.
        if field.default is not dataclasses.MISSING:
            namespace[f"_default{i}"] = field.default
            argument = f"({argument} if {key} in d else _default{i})"
        elif field.default_factory is not dataclasses.MISSING:
            namespace[f"_factory{i}"] = field.default_factory
            argument = f"({argument} if {key} in d else _factory{i}())"
        arguments.append(f"{fname}={argument}")
    source = (
        "def to_json(m):\n"
        f"    return {{{', '.join(items)}}}\n"
        "def from_json(d):\n"
        f"    return _cls({', '.join(arguments)})\n"
        "def to_bytes(m):\n"
        f"    return (_template % ({''.join(text + ', ' for text in texts)})).encode()\n"
    )
    namespace["_template"] = "{" + ",".join(template) + "}"
    exec(compile(source, f"<run log codec of {name}>", "exec"), namespace)
    schema = {
        "type": "object",
        "title": name,
        "properties": properties,
        "required": list(properties),
    }
    compiled = _MessageCodec(name, cls, schema, namespace["to_json"], namespace["from_json"], namespace["to_bytes"])
    _DATACLASS_CODECS[cls] = compiled
    return compiled


def json_schema(msg_type: type) -> dict[str, Any]:
    """The JSON schema that the run log stores for a message dataclass (TypeError if unsupported)."""
    if not (isinstance(msg_type, type) and dataclasses.is_dataclass(msg_type)):
        raise TypeError(f"a run log message type is a dataclass, not {msg_type!r}")
    codec = _message_codec(msg_type)
    doc = (msg_type.__doc__ or "").strip().split("\n", 1)[0]
    description = f"{doc} JSON encoding: {_FLOAT_NOTE}.".strip()
    schema = copy.deepcopy(codec.schema)  # the compiled codec keeps its own
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema, "description": description}


# --- writing ----------------------------------------------------------------------------------


@dataclasses.dataclass(slots=True)
class _Topic:
    channel_id: int
    cls: type
    to_bytes: Callable[[Any], bytes]
    sequence: int = 0


def _time_ns(seconds: float, what: str) -> int:
    try:
        ns = round(seconds * 1e9)
    except (ValueError, OverflowError, TypeError):
        raise ValueError(f"{what} must be a finite time in seconds >= 0, got {seconds!r}") from None
    if not 0 <= ns <= _MAX_NS:
        raise ValueError(f"{what} must be a finite time in seconds >= 0, got {seconds!r}")
    return ns


class RunLogWriter:
    """Writes ``path`` as an MCAP run log, flushed at least every ``flush_interval_s`` (wall clock)."""

    def __init__(self, path: Path, *, flush_interval_s: float = 1.0, metadata: Mapping[str, str] | None = None) -> None:
        if not flush_interval_s >= 0.0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s!r}")
        if metadata is not None:
            bad = [k for k, v in metadata.items() if not (isinstance(k, str) and isinstance(v, str))]
            if bad:
                raise TypeError(f"run log metadata is str to str; not so for {bad[0]!r}")
        self.path = Path(path)
        self._flush_interval_s = float(flush_interval_s)
        try:
            self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed by close())
        except OSError as exc:
            raise RunLogError(f"{self.path}: cannot write the run log: {exc.strerror or exc}") from exc
        self._writer = Writer(
            self._file,
            chunk_size=CHUNK_SIZE_BYTES,
            compression=CompressionType.ZSTD,
            index_types=IndexType.ALL,
        )
        self._writer.start(profile="", library=LIBRARY)
        if metadata is not None:
            self._writer.add_metadata(METADATA_NAME, dict(metadata))
        self._file.flush()
        self._topics: dict[str, _Topic] = {}
        self._schema_ids: dict[type, int] = {}
        self._count = 0
        self._closed = False
        self._next_flush = _monotonic() + self._flush_interval_s

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._count

    def add_topic(self, topic: str, msg_type: type) -> None:
        """Register ``topic`` carrying ``msg_type``; again with the same type is a no-op."""
        self._check_open()
        known = self._topics.get(topic)
        if known is not None:
            if known.cls is not msg_type:
                raise ValueError(
                    f"run log topic {topic!r} carries {_schema_name(known.cls)}, not {_type_name(msg_type)}"
                )
            return
        schema = json_schema(msg_type)  # TypeError for a field type the log cannot hold
        codec = _message_codec(msg_type)
        schema_id = self._schema_ids.get(msg_type)
        if schema_id is None:
            data = json.dumps(schema, separators=(",", ":")).encode()
            schema_id = self._writer.register_schema(codec.name, SchemaEncoding.JSONSchema, data)
            self._schema_ids[msg_type] = schema_id
        channel_id = self._writer.register_channel(topic, MessageEncoding.JSON, schema_id)
        self._topics[topic] = _Topic(channel_id, msg_type, codec.to_bytes)

    def write(self, topic: str, message: object, *, log_time_s: float, publish_time_s: float | None = None) -> None:
        """Append ``message`` to ``topic`` at ``log_time_s`` (app clock, seconds)."""
        try:
            entry = self._topics[topic]
        except KeyError:
            raise KeyError(f"run log topic {topic!r} was not added") from None
        if message.__class__ is not entry.cls and not isinstance(message, entry.cls):
            raise TypeError(
                f"run log topic {topic!r} carries {_schema_name(entry.cls)}, not {type(message).__qualname__}"
            )
        if self._closed:
            raise ValueError(f"{self.path}: the run log is closed")
        try:
            data = entry.to_bytes(message)
        except (TypeError, ValueError, AttributeError, OverflowError, KeyError) as exc:
            raise TypeError(f"run log topic {topic!r}: cannot encode a {type(message).__qualname__}: {exc}") from exc
        if log_time_s.__class__ is float and 0.0 <= log_time_s < 1e10:
            log_ns = round(log_time_s * 1e9)
        else:
            log_ns = _time_ns(log_time_s, "log_time_s")
        publish_ns = log_ns if publish_time_s is None else _time_ns(publish_time_s, "publish_time_s")
        entry.sequence = (entry.sequence + 1) & 0xFFFFFFFF
        self._writer.add_message(entry.channel_id, log_ns, data, publish_ns, entry.sequence)
        self._count += 1
        if _monotonic() >= self._next_flush:
            self.flush()

    def flush(self) -> None:
        """Put everything written so far into the file (the chunk in progress is closed)."""
        self._check_open()
        self._writer.flush()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated
        self._next_flush = _monotonic() + self._flush_interval_s

    def close(self) -> None:
        """Write the summary and footer and close the file; closing again does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]
        finally:
            self._file.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the run log is closed")

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


# --- reading ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class LoggedMessage:
    """One message read back: its topic, its times (seconds, to the nanosecond) and the message."""

    topic: str
    log_time_s: float
    publish_time_s: float
    message: Any


def _open(path: Path) -> BinaryIO | None:
    """``path`` opened after its magic, None for a file cut inside the magic; RunLogError if not MCAP."""
    try:
        f: BinaryIO = open(path, "rb")  # noqa: SIM115 (the callers close it)
    except FileNotFoundError:
        raise RunLogError(f"{path}: no such run log") from None
    except OSError as exc:
        raise RunLogError(f"{path}: cannot read the run log: {exc.strerror or exc}") from None
    magic = f.read(len(_MAGIC))
    if not _MAGIC.startswith(magic):
        f.close()
        raise RunLogError(f"{path}: not an MCAP file")
    if len(magic) < len(_MAGIC):
        f.close()
        return None
    return f


def _decompress(path: Path, compression: str, data: memoryview, size: int, complete: bool) -> bytes | memoryview:
    if compression == "":
        return data
    try:
        if compression == "zstd":
            if complete:
                return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)  # the whole blocks
        if compression == "lz4":
            import lz4.frame  # type: ignore[import-untyped]  # written by other tools only

            if complete:
                return bytes(lz4.frame.decompress(data))
            return bytes(lz4.frame.LZ4FrameDecompressor().decompress(data))
    except Exception as exc:  # zstandard.ZstdError, lz4's RuntimeError: the data is damaged
        if not complete:
            return b""
        raise RunLogError(f"{path}: a damaged {compression} chunk ({exc})") from exc
    raise RunLogError(f"{path}: chunk compression {compression!r} is not supported")


def _inner_records(data: bytes | memoryview) -> Iterator[tuple[int, memoryview]]:
    view = memoryview(data)
    end_of_data = len(view)
    offset = 0
    while offset + 9 <= end_of_data:
        opcode, length = _RECORD_HEAD.unpack_from(view, offset)
        start = offset + 9
        offset = start + length
        if offset > end_of_data:
            return  # cut off inside this record
        yield opcode, view[start:offset]


def _chunk_records(path: Path, body: memoryview, complete: bool) -> Iterator[tuple[int, memoryview]]:
    if len(body) < _CHUNK_HEAD.size:
        return
    _start, _end, size, _crc, name_length = _CHUNK_HEAD.unpack_from(body)
    offset = _CHUNK_HEAD.size + name_length
    if len(body) < offset + 8:
        return
    compression = str(body[_CHUNK_HEAD.size : offset], "utf-8", "replace")
    (length,) = _U64.unpack_from(body, offset)
    data = body[offset + 8 : offset + 8 + length]
    yield from _inner_records(_decompress(path, compression, data, size, complete and len(data) == length))


def _records(path: Path, f: BinaryIO, *, chunks: bool) -> Iterator[tuple[int, memoryview]]:
    """The data section's records (and those inside chunks, if ``chunks``) up to where the file ends.

    Yields schemas, channels, messages and metadata; stops at the end of the data section or at
    the first record that the file does not hold whole.
    """
    file_size = os.fstat(f.fileno()).st_size
    position = f.tell()
    while True:
        head = f.read(9)
        if len(head) < 9:
            return
        opcode, length = _RECORD_HEAD.unpack(head)
        position += 9
        available = file_size - position
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            return
        if opcode == Opcode.CHUNK and chunks:
            body = memoryview(f.read(min(length, available)))
            yield from _chunk_records(path, body, complete=len(body) == length)
            if len(body) < length:
                return
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA):
            if length > available:
                return
            body = memoryview(f.read(length))
            if len(body) < length:
                return
            yield opcode, body
        else:
            if length > available:
                return
            f.seek(length, io.SEEK_CUR)
        position += length


class _Fields:
    """Reads the fields of one record body in order (MCAP's little-endian primitives)."""

    def __init__(self, body: memoryview) -> None:
        self.body = body
        self.offset = 0

    def u16(self) -> int:
        (value,) = _U16.unpack_from(self.body, self.offset)
        self.offset += 2
        return int(value)

    def u32(self) -> int:
        (value,) = _U32.unpack_from(self.body, self.offset)
        self.offset += 4
        return int(value)

    def raw(self, length: int) -> memoryview:
        if self.offset + length > len(self.body):
            raise struct.error("record too short")
        value = self.body[self.offset : self.offset + length]
        self.offset += length
        return value

    def string(self) -> str:
        return str(self.raw(self.u32()), "utf-8")

    def string_map(self) -> dict[str, str]:
        end = self.u32() + self.offset
        result: dict[str, str] = {}
        while self.offset < end:
            key = self.string()
            result[key] = self.string()
        return result


@dataclasses.dataclass(slots=True)
class _ReadChannel:
    topic: str
    schema_id: int
    message_encoding: str
    wanted: bool
    codec: _MessageCodec | None = None


def _resolve_class(name: str, types_by_name: Mapping[str, type]) -> type | None:
    cls = types_by_name.get(name)
    if cls is not None or not name.startswith("avapp."):
        return cls
    parts = name.split(".")
    for split in range(len(parts) - 1, 0, -1):
        module = ".".join(parts[:split])
        try:
            obj: Any = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name is not None and (module == exc.name or module.startswith(exc.name + ".")):
                continue  # no such module: the name splits further left
            raise RunLogError(f"cannot import {module} for schema {name!r}: {exc}") from None
        except ImportError as exc:
            raise RunLogError(f"cannot import {module} for schema {name!r}: {exc}") from None
        for attr in parts[split:]:
            obj = getattr(obj, attr, None)
        if isinstance(obj, type) and dataclasses.is_dataclass(obj) and _schema_name(obj) == name:
            return obj
        return None
    return None


def read_messages(
    path: Path, topics: Collection[str] | None = None, *, types: Iterable[type] = ()
) -> Iterator[LoggedMessage]:
    """The messages of the run log at ``path`` (of ``topics`` only, if given), in file order.

    ``types``: message classes outside ``avapp`` to decode with (matched by schema name). A file
    that was cut off yields its complete messages and stops quietly.
    """
    path = Path(path)
    f = _open(path)  # a missing or foreign file raises here, not at the first next()
    if f is not None:
        f.close()
    types_by_name = {_schema_name(cls): cls for cls in types}
    return _read_messages(path, None if topics is None else frozenset(topics), types_by_name)


def _read_messages(
    path: Path, topics: frozenset[str] | None, types_by_name: Mapping[str, type]
) -> Iterator[LoggedMessage]:
    f = _open(path)
    if f is None:
        return
    schemas: dict[int, tuple[str, str]] = {}
    channels: dict[int, _ReadChannel] = {}
    with f:
        for opcode, body in _records(path, f, chunks=True):
            if opcode == Opcode.MESSAGE:
                try:
                    channel_id, _sequence, log_ns, publish_ns = _MESSAGE_HEAD.unpack_from(body)
                except struct.error:
                    raise RunLogError(f"{path}: a message record too short to hold a message") from None
                channel = channels.get(channel_id)
                if channel is None:
                    raise RunLogError(f"{path}: a message on channel {channel_id}, which is not defined before it")
                if not channel.wanted:
                    continue
                codec = channel.codec or _channel_codec(path, channel, schemas, types_by_name)
                try:
                    message = codec.from_json(_json_loads(str(body[_MESSAGE_HEAD.size :], "utf-8")))
                except (KeyError, TypeError, ValueError) as exc:
                    raise RunLogError(
                        f"{path}: a message on {channel.topic!r} at {log_ns / 1e9:.9f} s does not decode as "
                        f"{codec.name} (did the class change since the run?): {type(exc).__name__}: {exc}"
                    ) from None
                yield LoggedMessage(channel.topic, log_ns / 1e9, publish_ns / 1e9, message)
            elif opcode == Opcode.CHANNEL:
                fields = _Fields(body)
                try:
                    channel_id, schema_id = fields.u16(), fields.u16()
                    topic, encoding = fields.string(), fields.string()
                except (struct.error, UnicodeDecodeError):
                    raise RunLogError(f"{path}: a damaged channel record") from None
                wanted = topics is None or topic in topics
                channels[channel_id] = _ReadChannel(topic, schema_id, encoding, wanted)
            elif opcode == Opcode.SCHEMA:
                fields = _Fields(body)
                try:
                    schema_id = fields.u16()
                    schemas[schema_id] = (fields.string(), fields.string())
                except (struct.error, UnicodeDecodeError):
                    raise RunLogError(f"{path}: a damaged schema record") from None


def _channel_codec(
    path: Path, channel: _ReadChannel, schemas: Mapping[int, tuple[str, str]], types_by_name: Mapping[str, type]
) -> _MessageCodec:
    name, schema_encoding = schemas.get(channel.schema_id, ("", ""))
    if channel.message_encoding != MessageEncoding.JSON or schema_encoding != SchemaEncoding.JSONSchema:
        raise RunLogError(
            f"{path}: topic {channel.topic!r} is {channel.message_encoding or 'unencoded'} with schema "
            f"{name!r} ({schema_encoding or 'none'}), not a run log's json with a jsonschema"
        )
    cls = _resolve_class(name, types_by_name)
    if cls is None:
        raise RunLogError(
            f"{path}: topic {channel.topic!r} holds {name!r}, which is not a message class of avapp "
            "(pass other classes with types=...)"
        )
    try:
        channel.codec = _message_codec(cls)
    except TypeError as exc:
        raise RunLogError(f"{path}: topic {channel.topic!r}: {exc}") from None
    return channel.codec


def _summary_counts(path: Path, f: BinaryIO) -> dict[str, int] | None:
    """Messages per topic from the summary of a closed file; None where there is none."""
    size = os.fstat(f.fileno()).st_size
    footer_size = 9 + 20 + len(_MAGIC)
    if size < len(_MAGIC) + footer_size:
        return None
    f.seek(size - footer_size)
    tail = f.read(footer_size)
    if tail[-len(_MAGIC) :] != _MAGIC or tail[0] != Opcode.FOOTER:
        return None
    (summary_start,) = _U64.unpack_from(tail, 9)
    if not 0 < summary_start < size - footer_size:
        return None
    f.seek(summary_start)
    summary = memoryview(f.read(size - footer_size - summary_start))
    topics: dict[int, str] = {}
    counts: dict[int, int] | None = None
    for opcode, body in _inner_records(summary):
        fields = _Fields(body)
        try:
            if opcode == Opcode.CHANNEL:
                channel_id, _schema_id = fields.u16(), fields.u16()
                topics[channel_id] = fields.string()
            elif opcode == Opcode.STATISTICS:
                fields.raw(8 + 2 + 4 + 4 + 4 + 4 + 8 + 8)
                end = fields.u32() + fields.offset
                counts = {}
                while fields.offset < end:
                    channel_id = fields.u16()
                    (counts[channel_id],) = _U64.unpack(fields.raw(8))
        except (struct.error, UnicodeDecodeError):
            raise RunLogError(f"{path}: a damaged summary") from None
    if counts is None or not counts.keys() <= topics.keys():
        return None  # no statistics, or channels left out of the summary: count by reading
    return {topic: counts.get(channel_id, 0) for channel_id, topic in topics.items()}


def topic_counts(path: Path) -> dict[str, int]:
    """Messages per topic (every topic of the file, 0 for one without messages); a cut file too."""
    path = Path(path)
    f = _open(path)
    if f is None:
        return {}
    with f:
        counts = _summary_counts(path, f)
        if counts is not None:
            return counts
        f.seek(len(_MAGIC))
        topics: dict[int, str] = {}
        by_channel: dict[int, int] = {}
        for opcode, body in _records(path, f, chunks=True):
            if opcode == Opcode.MESSAGE and len(body) >= _MESSAGE_HEAD.size:
                (channel_id,) = _U16.unpack_from(body)
                by_channel[channel_id] = by_channel.get(channel_id, 0) + 1
            elif opcode == Opcode.CHANNEL:
                fields = _Fields(body)
                try:
                    channel_id, _schema_id = fields.u16(), fields.u16()
                    topics[channel_id] = fields.string()
                except (struct.error, UnicodeDecodeError):
                    raise RunLogError(f"{path}: a damaged channel record") from None
    return {topic: by_channel.get(channel_id, 0) for channel_id, topic in topics.items()}


def read_metadata(path: Path) -> dict[str, str]:
    """The run's ``"avapp.run"`` metadata; {} if the file has none (or was cut before it)."""
    path = Path(path)
    f = _open(path)
    if f is None:
        return {}
    with f:
        for opcode, body in _records(path, f, chunks=False):
            if opcode != Opcode.METADATA:
                continue
            fields = _Fields(body)
            try:
                if fields.string() == METADATA_NAME:
                    return fields.string_map()
            except (struct.error, UnicodeDecodeError):
                raise RunLogError(f"{path}: a damaged metadata record") from None
    return {}


__all__ = [
    "CHUNK_SIZE_BYTES",
    "LIBRARY",
    "METADATA_NAME",
    "LoggedMessage",
    "RunLogError",
    "RunLogWriter",
    "json_schema",
    "read_messages",
    "read_metadata",
    "topic_counts",
]
