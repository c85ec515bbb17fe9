"""The ``ehs-rt`` command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ehs_rt.apps import monitor, plot, robustness, tune
from ehs_rt.config import ConfigError, check_directory, load_config
from ehs_rt.control.controllers import CONTROLLERS
from ehs_rt.hal import BACKENDS, HardwareError


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="DIR", default=None,
                   help="config directory (default: the package's config/)")
    p.add_argument("--gains", metavar="FILE", default=None,
                   help="gain-set YAML (default: DIR/gains/default.yaml)")


def _format_window_table(metrics: dict[str, dict[str, float]]) -> str:
    sync = metrics["sync_error_max_m"]
    track = metrics["tracking_error_max_m"]
    lines = [f"{'window':>10}  {'max |y1-y2| / m':>16}  {'max |r-y| / m':>14}"]
    for label in sync:
        lines.append(f"{label + ' s':>10}  {sync[label]:>16.3e}  {track[label]:>14.3e}")
    return "\n".join(lines)


def _with_rate(config, rate_hz: float | None):
    """The config with another control rate (same range as runtime.yaml allows)."""
    if rate_hz is None:
        return config
    from dataclasses import replace

    from ehs_rt.config.loader import MAX_RATE_HZ, MIN_RATE_HZ

    if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
        raise ValueError(f"--rate must be from {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g} Hz, "
                         f"got {rate_hz:g}")
    return replace(config, runtime=replace(config.runtime, rate_hz=rate_hz))


def _add_loop_args(p: argparse.ArgumentParser) -> None:
    """The real-time setup of the loop, overriding runtime.yaml (run, bench --loop)."""
    p.add_argument("--fifo", type=int, default=None, metavar="PRIO",
                   help="SCHED_FIFO priority 1..99 (0: default scheduler; default: runtime.yaml)")
    p.add_argument("--cpus", default=None, metavar="LIST",
                   help="CPU affinity, e.g. 1 or 0,1 (default: runtime.yaml)")
    p.add_argument("--mlock", action="store_true", help="mlockall(MCL_CURRENT | MCL_FUTURE)")
    p.add_argument("--spin", type=float, default=None, metavar="S",
                   help="spin on the clock this long before each deadline")


def _with_loop_flags(config, args: argparse.Namespace):
    """runtime.yaml's loop settings, with what the command line overrides."""
    from dataclasses import replace

    changes = {}
    if args.fifo is not None:
        if not 0 <= args.fifo <= 99:
            raise ValueError(f"--fifo takes a SCHED_FIFO priority from 0 to 99, got {args.fifo}")
        changes["fifo_priority"] = args.fifo
    if args.cpus is not None:
        try:
            cpus = tuple(int(c) for c in args.cpus.split(",") if c.strip())
        except ValueError:
            raise ValueError(f"--cpus takes CPU numbers like 1 or 0,1, got {args.cpus!r}") from None
        changes["cpu_affinity"] = cpus
    if args.mlock:
        changes["lock_memory"] = True
    if args.spin is not None:
        if args.spin < 0:
            raise ValueError(f"--spin takes seconds >= 0, got {args.spin:g}")
        changes["spin_s"] = args.spin
    if not changes:
        return config
    loop = replace(config.runtime.loop, **changes)
    return replace(config, runtime=replace(config.runtime, loop=loop))


def _format_timing(timing: dict) -> str:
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


def cmd_check_config(args: argparse.Namespace) -> int:
    problems = check_directory(args.dir)
    if not problems:
        from ehs_rt.drivers.codec import FrameMap, FrameMapError

        try:
            FrameMap(load_config(args.dir).dbc_path)
        except FrameMapError as exc:
            problems.append(str(exc))
    if problems:
        for line in problems:
            print(line, file=sys.stderr)
        print(f"{len(problems)} problem(s)", file=sys.stderr)
        return 1
    print("ok")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from ehs_rt.sim.offline import simulate

    config = load_config(args.config, args.gains)
    result = simulate(config, args.case, args.controller, args.duration)
    metrics = result.metrics(config.runtime.windows_s)
    print(f"case {args.case}, controller {args.controller}, gains {config.gains.name}, "
          f"{result.telemetry.shape[0]} periods of {config.period_s * 1e3:g} ms")
    print(_format_window_table(metrics))
    if args.out:
        result.save_npz(args.out)
        print(f"telemetry written to {args.out}")
    if args.metrics_json:
        Path(args.metrics_json).write_text(json.dumps(metrics, indent=2) + "\n")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from ehs_rt import runtime

    config = _with_loop_flags(_with_rate(load_config(args.config, args.gains), args.rate),
                              args)
    import signal
    import threading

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
    except (HardwareError, ValueError):
        raise  # cannot start: main() prints the advice, exit 2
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
    print(_format_window_table(metrics))
    if not args.lockstep:
        print(_format_timing(metrics["timing"]))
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


def cmd_sim_node(args: argparse.Namespace) -> int:
    from ehs_rt.apps import sim_node

    config = load_config(args.config)
    return sim_node.serve(config, interface=args.interface, channel=args.channel,
                              timing=args.timing, duration_s=args.duration,
                              stats_json=args.stats_json, inject=tuple(args.inject))


def cmd_reproduce(args: argparse.Namespace) -> int:
    from ehs_rt.apps.reproduce import reproduce

    config = load_config(args.config, args.gains)
    if args.robustness:
        from ehs_rt.apps import robustness

        return robustness.run_from_args(config, args)
    reproduce(config, Path(args.out), figures=not args.no_figures)
    return 0


def cmd_safety_table(args: argparse.Namespace) -> int:
    from ehs_rt.apps.safety_table import safety_table

    return safety_table(load_config(args.config, args.gains),
                        Path(args.out) if args.out else None)


def cmd_bench(args: argparse.Namespace) -> int:
    from ehs_rt.apps import bench_sim as bench

    if not (args.sim or args.bus or args.loop):
        print("nothing to benchmark: give --sim, --bus and/or --loop", file=sys.stderr)
        return 2
    config = _with_loop_flags(load_config(args.config, args.gains), args)
    if args.loop:
        from ehs_rt.apps.bench_loop import bench_loop

        status = bench_loop(config, rate_hz=_with_rate(config, args.rate).runtime.rate_hz,
                            duration_s=args.duration, json_path=args.json if not args.sim
                            else None)
        if status or not (args.sim or args.bus):
            return status
    if args.bus:
        from ehs_rt.apps.bench_bus import bench_bus

        status = bench_bus(config, cycles=args.cycles, json_path=args.bus_json)
        if status or not args.sim:
            return status
    return bench.bench_sim(config, repeats=args.repeats, scipy_repeats=args.scipy_repeats,
                           json_path=args.json)


def _injection(text: str) -> str:
    from ehs_rt.config.inject import InjectionError, parse_injection

    try:
        parse_injection(text)
    except InjectionError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _add_inject_arg(p: argparse.ArgumentParser, where: str) -> None:
    p.add_argument("--inject", action="append", type=_injection, default=[],
                   metavar="KIND:TARGET@TIME[:ARGS]",
                   help=f"inject a fault into {where}, e.g. drop:position1@2.0; several "
                        "allowed (docs/safety.md lists the kinds)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ehs-rt",
        description="Synchronous control of a dual electro-hydraulic servo system "
                    "(PID + RISE internal-force adjustment).")
    sub = parser.add_subparsers(dest="command", required=True)
    plot.add_parser(sub)
    monitor.add_parser(sub)

    p = sub.add_parser("check-config", help="check a config directory; prints ok or the problems")
    p.add_argument("dir", nargs="?", default=None, help="config directory (default: built-in)")
    p.set_defaults(func=cmd_check_config)

    p = sub.add_parser("simulate", help="one case with one controller, offline, as fast as it runs")
    _add_config_args(p)
    p.add_argument("--case", default="sine", help="a case of cases.yaml (sine, square)")
    p.add_argument("--controller", choices=sorted(CONTROLLERS), default="pid_rise")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds (default: the case's duration)")
    p.add_argument("--out", metavar="FILE.npz", default=None, help="write the telemetry")
    p.add_argument("--metrics-json", metavar="FILE", default=None,
                   help="write the per-window errors as JSON")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("run", help="the controller over the CAN bus (virtual: with the "
                                   "simulated plant in this process)")
    _add_config_args(p)
    p.add_argument("--backend", choices=sorted(BACKENDS), default=None,
                   help="hardware backend (default: config/hardware.yaml)")
    p.add_argument("--channel", default=None, help="CAN channel, e.g. vcan0 (default: config)")
    p.add_argument("--case", default="sine", help="a case of cases.yaml (sine, square)")
    p.add_argument("--controller", choices=sorted(CONTROLLERS), default="pid_rise")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds (default: the case's duration; 0: until stopped)")
    p.add_argument("--lockstep", action="store_true",
                   help="each SYNC advances the simulated plant by one period; run as fast "
                        "as it answers")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="control rate, 100 to 1000 Hz (default: runtime.yaml)")
    _add_loop_args(p)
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
    _add_inject_arg(p, "the in-process simulated plant (--backend virtual)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("sim-node", help="the simulated plant as CAN devices, in this process "
                                        "(HIL: the controller runs elsewhere)")
    p.add_argument("--config", metavar="DIR", default=None)
    p.add_argument("--interface", default="socketcan", help="python-can interface")
    p.add_argument("--channel", default=None, help="CAN channel (default: config)")
    p.add_argument("--timing", choices=["lockstep", "realtime"], default=None,
                   help="default: config/hardware.yaml sim_node.timing")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT / SIGTERM)")
    p.add_argument("--stats-json", metavar="FILE", default=None,
                   help="write the node's frame and fail-safe counters as JSON on exit")
    _add_inject_arg(p, "this node")
    p.set_defaults(func=cmd_sim_node)

    p = sub.add_parser("reproduce",
                       help="Tables II-III and Figs. 3-8: both cases, three controllers")
    _add_config_args(p)
    p.add_argument("--out", metavar="DIR", default="out/reproduce")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    robustness.add_arguments(p)
    p.set_defaults(func=cmd_reproduce)

    tune.add_parser(sub)

    p = sub.add_parser("safety-table",
                       help="inject every fault through the simulated plant, measure its "
                            "detection and check the reaction; the table of docs/safety.md")
    _add_config_args(p)
    p.add_argument("--out", metavar="FILE.md", default=None, help="write the table here")
    p.set_defaults(func=cmd_safety_table)

    p = sub.add_parser("bench", help="benchmarks (ratios against a baseline in the same run)")
    _add_config_args(p)
    p.add_argument("--sim", action="store_true",
                   help="the 50 s sine case: numba closed loop vs scipy solve_ivp per step")
    p.add_argument("--repeats", type=int, default=50, help="timed runs of the numba loop")
    p.add_argument("--scipy-repeats", type=int, default=1, help="timed runs of the scipy loop")
    p.add_argument("--json", metavar="FILE", default=None, help="write the figures as JSON")
    p.add_argument("--bus", action="store_true",
                   help="per-cycle bus work on the virtual CAN bus, beside the control law")
    p.add_argument("--cycles", type=int, default=20000, help="cycles of --bus")
    p.add_argument("--loop", action="store_true",
                   help="the runtime's wake-up latency and work against a bare loop, "
                        "alternating in one run; start-up time and peak memory")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="--loop: control rate (default: runtime.yaml)")
    p.add_argument("--duration", type=float, default=60.0, metavar="S",
                   help="--loop: seconds of each, baseline and runtime")
    p.add_argument("--bus-json", metavar="FILE", default=None, help="--bus figures as JSON")
    _add_loop_args(p)
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from ehs_rt import log

    log.configure()
    try:
        return args.func(args)
    except ConfigError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"ehs-rt: {exc}", file=sys.stderr)
        return 2
    except HardwareError as exc:
        print(f"ehs-rt: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
