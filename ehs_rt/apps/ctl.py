"""``ehs-rt ctl COMMAND``: ask a running ``ehs-rt run`` through its control socket
(ehs_rt/control_socket.py; docs/operator.md, "Commanding a running rig").

Commands: ``status``, ``hold``, ``move POS_M``, ``setpoint SOURCE``, ``reset``,
``gains get``, ``gains set KEY=VALUE [KEY=VALUE ...]``, ``gains save FILE``, ``stop``.
Exit status 0: done; 1: the run refused it (the reason on stderr); 2: no run answers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ehs_rt import control_socket as cs
from ehs_rt.apps.parser import Parser

FALLBACK_SOCKET = Path("/run/ehs-rt") / cs.SOCKET_NAME  # the service's RuntimeDirectory


def socket_path(given: str | None) -> Path:
    """--socket, else the runtime directory's, else the service's."""
    if given:
        return Path(given)
    return cs.default_path() or FALLBACK_SOCKET


def format_answer(answer: dict) -> str:
    """An answer as lines of ``key: value`` (nested values as compact JSON)."""
    lines = []
    for key, value in answer.items():
        if key == "ok":
            continue
        text = value if isinstance(value, str) else json.dumps(value)
        lines.append(f"{key}: {text}")
    return "\n".join(lines) or "ok"


def cmd_ctl(args: argparse.Namespace) -> int:
    path = socket_path(args.socket)
    line = " ".join(args.words)
    try:
        answer = cs.request(path, line, timeout_s=args.timeout)
    except (OSError, ValueError) as exc:
        reason = getattr(exc, "strerror", None) or exc
        print(f"ehs-rt ctl: no run answers on {path}: {reason} (is ehs-rt run started with "
              "--control-socket, or the service running? --socket PATH names another)",
              file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(answer))
    elif answer.get("ok"):
        print(format_answer(answer))
    if not answer.get("ok"):
        if not args.json:
            print(f"ehs-rt ctl: {line}: {answer.get('error', 'refused')}", file=sys.stderr)
        return 1
    return 0


DESCRIPTION = __doc__.split("\n\n")[1].replace("``", "")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``ehs-rt ctl``, for the full command line and for :func:`main`."""
    p.add_argument("words", nargs="+", metavar="COMMAND",
                   help="status | hold | move POS_M | setpoint SOURCE | reset | gains get | "
                        "gains set KEY=VALUE ... | gains save FILE | stop")
    p.add_argument("--socket", metavar="PATH", default=None,
                   help=f"the run's control socket (default: $RUNTIME_DIRECTORY/"
                        f"{cs.SOCKET_NAME}, else {FALLBACK_SOCKET})")
    p.add_argument("--json", action="store_true", help="print the answer as JSON")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="give up after S seconds (default 5)")
    p.set_defaults(func=cmd_ctl)


def register(subparsers: argparse._SubParsersAction) -> None:
    """``ctl`` on the ``ehs-rt`` subcommands."""
    add_arguments(subparsers.add_parser(
        "ctl", help="status and commands to a running ehs-rt run (its control socket)",
        description=DESCRIPTION))


def main(argv: list[str]) -> int:
    """``ehs-rt ctl ARGS`` on its own (ehs_rt/apps/entry.py): the same parser and exit
    statuses as through the full command line."""
    parser = Parser(prog="ehs-rt ctl", description=DESCRIPTION)
    add_arguments(parser)
    return cmd_ctl(parser.parse_args(argv))
