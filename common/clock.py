"""The two clocks a node runs on, as objects (DESIGN.md principle 4).

A node is given one clock and asks it the time (:meth:`RunClock.now_us`), waits on it for
its next tick (:meth:`RunClock.wait_until`) and reads its policies from its properties —
never from the clock's name:

* :class:`VirtualClock` — simulated time, as fast as the CPU allows, deterministic. The
  time is the node's current tick (:meth:`RunClock.advance`); waiting returns at once
  (what holds a tick back is conservative synchronisation, :mod:`common.sync`).
* :class:`WallClock` — real time since the run's origin. :meth:`wait_until` sleeps until
  the tick's time and counts the ticks that start later than a tolerance (overruns), with
  the worst lateness; the node's summary carries both (:meth:`RunClock.stats`).

Time is integer microseconds.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod


class RunClock(ABC):
    """What a node needs of its clock."""

    kind: str
    """"virtual" or "wall" (for messages and configs, not for decisions)."""
    conservative: bool
    """Deliveries are taken by time stamp behind a horizon (conservative synchronisation,
    :mod:`common.sync`: promises sent, horizons awaited, data messages carry the step's
    promise), rather than as they arrive."""
    log_flush_interval_s: float
    """Wall time a :class:`~common.runtime.RunLog` may keep records in memory: batched on
    the virtual clock (many records, fast), each at once on the wall clock."""

    @abstractmethod
    def now_us(self) -> int:
        """The current time, µs."""

    def start(self) -> None:  # noqa: B027 (optional hook)
        """Called once when the node's loop begins (the wall clock fixes its origin)."""

    def advance(self, t_us: int) -> None:  # noqa: B027 (optional hook)
        """The node runs its tick at ``t_us`` now (the virtual clock's time)."""

    @abstractmethod
    def wait_until(self, t_us: int) -> None:
        """Return when the node may run its tick at ``t_us``."""

    def stats(self) -> dict:
        """Ticks that started late: ``{"overruns": n, "worst_late_ms": x}``."""
        return {"overruns": 0, "worst_late_ms": 0.0}


class VirtualClock(RunClock):
    """Simulated time: the time of the tick being run."""

    kind = "virtual"
    conservative = True
    log_flush_interval_s = 0.1

    def __init__(self) -> None:
        self.t_us = 0

    def now_us(self) -> int:
        return self.t_us

    def advance(self, t_us: int) -> None:
        self.t_us = t_us

    def wait_until(self, t_us: int) -> None:
        """At once: simulated time does not wait."""


class WallClock(RunClock):
    """Real time since ``origin_unix_us`` (0: the moment :meth:`start` is called).

    Nodes sharing an origin share one timeline, so a restarted node's stamps stay
    comparable. A tick that starts more than ``tolerance_us`` after its time is an overrun.
    """

    kind = "wall"
    conservative = False
    log_flush_interval_s = 0.0
    TOLERANCE_US = 2_000
    """Default lateness counted as an overrun, µs (above the sleep jitter of a busy host)."""

    def __init__(self, origin_unix_us: int = 0, tolerance_us: int = TOLERANCE_US):
        self.origin_unix_us = origin_unix_us
        self.tolerance_us = tolerance_us
        self.ticks = 0
        self.overruns = 0
        self.worst_late_us = 0

    def now_us(self) -> int:
        return time.time_ns() // 1000 - self.origin_unix_us

    def start(self) -> None:
        if self.origin_unix_us == 0:
            self.origin_unix_us = time.time_ns() // 1000

    def wait_until(self, t_us: int) -> None:
        """Sleep until ``t_us``; count the tick if it starts late."""
        delay_us = t_us - self.now_us()
        if delay_us > 0:
            time.sleep(delay_us / 1e6)
        late = self.now_us() - t_us
        self.ticks += 1
        if late > self.tolerance_us:
            self.overruns += 1
        if late > self.worst_late_us:
            self.worst_late_us = late

    def stats(self) -> dict:
        return {"overruns": self.overruns, "worst_late_ms": self.worst_late_us / 1e3}


def make_clock(kind: str, wall_origin_unix_us: int = 0) -> RunClock:
    """The clock named by a config's ``clock`` ("virtual" or "wall")."""
    if kind == "virtual":
        return VirtualClock()
    if kind == "wall":
        return WallClock(wall_origin_unix_us)
    raise ValueError(f"clock must be virtual or wall, not {kind!r}")
