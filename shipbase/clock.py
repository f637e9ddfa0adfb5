"""The clock the process loops run on, injected so they can run on a simulated one.

``WallClock`` is the machine's monotonic clock (``time.perf_counter``);
``SimClock`` is a number that only moves when something waits on it, so a loop
with deadlines, staleness and alarm rate limits runs in a unit test in
microseconds and repeats exactly. Both give seconds as floats.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on this clock (monotonic; the origin means nothing)."""
        ...

    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` pass (nothing when <= 0)."""
        ...


class WallClock:
    """The machine's monotonic clock."""

    __slots__ = ()

    def now(self) -> float:
        return time.perf_counter()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class SimClock:
    """A simulated clock: ``sleep`` advances it, nothing else does."""

    __slots__ = ("t",)

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.t += seconds

    def advance_to(self, t: float) -> None:
        """Move forward to ``t`` (never backwards)."""
        if t > self.t:
            self.t = t


WALL = WallClock()
