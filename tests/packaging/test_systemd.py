"""The systemd unit, udev rules and service user shipped in systemd/: keys, groups, names, verify."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from avapp.drivers.cameras import CamerasConfig
from avapp.runtime import Rate
from avapp.service import Notifier, ServiceNode

REPO = Path(__file__).resolve().parents[2]
SYSTEMD = REPO / "systemd"
DEVICE_GROUPS = {"video", "dialout", "input"}


def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, comment_prefixes=("#",))
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(SYSTEMD / "avapp.service", encoding="utf-8")
    return parser


def test_the_unit_is_a_hardened_notify_service_with_a_watchdog() -> None:
    service = _unit()["Service"]
    expected = {
        "Type": "notify",
        "Restart": "on-failure",
        "RestartPreventExitStatus": "2",
        "User": "avapp",
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "PrivateTmp": "yes",
        "StateDirectory": "avapp",
        "WorkingDirectory": "/var/lib/avapp",
        "CapabilityBoundingSet": "",
    }
    assert {key: service.get(key) for key in expected} == expected
    assert set(service["SupplementaryGroups"].split()) == DEVICE_GROUPS
    assert int(service["Nice"]) < 0
    assert "CPUAffinity=" in (SYSTEMD / "avapp.service").read_text(encoding="utf-8")  # documented, per module
    # The service node pings often enough for this WatchdogSec (several times per interval).
    watchdog_s = float(service["WatchdogSec"])
    node = ServiceNode(Notifier("/nonexistent"), watchdog_s=watchdog_s)
    assert isinstance(node.trigger, Rate) and node.trigger.hz * watchdog_s >= 4
    node.notifier.close()


def test_the_service_user_has_the_device_groups_only() -> None:
    lines = [line.split() for line in (SYSTEMD / "avapp.sysusers.conf").read_text().splitlines()]
    entries = [line for line in lines if line and not line[0].startswith("#")]
    assert entries[0][:2] == ["u", "avapp"]
    assert {line[2] for line in entries if line[0] == "m" and line[1] == "avapp"} == DEVICE_GROUPS


def test_udev_rules_name_the_configured_cameras_and_grant_the_device_groups() -> None:
    rules = [
        line
        for line in (SYSTEMD / "99-avapp.rules").read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.startswith("#")
    ]
    for rule in rules:
        for pair in rule.split(", "):
            assert re.fullmatch(r'[A-Z_]+(\{[A-Za-z_]+\})?(==|\+=|=)"[^"]*"', pair), (rule, pair)
    links = {m for rule in rules for m in re.findall(r'SYMLINK\+="([^"]+)"', rule)}
    devices = {device.device for device in CamerasConfig().devices.values()}
    assert devices == {f"/dev/{link}" for link in links if link.startswith("avapp-camera-")}
    assert "avapp-vesc" in links
    groups = set(re.findall(r'GROUP="([^"]+)"', "\n".join(rules)))
    assert groups == DEVICE_GROUPS


def test_systemd_analyze_verifies_the_unit(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed here")
    # verify checks that ExecStart exists: point it at this Python, everything else as shipped.
    text = (SYSTEMD / "avapp.service").read_text(encoding="utf-8")
    unit = tmp_path / "avapp.service"
    unit.write_text(text.replace("/opt/avapp/.venv/bin/avapp", sys.executable), encoding="utf-8")
    result = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "avapp.service" not in result.stderr, result.stderr  # no warning about the unit
