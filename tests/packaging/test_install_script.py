"""tools/install-jetson.sh: the steps it takes (--dry-run prints them), and its refusals in one line."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "tools" / "install-jetson.sh"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    bash = shutil.which("bash")
    if bash is None:
        pytest.skip("bash is not installed here")
    return subprocess.run([bash, str(SCRIPT), *args], capture_output=True, text=True, timeout=60, cwd=REPO)


def test_a_dry_run_lists_the_venv_the_pins_the_wheel_the_user_the_rules_and_the_unit(tmp_path: Path) -> None:
    wheel = tmp_path / "onnxruntime_gpu-1.18.0-cp310-cp310-linux_aarch64.whl"
    wheel.write_bytes(b"")
    result = _run("--dry-run", "--python", sys.executable, "--prefix", "/srv/car", "--onnxruntime-wheel", str(wheel))
    assert result.returncode == 0, result.stderr
    steps = [line[2:] for line in result.stdout.splitlines() if line.startswith("+ ")]
    expected = [
        f"{sys.executable} -m venv /srv/car/.venv",
        f"-r {REPO}/requirements-jetson.txt",
        "uninstall --quiet --yes onnxruntime",
        f"--no-deps {wheel}",
        "--no-deps pyvesc==1.0.5",
        "-m pip wheel --quiet --no-deps -w",
        "/etc/sysusers.d/avapp.conf",
        "systemd-sysusers",
        "/etc/udev/rules.d/99-avapp.rules",
        "/etc/systemd/system/avapp.service",
        "systemctl enable avapp.service",
    ]
    at = 0
    for want in expected:  # in this order
        at = next(i for i in range(at, len(steps)) if want in steps[i]) + 1
    assert not any("systemctl restart" in step for step in steps)  # --start not given


def test_refusals_are_one_line(tmp_path: Path) -> None:
    result = _run("--dry-run", "--python", "/bin/false")
    assert (result.returncode, result.stderr) == (2, "install-jetson: /bin/false is not a Python >= 3.10\n")
    missing = tmp_path / "ort.whl"
    result = _run("--dry-run", "--python", sys.executable, "--onnxruntime-wheel", str(missing))
    assert (result.returncode, result.stderr) == (2, f"install-jetson: {missing}: no such wheel\n")
