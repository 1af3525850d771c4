"""The package installs on its own: a wheel with the scenarios and the ``avapp`` console script runs anywhere."""

from __future__ import annotations

import configparser
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Build from a copy, so that the build leaves nothing in the working tree.
    src = tmp_path_factory.mktemp("src")
    shutil.copytree(REPO / "avapp", src / "avapp", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    out = tmp_path_factory.mktemp("dist")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(out),
            str(src),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (built,) = out.glob("avapp-*.whl")
    return built


def test_wheel_holds_the_scenarios_and_the_console_script(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        (entry_points,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        parser = configparser.ConfigParser()
        parser.read_string(archive.read(entry_points).decode())
    assert {"avapp/sim/scenarios/cone-track.toml", "avapp/sim/scenarios/town02.toml"} <= names
    assert parser["console_scripts"]["avapp"] == "avapp.main:cli"
    assert not [n for n in names if n.startswith("tests/")]


def test_installed_package_runs_from_any_directory(wheel: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = (
        "import sys, avapp, avapp.main\n"
        f"assert avapp.__file__.startswith({str(site)!r}), avapp.__file__\n"
        "sys.exit(avapp.main.main(['--sim', '--fast', '--scenario', 'cone-track', '--duration', '1', '--out', 'X']))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=elsewhere,
        env={**env, "PYTHONPATH": str(site)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads((elsewhere / "X" / "summary.json").read_text())
    assert summary["scenario"] == "cone-track" and summary["exit_reason"] == "duration"
