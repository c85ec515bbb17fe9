"""Wires config -> hardware backend -> loop -> controller -> telemetry: ``ehs-rt run``.

Each cycle k (period T): ``read()`` sends SYNC and collects the sensor frames, the
controller computes the valve commands for the reference at t_k = k T, ``write()`` sends
them, and a telemetry row is stored in a preallocated array. In lockstep mode the cycles
follow each other as fast as the simulated plant answers; otherwise each starts at its
absolute deadline start + k T on the monotonic clock.

Until the safety layer grows (watchdogs, limits), the rule is the simplest safe one: a cycle
whose measurements are not all valid sends the safe command instead of a control output,
records the fault with its cause, and ends the run (the fault is latched).
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import can
import numpy as np

from ehs_rt import hal
from ehs_rt.config.schema import Config
from ehs_rt.control import kernels as ck
from ehs_rt.control.controllers import Controller
from ehs_rt.control.trajectory import reference_m, trajectory_vector
from ehs_rt.metrics import sync_and_tracking
from ehs_rt.sim.kernel import TEL, TEL_COLUMNS
from ehs_rt.sim.offline import SimResult, n_periods

EXIT_OK = 0
EXIT_FAULT = 3


@dataclass
class RunOptions:
    case: str
    controller: str
    backend: str | None = None  # default: config/hardware.yaml
    channel: str | None = None
    lockstep: bool = False
    duration_s: float | None = None
    record_path: str | None = None
    progress: bool = True


@dataclass
class RunResult:
    result: SimResult
    cycles: int
    stats: hal.FrameStats
    bus_load_percent: float
    faults: list[dict] = field(default_factory=list)
    held_cycles: int = 0  # cycles without valid measurements that did not (yet) fault

    def metrics(self, windows_s: tuple[tuple[float, float], ...]) -> dict:
        rows = self.result.telemetry[: self.cycles]
        out = sync_and_tracking(rows[:, TEL["time_s"]], rows[:, TEL["reference_m"]],
                                rows[:, TEL["position1_m"]], rows[:, TEL["position2_m"]],
                                windows_s)
        frames = self.stats.as_dict()
        out.update({
            "cycles": self.cycles,
            "held_cycles": self.held_cycles,
            "frames": {k: frames[k] for k in ("sent", "received", "missing", "rejected")},
            "frames_detail": frames,
            "bus_load_percent": round(self.bus_load_percent, 3),
            "faults": self.faults,
        })
        return out


class Recorder:
    """Every frame on the channel into a python-can log file (.log, .asc, .blf by suffix),
    from a bus of its own so that it sees both sides of the traffic. Its thread only moves
    frames from that bus to the file; close() drains what is left, so nothing is lost."""

    def __init__(self, interface: str, channel: str, path: str):
        self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        self.logger = can.Logger(path)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, name="recorder", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.logger.on_message_received(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        while (msg := self.bus.recv(0.0)) is not None:
            self.logger.on_message_received(msg)
        self.logger.stop()
        self.bus.shutdown()


class Progress:
    """A one-line progress display on stderr, at most a few times a second."""

    def __init__(self, enabled: bool, total_s: float):
        self.enabled = enabled
        self.total_s = total_s
        self.next_wall_s = 0.0

    def update(self, t_s: float, sync_max_m: float, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now < self.next_wall_s:
            return
        self.next_wall_s = now + 0.25
        print(f"\r  t = {t_s:6.2f} / {self.total_s:.2f} s   max |y1 - y2| so far "
              f"{sync_max_m:.3e} m", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.enabled:
            print(file=sys.stderr)


def build_backend(config: Config, options: RunOptions, frame_map):
    """The hardware backend, and the in-process simulated plant when the bus is virtual."""
    from drivers.simnode import SimNode

    hardware = config.hardware
    name = options.backend or hardware.backend
    channel = options.channel or hardware.channel
    cls = hal.backend_class(name)
    sim_node = None
    peer = None
    if name == "virtual":
        sim_cfg = replace(hardware.sim_node,
                          timing="lockstep" if options.lockstep else "realtime")
        sim_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        sim_node = SimNode(sim_bus, frame_map, config.plant, sim_cfg, config.period_s)

        # The loop services the in-process plant right after SYNC and after the valve
        # frames: no thread to wake, so a busy machine delays the plant and the controller
        # together instead of making frames miss their window. In realtime mode the plant
        # still integrates the elapsed monotonic time.
        def peer() -> int:
            return sim_node.poll(0.0)
    backend = cls(hardware, frame_map, config.period_s, interface=name, channel=channel,
                  peer=peer, lockstep=options.lockstep)
    return backend, sim_node, name, channel


def run(config: Config, options: RunOptions) -> RunResult:
    from drivers.busload import bus_load
    from drivers.codec import FrameMap

    if options.case not in config.cases:
        raise ValueError(f"unknown case {options.case!r}; known: {', '.join(config.cases)}")
    hardware = config.hardware
    frame_map = FrameMap(config.dbc_path)
    spec = config.cases[options.case]
    period = config.period_s
    n = n_periods(options.duration_s or spec.duration_s, period)
    load = bus_load(frame_map, config.runtime.rate_hz, hardware.bitrate_bit_s)
    controller = Controller(options.controller, config.gains, config.plant.cylinders)
    controller.warm_up()
    traj = trajectory_vector(spec.trajectory)
    backend, sim_node, name, channel = build_backend(config, options, frame_map)
    print(f"backend {name}:{channel}, {'lockstep' if options.lockstep else 'realtime'}, "
          f"{config.runtime.rate_hz:g} Hz, case {options.case}, controller "
          f"{options.controller}, gains {config.gains.name}; bus load "
          f"{load.percent:.1f} % of {hardware.bitrate_bit_s / 1e3:g} kbit/s "
          f"({load.bits_per_cycle} bits per cycle)", file=sys.stderr)
    tel = np.full((n, len(TEL_COLUMNS)), np.nan)
    meas = np.zeros(ck.N_MEAS)
    commands = hal.Commands()
    faults: list[dict] = []
    recorder = None
    progress = Progress(options.progress, n * period)
    cycles = 0
    missing_run = 0  # consecutive cycles with a measurement missing
    missed_cycles = 0
    sync_max = 0.0
    try:
        backend.configure()
        if options.record_path:
            recorder = Recorder(name, channel, options.record_path)
        backend.activate()
        start = time.monotonic()
        for k in range(n):
            if not options.lockstep:
                delay = start + k * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            t = k * period
            m = backend.read(k, t)
            row = tel[k]
            row[TEL["time_s"]] = t
            cycles = k + 1
            if not m.control_valid():
                missing_run += 1
                missed_cycles += 1
                if missing_run > hardware.max_missing_cycles:
                    backend.error()
                    faults.append({"time_s": t, "cycle": k, "cause": "sensor_frames_missing",
                                   "signals": m.missing(), "consecutive_cycles": missing_run})
                    break
                # Hold: no controller step and no valve frame this cycle, so nothing is
                # computed from a value that did not arrive; the amplifiers keep their
                # last set-point (and fail safe themselves if this goes on).
                row[TEL["reference_m"]] = reference_m(traj, t)
                continue
            missing_run = 0
            meas[:] = m.values[: hal.N_CONTROL]
            r = reference_m(traj, t)
            out = controller.step(meas, r, period)
            commands.valve_v[0] = out[ck.OUT_U1_V]
            commands.valve_v[1] = out[ck.OUT_U2_V]
            backend.write(commands)
            _store(row, r, m, out)
            sync = abs(row[TEL["position1_m"]] - row[TEL["position2_m"]])
            if sync > sync_max:
                sync_max = sync
            progress.update(t, sync_max)
        progress.update((cycles - 1) * period, sync_max, force=True)
    finally:
        progress.done()
        backend.deactivate()
        if recorder is not None:
            recorder.close()
        backend.shutdown()
        if sim_node is not None:
            sim_node.bus.shutdown()
    faults.extend(backend.faults())
    result = SimResult(case=options.case, controller=options.controller,
                       gains=config.gains.name, period_s=period, telemetry=tel[:cycles])
    return RunResult(result=result, cycles=cycles, stats=backend.stats,
                     bus_load_percent=load.percent, faults=faults, held_cycles=missed_cycles)


# Telemetry column <- measurement slot, and <- controller output.
_FROM_MEASUREMENTS = tuple((TEL[name], slot) for name, slot in (
    ("position1_m", hal.POSITION1_M), ("position2_m", hal.POSITION2_M),
    ("velocity1_m_s", hal.VELOCITY1_M_S), ("velocity2_m_s", hal.VELOCITY2_M_S),
    ("p1_cyl1_pa", hal.P1_CYL1_PA), ("p2_cyl1_pa", hal.P2_CYL1_PA),
    ("p1_cyl2_pa", hal.P1_CYL2_PA), ("p2_cyl2_pa", hal.P2_CYL2_PA),
    ("internal_force_n", hal.FORCE_N)))
_FROM_CONTROLLER = tuple((TEL[name], index) for name, index in (
    ("command1_v", ck.OUT_U1_V), ("command2_v", ck.OUT_U2_V),
    ("force_adjust_v", ck.OUT_UF_V), ("e_f", ck.OUT_EF)))


def _store(row: np.ndarray, r: float, m: hal.Measurements, out: np.ndarray) -> None:
    row[TEL["reference_m"]] = r
    for column, slot in _FROM_MEASUREMENTS:
        row[column] = m.values[slot]
    for column, index in _FROM_CONTROLLER:
        row[column] = out[index]


def write_metrics(path: str | Path, metrics: dict) -> None:
    import json

    Path(path).write_text(json.dumps(metrics, indent=2) + "\n")
