"""Wires config -> hardware backend -> loop -> controller -> safety -> telemetry: ``ehs-rt run``.

Each cycle k (period T): ``read()`` sends SYNC and collects the sensor frames, the safety
monitor checks them, the controller computes the valve commands for the reference at
(k - k_active) T, the monitor checks those, ``write()`` sends them, and a telemetry row is
stored. In lockstep mode the cycles follow each other as fast as the simulated plant
answers; otherwise each starts at its absolute deadline start + k T on the monotonic clock.

The runtime's states (logged, and a telemetry column):

``configured``  the bus cycles and the valves get the safe command until every sensor has
                reported plausibly (ehs_rt.safety.SafetyMonitor.implausible); then
``active``      the control law runs; a cycle whose measurements cannot be used holds (no
                step, no valve frame) up to safety.yaml's limits;
``fault``       a check tripped: the safe command in the same cycle and in every cycle after,
                latched until a reset (RunOptions.reset; SIGUSR1 for ``ehs-rt run``), which
                goes back to ``configured``. With ``on_fault: exit`` the run ends instead;
``stopping``    the run ends (duration, SIGTERM / SIGINT): safe command, telemetry flushed.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import can
import numpy as np

from ehs_rt import hal, log
from ehs_rt.config.schema import Config
from ehs_rt.control.controllers import Controller
from ehs_rt.control.trajectory import reference_m, trajectory_vector
from ehs_rt.loop.rt import FrozenGc, RtSettings, apply_rt_settings
from ehs_rt.loop.scheduler import FixedRateScheduler, OverrunFault
from ehs_rt.loop.stats import TIMING_COLUMNS, TimingLog
from ehs_rt.metrics import sync_and_tracking
from ehs_rt.notify import Notifier
from ehs_rt.safety import CAUSE_NAMES, HOLD, SafetyMonitor
from ehs_rt.sim.kernel import MEAS_COLUMNS, TEL, TEL_COLUMNS, loop_control
from ehs_rt.sim.offline import SimResult, n_periods

EXIT_OK = 0
EXIT_USAGE = 2  # bad config or arguments, hardware that cannot be opened
EXIT_FAULT = 3  # the run ended in the fault state
EXIT_INTERNAL = 4  # an unhandled exception (the safe command was sent first)
CONFIGURED, ACTIVE, FAULT, STOPPING = 0, 1, 2, 3
STATE_NAMES = ("configured", "active", "fault", "stopping")
SAFETY_COLUMNS = ("state", "fault_code")  # telemetry: STATE_NAMES index, safety.CAUSES code
COMMAND1, COMMAND2 = TEL["command1_v"], TEL["command2_v"]
REFERENCE_AND_POSITIONS = slice(TEL["reference_m"], TEL["position2_m"] + 1)  # r, y1, y2
SEND_NOTHING, SEND_CONTROL, SEND_SAFE, SEND_ERROR = 0, 1, 2, 3
UNTIL_STOPPED_CYCLES = 2**62  # duration 0: cycle until stopped (SIGTERM, SIGINT)
MEMORY_WINDOW_S = 300.0  # an endless run keeps this much telemetry in memory
TELEMETRY_FILE = "telemetry.ehst"  # read with ehs_rt.telemetry.read_telemetry


class AtCycle:
    """A request for RunOptions.stop or .reset (anything with is_set() and clear()) that comes
    at cycle ``cycle`` of the run: the loop asks once per cycle, so it is deterministic in
    lockstep (tests, scripted runs)."""

    def __init__(self, cycle: int):
        self.cycle = cycle
        self.calls = 0
        self.cleared = 0

    def is_set(self) -> bool:
        self.calls += 1
        return self.calls == self.cycle + 1

    def clear(self) -> None:
        self.cleared += 1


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
    announce: bool = True  # the one-line summary of the setup on stderr
    run_dir: str | None = None  # telemetry.ehst (ehs_rt.telemetry) goes here
    stop: threading.Event | None = None  # set it (SIGTERM, SIGINT) to end the run cleanly
    reset: threading.Event | None = None  # set it (SIGUSR1) to reset a latched fault
    on_fault: str | None = None  # hold | exit (default: safety.yaml)
    inject: tuple[str, ...] = ()  # faults for the in-process plant, KIND:TARGET@TIME[:ARGS]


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
    states: np.ndarray | None = None  # per cycle: SAFETY_COLUMNS
    final_state: str = "stopping"
    bus_events: list[dict] = field(default_factory=list)  # what the backend saw on the bus
    warnings: int = 0
    sim_node: dict | None = None  # the in-process plant's counters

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
            "final_state": self.final_state,
            "faults": self.faults,
            "warnings": self.warnings,
            "bus_events": self.bus_events[:100],
        })
        return out


class Recorder:
    """Every frame on the channel into a python-can log file (.log, .asc, .blf by suffix),
    from a bus of its own so that it sees both sides of the traffic. Its thread only moves
    frames from that bus to the file; close() drains what is left, so nothing is lost."""

    def __init__(self, interface: str, channel: str, path: str):
        from ehs_rt.drivers.can_backend import make_bus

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
        total = "" if math.isinf(self.total_s) else f" / {self.total_s:.2f}"
        print(f"\r  t = {t_s:6.2f}{total} s   max |y1 - y2| so far "
              f"{sync_max_m:.3e} m", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.enabled:
            print(file=sys.stderr)


def build_backend(config: Config, options: RunOptions, frame_map):
    """The hardware backend, and the in-process simulated plant when the bus is virtual."""
    from ehs_rt.drivers.simnode import SimNode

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
        from ehs_rt.drivers.can_backend import INPROCESS, make_bus

        interface = INPROCESS
        sim_cfg = replace(hardware.sim_node,
                          timing="lockstep" if options.lockstep else "realtime",
                          inject=hardware.sim_node.inject + tuple(options.inject))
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
    from ehs_rt.drivers.busload import bus_load
    from ehs_rt.drivers.codec import FrameMap

    if options.case not in config.cases:
        raise ValueError(f"unknown case {options.case!r}; known: {', '.join(config.cases)}")
    hardware = config.hardware
    safety_cfg = config.safety
    if options.on_fault is not None:
        safety_cfg = replace(safety_cfg, on_fault=options.on_fault)
    logger = log.get()
    frame_map = FrameMap(config.dbc_path)
    spec = config.cases[options.case]
    period = config.period_s
    duration_s = spec.duration_s if options.duration_s is None else options.duration_s
    if not (duration_s >= 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration must be a number of seconds >= 0 (0: until stopped), "
                         f"got {duration_s!r}")
    until_stopped = duration_s == 0
    n = UNTIL_STOPPED_CYCLES if until_stopped else n_periods(duration_s, period)
    # Rows kept in memory: the whole run, or the last MEMORY_WINDOW_S of an endless one (a
    # ring; the run directory's telemetry file has every cycle).
    capacity = n_periods(MEMORY_WINDOW_S, period) if until_stopped else n
    load = bus_load(frame_map, config.runtime.rate_hz, hardware.bitrate_bit_s)
    controller = Controller(options.controller, config.gains, config.plant.cylinders)
    controller.warm_up()
    traj = trajectory_vector(spec.trajectory)
    reference_m(traj, 0.0)  # load (or compile) the kernels now, not in the first cycle
    loop_control(controller.params, controller.state.copy(), np.zeros(hal.N_SIGNALS), traj,
                 0.0, 0.0, period, controller.output.copy(), np.zeros(2),
                 np.zeros((1, len(TEL_COLUMNS))), 0, MEAS_COLUMNS)
    backend, sim_node, name, channel = build_backend(config, options, frame_map)
    if load.percent > 100.0:
        logger.warning("bus_overload", percent=round(load.percent, 1),
                       bitrate_bit_s=hardware.bitrate_bit_s,
                       advice="a real bus cannot carry it; raise bitrate_bit_s in "
                              "hardware.yaml (1 Mbit/s for 1 kHz) or lower the rate")
    mode = "lockstep" if options.lockstep else "realtime"
    if options.announce:
        print(f"backend {options.backend or hardware.backend} ({name}:{channel}), {mode}, "
              f"{config.runtime.rate_hz:g} Hz, case {options.case}, controller "
              f"{options.controller}, gains {config.gains.name}; bus load "
              f"{load.percent:.1f} % of {hardware.bitrate_bit_s / 1e3:g} kbit/s "
              f"({load.bits_per_cycle} bits per cycle)", file=sys.stderr, flush=True)
    monitor = SafetyMonitor(safety_cfg, period, backend.heartbeat_names,
                            warn=lambda kind, **v: logger.warning("warning", kind=kind, **v))
    tel = np.full((capacity, len(TEL_COLUMNS)), np.nan)
    states = np.zeros((capacity, len(SAFETY_COLUMNS)))
    timing = TimingLog(capacity)
    commands = hal.Commands()
    recorder = None
    progress = Progress(options.progress, math.inf if until_stopped else n * period)
    loop_cfg = config.runtime.loop
    scheduler = FixedRateScheduler(period, spin_s=loop_cfg.spin_s,
                                   max_consecutive_overruns=loop_cfg.max_consecutive_overruns,
                                   log=_overrun_warning)
    rt_settings = RtSettings(fifo_priority=loop_cfg.fifo_priority,
                             cpus=tuple(loop_cfg.cpu_affinity),
                             lock_memory=loop_cfg.lock_memory, freeze_gc=loop_cfg.freeze_gc)
    rows = 0
    startup_s = float("nan")
    held = 0
    sync_max = 0.0
    clock = time.monotonic
    thread_time = time.thread_time
    ring = writer = None
    stop = options.stop
    reset = options.reset
    n_tel = len(TEL_COLUMNS)
    n_safety = n_tel + len(SAFETY_COLUMNS)  # where the timing columns start on disk
    disk_row = np.zeros(n_tel + len(SAFETY_COLUMNS) + len(TIMING_COLUMNS))
    safe_v = float(backend.safe_commands()[0]), float(backend.safe_commands()[1])
    command_v = safe_v  # the valve command in force
    state = CONFIGURED
    configured_at = 0  # cycle the runtime entered CONFIGURED
    k_active = 0  # cycle of the last activation: the trajectory starts there
    stats = backend.stats
    heartbeat_cycle = backend.heartbeat_cycle
    start_m = reference_m(traj, 0.0)  # where the trajectory starts, at each activation

    notifier = Notifier()
    watchdog_on = notifier.watchdog_interval_s > 0
    ready_sent = False

    def enter(new_state: int, k: int, **why: object) -> None:
        nonlocal state, ready_sent
        logger.info("state", **{"from": STATE_NAMES[state]}, to=STATE_NAMES[new_state],
                    cycle=k, time_s=round(k * period, 6), **why)
        state = new_state
        status = STATE_NAMES[new_state] + "".join(f" {k}={v}" for k, v in why.items())
        if new_state == ACTIVE and not ready_sent:
            notifier.ready(status)  # warmed up and every sensor plausible
            ready_sent = True
        elif new_state == STOPPING:
            notifier.stopping(status)
        else:
            notifier.status(status)

    def fault(k: int) -> int:
        logger.error("fault", **monitor.fault)
        enter(FAULT, k, cause=monitor.fault["cause"])
        return SEND_ERROR  # backend.error(): the safe command goes out in this cycle

    try:
        if options.run_dir:
            from ehs_rt.telemetry import TelemetryRing, TelemetryWriter

            run_dir = Path(options.run_dir)
            run_dir.mkdir(parents=True, exist_ok=True)
            ring = TelemetryRing(TEL_COLUMNS + SAFETY_COLUMNS + TIMING_COLUMNS)
            writer = TelemetryWriter(ring, run_dir / TELEMETRY_FILE, meta={
                "case": options.case, "controller": options.controller,
                "gains": config.gains.name, "period_s": period, "lockstep": options.lockstep,
                "states": list(STATE_NAMES), "causes": list(CAUSE_NAMES)})
        for line in apply_rt_settings(rt_settings):
            logger.info("rt_setup", step=line)
        if options.record_path:
            recorder = Recorder(name, channel, options.record_path)
        # The heap is prepared (collect, freeze) before the bus is configured: the collection
        # takes tens of ms, which between configure's safe command and the first cycle would
        # let the amplifiers' communication timeout expire at every start.
        with FrozenGc(loop_cfg.freeze_gc):
            backend.configure()
            logger.info("state", to=STATE_NAMES[CONFIGURED], backend=options.backend or
                        hardware.backend, channel=channel, mode=mode,
                        rate_hz=config.runtime.rate_hz, case=options.case,
                        controller=options.controller, gains=config.gains.name,
                        on_fault=safety_cfg.on_fault, bus_load_percent=round(load.percent, 1))
            scheduler.start()
            k_prev = -1
            last_wake = float("nan")
            first_wake = None
            while scheduler.cycle < n:
                k = scheduler.cycle
                wake = clock() if options.lockstep else scheduler.wait()
                if watchdog_on:
                    notifier.watchdog(wake)  # only while cycles run: a stalled loop is killed
                if first_wake is None:
                    first_wake = wake
                    startup_s = process_age_s()
                plant_before = backend.peer_time_s
                plant_cpu_before = backend.peer_cpu_s
                cpu_wake = thread_time()
                latency = float("nan") if options.lockstep else wake - scheduler.deadline(k)
                t = k * period
                if reset is not None and reset.is_set():
                    reset.clear()
                    if state == FAULT:
                        cleared = monitor.faults[-1]["cause"]
                        monitor.reset()
                        backend.recover()
                        controller.reset()
                        configured_at = k
                        enter(CONFIGURED, k, reset=cleared)
                    else:  # nothing latched: a reset must not be kept for a later fault
                        logger.info("reset_ignored", cycle=k, state=STATE_NAMES[state])
                m = backend.read(k, t)
                t_read = clock()
                plant_read = backend.peer_time_s - plant_before
                index = rows % capacity
                rows += 1
                row = tel[index]
                send = SEND_SAFE
                if state == CONFIGURED:
                    problems = monitor.implausible(m, start_m)
                    if not problems:
                        backend.activate()
                        monitor.arm(k, stats)
                        k_active = k
                        k_prev = -1
                        enter(ACTIVE, k)
                    elif k - configured_at >= monitor.activation_timeout_cycles:
                        monitor.trip(k, "activation_timeout", implausible=problems)
                        send = fault(k)
                if state == ACTIVE:
                    code = monitor.check_inputs(k, m, command_v, heartbeat_cycle, stats)
                    if code == 0:
                        dt = period * (k - k_prev) if k_prev >= 0 else period
                        sync = loop_control(controller.params, controller.state, m.values,
                                            traj, t, (k - k_active) * period, dt,
                                            controller.output, commands.valve_v, tel, index,
                                            MEAS_COLUMNS)
                        u1, u2 = commands.valve_v.tolist()
                        # One conversion to Python floats: cheaper math than numpy scalars.
                        reference, y1, y2 = row[REFERENCE_AND_POSITIONS].tolist()
                        code = monitor.check_outputs(k, reference, y1, y2, u1, u2)
                        if code == 0:
                            send = SEND_CONTROL
                            command_v = (u1, u2)
                            if sync > sync_max:
                                sync_max = sync
                            k_prev = k
                    elif code == HOLD:
                        # Hold: no controller step and no valve frame this cycle, so nothing
                        # is computed from a value that did not arrive; the amplifiers keep
                        # their last set-point (and fail safe themselves if this goes on).
                        held += 1
                        send = SEND_NOTHING
                        row[0] = t
                        row[1] = reference_m(traj, (k - k_active) * period)
                        row[MEAS_COLUMNS] = m.values  # what did arrive (NaN: did not)
                    if code > 0:
                        send = fault(k)
                if state != ACTIVE:  # the safe command, every cycle: held until reset
                    row[0] = t
                    row[MEAS_COLUMNS] = m.values  # the sensors are still read and recorded
                    row[COMMAND1] = safe_v[0]
                    row[COMMAND2] = safe_v[1]
                    command_v = safe_v
                t_control = clock()
                if send == SEND_CONTROL:
                    backend.write(commands)
                elif send == SEND_SAFE:
                    backend.write_safe()
                elif send == SEND_ERROR:
                    backend.error()
                t_end = clock()
                # One assignment of a tuple: a single call into numpy instead of two.
                states[index] = (state, monitor.fault["code"] if monitor.fault is not None else 0)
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
                    disk_row[:n_tel] = row
                    disk_row[n_tel:n_safety] = states[index]
                    disk_row[n_safety:] = timing.last()
                    ring.push(disk_row)
                progress.update(t, sync_max)
                if stop is not None and stop.is_set():
                    break
                if state == FAULT and safety_cfg.on_fault == "exit":
                    break
                if options.lockstep:
                    scheduler.cycle += 1
                else:
                    try:
                        scheduler.finish(t_end, work_s=work)
                    except OverrunFault as exc:
                        if state != FAULT:
                            monitor.trip(k, "loop_overruns", consecutive=exc.consecutive,
                                         work_ms=round(exc.work_s * 1e3, 3))
                            fault(k)
                            backend.error()
                        if safety_cfg.on_fault == "exit":
                            break
        progress.update(max(rows - 1, 0) * period, sync_max, force=True)
    except BaseException as exc:
        # Whatever broke, the valves get the safe command before the process goes on or ends.
        backend.error()
        if not isinstance(exc, (KeyboardInterrupt, SystemExit, hal.HardwareError)):
            monitor.trip(max(rows - 1, 0), "internal_error", error=repr(exc))
            logger.error("fault", **monitor.faults[-1], exc_info=True)
        raise
    finally:
        progress.done()
        if state != FAULT:
            enter(STOPPING, max(rows - 1, 0))
        else:
            notifier.stopping(f"fault {monitor.fault['cause'] if monitor.fault else ''}")
        notifier.close()
        backend.deactivate()
        if writer is not None:
            writer.close()
            if ring.dropped:
                logger.warning("telemetry_dropped", rows=ring.dropped,
                               reason="the writer fell a whole ring behind")
        if recorder is not None:
            recorder.close()
        backend.shutdown()
        if sim_node is not None:
            sim_node.bus.shutdown()
    result = SimResult(case=options.case, controller=options.controller,
                       gains=config.gains.name, period_s=period,
                       telemetry=_in_order(tel, rows))
    timing_summary = timing.summary(scheduler.overruns, scheduler.overruns_own_work,
                                    scheduler.missed_cycles)
    timing_summary["startup_to_first_cycle_s"] = round(startup_s, 3)
    timing_summary["peak_rss_mb"] = round(peak_rss_mb(), 1)
    return RunResult(result=result, cycles=rows, stats=backend.stats,
                     bus_load_percent=load.percent, faults=list(monitor.faults),
                     held_cycles=held, timing=timing_summary, timing_log=timing,
                     states=_in_order(states, rows), final_state=STATE_NAMES[state],
                     bus_events=list(backend.faults()), warnings=monitor.warnings,
                     sim_node=(dict(sim_node.stats.as_dict(),
                                    valve_input_v=sim_node.valve_input_v.tolist())
                               if sim_node is not None else None))


def _in_order(ring: np.ndarray, rows: int) -> np.ndarray:
    """The rows written so far, oldest first (a ring that wrapped keeps its last rows)."""
    if rows <= ring.shape[0]:
        return ring[:rows]
    return np.roll(ring, -(rows % ring.shape[0]), axis=0)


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


def _overrun_warning(message: str, **values: object) -> None:
    log.get().warning("overrun", message=message, **values)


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
