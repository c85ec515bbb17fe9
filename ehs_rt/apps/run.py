"""``ehs-rt run``: the controller over the CAN bus (virtual: with the simulated plant in this
process); SIGTERM / SIGINT stop it safely, SIGUSR1 resets a latched fault."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from ehs_rt import runtime
from ehs_rt.apps.options import (
    add_config_args,
    add_inject_arg,
    add_loop_args,
    config_from_args,
    format_window_table,
    with_loop_flags,
    with_rate,
)
from ehs_rt.config import ConfigError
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


def cmd_run(args: argparse.Namespace) -> int:
    config = with_loop_flags(with_rate(config_from_args(args), args.rate), args)
    stop = threading.Event()
    reset = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        # The loop sees it within one period, sends the safe command, flushes, exits.
        stop.set()

    def on_reset(signum: int, _frame: object) -> None:
        reset.set()  # an operator's reset of a latched fault

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, on_reset)
    options = runtime.RunOptions(case=args.case, controller=args.controller,
                                 backend=args.backend, channel=args.channel,
                                 lockstep=args.lockstep, duration_s=args.duration,
                                 record_path=args.record, progress=not args.quiet,
                                 run_dir=args.run_dir, stop=stop, reset=reset,
                                 on_fault=args.on_fault, inject=tuple(args.inject))
    try:
        outcome = runtime.run(config, options)
    except (ConfigError, HardwareError, ValueError):
        # Cannot start (e.g. too few RK4 substeps for the virtual backend's plant at this
        # rate): main() prints the problem or the advice, exit 2.
        raise
    except Exception as exc:  # in the loop, the runtime sent the safe command first
        print(f"ehs-rt: internal error: {exc!r} (the internal_error log event has the "
              "traceback)", file=sys.stderr)
        return runtime.EXIT_INTERNAL
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if stop.is_set():
        print("stopped by signal: safe command sent, telemetry flushed", file=sys.stderr)
    metrics = outcome.metrics(config.runtime.windows_s)
    print(f"{outcome.cycles} cycles; frames sent {metrics['frames']['sent']}, received "
          f"{metrics['frames']['received']}, missing {metrics['frames']['missing']}, "
          f"rejected {metrics['frames']['rejected']}; bus load "
          f"{metrics['bus_load_percent']:.1f} %")
    print(format_window_table(metrics))
    if not args.lockstep:
        print(format_timing(metrics["timing"]))
    for fault in outcome.faults:
        print(f"FAULT at t = {fault.get('time_s', float('nan')):.3f} s: {fault['cause']} "
              + ", ".join(f"{k}={v}" for k, v in fault.items() if k not in ("time_s", "cause")))
    if args.metrics_json:
        runtime.write_metrics(args.metrics_json, metrics)
    if args.out:
        outcome.result.save_npz(args.out)
    if args.record:
        print(f"frames recorded to {args.record}")
    if args.run_dir:
        print(f"telemetry written to {Path(args.run_dir) / runtime.TELEMETRY_FILE}")
    return runtime.EXIT_FAULT if outcome.final_state == "fault" else runtime.EXIT_OK


def register(subparsers: argparse._SubParsersAction) -> None:
    """``run`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("run", help="the controller over the CAN bus (virtual: with the "
                                          "simulated plant in this process)")
    add_config_args(p)
    p.add_argument("--backend", choices=backend_names(), default=None,
                   help="hardware backend (default: config/hardware.yaml)")
    p.add_argument("--channel", default=None, help="CAN channel, e.g. vcan0 (default: config)")
    p.add_argument("--case", default="sine", help="a case of cases.yaml (e.g. sine, square)")
    p.add_argument("--controller", choices=sorted(CONTROLLERS), default="pid_rise")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds (default: the case's duration; 0: until stopped)")
    p.add_argument("--lockstep", action="store_true",
                   help="each SYNC advances the simulated plant by one period; run as fast "
                        "as it answers")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="control rate, 100 to 1000 Hz (default: runtime.yaml)")
    add_loop_args(p)
    p.add_argument("--record", metavar="FILE", default=None,
                   help="record every frame (.log candump, .asc or .blf by suffix)")
    p.add_argument("--metrics-json", metavar="FILE", default=None)
    p.add_argument("--out", metavar="FILE.npz", default=None, help="write the telemetry")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--run-dir", metavar="DIR", default=None,
                   help="write every cycle's telemetry and timing to DIR/telemetry.ehst "
                        "(crash-tolerant; read with ehs_rt.telemetry.read_telemetry)")
    p.add_argument("--on-fault", choices=["hold", "exit"], default=None,
                   help="after a fault: hold the safe state until reset (SIGUSR1) or stop, "
                        "or exit (default: safety.yaml)")
    add_inject_arg(p, "the in-process simulated plant (--backend virtual)")
    p.set_defaults(func=cmd_run)
