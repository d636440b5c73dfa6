"""Clocks and absolute-deadline scheduling, with a fake clock for tests.

Deadlines are absolute: deadline_k = start + k * period, computed from k (never accumulated with
``+=`` on floats, never ``sleep(period)``), so they cannot drift. The real clock waits in two
phases: ``time.sleep`` until ``spin_s`` before the deadline, then a busy spin on the monotonic
clock. An overrun (a deadline already more than one period in the past when the loop asks for it)
is counted; the catch-up policy decides what happens next:

* ``skip`` (default): deadlines a whole period or more behind are dropped; the loop serves the
  latest grid point that has passed (less than a period late) and continues on the original grid
  (what a sensor does: samples stay on a fixed grid).
* ``burst``: every missed deadline is served immediately, one after another.
* ``slip``: the loop's own lateness moves the grid (see :class:`Schedule`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

from plant_emulator.errors import ParameterError

NS = 1_000_000_000


class Clock(Protocol):
    def now_ns(self) -> int:
        """Monotonic time in nanoseconds (system-wide on Linux: comparable across processes)."""
        ...

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Return at or after ``deadline_ns``, as close to it as the clock can."""
        ...


@dataclass
class MonotonicClock:
    """The host's CLOCK_MONOTONIC with a hybrid sleep-then-spin wait."""

    spin_s: float = 300e-6

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        spin_ns = int(self.spin_s * NS)
        remaining = deadline_ns - time.monotonic_ns()
        if remaining > spin_ns:
            time.sleep((remaining - spin_ns) / NS)
        while time.monotonic_ns() < deadline_ns:
            pass


@dataclass
class FakeClock:
    """A clock that only moves when told to: sleeping jumps to the deadline (plus ``lag_ns``)."""

    t_ns: int = 0
    lag_ns: int = 0

    def now_ns(self) -> int:
        return self.t_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        if deadline_ns > self.t_ns:
            self.t_ns = deadline_ns + self.lag_ns

    def advance_ns(self, dt_ns: int) -> None:
        self.t_ns += dt_ns


@dataclass
class Slips:
    """The emulator's own lateness absorbed by slipping its grid: count, total and largest."""

    count: int = 0
    total_ns: int = 0
    max_ns: int = 0

    def add(self, late_ns: int) -> None:
        self.count += 1
        self.total_ns += late_ns
        self.max_ns = max(self.max_ns, late_ns)

    def as_dict(self) -> dict[str, float]:
        return {"count": self.count, "total_ms": self.total_ns / 1e6, "max_ms": self.max_ns / 1e6}


POLICIES = ("slip", "skip", "burst")


@dataclass
class Schedule:
    """Absolute deadlines on a fixed grid, with the catch-up policy applied on arrival.

    ``deadline_ns(k) = start_ns + k * period_ns``; only a slip moves ``start_ns``.

    * ``slip``: when the loop arrives more than ``slip_threshold_ns`` after a deadline (it was
      itself descheduled), the grid moves by that lateness: the deadline becomes now, every later
      one moves with it, nothing is skipped (plant time pauses). Counted in :attr:`slips`.
    * ``skip``: a deadline a whole period or more behind is dropped; the loop serves the latest
      grid point that has passed and stays on the original grid.
    * ``burst``: every missed deadline is served, one after another.
    """

    clock: Clock
    period_ns: int
    start_ns: int
    policy: str = "skip"
    slip_threshold_ns: int = 0  # slip policy: lateness that counts as the loop's own stall
    index: int = 0  # the sample whose deadline is next
    overruns: int = 0  # episodes of being more than a period late (a stall counts once)
    skipped: int = 0  # deadlines dropped by the skip policy
    slips: Slips = field(default_factory=Slips)
    _behind: bool = False

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ParameterError(f"period must be > 0 ns, got {self.period_ns}")
        if self.policy not in POLICIES:
            raise ParameterError(
                f"catch-up policy must be one of {', '.join(POLICIES)}, got {self.policy!r}"
            )
        if self.policy == "slip" and self.slip_threshold_ns <= 0:
            self.slip_threshold_ns = self.period_ns // 4

    def deadline_ns(self, k: int) -> int:
        return self.start_ns + k * self.period_ns

    def arrive(self, now_ns: int) -> tuple[int, int]:
        """The loop is ready to serve the next deadline at ``now_ns``: apply the policy.

        Returns (sample index, its deadline) and moves on to the next index."""
        deadline = self.deadline_ns(self.index)
        late_by = now_ns - deadline
        if self.policy == "slip":
            if late_by > self.slip_threshold_ns:
                self.slips.add(late_by)
                self.start_ns += late_by
                deadline = now_ns
        elif late_by <= self.period_ns:
            self._behind = False
        else:
            if not self._behind:
                self.overruns += 1
            self._behind = self.policy == "burst"  # a burst stays behind until it caught up
            if self.policy == "skip":
                # drop the deadlines already a period or more behind; serve the latest grid
                # point that has passed (less than a period late)
                behind = late_by // self.period_ns
                self.skipped += behind
                self.index += behind
                deadline = self.deadline_ns(self.index)
        k = self.index
        self.index += 1
        return k, deadline

    def wait_next(self) -> tuple[int, int]:
        """Wait for the next deadline (the clock's own wait); returns (sample index, lateness)."""
        self.clock.sleep_until_ns(self.deadline_ns(self.index))
        k, deadline = self.arrive(self.clock.now_ns())
        self.clock.sleep_until_ns(deadline)
        return k, self.clock.now_ns() - deadline
