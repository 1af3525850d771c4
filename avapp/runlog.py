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

Schemas and channels are written when their topic is added, in the data
section ahead of every message that needs them. Messages are grouped in
zstd-compressed chunks (with the CRC of their records), each followed by one
message index per topic in it. ``close()`` writes the summary (schemas,
channels, statistics, chunk and metadata indexes, summary offsets) and the
footer, so a finished file opens indexed; a file cut short by a crash has
neither, and is still read (below).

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
index that the summary will need, about 200 bytes per chunk (under 1 MB for
an hour of flushes every second).

Cost
----
The app writes about five messages per 10 ms tick, so ``write()`` is on the
simulator's hot path. A message's JSON text comes from one ``%`` template per
class, compiled when its topic is added (Python's shortest round-trip float
formatting is most of what is left); its record goes straight into the open
chunk, one ``struct`` pack, with its log time and offset appended to the
topic's message index. A chunk is compressed when it closes, with zstd level 1
(faster than zstd's default, and smaller on these records).
``benchmarks/runlog_write.py`` measures the cost per message, alone and in the
app.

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
import math
import numbers
import operator
import os
import struct
import time
import types
import typing
import zlib
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping
from json.encoder import encode_basestring
from pathlib import Path
from typing import Any, BinaryIO, TypeAlias

import zstandard
from mcap.opcode import Opcode
from mcap.well_known import MessageEncoding, SchemaEncoding

from avapp import __version__
from avapp.errors import AvappError

METADATA_NAME = "avapp.run"
LIBRARY = f"avapp {__version__}"
CHUNK_SIZE_BYTES = 1 << 20

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_pack_message = struct.Struct("<BQHIQQ").pack  # a Message record: opcode, length, then _MESSAGE_HEAD
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, length of the pairs
_CHUNK_HEAD_RECORD = struct.Struct("<BQQQQII4sQ")  # opcode, length, _CHUNK_HEAD, "zstd", records length
_ZSTD_LEVEL = 1  # faster than zstd's default (3), and smaller on these JSON records
_MESSAGE = int(Opcode.MESSAGE)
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
    to_text: Callable[[Any], str]  # the message's JSON text
    to_bytes: Callable[[Any], bytes]  # the same, UTF-8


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
    if x.__class__ is float and x - x != 0.0:  # a non-finite float (the templates' usual way here): no checks
        return '"nan"' if x != x else ('"inf"' if x > 0 else '"-inf"')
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


def _int_text(x: Any) -> str:
    return repr(_int_slow(x))


def _bytes_text(x: bytes) -> str:
    return f'"{_encode_bytes(x)}"'


_TEXT_NAMESPACE: dict[str, Any] = {
    "_float": float,
    "_int": int,
    "_repr": repr,
    "_isfinite": math.isfinite,
    "_float_text": _float_text_slow,
    "_int_slow": _int_slow,
    "_int_text": _int_text,
    "_bytes_text": _bytes_text,
    "_bool_text": _BOOL_TEXT,
    "_str_text": encode_basestring,
    "_dumps": _json_dumps,
}


def _text_of(tp: Any, expr: str, namespace: dict[str, Any], depth: int, *, as_str: bool) -> str:
    """Source of an expression that ``%s`` formats as the JSON text of ``expr``, a value of type ``tp``.

    With ``as_str`` the expression is that text (a ``str``), as the items of an array need: a float
    or an int is otherwise left for ``%`` to format. Names bound inside end in ``depth``, which
    grows with nesting, so that an inner value never rebinds the name of an outer one in use.
    """
    supertype = getattr(tp, "__supertype__", None)  # typing.NewType
    if supertype is not None:
        return _text_of(supertype, expr, namespace, depth, as_str=as_str)
    v = f"v{depth}"
    if tp is float:  # the hot path: one class test and one finiteness test, no call
        fast = f"_repr({v})" if as_str else v
        return f"({fast} if ({v} := {expr}).__class__ is _float and _isfinite({v}) else _float_text({v}))"
    if tp is int:
        if as_str:
            return f"(_repr({v}) if ({v} := {expr}).__class__ is _int else _int_text({v}))"
        return f"({v} if ({v} := {expr}).__class__ is _int else _int_slow({v}))"
    if tp is bool:
        return f"_bool_text[{expr}]"
    if tp is str:
        return f"_str_text({expr})"
    if tp is bytes:
        return f"_bytes_text({expr})"
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        table = f"_enum{len(namespace)}"
        namespace[table] = {member: _json_dumps(member.value) for member in tp}
        return f"{table}[{expr}]"
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        function = f"_object{len(namespace)}"
        namespace[function] = _message_codec(tp).to_text  # compiled (and checked) with the outer class
        return f"{function}({expr})"
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is tuple:
        item, item_name = args[0], f"i{depth}"
        if isinstance(item, type) and dataclasses.is_dataclass(item):
            text = _object_text(item, item_name, namespace, depth + 1)  # inline: no call per item
        else:
            text = _text_of(item, item_name, namespace, depth + 1, as_str=True)
        return f"('[' + ','.join([{text} for {item_name} in {expr}]) + ']')"
    # X | None (the only union that _codec lets through)
    (inner,) = [arg for arg in args if arg is not type(None)]
    o = f"o{depth}"
    if isinstance(inner, type) and dataclasses.is_dataclass(inner):
        text = _object_text(inner, o, namespace, depth + 1)
    else:
        text = _text_of(inner, o, namespace, depth + 1, as_str=as_str)
    return f"('null' if ({o} := {expr}) is None else {text})"


def _object_text(cls: type, var: str, namespace: dict[str, Any], depth: int) -> str:
    """Source of a ``str`` expression, the JSON object of the dataclass instance named ``var``."""
    hints = typing.get_type_hints(cls)
    keys: list[str] = []
    texts: list[str] = []
    for field in dataclasses.fields(cls):
        keys.append(json.dumps(field.name, ensure_ascii=False).replace("%", "%%") + ":%s")
        texts.append(_text_of(hints[field.name], f"{var}.{field.name}", namespace, depth, as_str=False))
    template = f"_template{len(namespace)}"
    namespace[template] = "{" + ",".join(keys) + "}"
    return f"({template} % ({''.join(text + ', ' for text in texts)}))"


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
    namespace: dict[str, Any] = {**_TEXT_NAMESPACE, "_cls": cls, "_float_slow": _float_slow}
    items: list[str] = []  # to_json: the field's JSON value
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
    text = _object_text(cls, "m", namespace, 0)  # validated above: every field type has a codec
    source = (
        "def to_json(m):\n"
        f"    return {{{', '.join(items)}}}\n"
        "def from_json(d):\n"
        f"    return _cls({', '.join(arguments)})\n"
        "def to_text(m):\n"
        f"    return {text}\n"
        "def to_bytes(m):\n"
        f"    return {text}.encode()\n"
    )
    exec(compile(source, f"<run log codec of {name}>", "exec"), namespace)
    schema = {
        "type": "object",
        "title": name,
        "properties": properties,
        "required": list(properties),
    }
    compiled = _MessageCodec(
        name, cls, schema, namespace["to_json"], namespace["from_json"], namespace["to_text"], namespace["to_bytes"]
    )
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
#
# The writer lays out every record itself, in MCAP's little-endian fields: each message straight
# into the open chunk (one struct pack, two appends to its topic's message index); the others,
# rare, from the same few helpers. The tests read every record back with mcap's own reader.


def _string(value: str) -> bytes:
    data = value.encode()
    return _U32.pack(len(data)) + data


def _record(opcode: int, *fields: bytes | bytearray) -> bytes:
    body = b"".join(fields)
    return _RECORD_HEAD.pack(opcode, len(body)) + body


def _string_map(mapping: Mapping[str, str]) -> bytes:
    entries = b"".join(_string(key) + _string(value) for key, value in mapping.items())
    return _U32.pack(len(entries)) + entries


@dataclasses.dataclass(slots=True)
class _Topic:
    channel_id: int
    cls: type
    to_bytes: Callable[[Any], bytes]
    count: int = 0  # messages written; the sequence of the last one is this modulo 2**32
    index: list[int] = dataclasses.field(default_factory=list)  # open chunk: log time, offset, log time, ...


def _time_ns(seconds: float, what: str) -> int:
    try:
        ns = round(seconds * 1e9)
    except (ValueError, OverflowError, TypeError):
        raise ValueError(f"{what} must be a finite time in seconds >= 0, got {seconds!r}") from None
    if not 0 <= ns <= _MAX_NS:
        raise ValueError(f"{what} must be a finite time in seconds >= 0, got {seconds!r}")
    return ns


def _message_index(channel_id: int, pairs: list[int]) -> bytes:
    """A MessageIndex record: the log time and chunk offset of each of a channel's messages."""
    return _MESSAGE_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 8 * len(pairs), channel_id, 8 * len(pairs)) + struct.pack(
        f"<{len(pairs)}Q", *pairs
    )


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
        self._topics: dict[str, _Topic] = {}
        self._schema_ids: dict[type, int] = {}
        self._closed = False
        self._position = 0  # bytes handed to self._file
        self._chunk = bytearray()  # the open chunk's records, uncompressed
        self._compressor = zstandard.ZstdCompressor(level=_ZSTD_LEVEL)
        # What the summary repeats or indexes:
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._chunk_indexes = bytearray()
        self._metadata_indexes = bytearray()
        self._chunk_count = 0
        self._start_ns = _MAX_NS
        self._end_ns = 0
        try:
            self._emit(_MAGIC + _record(Opcode.HEADER, _string(""), _string(LIBRARY)))
            if metadata is not None:
                offset = self._position
                record = _record(Opcode.METADATA, _string(METADATA_NAME), _string_map(metadata))
                self._emit(record)
                self._metadata_indexes += _record(
                    Opcode.METADATA_INDEX, _U64.pack(offset), _U64.pack(len(record)), _string(METADATA_NAME)
                )
            self._file.flush()
        except BaseException:
            self._file.close()
            raise
        self._next_flush = _monotonic() + self._flush_interval_s

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return sum(entry.count for entry in self._topics.values())

    @property
    def size_bytes(self) -> int:
        """The file's size so far, with the open chunk counted uncompressed (an upper bound)."""
        return self._position + len(self._chunk)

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
            schema_id = len(self._schema_ids) + 1
            if schema_id > 0xFFFF:
                raise ValueError(f"{self.path}: a run log holds at most {0xFFFF} message types")
            data = json.dumps(schema, separators=(",", ":")).encode()
            record = _record(
                Opcode.SCHEMA,
                _U16.pack(schema_id),
                _string(codec.name),
                _string(SchemaEncoding.JSONSchema),
                _U32.pack(len(data)),
                data,
            )
            self._emit(record)  # in the data section, ahead of every message that needs it
            self._schemas.append(record)
            self._schema_ids[msg_type] = schema_id
        channel_id = len(self._topics) + 1
        if channel_id > 0xFFFF:
            raise ValueError(f"{self.path}: a run log holds at most {0xFFFF} topics")
        record = _record(
            Opcode.CHANNEL,
            _U16.pack(channel_id),
            _U16.pack(schema_id),
            _string(topic),
            _string(MessageEncoding.JSON),
            _string_map({}),
        )
        self._emit(record)
        self._channels.append(record)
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
        count = entry.count + 1
        try:  # the record's head; struct checks the range of the times
            log_ns = round(log_time_s * 1e9)
            publish_ns = log_ns if publish_time_s is None else round(publish_time_s * 1e9)
            head = _pack_message(_MESSAGE, 22 + len(data), entry.channel_id, count & 0xFFFFFFFF, log_ns, publish_ns)
        except (ValueError, OverflowError, TypeError, struct.error):  # NaN, infinite, negative, not a number
            log_ns = _time_ns(log_time_s, "log_time_s")
            publish_ns = log_ns if publish_time_s is None else _time_ns(publish_time_s, "publish_time_s")
            head = _pack_message(_MESSAGE, 22 + len(data), entry.channel_id, count & 0xFFFFFFFF, log_ns, publish_ns)
        entry.count = count
        chunk = self._chunk
        index = entry.index
        index.append(log_ns)
        index.append(len(chunk))
        chunk += head
        chunk += data
        if len(chunk) >= CHUNK_SIZE_BYTES or _monotonic() >= self._next_flush:
            self.flush()

    def flush(self) -> None:
        """Put everything written so far into the file (the chunk in progress is closed)."""
        self._check_open()
        self._close_chunk()
        self._file.flush()
        self._next_flush = _monotonic() + self._flush_interval_s

    def close(self) -> None:
        """Write the summary and footer and close the file; closing again does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self._close_chunk()
            self._emit(_record(Opcode.DATA_END, _U32.pack(0)))  # 0: no data section CRC
            self._write_summary()
        finally:
            self._file.close()

    def _emit(self, data: bytes | bytearray | memoryview) -> None:
        self._file.write(data)
        self._position += len(data)

    def _close_chunk(self) -> None:
        """The open chunk into the file: the Chunk record, then a MessageIndex record per topic in it.

        Its ChunkIndex record is kept for the summary.
        """
        records = self._chunk
        if not records:
            return
        self._chunk = bytearray()
        indexed = [entry for entry in self._topics.values() if entry.index]
        start_ns = min(min(entry.index[0::2]) for entry in indexed)
        end_ns = max(max(entry.index[0::2]) for entry in indexed)
        indexes = [(entry.channel_id, _message_index(entry.channel_id, entry.index)) for entry in indexed]
        for entry in indexed:
            entry.index = []
        compressed = self._compressor.compress(records)
        chunk_start = self._position
        self._emit(
            _CHUNK_HEAD_RECORD.pack(
                Opcode.CHUNK,
                _CHUNK_HEAD_RECORD.size - 9 + len(compressed),
                start_ns,
                end_ns,
                len(records),
                zlib.crc32(records),
                4,
                b"zstd",
                len(compressed),
            )
        )
        self._emit(compressed)
        index_start = self._position
        offsets = bytearray()
        for channel_id, record in indexes:
            offsets += _U16.pack(channel_id) + _U64.pack(self._position)
            self._emit(record)
        self._chunk_indexes += _record(
            Opcode.CHUNK_INDEX,
            struct.pack("<QQQQ", start_ns, end_ns, chunk_start, index_start - chunk_start),
            _U32.pack(len(offsets)),
            offsets,
            _U64.pack(self._position - index_start),
            _string("zstd"),
            _U64.pack(len(compressed)),
            _U64.pack(len(records)),
        )
        self._chunk_count += 1
        self._start_ns = min(self._start_ns, start_ns)
        self._end_ns = max(self._end_ns, end_ns)

    def _write_summary(self) -> None:
        """The summary section (schemas, channels, statistics, chunk and metadata indexes) and the footer."""
        summary_start = self._position
        counts = b"".join(_U16.pack(e.channel_id) + _U64.pack(e.count) for e in self._topics.values() if e.count)
        statistics = _record(
            Opcode.STATISTICS,
            struct.pack(
                "<QHIIII",
                self.message_count,
                len(self._schemas),
                len(self._channels),
                0,  # attachments
                1 if self._metadata_indexes else 0,
                self._chunk_count,
            ),
            struct.pack("<QQ", self._start_ns if self._chunk_count else 0, self._end_ns),
            _U32.pack(len(counts)),
            counts,
        )
        groups = [
            (Opcode.SCHEMA, b"".join(self._schemas)),
            (Opcode.CHANNEL, b"".join(self._channels)),
            (Opcode.STATISTICS, statistics),
            (Opcode.CHUNK_INDEX, bytes(self._chunk_indexes)),
            (Opcode.METADATA_INDEX, bytes(self._metadata_indexes)),
        ]
        summary = bytearray()
        offsets = bytearray()
        for opcode, group in groups:
            if group:
                offsets += _record(
                    Opcode.SUMMARY_OFFSET,
                    struct.pack("<BQQ", opcode, summary_start + len(summary), len(group)),
                )
                summary += group
        summary_offset_start = summary_start + len(summary)
        summary += offsets
        footer_fields = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_fields, zlib.crc32(summary))
        self._emit(summary)
        self._emit(footer_fields + _U32.pack(crc) + _MAGIC)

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


# --- bounded recording: rotation, a cap, camera frames at a chosen rate -------------------------

# Topics published once at the start (what the run is): each new file of a rotated log repeats
# their messages, so that every file explains itself.
LATCHED_TOPICS = frozenset({"run_info", "route", "sim_scene"})
CAMERA_TOPIC_PREFIX = "camera_"


@dataclasses.dataclass(frozen=True)
class RecordingLimits:
    """How much a run records (``[logging]``); 0 for any limit is none.

    - ``max_file_mb``, ``max_file_age_s``: a new file (``log.1.mcap``, ``log.2.mcap``, ...) once
      the current one reaches this size or this age (of the app's clock);
    - ``max_total_mb``: the run's files together; past it the oldest files after the first (the
      run's start) are deleted;
    - ``camera_log_hz``: each camera's frames go into the log at most at this rate (they are
      JPEG, at ``drivers.camera_jpeg_quality``); the app still sees every frame.
    """

    max_file_mb: float = 0.0
    max_file_age_s: float = 0.0
    max_total_mb: float = 0.0
    camera_log_hz: float = 0.0

    @property
    def active(self) -> bool:
        return any(v > 0 for v in (self.max_file_mb, self.max_file_age_s, self.max_total_mb, self.camera_log_hz))

    @classmethod
    def of(cls, section: Any) -> RecordingLimits:
        """The limits of a config section that has these four keys (``Config.logging``)."""
        return cls(section.max_file_mb, section.max_file_age_s, section.max_total_mb, section.camera_log_hz)


def segment_path(path: Path, index: int) -> Path:
    """File ``index`` of a rotated log: ``log.mcap``, then ``log.1.mcap``, ``log.2.mcap``, ..."""
    path = Path(path)
    return path if index == 0 else path.with_name(f"{path.stem}.{index}{path.suffix}")


def run_log_segments(path: Path) -> list[Path]:
    """The files of the run log ``path`` (``RUN/log.mcap``) that exist, in order."""
    path = Path(path)
    found: list[tuple[int, Path]] = [(0, path)] if path.is_file() else []
    prefix = f"{path.stem}."
    for candidate in path.parent.glob(f"{path.stem}.*{path.suffix}"):
        middle = candidate.name[len(prefix) : len(candidate.name) - len(path.suffix)]
        if middle.isdigit():
            found.append((int(middle), candidate))
    return [p for _, p in sorted(found)]


class SegmentedRunLog:
    """A run log within ``RecordingLimits``: the ``RunLogWriter`` interface over rotated files."""

    def __init__(
        self,
        path: Path,
        limits: RecordingLimits,
        *,
        flush_interval_s: float = 1.0,
        metadata: Mapping[str, str] | None = None,
    ) -> None:
        self.path = Path(path)
        self.limits = limits
        self._flush_interval_s = flush_interval_s
        self._metadata = dict(metadata or {})
        self._types: dict[str, type] = {}
        self._latched: dict[str, tuple[object, float]] = {}
        self._last_frame_s: dict[str, float] = {}
        self.index = 0
        self.frames_skipped = 0  # camera frames left out by camera_log_hz
        self.deleted: list[Path] = []  # files removed to hold max_total_mb
        self._written_before = 0
        self._writer = self._open(0)
        self._segment_start_s: float | None = None

    def _open(self, index: int) -> RunLogWriter:
        metadata = {**self._metadata, "segment": str(index)}
        writer = RunLogWriter(
            segment_path(self.path, index), flush_interval_s=self._flush_interval_s, metadata=metadata
        )
        for topic, msg_type in self._types.items():
            writer.add_topic(topic, msg_type)
        return writer

    @property
    def message_count(self) -> int:
        return self._written_before + self._writer.message_count

    def add_topic(self, topic: str, msg_type: type) -> None:
        self._writer.add_topic(topic, msg_type)
        self._types[topic] = msg_type

    def write(self, topic: str, message: object, *, log_time_s: float, publish_time_s: float | None = None) -> None:
        limits = self.limits
        if limits.camera_log_hz > 0 and topic.startswith(CAMERA_TOPIC_PREFIX):
            last = self._last_frame_s.get(topic)
            # A frame is kept when a period has passed since the last kept one (1 % early still counts).
            if last is not None and log_time_s - last < 0.99 / limits.camera_log_hz:
                self.frames_skipped += 1
                return
            self._last_frame_s[topic] = log_time_s
        if self._segment_start_s is None:
            self._segment_start_s = log_time_s
        if self._due(log_time_s):
            self._rotate(log_time_s, publish_time_s)
        self._writer.write(topic, message, log_time_s=log_time_s, publish_time_s=publish_time_s)
        if topic in LATCHED_TOPICS:
            self._latched[topic] = (message, log_time_s)

    def _due(self, log_time_s: float) -> bool:
        limits = self.limits
        if limits.max_file_mb > 0 and self._writer.size_bytes >= limits.max_file_mb * 1e6:
            return True
        start = self._segment_start_s
        return limits.max_file_age_s > 0 and start is not None and log_time_s - start >= limits.max_file_age_s

    def _rotate(self, log_time_s: float, publish_time_s: float | None) -> None:
        self._written_before += self._writer.message_count
        self._writer.close()
        self.index += 1
        self._writer = self._open(self.index)
        self._segment_start_s = log_time_s
        for topic, (message, _) in self._latched.items():
            self._writer.write(topic, message, log_time_s=log_time_s, publish_time_s=publish_time_s)
        self._written_before -= len(self._latched)  # the repeats are not new messages
        self._hold_cap()

    def _hold_cap(self) -> None:
        cap = self.limits.max_total_mb * 1e6
        if cap <= 0:
            return
        closed = [p for p in run_log_segments(self.path) if p != segment_path(self.path, self.index)]
        total = sum(p.stat().st_size for p in closed) + self._writer.size_bytes
        # The first file (the run's start) stays; the oldest after it go first.
        for old in closed[1:]:
            if total <= cap:
                break
            total -= old.stat().st_size
            old.unlink()
            self.deleted.append(old)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> SegmentedRunLog:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def open_run_log(
    path: Path, *, limits: RecordingLimits | None = None, metadata: Mapping[str, str] | None = None
) -> RunLogWriter | SegmentedRunLog:
    """The run's log writer: one file, or rotated files within ``limits`` when any is set."""
    if limits is not None and limits.active:
        return SegmentedRunLog(path, limits, metadata=metadata)
    return RunLogWriter(path, metadata=metadata)


def read_run_messages(path: Path, topics: Collection[str] | None = None) -> Iterator[LoggedMessage]:
    """The messages of every file of the run log ``path`` in order (``read_messages`` over a rotated log).

    A later file's repeats of the latched topics are left out, unless the file before it is gone.
    """
    segments = run_log_segments(path)
    if not segments:
        yield from read_messages(path, topics)  # raises the missing file's one line
        return
    latest: dict[str, object] = {}
    for i, segment in enumerate(segments):
        for item in read_messages(segment, topics):
            if item.topic in LATCHED_TOPICS:
                if i > 0 and latest.get(item.topic) == item.message:
                    continue
                latest[item.topic] = item.message
            yield item
