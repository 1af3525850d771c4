"""Config: typed defaults, config.toml rendered from them, one-line errors naming the file or the --set."""

from __future__ import annotations

import builtins
import dataclasses
import math
import subprocess
import sys
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import avapp.config
from avapp.config import Config, load_config, render_default_config
from avapp.configload import Settings, is_setting, is_table, validate_tree
from avapp.errors import ConfigError
from avapp.main import main
from avapp.profiles import CONTROL_PROFILES, PROFILES

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "config.toml"
REGENERATE = "python -m avapp.config > config.toml"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "config.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _settings(obj: Any, prefix: str = "") -> Iterator[tuple[str, Any, dataclasses.Field[Any]]]:
    """(dotted key, owning object, field) of every setting below ``obj``."""
    for fld in dataclasses.fields(obj):
        value = getattr(obj, fld.name)
        if is_setting(fld):
            yield prefix + fld.name, obj, fld
        elif isinstance(value, dict):
            for name, item in value.items():
                yield from _settings(item, f"{prefix}{fld.name}.{name}.")
        else:
            yield from _settings(value, f"{prefix}{fld.name}.")


# --- the shipped file is rendered from the typed defaults --------------------


def test_shipped_config_toml_is_the_rendered_typed_defaults() -> None:
    assert SHIPPED.read_bytes() == render_default_config().encode("utf-8"), (
        f"config.toml differs from the typed defaults: regenerate it with `{REGENERATE}`"
    )


def test_python_m_avapp_config_prints_the_rendered_defaults() -> None:
    done = subprocess.run([sys.executable, "-m", "avapp.config"], cwd=REPO, capture_output=True, check=True, timeout=60)
    assert done.stdout == render_default_config().encode("utf-8")
    assert done.stderr == b""


def test_rendered_config_loads_back_to_the_defaults(tmp_path: Path) -> None:
    text = render_default_config()
    assert load_config(_write(tmp_path, text)) == Config()
    lines = text.splitlines()
    assert all(line.startswith("#") for line in lines[: lines.index("")])  # the preamble
    assert REGENERATE in " ".join(lines)


def test_every_key_has_its_line_with_help_and_every_table_a_comment() -> None:
    text = render_default_config()
    section = ""
    rendered: dict[str, str] = {}
    for line in text.splitlines():
        if line.startswith("["):
            section = line[1 : line.index("]")]
            assert "#" in line, f"[{section}] has no comment"
        elif line and not line.startswith((" ", "#")):
            key, _, rest = line.partition(" = ")
            rendered[f"{section}.{key}"] = rest
    keys = {key: fld for key, _, fld in _settings(Config())}
    assert list(rendered) == list(keys)  # every key once, in the classes' order
    for key, fld in keys.items():
        assert fld.metadata["help"], f"{key}: setting without help="
        unit = fld.metadata["unit"]
        assert f"# {unit}, " in rendered[key] if unit else "# " in rendered[key], key


def test_the_profiles_are_the_only_per_profile_values() -> None:
    config = Config()
    assert config.vehicle == PROFILES and config.control == CONTROL_PROFILES
    assert all(vehicle.name == name for name, vehicle in PROFILES.items())
    validate_tree(config, key="", blame=lambda owner, key: "defaults")
    # The vehicle and the tuning fields each profile must choose have no class default.
    required = {f.name for f in dataclasses.fields(PROFILES["r2g"]) if f.default is dataclasses.MISSING}
    assert required == {f.name for f in dataclasses.fields(PROFILES["r2g"])}
    sliding = {f.name for f in dataclasses.fields(CONTROL_PROFILES["r2g"].sliding) if f.default is dataclasses.MISSING}
    assert {"lookahead_m", "boundary_layer", "min_speed_mps"} <= sliding
    # The controllers' geometry comes from the vehicle profile, not from the tuning.
    assert not {"wheelbase_m", "max_steer_rad"} & {f.name for f in dataclasses.fields(CONTROL_PROFILES["r2g"].sliding)}


def test_load_config_without_a_file_reads_nothing(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    def refuse(*args: object, **kwargs: object) -> typing.NoReturn:
        raise AssertionError(f"load_config(None) opened {args[:1]}")

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(builtins, "open", refuse)
    monkeypatch.setattr(avapp.config, "read_toml", refuse)
    assert load_config() == Config()
    assert load_config(None, ["sim.seed=3"]).sim.seed == 3


def test_the_sim_drives_on_its_cameras_by_default_and_truth_is_one_key_away() -> None:
    """``avapp --sim`` sees through the rendered cameras and drives on the EKF; the fast path is documented."""
    from avapp.sim.platform import TRUTH_PERCEPTION

    default = load_config().sim
    assert (default.perception, default.estimator, default.state_source) == ("camera", "auto", "ekf")
    fast = load_config(None, [TRUTH_PERCEPTION]).sim
    assert (fast.perception, fast.state_source) == ("truth", "truth")
    # An estimator named outright is the one that runs, whatever the cone source.
    assert load_config(None, [TRUTH_PERCEPTION, 'sim.estimator="ekf"']).sim.state_source == "ekf"
    assert load_config(None, ['sim.estimator="odometry"']).sim.state_source == "odometry"


def test_a_file_is_read_on_top_of_the_defaults(tmp_path: Path) -> None:
    config = load_config(_write(tmp_path, "[control.r2g.speed]\nkp_duty_per_mps = 0.2\n"))
    assert config.control["r2g"].speed.kp_duty_per_mps == 0.2
    assert config.control["r2g"].speed.ki_duty_per_m == CONTROL_PROFILES["r2g"].speed.ki_duty_per_m
    assert config.control["model3"] == CONTROL_PROFILES["model3"]


# --- ranges live in the field metadata, enforced by the loader and by the constructor


def _outside(fld: dataclasses.Field[Any]) -> Any:
    """A value just outside ``fld``'s range, or None when it has none."""
    meta = fld.metadata
    if meta["choices"]:
        return "no-such-choice"
    for bound, step in (("min", -1.0), ("above", 0.0), ("max", 1.0), ("below", 0.0)):
        if meta[bound] is not None:
            value = meta[bound] + step
            return int(value) if isinstance(fld.default, int) and not isinstance(fld.default, bool) else value
    return None


CASES = [(key, obj, fld) for key, obj, fld in _settings(Config()) if _outside(fld) is not None]


@pytest.mark.parametrize(("key", "obj", "fld"), CASES, ids=[key for key, _, _ in CASES])
def test_a_range_is_enforced_by_the_loader_and_by_the_constructor(
    key: str, obj: Settings, fld: dataclasses.Field[Any], tmp_path: Path
) -> None:
    bad = _outside(fld)
    section, _, name = key.rpartition(".")
    with pytest.raises(ConfigError) as info:
        dataclasses.replace(obj, **{name: bad})  # type: ignore[type-var]
    assert str(info.value).startswith(f"{type(obj).__name__}.{name}: must be")
    reason = str(info.value).split(": ", 1)[1]
    path = _write(tmp_path, f"[{section}]\n{name} = {_toml(bad)}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value) == f"{path}: {key}: {reason}"
    with pytest.raises(ConfigError) as info:
        load_config(None, [f"{key}={_toml(bad)}"])
    assert str(info.value) == f"--set {key}={_toml(bad)}: {key}: {reason}"


def _toml(value: Any) -> str:
    return f'"{value}"' if isinstance(value, str) else repr(value)


def test_param_objects_refuse_non_finite_and_wrong_types() -> None:
    speed = CONTROL_PROFILES["r2g"].speed
    with pytest.raises(ConfigError, match=r"^SpeedParams\.lambda_mps: must be finite, got nan$"):
        dataclasses.replace(speed, lambda_mps=math.nan)
    with pytest.raises(ConfigError, match=r"^VehicleParams\.mass_kg: expected a number, got str 'heavy'$"):
        dataclasses.replace(PROFILES["r2g"], mass_kg=typing.cast(Any, "heavy"))
    with pytest.raises(ConfigError, match="servo_gain_per_rad: must not be 0"):
        dataclasses.replace(PROFILES["r2g"], servo_gain_per_rad=0.0).validate()  # a cross-field rule


# --- errors from the file name the file ----------------------------------------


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
        ("[vehicle.r2g]\ncg_to_front_m = 0.2\n", "vehicle.r2g.wheelbase_m: must equal cg_to_front_m + cg_to_rear_m"),
        ("[vehicle.r2g]\nservo_gain_per_rad = 1.0\n", "vehicle.r2g.servo_gain_per_rad: maps steer"),
        ('[vehicle.r2g]\nname = "kart"\n', "vehicle.r2g.name: must be 'r2g'"),
        ("[control.r2g.speed]\nmax_duty = 2.0\n", "control.r2g.speed.max_duty: must be <= 1.0"),
        ("[vehicle.kart]\nwheelbase_m = 1.0\n", "vehicle.kart.name: missing key"),
        ("[control.kart.sliding]\nlookahead_m = 1.0\n", "control.kart.sliding.a11: missing key"),
        ("safety = 3\n", "safety: expected a table"),
        ("[sim\n", "not valid TOML"),
    ],
)
def test_bad_values_give_one_line_naming_the_key(tmp_path: Path, text: str, needle: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path, ["sim.seed=1"])
    assert needle in str(info.value)
    assert str(info.value).startswith(f"{path}: ")
    assert "--set" not in str(info.value) and "\n" not in str(info.value)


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


# --- --set: applied in turn on top of the file, errors name the --set --------------


def test_set_overrides_one_key(tmp_path: Path) -> None:
    path = _write(tmp_path, "[safety]\nmax_duty = 0.5\n")
    config = load_config(path, ["safety.max_duty=0.25", "app.controller=pursuit", "sim.seed=7"])
    assert config.safety.max_duty == 0.25
    assert config.app.controller == "pursuit"  # a bare word is read as a string
    assert config.sim.seed == 7
    assert load_config(path, ["safety.max_duty=0.3", "safety.max_duty=0.4"]).safety.max_duty == 0.4  # in turn
    assert load_config(path, ["sim.seed=2"]).safety.max_duty == 0.5  # the file's value stays
    with pytest.raises(ConfigError, match=r"^--set safety: expected section\.key=value$"):
        load_config(path, ["safety"])


def test_set_of_an_int_for_a_float_key_is_a_float() -> None:
    config = load_config(None, ["safety.max_duty=1", "control.r2g.speed.top_speed_mps=2"])
    assert config.safety.max_duty == 1.0 and isinstance(config.safety.max_duty, float)
    assert isinstance(config.control["r2g"].speed.top_speed_mps, float)


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("safety.max_duty=2", "safety.max_duty: must be <= 1.0, got 2.0"),
        ("safety.max_dutty=0.5", "safety.max_dutty: unknown key (known: "),
        ("safety.max_duty=x1", "safety.max_duty: expected a number, got str 'x1'"),
        ("sim.seed=1.5", "sim.seed: expected an integer"),
        ("sim.seed=1e400", "sim.seed: expected an integer, got float inf"),
        ("safety.max_duty=1e400", "safety.max_duty: must be finite, got inf"),
        ("sim.seed=99999999999999999999", "integer of 67 bits is outside TOML's 64 bits"),
        ("app.controller=mpc", "app.controller: must be one of sliding, pursuit; got 'mpc'"),
        ("safety=3", "safety: expected a table, got int 3"),
        ("safety.max_duty.x=1", "safety.max_duty: expected a number, got a table"),
        ("vehicle.r2g.cg_to_front_m=0.2", "vehicle.r2g.wheelbase_m: must equal cg_to_front_m + cg_to_rear_m"),
        ("vehicle.r2g.name=kart", "vehicle.r2g.name: must be 'r2g'"),
        ("logging.run_dir=", "logging.run_dir: must not be empty"),
        ("a.b=" + "[" * 5000 + "]" * 5000, "a.b: arrays or tables nested too deeply"),
    ],
)
def test_set_errors_name_the_set(override: str, needle: str, tmp_path: Path) -> None:
    path = _write(tmp_path, "[safety]\nmax_duty = 0.5\n")
    for source in (None, path):
        with pytest.raises(ConfigError) as info:
            load_config(source, ["sim.seed=1", override])
        message = str(info.value)
        assert message.startswith(f"--set {override[:80]}") and needle in message, message
        assert str(path) not in message and "\n" not in message


@pytest.mark.parametrize("digits", [30, 4301, 5000, 100_000])
def test_set_of_a_huge_integer_is_one_line(digits: int) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(None, [f"sim.seed={'9' * digits}"])
    message = str(info.value)
    assert message.startswith("--set sim.seed=999") and "sim.seed" in message
    assert "\n" not in message and len(message) < 300, message


def test_set_with_a_control_character_is_one_line() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(None, ["safety.max\nduty=1"])
    assert str(info.value) == "--set 'safety.max\\nduty=1': control character in the key"


def test_set_may_change_keys_that_must_agree_one_at_a_time() -> None:
    # Each override alone breaks wheelbase = front + rear; together they hold.
    config = load_config(None, ["vehicle.r2g.wheelbase_m=0.3", "vehicle.r2g.cg_to_front_m=0.178"])
    assert config.vehicle["r2g"].wheelbase_m == 0.3
    with pytest.raises(ConfigError) as info:
        load_config(None, ["sim.seed=1", "vehicle.r2g.wheelbase_m=0.3", "vehicle.r2g.cg_to_front_m=0.17"])
    assert str(info.value).startswith("--set vehicle.r2g.wheelbase_m=0.3: vehicle.r2g.wheelbase_m: must equal")
    with pytest.raises(ConfigError) as info:
        load_config(None, ["vehicle.r2g.cg_to_front_m=0.2", "vehicle.r2g.cg_to_rear_m=0.1"])
    assert str(info.value).startswith(
        "--set vehicle.r2g.cg_to_front_m=0.2, --set vehicle.r2g.cg_to_rear_m=0.1: vehicle.r2g.wheelbase_m:"
    )


def test_cli_set_error_names_the_set_not_a_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--sim", "--fast", "--set", "safety.max_duty=2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "avapp: --set safety.max_duty=2: safety.max_duty: must be <= 1.0, got 2.0"
    assert main(["--sim", "--fast", "--set", f"sim.seed={'9' * 5000}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("avapp: --set sim.seed=") and "Traceback" not in err
    assert main(["--sim", "--fast", "--scenario", "no-such-track"]) == 2
    assert "no-such-track" in capsys.readouterr().err


def test_tables_are_dataclasses_or_dicts_of_them() -> None:
    # The renderer and the loader know scalars, dataclass tables and dicts of them.
    for cls in (Config, type(Config().sim), type(CONTROL_PROFILES["r2g"])):
        for fld in dataclasses.fields(cls):
            assert is_setting(fld) or is_table(fld), f"{cls.__name__}.{fld.name}: neither setting() nor section()"
