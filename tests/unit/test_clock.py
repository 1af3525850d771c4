"""Lock-step clock and periodic runner: ordering, pacing, skipping."""

from __future__ import annotations

import asyncio

import pytest

from avapp.clock import LockstepClock, PeriodStats, run_periodic

# Run alone, after the parallel part of the suite (make test): the real-time clock's periods.
pytestmark = pytest.mark.realtime


async def _run_for(clock: LockstepClock, until_s: float, tasks: list[asyncio.Task[None]]) -> None:
    handle = clock.participant("stopper")
    await handle.sleep_until(until_s)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    handle.close()


def test_lockstep_interleaves_rates_in_registration_order() -> None:
    log: list[tuple[str, float]] = []

    async def scenario() -> None:
        clock = LockstepClock()
        fast = asyncio.create_task(run_periodic(clock, "fast", 100.0, lambda t: log.append(("fast", t))))
        slow = asyncio.create_task(run_periodic(clock, "slow", 50.0, lambda t: log.append(("slow", t))))
        await _run_for(clock, 0.045, [fast, slow])

    asyncio.run(scenario())
    # 100 Hz ticks at 0, 10, 20, 30, 40 ms; 50 Hz at 0, 20, 40 ms. At shared
    # instants the first-registered task runs first.
    expected = [
        ("fast", 0.0),
        ("slow", 0.0),
        ("fast", 0.01),
        ("fast", 0.02),
        ("slow", 0.02),
        ("fast", 0.03),
        ("fast", 0.04),
        ("slow", 0.04),
    ]
    assert log == expected


def test_lockstep_waits_for_a_busy_participant() -> None:
    """Time does not move while a step awaits other work (an executor, say)."""
    seen: list[float] = []

    async def scenario() -> None:
        clock = LockstepClock()

        async def slow_step(now_s: float) -> None:
            await asyncio.sleep(0.01)  # real time passes, virtual time must not
            seen.append(clock.now() - now_s)

        ticker = asyncio.create_task(run_periodic(clock, "ticker", 100.0, lambda t: None))
        slow = asyncio.create_task(run_periodic(clock, "slow", 100.0, slow_step))
        await _run_for(clock, 0.03, [ticker, slow])

    asyncio.run(scenario())
    assert seen and all(delta == 0.0 for delta in seen)


def test_lone_participant_yields_to_the_loop() -> None:
    async def scenario() -> int:
        clock = LockstepClock()
        count = 0

        def step(now_s: float) -> None:
            nonlocal count
            count += 1

        task = asyncio.create_task(run_periodic(clock, "alone", 1000.0, step))
        for _ in range(20):
            await asyncio.sleep(0)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return count

    ticks = asyncio.run(scenario())
    assert 0 < ticks <= 20


def test_period_stats_percentiles() -> None:
    stats = PeriodStats("x", 0.01)
    for i in range(101):
        stats.record(i * 0.01 + (0.005 if i == 50 else 0.0))
    p = stats.percentiles_ms()
    assert p["p50"] == pytest.approx(10.0, abs=1e-6)
    assert p["max"] == pytest.approx(15.0, abs=1e-6)


def test_cancelled_waiter_does_not_block_the_others() -> None:
    ticks: list[float] = []

    async def scenario() -> None:
        clock = LockstepClock()
        a = asyncio.create_task(run_periodic(clock, "a", 100.0, lambda t: ticks.append(t)))
        b = asyncio.create_task(run_periodic(clock, "b", 10.0, lambda t: None))
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        b.cancel()
        await _run_for(clock, 0.05, [a])

    asyncio.run(scenario())
    # "a" registered before the stopper, so it also runs at the stop instant.
    assert ticks[-1] == pytest.approx(0.05)
    assert len(ticks) == 6


def _ticks_of(inline: bool) -> list[tuple[str, float]]:
    log: list[tuple[str, float]] = []

    async def scenario() -> None:
        clock = LockstepClock()

        async def awaits(now_s: float) -> None:
            await asyncio.sleep(0)
            log.append(("awaits", now_s))

        tasks = [
            asyncio.create_task(run_periodic(clock, "fast", 100.0, lambda t: log.append(("fast", t)), inline=inline)),
            asyncio.create_task(run_periodic(clock, "awaits", 50.0, awaits)),
            asyncio.create_task(run_periodic(clock, "slow", 25.0, lambda t: log.append(("slow", t)), inline=inline)),
        ]
        await _run_for(clock, 0.085, tasks)

    asyncio.run(scenario())
    return log


def test_inline_steps_keep_the_order_and_the_instants() -> None:
    """The clock stepping a plain step itself changes nothing but the cost."""
    inline = _ticks_of(inline=True)
    assert inline == _ticks_of(inline=False)
    assert inline[:4] == [("fast", 0.0), ("awaits", 0.0), ("slow", 0.0), ("fast", 0.01)]


def test_an_inline_step_that_raises_ends_its_task_and_the_others_step_on() -> None:
    """After a crash the app brakes the car to a standstill on this clock, so time must go on."""
    ticks: list[float] = []

    async def scenario() -> BaseException | None:
        clock = LockstepClock()

        def fails(now_s: float) -> None:
            if now_s >= 0.03:
                raise RuntimeError("boom")

        failing = asyncio.create_task(run_periodic(clock, "fails", 100.0, fails, inline=True))
        other = asyncio.create_task(run_periodic(clock, "other", 100.0, ticks.append, inline=True))
        done, _ = await asyncio.wait([failing, other], timeout=5, return_when=asyncio.FIRST_COMPLETED)
        for _ in range(5):
            await asyncio.sleep(0)
        other.cancel()
        await asyncio.gather(other, return_exceptions=True)
        assert done == {failing}
        return failing.exception()

    error = asyncio.run(scenario())
    assert isinstance(error, RuntimeError) and str(error) == "boom"
    # "other" steps on past the failed instant, on its own schedule.
    assert len(ticks) > 4
    assert ticks == pytest.approx([round(0.01 * i, 9) for i in range(len(ticks))])


def test_a_lone_inline_participant_yields_to_the_loop_each_instant() -> None:
    async def scenario() -> int:
        clock = LockstepClock()
        count = 0

        def step(now_s: float) -> None:
            nonlocal count
            count += 1

        task = asyncio.create_task(run_periodic(clock, "alone", 1000.0, step, inline=True))
        for _ in range(20):
            await asyncio.sleep(0)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return count

    ticks = asyncio.run(scenario())
    assert 5 < ticks <= 21


def test_a_cancelled_inline_task_does_not_block_the_others() -> None:
    ticks: list[float] = []

    async def scenario() -> None:
        clock = LockstepClock()
        a = asyncio.create_task(run_periodic(clock, "a", 100.0, ticks.append, inline=True))
        b = asyncio.create_task(run_periodic(clock, "b", 10.0, lambda t: None, inline=True))
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        b.cancel()
        await _run_for(clock, 0.05, [a])

    asyncio.run(scenario())
    assert ticks[-1] == pytest.approx(0.05)
    assert len(ticks) == 6
