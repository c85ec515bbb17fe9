"""``ehs-rt run``: config -> backend -> ControlCycle -> scheduler -> telemetry.

:func:`run` composes the parts inside one ExitStack, so that whatever ends the run (its
duration, SIGTERM / SIGINT, a fault with ``on_fault: exit``, an exception), the valves get
the safe command and every file is closed, in that order. The cycle itself, its states and
their transitions are :mod:`ehs_rt.runtime.cycle`. In lockstep mode the cycles follow each
other as fast as the simulated plant answers; otherwise each starts at its absolute
deadline start + k T on the monotonic clock.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import resource
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

import ehs_rt
from ehs_rt import ehst, hal, log
from ehs_rt import record as rec
from ehs_rt.config import cylinder2_share
from ehs_rt.config.schema import Config, ConfigError, SafetyConfig, plain
from ehs_rt.control import setpoint
from ehs_rt.control.controllers import Controller
from ehs_rt.control_socket import ControlServer, ControlSocketError, Mailbox
from ehs_rt.drivers import backend_class
from ehs_rt.drivers.busload import bus_load
from ehs_rt.drivers.recorder import Recorder
from ehs_rt.loop.rt import FrozenGc, RtSettings, apply_rt_settings
from ehs_rt.loop.scheduler import FixedRateScheduler, OverrunFault
from ehs_rt.loop.stats import TIMING_COLUMNS, TimingLog
from ehs_rt.metrics import SyncTracking
from ehs_rt.notify import Notifier
from ehs_rt.progress import Progress
from ehs_rt.runtime import commands
from ehs_rt.runtime.commands import Commander
from ehs_rt.runtime.cycle import (
    ACTIVE,
    CONFIGURED,
    FAULT,
    STATE_NAMES,
    STOPPING,
    ControlCycle,
    CycleRows,
    RuntimeState,
)
from ehs_rt.runtime.preflight import preflight_problems
from ehs_rt.safety import CAUSE_NAMES, SafetyMonitor
from ehs_rt.storage import StorageCaps, new_run_dir
from ehs_rt.telemetry import TelemetryRing, TelemetryWriter, describe_error

__all__ = ["ACTIVE", "CONFIGURED", "FAULT", "STATE_NAMES", "STOPPING", "AtCycle", "OutputError",
           "Recorder", "RunOptions", "RunResult", "RuntimeState", "run", "write_metrics"]

EXIT_OK = 0
EXIT_USAGE = 2  # bad config or arguments, hardware that cannot be opened
EXIT_FAULT = 3  # the run ended in the fault state
EXIT_INTERNAL = 4  # an unhandled exception (the safe command was sent first)
UNTIL_STOPPED_CYCLES = 2**62  # duration 0: cycle until stopped (SIGTERM, SIGINT)
MEMORY_WINDOW_S = 300.0  # a longer run (or an endless one) keeps its last 300 s in memory
TELEMETRY_FILE = ehst.TELEMETRY_FILE  # read with ehs_rt.ehst.read_parts (all its parts)


class OutputError(ValueError):
    """A file the run writes (--run-dir's telemetry, --record) cannot be opened at start: a
    refusal naming the path (exit 2), not an internal error."""


class Flag:
    """A request for RunOptions.stop or .reset that a signal handler may set: one plain
    attribute, no lock. threading.Event.set takes a lock; a handler that interrupts the
    thread holding it (the loop in Event.clear) waits on it, the next signal of a storm runs
    the handler again inside that wait, and so on until RecursionError (a SIGUSR1 every
    5 ms ended 2 of 10 runs as internal errors)."""

    __slots__ = ("_set",)

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def clear(self) -> None:
        self._set = False

    def is_set(self) -> bool:
        return self._set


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
    # A case of cases.yaml: the set-point is that case, whatever runtime.yaml's
    # setpoint.source says; None: setpoint.source (resolve_source).
    case: str | None = None
    controller: str = "pid_rise"
    backend: str | None = None  # default: config/hardware.yaml
    channel: str | None = None
    lockstep: bool = False
    duration_s: float | None = None
    record_path: str | None = None
    progress: bool = True
    announce: bool = True  # the one-line summary of the setup on stderr
    run_dir: str | None = None  # telemetry.ehst (ehs_rt.telemetry) goes here
    # A state directory: the run's directory is made in it, named by the start time (and
    # INVOCATION_ID under systemd; ehs_rt.storage), a relative record_path goes into it, and
    # storage.max_total_bytes caps it. run_dir is then ignored.
    runs_dir: str | None = None
    # Anything with is_set() and clear(): a Flag from a signal handler, a threading.Event
    # from another thread, an AtCycle in a test.
    stop: Flag | threading.Event | AtCycle | None = None  # set: end the run cleanly
    reset: Flag | threading.Event | AtCycle | None = None  # set: reset a latched fault
    on_fault: str | None = None  # hold | exit (default: safety.yaml)
    inject: tuple[str, ...] = ()  # faults for the in-process plant, KIND:TARGET@TIME[:ARGS]
    # The operator's control socket (ehs-rt ctl; ehs_rt/control_socket.py), and the
    # group that may use it (None: the process's own).
    control_socket: str | None = None
    control_group: str | None = None
    command: tuple[str, ...] = ()  # the command line that started the run, for its record
    # Called as program(cycle, k) at each cycle boundary, where an operator's command is
    # applied: a scripted sequence of controller parameters and set-point sources (ehs-rt
    # commission's steps), deterministic in lockstep. None: nothing.
    program: Callable[[ControlCycle, int], None] | None = None


@dataclass
class RunResult:
    result: rec.RunRecord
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
    # The whole run's figures, folded while it ran (``result`` keeps the last MEMORY_WINDOW_S
    # of a longer run), over runtime.yaml's windows.
    sync_tracking: SyncTracking | None = None
    telemetry_lost: int = 0  # rows of the run directory's telemetry that are not in its file
    recording_lost: int = 0  # frames that are not in the --record file
    run_dir: str | None = None  # where the telemetry went (made in runs_dir: its new name)
    record_path: str | None = None  # where the recording went
    storage: dict = field(default_factory=dict)  # rotations, frames written, deletions

    def metrics(self, windows_s: tuple[tuple[float, float], ...]) -> dict:
        if self.sync_tracking is None or tuple(windows_s) != self.sync_tracking.windows_s:
            raise ValueError(f"the run's figures were folded over the windows "
                             f"{self.sync_tracking and self.sync_tracking.windows_s}, "
                             f"not {windows_s} (runtime.yaml's windows_s)")
        out = self.sync_tracking.result()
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
            "telemetry_lost": self.telemetry_lost,
            "recording_lost": self.recording_lost,
            "run_dir": self.run_dir,
            "record_path": self.record_path,
            "storage": self.storage,
            "bus_events": self.bus_events[:100],
        })
        return out


@dataclass
class _Plan:
    """What a run will do, checked before anything opens."""

    safety: SafetyConfig
    cycles: int
    capacity: int  # telemetry rows kept in memory
    until_stopped: bool
    source: setpoint.Source
    cylinder2_share: float  # force_adjust's share as it runs: auto resolved on this plant


# What setpoint.source auto is on the virtual backend, whose plant is simulated in this
# process: the paper's sine (the quick start). Every other backend may reach a rig: hold.
AUTO_CASE = "sine"


def resolve_source(config: Config, options: RunOptions) -> str:
    """The set-point source of a run: ``case:NAME`` of ``options.case`` when it names one,
    else runtime.yaml's ``setpoint.source``, whose ``auto`` is ``case:sine`` on the virtual
    backend and ``hold`` on any other (nothing moves a rig unless motion is asked for)."""
    if options.case is not None:
        return f"case:{options.case}"
    source = config.runtime.setpoint.source
    if source == "auto":
        backend = options.backend or config.hardware.backend
        return f"case:{AUTO_CASE}" if backend == "virtual" else "hold"
    return source


def _plan(config: Config, options: RunOptions) -> _Plan:
    if options.case is not None and options.case not in config.cases:
        raise ValueError(f"unknown case {options.case!r}; known: {', '.join(config.cases)}")
    safety_cfg = config.safety
    if options.on_fault is not None:
        safety_cfg = replace(safety_cfg, on_fault=options.on_fault)
    source = setpoint.build_source(
        resolve_source(config, options), config.runtime.setpoint, config.cases,
        (safety_cfg.soft_stroke_min_m, safety_cfg.soft_stroke_max_m), config.period_s)
    duration_s = source.duration_s if options.duration_s is None else options.duration_s
    if not (duration_s >= 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration must be a number of seconds >= 0 (0: until stopped), "
                         f"got {duration_s!r}")
    problems = preflight_problems(config, options.backend, options.inject, duration_s)
    if problems:
        raise ConfigError(problems)
    until_stopped = duration_s == 0
    n = UNTIL_STOPPED_CYCLES if until_stopped else rec.n_periods(duration_s, config.period_s)
    # Rows kept in memory: the whole run, or the last MEMORY_WINDOW_S of a longer or endless
    # one (a ring; the run directory's telemetry file has every cycle, and the figures of the
    # whole run are folded as it goes).
    capacity = min(n, rec.n_periods(MEMORY_WINDOW_S, config.period_s))
    share = cylinder2_share(config.gains.force_adjust, config.plant.cylinders)
    return _Plan(safety_cfg, n, capacity, until_stopped, source, share)


def build_backend(config: Config, options: RunOptions) -> hal.HardwareInterface:
    """The backend named by --backend or hardware.yaml, on its channel."""
    name = options.backend or config.hardware.backend
    return backend_class(name).from_config(
        config, name, options.channel or config.hardware.channel, lockstep=options.lockstep,
        inject=tuple(options.inject))


def _build_cycle(config: Config, options: RunOptions, plan: _Plan) -> ControlCycle:
    """Controller, kernels warmed, backend and safety monitor: the cycle, ready to step."""
    logger = log.get()
    controller = Controller(options.controller, config.gains, config.plant.cylinders)
    controller.warm_up()
    backend = build_backend(config, options)
    monitor = SafetyMonitor(plan.safety, config.period_s, backend.heartbeat_names,
                            warn=lambda kind, **v: logger.warning("warning", kind=kind, **v))
    cycle = ControlCycle(backend, controller, monitor, plan.source, config.period_s,
                         CycleRows(plan.capacity, windows_s=config.runtime.windows_s),
                         Notifier(), logger)
    cycle.warm_up()
    return cycle


def _announce(config: Config, options: RunOptions, backend: hal.HardwareInterface,
              plan: _Plan) -> float:
    """The setup on stderr (and a warning when a real bus could not carry it); the bus load
    in percent."""
    hardware = config.hardware
    load = bus_load(backend.frame_map, config.runtime.rate_hz, hardware.bitrate_bit_s)
    if load.percent > 100.0:
        log.get().warning("bus_overload", percent=round(load.percent, 1),
                          bitrate_bit_s=hardware.bitrate_bit_s,
                          advice="a real bus cannot carry it; raise bitrate_bit_s in "
                                 "hardware.yaml (1 Mbit/s for 1 kHz) or lower the rate")
    if options.announce:
        mode = "lockstep" if options.lockstep else "realtime"
        log.write_text(sys.stderr,
                       f"backend {options.backend or hardware.backend} "
                       f"({backend.interface}:{backend.channel}), {mode}, "
                       f"{config.runtime.rate_hz:g} Hz, {_source_text(plan.source)}, controller "
                       f"{options.controller}, gains {config.gains.name}"
                       f"{_share_text(config, plan)}; bus load {load.percent:.1f} % of "
                       f"{hardware.bitrate_bit_s / 1e3:g} kbit/s "
                       f"({load.bits_per_cycle} bits per cycle)\n")
    return load.percent


def _share_text(config: Config, plan: _Plan) -> str:
    """The share ``cylinder2_share: auto`` resolved to on this plant ("" for a number)."""
    if config.gains.force_adjust.cylinder2_share != "auto":
        return ""
    return f" (cylinder2_share auto: {plan.cylinder2_share:.3f})"


@dataclass
class _Recordings:
    """What the run writes beside the bus; their losses (warned by themselves) are counted
    in the metrics and, with ``telemetry_required``, are a fault."""

    writer: TelemetryWriter | None = None
    recorder: Recorder | None = None
    caps: StorageCaps | None = None

    def storage(self) -> dict:
        """The files' rotations, the frames recorded and what the caps deleted."""
        out: dict = {}
        if self.writer is not None:
            out["telemetry_parts"] = self.writer.part + 1
            out["telemetry_rows"] = self.writer.rows_written
            out["telemetry_rotations"] = list(self.writer.rotations)
        if self.recorder is not None:
            out["recording_parts"] = len(self.recorder.rotations) + 1
            out["recording_frames"] = self.recorder.frames_written
            out["recording_rotations"] = list(self.recorder.rotations)
        if self.caps is not None:
            out["deleted"] = list(self.caps.deleted)
        return out

    def lost(self) -> tuple[int, int]:
        """(telemetry rows, recorded frames) lost so far."""
        return (self.writer.lost_rows if self.writer is not None else 0,
                self.recorder.lost_frames if self.recorder is not None else 0)

    def cause(self) -> str | None:
        for loss in (w.loss for w in (self.writer, self.recorder) if w is not None):
            if loss.cause is not None:
                return loss.cause
        return None


def _source_text(source: setpoint.Source) -> str:
    """How the setup line names the set-point: ``case sine``, ``set-point hold``, ..."""
    if source.sp[setpoint.SP_KIND] == setpoint.SOURCE_FUNCTION:
        return f"case {source.label}"
    return f"set-point {source.label}"


def provenance(config: Config, options: RunOptions) -> dict:
    """What a run's telemetry file records of where, when and how it ran, so that the file
    alone lines it up with its CAN recording and reproduces it: the wall clock (UTC) when
    the file is opened, just before the first cycle; host, ehs-rt version, command line, the
    recording's file name, and the options that are not config (the config is recorded
    whole beside this)."""
    now_s = time.time()
    return {
        "start_utc": datetime.datetime.fromtimestamp(now_s, datetime.UTC).isoformat(
            timespec="microseconds"),
        "start_unix_s": now_s,
        "host": socket.gethostname(),
        "ehs_rt_version": ehs_rt.__version__,
        "python": sys.version.split()[0],
        "pid": os.getpid(),
        "command": list(options.command),
        "config_dir": config.directory,
        "overrides": list(config.overrides),
        "record_file": options.record_path,
        "backend": options.backend or config.hardware.backend,
        "channel": options.channel or config.hardware.channel,
        "duration_s": options.duration_s,
        "on_fault": options.on_fault or (config.safety.on_fault if config.safety else None),
        "inject": list(options.inject),
    }


def _place_run(config: Config, options: RunOptions) -> tuple[RunOptions, StorageCaps | None]:
    """Where the run's files go: with ``runs_dir``, a new run directory in it (named by the
    start, and systemd's INVOCATION_ID when set) that a relative ``record_path`` goes into;
    and the storage caps of the run directory (None without one)."""
    storage = config.runtime.storage
    if options.runs_dir:
        try:
            run_dir = new_run_dir(options.runs_dir, time.time(),
                                  os.environ.get("INVOCATION_ID") or None)
        except OSError as exc:
            raise OutputError(f"--runs-dir {options.runs_dir}: cannot make a run directory: "
                              f"{describe_error(exc)}") from exc
        record = options.record_path
        if record and not Path(record).is_absolute():
            record = str(run_dir / record)
        options = replace(options, run_dir=str(run_dir), record_path=record)
        log.get().info("run_dir", path=str(run_dir), state_dir=options.runs_dir)
    if not options.run_dir:
        return options, None
    return options, StorageCaps(options.run_dir, int(storage.max_run_bytes), options.runs_dir,
                                int(storage.max_total_bytes))


def _open_run_dir(stack: contextlib.ExitStack, config: Config, options: RunOptions,
                  plan: _Plan, caps: StorageCaps | None = None) -> TelemetryWriter | None:
    """The run directory's telemetry file, closed (and its losses told) by ``stack``; it
    rotates as runtime.yaml's storage says, within ``caps``."""
    if not options.run_dir:
        return None
    run_dir = Path(options.run_dir)
    storage = config.runtime.storage
    ring = TelemetryRing(rec.TEL_COLUMNS + rec.SAFETY_COLUMNS + TIMING_COLUMNS)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        writer = TelemetryWriter(ring, run_dir / TELEMETRY_FILE, caps=caps,
                                 rotate_bytes=int(storage.telemetry_rotate_bytes),
                                 rotate_s=storage.telemetry_rotate_s, meta={
            "case": plan.source.label, "controller": options.controller,
            "gains": config.gains.name, "period_s": config.period_s,
            "lockstep": options.lockstep, "states": list(STATE_NAMES),
            "causes": list(CAUSE_NAMES), "run": provenance(config, options),
            "config": plain(config),
            # config holds what the file says ("auto" too); this is the share that ran.
            "cylinder2_share": plan.cylinder2_share})
    except OSError as exc:  # a full disk already, a file where the directory should be
        raise OutputError(f"--run-dir {run_dir}: cannot write {run_dir / TELEMETRY_FILE}: "
                          f"{describe_error(exc)}") from exc
    stack.callback(writer.close)
    return writer


def _open_telemetry(stack: contextlib.ExitStack, config: Config, options: RunOptions,
                    plan: _Plan, recordings: _Recordings) -> RunOptions:
    """The run directory (made in runs_dir), its telemetry file and the storage caps, the
    older runs over the state directory's cap deleted; the options with the run's paths."""
    options, caps = _place_run(config, options)
    recordings.caps = caps
    recordings.writer = _open_run_dir(stack, config, options, plan, caps)
    if caps is not None:
        caps.enforce("start")
    return options


def _open_recorder(stack: contextlib.ExitStack, config: Config, options: RunOptions,
                   backend: hal.HardwareInterface, recordings: _Recordings) -> None:
    """The --record recording (rotating as runtime.yaml's storage says), closed by
    ``stack``."""
    if not options.record_path:
        return
    storage = config.runtime.storage
    try:
        recordings.recorder = Recorder(backend.interface, backend.channel, options.record_path,
                                       caps=recordings.caps,
                                       rotate_bytes=int(storage.recording_rotate_bytes),
                                       rotate_s=storage.recording_rotate_s)
    except (OSError, ValueError) as exc:  # ValueError: a format python-can cannot rotate
        error = describe_error(exc) if isinstance(exc, OSError) else str(exc)
        raise OutputError(f"--record {options.record_path}: cannot write: {error}") from exc
    stack.callback(recordings.recorder.close)


def run(config: Config, options: RunOptions) -> RunResult:
    """The controller over the backend until the duration ends, a stop is asked for, or a
    fault ends it (``on_fault: exit``)."""
    plan = _plan(config, options)
    loop_cfg = config.runtime.loop
    scheduler = FixedRateScheduler(config.period_s, spin_s=loop_cfg.spin_s,
                                   max_consecutive_overruns=loop_cfg.max_consecutive_overruns,
                                   log=_overrun_warning)
    recordings = _Recordings()
    # The teardown, last step first. ExitStack runs every step even when one raises, so
    # each is guarded by the next; the safe command goes first, before anything is logged.
    with contextlib.ExitStack() as stack:
        cycle = _build_cycle(config, options, plan)
        backend = cycle.backend
        stack.callback(backend.shutdown)  # the bus closes after every file
        files = stack.enter_context(contextlib.ExitStack())  # recording, telemetry
        stack.callback(cycle.notifier.close)
        stack.callback(lambda: cycle.stop(max(cycle.rows.count - 1, 0)))
        progress = stack.enter_context(contextlib.closing(Progress(
            math.inf if plan.until_stopped else plan.cycles * config.period_s, "run", "s",
            stream=log.QueuedText(sys.stderr), enabled=options.progress, interval_s=0.25,
            note=lambda: f"max |y1 - y2| so far {cycle.sync_peak_m[0]:.3e} m")))
        stack.callback(backend.deactivate)  # the safe command, first of all
        try:
            load_percent = _announce(config, options, backend, plan)
            options = _open_telemetry(files, config, options, plan, recordings)
            cycle.rows.ring = recordings.writer.ring if recordings.writer else None
            for line in apply_rt_settings(RtSettings(
                    fifo_priority=loop_cfg.fifo_priority, cpus=tuple(loop_cfg.cpu_affinity),
                    lock_memory=loop_cfg.lock_memory, freeze_gc=loop_cfg.freeze_gc)):
                log.get().info("rt_setup", step=line)
            mailbox = _open_control_socket(files, cycle, config, options, plan)
            _open_recorder(files, config, options, backend, recordings)
            # The heap is prepared (collect, freeze) before the bus is configured: the
            # collection takes tens of ms, which between configure's safe command and the
            # first cycle would let the amplifiers' communication timeout expire.
            with FrozenGc(loop_cfg.freeze_gc):
                _configure(cycle, config, options, plan, load_percent)
                startup_s = _cycles(cycle, scheduler, plan, options, progress, recordings,
                                    mailbox)
        except BaseException as exc:
            # Whatever broke, the valves get the safe command before the process goes on.
            backend.error()
            if not isinstance(exc, (KeyboardInterrupt, SystemExit, hal.HardwareError,
                                    OutputError)):
                cycle.monitor.trip(max(cycle.rows.count - 1, 0), "internal_error",
                                   error=repr(exc))
                log.get().error("fault", **cycle.monitor.faults[-1], exc_info=True)
            raise
    return _result(config, options, cycle, scheduler, startup_s, load_percent, recordings,
                   plan)


def _configure(cycle: ControlCycle, config: Config, options: RunOptions, plan: _Plan,
               load_percent: float) -> None:
    cycle.backend.configure()
    log.get().info("state", to=STATE_NAMES[CONFIGURED],
                   backend=options.backend or config.hardware.backend,
                   channel=cycle.backend.channel,
                   mode="lockstep" if options.lockstep else "realtime",
                   rate_hz=config.runtime.rate_hz, case=plan.source.label,
                   controller=options.controller, gains=config.gains.name,
                   cylinder2_share=round(plan.cylinder2_share, 6),
                   on_fault=plan.safety.on_fault, bus_load_percent=round(load_percent, 1))


def _open_control_socket(stack: contextlib.ExitStack, cycle: ControlCycle, config: Config,
                         options: RunOptions, plan: _Plan) -> Mailbox:
    """The operator's requests, from the control socket if the run has one (closed by
    ``stack``); an empty mailbox otherwise."""
    mailbox = Mailbox()
    if options.control_socket:
        stroke_m = (plan.safety.soft_stroke_min_m, plan.safety.soft_stroke_max_m)
        commander = Commander(cycle, config, options.controller, stroke_m)
        try:
            server = ControlServer(options.control_socket, mailbox, options.control_group,
                                   prepare=commander.prepare)
        except ControlSocketError as exc:
            raise OutputError(f"--control-socket: {exc}") from exc
        stack.callback(server.close)
        log.get().info("control_socket", path=str(server.path),
                       group=options.control_group)
    return mailbox


def _cycles(cycle: ControlCycle, scheduler: FixedRateScheduler, plan: _Plan,
            options: RunOptions, progress: Progress, recordings: _Recordings,
            mailbox: Mailbox) -> float:
    """The loop: wait for the deadline, reset if asked, one cycle, until the end. Returns
    the process's age at the first cycle (s)."""
    clock, notifier, period, rows = cycle.clock, cycle.notifier, cycle.period_s, cycle.rows
    watch_losses = plan.safety.telemetry_required and (
        recordings.writer is not None or recordings.recorder is not None)
    lost_seen = (0, 0)
    stop, reset, lockstep = options.stop, options.reset, options.lockstep
    program = options.program
    exit_on_fault = plan.safety.on_fault == "exit"
    watchdog_on = notifier.watchdog_interval_s > 0
    last_wake = startup_s = float("nan")
    scheduler.start(end_cycle=plan.cycles)
    while scheduler.cycle < plan.cycles:
        k = scheduler.cycle
        wake = clock() if lockstep else scheduler.wait()
        if watchdog_on:
            notifier.watchdog(wake)  # only while cycles run: a stalled loop is killed
        if k == 0:
            startup_s = process_age_s()
        if reset is not None and reset.is_set():
            reset.clear()
            cycle.reset(k)
        if mailbox:  # an operator's command, at the cycle boundary (one a cycle)
            commands.apply(cycle, k, mailbox.take())
        if program is not None:
            program(cycle, k)
        latency = float("nan") if lockstep else wake - scheduler.deadline(k)
        t_end = cycle.step(k, wake, latency, last_wake)
        last_wake = wake
        if rows.count - rows.folded >= rows.fold_rows:
            rows.fold()
        if watch_losses and (lost := recordings.lost()) != lost_seen:
            # Each new loss trips again after a reset: a disk still full stays a fault.
            lost_seen = lost
            cycle.telemetry_lost(k, rows_lost=lost[0], frames_lost=lost[1],
                                 error=recordings.cause())
        progress.update(k * period)
        if ((stop is not None and stop.is_set()) or cycle.stop_requested
                or (cycle.state == FAULT and exit_on_fault)):
            break
        if lockstep:
            scheduler.cycle += 1
            continue
        try:
            scheduler.finish(t_end, work_s=cycle.work_s)
        except OverrunFault as exc:
            cycle.overrun(k, exc.consecutive, exc.work_s)
            if exit_on_fault:
                break
    progress.update(cycle.rows.count * period, force=True)
    return startup_s


def _result(config: Config, options: RunOptions, cycle: ControlCycle,
            scheduler: FixedRateScheduler, startup_s: float, load_percent: float,
            recordings: _Recordings, plan: _Plan) -> RunResult:
    rows, backend, monitor = cycle.rows, cycle.backend, cycle.monitor
    rows.fold()
    telemetry_lost, recording_lost = recordings.lost()  # the files are closed: final counts
    if (plan.safety.telemetry_required and (telemetry_lost or recording_lost)
            and cycle.state != FAULT):
        # Lost in the last pass, at close (the valves have had their safe command): the run
        # still ends in the fault, so that its status says the required record is incomplete.
        monitor.trip(max(rows.count - 1, 0), "telemetry_lost", rows_lost=telemetry_lost,
                     frames_lost=recording_lost, error=recordings.cause(), at="close")
        log.get().error("fault", **monitor.fault)
        cycle.state = FAULT
    record = rec.RunRecord(case=plan.source.label, controller=options.controller,
                           gains=config.gains.name, period_s=config.period_s,
                           telemetry=rows.in_order(rows.tel))
    timing = rows.timing.summary(scheduler.overruns, scheduler.overruns_own_work,
                                 scheduler.missed_cycles)
    timing["startup_to_first_cycle_s"] = round(startup_s, 3)
    timing["peak_rss_mb"] = round(peak_rss_mb(), 1)
    peer_stats = getattr(backend, "peer_stats", None)
    return RunResult(result=record, cycles=rows.count, stats=backend.stats,
                     bus_load_percent=load_percent, faults=list(monitor.faults),
                     held_cycles=cycle.held, timing=timing, timing_log=rows.timing,
                     states=rows.in_order(rows.states), final_state=STATE_NAMES[cycle.state],
                     bus_events=list(backend.faults()), warnings=monitor.warnings,
                     sim_node=peer_stats() if peer_stats is not None else None,
                     sync_tracking=rows.metrics, telemetry_lost=telemetry_lost,
                     recording_lost=recording_lost, run_dir=options.run_dir,
                     record_path=options.record_path, storage=recordings.storage())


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
    Path(path).write_text(json.dumps(_json_safe(metrics), indent=2, allow_nan=False) + "\n")
