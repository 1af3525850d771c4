"""TOML files that cannot be read or are not text: one error line naming the path, never a traceback.

``read_toml`` reads both ``config.toml`` (``ConfigError``) and scenarios
(``ScenarioError``), so each case is checked through all three entry points.
"""

from __future__ import annotations

import builtins
import codecs
import os
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from avapp.config import Config, load_config
from avapp.configload import MAX_TOML_BYTES, read_toml
from avapp.errors import ConfigError, ScenarioError
from avapp.sim.scenario import load_scenario

SCENARIO = b"""description = "ok"
vehicle = "r2g"
top_speed_mps = 1.0
max_duration_s = 10.0
goal_tolerance_m = 0.2
[route]
waypoints = [[0.0, 0.0], [2.0, 0.0]]
"""

LOADERS: list[tuple[str, Callable[[str], Any], type[ConfigError]]] = [
    ("read_toml", read_toml, ConfigError),
    ("load_config", load_config, ConfigError),
    ("load_scenario", load_scenario, ScenarioError),
]
LOADER_IDS = [name for name, _, _ in LOADERS]


def one_line_error(load: Callable[[str], Any], error: type[ConfigError], path: Path | str) -> str:
    """The message ``load(path)`` raises, checked: ``error``, one line, naming ``path``."""
    with pytest.raises(error) as info:
        load(str(path))
    assert type(info.value) is error
    message = str(info.value)
    assert "\n" not in message and len(message.splitlines()) == 1, message
    assert str(path) in message, message
    return message


def write_bytes(tmp_path: Path, data: bytes, name: str = "case.toml") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(("name", "load", "error"), LOADERS, ids=LOADER_IDS)
def test_directory(tmp_path: Path, name: str, load: Callable[[str], Any], error: type[ConfigError]) -> None:
    path = tmp_path / "config.toml"
    path.mkdir()
    assert "is a directory" in one_line_error(load, error, path)


@pytest.mark.skipif(
    os.name != "posix" or os.geteuid() == 0,
    reason="root reads a file whatever its mode bits, so chmod 000 cannot make it unreadable",
)
@pytest.mark.parametrize(("name", "load", "error"), LOADERS, ids=LOADER_IDS)
def test_unreadable_file(tmp_path: Path, name: str, load: Callable[[str], Any], error: type[ConfigError]) -> None:
    path = write_bytes(tmp_path, SCENARIO)
    path.chmod(0)
    try:
        assert "permission denied" in one_line_error(load, error, path)
    finally:
        path.chmod(0o644)


@pytest.mark.parametrize(("name", "load", "error"), LOADERS, ids=LOADER_IDS)
def test_permission_error_from_open(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str, load: Callable[[str], Any], error: type[ConfigError]
) -> None:
    # The same case for any user, root included: open() itself refuses.
    path = write_bytes(tmp_path, SCENARIO)
    real_open = builtins.open

    def refusing_open(file: Any, *args: Any, **kwargs: Any) -> Any:
        if str(file) == str(path):
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", refusing_open)
    assert "permission denied" in one_line_error(load, error, path)


@pytest.mark.parametrize(("name", "load", "error"), LOADERS, ids=LOADER_IDS)
def test_other_os_error(tmp_path: Path, name: str, load: Callable[[str], Any], error: type[ConfigError]) -> None:
    # A path through a file, as if it were a folder: ENOTDIR.
    path = write_bytes(tmp_path, SCENARIO) / "inner.toml"
    one_line_error(load, error, path)


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b'description = "caf\xe9"\n', "not UTF-8 text: byte 0xe9 at line 1, column 19"),
        (b"a = 1\nb = 2\n\xff\xfe\n", "byte 0xff at line 3, column 1"),
        (codecs.BOM_UTF16_LE + "a = 1\n".encode("utf-16-le"), "UTF-16"),
        (bytes(range(256)) * 4, "not UTF-8"),
    ],
    ids=["latin-1", "stray-bytes", "utf-16", "binary"],
)
@pytest.mark.parametrize(("name", "load", "error"), LOADERS, ids=LOADER_IDS)
def test_not_utf8(
    tmp_path: Path, name: str, load: Callable[[str], Any], error: type[ConfigError], data: bytes, words: str
) -> None:
    assert words in one_line_error(load, error, write_bytes(tmp_path, data))


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"a = 1\x00\n", "NUL byte at line 1, column 6"),
        (b"a = 1\nb = 'x\x00y'\n", "NUL byte at line 2, column 7"),
        (b"\x00" * 100, "NUL byte at line 1, column 1"),
    ],
)
@pytest.mark.parametrize(("name", "load", "error"), LOADERS, ids=LOADER_IDS)
def test_nul_bytes(
    tmp_path: Path, name: str, load: Callable[[str], Any], error: type[ConfigError], data: bytes, words: str
) -> None:
    assert words in one_line_error(load, error, write_bytes(tmp_path, data))


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"a = " + b"[" * 100_000 + b"]" * 100_000 + b"\n", "nested too deeply"),
        (b"a = 1" + b"0" * 5000 + b"\n", "not valid TOML"),
        (b"[section]\nbig = 99999999999999999999\n", "'section.big'"),
        (b'"bad\\nkey" = 1\n', "control character"),
        (b'[t]\n"x\\u2028y" = 1\n', "control character"),
        (b"a = \n", "not valid TOML"),
    ],
    ids=["deep-nesting", "5000-digit-integer", "integer-over-64-bits", "newline-in-key", "separator-in-key", "syntax"],
)
@pytest.mark.parametrize(("name", "load", "error"), LOADERS, ids=LOADER_IDS)
def test_parser_limits(
    tmp_path: Path, name: str, load: Callable[[str], Any], error: type[ConfigError], data: bytes, words: str
) -> None:
    assert words in one_line_error(load, error, write_bytes(tmp_path, data))


@pytest.mark.parametrize(("name", "load", "error"), LOADERS, ids=LOADER_IDS)
def test_too_large_file_refused_without_reading_it_whole(
    tmp_path: Path, name: str, load: Callable[[str], Any], error: type[ConfigError]
) -> None:
    path = tmp_path / "huge.toml"
    with path.open("wb") as handle:
        handle.truncate(4 * MAX_TOML_BYTES)  # sparse: 16 MiB of NUL bytes
    tracemalloc.start()
    try:
        message = one_line_error(load, error, path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "larger than" in message
    assert peak < 3 * MAX_TOML_BYTES


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="needs /dev/zero")
def test_endless_device_refused() -> None:
    tracemalloc.start()
    try:
        assert "larger than" in one_line_error(read_toml, ConfigError, "/dev/zero")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 * 1024 * 1024


@pytest.mark.parametrize(("name", "load", "error"), LOADERS, ids=LOADER_IDS)
def test_missing_file(tmp_path: Path, name: str, load: Callable[[str], Any], error: type[ConfigError]) -> None:
    one_line_error(load, error, tmp_path / "absent.toml")


@pytest.mark.parametrize("data", [b"", b"\n\n", b"# only a comment\n", b"   \t\n"])
def test_empty_config_is_all_defaults(tmp_path: Path, data: bytes) -> None:
    path = write_bytes(tmp_path, data)
    assert read_toml(str(path)) == {}
    assert load_config(path) == Config()


def test_empty_scenario_names_the_first_missing_key(tmp_path: Path) -> None:
    message = one_line_error(load_scenario, ScenarioError, write_bytes(tmp_path, b""))
    assert "'description': missing" in message


def test_utf8_text_loads_and_a_byte_order_mark_is_skipped(tmp_path: Path) -> None:
    text = SCENARIO.replace(b'"ok"', '"Straße, 1:10 — ok"'.encode())
    assert load_scenario(write_bytes(tmp_path, text, "plain.toml")).description == "Straße, 1:10 — ok"
    with_bom = write_bytes(tmp_path, codecs.BOM_UTF8 + text, "bom.toml")
    assert load_scenario(with_bom).description == "Straße, 1:10 — ok"
    assert read_toml(str(with_bom))["vehicle"] == "r2g"


def test_64_bit_integers_are_kept(tmp_path: Path) -> None:
    path = write_bytes(tmp_path, b"lo = -9223372036854775808\nhi = 9223372036854775807\n")
    assert read_toml(str(path)) == {"lo": -(2**63), "hi": 2**63 - 1}
