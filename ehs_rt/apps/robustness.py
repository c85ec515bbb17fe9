"""``ehs-rt reproduce --robustness``: the three-controller comparison on perturbed plants.

Each draw multiplies the per-cylinder parameters that Table I gives twice (B, β_e and C_l of
each cylinder) and the coupling stiffness k_c by independent factors, uniform in
[1 - spread, 1 + spread] (default ±30 %), drawn from ``--seed``; the controllers keep the
nominal gains and know nothing of the perturbation. On each perturbed plant the comparison of
``ehs-rt reproduce`` runs as it is (:func:`ehs_rt.apps.comparison.run_comparison`: pid, pid_prop,
pid_rise, every case), and the improvement of each controller over pid is
100 (1 - e / e_pid) per case and window, e = max |y1 - y2|.

The report gives, per case, controller and window, the median and the 5th / 95th percentiles
of that improvement over the draws, the share of draws where the controller beats pid, and the
share where the paper's headline claim (:func:`ehs_rt.apps.comparison.claim_holds`) holds.
The draws are made in this process before anything runs, and each draw's result depends on
its factors only, so the JSON is the same for the same seed however the draws are spread
over processes or machines (``--workers``, ``--executor`` as in ``ehs-rt tune``).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ehs_rt.apps.comparison import CONTROLLER_ORDER, claim_holds, run_comparison
from ehs_rt.apps.executor import execute, portable, split
from ehs_rt.apps.options import add_executor_args, set_args_text
from ehs_rt.config.schema import Config, PlantConfig
from ehs_rt.progress import Progress

# (name in the report, cylinder index or None for the coupling, field)
PERTURBED = (
    ("B1", 0, "viscous_damping_n_s_m"),
    ("B2", 1, "viscous_damping_n_s_m"),
    ("beta_e1", 0, "bulk_modulus_pa"),
    ("beta_e2", 1, "bulk_modulus_pa"),
    ("C_l1", 0, "leakage_m5_n_s"),
    ("C_l2", 1, "leakage_m5_n_s"),
    ("k_c", None, "stiffness_n_m"),
)
COMPARED = tuple(c for c in CONTROLLER_ORDER if c != "pid")
FIGURE = "robustness-improvement.png"


def draw_factors(draws: int, seed: int, spread: float) -> np.ndarray:
    """(draws, len(PERTURBED)) factors, uniform in [1 - spread, 1 + spread]."""
    if not 0.0 <= spread < 1.0:
        raise ValueError(f"--spread takes a fraction from 0 to < 100 %, got {100 * spread:g} %")
    if draws < 1:
        raise ValueError(f"--draws takes a number >= 1, got {draws}")
    return np.random.default_rng(seed).uniform(1.0 - spread, 1.0 + spread,
                                               size=(draws, len(PERTURBED)))


def perturbed_plant(plant: PlantConfig, factors: np.ndarray) -> PlantConfig:
    """``plant`` with each parameter of PERTURBED multiplied by its factor."""
    cylinders = [dict() for _ in plant.cylinders]
    coupling = {}
    for (_name, cyl, field), factor in zip(PERTURBED, factors, strict=True):
        if cyl is None:
            coupling[field] = getattr(plant.coupling, field) * float(factor)
        else:
            cylinders[cyl][field] = getattr(plant.cylinders[cyl], field) * float(factor)
    return replace(plant, coupling=replace(plant.coupling, **coupling),
                   cylinders=tuple(replace(c, **ch)
                                   for c, ch in zip(plant.cylinders, cylinders, strict=True)))


@dataclass(frozen=True)
class DrawChunk:
    config: Config  # portable(): picklable
    draws: tuple[tuple[int, tuple[float, ...]], ...]  # (draw index, factors)

    def __len__(self) -> int:
        return len(self.draws)


def run_draws(chunk: DrawChunk) -> list[tuple[int, dict]]:
    """(draw index, {case: {controller: {window: max |y1-y2|}}}) for each draw."""
    out = []
    for index, factors in chunk.draws:
        plant = perturbed_plant(chunk.config.plant, np.array(factors))
        table, _runs = run_comparison(replace(chunk.config, plant=plant))
        out.append((index, table))
    return out


def improvement(table: dict, case: str, controller: str, window: str) -> float:
    """Percent reduction of max |y1 - y2| against pid (positive: better than pid)."""
    return 100.0 * (1.0 - table[case][controller][window] / table[case]["pid"][window])


def summarize(tables: list[dict]) -> dict:
    """{case: {controller: {window: {median, p5, p95, beats_pid_share}}}} over the draws."""
    summary: dict = {}
    first = tables[0]
    for case, by_controller in first.items():
        summary[case] = {}
        for controller in COMPARED:
            summary[case][controller] = {}
            for window in by_controller["pid"]:
                values = np.array([improvement(t, case, controller, window) for t in tables])
                summary[case][controller][window] = {
                    "median_pct": float(np.median(values)),
                    "p5_pct": float(np.percentile(values, 5)),
                    "p95_pct": float(np.percentile(values, 95)),
                    "min_pct": float(values.min()),
                    "beats_pid_share": float(np.mean(values > 0.0)),
                }
    return summary


def _ranks(values: np.ndarray) -> np.ndarray:
    """Ranks from 0, ties sharing their mean rank."""
    ranks = np.empty(len(values))
    ranks[np.argsort(values, kind="stable")] = np.arange(len(values))
    _unique, inverse = np.unique(values, return_inverse=True)
    return (np.bincount(inverse, ranks) / np.bincount(inverse))[inverse]


def sensitivity(factors: np.ndarray, tables: list[dict], names: list[str] | None = None,
                controller: str = "pid_rise") -> dict:
    """{case: {window: {parameter: Spearman rank correlation of the controller's improvement
    with that parameter's factor}}}: which perturbation moves the result."""
    out: dict = {}
    for case, by_controller in tables[0].items():
        out[case] = {}
        for window in by_controller["pid"]:
            gain = _ranks(np.array([improvement(t, case, controller, window) for t in tables]))
            out[case][window] = {}
            for j, name in enumerate(names or doc_names()):
                x = _ranks(factors[:, j])
                spread = gain.std() * x.std()
                out[case][window][name] = (float(np.mean((x - x.mean()) * (gain - gain.mean()))
                                                 / spread) if spread > 0 else 0.0)
    return out


def robustness(config: Config, out_dir: Path | None = None, *, draws: int = 200, seed: int = 0,
               spread: float = 0.3, workers: int | None = None, executor: str | None = None,
               figures: bool = True, progress: bool = True) -> dict:
    """Run the study; write robustness.json, robustness.md and the figure into ``out_dir``
    (if given). Returns the JSON document."""
    factors = draw_factors(draws, seed, spread)
    items = [(i, tuple(float(f) for f in row)) for i, row in enumerate(factors)]
    cfg = portable(config)
    # The nominal comparison in this process first: warms numba here, so forked workers
    # start warm.
    nominal, _ = run_comparison(config)

    def make_chunks(slots: int) -> list[DrawChunk]:
        return [DrawChunk(cfg, tuple(part)) for part in split(items, slots)]

    results = dict(execute(run_draws, make_chunks, workers=workers, executor_spec=executor,
                           progress=Progress(draws, "robustness", unit="draws",
                                             enabled=progress),
                           warm=(cfg, next(iter(cfg.cases)))))
    tables = [results[i] for i in range(draws)]
    doc = {
        "what": "improvement of each controller over pid, 100 (1 - e / e_pid), e = max "
                "|y1 - y2| per window, on plants whose parameters are scaled by factors "
                "uniform in [1 - spread, 1 + spread]",
        "seed": seed,
        "draws": draws,
        "spread": spread,
        "gains": config.gains.name,
        "overrides": list(config.overrides),  # --set FILE.key.path=VALUE, as given
        "parameters": doc_names(),
        "nominal": nominal,
        "nominal_claim_holds": claim_holds(nominal),
        "claim_holds_share": float(np.mean([claim_holds(t) for t in tables])),
        "summary": summarize(tables),
        "sensitivity_pid_rise": sensitivity(factors, tables),
        "runs": [{"factors": dict(zip(doc_names(), f, strict=True)), "table": t}
                 for (_i, f), t in zip(items, tables, strict=True)],
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "robustness.json").write_text(json.dumps(doc, indent=1) + "\n")
        names = []
        if figures:
            try:
                figure(out_dir / FIGURE, doc)
                names.append(FIGURE)
            except ImportError as exc:
                print(f"figure skipped: {exc} (pip install 'ehs-rt[figures]')",
                      file=sys.stderr)
        (out_dir / "robustness.md").write_text(report_md(doc, names))
    return doc


def doc_names() -> list[str]:
    return [name for name, _c, _f in PERTURBED]


def report_md(doc: dict, figures: list[str]) -> str:
    lines = [
        "# Robustness of the comparison to plant parameters",
        "",
        f"Produced by `ehs-rt reproduce --robustness --draws {doc['draws']} --seed "
        f"{doc['seed']} --spread {100 * doc['spread']:g}{set_args_text(doc['overrides'])}` "
        f"with gain set `{doc['gains']}`: "
        f"{doc['draws']} plants whose {', '.join(doc['parameters'])} are each scaled by a "
        f"factor uniform in [{1 - doc['spread']:g}, {1 + doc['spread']:g}]; the gains stay "
        "nominal.",
        "Improvement = 100 (1 - e / e_pid), e = max |y1 - y2| in the window (positive: better "
        "than pid). p5 / p95: 5th and 95th percentiles over the draws; 'beats pid': share of "
        "draws with a positive improvement.",
        "",
        f"The paper's headline claim (pid_rise below pid and pid_prop and >= 20 % below pid "
        f"in the 10-30 s and 30-50 s windows of both cases) holds on the nominal plant: "
        f"**{'yes' if doc['nominal_claim_holds'] else 'no'}**; on "
        f"**{100 * doc['claim_holds_share']:.1f} %** of the perturbed plants.",
        "",
    ]
    for case, by_controller in doc["summary"].items():
        lines += [f"## {case}", "",
                  "| controller | window | nominal | median | p5 | p95 | worst | beats pid |",
                  "|---|---|---:|---:|---:|---:|---:|---:|"]
        for controller, by_window in by_controller.items():
            for window, s in by_window.items():
                nominal = improvement(doc["nominal"], case, controller, window)
                lines.append(f"| {controller} | {window} s | {nominal:+.1f} % | "
                             f"{s['median_pct']:+.1f} % | {s['p5_pct']:+.1f} % | "
                             f"{s['p95_pct']:+.1f} % | {s['min_pct']:+.1f} % | "
                             f"{100 * s['beats_pid_share']:.1f} % |")
        lines.append("")
    names = doc["parameters"]
    lines += ["## What moves pid_rise's improvement", "",
              "Spearman rank correlation, over the draws, between each parameter's factor and "
              "pid_rise's improvement in the last window (+1: the larger the factor, the larger "
              "the improvement).", "",
              "| case | window | " + " | ".join(names) + " |",
              "|---|---|" + "---:|" * len(names)]
    for case, by_window in doc["sensitivity_pid_rise"].items():
        window = list(by_window)[-1]
        lines.append(f"| {case} | {window} s | "
                     + " | ".join(f"{by_window[window][n]:+.2f}" for n in names) + " |")
    lines.append("")
    lines += [f"![{name}]({name})" for name in figures]
    return "\n".join(lines) + "\n"


def figure(path: Path, doc: dict) -> None:
    """The improvement over pid per case and window, as box plots over the draws."""
    import matplotlib  # the optional 'figures' extra: only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(doc["summary"])
    fig, axes = plt.subplots(1, len(cases), figsize=(5.2 * len(cases), 4), squeeze=False)
    colors = {"pid_prop": "tab:orange", "pid_rise": "tab:green"}
    for ax, case in zip(axes[0], cases, strict=True):
        windows = list(doc["nominal"][case]["pid"])
        width = 0.35
        for k, controller in enumerate(COMPARED):
            data = [[improvement(run["table"], case, controller, w) for run in doc["runs"]]
                    for w in windows]
            pos = [j + (k - 0.5) * width for j in range(len(windows))]
            box = ax.boxplot(data, positions=pos, widths=width * 0.85, whis=(5, 95),
                             showfliers=True, patch_artist=True,
                             flierprops={"markersize": 2, "alpha": 0.5})
            for patch in box["boxes"]:
                patch.set_facecolor(colors[controller])
                patch.set_alpha(0.6)
            ax.plot(pos, [improvement(doc["nominal"], case, controller, w) for w in windows],
                    "kx", ms=7, label="nominal plant" if k == 0 else None)
            ax.plot([], [], "s", color=colors[controller], alpha=0.6, label=controller)
        ax.axhline(0, color="k", lw=0.8)
        ax.axhline(20, color="k", ls=":", lw=0.8, label="paper's claim: 20 %")
        ax.set_xticks(range(len(windows)), [f"{w} s" for w in windows])
        ax.set_ylabel("improvement over pid / %")
        ax.set_title(f"{case}: {doc['draws']} plants, ±{100 * doc['spread']:g} %")
        ax.grid(True, axis="y", alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
    fig.suptitle("max |y1 - y2| reduction vs pid (box: quartiles, whiskers: 5-95 %)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_summary(doc: dict) -> None:
    print(f"robustness: {doc['draws']} plants, ±{100 * doc['spread']:g} % on "
          f"{', '.join(doc['parameters'])}, seed {doc['seed']}; the claim holds on "
          f"{100 * doc['claim_holds_share']:.1f} % of them")
    print(f"{'case':>7} {'controller':>10} {'window':>7} {'median':>8} {'p5':>8} {'p95':>8} "
          f"{'beats pid':>10}")
    for case, by_controller in doc["summary"].items():
        for controller, by_window in by_controller.items():
            for window, s in by_window.items():
                print(f"{case:>7} {controller:>10} {window:>7} {s['median_pct']:>+7.1f}% "
                      f"{s['p5_pct']:>+7.1f}% {s['p95_pct']:>+7.1f}% "
                      f"{100 * s['beats_pid_share']:>9.1f}%")


# --- ehs-rt reproduce --robustness ---------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``reproduce --robustness`` on the reproduce parser."""
    g = p.add_argument_group("robustness (--robustness)")
    g.add_argument("--robustness", action="store_true",
                   help="instead of the tables: the comparison on randomly perturbed plants "
                        "(B, β_e, C_l per cylinder, k_c); writes robustness.json, .md, .png")
    g.add_argument("--draws", type=int, default=200, metavar="N", help="perturbed plants")
    g.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the draws")
    g.add_argument("--spread", type=float, default=30.0, metavar="PCT",
                   help="factors uniform in [1 - PCT/100, 1 + PCT/100] (default 30)")
    add_executor_args(g, "draws")


def run_from_args(config: Config, args: argparse.Namespace) -> int:
    """``reproduce --robustness``: the study into ``args.out``."""
    out_dir = Path(args.out)
    doc = robustness(config, out_dir, draws=args.draws, seed=args.seed,
                     spread=args.spread / 100.0, workers=args.workers, executor=args.executor,
                     figures=not args.no_figures)
    print_summary(doc)
    print(f"wrote {out_dir / 'robustness.json'}, {out_dir / 'robustness.md'}"
          + ("" if args.no_figures else f" and {out_dir / FIGURE}"))
    return 0
