"""What several ``ehs-rt`` commands share: command-line options, config loading, formatting.

Each app declares its own subcommand (its ``register``); the options two or more of them
take are declared here once, so that they read the same everywhere, and so that no app
reaches into another (or into the ``ehs-rt`` front door, :mod:`ehs_rt.apps.cli`) for them.
"""

from __future__ import annotations

import argparse
import shlex
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path

from ehs_rt.apps.executor import DASK_HINT
from ehs_rt.config import CONFIG_FILES, Config, load_config
from ehs_rt.config.inject import InjectionError, parse_injection
from ehs_rt.config.loader import DEFAULT_CONFIG_DIR, MAX_RATE_HZ, MIN_RATE_HZ


class _ProfileAction(argparse.Action):
    """``--profile NAME``: ``--set hardware.profile=NAME``, in its place among the --set."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        overrides = list(getattr(namespace, "overrides", None) or [])
        overrides.append(f"hardware.profile={values}")
        namespace.overrides = overrides


class _SetFlagAction(argparse.Action):
    """A flag that stands for one ``--set`` (its ``const``), in its place among the --set."""

    def __init__(self, option_strings: list[str], dest: str, const: str,
                 **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, const=const, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        namespace.overrides = [*(getattr(namespace, "overrides", None) or []), self.const]


def add_reset_faults_arg(p: argparse.ArgumentParser) -> None:
    """``--reset-faults``: ``--set hardware.reset_faults=true`` (a CANopen bring-up resets a
    valve's latched fault instead of refusing it)."""
    p.add_argument("--reset-faults", dest="overrides", action=_SetFlagAction,
                   const="hardware.reset_faults=true",
                   help="CANopen profile: the bring-up resets a valve's latched fault (e.g. its "
                        "consumer's, after a killed controller) with the controlword's R bit "
                        "instead of refusing it, once the cause is understood; as --set "
                        "hardware.reset_faults=true (docs/canopen.md)")


def add_set_arg(p: argparse.ArgumentParser) -> None:
    """``--set FILE.key.path=VALUE``, any number of times, into ``args.overrides`` (for
    load_config's ``overrides``), and ``--profile NAME``, one of them; :func:`add_config_args`
    includes both."""
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="FILE.key.path=VALUE",
                   help=f"set a config value as if written in FILE.yaml ({', '.join(CONFIG_FILES)}"
                        "; gains: the gain set in use), VALUE in YAML, e.g. "
                        "runtime.rate_hz=1000; several allowed, the last of a key wins")
    p.add_argument("--profile", action=_ProfileAction, metavar="NAME",
                   help="the devices' profile: ehs (the DBC's frame map) or a directory of "
                        "the config, e.g. canopen (docs/canopen.md); as --set "
                        "hardware.profile=NAME")


def add_config_args(p: argparse.ArgumentParser) -> None:
    """``--config DIR``, ``--gains FILE`` and ``--set FILE.key.path=VALUE``; read them with
    :func:`config_from_args`."""
    p.add_argument("--config", metavar="DIR", default=None,
                   help="config directory (default: the package's config/)")
    p.add_argument("--gains", metavar="FILE", default=None,
                   help="gain-set YAML (default: DIR/gains/default.yaml)")
    add_set_arg(p)


def config_from_args(args: argparse.Namespace) -> Config:
    """The config of ``--config``, ``--gains`` and ``--set`` (:func:`add_config_args`);
    ConfigError lists the problems."""
    return load_config(args.config, args.gains, overrides=args.overrides)


def set_args(overrides: Iterable[str]) -> list[str]:
    """``--set`` options that give another ``ehs-rt`` process the same overrides."""
    return [arg for override in overrides for arg in ("--set", override)]


def set_args_text(overrides: Iterable[str]) -> str:
    """The same as a command-line fragment, quoted for a shell, with a leading space; "" if
    none (so that a report of a run without overrides reads as it did before --set)."""
    args = set_args(overrides)
    return " " + shlex.join(args) if args else ""


def path_label(path: str | Path) -> str:
    """How a report names a file or directory: never a machine's absolute path when it is
    the package's config directory or lies in it (``config/...``) or under the current
    directory (relative to it); elsewhere as it is."""
    resolved = Path(path).resolve()
    config = Path(DEFAULT_CONFIG_DIR).resolve()
    if resolved == config:
        return "config"
    if config in resolved.parents:
        return "config/" + resolved.relative_to(config).as_posix()
    try:
        return resolved.relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return str(resolved)


def format_window_table(metrics: dict[str, dict[str, float]], in_mm: bool = False,
                        end_s: float | None = None) -> str:
    """max |y1-y2| and max |r-y| per evaluation window, one line each, in metres (or in mm,
    beside figures drawn in mm). A window that ends after the run does (``end_s``: its last
    row's time plus a period, the span the rows cover) is labelled with the span it holds,
    e.g. ``0-2 s (of 0-10)``: its maximum is not that of the whole window."""
    sync = metrics["sync_error_max_m"]
    track = metrics["tracking_error_max_m"]
    labels = {label: _window_span(label, end_s) for label in sync}
    width = max([10, *map(len, labels.values())])
    unit = "mm" if in_mm else "m"
    lines = [f"{'window':>{width}}  {'max |y1-y2| / ' + unit:>16}  {'max |r-y| / ' + unit:>14}"]
    for label, shown in labels.items():
        if in_mm:
            lines.append(f"{shown:>{width}}  {sync[label] * 1e3:>16.4f}  "
                         f"{track[label] * 1e3:>14.3f}")
        else:
            lines.append(f"{shown:>{width}}  {sync[label]:>16.3e}  {track[label]:>14.3e}")
    return "\n".join(lines)


def _window_span(label: str, end_s: float | None) -> str:
    """``label`` ("START-END", metrics.window_label) as the table shows it: "START-END s", or
    "START-end_s s (of START-END)" when the run ended inside the window."""
    start, _, end = label.partition("-")
    try:
        cut = end_s is not None and end_s < float(end) - 1e-9
    except ValueError:
        cut = False
    return f"{start}-{end_s:.3g} s (of {label})" if cut else f"{label} s"


def with_rate(config: Config, rate_hz: float | None) -> Config:
    """The config with another control rate (same range as runtime.yaml allows)."""
    if rate_hz is None:
        return config
    if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
        raise ValueError(f"--rate must be from {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g} Hz, "
                         f"got {rate_hz:g}")
    return replace(config, runtime=replace(config.runtime, rate_hz=rate_hz))


def add_loop_args(p: argparse.ArgumentParser) -> None:
    """The real-time setup of the loop, overriding runtime.yaml (run, bench --loop)."""
    p.add_argument("--fifo", type=int, default=None, metavar="PRIO",
                   help="SCHED_FIFO priority 1..99 (0: default scheduler; default: runtime.yaml)")
    p.add_argument("--cpus", default=None, metavar="LIST",
                   help="CPU affinity, e.g. 1 or 0,1 (default: runtime.yaml)")
    p.add_argument("--mlock", action="store_true", help="mlockall(MCL_CURRENT | MCL_FUTURE)")
    p.add_argument("--spin", type=float, default=None, metavar="S",
                   help="spin on the clock this long before each deadline")


def with_loop_flags(config: Config, args: argparse.Namespace) -> Config:
    """runtime.yaml's loop settings, with what the command line overrides (add_loop_args)."""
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


def injection(text: str) -> str:
    """An argparse type: ``text`` if it parses as a fault injection (config/inject.py)."""
    try:
        parse_injection(text)
    except InjectionError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_inject_arg(p: argparse.ArgumentParser, where: str) -> None:
    """``--inject KIND:TARGET@TIME[:ARGS]``, any number of times (run, sim-node)."""
    p.add_argument("--inject", action="append", type=injection, default=[],
                   metavar="KIND:TARGET@TIME[:ARGS]",
                   help=f"inject a fault into {where}, e.g. drop:position1@2.0; several "
                        "allowed (docs/safety.md lists the kinds)")


def add_executor_args(p: argparse.ArgumentParser | argparse._ArgumentGroup, what: str) -> None:
    """``--workers W`` and ``--executor dask://HOST:PORT`` of a sweep (ehs_rt.apps.executor
    .execute takes them); ``what`` names the sweep's pieces of work in the help."""
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="processes (default: every usable CPU; 1: this process only)")
    p.add_argument("--executor", default=None, metavar="dask://HOST:PORT",
                   help=f"run the {what} on a dask.distributed scheduler ({DASK_HINT})")
