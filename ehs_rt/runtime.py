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

import os
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import can
import numpy as np

from ehs_rt import hal
from ehs_rt.config.schema import Config
from ehs_rt.control.controllers import Controller
from ehs_rt.control.trajectory import reference_m, trajectory_vector
from ehs_rt.loop.rt import FrozenGc, RtSettings, apply_rt_settings
from ehs_rt.loop.scheduler import FixedRateScheduler, OverrunFault
from ehs_rt.loop.stats import TIMING_COLUMNS, TimingLog
from ehs_rt.metrics import sync_and_tracking
from ehs_rt.sim.kernel import MEAS_COLUMNS, TEL, TEL_COLUMNS, loop_control
from ehs_rt.sim.offline import SimResult, n_periods

EXIT_OK = 0
EXIT_FAULT = 3
TELEMETRY_FILE = "telemetry.ehst"  # read with ehs_rt.telemetry.read_telemetry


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
    run_dir: str | None = None  # telemetry.ehst (ehs_rt.telemetry) goes here
    stop: threading.Event | None = None  # set it (SIGTERM, SIGINT) to end the run cleanly


@dataclass
class RunResult:
    result: SimResult
    cycles: int
    stats: hal.FrameStats
    bus_load_percent: float
    faults: list[dict] = field(default_factory=list)
    held_cycles: int = 0  # cycles without valid measurements that did not (yet) fault
    timing: dict = field(default_factory=dict)
    timing_log: TimingLog | None = None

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
            "timing": self.timing,
            "faults": self.faults,
        })
        return out


class Recorder:
    """Every frame on the channel into a python-can log file (.log, .asc, .blf by suffix),
    from a bus of its own so that it sees both sides of the traffic. Its thread only moves
    frames from that bus to the file; close() drains what is left, so nothing is lost."""

    def __init__(self, interface: str, channel: str, path: str):
        from drivers.can_backend import make_bus

        self.bus = make_bus(interface, channel)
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
    interface = name
    if name == "virtual":
        # In-process simulation: the controller and the simulated plant share the lean
        # in-process bus (drivers/inprocess.py), not python-can's virtual one, whose deep
        # copies and locked queues were a fifth of a cycle's work.
        from drivers.can_backend import INPROCESS, make_bus

        interface = INPROCESS
        sim_cfg = replace(hardware.sim_node,
                          timing="lockstep" if options.lockstep else "realtime")
        sim_bus = make_bus(interface, channel)
        sim_node = SimNode(sim_bus, frame_map, config.plant, sim_cfg, config.period_s)

        # The loop services the in-process plant right after SYNC and after the valve
        # frames: no thread to wake, so a busy machine delays the plant and the controller
        # together instead of making frames miss their window. In realtime mode the plant
        # still integrates the elapsed monotonic time.
        def peer() -> int:
            return sim_node.poll(0.0)
    backend = cls(hardware, frame_map, config.period_s, interface=interface, channel=channel,
                  peer=peer, lockstep=options.lockstep)
    return backend, sim_node, interface, channel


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
    reference_m(traj, 0.0)  # load (or compile) the kernels now, not in the first cycle
    loop_control(controller.params, controller.state.copy(), np.zeros(hal.N_SIGNALS), traj,
                 0.0, period, controller.output.copy(), np.zeros(2),
                 np.zeros((1, len(TEL_COLUMNS))), 0, MEAS_COLUMNS)
    backend, sim_node, name, channel = build_backend(config, options, frame_map)
    if load.percent > 100.0:
        print(f"warning: the frame map needs {load.percent:.0f} % of {hardware.bitrate_bit_s:g} "
              "bit/s at this rate: a real bus cannot carry it; raise bitrate_bit_s in "
              "hardware.yaml (1 Mbit/s for 1 kHz) or lower the rate", file=sys.stderr)
    mode = "lockstep" if options.lockstep else "realtime"
    print(f"backend {options.backend or hardware.backend} ({name}:{channel}), {mode}, "
          f"{config.runtime.rate_hz:g} Hz, case {options.case}, controller "
          f"{options.controller}, gains {config.gains.name}; bus load "
          f"{load.percent:.1f} % of {hardware.bitrate_bit_s / 1e3:g} kbit/s "
          f"({load.bits_per_cycle} bits per cycle)", file=sys.stderr)
    tel = np.full((n, len(TEL_COLUMNS)), np.nan)
    timing = TimingLog(n)
    commands = hal.Commands()
    faults: list[dict] = []
    recorder = None
    progress = Progress(options.progress, n * period)
    loop_cfg = config.runtime.loop
    scheduler = FixedRateScheduler(period, spin_s=loop_cfg.spin_s,
                                   max_consecutive_overruns=loop_cfg.max_consecutive_overruns,
                                   log=_warn)
    rt_settings = RtSettings(fifo_priority=loop_cfg.fifo_priority,
                             cpus=tuple(loop_cfg.cpu_affinity),
                             lock_memory=loop_cfg.lock_memory, freeze_gc=loop_cfg.freeze_gc)
    rows = 0
    startup_s = float("nan")
    missing_run = 0  # consecutive cycles with a measurement missing
    held = 0
    sync_max = 0.0
    clock = time.monotonic
    thread_time = time.thread_time
    ring = writer = None
    stop = options.stop
    n_tel = len(TEL_COLUMNS)
    disk_row = np.zeros(n_tel + len(TIMING_COLUMNS))
    try:
        if options.run_dir:
            from ehs_rt.telemetry import TelemetryRing, TelemetryWriter

            run_dir = Path(options.run_dir)
            run_dir.mkdir(parents=True, exist_ok=True)
            ring = TelemetryRing(TEL_COLUMNS + TIMING_COLUMNS)
            writer = TelemetryWriter(ring, run_dir / TELEMETRY_FILE, meta={
                "case": options.case, "controller": options.controller,
                "gains": config.gains.name, "period_s": period, "lockstep": options.lockstep})
        for line in apply_rt_settings(rt_settings):
            print(f"rt: {line}", file=sys.stderr)
        backend.configure()
        if options.record_path:
            recorder = Recorder(name, channel, options.record_path)
        backend.activate()
        with FrozenGc(loop_cfg.freeze_gc):
            scheduler.start()
            k_prev = -1
            last_wake = float("nan")
            first_wake = None
            while scheduler.cycle < n:
                k = scheduler.cycle
                wake = clock() if options.lockstep else scheduler.wait()
                if first_wake is None:
                    first_wake = wake
                    startup_s = process_age_s()
                plant_before = backend.peer_time_s
                plant_cpu_before = backend.peer_cpu_s
                cpu_wake = thread_time()
                latency = float("nan") if options.lockstep else wake - scheduler.deadline(k)
                t = k * period
                dt = period * (k - k_prev) if k_prev >= 0 else period
                m = backend.read(k, t)
                t_read = clock()
                plant_read = backend.peer_time_s - plant_before
                index = rows
                rows += 1
                if m.control_valid():
                    missing_run = 0
                    sync = loop_control(controller.params, controller.state, m.values, traj,
                                        t, dt, controller.output, commands.valve_v, tel, index,
                                        MEAS_COLUMNS)
                    t_control = clock()
                    backend.write(commands)
                    if sync > sync_max:
                        sync_max = sync
                    k_prev = k
                else:
                    missing_run += 1
                    held += 1
                    tel[index, TEL["time_s"]] = t
                    tel[index, TEL["reference_m"]] = reference_m(traj, t)
                    t_control = clock()
                    if missing_run > hardware.max_missing_cycles:
                        backend.error()
                        faults.append({"time_s": t, "cycle": k,
                                       "cause": "sensor_frames_missing",
                                       "signals": m.missing(),
                                       "consecutive_cycles": missing_run})
                        break
                    # Hold: no controller step and no valve frame this cycle, so nothing is
                    # computed from a value that did not arrive; the amplifiers keep their
                    # last set-point (and fail safe themselves if this goes on).
                t_end = clock()
                plant = backend.peer_time_s - plant_before
                # Own work: this thread's CPU time in the cycle, less the in-process plant's.
                # Waiting for frames and time the machine took the CPU away do not count;
                # they show in the wall-clock phases and in the wake-up latency.
                work = (thread_time() - cpu_wake
                        - (backend.peer_cpu_s - plant_cpu_before))
                timing.record(latency, t_read - wake - plant_read, t_control - t_read,
                              t_end - t_control - (plant - plant_read), work,
                              wake - last_wake, plant)
                last_wake = wake
                if ring is not None:
                    disk_row[:n_tel] = tel[index]
                    disk_row[n_tel:] = timing.rows[timing.count - 1]
                    ring.push(disk_row)
                progress.update(t, sync_max)
                if stop is not None and stop.is_set():
                    break
                if options.lockstep:
                    scheduler.cycle += 1
                else:
                    try:
                        scheduler.finish(t_end, work_s=work)
                    except OverrunFault as exc:
                        backend.error()
                        faults.append({"time_s": t, "cycle": k, "cause": "loop_overruns",
                                       "consecutive": exc.consecutive,
                                       "work_ms": round(exc.work_s * 1e3, 3)})
                        break
        progress.update(tel[max(rows - 1, 0), TEL["time_s"]], sync_max, force=True)
    finally:
        progress.done()
        backend.deactivate()
        if writer is not None:
            writer.close()
            if ring.dropped:
                print(f"warning: {ring.dropped} telemetry rows did not reach the disk (the "
                      "writer fell a whole ring behind)", file=sys.stderr)
        if recorder is not None:
            recorder.close()
        backend.shutdown()
        if sim_node is not None:
            sim_node.bus.shutdown()
    faults.extend(backend.faults())
    result = SimResult(case=options.case, controller=options.controller,
                       gains=config.gains.name, period_s=period, telemetry=tel[:rows])
    timing_summary = timing.summary(scheduler.overruns, scheduler.overruns_own_work,
                                    scheduler.missed_cycles)
    timing_summary["startup_to_first_cycle_s"] = round(startup_s, 3)
    timing_summary["peak_rss_mb"] = round(peak_rss_mb(), 1)
    return RunResult(result=result, cycles=rows, stats=backend.stats,
                     bus_load_percent=load.percent, faults=faults, held_cycles=held,
                     timing=timing_summary, timing_log=timing)


def process_age_s() -> float:
    """Seconds since this process started (from /proc; 10 ms resolution), NaN elsewhere."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        start_ticks = int(fields[19])  # field 22 of stat(5), counted after the ")"
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
        return uptime_s - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MB."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _warn(message: str, **values: object) -> None:
    print(f"\nwarning: {message}: " + ", ".join(f"{k}={v}" for k, v in values.items()),
          file=sys.stderr)


def _json_safe(value: object) -> object:
    """NaN and inf become null: standard JSON has no such numbers (jq and others reject
    them), and a lockstep run has no wake-up latency to report."""
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def write_metrics(path: str | Path, metrics: dict) -> None:
    import json

    Path(path).write_text(json.dumps(_json_safe(metrics), indent=2, allow_nan=False) + "\n")
