"""``ehs-rt bench``: the benchmarks, each against a baseline in the same run.

``--loop`` (:mod:`ehs_rt.apps.bench_loop`), then ``--bus`` (:mod:`ehs_rt.apps.bench_bus`),
then ``--sim`` (:mod:`ehs_rt.apps.bench_sim`), stopping at the first that fails. ``--soak``
(:mod:`ehs_rt.apps.bench_soak`) runs alone: a long run of the command, watched from outside.
"""

from __future__ import annotations

import argparse
import sys

from ehs_rt.apps.bench_bus import bench_bus
from ehs_rt.apps.bench_loop import bench_loop
from ehs_rt.apps.bench_sim import bench_sim
from ehs_rt.apps.bench_soak import bench_soak
from ehs_rt.apps.options import (
    add_config_args,
    add_loop_args,
    config_from_args,
    set_args,
    with_loop_flags,
    with_rate,
)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.soak:
        if args.sim or args.bus or args.loop:
            print("--soak runs alone (a long run, watched from outside)", file=sys.stderr)
            return 2
        if not 0 < args.soak_window <= args.soak_duration:
            print("--soak-window must be positive and at most --soak-duration",
                  file=sys.stderr)
            return 2
        if args.soak_rotate < 0 or args.soak_cap < 0:
            print("--soak-rotate and --soak-cap take bytes >= 0", file=sys.stderr)
            return 2
        # The run gets the same --config, --gains and --set (e.g. safety.max_stall_s on a
        # loaded machine).
        run_args = tuple(set_args(args.overrides))
        if args.config:
            run_args = ("--config", args.config, *run_args)
        if args.gains:
            run_args = ("--gains", args.gains, *run_args)
        return bench_soak(args.soak_duration, args.soak_window, args.soak_json, run_args,
                          rotate_bytes=args.soak_rotate, cap_bytes=args.soak_cap,
                          config=config_from_args(args))
    if not (args.sim or args.bus or args.loop):
        print("nothing to benchmark: give --sim, --bus, --loop or --soak", file=sys.stderr)
        return 2
    config = with_loop_flags(config_from_args(args), args)
    if args.loop:
        status = bench_loop(config, rate_hz=with_rate(config, args.rate).runtime.rate_hz,
                            duration_s=args.duration, json_path=args.json if not args.sim
                            else None)
        if status or not (args.sim or args.bus):
            return status
    if args.bus:
        status = bench_bus(config, cycles=args.cycles, json_path=args.bus_json)
        if status or not args.sim:
            return status
    return bench_sim(config, repeats=args.repeats, scipy_repeats=args.scipy_repeats,
                     json_path=args.json)


def register(subparsers: argparse._SubParsersAction) -> None:
    """``bench`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("bench",
                              help="benchmarks (ratios against a baseline in the same run)")
    add_config_args(p)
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
    p.add_argument("--soak", action="store_true",
                   help="a long run of 'ehs-rt run --backend virtual' watched from outside: "
                        "RSS, fds, threads and timing per window, ratios to the first one")
    p.add_argument("--soak-duration", type=float, default=900.0, metavar="S",
                   help="--soak: seconds of the run (default 900)")
    p.add_argument("--soak-window", type=float, default=60.0, metavar="S",
                   help="--soak: seconds per reported window (default 60)")
    p.add_argument("--soak-json", metavar="FILE", default=None, help="--soak figures as JSON")
    p.add_argument("--soak-rotate", type=float, default=0.0, metavar="BYTES",
                   help="--soak: also record every frame, rotate the telemetry and the "
                        "recording at BYTES, and check that no row or frame is lost across "
                        "the parts (default 0: no rotation)")
    p.add_argument("--soak-cap", type=float, default=0.0, metavar="BYTES",
                   help="--soak-rotate: the run directory's cap (storage.max_run_bytes; "
                        "default 0: none); the soak checks the directory stays within it")
    add_loop_args(p)
    p.set_defaults(func=cmd_bench)
