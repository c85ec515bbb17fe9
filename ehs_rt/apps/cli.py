"""The ``ehs-rt`` command: one parser built from the apps' registrations, and exit codes.

Each app module declares its subcommand(s) in ``register(subparsers)`` and sets the function
that runs them; this module only assembles them, dispatches, and turns the errors a command
cannot start on into exit status 2 (the run's own statuses, 0 / 1 / 3 / 4, come back from the
command). No app imports this module.
"""

from __future__ import annotations

import argparse
import sys

from ehs_rt import __version__, jit_cache, log
from ehs_rt.apps import (
    bench,
    check_config,
    commission,
    ctl,
    dbc,
    devices,
    evaluate,
    export,
    identify,
    monitor,
    plot,
    reproduce,
    run,
    safety_table,
    sim_node,
    simulate,
    tune,
)
from ehs_rt.apps.parser import Parser
from ehs_rt.config import ConfigError
from ehs_rt.hal import HardwareError

# In the order ``ehs-rt --help`` lists their subcommands.
APPS = (plot, export, monitor, devices, check_config, simulate, run, ctl, commission, sim_node,
        reproduce, tune, identify, evaluate, safety_table, bench, dbc)


def build_parser() -> argparse.ArgumentParser:
    """The ``ehs-rt`` parser with every app's subcommands."""
    parser = Parser(
        prog="ehs-rt",
        description="Synchronous control of a dual electro-hydraulic servo system "
                    "(PID + RISE internal-force adjustment).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}",
                        help="print the version of ehs-rt and exit")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for app in APPS:
        app.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """``ehs-rt ARGS``: the exit status of the command, or 2 when it cannot start."""
    parser = build_parser()
    args = parser.parse_args(argv)
    # As typed, for the records a command writes (the run's telemetry file).
    args.command_line = ["ehs-rt", *(sys.argv[1:] if argv is None else argv)]
    # The command logs through the bounded queue: a log line never stalls or ends a loop.
    log.configure(queued=True)
    # A cold numba cache compiles for tens of seconds before anything else happens: said on
    # stderr, kernel by kernel (through the queue: never blocking a loop that compiles late).
    announce = jit_cache.announce_compilation(
        lambda text: log.write_text(sys.stderr, text, log.NOTICE), tty=log.is_tty(sys.stderr))
    try:
        with announce:
            return args.func(args)
    except ConfigError as exc:
        for line in exc.problems:
            log.say(line, log.ERR)
        return 2
    except ValueError as exc:
        log.say(f"ehs-rt: {exc}", log.ERR)
        return 2
    except HardwareError as exc:
        log.say(f"ehs-rt: {exc}", log.ERR)
        return 2
    finally:
        log.configure()  # the queued lines written first (or given up on), then direct again


if __name__ == "__main__":
    sys.exit(main())
