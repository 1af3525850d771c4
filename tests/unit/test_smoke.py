"""``avapp smoke``: the pass/fail table on simulated devices, a missing device named, a real ONNX model timed."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import pytest

from avapp.main import main
from avapp.profiles import R2G
from avapp.smoke import check_detector, sweep_positions

# Run alone, after the parallel part of the suite (make test): the control loop's lateness is a check.
pytestmark = pytest.mark.realtime

SMALL = (
    "--set",
    "sim.cameras.render_width_px=96",
    "--set",
    "sim.cameras.render_height_px=54",
    "--seconds",
    "0.3",
    "--wait",
    "0.5",
)


def _rows(text: str) -> dict[str, tuple[str, str]]:
    rows = {}
    for line in text.splitlines()[1:-1]:
        name, result, detail = _split(line)
        rows[name] = (result, detail)
    return rows


def _split(line: str) -> tuple[str, str, str]:
    name, result, detail = re.split(r"\s{2,}", line.strip(), maxsplit=2)
    return name, result, detail


def test_smoke_on_the_sim_passes_every_check(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["smoke", "--sim", "--spin", *SMALL]) == 0
    rows = _rows(capsys.readouterr().out)
    # The detector passes with the shipped model, and skips in a build without one (its timing too).
    timing = {"perception time", "stereo time", "control loop lateness"}
    assert {name for name, (result, _) in rows.items() if result == "PASS"} - {"detector", "perception time"} == {
        "stereo time",
        "control loop lateness",
        "camera front",
        "camera rear",
        "camera left",
        "camera right",
        "motor controller",
        "servo sweep",
        "motor spin",
        "gamepad",
    }
    assert rows["camera front"][1].startswith("192x54 (both eyes), ")
    assert re.search(r"input 1[01]\.\d V, fault code 0", rows["motor controller"][1])  # a 3-cell LiPo at rest
    assert rows["detector"][0] in ("PASS", "SKIP")
    assert timing <= set(rows)
    assert re.search(r"four \d+x\d+ images in one batch: \d+ ms .*Table 1.*: 144 ms", rows["perception time"][1])
    assert re.search(r"4 pairs at 320x240: \d+ ms a cycle", rows["stereo time"][1])
    assert re.search(r"\d+ ticks at 100 Hz beside the perception: late by p50", rows["control loop lateness"][1])


def test_a_missing_device_fails_its_row_with_a_line_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gone = tmp_path / "front.avi"
    cameras = ["--set", "cameras.front.driver=file", "--set", f"cameras.front.device={gone}"]
    cameras += [arg for name in ("rear", "left", "right") for arg in ("--set", f"cameras.{name}.driver=none")]
    assert main(["smoke", "--sim", *SMALL, *cameras, "--gamepad", str(tmp_path / "js0")]) == 1
    out = capsys.readouterr().out
    rows = _rows(out)
    assert rows["camera front"] == ("FAIL", f"camera front: {gone}: no such file or folder")
    assert rows["gamepad"][0] == "FAIL" and rows["gamepad"][1].startswith(f"gamepad: {tmp_path / 'js0'}: No such file")
    assert "camera rear" not in rows and rows["motor controller"][0] == "PASS"
    assert out.splitlines()[-1] == f"{len(rows)} checks: 2 failed"


def test_the_servo_sweep_covers_the_steering_range_and_ends_at_neutral() -> None:
    positions = sweep_positions(R2G)
    reach = abs(R2G.servo_gain_per_rad) * R2G.max_steer_rad
    assert positions[0] == positions[-1] == R2G.servo_offset
    assert min(positions) == pytest.approx(max(0.0, R2G.servo_offset - reach))
    assert max(positions) == pytest.approx(min(1.0, R2G.servo_offset + reach))
    assert max(abs(b - a) for a, b in itertools.pairwise(positions)) <= 0.1 + 1e-12


# --- a real ONNX model, written with the protobuf wire format (no onnx package needed) ---


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(number: int, payload: bytes | int | str) -> bytes:
    if isinstance(payload, int):
        return _varint(number << 3) + _varint(payload)
    data = payload.encode() if isinstance(payload, str) else payload
    return _varint(number << 3 | 2) + _varint(len(data)) + data


def _value_info(name: str) -> bytes:
    """A float tensor [1, 3, H, W] with symbolic H and W (ValueInfoProto)."""
    dims = [_field(1, _field(1, 1)), _field(1, _field(1, 3)), _field(1, _field(2, "h")), _field(1, _field(2, "w"))]
    tensor = _field(1, 1) + _field(2, b"".join(dims))  # elem_type FLOAT, shape
    return _field(1, name) + _field(2, _field(1, tensor))


def _relu_model() -> bytes:
    node = _field(1, "images") + _field(2, "out") + _field(4, "Relu")
    graph = _field(1, node) + _field(2, "g") + _field(11, _value_info("images")) + _field(12, _value_info("out"))
    return _field(1, 8) + _field(7, graph) + _field(8, _field(1, "") + _field(2, 13))  # IR 8, opset 13


def test_the_detector_check_loads_and_times_a_model_or_says_why_not(tmp_path: Path) -> None:
    model = tmp_path / "relu.onnx"
    model.write_bytes(_relu_model())
    check = check_detector(model)
    assert check.ok is True, check.detail
    assert "one batch (1x3x640x640) in " in check.detail and "CPUExecutionProvider" in check.detail
    assert check_detector(None).ok is None
    assert check_detector(tmp_path / "none.onnx").detail == f"detector: {tmp_path / 'none.onnx'}: no such file"
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not a model")
    result = check_detector(broken)
    assert result.ok is False and result.detail.startswith("detector: broken.onnx: ") and "\n" not in result.detail


def test_smoke_through_the_car_vesc_driver_on_the_emulator(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("avapp.sim.vesc_emulator", reason="the VESC emulator is not in this build")
    only_front = [arg for name in ("rear", "left", "right") for arg in ("--set", f"cameras.{name}.driver=none")]
    assert main(["smoke", "--sim", "--vesc", "emulator", *SMALL, *only_front]) == 0
    rows = _rows(capsys.readouterr().out)
    assert rows["motor controller"][0] == "PASS" and rows["motor controller"][1].startswith("firmware 6.")
    assert rows["servo sweep"][0] == "PASS"


def test_vesc_emulator_without_sim_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["smoke", "--vesc", "emulator"]) == 2
    assert capsys.readouterr().err == "avapp smoke: --vesc is for the simulator: add --sim\n"
