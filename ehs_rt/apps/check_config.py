"""``ehs-rt check-config [DIR] [--set FILE.key.path=VALUE]``: a config directory checked (with
the overrides, as every command that loads it would); prints ok, or the problems and exits 2
as run does with them."""

from __future__ import annotations

import argparse
import sys

from ehs_rt.apps.options import add_set_arg
from ehs_rt.config import check_directory, load_config
from ehs_rt.runtime import EXIT_USAGE
from ehs_rt.runtime.preflight import preflight_problems


def cmd_check_config(args: argparse.Namespace) -> int:
    problems = check_directory(args.dir, overrides=args.overrides)
    if not problems:
        # What the config layer cannot check on its own, as run checks it before it opens
        # anything: the backend's (frame map, simulated plant, network), the injections,
        # the loop at the rate.
        problems = preflight_problems(load_config(args.dir, overrides=args.overrides))
    if problems:
        for line in problems:
            print(line, file=sys.stderr)
        print(f"{len(problems)} problem(s)", file=sys.stderr)
        return EXIT_USAGE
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
