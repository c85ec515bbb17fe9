"""The fixed-rate loop (ehs_rt/loop): scheduler arithmetic, timing statistics, the real-time
setup of the process, the loop's config section, and the loop inside ``runtime.run``.

All scheduler arithmetic runs on a fake clock (``clock`` and ``sleep`` injected): the machine
is shared and noisy, so no test asserts a time or duration measured on the real clock. The
runs on the real clock assert counts and structure only.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import itertools
import math
import os
import random
import sys
import time
import tracemalloc
from collections.abc import Callable, Iterator
from dataclasses import replace
from fractions import Fraction
from pathlib import Path

import can
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from ehs_rt import hal, runtime, signals
from ehs_rt.config import DEFAULT_CONFIG_DIR, Config, ConfigError
from ehs_rt.config.loader import load_runtime, read_yaml
from ehs_rt.control import layout
from ehs_rt.control.controllers import Controller
from ehs_rt.drivers.can_backend import CanBackend
from ehs_rt.drivers.codec import FrameMap
from ehs_rt.drivers.simnode import SimNode
from ehs_rt.loop import rt
from ehs_rt.loop.rt import FrozenGc, RtSettings, apply_rt_settings
from ehs_rt.loop.scheduler import FixedRateScheduler, OverrunFault
from ehs_rt.loop.stats import TIMING_COLUMNS, TimingLog, summarize_us
from ehs_rt.record import TEL
from ehs_rt.runtime import kernel as cycle_kernel

PERIODS_S = (0.001, 0.002, 0.0025, 0.005, 0.01)  # 1 kHz .. 100 Hz
BIG_N = 10**9  # max_consecutive_overruns that never trips


# --- a fake monotonic clock ------------------------------------------------------------------


class FakeClock:
    """Time moves only when something moves it: ``sleep(d)`` advances it by ``d`` plus
    ``oversleep()`` (the OS waking us late), each reading advances it by ``tick_s`` (a
    spinning reader sees time pass), ``t`` may be set by hand (the work of a cycle)."""

    def __init__(self, t: float = 0.0, tick_s: float = 0.0,
                 oversleep: Callable[[], float] | None = None):
        self.t = t
        self.tick_s = tick_s
        self.oversleep = oversleep or (lambda: 0.0)
        self.sleeps: list[float] = []
        self.sleep_targets: list[float] = []  # where each sleep was asked to end
        self.reads = 0

    def __call__(self) -> float:
        self.reads += 1
        now = self.t
        self.t += self.tick_s
        return now

    def sleep(self, duration_s: float) -> None:
        self.sleeps.append(duration_s)
        self.sleep_targets.append(self.t + duration_s)
        self.t += duration_s + self.oversleep()


def scheduler(period_s: float = 0.005, clock: FakeClock | None = None,
              **kw) -> tuple[FixedRateScheduler, FakeClock]:
    clock = FakeClock() if clock is None else clock
    kw.setdefault("max_consecutive_overruns", BIG_N)
    return FixedRateScheduler(period_s, clock=clock, sleep=clock.sleep, **kw), clock


def woken_at(s: FixedRateScheduler, clock: FakeClock, cycle: int, late_s: float = 0.0) -> float:
    """Make ``cycle`` the current one and wake for it ``late_s`` after its deadline."""
    s.cycle = cycle
    clock.t = s.deadline(cycle) + late_s
    return s.wait()


def ulps_off(value: float, exact: Fraction) -> float:
    return float(abs(Fraction(value) - exact) / Fraction(math.ulp(value)))


# --- no drift ----------------------------------------------------------------------------------


def test_deadline_formula_has_no_drift_over_an_hour_at_1khz() -> None:
    period, start, k = 0.001, 8_123.456_789, 3_600_000  # one hour at 1 kHz
    s, _ = scheduler(period)
    s.start(start)
    exact = Fraction(start) + k * Fraction(period)
    assert s.deadline(k) == start + k * period
    assert s.deadline(k) - start == pytest.approx(k * period, rel=1e-15, abs=0.0)
    assert ulps_off(s.deadline(k), exact) <= 1.0
    # Adding the period up k times (t += T) instead drifts: here by 0.73 µs, ~10^7 ulps.
    summed = float(np.cumsum(np.concatenate(([start], np.full(k, period))))[-1])
    assert ulps_off(summed, exact) > 1000.0
    assert abs(summed - float(exact)) > 100 * abs(s.deadline(k) - float(exact))


@given(period=st.sampled_from(PERIODS_S), start=st.floats(1.0, 1e6),
       k=st.integers(0, 10**7))
@settings(max_examples=200, deadline=None)
def test_deadline_is_within_an_ulp_of_the_exact_grid(period: float, start: float,
                                                     k: int) -> None:
    s, _ = scheduler(period)
    s.start(start)
    assert ulps_off(s.deadline(k), Fraction(start) + k * Fraction(period)) <= 1.0


def test_exact_sleeper_wakes_on_the_grid_every_cycle() -> None:
    period, start, n = 0.005, 3.25, 20_000
    s, clock = scheduler(period, FakeClock(t=start))
    s.start()
    assert s.start_s == start
    wakes = []
    for _ in range(n):
        k = s.cycle
        wakes.append(s.wait())
        clock.t += 0.2 * period  # the work
        assert s.finish(clock.t) == 0
        assert s.cycle == k + 1
    assert wakes == [start + k * period for k in range(n)]
    assert s.overruns == s.missed_cycles == 0


@given(period=st.sampled_from(PERIODS_S), start=st.floats(1.0, 1e6),
       k0=st.integers(0, 10**7 - 500), jitter=st.floats(0.0, 0.5), work=st.floats(0.0, 0.45),
       seed=st.integers(0, 2**32 - 1))
@settings(max_examples=40, deadline=None)
def test_oversleeping_by_jitter_does_not_accumulate(period: float, start: float, k0: int,
                                                    jitter: float, work: float,
                                                    seed: int) -> None:
    """The OS wakes us up to ``jitter`` periods late, the work takes ``work`` periods: never
    an overrun; every sleep aims at start + k T, however late the previous wake-ups were."""
    rnd = random.Random(seed)
    clock = FakeClock(oversleep=lambda: rnd.uniform(0.0, jitter * period))
    s, clock = scheduler(period, clock)
    s.start(start)
    s.cycle = k0
    clock.t = s.deadline(k0) - 0.5 * period
    worst_late = 0.0
    for k in range(k0, k0 + 500):
        wake = s.wait()
        assert clock.sleep_targets[-1] == start + k * period  # aims at the grid, exactly
        late = wake - (start + k * period)
        assert -1e-9 <= late <= jitter * period + 1e-9
        worst_late = max(worst_late, late)
        clock.t = wake + work * period
        assert s.finish(clock.t) == 0
    assert s.cycle == k0 + 500
    assert s.overruns == s.missed_cycles == s.consecutive_overruns == 0
    assert worst_late <= jitter * period + 1e-9  # bounded by one wake-up's jitter, not 500


def test_constant_oversleep_stays_constant_not_growing() -> None:
    """Always 30 % of a period late: a relative schedule (sleep T after each wake-up) would
    be 500 * 0.3 T behind after 500 cycles; the absolute one is 0.3 T behind each time."""
    period = 0.005
    s, clock = scheduler(period, FakeClock(t=100.0, oversleep=lambda: 0.3 * period))
    s.start(100.0)
    lates = []
    for _ in range(500):
        k = s.cycle
        lates.append(s.wait() - s.deadline(k))
        clock.t += 0.1 * period
        s.finish(clock.t)
    assert lates[0] == 0.0  # cycle 0's deadline is now: no sleep
    assert lates[1:] == pytest.approx([0.3 * period] * 499, abs=1e-9)
    assert s.overruns == 0


# --- skip-ahead -----------------------------------------------------------------------------------


@given(period=st.sampled_from(PERIODS_S), start=st.floats(1.0, 1e5),
       k=st.integers(0, 10**7), m=st.integers(1, 1000), frac=st.floats(0.01, 0.99))
@settings(max_examples=200, deadline=None)
def test_overrun_skips_to_the_first_deadline_after_the_end_keeping_phase(
        period: float, start: float, k: int, m: int, frac: float) -> None:
    s, clock = scheduler(period)
    s.start(start)
    woken_at(s, clock, k)
    end = start + (k + m + frac) * period  # m + frac periods of own work
    assert s.finish(end) == m  # deadlines k+1 .. k+m skipped
    assert s.cycle == k + m + 1
    assert s.deadline(s.cycle - 1) <= end < s.deadline(s.cycle)
    assert (s.overruns, s.overruns_own_work, s.missed_cycles, s.consecutive_overruns) == (
        1, 1, m, 1)
    # Phase kept: the next wake-up is on the original grid, not end + T.
    clock.t = end
    assert s.wait() == start + (k + m + 1) * period


@given(period=st.sampled_from(PERIODS_S), start=st.floats(1.0, 1e5),
       k=st.integers(0, 10**7), frac=st.floats(0.0, 0.99))
@settings(max_examples=100, deadline=None)
def test_a_cycle_ending_before_the_next_deadline_is_on_time(period: float, start: float,
                                                            k: int, frac: float) -> None:
    s, clock = scheduler(period)
    s.start(start)
    woken_at(s, clock, k)
    assert s.finish(s.deadline(k) + frac * period) == 0
    assert s.cycle == k + 1
    assert s.overruns == s.missed_cycles == s.consecutive_overruns == 0


def test_a_cycle_ending_exactly_on_the_next_deadline_is_not_an_overrun() -> None:
    s, clock = scheduler(0.005)
    s.start(10.0)
    woken_at(s, clock, 7)
    assert s.finish(s.deadline(8)) == 0
    assert s.cycle == 8
    assert s.overruns == 0
    # One ulp later it is.
    woken_at(s, clock, 8)
    assert s.finish(math.nextafter(s.deadline(9), math.inf)) == 1
    assert s.cycle == 10
    assert s.overruns == 1


def test_end_exactly_on_a_later_deadline_skips_past_it() -> None:
    s, clock = scheduler(0.005)
    s.start(0.0)
    woken_at(s, clock, 0)
    end = s.deadline(29)
    missed = s.finish(end)
    assert s.deadline(s.cycle) > end
    assert missed == 29


def test_end_just_before_a_deadline_does_not_skip_it() -> None:
    s, clock = scheduler(0.005)
    s.start(0.0)
    woken_at(s, clock, 0)
    end = math.nextafter(s.deadline(35), -math.inf)
    missed = s.finish(end)
    assert s.deadline(s.cycle - 1) <= end < s.deadline(s.cycle)
    assert s.cycle == 35
    assert missed == 34


def test_late_wake_up_overrun_is_machine_caused_not_own_work() -> None:
    period = 0.005
    s, clock = scheduler(period)
    s.start(50.0)
    wake = woken_at(s, clock, 3, late_s=0.9 * period)  # woken late by the machine
    assert s.wake_s == wake
    assert s.finish(wake + 0.2 * period) == 1  # short work, but past deadline(4)
    assert (s.overruns, s.overruns_own_work, s.missed_cycles, s.cycle) == (1, 0, 1, 5)
    # Woken 3.5 periods late: three deadlines gone, still not the work's fault.
    wake = woken_at(s, clock, 5, late_s=3.5 * period)
    assert s.finish(wake + 0.1 * period) == 3
    assert (s.overruns, s.overruns_own_work, s.missed_cycles, s.cycle) == (2, 0, 4, 9)
    # Woken on time, work longer than a period: own work.
    wake = woken_at(s, clock, 9)
    assert s.finish(wake + 1.5 * period) == 1
    assert (s.overruns, s.overruns_own_work, s.missed_cycles, s.cycle) == (3, 1, 5, 11)


def test_explicit_work_decides_own_work_not_end_minus_wake() -> None:
    """finish(end, work_s=...): the runtime's own work leaves out the in-process plant and
    the time the CPU was taken away, so it overrides end - wake-up for the classification."""
    period = 0.005
    s, clock = scheduler(period)
    s.start(50.0)
    wake = woken_at(s, clock, 0)
    # 1.5 periods between wake-up and end, but only 0.3 of them our own: machine-caused.
    assert s.finish(wake + 1.5 * period, work_s=0.3 * period) == 1
    assert (s.overruns, s.overruns_own_work) == (1, 0)
    # A late wake-up, and own work over a period: own work.
    wake = woken_at(s, clock, s.cycle, late_s=0.5 * period)
    assert s.finish(wake + 1.2 * period, work_s=1.1 * period) == 1
    assert (s.overruns, s.overruns_own_work) == (2, 1)
    # On time whatever work_s says: no overrun at all.
    wake = woken_at(s, clock, s.cycle)
    assert s.finish(wake + 0.5 * period, work_s=3.0 * period) == 0
    assert (s.overruns, s.overruns_own_work, s.consecutive_overruns) == (2, 1, 0)


def test_overrun_fault_carries_the_explicit_work() -> None:
    period = 0.005
    s, clock = scheduler(period, max_consecutive_overruns=1)
    s.start(1.0)
    wake = woken_at(s, clock, 0)
    with pytest.raises(OverrunFault) as info:
        s.finish(wake + 1.5 * period, work_s=0.004)
    assert info.value.work_s == 0.004
    assert info.value.consecutive == 1


def test_consecutive_counter_resets_after_an_on_time_cycle() -> None:
    period = 0.005
    s, clock = scheduler(period)
    s.start(1.0)
    for expected in (1, 2, 3):
        wake = woken_at(s, clock, s.cycle)
        s.finish(wake + 1.5 * period)
        assert s.consecutive_overruns == expected
    wake = woken_at(s, clock, s.cycle)
    assert s.finish(wake + 0.5 * period) == 0
    assert s.consecutive_overruns == 0
    assert s.overruns == 3  # the totals are kept
    wake = woken_at(s, clock, s.cycle)
    s.finish(wake + 1.5 * period)
    assert s.consecutive_overruns == 1


# --- the overrun fault and the rate-limited log ---------------------------------------------------


def overrun(s: FixedRateScheduler, clock: FakeClock, work_periods: float = 1.5) -> int:
    wake = woken_at(s, clock, s.cycle)
    clock.t = wake + work_periods * s.period_s
    return s.finish(clock.t)


@pytest.mark.parametrize("limit", [1, 3, 10])
def test_n_consecutive_overruns_raise_overrun_fault_n_minus_1_do_not(limit: int) -> None:
    period = 0.005
    s, clock = scheduler(period, max_consecutive_overruns=limit)
    s.start(2.0)
    for _ in range(3):  # limit - 1 in a row, then an on-time cycle: never a fault
        for _ in range(limit - 1):
            overrun(s, clock)
        overrun(s, clock, work_periods=0.5)
        assert s.consecutive_overruns == 0
    for _ in range(limit - 1):
        overrun(s, clock)
    wake = woken_at(s, clock, s.cycle)
    with pytest.raises(OverrunFault) as info:
        s.finish(wake + 2.25 * period)
    fault = info.value
    assert fault.consecutive == limit
    assert fault.cycle == s.cycle  # the cycle the schedule skipped ahead to
    assert fault.work_s == pytest.approx(2.25 * period, rel=1e-6)
    assert isinstance(fault, RuntimeError)
    assert f"{limit} overruns in a row" in str(fault)


def test_overrun_log_is_rate_limited_and_carries_the_missed_cycles() -> None:
    period, interval = 0.01, 1.0
    calls: list[tuple[float, str, dict]] = []
    clock = FakeClock(t=5.0)

    def log(message: str, **values: object) -> None:
        calls.append((clock.t, message, values))

    s, clock = scheduler(period, clock, log=log, log_interval_s=interval)
    s.start()
    missed_per_overrun: list[tuple[float, int]] = []
    work = (2.5, 0.5, 0.5, 3.5, 0.5)  # overruns of 2 and 3 missed cycles, then on time
    i = 0
    while clock.t < 5.0 + 10.0:  # ten seconds of fake time
        wake = woken_at(s, clock, s.cycle)
        clock.t = wake + work[i % len(work)] * period
        i += 1
        missed = s.finish(clock.t)
        if missed:
            missed_per_overrun.append((clock.t, missed))
    # A final overrun well after the last log flushes the count not yet logged.
    clock.t += 2 * interval
    s.cycle = math.floor((clock.t - s.start_s) / period) + 1
    missed = overrun(s, clock)
    missed_per_overrun.append((clock.t, missed))

    assert s.overruns > 150  # many overruns ...
    assert 10 <= len(calls) <= 12  # ... about one log a second
    times = [t for t, _, _ in calls]
    assert all(b - a >= interval for a, b in itertools.pairwise(times))
    assert calls[0][0] == missed_per_overrun[0][0]  # the first overrun is logged at once
    assert all(message == "loop overrun" for _, message, _ in calls)
    assert sum(v["missed_cycles"] for _, _, v in calls) == s.missed_cycles
    # Each log carries the missed cycles of the overruns since the previous one.
    for (t_prev, _, _), (t, _, values) in zip([(-math.inf, "", {}), *calls[:-1]], calls,
                                               strict=True):
        expected = sum(m for when, m in missed_per_overrun if t_prev < when <= t)
        assert values["missed_cycles"] == expected
    assert {"missed_cycles", "cycle", "work_ms", "overruns"} <= set(calls[-1][2])
    assert calls[-1][2]["overruns"] == s.overruns


def test_no_log_callable_is_fine() -> None:
    s, clock = scheduler(0.005, log=None)
    s.start(1.0)
    assert overrun(s, clock) == 1


def test_period_must_be_positive() -> None:
    for bad in (0.0, -0.005, float("nan")):
        with pytest.raises(ValueError, match="period"):
            FixedRateScheduler(bad)


# --- spin ----------------------------------------------------------------------------------------


def test_spin_sleeps_until_spin_before_the_deadline_then_spins() -> None:
    period, spin, tick = 0.005, 0.0005, 1e-6
    s, clock = scheduler(period, FakeClock(t=20.0, tick_s=tick), spin_s=spin)
    s.start(20.0)
    s.cycle = 1
    clock.t = s.deadline(1) - 0.003  # 3 ms early
    reads_before = clock.reads
    wake = s.wait()
    assert len(clock.sleeps) == 1
    assert clock.sleep_targets[0] == pytest.approx(s.deadline(1) - spin, abs=2 * tick)
    assert s.deadline(1) <= wake <= s.deadline(1) + 3 * tick
    spins = clock.reads - reads_before
    assert spin / tick * 0.9 <= spins <= spin / tick * 1.1 + 5  # it did spin on the clock


def test_spin_without_sleep_when_closer_than_spin() -> None:
    period, spin, tick = 0.005, 0.0005, 1e-6
    s, clock = scheduler(period, FakeClock(tick_s=tick), spin_s=spin)
    s.start(20.0)
    s.cycle = 1
    clock.t = s.deadline(1) - 0.0002
    wake = s.wait()
    assert clock.sleeps == []
    assert s.deadline(1) <= wake <= s.deadline(1) + 3 * tick


@given(period=st.sampled_from(PERIODS_S), spin_frac=st.floats(0.0, 1.0),
       early_frac=st.floats(-2.0, 1.0), tick=st.floats(1e-8, 1e-5))
@settings(max_examples=100, deadline=None)
def test_wait_never_wakes_before_the_deadline_with_spin(period: float, spin_frac: float,
                                                        early_frac: float, tick: float) -> None:
    s, clock = scheduler(period, FakeClock(tick_s=tick), spin_s=spin_frac * period + 1e-6)
    s.start(7.0)
    s.cycle = 3
    clock.t = s.deadline(3) - early_frac * period
    wake = s.wait()
    assert wake >= s.deadline(3)
    assert all(d >= 0.0 for d in clock.sleeps)
    assert len(clock.sleeps) <= 1


def test_no_spin_sleeps_once_for_the_remaining_time() -> None:
    s, clock = scheduler(0.005, FakeClock(t=30.0))
    s.start(30.0)
    s.cycle = 1
    clock.t = s.deadline(1) - 0.0037
    reads_before = clock.reads
    wake = s.wait()
    assert clock.sleeps == [pytest.approx(0.0037, abs=1e-12)]
    assert wake == s.deadline(1)
    assert clock.reads - reads_before == 2  # one reading to plan, one to time the wake-up


@pytest.mark.parametrize("spin", [0.0, 0.0005])
@pytest.mark.parametrize("late", [0.0, 0.002, 0.012])
def test_no_sleep_when_the_deadline_has_passed(spin: float, late: float) -> None:
    s, clock = scheduler(0.005, spin_s=spin)
    s.start(30.0)
    s.cycle = 4
    clock.t = s.deadline(4) + late
    assert s.wait() == s.deadline(4) + late
    assert clock.sleeps == []


def test_negative_spin_is_no_spin() -> None:
    s, _ = scheduler(0.005, spin_s=-1.0)
    assert s.spin_s == 0.0


# --- statistics -----------------------------------------------------------------------------------


def test_summarize_us_matches_numpy_linear_percentiles() -> None:
    us = np.arange(1.0, 1001.0)
    summary = summarize_us(us * 1e-6)
    p50, p99, p999 = np.percentile(us, [50.0, 99.0, 99.9], method="linear")
    assert summary == pytest.approx({"p50": p50, "p99": p99, "p999": p999, "max": 1000.0},
                                    rel=1e-12)
    assert summary == pytest.approx({"p50": 500.5, "p99": 990.01, "p999": 999.001,
                                     "max": 1000.0}, rel=1e-12)
    assert all(type(v) is float for v in summary.values())


def test_summarize_us_ignores_nan_samples() -> None:
    us = np.arange(1.0, 1001.0)
    with_nan = np.concatenate(([np.nan], us[:500], [np.nan] * 7, us[500:], [np.nan])) * 1e-6
    assert summarize_us(with_nan) == pytest.approx(summarize_us(us * 1e-6), rel=1e-12)


@pytest.mark.parametrize("samples", [np.array([]), np.full(5, np.nan)])
def test_summarize_us_of_nothing_is_nan(samples: np.ndarray) -> None:
    summary = summarize_us(samples)
    assert set(summary) == {"p50", "p99", "p999", "max"}
    assert all(math.isnan(v) for v in summary.values())


@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=300))
@settings(max_examples=100, deadline=None)
def test_summary_percentiles_are_ordered(samples: list[float]) -> None:
    s = summarize_us(np.array(samples))
    assert s["p50"] <= s["p99"] <= s["p999"] <= s["max"]
    assert s["max"] == pytest.approx(max(samples) * 1e6)


def test_timing_log_keeps_the_last_rows_beyond_capacity() -> None:
    log = TimingLog(3)
    assert log.rows.shape == (3, len(TIMING_COLUMNS))
    for i in range(5):
        log.record(i, i, i, i, i, i, i)  # a ring: rows 0 and 1 are overwritten
    assert log.count == 5
    assert log.last().tolist() == [4.0] * 7
    assert sorted(log.column(TIMING_COLUMNS.index("work_s")).tolist()) == [2.0, 3.0, 4.0]
    empty = TimingLog(0)
    empty.record(1, 1, 1, 1, 1, 1)
    assert empty.count == 0


def test_timing_log_summary_keys_and_columns() -> None:
    log = TimingLog(10)
    log.record(1e-6, 2e-6, 3e-6, 4e-6, 5e-6, 6e-6)  # plant_s defaults to 0
    log.record(1e-6, 2e-6, 3e-6, 4e-6, 5e-6, 6e-6, 7e-6)
    assert log.column(TIMING_COLUMNS.index("plant_s")).tolist() == [0.0, 7e-6]
    assert log.column(0).shape == (2,)  # only the rows recorded
    summary = log.summary(overruns=4, overruns_own_work=1, missed_cycles=9)
    assert set(summary) == {"wake_latency_us", "read_us", "control_us", "write_us", "work_us",
                            "period_us", "plant_us", "overruns", "overruns_own_work",
                            "missed_cycles"}
    assert (summary["overruns"], summary["overruns_own_work"], summary["missed_cycles"]) == (
        4, 1, 9)
    for column, value_us in zip(TIMING_COLUMNS[:6], (1, 2, 3, 4, 5, 6), strict=True):
        key = column.removesuffix("_s") + "_us"
        assert summary[key] == pytest.approx(dict.fromkeys(("p50", "p99", "p999", "max"),
                                                           value_us))


# --- the real-time setup of the process -----------------------------------------------------------


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def _restore_rt(cpus: set[int]) -> None:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.sched_setaffinity(0, cpus)
    _libc().munlockall()


@pytest.fixture
def rt_restored() -> Iterator[set[int]]:
    """The scheduler policy, affinity and memory locks are put back after the test."""
    cpus = os.sched_getaffinity(0)
    try:
        yield cpus
    finally:
        _restore_rt(cpus)


def _locked_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    return -1


def test_each_rt_step_reports_set_or_the_missing_privilege(rt_restored: set[int]) -> None:
    cpu = min(rt_restored)
    report = apply_rt_settings(RtSettings(fifo_priority=10, cpus=(cpu,), lock_memory=True))
    assert len(report) == 3, report
    fifo, affinity, lock = report
    assert fifo.startswith("SCHED_FIFO priority 10: ")
    assert affinity.startswith("CPU affinity ")
    assert lock.startswith("mlockall")
    for line in report:
        ok = line.endswith(": set") or "memory locked" in line
        assert ok or "continuing" in line, line
    if fifo.endswith(": set"):
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert os.sched_getparam(0).sched_priority == 10
    else:
        assert "CAP_SYS_NICE" in fifo or "failed" in fifo
    if affinity.endswith(": set"):
        assert os.sched_getaffinity(0) == {cpu}
        assert affinity == f"CPU affinity [{cpu}]: set"
    if "memory locked" in lock:
        assert _locked_kb() > 0
    else:
        assert "CAP_IPC_LOCK" in lock
    _restore_rt(rt_restored)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert os.sched_getaffinity(0) == rt_restored
    assert _locked_kb() in (0, -1)


def test_nothing_requested_nothing_reported() -> None:
    before = (os.sched_getscheduler(0), os.sched_getaffinity(0))
    assert apply_rt_settings(RtSettings()) == []
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before


def test_missing_privileges_are_named_and_the_run_continues(monkeypatch) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    class Libc:
        @staticmethod
        def mlockall(flags: int) -> int:
            assert flags == rt.MCL_CURRENT | rt.MCL_FUTURE
            return -1

    monkeypatch.setattr(rt.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(rt.ctypes, "CDLL", lambda *a, **k: Libc())
    monkeypatch.setattr(rt.ctypes, "get_errno", lambda: errno.EPERM)
    fifo, lock = apply_rt_settings(RtSettings(fifo_priority=50, lock_memory=True))
    assert "not permitted" in fifo
    assert "CAP_SYS_NICE" in fifo and "RLIMIT_RTPRIO" in fifo and "continuing" in fifo
    assert "failed" in lock and "CAP_IPC_LOCK" in lock and "continuing" in lock


def test_invalid_cpu_reports_failure_and_does_not_raise(rt_restored: set[int]) -> None:
    (line,) = apply_rt_settings(RtSettings(cpus=(9999,)))
    assert line.startswith("CPU affinity [9999]: failed")
    assert "continuing" in line
    assert os.sched_getaffinity(0) == rt_restored


def test_invalid_fifo_priority_reports_failure_and_does_not_raise(rt_restored: set[int]) -> None:
    (line,) = apply_rt_settings(RtSettings(fifo_priority=100))  # 1..99
    assert "failed" in line or "not permitted" in line
    assert "continuing" in line
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@pytest.mark.parametrize("settings_", [RtSettings(cpus=(-1,)), RtSettings(cpus=(2**40,)),
                                       RtSettings(fifo_priority=2**31)],
                         ids=["cpu-1", "cpu2**40", "priority2**31"])
def test_out_of_range_rt_values_report_failure_and_do_not_raise(
        rt_restored: set[int], settings_: RtSettings) -> None:
    (line,) = apply_rt_settings(settings_)
    assert "continuing" in line


@pytest.fixture
def gc_restored() -> Iterator[None]:
    enabled = gc.isenabled()
    try:
        yield
    finally:
        gc.unfreeze()
        if enabled:
            gc.enable()
        else:
            gc.disable()


def test_frozen_gc_disables_then_restores_and_unfreezes(gc_restored: None) -> None:
    gc.enable()
    assert gc.get_freeze_count() == 0
    with FrozenGc(True) as frozen:
        assert isinstance(frozen, FrozenGc)
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0  # the start-up heap is frozen
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_frozen_gc_restores_after_an_exception(gc_restored: None) -> None:
    gc.enable()
    with pytest.raises(OverrunFault), FrozenGc(True):
        raise OverrunFault(3, 10, 0.01, 0.005)
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_frozen_gc_keeps_a_disabled_collector_disabled(gc_restored: None) -> None:
    gc.disable()
    with FrozenGc(True):
        assert not gc.isenabled()
    assert not gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_frozen_gc_off_changes_nothing(gc_restored: None) -> None:
    gc.enable()
    with FrozenGc(False):
        assert gc.isenabled()
        assert gc.get_freeze_count() == 0
    assert gc.isenabled()


# --- config: runtime.yaml's loop section ----------------------------------------------------------


@pytest.fixture
def runtime_yaml(tmp_path: Path) -> Callable[..., Path]:
    """runtime.yaml in tmp_path: the real one with some values changed."""
    original = read_yaml(DEFAULT_CONFIG_DIR / "runtime.yaml")

    def write(top: dict | None = None, **loop: object) -> Path:
        data = {**original, **(top or {})}
        data["loop"] = {**original["loop"], **loop}
        file = tmp_path / "runtime.yaml"
        file.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
        return file

    return write


def problems(file: Path) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_runtime(file)
    return info.value.problems


def test_default_loop_config(config: Config) -> None:
    loop = config.runtime.loop
    assert loop.max_consecutive_overruns >= 1
    assert loop.spin_s >= 0.0
    assert isinstance(loop.cpu_affinity, tuple)


@pytest.mark.parametrize("rate", [99.9, 50, 0.5, 1000.5, 2000, 10**6])
def test_rate_outside_100_to_1000_hz_is_rejected(runtime_yaml, rate: float) -> None:
    file = runtime_yaml({"rate_hz": rate})
    (problem,) = problems(file)
    assert problem.startswith(f"{file}: rate_hz: ")
    assert "runtime.yaml" in problem
    assert "100" in problem and "1000" in problem and repr(rate) in problem


@pytest.mark.parametrize("rate", [100, 100.0, 200, 999.9, 1000])
def test_rate_from_100_to_1000_hz_is_accepted(runtime_yaml, rate: float) -> None:
    loaded = load_runtime(runtime_yaml({"rate_hz": rate}))
    assert loaded.rate_hz == rate
    assert type(loaded.rate_hz) is float


@pytest.mark.parametrize("value", [0, -1, 1.5, True, "3"])
def test_max_consecutive_overruns_below_one_or_not_an_int_is_rejected(runtime_yaml,
                                                                      value: object) -> None:
    file = runtime_yaml(max_consecutive_overruns=value)
    (problem,) = problems(file)
    assert problem.startswith(f"{file}: loop.max_consecutive_overruns: expected an integer")


@pytest.mark.parametrize("value", ["1", 1, [-1], [1.5], [True], ["0"], None, {"cpu": 1},
                                   [0, -2]])
def test_cpu_affinity_not_a_list_of_non_negative_ints_is_rejected(runtime_yaml,
                                                                  value: object) -> None:
    file = runtime_yaml(cpu_affinity=value)
    (problem,) = problems(file)
    assert problem.startswith(f"{file}: loop.cpu_affinity: expected a list of CPU numbers")


@pytest.mark.parametrize("value", [[], [0], [1, 0, 3]])
def test_cpu_affinity_list_is_accepted_as_a_tuple(runtime_yaml, value: list[int]) -> None:
    assert load_runtime(runtime_yaml(cpu_affinity=value)).loop.cpu_affinity == tuple(value)


def test_unknown_key_in_loop_is_rejected(runtime_yaml) -> None:
    file = runtime_yaml(spin_us=10)
    (problem,) = problems(file)
    assert problem.startswith(f"{file}: loop.spin_us: unknown key")
    assert "spin_s" in problem  # the known keys are listed


def test_loop_values_are_loaded(runtime_yaml) -> None:
    loop = load_runtime(runtime_yaml(spin_s=0.0002, max_consecutive_overruns=4,
                                     fifo_priority=80, cpu_affinity=[1], lock_memory=True,
                                     freeze_gc=False)).loop
    assert (loop.spin_s, loop.max_consecutive_overruns, loop.fifo_priority, loop.cpu_affinity,
            loop.lock_memory, loop.freeze_gc) == (0.0002, 4, 80, (1,), True, False)


def test_all_loop_problems_are_reported_together(runtime_yaml) -> None:
    file = runtime_yaml({"rate_hz": 5000}, max_consecutive_overruns=0, cpu_affinity="x",
                        bogus=1)
    keys = sorted(p[len(f"{file}: "):].split(": ", 1)[0] for p in problems(file))
    assert keys == ["loop.bogus", "loop.cpu_affinity", "loop.max_consecutive_overruns",
                    "rate_hz"]


# --- the loop in runtime.run (real clock: counts and structure only) -----------------------------


def _check_timing_structure(outcome: runtime.RunResult) -> None:
    timing = outcome.timing
    for key in ("wake_latency_us", "work_us", "period_us"):
        stats = timing[key]
        assert set(stats) >= {"p50", "p99", "p999", "max"}
        assert stats["p50"] <= stats["p99"] <= stats["p999"] <= stats["max"], (key, stats)
    for key in ("overruns", "overruns_own_work", "missed_cycles"):
        assert isinstance(timing[key], int) and timing[key] >= 0
    assert timing["overruns_own_work"] <= timing["overruns"] <= timing["missed_cycles"]
    assert "startup_to_first_cycle_s" in timing
    assert timing["peak_rss_mb"] > 0
    assert outcome.timing_log is not None
    assert outcome.timing_log.count == outcome.cycles


def test_realtime_run_reports_loop_timing(config: Config, request) -> None:
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel=f"loop-{request.node.name}", lockstep=False,
                              duration_s=1.0, progress=False)
    outcome = runtime.run(config, opts)
    _check_timing_structure(outcome)
    n = round(1.0 * config.runtime.rate_hz)
    assert 0 < outcome.cycles <= n
    if not outcome.faults:  # every cycle either ran or was skipped
        assert outcome.cycles + outcome.timing["missed_cycles"] >= n
    assert all(np.isfinite(outcome.timing_log.column(i)).all()
               for i in (TIMING_COLUMNS.index("work_s"),
                         TIMING_COLUMNS.index("wake_latency_s")))


def test_slow_controller_faults_with_own_work_overruns_and_safe_state(config: Config, request,
                                                                       monkeypatch) -> None:
    period = config.period_s
    calls = [0]

    def slowed(step: Callable) -> Callable:
        """``step``, busy for 2.5 periods on every call after the 20th: on the wall clock
        and in this thread's CPU time (the runtime's own-work measure), however loaded the
        machine is."""

        def slow_step(*args, **kwargs):
            calls[0] += 1
            if calls[0] > 20:
                wall_until = time.perf_counter() + 2.5 * period
                cpu_until = time.thread_time() + 2.5 * period
                while time.perf_counter() < wall_until or time.thread_time() < cpu_until:
                    pass
            return step(*args, **kwargs)

        return slow_step

    # The controller's step, wherever the loop calls it from: the method, or the fused
    # per-cycle kernel the runtime may call instead.
    monkeypatch.setattr(Controller, "step", slowed(Controller.step))
    monkeypatch.setattr(cycle_kernel, "control_phase", slowed(cycle_kernel.control_phase))
    errors: list[hal.LifecycleState] = []
    original_error = CanBackend.error

    def recording_error(self) -> None:
        original_error(self)
        errors.append(self.state)

    monkeypatch.setattr(CanBackend, "error", recording_error)
    loop = replace(config.runtime.loop, max_consecutive_overruns=3)
    slow_config = replace(config, runtime=replace(config.runtime, loop=loop))
    opts = runtime.RunOptions(case="sine", controller="pid", backend="virtual",
                              channel=f"loop-{request.node.name}", lockstep=False,
                              duration_s=5.0, progress=False, on_fault="exit")
    outcome = runtime.run(slow_config, opts)

    loop_faults = [f for f in outcome.faults if f["cause"] == "loop_overruns"]
    assert len(loop_faults) == 1, outcome.faults
    fault = loop_faults[0]
    assert fault["consecutive"] == 3
    assert isinstance(fault["work_ms"], float)
    assert outcome.timing["overruns_own_work"] >= 3
    assert outcome.timing["overruns"] >= 3
    assert errors == [hal.LifecycleState.ERROR]  # error(): the safe command went out
    # At most 20 fast cycles, then three slow ones fault at the latest.
    assert calls[0] > 20
    assert 3 <= outcome.cycles <= 23 + outcome.held_cycles
    assert fault["time_s"] == outcome.result.telemetry[-1, TEL["time_s"]]  # the last cycle
    assert fault["cycle"] == round(fault["time_s"] / period)
    _check_timing_structure(outcome)


# --- nothing allocated per cycle ----------------------------------------------------------------


class HandLoop:
    """The loop's hot path by hand: CanBackend + an in-process lockstep SimNode (as
    runtime.build_backend wires them), read -> Controller.step -> write, TimingLog.record."""

    def __init__(self, config: Config, channel: str, cycles: int):
        frame_map = FrameMap(config.dbc_path)
        self.period = config.period_s
        self.sim_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        node = SimNode(self.sim_bus, frame_map, config.plant,
                       replace(config.hardware.sim_node, timing="lockstep"), self.period)
        self.backend = CanBackend(config.hardware, frame_map, self.period, interface="virtual",
                                  channel=channel, peer=lambda: node.poll(0.0), lockstep=True)
        self.controller = Controller("pid_rise", config.gains, config.plant.cylinders)
        self.controller.warm_up()
        self.timing = TimingLog(cycles)
        self.meas = np.zeros(signals.N_CONTROL)
        self.commands = hal.Commands()
        self.k = 0
        self.valid = 0
        self.backend.configure()
        self.backend.activate()

    def run(self, cycles: int, per_cycle: Callable[[int], object] | None = None) -> None:
        clock = time.perf_counter
        backend, controller, meas, commands = self.backend, self.controller, self.meas, \
            self.commands
        period = self.period
        for _ in range(cycles):
            k = self.k
            wake = clock()
            m = backend.read(k, k * period)
            t_read = clock()
            if m.control_valid():
                self.valid += 1
                meas[:] = m.values[: signals.N_CONTROL]
                out = controller.step(meas, 0.01, period)
                commands.valve_v[0] = out[layout.OUT_U1_V]
                commands.valve_v[1] = out[layout.OUT_U2_V]
            t_control = clock()
            backend.write(commands)
            t_end = clock()
            self.timing.record(0.0, t_read - wake, t_control - t_read, t_end - t_control,
                               t_end - wake, period)
            if per_cycle is not None:
                per_cycle(k)
            self.k = k + 1

    def close(self) -> None:
        self.backend.deactivate()
        self.backend.shutdown()
        self.sim_bus.shutdown()


def _growth(loop: HandLoop, cycles: int,
            per_cycle: Callable[[int], object] | None = None) -> tuple[int, int]:
    """(allocated blocks, traced bytes) gained over ``cycles`` cycles, the GC off.

    gc.collect() empties CPython's free lists (3.11 keeps up to 2000 tuples of each size),
    and the loop's transient tuples fill them again over a few hundred cycles: a bounded,
    one-off growth (as after FrozenGc's collect at the start of a run), so the loop runs
    1000 cycles after the collect before the measure starts."""
    enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        loop.run(1000, per_cycle)
        blocks_before = sys.getallocatedblocks()
        loop.run(cycles, per_cycle)
        blocks = sys.getallocatedblocks() - blocks_before
        tracemalloc.start()
        try:
            loop.run(50, per_cycle)
            traced_before = tracemalloc.get_traced_memory()[0]
            loop.run(cycles // 2, per_cycle)
            traced = tracemalloc.get_traced_memory()[0] - traced_before
        finally:
            tracemalloc.stop()
    finally:
        if enabled:
            gc.enable()
    return blocks, traced


def test_the_loop_allocates_nothing_per_cycle(config: Config, request) -> None:
    cycles = 5000
    loop = HandLoop(config, f"loop-{request.node.name}", 500 + 2 * (1000 + cycles + 50 + cycles))
    try:
        loop.run(500)  # warm up: caches, buffers, the plant's first frames
        blocks, traced = _growth(loop, cycles)
        assert loop.valid == loop.k  # the control path, not the hold path, every cycle
        assert blocks < 50, f"{blocks} blocks allocated over {cycles} cycles"
        assert traced < 10_000, f"{traced} bytes traced over {cycles // 2} cycles"

        # Control experiment: the same measure sees a leak of one object per cycle.
        leak: list[float] = []
        leaky_blocks, leaky_traced = _growth(loop, cycles, lambda k: leak.append(k + 0.5))
        assert leaky_blocks >= cycles, leaky_blocks
        assert leaky_traced >= 10_000, leaky_traced
        assert loop.timing.count == loop.k
    finally:
        loop.close()


def test_an_overrun_past_the_runs_end_counts_only_the_runs_deadlines() -> None:
    """A run of 10 cycles whose cycle 8 ends 3 periods late: cycle 9 is the one deadline
    missed; the two past the end are not the run's (cycles + missed = 10, as
    tests/test_run_virtual.py checks on a real run)."""
    s, clock = scheduler(0.005)
    s.start(0.0, end_cycle=10)
    woken_at(s, clock, 8)
    assert s.finish(s.deadline(8) + 3 * 0.005 + 0.001) == 1
    assert (s.cycle, s.missed_cycles, s.overruns) == (12, 1, 1)
    s.start(0.0, end_cycle=10)  # the last cycle late: an overrun, no deadline missed
    woken_at(s, clock, 9)
    assert s.finish(s.deadline(9) + 2.5 * 0.005) == 0
    assert (s.cycle, s.overruns) == (12, 2)
    s.start(0.0)  # no end: every skipped deadline counts
    woken_at(s, clock, 8)
    assert s.finish(s.deadline(8) + 3 * 0.005 + 0.001) == 3
