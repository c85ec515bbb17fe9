"""``ehs-rt bench --bus``: the controller's per-cycle work on the in-process CAN bus.

A lockstep run against the in-process simulated plant, over the bus ``ehs-rt run --backend
virtual`` uses (drivers/inprocess.py), timed per cycle on the controller's side: the bus
work (SYNC encode + send, sensor frames receive + decode, valve frames encode + send) and the
control phase (reference, controller, telemetry row) — the wall-clock phases of ``ehs-rt run
--lockstep``'s own timing, which keeps the simulated plant's time (it answers inside the same
thread) apart. Reported as median / p99 / max in µs, beside a
bare baseline of the same machine in the same run (one frame sent and received on python-can's
own virtual bus), so the figures can be read against how fast this machine is today.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from ehs_rt import runtime
from ehs_rt.apps.bench_sim import machine_info
from ehs_rt.config.schema import Config
from ehs_rt.loop.stats import CONTROL, READ, WRITE, summarize_us

GOAL_CYCLE_WORK_MEDIAN_US = 150.0


def _baseline_frame_us(channel: str, n: int) -> dict[str, float]:
    """One virtual-bus frame sent and received, n times: the unit the bus work is made of."""
    with can.Bus(interface="virtual", channel=channel) as a, \
            can.Bus(interface="virtual", channel=channel) as b:
        msg = can.Message(arbitration_id=0x181, data=bytearray(4), is_extended_id=False)
        samples = np.empty(n)
        for k in range(n):
            t0 = time.perf_counter()
            a.send(msg)
            b.recv(0.0)
            samples[k] = time.perf_counter() - t0
    return summarize_us(samples)


def bench_bus(config: Config, cycles: int = 20000, json_path: str | None = None) -> int:
    # The runtime's own lockstep loop: its per-cycle timing already keeps the simulated
    # plant's time apart from the phases.
    print(f"bench --bus: {cycles} lockstep cycles of the sine case over the in-process bus ...",
          flush=True)
    outcome = runtime.run(config, runtime.RunOptions(
        case="sine", controller="pid_rise", backend="virtual",
        channel=f"bench-bus-{time.monotonic_ns()}", lockstep=True,
        duration_s=cycles * config.period_s, progress=False))
    if outcome.stats.missing or outcome.stats.rejected or outcome.faults:
        print(f"bench --bus: frames went missing or were rejected: {outcome.stats.as_dict()}")
        return 1
    log = outcome.timing_log
    read_s, control_s, write_s = log.column(READ), log.column(CONTROL), log.column(WRITE)
    bus_s = read_s + write_s
    total_s = bus_s + control_s
    skip = min(100, cycles // 10)  # the first cycles fill caches; they are not the loop
    figures: dict[str, Any] = {
        "benchmark": "bus",
        "cycles": cycles,
        "frames_per_cycle": {"sent": 3, "received": 5},
        "bus_work_us": summarize_us(bus_s[skip:]),
        "control_law_us": summarize_us(control_s[skip:]),
        "cycle_work_us": summarize_us(total_s[skip:]),
        "baseline_one_frame_us": _baseline_frame_us(f"bench-bus-{time.monotonic_ns()}", 5000),
        "machine": machine_info(),
    }
    figures["cycle_work_over_baseline_frame"] = (figures["cycle_work_us"]["p50"]
                                                 / figures["baseline_one_frame_us"]["p50"])
    met = figures["cycle_work_us"]["p50"] <= GOAL_CYCLE_WORK_MEDIAN_US
    figures["goal"] = {"cycle_work_median_us": GOAL_CYCLE_WORK_MEDIAN_US, "met": met}
    for key, label in (("bus_work_us", "bus work (encode+send+receive+decode)"),
                       ("control_law_us", "control (reference, controller, row)"),
                       ("cycle_work_us", "whole cycle's work"),
                       ("baseline_one_frame_us", "baseline: one python-can virtual frame")):
        f = figures[key]
        print(f"{label:>40}: median {f['p50']:7.1f} us, p99 {f['p99']:7.1f} us, "
              f"max {f['max']:8.1f} us")
    print(f"whole cycle = {figures['cycle_work_over_baseline_frame']:.1f} x one python-can "
          "virtual frame; "
          f"goal median <= {GOAL_CYCLE_WORK_MEDIAN_US:g} us: {'met' if met else 'NOT met'}")
    if json_path:
        Path(json_path).write_text(json.dumps(figures, indent=2) + "\n")
        print(f"figures written to {json_path}")
    return 0
