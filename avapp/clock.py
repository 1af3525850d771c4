"""One clock abstraction for the whole app, and the periodic task runner.

Two clocks implement it:

- ``RealClock``: the event loop's monotonic clock, as on the car (and in
  ``--sim`` without ``--fast``).
- ``LockstepClock``: virtual time for ``--fast`` runs. Every periodic task is
  a *participant*; time jumps to the earliest deadline only once every
  participant is waiting on the clock. A participant that is busy (in an
  executor, say) holds time still, so results never depend on how fast the
  machine is. Participants due at the same instant wake in registration
  order, which makes the data flow within one tick fixed (plant, sensors,
  estimator, controller, gate, referee) and the run bit-reproducible. They
  wake one at a time: the next waits until the one before it waits again.

Periodic tasks pace against an absolute schedule (``start + k * period``) so
timing errors do not accumulate; a late tick skips the missed ones instead of
bursting.

A periodic task whose step never awaits (``run_periodic(..., inline=True)``)
is stepped by the lock-step clock itself when its turn comes, in the same
order and at the same instants, without a trip through the event loop per
step (the loop still turns once per instant); this is most of what a
lock-step run's scheduling costs.
"""

from __future__ import annotations

import asyncio
import heapq
import inspect
import math
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field


class Participant:
    """A handle through which one task waits on the clock."""

    def __init__(self, clock: Clock, name: str, order: int) -> None:
        self.clock = clock
        self.name = name
        self.order = order
        self._closed = False

    async def sleep_until(self, deadline_s: float) -> None:
        await self.clock._sleep_until(self, deadline_s)

    def park(self) -> None:
        """Stop holding time: the task now waits on something other than the clock.

        A task that waits for a message (a camera frame, a gamepad event) parks
        so that a lock-step clock does not wait for it; whoever hands it the
        message calls ``unpark()`` at once, before time can move on.
        """
        if not self._closed:
            self.clock._park(self)

    def unpark(self) -> None:
        """Hold time again (idempotent)."""
        if not self._closed:
            self.clock._unpark(self)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.clock._remove(self)


class Clock(ABC):
    """Monotonic time in seconds since the clock started."""

    def __init__(self) -> None:
        self._next_order = 0

    @abstractmethod
    def now(self) -> float: ...

    @property
    @abstractmethod
    def lockstep(self) -> bool: ...

    def participant(self, name: str) -> Participant:
        """Register a task that will wait on this clock; close() it when done."""
        handle = Participant(self, name, self._next_order)
        self._next_order += 1
        self._add(handle)
        return handle

    def _add(self, handle: Participant) -> None:
        del handle

    def _remove(self, handle: Participant) -> None:
        del handle

    def _park(self, handle: Participant) -> None:
        del handle

    def _unpark(self, handle: Participant) -> None:
        del handle

    def at_end_of_instant(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` once every task due now has stepped (at once on a real clock).

        A run that ends at ``t`` thus ends after the whole tick ``t``: every node
        due at ``t`` steps and publishes first, whatever the tick order.
        """
        callback()

    @abstractmethod
    async def _sleep_until(self, handle: Participant, deadline_s: float) -> None: ...


class RealClock(Clock):
    """The system's monotonic clock, zeroed when the clock is made.

    Not ``loop.time()``: uvloop's is libuv's cached millisecond clock, too
    coarse for differentiating at 100 Hz.
    """

    def __init__(self) -> None:
        super().__init__()
        self._origin_s = time.monotonic()

    @property
    def lockstep(self) -> bool:
        return False

    def now(self) -> float:
        return time.monotonic() - self._origin_s

    async def _sleep_until(self, handle: Participant, deadline_s: float) -> None:
        # The loop's timers may fire up to a millisecond early; finish the wait
        # so that a step never runs before its slot.
        while (remaining_s := deadline_s - self.now()) > 0.0:
            await asyncio.sleep(remaining_s)


class _Inline:
    """A periodic task that the lock-step clock steps itself (``LockstepClock.run_inline``).

    ``tick()`` runs one step at the clock's time and returns the next
    deadline; ``done`` is what the task awaits: cancelled with the task, or
    failed with what a step raised.
    """

    __slots__ = ("done", "tick")

    def __init__(self, tick: Callable[[], float], done: asyncio.Future[None]) -> None:
        self.tick = tick
        self.done = done


class LockstepClock(Clock):
    """Virtual time that advances only when every participant waits."""

    def __init__(self, start_s: float = 0.0) -> None:
        super().__init__()
        self._now_s = start_s
        self._participants: set[int] = set()
        # Who waits for which deadline: a task's future to wake it, or a task the clock steps itself.
        self._waiting: list[tuple[float, int, asyncio.Future[None] | _Inline]] = []
        self._advance_scheduled = False
        self._instant_end: list[Callable[[], None]] = []
        self._started = False
        # A step the clock ran itself raised: the run is over, nothing steps any more.
        # Message-triggered steps the clock runs itself, due now, in the order of their messages.
        self._ready: deque[_Inline] = deque()
        # The latest slot of each schedule (start, period): its tick and its time.
        self._deadlines: dict[tuple[float, float], tuple[int, float]] = {}

    @property
    def lockstep(self) -> bool:
        return True

    def now(self) -> float:
        return self._now_s

    def _add(self, handle: Participant) -> None:
        self._participants.add(handle.order)

    def _remove(self, handle: Participant) -> None:
        self._participants.discard(handle.order)
        self._waiting = [w for w in self._waiting if w[1] != handle.order]
        heapq.heapify(self._waiting)
        # Through the loop, not at once: a task that ends by crashing removes
        # itself before the supervisor hears of it, and must not let the clock
        # run on meanwhile (a new instant waits for the loop's next turn).
        if not self._started:
            self._advance_if_all_wait()
        elif not self._advance_scheduled:
            self._advance_scheduled = True
            asyncio.get_running_loop().call_soon(self._advance)

    def _park(self, handle: Participant) -> None:
        self._participants.discard(handle.order)
        self._advance_if_all_wait()

    def _unpark(self, handle: Participant) -> None:
        self._participants.add(handle.order)

    def at_end_of_instant(self, callback: Callable[[], None]) -> None:
        self._instant_end.append(callback)
        self._advance_if_all_wait()

    async def _sleep_until(self, handle: Participant, deadline_s: float) -> None:
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._waiting, (max(deadline_s, self._now_s), handle.order, future))
        self._advance_if_all_wait()
        try:
            if future.done():
                # Woken at once (it was the only one due): still let the loop run.
                await asyncio.sleep(0)
            await future
        except asyncio.CancelledError:
            self._waiting = [w for w in self._waiting if w[2] is not future]
            heapq.heapify(self._waiting)
            raise

    def deadline_s(self, start_s: float, period_s: float, tick: int) -> float:
        """``round(start_s + tick * period_s, 9)``, the tick's slot, worked out once for all who share it.

        The rounding (so that tasks at different rates agree on shared
        instants) costs more than a step's scheduling; the tasks of one rate
        ask for the same slots one after the other.
        """
        key = (start_s, period_s)
        last = self._deadlines.get(key)
        if last is not None and last[0] == tick:
            return last[1]
        value = round(start_s + tick * period_s, 9)
        self._deadlines[key] = (tick, value)
        return value

    async def run_inline(self, handle: Participant, first_deadline_s: float, tick: Callable[[], float]) -> None:
        """Let the clock step ``handle``'s task: ``tick()`` at each deadline, until cancelled.

        ``tick`` runs one step at the clock's time (which is its deadline) and
        returns the next deadline. It runs when the task would have woken,
        so the order of the steps is that of ``sleep_until`` and a step;
        only the trip through the event loop is saved. What a tick raises
        ends the task with that error; the others step on (the app brakes
        the car to a standstill after a crash, on this clock).
        """
        entry = _Inline(tick, asyncio.get_running_loop().create_future())
        heapq.heappush(self._waiting, (max(first_deadline_s, self._now_s), handle.order, entry))
        self._advance_if_all_wait()
        try:
            await entry.done
        finally:
            self._waiting = [w for w in self._waiting if w[2] is not entry]
            heapq.heapify(self._waiting)

    def on_demand(self, step: Callable[[], object]) -> tuple[Callable[[], None], Awaitable[None]]:
        """A step the clock runs itself whenever asked: ``(request, until)``.

        ``request()`` (from a publish) has ``step()`` run as soon as the step
        in progress (the publisher's) has finished, before anyone later in the
        instant, once per request, as a parked task woken by the message
        would. ``until`` is what the task awaits: cancelled with it, or failed
        with what a step raised.
        """

        def tick() -> float:
            step()
            return 0.0  # no deadline: it runs again on the next request

        entry = _Inline(tick, asyncio.get_running_loop().create_future())

        def request() -> None:
            if not entry.done.done():
                self._ready.append(entry)
                self._advance_if_all_wait()

        return request, entry.done

    def _advance_if_all_wait(self) -> None:
        if self._advance_scheduled or len(self._waiting) < len(self._participants):
            return
        if not self._waiting and not self._instant_end and not self._ready:
            return
        if self._started:
            # Every task has registered: wake the next one now (its task still
            # resumes through the loop), which halves the loop turns per tick.
            self._advance()
            return
        # The first advance is deferred to the loop so that tasks created but
        # not yet started get to register first.
        self._advance_scheduled = True
        asyncio.get_running_loop().call_soon(self._advance)

    def _advance(self, turned: bool = False) -> None:
        """Wake (or step) whoever is due next, if every participant waits.

        ``turned``: the event loop has turned since the last step, so a step
        the clock runs itself may begin a new instant.
        """
        self._advance_scheduled = False
        self._started = True
        waiting = self._waiting
        # Steps the clock runs itself follow one another here until a task
        # must wake, or a new instant begins (the loop gets its turn first).
        ready = self._ready
        while len(waiting) >= len(self._participants):
            if ready:
                # A message's step: before anything else, as soon as its publisher is done.
                entry = ready.popleft()
                if entry.done.done():
                    continue
                if self._tick(entry) is None:
                    return
                continue
            if self._instant_end and (not waiting or waiting[0][0] > self._now_s):
                # Everyone due now has stepped: the instant is over.
                callbacks, self._instant_end = self._instant_end, []
                for callback in callbacks:
                    callback()
                continue
            if not waiting:
                return
            # One participant at a time: the next one due wakes only once this one
            # waits again, so a step that awaits (a device, an executor) still
            # finishes before the steps after it in the tick begin.
            deadline_s, order, item = waiting[0]
            if isinstance(item, _Inline):
                if item.done.done():  # cancelled meanwhile: move on to the next
                    heapq.heappop(waiting)
                    continue
                if deadline_s > self._now_s:
                    if not turned:
                        # As a task's wake-up would, let the loop turn before a new instant.
                        self._advance_scheduled = True
                        asyncio.get_running_loop().call_soon(self._advance, True)
                        return
                    turned = False
                heapq.heappop(waiting)
                self._now_s = deadline_s
                next_s = self._tick(item)
                if next_s is None:
                    return
                now_s = self._now_s  # max(next_s, now_s), written out: this runs every step
                heapq.heappush(waiting, (now_s if now_s > next_s else next_s, order, item))
                continue
            heapq.heappop(waiting)
            if item.done():  # cancelled meanwhile: move on to the next
                continue
            self._now_s = deadline_s
            item.set_result(None)
            return

    def _tick(self, entry: _Inline) -> float | None:
        """Run one step the clock steps itself; None if it raised (its task then ends as it would have).

        An error fails the task with it, a cancellation cancels it; the task's
        end removes it from the clock, which steps the others on (the supervisor
        hears of the crash on the loop's next turn). ``KeyboardInterrupt`` and
        ``SystemExit`` go on up, as out of a task.
        """
        try:
            return entry.tick()
        except BaseException as error:
            if isinstance(error, asyncio.CancelledError):
                entry.done.cancel()
            elif isinstance(error, Exception):
                entry.done.set_exception(error)
            else:
                raise
            return None


@dataclass
class PeriodStats:
    """Observed intervals between the ticks of one periodic task."""

    name: str
    period_s: float
    intervals_s: list[float] = field(default_factory=list)
    overruns: int = 0
    _last_tick_s: float | None = None

    def record(self, now_s: float) -> None:
        if self._last_tick_s is not None:
            self.intervals_s.append(now_s - self._last_tick_s)
        self._last_tick_s = now_s

    def percentiles_ms(self) -> dict[str, float]:
        """p50, p99 and max of the tick interval in milliseconds (NaN before two ticks)."""
        if not self.intervals_s:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan}
        ordered = sorted(self.intervals_s)

        def pick(q: float) -> float:
            return round(1e3 * ordered[min(len(ordered) - 1, int(q * (len(ordered) - 1) + 0.5))], 6)

        return {"p50": pick(0.50), "p99": pick(0.99), "max": round(1e3 * ordered[-1], 6)}


StepFn = Callable[[float], "Awaitable[None] | None"]


async def run_periodic(
    clock: Clock,
    name: str,
    rate_hz: float,
    step: StepFn,
    *,
    stats: PeriodStats | None = None,
    inline: bool = False,
) -> None:
    """Call ``step(now_s)`` at ``rate_hz`` on ``clock`` until cancelled.

    ``step`` may be a plain function or a coroutine function; a coroutine
    (executor work, say) holds a lockstep clock until it finishes.
    ``inline``: ``step`` never returns an awaitable, so a lock-step clock
    may call it itself (same order, same instants, no loop trip per step).
    """
    period_s = 1.0 / rate_hz
    handle = clock.participant(name)
    try:
        start_s = clock.now()
        tick = 0
        if inline and isinstance(clock, LockstepClock):
            lockstep = clock
            # ``deadline_s`` written out below (its schedule's key made once): this runs every step.
            slots, key = lockstep._deadlines, (start_s, period_s)

            def step_inline() -> float:
                nonlocal tick
                now_s = lockstep._now_s
                if stats is not None:
                    stats.record(now_s)
                if step(now_s) is not None:
                    raise TypeError(f"{name}: an inline step returned an awaitable")
                tick += 1
                missed = math.floor((lockstep._now_s - start_s) / period_s) - tick
                if missed > 0:
                    tick += missed
                    if stats is not None:
                        stats.overruns += missed
                last = slots.get(key)
                if last is not None and last[0] == tick:
                    return last[1]
                value = round(start_s + tick * period_s, 9)
                slots[key] = (tick, value)
                return value

            await clock.run_inline(handle, clock.deadline_s(start_s, period_s, tick), step_inline)
            return
        while True:
            # Rounded so that tasks at different rates agree on shared instants.
            await handle.sleep_until(round(start_s + tick * period_s, 9))
            now_s = clock.now()
            if stats is not None:
                stats.record(now_s)
            result = step(now_s)
            if result is not None and inspect.isawaitable(result):
                await result
            tick += 1
            missed = math.floor((clock.now() - start_s) / period_s) - tick
            if missed > 0:
                # Skip ticks whose slot has fully passed instead of bursting.
                tick += missed
                if stats is not None:
                    stats.overruns += missed
    finally:
        handle.close()
