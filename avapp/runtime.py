"""Nodes, the one runner that steps them, and the supervisor of their tasks.

A node declares what it reads, what it publishes and what makes it run:

- ``inputs``: topics it reads this tick (their producers run before it);
- ``feedback``: topics it reads as last published (their producers may run
  after it in a tick: the controller reads what the gate sent last);
- ``outputs``: topics it publishes;
- ``trigger``: ``Rate(hz)`` (run on the clock) or ``OnMessage(topic)`` (run on
  every message of a topic: a camera frame, a gamepad event, a command).

Its ``step(inputs, now_s)`` returns ``{topic: message}`` (or None) and may
be a coroutine function when it awaits executor work or a device. One runner
(``run_node``) reads the inputs, steps and publishes, for every node alike;
``order_nodes`` sorts nodes so that within one tick every producer steps
before its consumers, which is what makes a lock-step run reproducible.
Adding a node is declaring it and handing it to the app; nothing central is
edited.

``Supervisor`` runs one task per node. Any task that ends while the app
runs (returns, is cancelled, raises) is a crash: the run stops, the cause is
logged, the exit code is 1.
"""

from __future__ import annotations

import asyncio
import gc
import inspect
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from avapp.clock import Clock, LockstepClock, PeriodStats, run_periodic
from avapp.topics import Bus, TopicSpec

T = TypeVar("T")

Outputs = Mapping[TopicSpec[Any], Any]

# How long the tasks have to end once a stop is decided, before the app goes
# on to stop the car and write its outputs without them.
SHUTDOWN_GRACE_S = 2.0


@dataclass(frozen=True)
class Rate:
    """Run every ``1 / hz`` seconds on the app's clock (absolute schedule)."""

    hz: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hz) and self.hz > 0):
            raise ValueError(f"rate must be > 0 Hz, got {self.hz}")


@dataclass(frozen=True)
class OnMessage:
    """Run once for every message published on ``topic``."""

    topic: TopicSpec[Any]


Trigger = Rate | OnMessage


# The stop reason of a killed process (the simulator's ``process_kill``): nothing is braked or closed.
KILLED = "killed"


class StopRun(Exception):
    """Raised by a node's step to end the run in an orderly way (``reason`` goes to the summary)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class Inputs:
    """What a node may read in one step: its declared topics, as of ``now_s``."""

    __slots__ = ("_ages", "_allowed", "_bus", "_node", "_topics", "now_s")

    def __init__(self, bus: Bus, node: Node) -> None:
        self._bus = bus
        self._node = node.name
        self._allowed = frozenset(spec.name for spec in (*node.inputs, *node.feedback))
        # The bus's topic of each name read so far (a bus keeps its topics for good).
        self._topics: dict[str, Any] = {}
        # Each of those topics with its spec's max age (constant: a spec is frozen), for ``fresh``.
        self._ages: dict[str, tuple[Any, float]] = {}
        self.now_s = 0.0

    def _topic(self, spec: TopicSpec[T]) -> Any:
        topic = self._topics.get(spec.name)
        if topic is None:
            if spec.name not in self._allowed:
                raise KeyError(f"node {self._node!r} reads {spec.name!r} without declaring it")
            topic = self._topics[spec.name] = self._bus[spec]
        return topic

    def fresh(self, spec: TopicSpec[T]) -> T | None:
        """The latest message if it is not stale (see ``topics.STALE_AFTER_PERIODS``), else None."""
        entry = self._ages.get(spec.name)
        if entry is None:
            topic = self._topic(spec)
            entry = self._ages[spec.name] = (topic, topic.spec.max_age_s)
        topic, max_age_s = entry
        # ``Topic.fresh`` written out (the same test, ``alive``'s): it runs a score of times a tick.
        value: T | None = topic.latest if self.now_s - topic.published_s <= max_age_s else None
        return value

    def latest(self, spec: TopicSpec[T]) -> T | None:
        """The latest message however old (None before the first)."""
        value: T | None = self._topic(spec).latest
        return value

    def alive(self, spec: TopicSpec[Any]) -> bool:
        alive: bool = self._topic(spec).alive(self.now_s)
        return alive


class Node(ABC):
    """A stage of the app: declared topics, a trigger and a pure ``step``."""

    name: str = ""
    inputs: tuple[TopicSpec[Any], ...] = ()
    feedback: tuple[TopicSpec[Any], ...] = ()
    outputs: tuple[TopicSpec[Any], ...] = ()
    # Topics the node brings to the bus itself (declared next to it, not in
    # the app's table): the app adds them when it adds the node.
    declares: tuple[TopicSpec[Any], ...] = ()
    trigger: Trigger = Rate(100.0)
    # Record the interval between steps (the summary's control period).
    timed: bool = False

    @abstractmethod
    def step(self, inputs: Inputs, now_s: float) -> Outputs | Awaitable[Outputs | None] | None:
        """One step at ``now_s``: read ``inputs``, return ``{topic: message}`` to publish."""

    def close(self) -> None:
        """Release what the node holds; called once when the run ends."""


def order_nodes(nodes: Sequence[Node]) -> list[Node]:
    """Producers before consumers (stable: ties keep the given order).

    Only ``inputs`` make edges; ``feedback`` is read as last published and so
    breaks the loops of a control system (controller -> gate -> controller).
    """
    producers: dict[str, list[int]] = {}
    for index, node in enumerate(nodes):
        for spec in node.outputs:
            producers.setdefault(spec.name, []).append(index)
    after: list[set[int]] = [set() for _ in nodes]
    for index, node in enumerate(nodes):
        for spec in node.inputs:
            after[index].update(p for p in producers.get(spec.name, ()) if p != index)
    ordered: list[int] = []
    placed: set[int] = set()
    while len(ordered) < len(nodes):
        ready = [i for i in range(len(nodes)) if i not in placed and after[i] <= placed]
        if not ready:
            cycle = sorted(nodes[i].name for i in range(len(nodes)) if i not in placed)
            raise ValueError(f"nodes read each other's outputs in a loop: {cycle}; declare one input as feedback")
        ordered.append(ready[0])
        placed.add(ready[0])
    return [nodes[i] for i in ordered]


def check_wiring(nodes: Iterable[Node], bus: Bus) -> None:
    """Every topic a node uses is on the bus; a topic with a rate has one producer.

    Occasional topics (no rate: events) may have many.
    """
    seen: dict[str, str] = {}
    for node in nodes:
        for spec in (*node.inputs, *node.feedback, *node.outputs):
            if spec not in bus:
                raise ValueError(f"node {node.name!r} uses topic {spec.name!r}, which no one declared")
        for spec in node.outputs:
            if spec.rate_hz is None:
                continue
            if spec.name in seen:
                raise ValueError(f"topic {spec.name!r} is published by both {seen[spec.name]!r} and {node.name!r}")
            seen[spec.name] = node.name


async def run_node(
    node: Node,
    bus: Bus,
    clock: Clock,
    *,
    on_stop: Callable[[str], None],
    stats: PeriodStats | None = None,
) -> None:
    """Step ``node`` on its trigger until cancelled; publish what it returns.

    A ``Rate`` node runs on ``clock.run_periodic`` (absolute schedule, missed
    slots skipped); an ``OnMessage`` node parks until its topic publishes.
    """
    inputs = Inputs(bus, node)
    outputs = {spec.name for spec in node.outputs}
    # A coroutine-function step is awaited; a plain one runs inline, with no
    # coroutine per tick (this is the hot loop of a lock-step run).
    is_async = inspect.iscoroutinefunction(node.step)

    def publish(result: Outputs | None, now_s: float) -> None:
        if result:
            for spec, message in result.items():
                if spec.name not in outputs:
                    raise KeyError(f"node {node.name!r} published {spec.name!r} without declaring it")
                bus.publish(spec, message, now_s)

    def stop(reason: str) -> None:
        clock.at_end_of_instant(lambda: on_stop(reason))

    async def step_async(now_s: float) -> None:
        try:
            publish(await node.step(inputs, now_s), now_s)  # type: ignore[misc]
        except StopRun as error:
            stop(error.reason)

    def step_at(now_s: float) -> Awaitable[None] | None:
        inputs.now_s = now_s
        if is_async:
            return step_async(now_s)
        try:
            publish(node.step(inputs, now_s), now_s)  # type: ignore[arg-type]
        except StopRun as error:
            stop(error.reason)
        return None

    trigger = node.trigger
    if not isinstance(trigger, OnMessage):
        # A plain step may be run by a lock-step clock itself, without a loop trip per tick.
        await run_periodic(clock, node.name, trigger.hz, step_at, stats=stats, inline=not is_async)
        return
    if not is_async and isinstance(clock, LockstepClock):
        # A plain step on a lock-step clock: the clock runs it after each
        # publish, as soon as the publisher is done, without waking a task.
        handle = clock.participant(node.name)
        handle.park()  # it never holds time by itself

        def on_message() -> None:
            now_s = clock.now()
            if stats is not None:
                stats.record(now_s)
            step_at(now_s)

        request, until = clock.on_demand(on_message)
        bus[trigger.topic].on_publish(request)
        try:
            await until
        finally:
            handle.close()
        return
    handle = clock.participant(node.name)
    try:
        # The publisher marks us busy synchronously, so that a lock-step
        # clock cannot move on before this node has seen the message.
        pending = 0
        wake = asyncio.Event()

        def notify() -> None:
            nonlocal pending
            pending += 1
            handle.unpark()
            wake.set()

        bus[trigger.topic].on_publish(notify)
        while True:
            if not pending:
                handle.park()
                wake.clear()
                await wake.wait()
            pending -= 1
            now_s = clock.now()
            if stats is not None:
                stats.record(now_s)
            if (work := step_at(now_s)) is not None:
                await work
    finally:
        handle.close()


@dataclass(frozen=True)
class Crash:
    """Why a task ended while the app ran."""

    task: str
    cause: str
    error: BaseException | None


class Supervisor:
    """One task per node; a task that ends on its own is a crash.

    ``request_stop`` cancels every task at once (synchronously), so no node
    steps again after the stop is decided.
    """

    def __init__(self) -> None:
        self.stopping = False
        self.stop_reason: str | None = None
        self.crashes: list[Crash] = []
        # Told of each crash instead of stopping at once; it calls ``request_stop`` when it is done.
        self.on_crash: Callable[[Crash], None] | None = None
        self.stuck: list[str] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._done = asyncio.Event()
        # Process CPU seconds while the tasks ran (``wait``): the benchmarks' measure beside the wall time.
        self.cpu_s = math.nan

    def start(self, name: str, coro: Awaitable[None]) -> None:
        task = asyncio.ensure_future(coro)
        task.set_name(name)
        task.add_done_callback(self._on_done)
        self._tasks.append(task)

    def _on_done(self, task: asyncio.Task[None]) -> None:
        if self.stopping and task.cancelled():
            return
        if task.cancelled():
            crash = Crash(task.get_name(), "cancelled while the app ran", None)
        elif (error := task.exception()) is not None:
            crash = Crash(task.get_name(), f"{type(error).__name__}: {error}", error)
        elif not self.stopping:
            crash = Crash(task.get_name(), "returned while the app ran", None)
        else:
            return
        self.crashes.append(crash)
        if self.on_crash is not None:
            self.on_crash(crash)  # the app brakes the car before it stops the tasks
        else:
            self.request_stop("error")

    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
        if self.stopping:
            return
        self.stopping = True
        for task in self._tasks:
            task.cancel()
        self._done.set()

    async def wait(self) -> None:
        """Until a stop is requested, then until every task has ended (at most ``SHUTDOWN_GRACE_S``).

        A cancellation can be swallowed (``asyncio.wait_for`` on Python 3.10 and
        3.11 loses one that arrives as its inner call completes), so the tasks
        still running are cancelled again until they end. A task that still
        will not end is named in ``stuck`` and left behind: the app stops the
        car and writes its outputs regardless.

        While the tasks run, what existed before them (modules, the route, the
        world) is kept out of the garbage collector's scans (``gc.freeze``):
        the run makes hundreds of short-lived objects per tick, and full
        collections over everything else cost a lock-step run several per cent.
        """
        gc.freeze()
        cpu_start_s = time.process_time()
        try:
            await self._wait()
        finally:
            self.cpu_s = time.process_time() - cpu_start_s
            gc.unfreeze()

    async def _wait(self) -> None:
        await self._done.wait()
        loop = asyncio.get_running_loop()
        deadline_s = loop.time() + SHUTDOWN_GRACE_S
        pending = {task for task in self._tasks if not task.done()}
        while pending:
            _, pending = await asyncio.wait(pending, timeout=0.05)
            if loop.time() > deadline_s:
                self.stuck = sorted(task.get_name() for task in pending)
                return
            for task in pending:
                task.cancel()
