"""Typed settings: field metadata, loading TOML tables into frozen dataclasses, rendering them.

A setting is a dataclass field made with ``setting``: its type, unit, allowed
range or choices and a help line live in that one place. ``Settings`` (the
base of every config and parameter dataclass) checks them whenever an object
is constructed, so a parameter object built in code is held to the same
ranges as one loaded from ``config.toml``; a class adds its cross-field
checks in ``validate()``.

Loading (``build``) checks every key of a table against the dataclass: an
unknown key, a wrong type or an out-of-range value raises ``ConfigError``
with one line naming the source (the file, or ``--set TEXT``) and the dotted
key. ``render_toml`` writes the TOML text of an object: every key with its
value, unit and help.
"""

from __future__ import annotations

import codecs
import dataclasses
import math
import sys
import textwrap
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from avapp.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on the 3.10 pins
    import tomli as tomllib

_MISSING = dataclasses.MISSING
# The metadata key that marks a field as a setting (a TOML key) or a table.
_SETTING = "setting"
_TABLE = "table"


def setting(
    default: Any = _MISSING,
    *,
    unit: str = "",
    min: float | None = None,
    max: float | None = None,
    above: float | None = None,
    below: float | None = None,
    choices: tuple[str, ...] | None = None,
    help: str = "",
) -> Any:
    """A dataclass field that is one config key: its unit, allowed range and help text.

    Without ``default`` the field is required (each profile must choose it).
    ``min``/``max`` are inclusive bounds, ``above``/``below`` exclusive ones;
    ``unit`` "1" means dimensionless.
    """
    meta = {
        _SETTING: True,
        "unit": unit,
        "min": min,
        "max": max,
        "above": above,
        "below": below,
        "choices": choices,
        "help": help,
    }
    if default is _MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def section(help: str = "") -> dict[str, Any]:
    """The metadata of a field that is a sub-table (a dataclass, or a dict of them by name).

    ``dataclasses.field(default_factory=..., metadata=section("..."))``; ``help``
    is the table's comment in the rendered TOML. For a dict its first line
    titles the group and the other lines are printed under it as written.
    """
    return {_TABLE: True, "help": help}


class FieldError(ConfigError):
    """A field of a settings object is invalid: ``field`` names it, ``reason`` says why (one line).

    The loader reports it under the dotted key of the field; built in code, the
    message names the class and the field.
    """

    def __init__(self, owner: str, field: str, reason: str) -> None:
        super().__init__(f"{owner}.{field}: {reason}" if owner else f"{field}: {reason}")
        self.field = field
        self.reason = reason


def invalid(obj: object, field: str, reason: str) -> FieldError:
    """The ``FieldError`` for ``field`` of ``obj``, for a ``validate()`` to raise."""
    return FieldError(type(obj).__name__, field, reason)


class Settings:
    """Base of the config and parameter dataclasses: every setting is checked on construction.

    Ranges, choices and types come from the fields' ``setting`` metadata (see
    ``check_settings``); ``validate()`` holds a class's cross-field checks.
    """

    __slots__ = ()

    def __post_init__(self) -> None:
        check_settings(self)

    def validate(self) -> None:
        """Cross-field checks: raise ``FieldError`` (see ``invalid``) naming the field. None here."""


_HINTS: dict[type[Any], dict[str, Any]] = {}


def _type_hints(cls: type[Any]) -> dict[str, Any]:
    """``typing.get_type_hints(cls)``, once per class (objects are checked on every construction)."""
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


def is_setting(fld: dataclasses.Field[Any]) -> bool:
    return bool(fld.metadata.get(_SETTING))


def is_table(fld: dataclasses.Field[Any]) -> bool:
    return bool(fld.metadata.get(_TABLE))


def check_settings(obj: Any) -> None:
    """Raise ``FieldError`` for the first setting of ``obj`` of the wrong type or out of its range."""
    hints = _type_hints(type(obj))
    for fld in dataclasses.fields(obj):
        if is_setting(fld):
            reason = setting_problem(hints[fld.name], fld.metadata, getattr(obj, fld.name))
            if reason is not None:
                raise FieldError(type(obj).__name__, fld.name, reason)


def setting_problem(tp: Any, meta: Mapping[str, Any], value: Any) -> str | None:
    """Why ``value`` is not allowed for a setting of type ``tp`` with metadata ``meta``; None if it is."""
    reason = _type_problem(tp, value)
    if reason is not None or isinstance(value, bool):
        return reason
    choices = meta.get("choices")
    if isinstance(value, str):
        if choices is not None and value not in choices:
            return f"must be one of {', '.join(choices)}; got {value!r}"
        if choices is None and not value:
            return "must not be empty"
        return None
    if not isinstance(value, (int, float)):
        return None
    unit = f" {meta['unit']}" if meta.get("unit") not in (None, "", "1") else ""
    low, high, above, below = (meta.get(bound) for bound in ("min", "max", "above", "below"))
    for limit, rule, holds in (
        (low, ">=", low is None or value >= low),
        (high, "<=", high is None or value <= high),
        (above, ">", above is None or value > above),
        (below, "<", below is None or value < below),
    ):
        if not holds:
            return f"must be {rule} {limit}{unit}, got {value!r}"
    return None


def _type_problem(tp: Any, value: Any) -> str | None:
    """Why ``value`` is not of the scalar type ``tp`` (an int passes as a float); None if it is."""
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"expected a number, got {_describe(value)}"
        if not math.isfinite(value):
            return f"must be finite, got {value!r}"
    elif tp is int and (isinstance(value, bool) or not isinstance(value, int)):
        return f"expected an integer, got {_describe(value)}"
    elif tp is bool and not isinstance(value, bool):
        return f"expected true or false, got {_describe(value)}"
    elif tp is str and not isinstance(value, str):
        return f"expected a string, got {_describe(value)}"
    return None


def require(ok: bool, name: str, value: object, rule: str) -> None:
    """Raise ``ConfigError`` naming ``name`` unless ``ok`` holds and a numeric value is finite.

    For arguments that are not settings (a controller's vehicle geometry).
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


# An override's text is shown whole up to this many characters, then cut.
_MAX_SHOWN_OVERRIDE = 80


def override_label(text: str) -> str:
    """``--set TEXT`` as errors name it: one line, a very long TEXT cut short."""
    shown = text if len(text) <= _MAX_SHOWN_OVERRIDE else f"{text[:_MAX_SHOWN_OVERRIDE]}...({len(text)} characters)"
    if any(_breaks_line(c) for c in shown):
        shown = repr(shown)
    return f"--set {shown}"


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``section.key=value``; the value is read as TOML, else as a bare string.

    Errors name ``--set TEXT`` (one line): no ``=`` or an empty key part, a
    control character in the key, a value TOML cannot hold (an integer of
    more digits than Python converts, or outside TOML's 64 bits; arrays
    nested too deeply).
    """
    label = override_label(text)
    key, sep, raw = text.partition("=")
    parts = [p.strip() for p in key.strip().split(".")]
    if not sep or not all(parts):
        raise ConfigError(f"{label}: expected section.key=value")
    dotted = ".".join(parts)
    if any(_breaks_line(c) for c in dotted):
        raise ConfigError(f"{label}: control character in the key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    except RecursionError as exc:
        raise ConfigError(f"{label}: {dotted}: arrays or tables nested too deeply") from exc
    except ValueError as exc:  # an integer literal of more than sys.get_int_max_str_digits() digits
        reason = str(exc).split(";")[0].replace("\n", " ")
        raise ConfigError(f"{label}: {dotted}: a value that cannot be read: {reason}") from exc
    _check_toml_values(label, _nest(parts, value), ConfigError)
    return parts, value


def _nest(parts: Sequence[str], value: Any) -> dict[str, Any]:
    """``{"a": {"b": value}}`` for ``["a", "b"]``."""
    nested: Any = value
    for part in reversed(parts):
        nested = {part: nested}
    result: dict[str, Any] = nested
    return result


def apply_overrides(base: Any, overrides: Sequence[str]) -> Any:
    """``base`` (a valid settings object) with each ``section.key=value`` of ``overrides`` applied in turn.

    An override that names an unknown key, has the wrong type or is out of
    range raises ``ConfigError`` naming ``--set TEXT``. Cross-field checks run
    once all are applied (so that ``--set`` can change two keys that must
    agree); a failure names the overrides under the object that failed.
    """
    config = base
    applied: list[tuple[str, str]] = []
    for text in overrides:
        parts, value = parse_override(text)
        label = override_label(text)
        config = build(type(base), _nest(parts, value), config, key="", source=label, validate=False)
        applied.append((".".join(parts), label))
    if applied:

        def blame(owner: str, key: str) -> str:
            for scope in (key, owner):
                labels = [label for name, label in applied if _within(name, scope) or _within(scope, name)]
                if labels:
                    return ", ".join(dict.fromkeys(labels))
            return ", ".join(dict.fromkeys(label for _, label in applied))

        validate_tree(config, key="", blame=blame)
    return config


def _within(key: str, scope: str) -> bool:
    """Whether dotted ``key`` is ``scope`` or below it (everything is below the root "")."""
    return not scope or key == scope or key.startswith(scope + ".")


def validate_tree(obj: Any, *, key: str, blame: Callable[[str, str], str]) -> None:
    """Run ``validate()`` of ``obj`` and of every settings object below it, innermost first.

    ``blame(owner_key, failing_key)`` gives the source named in the error.
    """
    for fld in dataclasses.fields(obj):
        value = getattr(obj, fld.name)
        sub = _join(key, fld.name)
        if dataclasses.is_dataclass(value):
            validate_tree(value, key=sub, blame=blame)
        elif isinstance(value, dict):
            for name, item in value.items():
                if dataclasses.is_dataclass(item):
                    validate_tree(item, key=_join(sub, name), blame=blame)
    _run_validate(obj, key=key, blame=blame)


def _run_validate(obj: Any, *, key: str, blame: Callable[[str, str], str]) -> None:
    validate = getattr(obj, "validate", None)
    if not callable(validate):
        return
    try:
        validate()
    except FieldError as exc:
        failing = _join(key, exc.field)
        raise ConfigError(f"{blame(key, failing)}: {failing}: {exc.reason}") from exc
    except ConfigError as exc:
        where = f"{key}: " if key else ""
        raise ConfigError(f"{blame(key, key)}: {where}{exc}") from exc


def build(
    cls: type[Any], data: Mapping[str, Any], default: Any, *, key: str, source: str, validate: bool = True
) -> Any:
    """Build dataclass ``cls`` from the table ``data`` on top of ``default`` (an instance or None).

    Keys missing from ``data`` keep ``default``'s values (the class defaults
    when ``default`` is None; a required field then raises "missing key").
    ``validate=False`` skips the cross-field checks (``apply_overrides`` runs
    them at the end).
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: {key}: expected a table, got {_describe(data)}")
    hints = _type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for name in data:
        if name not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{source}: {_join(key, name)}: unknown key (known: {known})")
    values: dict[str, Any] = {}
    for name, fld in fields.items():
        dotted = _join(key, name)
        fallback = _default_of(fld, default)
        if name in data:
            values[name] = _convert(hints[name], data[name], fallback, key=dotted, source=source, validate=validate)
        elif fallback is _MISSING:
            raise ConfigError(f"{source}: {dotted}: missing key")
        else:
            values[name] = fallback
    try:
        obj = cls(**values)
        if not isinstance(obj, Settings):
            check_settings(obj)
    except FieldError as exc:
        raise ConfigError(f"{source}: {_join(key, exc.field)}: {exc.reason}") from exc
    if validate:
        _run_validate(obj, key=key, blame=lambda owner, failing: source)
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


def _convert(tp: Any, value: Any, default: Any, *, key: str, source: str, validate: bool) -> Any:
    origin = typing.get_origin(tp)
    if tp in (float, int, bool, str):
        reason = _type_problem(tp, value)
        if reason is not None:
            raise ConfigError(f"{source}: {key}: {reason}")
        return float(value) if tp is float else value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        base = default if default is not _MISSING else None
        return build(tp, value, base, key=key, source=source, validate=validate)
    if origin is dict:
        _, item_type = typing.get_args(tp)
        if not isinstance(value, Mapping):
            raise ConfigError(f"{source}: {key}: expected a table, got {_describe(value)}")
        merged: dict[str, Any] = dict(default) if isinstance(default, dict) else {}
        for name, sub in value.items():
            base = merged.get(name)
            merged[name] = _convert(
                item_type,
                sub,
                base if base is not None else _MISSING,
                key=_join(key, name),
                source=source,
                validate=validate,
            )
        return merged
    if origin in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp):
        (inner,) = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(inner, value, default, key=key, source=source, validate=validate)
    raise TypeError(f"{key}: unsupported config type {tp!r}")  # a bug in avapp, not in the file


# --- rendering ----------------------------------------------------------------

# Rendered lines are wrapped at this width where a comment allows; a key's
# comment starts at least at this column.
_RENDER_WIDTH = 120
_MIN_COMMENT_COLUMN = 25
_BANNER_WIDTH = 78


def render_toml(obj: Any, *, preamble: str, notes: Mapping[str, str]) -> str:
    """The TOML text of settings object ``obj``: every key with its value, unit and help.

    ``preamble`` opens the file as comment lines. Each table is a section
    (``[dotted.key]``) whose comment is the table's help followed by
    ``notes[dotted key]`` if given; each key's line ends in ``# unit, help``, aligned per
    section. A dict of tables starts with a banner from its help. Loading the
    text gives back an object equal to ``obj``.
    """
    lines = [f"# {line}".rstrip() for line in preamble.splitlines()]
    _render_object(lines, obj, key="", comment="", notes=notes)
    return "\n".join(lines) + "\n"


def _render_object(lines: list[str], obj: Any, *, key: str, comment: str, notes: Mapping[str, str]) -> None:
    hints = _type_hints(type(obj))
    fields = [f for f in dataclasses.fields(obj) if f.init]
    rows = [
        (f"{f.name} = {_toml_value(hints[f.name], getattr(obj, f.name), key=_join(key, f.name))}", _comment(f))
        for f in fields
        if is_setting(f)
    ]
    if rows:
        header = f"[{key}]"
        column = max(_MIN_COMMENT_COLUMN, *(len(text) + 2 for text, _ in rows), len(header) + 2)
        lines.append("")
        lines.extend(_with_comment(header, comment, column))
        for text, note in rows:
            lines.extend(_with_comment(text, note, column))
    for fld in fields:
        if not is_table(fld):
            continue
        value = getattr(obj, fld.name)
        sub = _join(key, fld.name)
        help_text = str(fld.metadata.get("help", ""))
        if isinstance(value, dict):
            title, _, body = help_text.partition("\n")
            if title:
                lines.append("")
                lines.append(f"# --- {title} ".ljust(_BANNER_WIDTH, "-"))
                lines.extend(f"# {line}".rstrip() for line in body.splitlines())
            for name, item in value.items():
                entry = _join(sub, name)
                _render_object(lines, item, key=entry, comment=notes.get(entry, ""), notes=notes)
        else:
            note = notes.get(sub, "")
            comment = f"{help_text}: {note}" if help_text and note else help_text or note
            _render_object(lines, value, key=sub, comment=comment, notes=notes)


def _comment(fld: dataclasses.Field[Any]) -> str:
    unit = str(fld.metadata.get("unit") or "")
    help_text = str(fld.metadata.get("help") or "")
    return ", ".join(part for part in (unit, help_text) if part)


def _with_comment(text: str, comment: str, column: int) -> list[str]:
    """``text`` with ``# comment`` from ``column`` on, wrapped onto aligned comment lines."""
    if not comment:
        return [text]
    width = max(_RENDER_WIDTH - column - 2, 30)
    wrapped = textwrap.wrap(comment, width, break_long_words=False, break_on_hyphens=False)
    first, *rest = wrapped
    return [f"{text.ljust(column)}# {first}", *(f"{' ' * column}# {line}" for line in rest)]


def _toml_value(tp: Any, value: Any, *, key: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if tp is float and isinstance(value, (int, float)) and math.isfinite(value):
        return repr(float(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return _toml_string(value)
    raise TypeError(f"{key}: cannot render {value!r} as TOML")  # a bug in avapp: a non-finite or odd default


def _toml_string(value: str) -> str:
    """A TOML basic string: backslash, quote and control characters escaped."""
    out = []
    for char in value:
        if char in '"\\':
            out.append("\\" + char)
        elif ord(char) < 0x20 or ord(char) == 0x7F:
            out.append(f"\\u{ord(char):04x}")
        else:
            out.append(char)
    return '"' + "".join(out) + '"'
