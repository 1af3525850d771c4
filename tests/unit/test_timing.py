"""Sensor timing pieces: the delay line, the state history, VESC quantisation."""

from __future__ import annotations

import pytest

from avapp.config import SimTimingConfig
from avapp.sim.timing import DelayLine, History, quantise


def test_delay_line_delivers_each_sample_after_its_latency() -> None:
    line: DelayLine[str] = DelayLine(0.06)
    line.push(0.00, "a")
    assert line.pop_due(0.05) is None
    line.push(0.01, "b")
    assert line.pop_due(0.06) == "a"
    assert line.pop_due(0.06) is None  # delivered once
    assert line.pop_due(0.07) == "b"


def test_delay_line_hands_over_the_newest_due_sample_and_drops_older_ones() -> None:
    line: DelayLine[int] = DelayLine(0.05)
    for i in range(5):
        line.push(i * 0.01, i)
    assert line.pop_due(0.085) == 3  # 0..3 due; only the newest comes out
    assert len(line) == 1


def test_zero_latency_is_a_direct_hand_over() -> None:
    line: DelayLine[int] = DelayLine(0.0)
    line.push(1.0, 7)
    assert line.pop_due(1.0) == 7


def test_delay_line_refuses_a_negative_latency() -> None:
    with pytest.raises(ValueError, match="latency"):
        DelayLine(-0.01)


def test_history_returns_the_value_as_it_was() -> None:
    history: History[float] = History(1.0)
    assert history.at(0.0) is None
    for i in range(300):
        history.record(i * 0.01, float(i))
    assert history.at(2.005) == 200.0  # within the span kept
    assert history.at(2.99) == 299.0
    assert history.at(100.0) == 299.0
    # Older than kept: the oldest kept value, never a newer one.
    oldest = history.at(0.0)
    assert oldest is not None and oldest <= 200.0


def test_history_refuses_to_go_back_in_time() -> None:
    history: History[int] = History(1.0)
    history.record(1.0, 1)
    history.record(1.0, 2)  # same instant: replaced
    assert history.at(1.0) == 2
    with pytest.raises(ValueError, match="back in time"):
        history.record(0.5, 3)


def test_quantise_to_the_vesc_integer_units() -> None:
    assert quantise(1234.4, 1.0) == 1234.0
    assert quantise(0.12349, 1e-3) == pytest.approx(0.123)
    assert quantise(-2.005001, 1e-2) == pytest.approx(-2.01)


def test_ideal_profile_zeroes_every_latency() -> None:
    realistic = SimTimingConfig()
    ideal = SimTimingConfig(profile="ideal")
    for name in ("state_latency_s", "cones_latency_s", "telemetry_latency_s"):
        assert realistic.latency_s(name) > 0.0
        assert ideal.latency_s(name) == 0.0
    assert realistic.quantised and not ideal.quantised
