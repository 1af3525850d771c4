"""Sensor timing in the simulator: every measurement is taken at its capture time and delivered later.

A real sensor reports the world as it was: a camera frame leaves the driver
about 60 ms after its exposure, cones come out of detection later still, the
VESC's telemetry crosses a serial link. The simulator's sources sample the
truth at their capture time, stamp the message with it, and hand it over
only when its latency has passed (``DelayLine``). "Truth" then means no
estimation error, not no delay.

``SimTimingConfig.profile`` (``[sim.timing]``, in ``avapp.config``) picks ``realistic`` (the default of
``avapp --sim``) or ``ideal`` (zero latency, no quantisation: the state as
the controller-level tests want it).
"""

from __future__ import annotations

import bisect
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class DelayLine(Generic[T]):
    """Samples wait here from their capture until ``capture + latency``; the newest due one comes out.

    With zero latency a sample comes out in the same tick it was pushed, so
    the ideal profile behaves exactly as a direct hand-over.
    """

    def __init__(self, latency_s: float) -> None:
        if not latency_s >= 0.0:
            raise ValueError(f"latency must be >= 0 s, got {latency_s}")
        self.latency_s = latency_s
        self._queue: deque[tuple[float, T]] = deque()

    def push(self, capture_s: float, sample: T) -> None:
        self._queue.append((capture_s, sample))

    def pop_due(self, now_s: float) -> T | None:
        """The newest sample whose latency has passed (older due ones are dropped), or None."""
        due: T | None = None
        # A few microseconds of tolerance: clock times are sums of periods.
        while self._queue and self._queue[0][0] + self.latency_s <= now_s + 1e-9:
            due = self._queue.popleft()[1]
        return due

    def __len__(self) -> int:
        return len(self._queue)


class History(Generic[T]):
    """The last ``span_s`` of a time series, looked up by time: the value as it was at ``t``."""

    def __init__(self, span_s: float) -> None:
        self.span_s = span_s
        self._times: list[float] = []
        self._values: list[T] = []

    def record(self, time_s: float, value: T) -> None:
        if self._times and time_s < self._times[-1]:
            raise ValueError(f"history goes back in time: {time_s} after {self._times[-1]}")
        if self._times and time_s == self._times[-1]:
            self._values[-1] = value
            return
        self._times.append(time_s)
        self._values.append(value)
        # Trim in batches: a list slice is cheaper than a deque bisect.
        if len(self._times) > 64 and self._times[0] < time_s - 2 * self.span_s:
            keep = bisect.bisect_left(self._times, time_s - self.span_s) - 1
            if keep > 0:
                del self._times[:keep]
                del self._values[:keep]

    def at(self, time_s: float) -> T | None:
        """The last value recorded at or before ``time_s`` (the oldest kept one if earlier), None if empty."""
        if not self._times:
            return None
        i = bisect.bisect_right(self._times, time_s + 1e-9) - 1
        return self._values[max(i, 0)]


def quantise(value: float, step: float) -> float:
    """``value`` rounded to a multiple of ``step``, as an integer field of a VESC reply carries it."""
    return round(value / step) * step
