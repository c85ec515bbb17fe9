"""``ehs-rt plot RUN``: the figures a control engineer asks for first, from one run's telemetry.

RUN is a run directory (``ehs-rt run --run-dir DIR``), its ``telemetry.ehst`` file, or the
``.npz`` of ``ehs-rt run/simulate --out`` (the TEL columns only: no states, faults or timing).
The figures are built first as matplotlib Figures (:func:`build_figures`, so tests look at
their axes and lines) and then written as PNG, SVG or PDF files (:func:`save_figures`):

``run-positions``  reference and both positions       ``run-tracking``  r - y1, r - y2
``run-sync``       y1 - y2                            ``run-force``     internal force
``run-commands``   valve commands (and u_F)           ``run-pressures`` the four chambers
``run-timing``     wake-up latency and work histograms (log counts), overruns marked
``run-summary``    one page: the key panels and a text box (case, controller, gains,
                   cycles, max |y1 - y2| per window, timing p50 / p99, faults)

Every time plot shades the runtime's states (configured / active / fault / stopping) and
marks each fault with a vertical line at its cycle, labelled with the cause, and draws the
config's limits that concern it (:class:`Limits`: valve ±limit and u_F3's, the pressure
limit and the supply, the synchronization limit, the soft stroke); a limit far off the
curves is named in a corner instead of squeezing them.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import textwrap
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ehs_rt.apps.options import add_set_arg, format_window_table
from ehs_rt.apps.runfile import RunData, RunFileError, add_run_arg, cause_name, load_run, tell_notes
from ehs_rt.config import ConfigError, load_config
from ehs_rt.config.schema import Config
from ehs_rt.loop.stats import summarize_us
from ehs_rt.metrics import sync_and_tracking
from ehs_rt.runtime import STATE_NAMES

if TYPE_CHECKING:  # matplotlib is the 'figures' extra: imported where figures are built
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

FIGURES = ("positions", "tracking", "sync", "force", "commands", "pressures", "timing",
           "summary")
FILE_PREFIX = "run-"
FORMATS = ("png", "svg", "pdf")
STATE_COLORS = {"configured": "gold", "active": "tab:green", "fault": "tab:red",
                "stopping": "tab:gray"}
STATE_ALPHA = {"active": 0.06}  # the normal state: barely tinted; the others 0.15
FAULT_COLOR = "tab:red"
AXIS_STYLE = ({"color": "tab:blue"}, {"color": "tab:orange", "ls": "--"})  # cylinder 1, 2


@dataclass(frozen=True)
class Limits:
    """The lines a panel draws beside its curves: what the config allows (docs/safety.md,
    plant.yaml's valve limit and supply, the gains' u_F3 limit)."""

    valve_limit_v: tuple[float, float]  # per cylinder, ±
    uf3_limit_v: float
    supply_pressure_pa: float
    pressure_max_pa: float
    sync_error_max_m: float
    soft_stroke_m: tuple[float, float]
    source: str  # which config they come from, for the legend

    @classmethod
    def from_config(cls, config: Config) -> Limits:
        c1, c2 = config.plant.cylinders
        safety = config.safety
        return cls((c1.valve_limit_v, c2.valve_limit_v), config.gains.force_adjust.uf3_limit_v,
                   max(c1.supply_pressure_pa, c2.supply_pressure_pa), safety.pressure_max_pa,
                   safety.sync_error_max_m,
                   (safety.soft_stroke_min_m, safety.soft_stroke_max_m), str(config.directory))


LIMIT_STYLE = {"color": "tab:red", "lw": 0.8, "ls": ":", "alpha": 0.8}


def _limit_lines(ax: Axes, values: list[float], label: str, style: dict | None = None) -> None:
    """Horizontal lines at ``values`` (one legend entry), without widening the y range more
    than a margin beyond the curves: a limit far off the data is named, not drawn."""
    lo, hi = ax.get_ylim()
    span = hi - lo
    shown = [v for v in values if lo - 0.5 * span <= v <= hi + 0.5 * span]
    for j, v in enumerate(shown):
        ax.axhline(v, label=label if j == 0 else "_nolegend_", gid=f"limit:{label}",
                   **(style or LIMIT_STYLE))
    if len(shown) < len(values):
        far = ", ".join(f"{v:g}" for v in values if v not in shown)
        notes = [t for t in ax.texts if t.get_gid() == "limit-note"]  # stacked, not overlaid
        ax.text(0.99, 0.02 + 0.06 * len(notes), f"{label} at {far} (off the scale)",
                transform=ax.transAxes, fontsize=7, ha="right", va="bottom",
                color=LIMIT_STYLE["color"], gid="limit-note")


# --- loading ------------------------------------------------------------------------------

# --- what the figures mark ------------------------------------------------------------------

@dataclass(frozen=True)
class FaultMark:
    time_s: float
    code: int
    cause: str


def fault_marks(run: RunData) -> list[FaultMark]:
    """Each fault of the run: the first row whose fault_code is set (or changes to another
    code), e.g. after a reset."""
    if not run.has("fault_code"):
        return []
    code = np.nan_to_num(run["fault_code"]).astype(int)
    previous = np.concatenate(([0], code[:-1]))
    starts = np.flatnonzero((code != 0) & (code != previous))
    return [FaultMark(float(run.time_s[i]), int(code[i]), cause_name(run, int(code[i])))
            for i in starts]


def state_spans(run: RunData) -> list[tuple[float, float, str]]:
    """(start, end, state name) of every stretch of rows in one state."""
    if not run.has("state") or len(run) == 0:
        return []
    names = run.meta.get("states") or STATE_NAMES
    state = np.nan_to_num(run["state"], nan=-1).astype(int)
    t = run.time_s
    edges = np.flatnonzero(np.diff(state)) + 1
    bounds = np.concatenate(([0], edges, [len(state)]))
    period = run.period_s if np.isfinite(run.period_s) else 0.0
    spans = []
    for a, b in pairwise(bounds):
        s = state[a]
        name = names[s] if 0 <= s < len(names) else f"state {s}"
        end = float(t[b]) if b < len(t) else float(t[-1]) + period
        spans.append((float(t[a]), end, name))
    return spans


def overrun_rows(run: RunData) -> np.ndarray:
    """Indices of the cycles that ended past the next deadline: the scheduler then skips at
    least one cycle, so the next row's cycle number jumps (rows read consecutively)."""
    if not run.has("wake_latency_s") or len(run) < 2 or run.meta.get("lockstep"):
        return np.zeros(0, dtype=int)
    cycle = np.round(run.time_s / run.period_s).astype(np.int64)
    jump = np.diff(cycle) > 1
    if run.row_index is not None:  # rows lost between two file rows are not overruns
        jump &= np.diff(run.row_index) == 1
    return np.flatnonzero(jump)


# --- panels -----------------------------------------------------------------------------------

def _decorate(ax: Axes, run: RunData, faults: list[FaultMark],
              spans: list[tuple[float, float, str]], legend: bool = True) -> None:
    """The common part of every time plot: state shading, fault lines, grid, labels."""
    from matplotlib.transforms import blended_transform_factory  # the optional 'figures' extra

    # In the legend only when the run changed state (a run active throughout says so in
    # its summary).
    shaded: set[str] = set() if len({name for _, _, name in spans}) > 1 else {"all"}
    for start, end, name in spans:
        ax.axvspan(start, end, color=STATE_COLORS.get(name, "tab:purple"), lw=0,
                   alpha=STATE_ALPHA.get(name, 0.15),
                   label="_nolegend_" if shaded & {name, "all"} else f"state: {name}")
        shaded.add(name)
    top = blended_transform_factory(ax.transData, ax.transAxes)
    for f in faults:
        ax.axvline(f.time_s, color=FAULT_COLOR, lw=1.2, ls="--",
                   label=f"fault at {f.time_s:.3f} s: {f.cause}")
        ax.text(f.time_s, 0.97, f" {f.cause}", transform=top, color=FAULT_COLOR, fontsize=7,
                rotation=90, ha="right", va="top")
    t = run.time_s
    if len(t) > 1:
        ax.set_xlim(t[0], t[-1])
    ax.set_xlabel("time / s")
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(loc="best", fontsize=7)


def panel_positions(ax: Axes, run: RunData, limits: Limits | None = None) -> None:
    t = run.time_s
    ax.plot(t, run["reference_m"], color="k", lw=1.0, label="reference r")
    ax.plot(t, run["position1_m"], lw=1.0, label="y1", **AXIS_STYLE[0])
    ax.plot(t, run["position2_m"], lw=1.0, label="y2", **AXIS_STYLE[1])
    if limits is not None:
        _limit_lines(ax, list(limits.soft_stroke_m), "soft stroke limit")
    ax.set_ylabel("position / m")
    ax.set_title("reference and positions")


def panel_tracking(ax: Axes, run: RunData, limits: Limits | None = None) -> None:
    t, r = run.time_s, run["reference_m"]
    ax.plot(t, (r - run["position1_m"]) * 1e3, lw=1.0, label="r - y1", **AXIS_STYLE[0])
    ax.plot(t, (r - run["position2_m"]) * 1e3, lw=1.0, label="r - y2", **AXIS_STYLE[1])
    ax.set_ylabel("tracking error / mm")
    ax.set_title("tracking errors")


def panel_sync(ax: Axes, run: RunData, limits: Limits | None = None) -> None:
    ax.plot(run.time_s, (run["position1_m"] - run["position2_m"]) * 1e3, color="tab:purple",
            lw=1.0, label="y1 - y2")
    if limits is not None:
        mm = limits.sync_error_max_m * 1e3
        _limit_lines(ax, [-mm, mm], "sync_error_max_m")
    ax.set_ylabel("y1 - y2 / mm")
    ax.set_title("synchronization error")


def panel_force(ax: Axes, run: RunData, limits: Limits | None = None) -> None:
    ax.plot(run.time_s, run["internal_force_n"], color="tab:brown", lw=1.0,
            label="internal force")
    ax.set_ylabel("internal force / N")
    ax.set_title("internal force (load cell)")


def panel_commands(ax: Axes, run: RunData, limits: Limits | None = None) -> None:
    t = run.time_s
    ax.plot(t, run["command1_v"], lw=1.0, label="u1 (valve 1)", **AXIS_STYLE[0])
    ax.plot(t, run["command2_v"], lw=1.0, label="u2 (valve 2)", **AXIS_STYLE[1])
    force_adjust = (np.isfinite(run["force_adjust_v"]).any()
                    and bool(np.nanmax(np.abs(run["force_adjust_v"]))))
    if force_adjust:
        ax.plot(t, run["force_adjust_v"], color="tab:green", lw=0.8,
                label="u_F (force adjustment)")
    if limits is not None:
        valve = sorted({v for lim in limits.valve_limit_v for v in (-lim, lim)})
        _limit_lines(ax, valve, "valve limit ±V")
        if force_adjust:
            _limit_lines(ax, [-limits.uf3_limit_v, limits.uf3_limit_v], "uf3_limit_v",
                         {**LIMIT_STYLE, "color": "tab:green", "ls": "-."})
    ax.set_ylabel("valve command / V")
    ax.set_title("valve commands")


# Colour by chamber, line by cylinder (1 wide and light, 2 thin and dashed on top): the two
# cylinders run close together, and both stay visible.
PRESSURES = (("p1_cyl1_pa", "cyl. 1 cap P1", {"color": "tab:blue", "lw": 2.2, "alpha": 0.5}),
             ("p2_cyl1_pa", "cyl. 1 rod P2", {"color": "tab:green", "lw": 2.2, "alpha": 0.5}),
             ("p1_cyl2_pa", "cyl. 2 cap P1", {"color": "tab:blue", "lw": 1.0, "ls": "--"}),
             ("p2_cyl2_pa", "cyl. 2 rod P2", {"color": "tab:green", "lw": 1.0, "ls": "--"}))


def panel_pressures(ax: Axes, run: RunData, limits: Limits | None = None) -> None:
    for column, label, style in PRESSURES:
        ax.plot(run.time_s, run[column] / 1e6, label=label, **style)
    if limits is not None:
        _limit_lines(ax, [limits.pressure_max_pa / 1e6], "pressure_max_pa")
        _limit_lines(ax, [limits.supply_pressure_pa / 1e6], "supply P_s",
                     {**LIMIT_STYLE, "color": "0.3", "ls": "--"})
    ax.set_ylabel("chamber pressure / MPa")
    ax.set_title("chamber pressures")


TIME_PANELS = {"positions": panel_positions, "tracking": panel_tracking, "sync": panel_sync,
               "force": panel_force, "commands": panel_commands, "pressures": panel_pressures}


def _histogram(ax: Axes, run: RunData, column: str, label: str, color: str,
               overruns: np.ndarray) -> bool:
    """A log-log histogram of one timing column in µs; False when it has no samples."""
    values = run[column] * 1e6
    finite = values[np.isfinite(values) & (values > 0)]
    if finite.size == 0:
        return False
    lo, hi = finite.min(), max(finite.max(), run.period_s * 1e6 * 1.05)
    bins = np.geomspace(lo, hi * 1.001, 60) if hi > lo else np.array([lo * 0.9, lo * 1.1])
    ax.hist(finite, bins=bins, color=color, alpha=0.75, label=f"{label} ({finite.size})")
    late = values[overruns]
    late = late[np.isfinite(late) & (late > 0)]
    if late.size:
        ax.hist(late, bins=bins, color=FAULT_COLOR, alpha=0.9,
                label=f"overrun cycles ({late.size})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    return True


def panel_timing(ax: Axes, run: RunData, columns: tuple[tuple[str, str, str], ...]) -> None:
    """Histograms of the timing columns on one axes, the period T and the overruns marked."""
    overruns = overrun_rows(run)
    drawn = [label for column, label, color in columns
             if _histogram(ax, run, column, label, color, overruns)]
    lockstep_note = ("lockstep: no deadlines, no wake-up latency"
                     if run.meta.get("lockstep") else "")
    if not drawn:
        ax.set_title(" and ".join(label for _, label, _ in columns))
        ax.set_xticks([])
        ax.set_yticks([])
        ax.text(0.5, 0.5, lockstep_note or "no samples", ha="center", va="center",
                transform=ax.transAxes)
        return
    if lockstep_note and any(c == "wake_latency_s" for c, _, _ in columns):
        ax.text(0.02, 0.97, lockstep_note, fontsize=7, transform=ax.transAxes, va="top")
    ax.axvline(run.period_s * 1e6, color="k", ls="--", lw=1.0,
               label=f"period T = {run.period_s * 1e3:g} ms")
    ax.set_xlabel("time / µs")
    ax.set_ylabel("cycles (log)")
    ax.set_title(f"{' and '.join(drawn)}; overruns: {overruns.size}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=7)


TIMING_HISTOGRAMS = (("wake_latency_s", "wake-up latency", "tab:blue"),
                     ("work_s", "work", "tab:green"))


# --- the figures ------------------------------------------------------------------------------

def provenance_lines(meta: dict, width: int = 64) -> list[str]:
    """Where, when and how the run ran, from its telemetry file's record (format version 2;
    none for an older file or an .npz): start (UTC), host, version, recording, command."""
    run = meta.get("run")
    if not run:
        return []
    start = str(run.get("start_utc", "?")).replace("T", " ").split(".")[0]
    lines = [f"started {start} UTC on {run.get('host', '?')}, ehs-rt "
             f"{run.get('ehs_rt_version', '?')}"]
    if run.get("record_file"):
        lines.append(f"CAN recording: {Path(run['record_file']).name}")
    if run.get("command"):
        lines += textwrap.wrap(shlex.join(run["command"]), width, initial_indent="command: ",
                               subsequent_indent="  ", break_on_hyphens=False)
    return lines


def summary_text(run: RunData, windows_s: tuple[tuple[float, float], ...]) -> str:
    """The summary page's text: setup, cycles, per-window errors, timing, faults."""
    meta = run.meta
    t = run.time_s
    mode = " (lockstep)" if meta.get("lockstep") else ""
    lines = [f"case {meta.get('case', '?')}, controller {meta.get('controller', '?')}, "
             f"gains {meta.get('gains', '?')}{mode}",
             f"{run.source.name}: {len(run)} cycles, {t[0]:.3f} - {t[-1]:.3f} s, "
             f"T = {run.period_s * 1e3:g} ms"]
    lines += provenance_lines(meta)
    lines += run.notes
    if run.has("state"):
        names = meta.get("states") or STATE_NAMES
        codes, counts = np.unique(np.nan_to_num(run["state"], nan=-1).astype(int),
                                  return_counts=True)
        lines.append("cycles by state: " + ", ".join(
            f"{names[c] if 0 <= c < len(names) else c} {n}"
            for c, n in zip(codes, counts, strict=True)))
    metrics = sync_and_tracking(t, run["reference_m"], run["position1_m"], run["position2_m"],
                                windows_s)
    lines += ["", format_window_table(metrics, in_mm=True,
                                           end_s=float(t[-1]) + run.period_s)]
    if run.has("work_s"):
        lines += ["", f"{'timing / us':>16} {'p50':>9} {'p99':>9} {'max':>9}"]
        for column, label, _ in TIMING_HISTOGRAMS:
            s = summarize_us(run[column])
            lines.append(f"{label:>16}" + "".join(f" {s[k]:>9.1f}" if np.isfinite(s[k])
                                                  else f" {'-':>9}" for k in ("p50", "p99", "max")))
        lines.append(f"overruns {overrun_rows(run).size}" + (" (lockstep: no deadlines)"
                                                             if meta.get("lockstep") else ""))
    faults = fault_marks(run)
    lines.append("")
    lines += ([f"FAULT at t = {f.time_s:.3f} s: {f.cause} (code {f.code})" for f in faults]
              or (["faults: none"] if run.has("fault_code") else []))
    return "\n".join(lines)


def build_figures(run: RunData, windows_s: tuple[tuple[float, float], ...],
                  limits: Limits | None = None) -> dict[str, Figure]:
    """Every figure of the run, by name (FIGURES; no timing figure for an .npz), each time
    panel with the ``limits`` that concern it."""
    # matplotlib is the optional 'figures' extra: imported when figures are built.
    import matplotlib.pyplot as plt

    from ehs_rt.apps import figures  # noqa: F401  (the Agg backend, set where figures live)

    faults = fault_marks(run)
    spans = state_spans(run)
    title = f"{run.meta.get('case', '?')}, {run.meta.get('controller', '?')}"
    out: dict[str, Figure] = {}
    for name, panel in TIME_PANELS.items():
        fig, ax = plt.subplots(figsize=(7, 3.5))
        panel(ax, run, limits)
        ax.set_title(f"{title}: {ax.get_title()}")
        _decorate(ax, run, faults, spans)
        out[name] = fig
    has_timing = run.has("work_s")
    if has_timing:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
        for ax, column in zip(axes, TIMING_HISTOGRAMS, strict=True):
            panel_timing(ax, run, (column,))
        fig.suptitle(f"{title}: loop timing per cycle")
        out["timing"] = fig
    fig = plt.figure(figsize=(12, 13))
    grid = fig.add_gridspec(4, 2)
    for j, name in enumerate(("positions", "sync", "tracking", "force", "commands",
                              "pressures")):
        ax = fig.add_subplot(grid[j // 2, j % 2])
        TIME_PANELS[name](ax, run, limits)
        _decorate(ax, run, faults, spans, legend=j < 2 or name == "commands")
    if has_timing:
        panel_timing(fig.add_subplot(grid[3, 0]), run, TIMING_HISTOGRAMS)
        text_ax = fig.add_subplot(grid[3, 1])
    else:
        text_ax = fig.add_subplot(grid[3, :])
    text_ax.axis("off")
    text_ax.text(0.0, 1.0, summary_text(run, windows_s), family="monospace", fontsize=8.5,
                 va="top", ha="left", transform=text_ax.transAxes, gid="summary-text",
                 bbox={"boxstyle": "round", "facecolor": "whitesmoke", "alpha": 0.9})
    fig.suptitle(f"run summary: {title} ({run.source})")
    out["summary"] = fig
    return out


def save_figures(figures: dict[str, Figure], out_dir: str | Path,
                 file_format: str = "png") -> list[Path]:
    """Write each figure as out_dir/run-NAME.FORMAT (closing it); the paths written."""
    from ehs_rt.apps.figures import save_figure  # matplotlib: the optional 'figures' extra

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names: list[str] = []
    for name, fig in figures.items():
        save_figure(fig, out, f"{FILE_PREFIX}{name}.{file_format}", names)
    return [out / n for n in names]


# --- the command ------------------------------------------------------------------------------

def cmd_plot(args: argparse.Namespace) -> int:
    try:
        run = load_run(args.run)
    except RunFileError as exc:
        print(f"ehs-rt plot: {exc}", file=sys.stderr)
        return 2
    try:
        config = load_config(args.config, overrides=args.overrides)
    except ConfigError as exc:
        print("\n".join(exc.problems), file=sys.stderr)
        return 2
    try:  # the optional 'figures' extra: say how to install it, before any work
        import matplotlib  # noqa: F401
    except ImportError as exc:
        print(f"ehs-rt plot: {exc} (pip install 'ehs-rt[figures]')", file=sys.stderr)
        return 2
    tell_notes("plot", run)
    out_dir = Path(args.out) if args.out else run.source.parent
    limits = None if args.no_limits else Limits.from_config(config)
    figures = build_figures(run, config.runtime.windows_s, limits)
    for path in save_figures(figures, out_dir, args.format):
        print(path)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``plot`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser(
        "plot", help="figures of one run (PNG, SVG or PDF): positions, errors, force, commands, "
                     "pressures, timing, faults, and a one-page summary",
        description="Figures of a run directory (ehs-rt run --run-dir), its telemetry.ehst, "
                    "or an .npz of run/simulate --out. Prints the paths written.")
    add_run_arg(p)
    p.add_argument("--out", metavar="DIR", default=None,
                   help="where the figures go (default: beside the telemetry file)")
    p.add_argument("--config", metavar="DIR", default=None,
                   help="config directory for the evaluation windows and the limits drawn "
                        "(default: built-in)")
    p.add_argument("--format", choices=FORMATS, default="png",
                   help="file format of the figures (default: png; svg and pdf are vector)")
    p.add_argument("--no-limits", action="store_true",
                   help="draw no limit lines (valve, u_F3, pressure, supply, sync, stroke)")
    add_set_arg(p)
    p.set_defaults(func=cmd_plot)
