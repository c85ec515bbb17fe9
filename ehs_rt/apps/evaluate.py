"""``ehs-rt evaluate``: every scenario of a suite with pid, pid_prop and pid_rise; the goals.

A suite (:mod:`ehs_rt.config.suite`; default ``scenarios.yaml`` of the config directory)
names scenarios: a case of cases.yaml on a config changed by ``set`` (what ``--set`` takes,
applied after the command's own ``--set``). Each scenario runs offline
(:func:`ehs_rt.sim.offline.simulate`) with each of the three controllers, one task per
(scenario, controller), in chunks on every core or a dask scheduler
(:mod:`ehs_rt.apps.executor`, as ``ehs-rt tune`` does). Per run, ``results.json`` has:

- ``sync_error_max_m`` / ``tracking_error_max_m``: max |y1 - y2| and max(|r - y1|, |r - y2|)
  in each evaluation window of runtime.yaml that the run reaches (a 12 s run has 0-10 and
  10-30; null where a window has no finite value), of the positions as the sensors read
  them (with ``sensors: frame_map``: noise and quantization included);
- ``valve_saturated_fraction``: the share of control cycles in which either valve command
  is at its limit (the smaller of the PID's output limit and the valve's input limit);
- ``diverged``: the run left the range where the loop is in control: a value not finite, a
  rod on an end stop of plant.yaml, or an internal force k_c (y1 - y2) + c_c (v1 - v2)
  beyond the largest force a cylinder can produce, (P_s - P_r) max(A1, A2) (1.4 kN on the
  default plant, where the runs of the shipped suite stay below 0.5 kN). A bound
  on the force rather than on |y1 - y2| scales with the coupling, which the suite varies by
  four decades: 10 mm is a poor but steady error at 3e3 N/m and a torn load at 1e7 N/m.

The goals (:func:`goal_verdict`) are reported in ``report.md``, not enforced: the exit status
is 0 when the evaluation ran, 2 for a bad suite or config.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ehs_rt.apps.comparison import CONTROLLER_ORDER
from ehs_rt.apps.executor import execute, portable, split, usable_cpus
from ehs_rt.apps.options import (
    add_config_args,
    add_executor_args,
    config_from_args,
    path_label,
    set_args_text,
)
from ehs_rt.config.schema import Config, ConfigError
from ehs_rt.config.suite import CLASSES, Scenario, load_suite
from ehs_rt.plant.stability import substeps_problem
from ehs_rt.progress import Progress
from ehs_rt.record import RunRecord
from ehs_rt.sim.offline import simulate

SUITE_FILE = "scenarios.yaml"  # in the config directory
FIGURE = "evaluate-improvement.png"
# The goals: the windows checked (each on its own), and the thresholds.
GOAL_WINDOWS = ("10-30", "30-50")
EXEMPT_BELOW_M = 10e-6  # pid's error below this in a window: no ratio is judged there
STIFF_FROM_N_M = 3e4  # goal 1 applies from this coupling stiffness on
SOFT_UP_TO_N_M = 1e4  # up to this: judged by tuning; reported here, marked soft
VS_PID = 0.20  # goal 1: pid_rise at least this far below pid
VS_PROP = 0.10  # and this far below pid_prop
SATURATED_MAX = 0.05  # valve saturated in fewer than this share of the cycles
TRACKING_ABOVE_PID_MAX = 0.10  # tracking error at most this much above pid's


# --- running -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Task:
    """One run: a scenario with one controller (picklable: the config is portable())."""

    index: int
    case: str
    controller: str
    duration_s: float
    sensors: str
    config: Config


def largest_force_n(config: Config) -> float:
    """The largest force either cylinder can produce: (P_s - P_r) times its larger area."""
    return max((c.supply_pressure_pa - c.return_pressure_pa) * max(c.area_cap_m2, c.area_rod_m2)
               for c in config.plant.cylinders)


def diverged(record: RunRecord, config: Config) -> bool:
    """Whether the run left the loop's control: a value not finite, a rod on an end stop,
    or an internal force |F_c| beyond what the cylinders can produce (largest_force_n)."""
    if not np.isfinite(record.telemetry).all():
        return True
    y1, y2 = record.column("position1_m"), record.column("position2_m")
    for y, cylinder in zip((y1, y2), config.plant.cylinders, strict=True):
        if (y <= cylinder.stroke_min_m).any() or (y >= cylinder.stroke_max_m).any():
            return True
    return bool(np.abs(record.column("internal_force_n")).max() > largest_force_n(config))


def run_summary(record: RunRecord, config: Config) -> dict:
    """The results.json entry of one run."""
    metrics = record.metrics(config.runtime.windows_s)
    return {
        "sync_error_max_m": _finite_or_none(metrics["sync_error_max_m"]),
        "tracking_error_max_m": _finite_or_none(metrics["tracking_error_max_m"]),
        "valve_saturated_fraction": record.valve_saturated_fraction(config.command_limits_v),
        "diverged": diverged(record, config),
    }


def _finite_or_none(by_window: dict[str, float]) -> dict[str, float | None]:
    # JSON has no NaN: a window without a finite value is null.
    return {w: (v if math.isfinite(v) else None) for w, v in by_window.items()}


def run_tasks(chunk: list[Task]) -> list[tuple[int, dict]]:
    """(task index, its results.json entry) for each task of the chunk."""
    out = []
    for task in chunk:
        record = simulate(task.config, task.case, task.controller, duration_s=task.duration_s,
                          sensors=task.sensors)
        out.append((task.index, run_summary(record, task.config)))
    return out


def check_plants(scenarios: Sequence[Scenario]) -> None:
    """ConfigError with every scenario whose plant cannot be simulated at its rate (too few
    RK4 substeps, :func:`ehs_rt.plant.stability.substeps_problem`), before anything runs:
    a worker's error would name no scenario."""
    problems = []
    for s in scenarios:
        problem = substeps_problem(s.config.plant, s.config.period_s,
                                   file=Path(s.config.directory) / "plant.yaml")
        if problem is not None:
            problems.append(f"{s.where}: {problem}")
    if problems:
        raise ConfigError(problems)


def run_suite(scenarios: Sequence[Scenario], *, workers: int | None = None,
              executor: str | None = None, progress: bool = True) -> dict:
    """Every scenario with every controller: {"scenarios": {name: {controller: entry}}}."""
    check_plants(scenarios)
    tasks = []
    for scenario in scenarios:
        config = portable(scenario.config)
        for controller in CONTROLLER_ORDER:
            tasks.append(Task(len(tasks), scenario.case, controller, scenario.duration_s,
                              scenario.sensors, config))
    # One period in this process first: compiles numba here (or loads its disk cache), so
    # forked workers start warm.
    first = tasks[0]
    simulate(first.config, first.case, "pid", duration_s=first.config.period_s)

    def make_chunks(slots: int) -> list[list[Task]]:
        return split(tasks, slots)

    bar = Progress(len(tasks), "evaluate", unit="runs", enabled=progress)
    results = dict(execute(run_tasks, make_chunks, workers=workers, executor_spec=executor,
                           progress=bar, warm=(first.config, first.case)))
    bar.close()
    doc: dict = {"scenarios": {}}
    for scenario in scenarios:
        doc["scenarios"][scenario.name] = {}
    for task in tasks:
        name = scenarios[task.index // len(CONTROLLER_ORDER)].name
        doc["scenarios"][name][task.controller] = results[task.index]
    return doc


# --- the goals -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Verdict:
    """The goals on one scenario (:func:`goal_verdict`)."""

    coupling_n_m: float
    regime: str  # "stiff" (goal 1 applies), "soft" (judged by tuning) or "between"
    windows: tuple[str, ...]  # the goal windows the runs reach
    exempt: tuple[str, ...]  # of those, where pid's error is below EXEMPT_BELOW_M
    vs_pid: dict[str, float]  # 1 - e_rise / e_pid per window (positive: pid_rise lower)
    vs_prop: dict[str, float]  # 1 - e_rise / e_prop
    tracking_vs_pid: dict[str, float]  # t_rise / t_pid - 1 (positive: pid_rise higher)
    goal1: bool | None  # None: does not apply (coupling below STIFF_FROM_N_M) or no window
    goal2: bool | None  # None: no window to judge (every one exempt, or none reached)
    failures: tuple[str, ...] = field(default=())  # what broke a goal, one line each


def window_error(run: dict, metric: str, window: str) -> float:
    """One run's ``metric`` (a key of a results.json run) in ``window``, m: a window without
    a finite value counts as an unbounded error."""
    value = run[metric].get(window)
    return math.inf if value is None else float(value)


def _improvement(rise: float, other: float) -> float:
    if math.isinf(other):
        return 1.0 if math.isfinite(rise) else math.nan
    return 1.0 - rise / other if other > 0 else math.nan


def goal_verdict(runs: dict[str, dict], coupling_n_m: float) -> Verdict:
    """The goals on one scenario, from its results.json entry ({controller: entry}) and its
    coupling stiffness k_c (from its config, after its overrides). "Error" is max |y1 - y2|
    in each of GOAL_WINDOWS, each window judged on its own; a window where pid's error is
    below EXEMPT_BELOW_M is exempt from the ratios.

    1. k_c >= STIFF_FROM_N_M: pid_rise >= VS_PID below pid and >= VS_PROP below pid_prop,
       no divergence, valve saturated in < SATURATED_MAX of the cycles, tracking error at
       most TRACKING_ABOVE_PID_MAX above pid's.
    2. Any k_c: pid_rise's error not above pid's, and pid_rise not diverged where pid did
       not diverge.
    Soft couplings (k_c <= SOFT_UP_TO_N_M) are judged by tuning: goal 1 does not apply.
    """
    pid, prop, rise = (runs[c] for c in CONTROLLER_ORDER)
    regime = ("stiff" if coupling_n_m >= STIFF_FROM_N_M
              else "soft" if coupling_n_m <= SOFT_UP_TO_N_M else "between")
    windows = tuple(w for w in GOAL_WINDOWS if w in pid["sync_error_max_m"])
    sync, track = "sync_error_max_m", "tracking_error_max_m"
    e_pid, e_prop, e_rise = ({w: window_error(run, sync, w) for w in windows}
                             for run in (pid, prop, rise))
    exempt = tuple(w for w in windows if e_pid[w] < EXEMPT_BELOW_M)
    judged = [w for w in windows if w not in exempt]
    vs_pid = {w: _improvement(e_rise[w], e_pid[w]) for w in windows}
    vs_prop = {w: _improvement(e_rise[w], e_prop[w]) for w in windows}
    tracking = {w: window_error(rise, track, w) / window_error(pid, track, w) - 1.0
                for w in windows}
    if not windows:
        return Verdict(coupling_n_m, regime, windows, exempt, vs_pid, vs_prop, tracking,
                       None, None, ("no goal window: the runs end before 10 s",))
    broken: dict[int, list[str]] = {1: [], 2: []}  # what broke each goal

    def check(goal: int, windows_broken: list[str], text: str) -> None:
        if windows_broken:
            broken[goal].append(f"goal {goal}: {text} in {', '.join(windows_broken)} s")

    check(2, [w for w in judged if not e_rise[w] <= e_pid[w]], "above pid")
    if rise["diverged"] and not pid["diverged"]:
        broken[2].append("goal 2: pid_rise diverged, pid did not")
    goal2 = None if not judged else not broken[2]
    goal1 = None
    if regime == "stiff":
        check(1, [w for w in judged if not e_rise[w] <= (1.0 - VS_PID) * e_pid[w]],
              f"less than {100 * VS_PID:g} % below pid")
        check(1, [w for w in judged if not e_rise[w] <= (1.0 - VS_PROP) * e_prop[w]],
              f"less than {100 * VS_PROP:g} % below pid_prop")
        if rise["diverged"]:
            broken[1].append("goal 1: pid_rise diverged")
        if not rise["valve_saturated_fraction"] < SATURATED_MAX:
            broken[1].append(f"goal 1: valve saturated in "
                             f"{100 * rise['valve_saturated_fraction']:.1f} % of the cycles "
                             f"(not < {100 * SATURATED_MAX:g} %)")
        check(1, [w for w in windows if not tracking[w] <= TRACKING_ABOVE_PID_MAX],
              f"tracking error more than {100 * TRACKING_ABOVE_PID_MAX:g} % above pid's")
        goal1 = not broken[1]
    return Verdict(coupling_n_m, regime, windows, exempt, vs_pid, vs_prop, tracking,
                   goal1, goal2, (*broken[1], *broken[2]))


def _pct(fraction: float) -> str:
    return "n/a" if math.isnan(fraction) else f"{100 * fraction:+.1f} %"


def verdicts(scenarios: Sequence[Scenario], doc: dict) -> dict[str, Verdict]:
    """goal_verdict of every scenario of the results."""
    return {s.name: goal_verdict(doc["scenarios"][s.name], s.config.plant.coupling.stiffness_n_m)
            for s in scenarios}


def summary_line(found: dict[str, Verdict]) -> str:
    """How many scenarios meet each goal."""
    stiff = [v for v in found.values() if v.regime == "stiff" and v.goal1 is not None]
    judged = [v for v in found.values() if v.goal2 is not None]
    soft = sum(v.regime == "soft" for v in found.values())
    exempt = sum(v.goal2 is None for v in found.values())
    return (f"goal 1 (k_c >= {STIFF_FROM_N_M:g} N/m) holds on {sum(v.goal1 for v in stiff)} "
            f"of {len(stiff)} scenarios; goal 2 (pid_rise not above pid) on "
            f"{sum(v.goal2 for v in judged)} of {len(judged)}"
            + (f" ({exempt} exempt)" if exempt else "")
            + f"; {soft} soft (k_c <= {SOFT_UP_TO_N_M:g} N/m, see tuning)")


# --- the report ----------------------------------------------------------------------------

def _mark(value: bool | None, verdict: Verdict, goal: int) -> str:
    if goal == 1 and verdict.regime == "soft":
        return "soft, see tuning"
    if value is None:
        return "exempt" if goal == 2 and verdict.windows else "—"
    return "✓" if value else "✗"


def _cells(values: dict[str, float], verdict: Verdict, exempt_applies: bool = True) -> str:
    return " / ".join("exempt" if exempt_applies and w in verdict.exempt else _pct(values[w])
                      for w in verdict.windows) or "—"


def _ordered(scenarios: Sequence[Scenario]) -> list[Scenario]:
    """By class (in CLASSES' order, unlabelled last), then as the suite lists them."""
    rank = {c: i for i, c in enumerate(CLASSES)}
    return sorted(scenarios, key=lambda s: rank.get(s.label, len(CLASSES)))


def report_md(scenarios: Sequence[Scenario], doc: dict, found: dict[str, Verdict], *,
              command: str, gains: str, figures: Sequence[str]) -> str:
    lines = [
        "# Scenario evaluation",
        "",
        f"Produced by `{command}` with gain set `{gains}`: {len(scenarios)} scenarios, each "
        f"with {', '.join(CONTROLLER_ORDER)}; per run the numbers are in `results.json`.",
        "",
        f"Error = max |y1 - y2| in each of the {' and '.join(GOAL_WINDOWS)} s windows, each "
        "window judged on its own. 'vs pid' / 'vs pid_prop': how much lower pid_rise's error "
        "is, 100 (1 - e_rise / e_other), per window (positive: pid_rise better); 'tracking': "
        "pid_rise's max |r - y| against pid's (positive: pid_rise higher). Windows where "
        f"pid's error is below {EXEMPT_BELOW_M * 1e6:g} µm are exempt from the ratios.",
        "",
        f"- **Goal 1**, every scenario with coupling k_c >= {STIFF_FROM_N_M:g} N/m: pid_rise "
        f">= {100 * VS_PID:g} % below pid and >= {100 * VS_PROP:g} % below pid_prop, no "
        f"divergence, valve saturated in < {100 * SATURATED_MAX:g} % of the cycles, tracking "
        f"error at most {100 * TRACKING_ABOVE_PID_MAX:g} % above pid's.",
        "- **Goal 2**, every scenario: pid_rise's error not above pid's (and pid_rise not "
        "diverged where pid did not).",
        f"- Soft couplings (k_c <= {SOFT_UP_TO_N_M:g} N/m) are judged by tuning (`ehs-rt "
        "tune` on that plant), not here: reported and marked soft.",
        "",
        f"**Summary: {summary_line(found)}.**",
        "",
        f"| scenario | class | k_c / N/m | pid error / µm ({' / '.join(GOAL_WINDOWS)} s) | "
        "vs pid | vs pid_prop | valve sat. | tracking | goal 1 | goal 2 |",
        "|---|---|---:|---:|---:|---:|---:|---:|:---:|:---:|",
    ]
    for s in _ordered(scenarios):
        v = found[s.name]
        runs = doc["scenarios"][s.name]
        pid_um = " / ".join(_um(runs["pid"]["sync_error_max_m"].get(w)) for w in v.windows)
        sat = 100 * runs["pid_rise"]["valve_saturated_fraction"]
        flags = "".join(f" ({c} diverged)" for c in CONTROLLER_ORDER if runs[c]["diverged"])
        lines.append(
            f"| {s.name}{flags} | {s.label or '—'} | {v.coupling_n_m:.3g} | {pid_um or '—'} | "
            f"{_cells(v.vs_pid, v)} | {_cells(v.vs_prop, v)} | {sat:.1f} % | "
            f"{_cells(v.tracking_vs_pid, v, exempt_applies=False)} | {_mark(v.goal1, v, 1)} | "
            f"{_mark(v.goal2, v, 2)} |")
    failing = [(s, found[s.name]) for s in _ordered(scenarios) if found[s.name].failures]
    if failing:
        lines += ["", "## What broke a goal", ""]
        for s, v in failing:
            lines.append(f"- **{s.name}**: " + "; ".join(v.failures))
    lines += ["", "## The scenarios", "",
              "| scenario | case | duration | sensors | set |", "|---|---|---:|---|---|"]
    for s in _ordered(scenarios):
        overrides = ", ".join(f"`{o}`" for o in s.overrides) or "—"
        lines.append(f"| {s.name} | {s.case} | {s.duration_s:g} s | {s.sensors} | "
                     f"{overrides} |")
    if figures:
        lines += ["", *[f"![{name}]({name})" for name in figures]]
    return "\n".join(lines) + "\n"


def _um(value: float | None) -> str:
    return "—" if value is None else f"{value * 1e6:.1f}"


def _worst(values: dict[str, float], verdict: Verdict) -> float | None:
    """The smallest improvement over the windows judged (None: none judged; NaN: one could
    not be compared)."""
    judged = [values[w] for w in verdict.windows if w not in verdict.exempt]
    if not judged:
        return None
    return math.nan if any(math.isnan(x) for x in judged) else min(judged)


def figure(path: Path, scenarios: Sequence[Scenario], found: dict[str, Verdict]) -> None:
    """Horizontal bars per scenario: pid_rise's improvement over pid and over pid_prop in
    its worst judged window, with the goal lines; a dot at each bar's end keeps a bar of
    nearly zero length visible, and a bar beyond the axis is cut there with its value."""
    import matplotlib  # the optional 'figures' extra: only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ordered = _ordered(scenarios)
    n = len(ordered)
    fig, ax = plt.subplots(figsize=(8.5, 1.2 + 0.32 * n))
    series = (("vs_pid", "vs pid", "tab:blue", VS_PID),
              ("vs_prop", "vs pid_prop", "tab:orange", VS_PROP))
    low, high = -100.0, 100.0
    height = 0.38
    for k, (attr, label, color, goal) in enumerate(series):
        for j, s in enumerate(ordered):
            v = found[s.name]
            y = j + (k - 0.5) * height
            value = _worst(getattr(v, attr), v)
            if value is None or math.isnan(value):
                ax.text(0, y, "exempt" if value is None else "n/a", va="center", ha="left",
                        fontsize=6, color=color)
                continue
            shown = min(max(100 * value, low), high)
            ax.barh(y, shown, height=height * 0.9, color=color, alpha=0.55 if
                    v.regime == "soft" else 0.9, label=label if j == 0 else None)
            ax.plot(shown, y, "o", color=color, ms=3)
            if shown != 100 * value:
                ax.text(shown, y, f" {100 * value:+.0f} %", va="center",
                        ha="left" if shown < 0 else "right", fontsize=6)
        ax.axvline(100 * goal, color=color, ls="--", lw=1,
                   label=f"goal 1: {100 * goal:g} % below {label.split()[-1]}")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(range(n), [f"{s.name} ({s.label or '—'})"
                             + (" [soft]" if found[s.name].regime == "soft" else "")
                             for s in ordered], fontsize=7)
    ax.set_ylim(n - 0.5, -0.5)
    ax.set_xlim(low - 5, high + 5)
    ax.set_xlabel("max |y1 - y2| of pid_rise below the other's / % (worst window judged)")
    ax.grid(True, axis="x", alpha=0.3)
    ax.set_title("pid_rise against pid and pid_prop per scenario (light: soft coupling)",
                 fontsize=9)
    fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=7)
    fig.tight_layout(rect=(0, 0.45 / (1.2 + 0.32 * n), 1, 1))  # the legend below
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- the command ---------------------------------------------------------------------------

def print_summary(scenarios: Sequence[Scenario], found: dict[str, Verdict]) -> None:
    print(f"{'scenario':<28} {'class':<10} {'k_c N/m':>8} {'vs pid':>17} "
          f"{'vs pid_prop':>17} {'g1':>4} {'g2':>6}")
    for s in _ordered(scenarios):
        v = found[s.name]
        print(f"{s.name:<28} {s.label or '-':<10} {v.coupling_n_m:>8.2g} "
              f"{_cells(v.vs_pid, v):>17} {_cells(v.vs_prop, v):>17} "
              f"{_mark(v.goal1, v, 1).replace('soft, see tuning', 'soft'):>4} "
              f"{_mark(v.goal2, v, 2):>6}")
    print(summary_line(found))


def select(scenarios: Sequence[Scenario], names: str | None) -> tuple[Scenario, ...]:
    """The scenarios named in ``names`` (NAME,NAME), in the suite's order; all if None."""
    if names is None:
        return tuple(scenarios)
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    known = {s.name for s in scenarios}
    unknown = [n for n in wanted if n not in known]
    if unknown or not wanted:
        raise ValueError(f"--scenarios: unknown {', '.join(map(repr, unknown)) or 'none given'}"
                         f" (known: {', '.join(s.name for s in scenarios)})")
    return tuple(s for s in scenarios if s.name in wanted)


def cmd_evaluate(args: argparse.Namespace) -> int:
    config = config_from_args(args)  # the command's own config errors, before the suite's
    suite = Path(args.suite) if args.suite else Path(config.directory) / SUITE_FILE
    scenarios = select(load_suite(suite, args.config, args.gains, config.overrides),
                       args.scenarios)
    start = time.perf_counter()
    doc = run_suite(scenarios, workers=args.workers, executor=args.executor,
                    progress=not args.quiet)
    wall_s = time.perf_counter() - start
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(doc, indent=1) + "\n")
    found = verdicts(scenarios, doc)
    names = []
    if not args.no_figures:
        try:
            figure(out_dir / FIGURE, scenarios, found)
            names.append(FIGURE)
        except ImportError as exc:
            print(f"figure skipped: {exc} (pip install 'ehs-rt[figures]')", file=sys.stderr)
    command = (f"ehs-rt evaluate --suite {path_label(suite)}{set_args_text(config.overrides)}"
               + (f" --scenarios {args.scenarios}" if args.scenarios else ""))
    (out_dir / "report.md").write_text(report_md(scenarios, doc, found, command=command,
                                                 gains=config.gains.name, figures=names))
    print_summary(scenarios, found)
    workers = args.executor or (usable_cpus() if args.workers is None else args.workers)
    print(f"{len(scenarios) * len(CONTROLLER_ORDER)} runs in {wall_s:.1f} s on {workers} "
          f"worker(s); wrote {out_dir / 'results.json'}, {out_dir / 'report.md'}"
          + "".join(f", {out_dir / n}" for n in names))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``evaluate`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser(
        "evaluate", help="every scenario of a suite with pid, pid_prop and pid_rise; "
                         "results.json, report.md with the goals, a figure",
        description=(
            "Run every scenario of a suite (default: DIR/scenarios.yaml of --config) with "
            "pid, pid_prop and pid_rise offline, in parallel, and write DIR/results.json, "
            "report.md and a figure. Per run: max |y1-y2| and max |r-y| per window of "
            "runtime.yaml; valve_saturated_fraction, the share of cycles with either command "
            "at its limit; diverged, a value not finite, a rod on an end stop, or an internal "
            "force beyond the largest a cylinder can produce, (Ps - Pr) max(A1, A2). A "
            "scenario's `set` applies after --set. Goals (report.md; error = max |y1-y2| in "
            "each of the 10-30 s and 30-50 s windows; windows where pid is below 10 um "
            "exempt from the ratios): 1. coupling >= 3e4 N/m: pid_rise >= 20 % below pid "
            "and >= 10 % below pid_prop, not diverged, valve saturated in < 5 % of the "
            "cycles, tracking at most 10 % above pid's; 2. every scenario: pid_rise not "
            "above pid; couplings <= 1e4 N/m are marked soft (judged by ehs-rt tune). "
            "Exit status 0 when the evaluation ran (goals are reported, not enforced), 2 for "
            "a bad suite or config. docs/evaluate.md has the details."))
    add_config_args(p)
    p.add_argument("--suite", metavar="FILE", default=None,
                   help=f"the scenario suite (default: DIR/{SUITE_FILE} of --config)")
    p.add_argument("--scenarios", metavar="NAME,NAME", default=None,
                   help="run only these scenarios of the suite")
    p.add_argument("--out", metavar="DIR", default="out/evaluate",
                   help="where results.json, report.md and the figure go (default: out/evaluate)")
    add_executor_args(p, "simulations")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=cmd_evaluate)
