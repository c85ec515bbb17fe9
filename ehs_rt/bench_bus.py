"""``ehs-rt bench --bus``: the controller's per-cycle work on the in-process CAN bus.

A lockstep run against the in-process simulated plant, over the bus ``ehs-rt run --backend
virtual`` uses (drivers/inprocess.py), timed per cycle on the controller's side: the bus
work (SYNC encode + send, sensor frames receive + decode, valve frames encode + send) and the
control law, with the simulated plant's own time (it answers inside the same
thread) measured separately and left out. Reported as median / p99 / max in µs, beside a
bare baseline of the same machine in the same run (one frame sent and received on python-can's
own virtual bus), so the figures can be read against how fast this machine is today.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import numpy as np

from ehs_rt import hal
from ehs_rt.bench import machine_info
from ehs_rt.config.schema import Config
from ehs_rt.control import kernels as ck
from ehs_rt.control.controllers import Controller
from ehs_rt.control.trajectory import reference_m, trajectory_vector

GOAL_CYCLE_WORK_MEDIAN_US = 150.0


def percentiles_us(samples_s: np.ndarray) -> dict[str, float]:
    us = np.asarray(samples_s) * 1e6
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
            "p999": float(np.percentile(us, 99.9)), "max": float(us.max())}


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
    return percentiles_us(samples)


def bench_bus(config: Config, cycles: int = 20000, json_path: str | None = None) -> int:
    from drivers.can_backend import INPROCESS, CanBackend, make_bus
    from drivers.codec import FrameMap
    from drivers.simnode import SimNode

    channel = f"bench-bus-{time.monotonic_ns()}"
    frame_map = FrameMap(config.dbc_path)
    period = config.period_s
    sim_cfg = replace(config.hardware.sim_node, timing="lockstep")
    sim_bus = make_bus(INPROCESS, channel)
    node = SimNode(sim_bus, frame_map, config.plant, sim_cfg, period)
    peer_s = [0.0]

    def peer() -> None:
        t0 = time.perf_counter()
        node.poll(0.0)
        peer_s[0] += time.perf_counter() - t0

    backend = CanBackend(config.hardware, frame_map, period, interface=INPROCESS,
                         channel=channel, peer=peer, lockstep=True)
    controller = Controller("pid_rise", config.gains, config.plant.cylinders)
    controller.warm_up()
    traj = trajectory_vector(config.cases["sine"].trajectory)
    meas = np.zeros(ck.N_MEAS)
    commands = hal.Commands()
    bus_s = np.empty(cycles)
    control_s = np.empty(cycles)
    total_s = np.empty(cycles)
    print(f"bench --bus: {cycles} lockstep cycles of the sine case over the in-process bus ...",
          flush=True)
    backend.configure()
    backend.activate()
    try:
        for k in range(cycles):
            peer_s[0] = 0.0
            t0 = time.perf_counter()
            m = backend.read(k, k * period)
            t1 = time.perf_counter()
            meas[:] = m.values[: hal.N_CONTROL]
            out = controller.step(meas, reference_m(traj, k * period), period)
            commands.valve_v[0] = out[ck.OUT_U1_V]
            commands.valve_v[1] = out[ck.OUT_U2_V]
            t2 = time.perf_counter()
            backend.write(commands)
            t3 = time.perf_counter()
            bus_s[k] = (t1 - t0) + (t3 - t2) - peer_s[0]
            control_s[k] = t2 - t1
            total_s[k] = t3 - t0 - peer_s[0]
    finally:
        backend.deactivate()
        backend.shutdown()
        sim_bus.shutdown()
    if backend.stats.missing or backend.stats.rejected:
        print(f"bench --bus: frames went missing or were rejected: {backend.stats.as_dict()}")
        return 1
    skip = min(100, cycles // 10)  # the first cycles fill caches; they are not the loop
    figures: dict[str, Any] = {
        "benchmark": "bus",
        "cycles": cycles,
        "frames_per_cycle": {"sent": 3, "received": 5},
        "bus_work_us": percentiles_us(bus_s[skip:]),
        "control_law_us": percentiles_us(control_s[skip:]),
        "cycle_work_us": percentiles_us(total_s[skip:]),
        "baseline_one_frame_us": _baseline_frame_us(channel + "-baseline", 5000),
        "machine": machine_info(),
    }
    figures["cycle_work_over_baseline_frame"] = (figures["cycle_work_us"]["p50"]
                                                 / figures["baseline_one_frame_us"]["p50"])
    met = figures["cycle_work_us"]["p50"] <= GOAL_CYCLE_WORK_MEDIAN_US
    figures["goal"] = {"cycle_work_median_us": GOAL_CYCLE_WORK_MEDIAN_US, "met": met}
    for key, label in (("bus_work_us", "bus work (encode+send+receive+decode)"),
                       ("control_law_us", "control law"),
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
