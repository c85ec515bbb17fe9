"""``ehs-rt bench --loop``: the runtime's timing against a bare Python loop, in one process.

The machine is shared and its timer wake-ups are noisy, so absolute figures say little on
their own. This benchmark alternates, block by block, (a) a bare baseline loop that only
sleeps to the same absolute deadlines and (b) the full runtime (``ehs-rt run`` against the
in-process simulated plant on the virtual bus, at the same rate), so that both see the same
machine, and reports both distributions and the ratio of their wake-up p99. It also starts
the runtime twice as a fresh process, with an empty and then with a warm numba cache, for the
start-up time to the first cycle and the peak resident memory.

With another profile than ``ehs`` (``--profile canopen``) each block runs the runtime with the
``ehs`` profile too, the rest of the config the same, and the report gives the per-cycle work
of the profile over the ``ehs`` profile's, measured in the same run (goal: within 10 %).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ehs_rt import runtime
from ehs_rt.apps.bench_sim import machine_info
from ehs_rt.apps.options import set_args
from ehs_rt.config.schema import EHS_PROFILE, Config
from ehs_rt.loop.scheduler import FixedRateScheduler
from ehs_rt.loop.stats import summarize_us

GOALS = {
    "wake_p99_over_baseline": 1.25,
    "work_p50_us": 150.0,
    "work_p99_us": 400.0,
    "startup_warm_s": 3.0,
    "peak_rss_warm_mb": 220.0,
}
# Another profile's per-cycle work over the ehs profile's, in the same run (issue 15).
PROFILE_GOALS = {"work_p50_over_ehs": 1.10}


def baseline_loop(period_s: float, duration_s: float) -> np.ndarray:
    """A bare loop sleeping to absolute deadlines: its wake-up latencies, s."""
    n = max(1, round(duration_s / period_s))
    scheduler = FixedRateScheduler(period_s, max_consecutive_overruns=n + 1)
    latency = np.empty(n)
    scheduler.start()
    clock = time.monotonic
    count = 0
    while scheduler.cycle < n and count < n:
        k = scheduler.cycle
        wake = scheduler.wait()
        latency[count] = wake - scheduler.deadline(k)
        count += 1
        scheduler.finish(clock())
    return latency[:count]


def _startup(config_dir: str | None, cache_dir: str, rate_hz: float,
             overrides: Sequence[str] = ()) -> dict[str, float]:
    """One fresh `ehs-rt run` process: its start-up to the first cycle and peak RSS; with
    the config's overrides, so that it loads what the rest of the benchmark ran."""
    with tempfile.TemporaryDirectory() as tmp:
        metrics = Path(tmp) / "m.json"
        cmd = [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual",
               "--lockstep", "--duration", "0.1", "--quiet", "--rate", f"{rate_hz:g}",
               "--channel", f"startup-{os.getpid()}", "--metrics-json", str(metrics)]
        if config_dir:
            cmd += ["--config", config_dir]
        cmd += set_args(overrides)
        env = {**os.environ, "EHS_RT_NUMBA_CACHE": cache_dir}
        t0 = time.monotonic()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
        wall_s = time.monotonic() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"start-up run failed: {proc.stderr.strip()[-500:]}")
        timing = json.loads(metrics.read_text())["timing"]
    return {"startup_to_first_cycle_s": timing["startup_to_first_cycle_s"],
            "peak_rss_mb": timing["peak_rss_mb"], "process_wall_s": round(wall_s, 3)}


# Installed extras that the core's own imports pull into `ehs-rt run` when present: python-can's
# MF4 support imports asammdf (and with it pandas), numba imports scipy's BLAS. The core
# install has none of them; their start-up time and memory are this environment's.
EXTRA_IMPORTS = ("asammdf", "pandas", "scipy")


def extra_imports() -> list[str]:
    """Which of EXTRA_IMPORTS importing python-can and numba loads here, in a fresh process."""
    probe = ("import sys, can, numba.np.arraymath; "
             f"print(' '.join(m for m in {EXTRA_IMPORTS!r} if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(f"import probe failed: {proc.stderr.strip()[-500:]}")
    return proc.stdout.split()


def bench_loop(config: Config, rate_hz: float, duration_s: float, block_s: float = 10.0,
               json_path: str | None = None, startup: bool = True) -> int:
    config = replace(config, runtime=replace(config.runtime, rate_hz=rate_hz))
    period = config.period_s
    blocks = max(1, round(duration_s / block_s))
    block_s = duration_s / blocks
    print(f"bench --loop: {rate_hz:g} Hz, {blocks} block(s) of {block_s:g} s each for the bare "
          f"baseline and for the runtime, alternating ...", flush=True)
    # The ehs profile beside another one, in the same blocks: the profile's cost per cycle.
    reference = (replace(config, hardware=replace(config.hardware, profile=EHS_PROFILE,
                                                  canopen=None))
                 if config.hardware.profile != EHS_PROFILE else None)
    base_latency = []
    runs = []
    reference_runs = []
    for b in range(blocks):
        base_latency.append(baseline_loop(period, block_s))
        for cfg, out, tag in ((config, runs, ""), (reference, reference_runs, "-ehs")):
            if cfg is None:
                continue
            options = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                                         channel=f"bench-loop-{os.getpid()}-{b}{tag}",
                                         lockstep=False, duration_s=block_s, progress=False)
            out.append(runtime.run(cfg, options))
        print(f"  block {b + 1}/{blocks} done", flush=True)
    base = np.concatenate(base_latency)
    logs = [r.timing_log for r in runs]
    wake = np.concatenate([log.column(0) for log in logs])
    work = np.concatenate([log.column(4) for log in logs])
    period_s = np.concatenate([log.column(5) for log in logs])
    plant = np.concatenate([log.column(6) for log in logs])
    figures: dict[str, Any] = {
        "benchmark": "loop",
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "blocks": blocks,
        "baseline": {"wake_latency_us": summarize_us(base), "cycles": int(base.size)},
        "runtime": {
            "wake_latency_us": summarize_us(wake),
            "work_us": summarize_us(work),
            "period_us": summarize_us(period_s),
            "plant_us": summarize_us(plant),
            "cycles": int(work.size),
            "overruns": sum(r.timing["overruns"] for r in runs),
            "overruns_own_work": sum(r.timing["overruns_own_work"] for r in runs),
            "missed_cycles": sum(r.timing["missed_cycles"] for r in runs),
            "faults": [f for r in runs for f in r.faults],
        },
    }
    ratio = figures["runtime"]["wake_latency_us"]["p99"] / figures["baseline"][
        "wake_latency_us"]["p99"]
    figures["wake_p99_ratio"] = ratio
    # The same cycles back to back (lockstep, no sleeping): what the cycle's code costs when
    # the caches stay warm, beside what it costs when each cycle starts after a 5 ms sleep.
    warm = runtime.run(config, runtime.RunOptions(
        case="sine", controller="pid_rise", backend="virtual",
        channel=f"bench-loop-{os.getpid()}-lockstep", lockstep=True, duration_s=block_s,
        progress=False))
    figures["lockstep_work_us"] = summarize_us(warm.timing_log.column(4))
    if reference is not None:
        ref_work = summarize_us(np.concatenate([r.timing_log.column(4)
                                                for r in reference_runs]))
        ref_warm = runtime.run(reference, runtime.RunOptions(
            case="sine", controller="pid_rise", backend="virtual",
            channel=f"bench-loop-{os.getpid()}-lockstep-ehs", lockstep=True,
            duration_s=block_s, progress=False))
        ref_lockstep = summarize_us(ref_warm.timing_log.column(4))
        figures["profile"] = {
            "name": config.hardware.profile, "reference": EHS_PROFILE,
            "reference_work_us": ref_work, "reference_lockstep_work_us": ref_lockstep,
            "work_over_reference": {q: figures["runtime"]["work_us"][q] / ref_work[q]
                                    for q in ("p50", "p99")},
            "lockstep_work_over_reference": {q: figures["lockstep_work_us"][q]
                                             / ref_lockstep[q] for q in ("p50", "p99")}}
    if startup:
        print("  start-up: a fresh process with an empty numba cache, then a warm one ...",
              flush=True)
        with tempfile.TemporaryDirectory() as cache:
            figures["startup"] = {
                "cold": _startup(config.directory, cache, rate_hz, config.overrides),
                "warm": _startup(config.directory, cache, rate_hz, config.overrides),
                "extra_imports": extra_imports()}
    figures["goals"] = _goals(figures)
    figures["machine"] = machine_info()
    _print(figures)
    if json_path:
        Path(json_path).write_text(json.dumps(figures, indent=2) + "\n")
        print(f"figures written to {json_path}")
    return 0


def _goals(f: dict) -> dict:
    rt = f["runtime"]
    goals = {
        "wake_p99_over_baseline": (f["wake_p99_ratio"], GOALS["wake_p99_over_baseline"]),
        "work_p50_us": (rt["work_us"]["p50"], GOALS["work_p50_us"]),
        "work_p99_us": (rt["work_us"]["p99"], GOALS["work_p99_us"]),
        "overruns_own_work": (rt["overruns_own_work"], 0),
    }
    if "profile" in f:
        goals["work_p50_over_ehs"] = (f["profile"]["work_over_reference"]["p50"],
                                      PROFILE_GOALS["work_p50_over_ehs"])
    if "startup" in f:
        goals["startup_warm_s"] = (f["startup"]["warm"]["startup_to_first_cycle_s"],
                                   GOALS["startup_warm_s"])
        goals["peak_rss_warm_mb"] = (f["startup"]["warm"]["peak_rss_mb"],
                                     GOALS["peak_rss_warm_mb"])
    return {k: {"measured": m, "limit": lim, "met": bool(m <= lim)}
            for k, (m, lim) in goals.items()}


def _print(f: dict) -> None:
    def row(label: str, s: dict) -> str:
        return (f"{label:>28}: p50 {s['p50']:8.1f}  p99 {s['p99']:8.1f}  p99.9 {s['p999']:8.1f}"
                f"  max {s['max']:9.1f} us")

    rt = f["runtime"]
    print(row("baseline wake-up latency", f["baseline"]["wake_latency_us"]))
    print(row("runtime wake-up latency", rt["wake_latency_us"]))
    print(row("runtime work", rt["work_us"]))
    print(row("runtime period", rt["period_us"]))
    print(row("simulated plant (apart)", rt["plant_us"]))
    print(row("work back to back (lockstep)", f["lockstep_work_us"]))
    print(f"wake-up p99 runtime / baseline: {f['wake_p99_ratio']:.2f}; overruns "
          f"{rt['overruns']} (own work {rt['overruns_own_work']}), missed cycles "
          f"{rt['missed_cycles']}, faults {len(rt['faults'])}")
    if "profile" in f:
        pr = f["profile"]
        print(row(f"{pr['reference']} profile work", pr["reference_work_us"]))
        print(row(f"{pr['reference']} back to back", pr["reference_lockstep_work_us"]))
        print(f"work of profile {pr['name']} / {pr['reference']}: p50 "
              f"{pr['work_over_reference']['p50']:.3f}, p99 {pr['work_over_reference']['p99']:.3f}"
              f"; back to back p50 {pr['lockstep_work_over_reference']['p50']:.3f}, p99 "
              f"{pr['lockstep_work_over_reference']['p99']:.3f}")
    if "startup" in f:
        for kind in ("cold", "warm"):
            s = f["startup"][kind]
            print(f"start-up ({kind} numba cache): first cycle {s['startup_to_first_cycle_s']:.2f}"
                  f" s after process start, peak RSS {s['peak_rss_mb']:.0f} MB")
        extra = f["startup"]["extra_imports"]
        if extra:
            print(f"start-up includes extras installed here, not in the core install: "
                  f"{', '.join(extra)} (python-can's MF4 support, numba's BLAS; "
                  "docs/performance.md has the core install's figures)")
    for name, g in f["goals"].items():
        print(f"goal {name}: {g['measured']:.3g} <= {g['limit']:g}: "
              f"{'met' if g['met'] else 'NOT met'}")
