"""Topic table: declared once, liveness derived from the rate."""

from __future__ import annotations

import pytest

from avapp.messages import AppEvent, VehicleState
from avapp.topics import ALL_TOPICS, EVENTS, STALE_AFTER_PERIODS, VEHICLE_STATE, Bus, TopicSpec


def _state(t: float) -> VehicleState:
    return VehicleState(t, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)


def test_every_topic_is_declared_once_with_a_positive_rate_or_none() -> None:
    names = [spec.name for spec in ALL_TOPICS]
    assert len(names) == len(set(names))
    assert all(spec.rate_hz is None or spec.rate_hz > 0 for spec in ALL_TOPICS)


def test_a_topic_without_rate_is_never_stale() -> None:
    bus = Bus()
    bus.publish(EVENTS, AppEvent(0.0, "start", "test"), 0.0)
    assert bus[EVENTS].alive(1e9) and bus.stale(1e9) == []


def test_publish_goes_to_every_hook_and_unknown_topics_are_refused() -> None:
    seen: list[tuple[str, float]] = []
    bus = Bus((VEHICLE_STATE,))
    bus.add_hook(lambda spec, message, now_s: seen.append((spec.name, now_s)))
    bus.publish(VEHICLE_STATE, _state(0.5), 0.5)
    assert seen == [("vehicle_state", 0.5)]
    with pytest.raises(KeyError, match="not declared"):
        bus.publish(EVENTS, AppEvent(0.0, "start", "test"), 0.0)
    bus.declare(VEHICLE_STATE)  # the same spec again: a no-op


def test_liveness_follows_the_declared_rate() -> None:
    bus = Bus()
    topic = bus[VEHICLE_STATE]
    assert topic.fresh(0.0) is None  # never published
    topic.publish(_state(1.0), 1.0)
    limit_s = STALE_AFTER_PERIODS * VEHICLE_STATE.period_s
    assert topic.alive(1.0 + 0.999 * limit_s)
    assert topic.fresh(1.0 + 0.999 * limit_s) is not None
    assert not topic.alive(1.0 + 1.001 * limit_s)
    assert bus.stale(1.0 + 1.001 * limit_s) == ["vehicle_state"]


def test_latest_value_only() -> None:
    topic = Bus()[VEHICLE_STATE]
    for i in range(1000):
        topic.publish(_state(i * 0.01), i * 0.01)
    assert topic.count == 1000
    assert topic.latest is not None and topic.latest.stamp_s == pytest.approx(9.99)


def test_wrong_message_type_is_refused() -> None:
    with pytest.raises(TypeError, match="vehicle_state"):
        Bus()[VEHICLE_STATE].publish("not a state", 0.0)  # type: ignore[arg-type]


def test_duplicate_declaration_is_refused() -> None:
    with pytest.raises(ValueError, match="declared twice"):
        Bus((VEHICLE_STATE, TopicSpec("vehicle_state", VehicleState, 10.0, "x", "dup")))
