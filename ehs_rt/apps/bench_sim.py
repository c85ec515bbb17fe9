"""``ehs-rt bench --sim``: the fused numba closed loop against a scipy ``solve_ivp`` baseline.

Both run the same case (the 50 s sine with the default controller) in the same process, so
their ratio does not depend on how fast this machine happens to be today. The goals come
from the issue: 50 s simulated in at most 5 ms (10,000x real time) and at least 500x faster
than the scipy version. They are reported, not enforced: the exit code only says whether
the benchmark could run.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numba
import numpy as np

from ehs_rt.config.schema import Config
from ehs_rt.plant.stability import substeps_for
from ehs_rt.record import RunRecord, n_periods
from ehs_rt.sim import reference
from ehs_rt.sim.offline import simulate

CASE = "sine"
CONTROLLER = "pid_rise"
GOAL_REALTIME_FACTOR = 10_000.0  # 50 s in 5 ms
GOAL_SPEEDUP_VS_SCIPY = 500.0


def _timed(run: Callable[[], RunRecord], repeats: int) -> tuple[list[float], RunRecord]:
    times_s = []
    result = None
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        times_s.append(time.perf_counter() - start)
    return times_s, result


def _summary(times_s: list[float], duration_s: float) -> dict[str, Any]:
    fastest_s = min(times_s)
    median_s = statistics.median(times_s)
    return {
        "repeats": len(times_s),
        "times_s": times_s,
        "min_s": fastest_s,
        "median_s": median_s,
        "realtime_factor_median": duration_s / median_s,
        "realtime_factor_best": duration_s / fastest_s,
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict[str, Any]:
    """What the figures of a benchmark were measured on: versions, CPUs, platform."""
    import scipy  # the baseline's optional dependency: benchmarks run only where it is

    usable = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "scipy": scipy.__version__,
        "nproc": len(usable) if usable is not None else os.cpu_count(),
        "cpu": _cpu_model(),
        "platform": platform.platform(),
    }


def _progress(label: str) -> Callable[[int, int], None]:
    def report(done: int, total: int) -> None:
        # The reference calls back every 1000 periods; a line per 2500 is enough to show life.
        if done == total or done % 2500 == 0:
            print(f"  {label}: {done}/{total} periods", file=sys.stderr, flush=True)
    return report


def bench_sim(config: Config, repeats: int, scipy_repeats: int, json_path: str | None,
              duration_s: float | None = None) -> int:
    """Time the sine case through both paths; print the figures, optionally write JSON.

    ``duration_s`` shortens the run (tests); by default the case's own duration. Returns 0
    when the benchmark ran, 1 without scipy, 2 for bad arguments.
    """
    try:
        import scipy.integrate  # noqa: F401  (only to fail early, with a clear message)
    except ImportError:
        print("ehs-rt bench --sim: scipy is not installed; the baseline needs it "
              "(pip install 'ehs-rt[test]' or pip install scipy)", file=sys.stderr)
        return 1
    if repeats < 1 or scipy_repeats < 1:
        print("ehs-rt bench --sim: --repeats and --scipy-repeats must be >= 1",
              file=sys.stderr)
        return 2
    if CASE not in config.cases:
        print(f"ehs-rt bench --sim: the config has no {CASE!r} case", file=sys.stderr)
        return 2
    sim_s = duration_s if duration_s is not None else config.cases[CASE].duration_s
    periods = n_periods(sim_s, config.period_s)
    sim_s = periods * config.period_s
    tolerance = reference.BENCH
    substeps = substeps_for(config.plant, config.period_s)
    print(f"bench --sim: case {CASE}, controller {CONTROLLER}, {sim_s:g} s simulated "
          f"({periods} periods of {config.period_s * 1e3:g} ms, "
          f"{substeps} RK4 step(s) each)")

    def numba_run() -> RunRecord:
        return simulate(config, CASE, CONTROLLER, sim_s)

    numba_run()  # JIT compilation (or the disk-cache load) stays out of the timing
    numba_times_s, numba_result = _timed(numba_run, repeats)
    numba = _summary(numba_times_s, sim_s)
    print(f"numba  ({repeats} runs): min {numba['min_s'] * 1e3:.3f} ms, "
          f"median {numba['median_s'] * 1e3:.3f} ms, "
          f"{numba['realtime_factor_median']:,.0f}x real time (median)")

    # The scipy loop steps the numba controller: a short run first compiles it and imports
    # solve_ivp's machinery, so neither lands in the first timed run.
    reference.simulate_closed_loop(config, CASE, CONTROLLER, 10 * config.period_s, tolerance)
    scipy_times_s = []
    scipy_result = None
    for run in range(scipy_repeats):
        print(f"scipy run {run + 1}/{scipy_repeats} (solve_ivp {tolerance.method}, "
              f"rtol {tolerance.rtol:g}) ...", file=sys.stderr, flush=True)
        start = time.perf_counter()
        scipy_result = reference.simulate_closed_loop(
            config, CASE, CONTROLLER, sim_s, tolerance,
            progress=_progress(f"scipy run {run + 1}"))
        scipy_times_s.append(time.perf_counter() - start)
    scipy_summary = _summary(scipy_times_s, sim_s)
    scipy_summary["solver"] = {
        "method": tolerance.method, "rtol": tolerance.rtol,
        "atol_position_m": tolerance.atol_position_m,
        "atol_velocity_m_s": tolerance.atol_velocity_m_s,
        "atol_pressure_pa": tolerance.atol_pressure_pa, "calls": "one solve_ivp per period",
    }
    print(f"scipy  ({scipy_repeats} run(s)): min {scipy_summary['min_s']:.3f} s, "
          f"median {scipy_summary['median_s']:.3f} s, "
          f"{scipy_summary['realtime_factor_median']:,.1f}x real time (median)")

    speedup_median = scipy_summary["median_s"] / numba["median_s"]
    speedup_best = scipy_summary["min_s"] / numba["min_s"]
    # The two must compute the same thing for the ratio to mean anything.
    position_diff_m = max(
        float(np.max(np.abs(numba_result.column(name) - scipy_result.column(name))))
        for name in ("position1_m", "position2_m"))
    print(f"ratio scipy/numba: {speedup_median:,.0f}x (medians), {speedup_best:,.0f}x (minima)")
    print(f"max |position difference| numba vs scipy: {position_diff_m:.2e} m")

    realtime_met = numba["realtime_factor_median"] >= GOAL_REALTIME_FACTOR
    speedup_met = speedup_median >= GOAL_SPEEDUP_VS_SCIPY
    per_50_s_ms = numba["median_s"] * 50.0 / sim_s * 1e3
    print(f"goal >= {GOAL_REALTIME_FACTOR:,.0f}x real time (50 s in <= 5 ms; here "
          f"{per_50_s_ms:.2f} ms per 50 s): {'met' if realtime_met else 'NOT met'}")
    print(f"goal >= {GOAL_SPEEDUP_VS_SCIPY:,.0f}x faster than scipy: "
          f"{'met' if speedup_met else 'NOT met'}")

    if json_path is not None:
        figures = {
            "benchmark": "sim",
            "case": CASE,
            "controller": CONTROLLER,
            "duration_s": sim_s,
            "periods": periods,
            "period_s": config.period_s,
            "substeps": substeps,
            "numba": numba,
            "scipy": scipy_summary,
            "ratio_scipy_over_numba": {"median": speedup_median, "min": speedup_best},
            "max_position_difference_m": position_diff_m,
            "goals": {
                "realtime_factor": {"target": GOAL_REALTIME_FACTOR,
                                    "measured": numba["realtime_factor_median"],
                                    "met": realtime_met},
                "speedup_vs_scipy": {"target": GOAL_SPEEDUP_VS_SCIPY,
                                     "measured": speedup_median, "met": speedup_met},
            },
            "machine": machine_info(),
        }
        Path(json_path).write_text(json.dumps(figures, indent=2) + "\n")
        print(f"figures written to {json_path}")
    return 0
