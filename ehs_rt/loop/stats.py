"""Per-cycle timing, preallocated, and its summaries (p50 / p99 / p99.9 / max in µs)."""

from __future__ import annotations

import numpy as np

# One row per cycle, seconds.
# read_s, control_s, write_s are wall-clock phases; work_s is the loop thread's own CPU time
# in the cycle. The time an in-process simulated plant spends answering inside read() and
# write() is plant_s (wall clock), counted in none of the others.
TIMING_COLUMNS = ("wake_latency_s", "read_s", "control_s", "write_s", "work_s", "period_s",
                  "plant_s")
WAKE, READ, CONTROL, WRITE, WORK, PERIOD, PLANT = range(len(TIMING_COLUMNS))


def summarize_us(samples_s: np.ndarray) -> dict[str, float]:
    """p50, p99, p99.9 and max of samples in seconds, in µs (NaN samples left out)."""
    values = np.asarray(samples_s, dtype=float)
    values = values[~np.isnan(values)] * 1e6
    if values.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "p999": float("nan"),
                "max": float("nan")}
    p50, p99, p999 = np.percentile(values, [50.0, 99.0, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p999": float(p999),
            "max": float(values.max())}


class TimingLog:
    """Timing rows of the last ``capacity`` cycles, allocated once: a ring once it is full
    (``count`` goes on counting; the statistics are over the rows kept)."""

    def __init__(self, capacity: int):
        self.rows = np.full((capacity, len(TIMING_COLUMNS)), np.nan)
        self.capacity = capacity
        self.count = 0

    def record(self, wake_latency_s: float, read_s: float, control_s: float, write_s: float,
               work_s: float, period_s: float, plant_s: float = 0.0) -> None:
        if not self.capacity:
            return
        # One assignment of a tuple: a single call into numpy instead of seven.
        self.rows[self.count % self.capacity] = (wake_latency_s, read_s, control_s, write_s,
                                                 work_s, period_s, plant_s)
        self.count += 1

    def last(self) -> np.ndarray:
        return self.rows[(self.count - 1) % self.capacity]

    def column(self, index: int) -> np.ndarray:
        return self.rows[: min(self.count, self.capacity), index]

    def summary(self, overruns: int, overruns_own_work: int, missed_cycles: int) -> dict:
        return {
            "wake_latency_us": summarize_us(self.column(WAKE)),
            "read_us": summarize_us(self.column(READ)),
            "control_us": summarize_us(self.column(CONTROL)),
            "write_us": summarize_us(self.column(WRITE)),
            "work_us": summarize_us(self.column(WORK)),
            "period_us": summarize_us(self.column(PERIOD)),
            "plant_us": summarize_us(self.column(PLANT)),
            "overruns": overruns,
            "overruns_own_work": overruns_own_work,
            "missed_cycles": missed_cycles,
        }
