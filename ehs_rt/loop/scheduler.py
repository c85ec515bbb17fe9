"""A fixed-rate scheduler on the monotonic clock with absolute deadlines.

The k-th deadline is ``start + k * period`` computed afresh each time, never by adding
periods up, so there is no drift over hours. A cycle that ends after the next deadline is
an overrun: the schedule skips ahead to the first deadline still in the future, keeping its
phase (as ros2_control's controller manager does), the missed cycles are counted, a warning
is logged at most once per second, and ``max_consecutive_overruns`` overruns in a row raise
:class:`OverrunFault`. An overrun is "own work" when the cycle's work alone (wake-up to
end) took longer than a period, and machine-caused when a late wake-up pushed it over.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable


class OverrunFault(RuntimeError):  # noqa: N818 - a fault, in the safety sense
    """Too many overruns in a row: the loop cannot hold its rate."""

    def __init__(self, consecutive: int, cycle: int, work_s: float, period_s: float):
        self.consecutive = consecutive
        self.cycle = cycle
        self.work_s = work_s
        super().__init__(f"{consecutive} overruns in a row up to cycle {cycle} (last cycle's "
                         f"work {work_s * 1e3:.2f} ms, period {period_s * 1e3:.2f} ms)")


class FixedRateScheduler:
    """``wait()`` until the current cycle's deadline, do the work, ``finish(end_s)``.

    ``spin_s`` > 0 sleeps until that long before the deadline and then spins on the clock,
    trading a little CPU for a lower and steadier wake-up latency. ``log(message, **values)``
    receives the rate-limited overrun warnings.
    """

    def __init__(self, period_s: float, *, spin_s: float = 0.0,
                 max_consecutive_overruns: int = 10,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 log: Callable[..., None] | None = None, log_interval_s: float = 1.0):
        if not period_s > 0:
            raise ValueError(f"period must be > 0, got {period_s}")
        self.period_s = period_s
        self.spin_s = max(0.0, spin_s)
        self.max_consecutive_overruns = max_consecutive_overruns
        self.clock = clock
        self.sleep = sleep
        self.log = log
        self.log_interval_s = log_interval_s
        self.start_s = float("nan")
        self.end_cycle: int | None = None  # set by start()
        self.cycle = 0  # index k of the current cycle
        self.wake_s = float("nan")
        self.overruns = 0
        self.overruns_own_work = 0
        self.missed_cycles = 0
        self.consecutive_overruns = 0
        self._next_log_s = -math.inf
        self._unlogged_missed = 0

    def start(self, start_s: float | None = None, end_cycle: int | None = None) -> None:
        """Cycle 0's deadline is ``start_s`` (default: now). ``end_cycle``: the run's
        cycles are 0 .. end_cycle - 1; a deadline at or past it that an overrun skips is not
        counted as missed (the run ends there anyway)."""
        self.start_s = self.clock() if start_s is None else start_s
        self.end_cycle = end_cycle
        self.cycle = 0

    def deadline(self, cycle: int) -> float:
        return self.start_s + cycle * self.period_s

    def wait(self) -> float:
        """Sleep (and spin) until the current cycle's deadline; the wake-up time."""
        target = self.deadline(self.cycle)
        remaining = target - self.clock()
        if remaining > self.spin_s:
            self.sleep(remaining - self.spin_s)
        if self.spin_s > 0.0:
            while self.clock() < target:
                pass
        self.wake_s = self.clock()
        return self.wake_s

    def finish(self, end_s: float, work_s: float | None = None) -> int:
        """The current cycle's work ended at ``end_s``: move to the next cycle whose deadline
        is still ahead. Returns how many deadlines were skipped (0 when on time).

        ``work_s`` is the cycle's own work when it is not simply end - wake-up (the runtime
        leaves out the time an in-process simulated plant spent answering)."""
        next_cycle = self.cycle + 1
        if end_s <= self.deadline(next_cycle):
            self.cycle = next_cycle
            self.consecutive_overruns = 0
            return 0
        # The first deadline strictly after end_s, on the original grid. The division can
        # land an ulp off a whole number; the comparisons with deadline() settle it.
        target = math.floor((end_s - self.start_s) / self.period_s) + 1
        while target - 1 > next_cycle and self.deadline(target - 1) > end_s:
            target -= 1
        while self.deadline(target) <= end_s:
            target += 1
        target = max(target, next_cycle + 1)
        counted = target if self.end_cycle is None else min(target, max(self.end_cycle,
                                                                         next_cycle))
        missed = counted - next_cycle
        if work_s is None:
            work_s = end_s - self.wake_s
        self.overruns += 1
        self.missed_cycles += missed
        self.consecutive_overruns += 1
        if work_s > self.period_s:
            self.overruns_own_work += 1
        self.cycle = target
        self._unlogged_missed += missed
        if self.log is not None and end_s >= self._next_log_s:
            self.log("loop overrun", missed_cycles=self._unlogged_missed, cycle=target,
                     work_ms=round(work_s * 1e3, 3), overruns=self.overruns)
            self._unlogged_missed = 0
            self._next_log_s = end_s + self.log_interval_s
        if self.consecutive_overruns >= self.max_consecutive_overruns:
            raise OverrunFault(self.consecutive_overruns, target, work_s, self.period_s)
        return missed
