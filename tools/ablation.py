#!/usr/bin/env python3
"""What each term of pid_rise contributes: the ablation table of docs/ablation.md.

    python tools/ablation.py [--config DIR] [--gains FILE] [--out docs/ablation.md]

pid_rise's law is u_F = -kr e_f - ∫(kr k1 e_f + K sign(e_f)) dt (eq. 16 with k2 = kr). Each
variant switches terms off in the controller's parameter vector, everything else unchanged:
default; K = 0; k2 = 0 (no u_F2); integral only (k2 = 0, K = 0); sign only (k2 = 0, no
kr k1 integral). A second table runs the whole law on the other e_f sources. Each runs on the
nominal plant and on plants with an unequal external load, written as `--set` overrides; the
figure is max |y1 - y2| over 10-50 s, and its ratio to pid's.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ehs_rt.config import load_config  # noqa: E402
from ehs_rt.control import layout  # noqa: E402
from ehs_rt.control.controllers import controller_vector  # noqa: E402
from ehs_rt.sim.offline import simulate  # noqa: E402

SCENARIOS = {
    "nominal, sine": ("sine", ()),
    "nominal, square": ("square", ()),
    "100 N on cylinder 1, sine": ("sine", ("plant.cylinder1.disturbance_constant_n=100",)),
    "-200 N on cylinder 2, square": ("square", ("plant.cylinder2.disturbance_constant_n=-200",)),
    "200 N 0.5 Hz sine load on cylinder 1, sine": (
        "sine", ("plant.cylinder1.disturbance_amplitude_n=200",
                 "plant.cylinder1.disturbance_frequency_hz=0.5")),
    "coupling 3e4 N/m, 100 N on cylinder 1, sine": (
        "sine", ("plant.coupling.stiffness_n_m=3e4",
                 "plant.cylinder1.disturbance_constant_n=100")),
}
VARIANTS = {
    "default": {},
    "K = 0": {layout.FA_K_V_S: 0.0},
    "k2 = 0": {layout.FA_K2_V_N: 0.0},
    "integral only": {layout.FA_K2_V_N: 0.0, layout.FA_K_V_S: 0.0},
    "sign only": {layout.FA_K2_V_N: 0.0, layout.FA_K1_1_S: 0.0},
}


def sync_10_50(record, windows) -> float:
    sync = record.metrics(windows)["sync_error_max_m"]
    return max(v for k, v in sync.items() if k != "0-10")


SOURCES = {"blended": "blended (default)", "hydraulic": "hydraulic (F_1 - F_2)",
           "coupling": "load cell alone"}


def table(config_dir: Path | None, gains: Path | None, columns: dict[str, str],
          vector) -> list[str]:
    """One row per scenario, one column per variant: max |y1 - y2| of pid_rise, with its
    ratio to pid's; ``vector(config, column)`` gives the controller vector of a column."""
    lines = ["| scenario | pid / mm | " + " | ".join(columns.values()) + " |",
             "|---|---:|" + "---:|" * len(columns)]
    for name, (case, sets) in SCENARIOS.items():
        config = load_config(config_dir, gains, overrides=sets)
        windows = config.runtime.windows_s
        pid = sync_10_50(simulate(config, case, "pid"), windows)
        cells = []
        for column in columns:
            c = vector(config, column)
            err = sync_10_50(simulate(config, case, "pid_rise", controller_vec=c), windows)
            cells.append(f"{err * 1e3:.4f} ({err / pid:.2f})")
        lines.append(f"| {name} | {pid * 1e3:.4f} | " + " | ".join(cells) + " |")
    return lines


def term_vector(config, column: str):
    c = controller_vector("pid_rise", config.gains, config.plant.cylinders)
    for index, value in VARIANTS[column].items():
        c[index] = value
    return c


def source_vector(config, column: str):
    fa = replace(config.gains.force_adjust, source=column)
    return controller_vector("pid_rise", replace(config.gains, force_adjust=fa),
                             config.plant.cylinders)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--gains", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None, help="write the table into this file")
    args = ap.parse_args(argv)
    terms = table(args.config, args.gains, {v: v for v in VARIANTS}, term_vector)
    sources = table(args.config, args.gains, SOURCES, source_vector)
    text = ("## The terms (blended e_f)\n\n" + "\n".join(terms)
            + "\n\n## The signal (all terms, the same gains)\n\n" + "\n".join(sources))
    print(text)
    if args.out is not None:
        args.out.write_text(HEADER + text + "\n" + FOOTER)
        print(f"wrote {args.out}")
    return 0


HEADER = """# Ablation: what each term of pid_rise does

`python tools/ablation.py --out docs/ablation.md` (default gains). Cells: max |y1 - y2| over
the 10-30 s and 30-50 s windows in mm, and in brackets its ratio to pid's. pid_rise is
u_F = -kr e_f - ∫(kr k1 e_f + K sign(e_f)) dt on the blended e_f; each column switches terms
off in the controller's parameter vector, nothing else. The second table keeps every term
and gain and changes what e_f is measured from. A cell above 10 (ratio) is a loop that does
not settle: the load cell alone, fed back at these gains, excites the coupled mode.

"""
FOOTER = """
See docs/paper-notes.md, section 3, for what the columns say.
"""

if __name__ == "__main__":
    sys.exit(main())
