"""``ehs-rt simulate``: one case with one controller, offline, as fast as it runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ehs_rt.apps.options import add_config_args, config_from_args, format_window_table
from ehs_rt.control.controllers import CONTROLLERS
from ehs_rt.sim.offline import simulate
from ehs_rt.sim.sensors import IDEAL, SENSORS


def cmd_simulate(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    result = simulate(config, args.case, args.controller, args.duration, sensors=args.sensors)
    metrics = result.metrics(config.runtime.windows_s)
    sensors = f", sensors {args.sensors}" if args.sensors != IDEAL else ""
    print(f"case {args.case}, controller {args.controller}, gains {config.gains.name}, "
          f"{result.telemetry.shape[0]} periods of {config.period_s * 1e3:g} ms{sensors}")
    time_s = result.column("time_s")
    print(format_window_table(
        metrics, end_s=float(time_s[-1]) + config.period_s if time_s.size else None))
    if args.out:
        result.save_npz(args.out)
        print(f"telemetry written to {args.out}")
    if args.metrics_json:
        Path(args.metrics_json).write_text(json.dumps(metrics, indent=2) + "\n")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``simulate`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("simulate",
                              help="one case with one controller, offline, as fast as it runs")
    add_config_args(p)
    p.add_argument("--case", default="sine",
                   help="a case of cases.yaml, e.g. sine, square (default: sine)")
    p.add_argument("--controller", choices=sorted(CONTROLLERS), default="pid_rise",
                   help="pid (C1), pid_prop (C2) or pid_rise (the paper's; default)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds (default: the case's duration)")
    p.add_argument("--sensors", choices=SENSORS, default=IDEAL,
                   help="what the controller reads: ideal (the plant's state) or frame_map "
                        "(the sim node's noise from hardware.yaml, then the DBC's resolution "
                        "and range, as the CAN frames carry it); default: ideal")
    p.add_argument("--out", metavar="FILE.npz", default=None, help="write the telemetry")
    p.add_argument("--metrics-json", metavar="FILE", default=None,
                   help="write the per-window errors as JSON")
    p.set_defaults(func=cmd_simulate)
