"""Nodes and their runner: declared wiring, tick order, message triggers, supervision."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass

import pytest

from avapp.clock import LockstepClock
from avapp.runtime import (
    Inputs,
    Node,
    OnMessage,
    Outputs,
    Rate,
    StopRun,
    Supervisor,
    check_wiring,
    order_nodes,
    run_node,
)
from avapp.topics import Bus, TopicSpec


@dataclass(frozen=True, slots=True)
class Tick:
    stamp_s: float
    value: int


A = TopicSpec("a", Tick, 100.0, "source", "test")
B = TopicSpec("b", Tick, 100.0, "middle", "test")
C = TopicSpec("c", Tick, None, "sink", "test")


class Source(Node):
    name = "source"
    outputs = (A,)
    trigger = Rate(100.0)

    def __init__(self) -> None:
        self.n = 0

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        self.n += 1
        return {A: Tick(now_s, self.n)}


class Middle(Node):
    name = "middle"
    inputs = (A,)
    outputs = (B,)
    trigger = Rate(100.0)

    def __init__(self) -> None:
        self.seen: list[tuple[float, int | None]] = []

    async def step(self, inputs: Inputs, now_s: float) -> Outputs:
        await asyncio.sleep(0)  # a step that awaits still finishes before the ones after it
        a = inputs.fresh(A)
        self.seen.append((now_s, a.value if a else None))
        return {B: Tick(now_s, a.value if a else -1)}


class OnB(Node):
    name = "on_b"
    inputs = (B,)
    outputs = (C,)
    trigger = OnMessage(B)

    def __init__(self) -> None:
        self.seen: list[tuple[float, int]] = []

    async def step(self, inputs: Inputs, now_s: float) -> Outputs:
        await asyncio.sleep(0)
        b = inputs.latest(B)
        assert b is not None
        self.seen.append((now_s, b.value))
        return {C: Tick(now_s, b.value)}


class Stopper(Node):
    name = "stopper"
    inputs = (B,)
    trigger = Rate(100.0)

    def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
        if now_s >= 0.05:
            raise StopRun("enough")
        return None


def test_order_puts_producers_first_and_keeps_ties_stable() -> None:
    source, middle, on_b, stopper = Source(), Middle(), OnB(), Stopper()
    ordered = order_nodes([stopper, on_b, middle, source])
    assert [n.name for n in ordered] == ["source", "middle", "stopper", "on_b"]


def test_a_loop_without_feedback_is_refused() -> None:
    class Back(Node):
        name = "back"
        inputs = (B,)
        outputs = (A,)

        def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
            return None

    with pytest.raises(ValueError, match="feedback"):
        order_nodes([Back(), Middle()])


def test_wiring_checks_topics_and_single_producers() -> None:
    with pytest.raises(ValueError, match="no one declared"):
        check_wiring([Middle()], Bus((B,)))
    with pytest.raises(ValueError, match="published by both"):
        check_wiring([Source(), Source()], Bus((A,)))


def test_an_undeclared_read_or_publish_is_an_error() -> None:
    class Sneaky(Node):
        name = "sneaky"

        def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
            inputs.latest(A)
            return None

    with pytest.raises(KeyError, match="without declaring"):
        Sneaky().step(Inputs(Bus((A,)), Sneaky()), 0.0)


def test_lockstep_tick_order_message_triggers_and_stop() -> None:
    source, middle, on_b, stopper = Source(), Middle(), OnB(), Stopper()
    reasons: list[str] = []

    async def scenario() -> None:
        clock = LockstepClock()
        bus = Bus((A, B, C))
        supervisor = Supervisor()

        def stop(reason: str) -> None:
            reasons.append(reason)
            supervisor.request_stop(reason)

        for node in order_nodes([stopper, on_b, middle, source]):
            supervisor.start(node.name, run_node(node, bus, clock, on_stop=stop))
        await supervisor.wait()
        assert not supervisor.crashes and supervisor.stop_reason == "enough"
        assert bus[C].count == 6

    asyncio.run(scenario())
    # The middle node saw each tick's source message although it awaited, and
    # the message-triggered node ran for every B within the same instant.
    assert middle.seen == [(round(0.01 * k, 9), k + 1) for k in range(6)]
    assert on_b.seen == [(round(0.01 * k, 9), k + 1) for k in range(6)]
    assert reasons == ["enough"]


@pytest.mark.parametrize("ending", ["return", "raise", "cancel"])
def test_a_task_that_ends_on_its_own_is_a_crash(ending: str) -> None:
    async def scenario() -> Supervisor:
        supervisor = Supervisor()

        async def forever() -> None:
            await asyncio.Event().wait()

        async def ends() -> None:
            await asyncio.sleep(0.01)
            if ending == "raise":
                raise RuntimeError("boom")
            if ending == "cancel":
                raise asyncio.CancelledError

        supervisor.start("forever", forever())
        supervisor.start("ends", ends())
        await asyncio.wait_for(supervisor.wait(), 5)
        return supervisor

    supervisor = asyncio.run(scenario())
    assert supervisor.stop_reason == "error"
    (crash,) = supervisor.crashes
    assert crash.task == "ends"
    expected = {"return": "returned", "raise": "RuntimeError: boom", "cancel": "cancelled"}[ending]
    assert expected in crash.cause


@pytest.mark.parametrize("plain", [True, False])
def test_a_message_step_runs_right_after_its_publisher(plain: bool) -> None:
    """A plain message-triggered step (run by the lock-step clock itself) keeps a woken task's order."""
    log: list[tuple[str, float]] = []

    class Publisher(Node):
        name = "publisher"
        outputs = (A,)
        trigger = Rate(100.0)

        def step(self, inputs: Inputs, now_s: float) -> Outputs:
            log.append(("publisher", now_s))
            return {A: Tick(now_s, 1)}

    class Later(Node):
        name = "later"
        trigger = Rate(100.0)

        def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
            log.append(("later", now_s))
            if now_s >= 0.03:
                raise StopRun("enough")
            return None

    class OnA(Node):
        name = "on_a"
        inputs = (A,)
        trigger = OnMessage(A)

        def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
            log.append(("on_a", now_s))
            return None

    class AsyncOnA(OnA):
        async def step(self, inputs: Inputs, now_s: float) -> Outputs | None:  # type: ignore[override]
            log.append(("on_a", now_s))
            return None

    async def scenario() -> Supervisor:
        clock = LockstepClock()
        bus = Bus((A,))
        supervisor = Supervisor()
        for node in (Publisher(), Later(), OnA() if plain else AsyncOnA()):
            supervisor.start(node.name, run_node(node, bus, clock, on_stop=supervisor.request_stop))
        await asyncio.wait_for(supervisor.wait(), 5)
        return supervisor

    supervisor = asyncio.run(scenario())
    assert not supervisor.crashes and supervisor.stop_reason == "enough"
    instants = [0.0, 0.01, 0.02, 0.03]
    assert log == [(name, t) for t in instants for name in ("publisher", "on_a", "later")]


def test_a_plain_message_step_that_raises_is_a_crash() -> None:
    class Publisher(Node):
        name = "publisher"
        outputs = (A,)
        trigger = Rate(100.0)

        def step(self, inputs: Inputs, now_s: float) -> Outputs:
            return {A: Tick(now_s, 1)}

    class Fails(Node):
        name = "fails"
        inputs = (A,)
        trigger = OnMessage(A)

        def step(self, inputs: Inputs, now_s: float) -> Outputs | None:
            if now_s >= 0.02:
                raise RuntimeError("boom")
            return None

    async def scenario() -> Supervisor:
        clock = LockstepClock()
        bus = Bus((A,))
        supervisor = Supervisor()
        for node in (Publisher(), Fails()):
            supervisor.start(node.name, run_node(node, bus, clock, on_stop=supervisor.request_stop))
        await asyncio.wait_for(supervisor.wait(), 5)
        return supervisor

    supervisor = asyncio.run(scenario())
    assert supervisor.stop_reason == "error"
    (crash,) = supervisor.crashes
    assert crash.task == "fails" and crash.cause == "RuntimeError: boom"


def test_fresh_is_the_topics_own_freshness() -> None:
    """``Inputs.fresh`` writes ``Topic.fresh`` out: the same answer at every age, the edge included."""

    class ReadsC(Stopper):
        inputs = (C,)

    bus = Bus((A, B, C))
    inputs = Inputs(bus, Middle())
    inputs_c = Inputs(bus, ReadsC())
    assert inputs.fresh(A) is None
    bus.publish(A, Tick(0.1, 1), 0.1)
    bus.publish(C, Tick(0.1, 1), 0.1)
    for now_s in (0.1, 0.12, 0.1 + A.max_age_s, 0.15, 0.1500000001, 0.2, 99.0):
        inputs.now_s = inputs_c.now_s = now_s
        assert inputs.fresh(A) is bus[A].fresh(now_s)
        assert inputs_c.fresh(C) is bus[C].fresh(now_s)  # no rate: never stale
    with pytest.raises(KeyError, match="without declaring"):
        inputs.fresh(C)
