"""``ehs-rt run``: the controller over the CAN bus (virtual: with the simulated plant in this
process); SIGTERM / SIGINT stop it safely, SIGUSR1 resets a latched fault."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from ehs_rt import log, runtime
from ehs_rt.apps.options import (
    add_config_args,
    add_inject_arg,
    add_loop_args,
    add_reset_faults_arg,
    config_from_args,
    format_window_table,
    with_loop_flags,
    with_rate,
)
from ehs_rt.config import Config, ConfigError
from ehs_rt.config.schema import MAX_DURATION_S
from ehs_rt.control.controllers import CONTROLLERS
from ehs_rt.drivers import backend_names
from ehs_rt.hal import HardwareError


def format_timing(timing: dict) -> str:
    """The loop's timing of a run (metrics["timing"]): percentiles in µs, overruns, start-up."""
    lines = [f"{'timing / us':>16} {'p50':>9} {'p99':>9} {'p99.9':>9} {'max':>9}"]
    for key, label in (("wake_latency_us", "wake latency"), ("read_us", "SYNC + receive"),
                       ("control_us", "control"), ("write_us", "send"),
                       ("work_us", "work"), ("period_us", "period"),
                       ("plant_us", "sim. plant")):
        t = timing[key]
        lines.append(f"{label:>16} {t['p50']:>9.1f} {t['p99']:>9.1f} {t['p999']:>9.1f} "
                     f"{t['max']:>9.1f}")
    lines.append(f"overruns {timing['overruns']} (own work {timing['overruns_own_work']}), "
                 f"missed cycles {timing['missed_cycles']}; start-up to first cycle "
                 f"{timing['startup_to_first_cycle_s']:.2f} s, peak RSS "
                 f"{timing['peak_rss_mb']:.0f} MB")
    return "\n".join(lines)


# Every signal that ends a process by default takes the stop path: the loop sees it within
# one period, sends the safe command, flushes and exits.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT)
EXIT_OUTPUT_FAILED = 1  # the run ended well, but writing its results failed



def fresh_path(path: Path) -> Path:
    """``path`` unless a regular file is there, else the first free ``stem.N.suffix`` beside
    it (frames.log -> frames.1.log): the suffix chooses the recording's format. A device or
    a pipe (/dev/null, a FIFO) is written as it is."""
    if not path.is_file():
        return path
    n = 1
    while (candidate := path.with_name(f"{path.stem}.{n}{path.suffix}")).exists():
        n += 1
    return candidate


def check_outputs(args: argparse.Namespace) -> None:
    """Every path the run will write, checked before the bus opens: a ValueError naming it
    (exit 2), not an error after the run (or an internal error at its start). A run never
    overwrites a previous one: a run directory that holds telemetry is refused, and an
    existing --record file makes the recording go to a fresh name beside it (a service
    restarted with the same --record keeps the crashed run's frames); ``args.record`` is
    set to that name."""
    duration = args.duration
    if duration is not None and not (math.isfinite(duration) and 0 <= duration
                                     <= MAX_DURATION_S):
        raise ValueError(f"--duration takes 0 (until stopped) or up to {MAX_DURATION_S:g} s "
                         f"(a week), got {duration:g}")
    if args.run_dir is not None and args.runs_dir is not None:
        raise ValueError(f"--run-dir {args.run_dir} and --runs-dir {args.runs_dir}: give one "
                         "(--runs-dir makes the run's directory in DIR)")
    # With --runs-dir a relative --record goes into the run's directory, made at start.
    record_in_run_dir = (args.runs_dir is not None and args.record is not None
                         and not Path(args.record).is_absolute())
    if args.record is not None and not record_in_run_dir:
        chosen = fresh_path(Path(args.record))
        if str(chosen) != args.record:
            log.say(f"ehs-rt: --record {args.record} exists (a previous run's frames): "
                    f"recording to {chosen}", log.NOTICE)
            args.record = str(chosen)
    for flag, path in (("--metrics-json", args.metrics_json), ("--out", args.out),
                       ("--record", None if record_in_run_dir else args.record)):
        if path is None:
            continue
        target = Path(path)
        if target.is_dir():
            raise ValueError(f"{flag} {path}: is a directory, expected a file")
        parent = target.parent
        if not parent.is_dir():
            raise ValueError(f"{flag} {path}: the directory {parent} does not exist")
        if not os.access(parent, os.W_OK | os.X_OK) and not (
                target.exists() and os.access(target, os.W_OK)):
            raise ValueError(f"{flag} {path}: cannot write in {parent}")
    for flag, directory in (("--run-dir", args.run_dir), ("--runs-dir", args.runs_dir)):
        if directory is None:
            continue
        # The run creates the directory and its parents; what is already there must allow it.
        existing = Path(directory)
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        if not existing.is_dir():
            raise ValueError(f"{flag} {directory}: {existing} exists and is not a directory")
    if args.run_dir is not None:
        telemetry = Path(args.run_dir) / runtime.TELEMETRY_FILE
        if telemetry.exists() or telemetry.is_symlink():
            raise ValueError(f"--run-dir {args.run_dir}: {telemetry} exists (a previous run's "
                             "telemetry); give each run a directory of its own")


def setpoint_override(args: argparse.Namespace) -> None:
    """``--setpoint SOURCE`` is ``--set runtime.setpoint.source=SOURCE`` (checked, and its
    file read, with the config: exit 2 naming the file and line); a file:PATH given here is
    relative to the current directory (in runtime.yaml: to the config directory)."""
    if args.setpoint is None:
        return
    if args.case is not None:
        raise ValueError(f"--case {args.case} and --setpoint {args.setpoint}: give one "
                         "(--case NAME is --setpoint case:NAME)")
    source = args.setpoint
    if source.startswith("file:"):
        source = "file:" + str(Path(source[len("file:"):]).expanduser().absolute())
    args.overrides = [*(args.overrides or []), f"runtime.setpoint.source={json.dumps(source)}"]


def cmd_run(args: argparse.Namespace) -> int:
    check_outputs(args)
    setpoint_override(args)
    config = with_loop_flags(with_rate(config_from_args(args), args.rate), args)
    # Set from signal handlers: no lock (runtime.Flag says why not threading.Event).
    stop = runtime.Flag()
    reset = runtime.Flag()

    def on_signal(signum: int, _frame: object) -> None:
        # The loop sees it within one period, sends the safe command, flushes, exits.
        stop.set()

    def on_reset(signum: int, _frame: object) -> None:
        reset.set()  # an operator's reset of a latched fault

    previous = {sig: signal.signal(sig, on_signal) for sig in STOP_SIGNALS}
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, on_reset)
    options = runtime.RunOptions(case=args.case, controller=args.controller,
                                 backend=args.backend, channel=args.channel,
                                 lockstep=args.lockstep, duration_s=args.duration,
                                 record_path=args.record,
                                 # On a terminal only: in a pipe, a file or the journal
                                 # the line would be noise (and its redraws \r).
                                 progress=not args.quiet and log.is_tty(sys.stderr),
                                 run_dir=args.run_dir, runs_dir=args.runs_dir,
                                 stop=stop, reset=reset,
                                 on_fault=args.on_fault, inject=tuple(args.inject),
                                 control_socket=args.control_socket,
                                 control_group=args.control_group,
                                 command=tuple(getattr(args, "command_line", sys.argv)))
    try:
        outcome = runtime.run(config, options)
    except (ConfigError, HardwareError, ValueError):
        # Cannot start (e.g. too few RK4 substeps for the virtual backend's plant at this
        # rate): main() prints the problem or the advice, exit 2.
        raise
    except Exception as exc:  # in the loop, the runtime sent the safe command first
        log.say(f"ehs-rt: internal error: {exc!r} (the internal_error log event has the "
                "traceback)", log.ERR)
        return runtime.EXIT_INTERNAL
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    # The status is the run's, fixed before any output: a run that ended in a fault exits 3
    # whatever happens to stdout, the metrics file or the npz afterwards (systemd must not
    # restart a unit whose fault is latched).
    status = runtime.EXIT_FAULT if outcome.final_state == "fault" else runtime.EXIT_OK
    log.drain()  # the run's last log lines before its summary (given up on if a stream is stuck)
    failed = [step for step in _outputs(args, config, outcome, stop.is_set())
              if not _guarded(step)]
    if log.dropped_lines():
        _guarded(lambda: log.say(f"ehs-rt: {log.dropped_lines()} log line(s) could not be "
                                 "written (stdout's reader gone or its disk full)",
                                 log.WARNING))
    if failed and status == runtime.EXIT_OK:
        return EXIT_OUTPUT_FAILED
    return status


def _outputs(args: argparse.Namespace, config: Config, outcome: runtime.RunResult,
             stopped: bool) -> list[Callable[[], None]]:
    """What a finished run writes, each step on its own: the summary and the notes on
    stderr (stdout carries the log events only), the metrics JSON, the npz."""
    metrics = outcome.metrics(config.runtime.windows_s)
    steps: list[Callable[[], None]] = []
    if stopped:
        steps.append(lambda: log.say("stopped by signal: safe command sent, telemetry "
                                     "flushed", log.NOTICE))
    steps.append(lambda: log.say(_summary(args, outcome, metrics)))
    if args.metrics_json:
        steps.append(lambda: runtime.write_metrics(args.metrics_json, metrics))
    if args.out:
        steps.append(lambda: outcome.result.save_npz(args.out))
        kept = outcome.result.telemetry.shape[0]
        if kept < outcome.cycles:
            steps.append(lambda: log.say(
                f"--out {args.out}: the last {kept} of {outcome.cycles} cycles (memory keeps "
                f"{runtime.MEMORY_WINDOW_S:g} s; --run-dir's telemetry.ehst has every cycle)",
                log.NOTICE))
    storage = outcome.storage
    for path, parts, what in ((outcome.record_path, storage.get("recording_parts", 1),
                               "frames recorded to"),
                              (outcome.run_dir and Path(outcome.run_dir) / runtime.TELEMETRY_FILE,
                               storage.get("telemetry_parts", 1), "telemetry written to")):
        if path:
            closed = f" (and its {parts - 1} closed part(s) beside it)" if parts > 1 else ""
            steps.append(lambda text=f"{what} {path}{closed}": log.say(text))
    return steps


def _summary(args: argparse.Namespace, outcome: runtime.RunResult, metrics: dict) -> str:
    lines = [f"{outcome.cycles} cycles; frames sent {metrics['frames']['sent']}, received "
             f"{metrics['frames']['received']}, missing {metrics['frames']['missing']}, "
             f"rejected {metrics['frames']['rejected']}; bus load "
             f"{metrics['bus_load_percent']:.1f} %",
             format_window_table(metrics, end_s=outcome.sync_tracking.end_s
                                 + outcome.result.period_s)]
    if not args.lockstep:
        lines.append(format_timing(metrics["timing"]))
    lines += [format_fault(fault) for fault in outcome.faults]
    return "\n".join(lines)


def format_fault(fault: dict) -> str:
    """One fault of a run's metrics, as its summary shows it."""
    return (f"FAULT at t = {fault.get('time_s', float('nan')):.3f} s: {fault['cause']} "
            + ", ".join(f"{k}={v}" for k, v in fault.items() if k not in ("time_s", "cause")))


def _guarded(step: Callable[[], None]) -> bool:
    """Run one output step; False if it failed (said on stderr, if stderr still works). A
    reader of stderr that went away (`2>&1 | head -n 2`) chose to stop reading: not a
    failure."""
    try:
        step()
        return True
    except BrokenPipeError:
        log.discard(sys.stderr)
        return True
    except OSError as exc:
        with contextlib.suppress(OSError):
            log.say(f"ehs-rt: could not write: {exc}", log.ERR)
        return False


def register(subparsers: argparse._SubParsersAction) -> None:
    """``run`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("run", help="the controller over the CAN bus (virtual: with the "
                                          "simulated plant in this process)")
    add_config_args(p)
    p.add_argument("--backend", choices=backend_names(), default=None,
                   help="hardware backend (default: config/hardware.yaml)")
    p.add_argument("--channel", default=None, help="CAN channel, e.g. vcan0 (default: config)")
    p.add_argument("--case", default=None,
                   help="a case of cases.yaml (e.g. sine, square): the same as --setpoint "
                        "case:NAME")
    p.add_argument("--setpoint", metavar="SOURCE", default=None,
                   help="hold, case:NAME, file:PATH (CSV), can (a PLC's set-point frame), "
                        "chirp, steps, auto (default: runtime.yaml setpoint.source, shipped "
                        "auto: the sine case on the virtual backend, hold on any other; "
                        "docs/commissioning.md)")
    p.add_argument("--controller", choices=sorted(CONTROLLERS), default="pid_rise",
                   help="pid (C1), pid_prop (C2) or pid_rise (the paper's; default)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds (default: the set-point's own: a case's duration, a file's "
                        "last time, an excitation's; hold and can: until stopped; 0: until "
                        "stopped)")
    p.add_argument("--lockstep", action="store_true",
                   help="each SYNC advances the simulated plant by one period; run as fast "
                        "as it answers")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="control rate, 100 to 1000 Hz (default: runtime.yaml)")
    add_loop_args(p)
    p.add_argument("--record", metavar="FILE", default=None,
                   help="record every frame (.log candump, .asc or .blf by suffix); an "
                        "existing FILE is kept: the frames go to FILE's stem.1.suffix, ...")
    p.add_argument("--metrics-json", metavar="FILE", default=None,
                   help="write the run's figures as JSON: per-window errors, frames, timing, "
                        "faults")
    p.add_argument("--out", metavar="FILE.npz", default=None,
                   help="write the telemetry (of a run longer than 300 s: its last 300 s)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress line (drawn only when stderr is a terminal)")
    p.add_argument("--run-dir", metavar="DIR", default=None,
                   help="write every cycle's telemetry and timing to DIR/telemetry.ehst "
                        "(crash-tolerant; rotated parts beside it, runtime.yaml's storage; "
                        "read with ehs_rt.ehst.read_parts)")
    p.add_argument("--runs-dir", metavar="DIR", default=None,
                   help="make the run's directory in DIR, named by the start (UTC, e.g. "
                        "20261225T030000Z, plus systemd's INVOCATION_ID when set); a relative "
                        "--record goes into it; runtime.yaml's storage caps DIR "
                        "(max_total_bytes: the oldest runs are deleted first)")
    p.add_argument("--control-socket", metavar="PATH", default=None,
                   help="a Unix-domain socket (mode 0660) for ehs-rt ctl: status, hold, move, "
                        "setpoint, reset, gains, stop (docs/operator.md)")
    p.add_argument("--control-group", metavar="GROUP", default=None,
                   help="the group that may use the control socket (default: the process's)")
    p.add_argument("--on-fault", choices=["hold", "exit"], default=None,
                   help="after a fault: hold the safe state until reset (SIGUSR1) or stop, "
                        "or exit (default: safety.yaml)")
    add_inject_arg(p, "the in-process simulated plant (--backend virtual)")
    add_reset_faults_arg(p)
    p.set_defaults(func=cmd_run)
