"""Typed loading of TOML tables into frozen dataclasses.

Used for ``config.toml``. Every key is checked against the dataclass: an
unknown key, a wrong type or an out-of-range value raises ``ConfigError``
with one line naming the file and the dotted key. Ranges and units live in
field metadata (see ``setting``); a dataclass may add cross-field checks in a
``validate()`` method that raises ``ConfigError``.
"""

from __future__ import annotations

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


def read_toml(path: str, *, error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """The TOML table in ``path``; a missing or malformed file raises ``error`` (one line)."""
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError as exc:
        raise error(f"{path}: file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}".replace("\n", " ")) from exc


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
