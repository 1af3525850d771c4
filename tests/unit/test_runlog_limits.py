"""Bounded recording: a run log rotated by size and age, capped, camera frames at a chosen rate."""

from __future__ import annotations

from pathlib import Path

from avapp.messages import CompressedImage, MotorTelemetry, Route
from avapp.runlog import (
    RecordingLimits,
    RunLogWriter,
    SegmentedRunLog,
    open_run_log,
    read_messages,
    read_run_messages,
    run_log_segments,
)

ROUTE = Route(0.0, (0.0, 1.0), (0.0, 0.0), 0.2, 1.5)


def _telemetry(t_s: float) -> MotorTelemetry:
    return MotorTelemetry(t_s, 1000.0 + t_s, 0.1, 2.0, 12.0, int(100 * t_s))


def _write(log: SegmentedRunLog | RunLogWriter, seconds: float) -> list[tuple[float, MotorTelemetry]]:
    log.add_topic("route", Route)
    log.add_topic("motor_telemetry", MotorTelemetry)
    log.write("route", ROUTE, log_time_s=0.0)
    written = []
    for k in range(round(seconds * 50)):
        t = k / 50
        message = _telemetry(t)
        log.write("motor_telemetry", message, log_time_s=t)
        written.append((t, message))
    log.close()
    return written


def test_no_limits_is_one_plain_file(tmp_path: Path) -> None:
    assert isinstance(open_run_log(tmp_path / "log.mcap", limits=RecordingLimits()), RunLogWriter)
    assert isinstance(open_run_log(tmp_path / "b.mcap"), RunLogWriter)


def test_rotation_by_size_keeps_every_message_once_and_each_file_explains_itself(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    log = SegmentedRunLog(path, RecordingLimits(max_file_mb=0.01), metadata={"scenario": "x"})
    written = _write(log, 20.0)
    segments = run_log_segments(path)
    assert len(segments) >= 4 and segments[0] == path and segments[1].name == "log.1.mcap"
    assert all(p.stat().st_size < 0.01e6 + 40_000 for p in segments)  # a file ends at the first write past the size
    for segment in segments:  # every file alone: the route, then telemetry
        items = list(read_messages(segment))
        assert items[0].topic == "route" and items[0].message == ROUTE
    back = [(m.log_time_s, m.message) for m in read_run_messages(path) if m.topic == "motor_telemetry"]
    assert back == written
    assert [m.topic for m in read_run_messages(path)].count("route") == 1
    assert log.message_count == len(written) + 1


def test_rotation_by_age_of_the_run_clock(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    _write(SegmentedRunLog(path, RecordingLimits(max_file_age_s=2.0)), 7.0)
    segments = run_log_segments(path)
    assert len(segments) == 4  # 0-2, 2-4, 4-6, 6-7 s
    starts = [next(m.log_time_s for m in read_messages(p) if m.topic == "motor_telemetry") for p in segments]
    assert starts == [0.0, 2.0, 4.0, 6.0]


def test_the_cap_deletes_the_oldest_files_after_the_first(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    log = SegmentedRunLog(path, RecordingLimits(max_file_mb=0.01, max_total_mb=0.04))
    _write(log, 60.0)
    segments = run_log_segments(path)
    assert log.deleted and segments[0] == path  # the run's start stays
    assert sum(p.stat().st_size for p in segments) <= 0.04e6 + 0.02e6
    assert segments[-1].name == f"log.{log.index}.mcap"  # the latest stays
    times = [m.log_time_s for m in read_run_messages(path) if m.topic == "motor_telemetry"]
    assert times[0] == 0.0 and times[-1] == 59.98 and len(times) < 3000  # a gap where files went


def test_camera_frames_at_the_chosen_rate(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    log = SegmentedRunLog(path, RecordingLimits(camera_log_hz=2.0))
    log.add_topic("camera_front", CompressedImage)
    log.add_topic("motor_telemetry", MotorTelemetry)
    for k in range(30):  # 3 s of frames at 10 Hz
        t = k / 10
        log.write("camera_front", CompressedImage(t, "camera_front", "jpeg", b"\xff\xd8", k), log_time_s=t)
        log.write("motor_telemetry", _telemetry(t), log_time_s=t)
    log.close()
    frames = [m.log_time_s for m in read_messages(path) if m.topic == "camera_front"]
    assert frames == [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]
    assert log.frames_skipped == 24
    assert sum(m.topic == "motor_telemetry" for m in read_messages(path)) == 30  # other topics untouched
