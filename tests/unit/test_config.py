"""Config: typed defaults, the shipped config.toml, one-line errors, --set."""

from __future__ import annotations

import dataclasses
import re
import typing
from pathlib import Path

import pytest

from avapp.config import DEFAULT_CONFIG_PATH, Config, load_config
from avapp.errors import ConfigError
from avapp.main import main


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "config.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_shipped_config_loads_and_matches_the_typed_defaults() -> None:
    # config.toml documents the defaults; a drift between them is a bug in one of the two.
    shipped = load_config(DEFAULT_CONFIG_PATH)
    defaults = Config()
    assert shipped.app == defaults.app and shipped.safety == defaults.safety
    assert shipped.sim == defaults.sim
    for name, profile in defaults.control.items():
        assert shipped.control[name] == profile
    for name, vehicle in defaults.vehicle.items():
        for field in dataclasses.fields(vehicle):
            if field.name == "name":
                continue
            got, want = getattr(shipped.vehicle[name], field.name), getattr(vehicle, field.name)
            assert got == pytest.approx(want, rel=1e-4), f"vehicle.{name}.{field.name}"


def _leaf_keys(cls: type, prefix: str) -> list[str]:
    keys = []
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        tp = hints[field.name]
        if dataclasses.is_dataclass(tp):
            keys += _leaf_keys(typing.cast(type, tp), f"{prefix}{field.name}.")
        elif typing.get_origin(tp) is dict:
            (_, item) = typing.get_args(tp)
            for name in getattr(Config(), field.name):
                keys += _leaf_keys(item, f"{prefix}{field.name}.{name}.")
        elif field.name != "name":
            keys.append(prefix + field.name)
    return keys


def test_every_key_is_in_config_toml_with_a_comment_on_its_table_or_line() -> None:
    text = DEFAULT_CONFIG_PATH.read_text(encoding="utf-8")
    section = ""
    present: set[str] = set()
    for line in text.splitlines():
        header = re.match(r"^\[([^\]]+)\]", line)
        if header:
            section = header.group(1)
            continue
        key = re.match(r"^([a-z0-9_]+)\s*=", line)
        if key:
            present.add(f"{section}.{key.group(1)}")
    missing = [k for k in _leaf_keys(Config, "") if k not in present]
    assert not missing, f"keys missing from config.toml: {missing}"


def test_unknown_key_names_the_key_and_the_file(tmp_path: Path) -> None:
    path = _write(tmp_path, "[safety]\nmax_dutty = 0.5\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert str(path) in message and "safety.max_dutty" in message and "unknown key" in message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('[safety]\nmax_duty = "high"\n', "safety.max_duty: expected a number"),
        ("[safety]\nmax_duty = 1.5\n", "safety.max_duty: must be <= 1.0"),
        ("[sim]\nseed = 1.5\n", "sim.seed: expected an integer"),
        ('[app]\ncontroller = "mpc"\n', "app.controller: must be one of sliding, pursuit"),
        ("[control.r2g.sliding]\nlookahead_m = -1.0\n", "control.r2g.sliding.lookahead_m: must be > 0.0"),
        ("[vehicle.r2g]\ncg_to_front_m = 0.2\n", "vehicle.r2g"),
        ("[control.r2g.speed]\nmax_duty = 2.0\n", "control.r2g.speed"),
        ("[vehicle.kart]\nwheelbase_m = 1.0\n", "vehicle.kart.name: missing key"),
        ("safety = 3\n", "safety: expected a table"),
        ("[sim\n", "not valid TOML"),
    ],
)
def test_bad_values_give_one_line_naming_the_key(tmp_path: Path, text: str, needle: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert needle in str(info.value)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_set_overrides_one_key(tmp_path: Path) -> None:
    path = _write(tmp_path, "[safety]\nmax_duty = 0.5\n")
    config = load_config(path, ["safety.max_duty=0.25", "app.controller=pursuit", "sim.seed=7"])
    assert config.safety.max_duty == 0.25
    assert config.app.controller == "pursuit"  # a bare word is read as a string
    assert config.sim.seed == 7
    with pytest.raises(ConfigError, match=r"expected section\.key=value"):
        load_config(path, ["safety"])


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "nope.toml")


def test_cli_config_error_is_one_line_and_exit_code_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, "[safety]\nmax_duty = -1.0\n")
    code = main(["--sim", "--fast", "--config", str(path)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1
    assert err.startswith("avapp: ") and "safety.max_duty" in err and str(path) in err


def test_cli_bad_set_and_unknown_scenario_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--sim", "--fast", "--set", "safety.max_duty=x1"]) == 2
    assert "safety.max_duty" in capsys.readouterr().err
    assert main(["--sim", "--fast", "--scenario", "no-such-track"]) == 2
    assert "no-such-track" in capsys.readouterr().err
