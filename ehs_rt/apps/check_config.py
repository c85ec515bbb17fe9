"""``ehs-rt check-config [DIR] [--set FILE.key.path=VALUE]``: a config directory checked (with
the overrides, as every command that loads it would); prints ok or the problems."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ehs_rt.apps.options import add_set_arg
from ehs_rt.config import check_directory, load_config
from ehs_rt.drivers.codec import FrameMap, FrameMapError
from ehs_rt.plant.stability import substeps_problem


def cmd_check_config(args: argparse.Namespace) -> int:
    problems = check_directory(args.dir, overrides=args.overrides)
    if not problems:
        # What the config layer cannot check on its own: the frame map's layout, and the
        # plant's RK4 substeps at the control rate (the plant model is a layer above it).
        config = load_config(args.dir, overrides=args.overrides)
        try:
            FrameMap(config.dbc_path)
        except FrameMapError as exc:
            problems.append(str(exc))
        substeps = substeps_problem(config.plant, config.period_s,
                                    file=Path(config.directory) / "plant.yaml")
        if substeps is not None:
            problems.append(substeps)
    if problems:
        for line in problems:
            print(line, file=sys.stderr)
        print(f"{len(problems)} problem(s)", file=sys.stderr)
        return 1
    print("ok")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``check-config`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("check-config",
                              help="check a config directory; prints ok or the problems")
    p.add_argument("dir", nargs="?", default=None, help="config directory (default: built-in)")
    # The other gain sets of DIR/gains/ are checked as written: gains.* sets default.yaml.
    add_set_arg(p)
    p.set_defaults(func=cmd_check_config)
