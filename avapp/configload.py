"""Typed loading of TOML tables into frozen dataclasses.

Used for ``config.toml``. Every key is checked against the dataclass: an
unknown key, a wrong type or an out-of-range value raises ``ConfigError``
with one line naming the file and the dotted key. Ranges and units live in
field metadata (see ``setting``); a dataclass may add cross-field checks in a
``validate()`` method that raises ``ConfigError``.
"""

from __future__ import annotations

import codecs
import dataclasses
import math
import sys
import types
import typing
from collections.abc import Mapping
from typing import Any

from avapp.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on the 3.10 pins
    import tomli as tomllib

_MISSING = dataclasses.MISSING


def setting(
    default: Any,
    *,
    unit: str = "",
    min: float | None = None,
    max: float | None = None,
    above: float | None = None,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A dataclass field with its unit and allowed range."""
    meta = {"unit": unit, "min": min, "max": max, "above": above, "choices": choices}
    return dataclasses.field(default=default, metadata=meta)


def require(ok: bool, name: str, value: object, rule: str) -> None:
    """Raise ``ConfigError`` naming ``name`` unless ``ok`` holds and a numeric value is finite.

    For the ``validate()`` of parameter dataclasses built outside the loader too.
    """
    finite = not isinstance(value, float) or math.isfinite(value)
    if not (ok and finite):
        raise ConfigError(f"{name} = {value!r} is out of range: must be {rule}")


# Largest TOML file read_toml accepts. config.toml is a few KB and the
# biggest shipped scenario ~5 KB; 4 MiB still holds a recorded route of
# ~100,000 waypoints, and a wrong path (a log, an image, /dev/zero) is refused
# after reading at most this much instead of being read whole.
MAX_TOML_BYTES = 4 * 1024 * 1024
# TOML integers are 64-bit signed (TOML 1.0, "Integer"); tomllib accepts any size.
_TOML_INT_MIN, _TOML_INT_MAX = -(2**63), 2**63 - 1


def read_toml(path: str, *, error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """The TOML table in ``path``; a file that cannot be read or parsed raises ``error`` (one line).

    Refused with a message naming ``path``: a missing file, a directory, a file
    without read permission or otherwise unreadable, more than
    ``MAX_TOML_BYTES``, bytes that are not UTF-8 (a UTF-8 byte order mark is
    skipped), NUL bytes, invalid TOML, nesting too deep for the parser, an
    integer outside 64 bits and a key with a control character. An empty file
    is the empty table.
    """
    text = _decode_toml_bytes(path, _read_toml_bytes(path, error), error)
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}".replace("\n", " ")) from exc
    except RecursionError as exc:
        raise error(f"{path}: not valid TOML: arrays or tables nested too deeply") from exc
    except ValueError as exc:  # an integer literal of more than sys.get_int_max_str_digits() digits
        reason = str(exc).split(";")[0].replace("\n", " ")
        raise error(f"{path}: not valid TOML: a value that cannot be read: {reason}") from exc
    _check_toml_values(path, table, error)
    return table


def _read_toml_bytes(path: str, error: type[ConfigError]) -> bytes:
    """At most ``MAX_TOML_BYTES`` of ``path``, else ``error`` naming why it cannot be read."""
    try:
        with open(path, "rb") as handle:
            data = handle.read(MAX_TOML_BYTES + 1)
    except FileNotFoundError as exc:
        raise error(f"{path}: file not found") from exc
    except IsADirectoryError as exc:
        raise error(f"{path}: is a directory, not a TOML file") from exc
    except PermissionError as exc:
        raise error(f"{path}: permission denied: cannot read the file") from exc
    except OSError as exc:
        raise error(f"{path}: cannot read the file: {exc.strerror or exc}") from exc
    except ValueError as exc:  # a NUL character in the path
        raise error(f"{path!r}: not a valid file path: {exc}") from exc
    if len(data) > MAX_TOML_BYTES:
        raise error(f"{path}: larger than {MAX_TOML_BYTES // (1024 * 1024)} MiB: not a config or scenario file")
    return data


def _decode_toml_bytes(path: str, data: bytes, error: type[ConfigError]) -> str:
    """``data`` as text: UTF-8 without NUL characters (TOML 1.0 requires UTF-8)."""
    if data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)) and not data.startswith(codecs.BOM_UTF8):
        raise error(f"{path}: UTF-16 text, not UTF-8: save the file as UTF-8")
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8) :]
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line, column = _line_column(data, exc.start)
        raise error(
            f"{path}: not UTF-8 text: byte 0x{data[exc.start]:02x} at line {line}, column {column}"
            " (a binary file, or text in another encoding: save it as UTF-8)"
        ) from exc
    nul = data.find(b"\0")
    if nul >= 0:
        line, column = _line_column(data, nul)
        raise error(f"{path}: NUL byte at line {line}, column {column}: a binary file, not TOML text")
    return text


def _line_column(data: bytes, offset: int) -> tuple[int, int]:
    """1-based line and byte column of ``offset`` in ``data``."""
    line_start = data.rfind(b"\n", 0, offset) + 1
    return data.count(b"\n", 0, offset) + 1, offset - line_start + 1


def _breaks_line(char: str) -> bool:
    """Whether ``char`` would break or garble a one-line message (control or line-separator character)."""
    return ord(char) < 0x20 or ord(char) == 0x7F or (char.isspace() and char != " ")


def _check_toml_values(path: str, table: dict[str, Any], error: type[ConfigError]) -> None:
    """Refuse integers outside 64 bits and keys with control characters, naming the dotted key."""
    stack: list[tuple[str, Any]] = [("", table)]
    while stack:
        key, value = stack.pop()
        if isinstance(value, dict):
            for name, item in value.items():
                if any(_breaks_line(c) for c in name):
                    raise error(f"{path}: key {_join(key, name)!r}: control character in a key name")
                stack.append((_join(key, name), item))
        elif isinstance(value, list):
            stack.extend((f"{key}[{i}]", item) for i, item in enumerate(value))
        elif isinstance(value, int) and not isinstance(value, bool) and not _TOML_INT_MIN <= value <= _TOML_INT_MAX:
            raise error(f"{path}: key '{key}': integer of {value.bit_length()} bits is outside TOML's 64 bits")


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``section.key=value``; the value is read as TOML, else as a bare string."""
    key, sep, raw = text.partition("=")
    parts = [p.strip() for p in key.strip().split(".")]
    if not sep or not all(parts):
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return parts, value


def apply_override(table: dict[str, Any], parts: list[str], value: Any, source: str) -> None:
    node = table
    for depth, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{source}: {'.'.join(parts[: depth + 1])}: is a value, not a table")
        node = child
    node[parts[-1]] = value


def build(cls: type[Any], table: Mapping[str, Any], default: Any, *, key: str, source: str) -> Any:
    """Build dataclass ``cls`` from ``table`` on top of ``default`` (an instance or None)."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: {key}: expected a table, got {_describe(table)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for name in table:
        if name not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{source}: {_join(key, name)}: unknown key (known: {known})")
    values: dict[str, Any] = {}
    for name, fld in fields.items():
        dotted = _join(key, name)
        fallback = _default_of(fld, default)
        if name in table:
            value = _convert(hints[name], table[name], fallback, key=dotted, source=source)
            _check_range(fld, value, key=dotted, source=source)
        elif fallback is _MISSING:
            raise ConfigError(f"{source}: {dotted}: missing key")
        else:
            value = fallback
        values[name] = value
    obj = cls(**values)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError as exc:
            raise ConfigError(f"{source}: {key}: {exc}") from exc
    return obj


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _default_of(fld: dataclasses.Field[Any], default: Any) -> Any:
    if default is not None:
        return getattr(default, fld.name)
    if fld.default is not _MISSING:
        return fld.default
    if fld.default_factory is not _MISSING:
        return fld.default_factory()
    return _MISSING


def _describe(value: Any) -> str:
    if isinstance(value, dict):
        return "a table"
    return f"{type(value).__name__} {value!r}"


def _convert(tp: Any, value: Any, default: Any, *, key: str, source: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {key}: expected a number, got {_describe(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{source}: {key}: must be finite, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: {key}: expected an integer, got {_describe(value)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {key}: expected true or false, got {_describe(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {key}: expected a string, got {_describe(value)}")
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return build(tp, value, default if default is not _MISSING else None, key=key, source=source)
    if origin is dict:
        _, item_type = typing.get_args(tp)
        if not isinstance(value, Mapping):
            raise ConfigError(f"{source}: {key}: expected a table, got {_describe(value)}")
        merged: dict[str, Any] = dict(default) if isinstance(default, dict) else {}
        for name, sub in value.items():
            base = merged.get(name)
            merged[name] = _convert(
                item_type, sub, base if base is not None else _MISSING, key=_join(key, name), source=source
            )
        return merged
    if origin in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp):
        (inner,) = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(inner, value, default, key=key, source=source)
    raise TypeError(f"{key}: unsupported config type {tp!r}")  # a bug in avapp, not in the file


def _check_range(fld: dataclasses.Field[Any], value: Any, *, key: str, source: str) -> None:
    meta = fld.metadata
    if not meta or isinstance(value, (dict, bool)) or dataclasses.is_dataclass(value):
        return
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{source}: {key}: must be one of {', '.join(choices)}; got {value!r}")
    if meta.get("min") is not None and value < meta["min"]:
        raise ConfigError(f"{source}: {key}: must be >= {meta['min']}{unit}, got {value!r}")
    if meta.get("max") is not None and value > meta["max"]:
        raise ConfigError(f"{source}: {key}: must be <= {meta['max']}{unit}, got {value!r}")
    if meta.get("above") is not None and value <= meta["above"]:
        raise ConfigError(f"{source}: {key}: must be > {meta['above']}{unit}, got {value!r}")
