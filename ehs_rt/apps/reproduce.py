"""``ehs-rt reproduce``: the paper's comparison (Tables II-III, Figs. 3-8) on this model."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from ehs_rt.apps import ablation, robustness
from ehs_rt.apps.comparison import CONTROLLER_ORDER, claim_holds, run_comparison
from ehs_rt.apps.options import add_config_args, config_from_args, path_label, set_args_text
from ehs_rt.config.loader import load_gains
from ehs_rt.config.schema import Config

PAPER_LABELS = {"pid": "C1", "pid_prop": "C2", "pid_rise": "proposed"}
# Tables II (sine) and III (square) of the paper: max |y1 - y2| in m per window.
PAPER_TABLES = {
    "sine": {
        "pid": {"0-10": 1.14e-2, "10-30": 1.13e-2, "30-50": 1.13e-2},
        "pid_prop": {"0-10": 1.02e-2, "10-30": 1.09e-2, "30-50": 1.05e-2},
        "pid_rise": {"0-10": 9.76e-3, "10-30": 8.12e-3, "30-50": 7.93e-3},
    },
    "square": {
        "pid": {"0-10": 5.47e-2, "10-30": 5.09e-2, "30-50": 5.07e-2},
        "pid_prop": {"0-10": 6.16e-2, "10-30": 3.79e-2, "30-50": 3.71e-2},
        "pid_rise": {"0-10": 4.61e-2, "10-30": 2.75e-2, "30-50": 2.63e-2},
    },
}
PAPER_TABLE_NAME = {"sine": "Table II (case 1, sine)", "square": "Table III (case 2, square)"}
# The paper-like reading: a coupling near the oil column's stiffness (β A² (1/V1 + 1/V2) =
# 1.6e4 / 1.2e4 N/m for Table I's cylinders), where C1's errors come within x2-3 of the paper's.
PAPER_LIKE_STIFFNESS_N_M = 1.0e4


def _table_md(case: str, ours: dict[str, dict[str, float]],
              paper: dict[str, dict[str, float]] | None) -> list[str]:
    windows = list(ours[CONTROLLER_ORDER[0]])
    head = "| period |"
    rule = "|---|"
    for controller in CONTROLLER_ORDER:
        label = f"{PAPER_LABELS[controller]} ({controller})"
        head += f" {label} / m |"
        rule += "---:|"
        if paper:
            head += " paper / m | ours / paper |"
            rule += "---:|---:|"
    head += " proposed vs C1 | proposed vs C2 |"
    rule += "---:|---:|"
    if paper:
        head += " paper: proposed vs C1 |"
        rule += "---:|"
    lines = [head, rule]
    for w in windows:
        row = f"| {w} s |"
        for controller in CONTROLLER_ORDER:
            value = ours[controller][w]
            row += f" {value:.3e} |"
            if paper:
                ref = paper[controller].get(w)
                row += (f" {ref:.2e} | {value / ref:.3f} |" if ref else " | |")
        rise = ours["pid_rise"][w]
        row += (f" {100 * (1 - rise / ours['pid'][w]):+.1f} % |"
                f" {100 * (1 - rise / ours['pid_prop'][w]):+.1f} % |")
        if paper:
            row += f" {100 * (1 - paper['pid_rise'][w] / paper['pid'][w]):+.1f} % |"
        lines.append(row)
    return lines


def config_label(directory: str | Path) -> str:
    """How a report names its config directory (:func:`path_label`, with a slash when it is
    not an absolute path)."""
    label = path_label(directory)
    return label if Path(label).is_absolute() else label + "/"


def _case_tables(table: dict) -> list[str]:
    """A table per case, each under its paper table's name as a subsection."""
    lines: list[str] = []
    for case, ours in table.items():
        lines += [f"### {PAPER_TABLE_NAME.get(case, case)}", "",
                  *_table_md(case, ours, PAPER_TABLES.get(case)), ""]
    return lines


def paper_like(config: Config) -> Config:
    """``config`` with the coupling of the paper-like reading."""
    coupling = replace(config.plant.coupling, stiffness_n_m=PAPER_LIKE_STIFFNESS_N_M)
    return replace(config, plant=replace(config.plant, coupling=coupling))


def write_report(path: Path, config: Config, table: dict, paper_gains_table: dict | None,
                 figures: list[str], paper_like_table: dict | None = None,
                 ablation_lines: list[str] | None = None) -> None:
    lines = [
        "# Reproduction of the paper's Tables II and III",
        "",
        f"Produced by `ehs-rt reproduce{set_args_text(config.overrides)}` with the config in "
        f"`{config_label(config.directory)}` and gain set `{config.gains.name}`. "
        "Values are the maximum synchronization error max |y1 - y2| in each window, in metres;",
        "'proposed vs C1' is how much lower pid_rise's error is than pid's (positive = better).",
        "Why the absolute figures differ from the paper's (load coupling, e_f source, tuned "
        "gains) is in `docs/paper-notes.md`; the ratios compare each controller with the "
        "paper's value for the same controller and window.",
        "",
    ]
    for case, ours in table.items():
        paper = PAPER_TABLES.get(case)
        lines.append(f"## {PAPER_TABLE_NAME.get(case, case)}")
        lines.append("")
        lines.extend(_table_md(case, ours, paper))
        lines.append("")
    verdict = "holds" if claim_holds(table) else "does NOT hold"
    lines += [
        "## The headline claim",
        "",
        "pid_rise below both pid and pid_prop, and at least 20 % below pid, in the 10-30 s "
        f"and 30-50 s windows of both cases: **{verdict}** with gain set "
        f"`{config.gains.name}`.",
        "",
    ]
    if paper_gains_table is not None:
        verdict = "holds" if claim_holds(paper_gains_table) else "does NOT hold"
        lines += [
            "## With the paper's own gains (`config/gains/paper.yaml`)",
            "",
            "Same plant and cases; k2 = kr as eq. (17) implies. The claim "
            f"**{verdict}** with these gains"
            # gains.* sets the gain set in use (above), not this file.
            + (" (as written: the `--set gains.*` above are not applied to them)."
               if any(o.startswith("gains.") for o in config.overrides) else "."),
            "",
        ]
        lines += _case_tables(paper_gains_table)
    if paper_like_table is not None:
        verdict = "holds" if claim_holds(paper_like_table) else "does NOT hold"
        lines += [
            f"## The paper-like reading: coupling {PAPER_LIKE_STIFFNESS_N_M:g} N/m",
            "",
            "The same gains on a load whose stiffness is near the oil column's (1.2e4-1.6e4 N/m "
            "for Table I's cylinders), where the absolute errors come closer to the paper's "
            f"(`--set plant.coupling.stiffness_n_m={PAPER_LIKE_STIFFNESS_N_M:g}`). The claim "
            f"**{verdict}** there.",
            "",
        ]
        lines += _case_tables(paper_like_table)
    if ablation_lines:
        lines += ablation_lines
    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{name}]({name})" for name in figures]
        lines.append("")
    path.write_text("\n".join(lines))


def reproduce(config: Config, out_dir: Path, figures: bool = True,
              paper_gains: bool = True, file_format: str = "png") -> dict:
    """Run the comparison, write results.json, report.md and figures (as ``file_format``)
    into out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"reproducing with gain set '{config.gains.name}' into {out_dir}", flush=True)
    table, runs = run_comparison(config)
    (out_dir / "results.json").write_text(json.dumps(table, indent=2) + "\n")
    paper_table = None
    paper_file = Path(config.directory) / "gains" / "paper.yaml"
    if paper_gains and config.gains.name != "paper" and paper_file.is_file():
        paper_config = _with_gains(config, paper_file)
        paper_table, _ = run_comparison(paper_config)
        (out_dir / "results-paper-gains.json").write_text(
            json.dumps(paper_table, indent=2) + "\n")
    paper_like_table, _ = run_comparison(paper_like(config))
    (out_dir / "results-paper-like.json").write_text(json.dumps(paper_like_table, indent=2)
                                                      + "\n")
    names: list[str] = []
    if figures:
        try:  # matplotlib (imported by figures) is the optional 'figures' extra
            from ehs_rt.apps import figures as fig
        except ImportError as exc:
            print(f"figures skipped: {exc} (pip install 'ehs-rt[figures]')", file=sys.stderr)
        else:
            names = fig.comparison_figures(runs, out_dir, file_format)
    write_report(out_dir / "report.md", config, table, paper_table, names, paper_like_table,
                 ablation.markdown(config))
    _print_summary(table)
    print(f"wrote {out_dir / 'results.json'}, {out_dir / 'report.md'}"
          + (f" and {len(names)} figures" if names else ""))
    return table


def _with_gains(config: Config, gains_file: Path) -> Config:
    return replace(config, gains=load_gains(gains_file))


def _print_summary(table: dict) -> None:
    for case, ours in table.items():
        print(f"\n{case}: max |y1 - y2| / m")
        windows = list(ours[CONTROLLER_ORDER[0]])
        print(f"{'window':>8} " + " ".join(f"{c:>10}" for c in CONTROLLER_ORDER)
              + f" {'rise vs pid':>12}")
        for w in windows:
            values = [ours[c][w] for c in CONTROLLER_ORDER]
            gain = 100 * (1 - ours["pid_rise"][w] / ours["pid"][w])
            print(f"{w:>8} " + " ".join(f"{v:>10.3e}" for v in values) + f" {gain:>+11.1f}%")
    print()


def cmd_reproduce(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if args.robustness:
        return robustness.run_from_args(config, args)
    reproduce(config, Path(args.out), figures=not args.no_figures, file_format=args.format)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``reproduce`` (and its ``--robustness`` study) on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("reproduce",
                              help="Tables II-III and Figs. 3-8: both cases, three controllers")
    add_config_args(p)
    p.add_argument("--out", metavar="DIR", default="out/reproduce",
                   help="directory of results.json, report.md and the figures")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--format", choices=("png", "svg", "pdf"), default="png",
                   help="file format of the figures (default: png; svg and pdf are vector)")
    robustness.add_arguments(p)
    p.set_defaults(func=cmd_reproduce)
