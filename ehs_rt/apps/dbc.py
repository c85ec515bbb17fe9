"""``ehs-rt dbc [--profile NAME] [--out FILE]``: the frame map of the config's profile as a DBC,
for cantools, candump and a vendor's tools.

For the ehs profile that is its own DBC (``dbc_file``) as cantools reads it; for a CANopen
profile it is built from the EDS files' PDO mappings and the profile's scaling
(:func:`ehs_rt.drivers.codec.profile_database`), the same map the backend and the simulated
plant use, so it is never written by hand. ``candump -L vcan0 | python -m cantools decode
canopen.dbc`` then reads a trace.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ehs_rt.apps.options import add_config_args, config_from_args
from ehs_rt.drivers.codec import frame_map


def dbc_text(args: argparse.Namespace) -> str:
    """The DBC of the profile that ``args`` (--config, --set, --profile) choose."""
    return frame_map(config_from_args(args)).database.as_dbc_string()


def cmd_dbc(args: argparse.Namespace) -> int:
    text = dbc_text(args)
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``dbc`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("dbc", help="write the profile's frame map as a DBC (cantools, "
                                          "candump)")
    add_config_args(p)
    p.add_argument("--out", metavar="FILE", default=None, help="write here (default: stdout)")
    p.set_defaults(func=cmd_dbc)
