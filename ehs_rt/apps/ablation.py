"""What each term of pid_rise contributes, and what its e_f source does: the ablation of
``ehs-rt reproduce`` (its report, section "Ablation").

pid_rise's law is u_F = -kr e_f - ∫(kr k1 e_f + K sign(e_f)) dt (eq. 16 with k2 = kr). Each
variant switches terms off in the controller's parameter vector, everything else unchanged:
default; K = 0; k2 = 0 (no u_F2); integral only (k2 = 0, K = 0); sign only (k2 = 0, no
kr k1 integral). A second table runs the whole law on the other e_f sources. Each runs on the
nominal plant and on plants with an unequal external load, written as `--set` overrides; the
figure is max |y1 - y2| over 10-50 s, and its ratio to pid's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from ehs_rt.config import Config, load_config
from ehs_rt.control import layout
from ehs_rt.control.controllers import controller_vector
from ehs_rt.record import RunRecord
from ehs_rt.sim.offline import simulate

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


def sync_10_50(record: RunRecord, windows: tuple[tuple[float, float], ...]) -> float:
    sync = record.metrics(windows)["sync_error_max_m"]
    return max(v for k, v in sync.items() if k != "0-10")


SOURCES = {"blended": "blended (default)", "hydraulic": "hydraulic (F_1 - F_2)",
           "coupling": "load cell alone"}


def table(config: Config, columns: dict[str, str],
          vector: Callable[[Config, str], np.ndarray]) -> list[str]:
    """One row per scenario, one column per variant: max |y1 - y2| of pid_rise, with its
    ratio to pid's; ``vector(config, column)`` gives the controller vector of a column. Each
    scenario's overrides come after ``config``'s own."""
    lines = ["| scenario | pid / mm | " + " | ".join(columns.values()) + " |",
             "|---|---:|" + "---:|" * len(columns)]
    for name, (case, sets) in SCENARIOS.items():
        scenario = replace(load_config(config.directory, overrides=(*config.overrides, *sets)),
                           gains=config.gains)
        windows = scenario.runtime.windows_s
        pid = sync_10_50(simulate(scenario, case, "pid"), windows)
        cells = []
        for column in columns:
            c = vector(scenario, column)
            err = sync_10_50(simulate(scenario, case, "pid_rise", controller_vec=c), windows)
            cells.append(f"{err * 1e3:.4f} ({err / pid:.2f})")
        lines.append(f"| {name} | {pid * 1e3:.4f} | " + " | ".join(cells) + " |")
    return lines


def term_vector(config: Config, column: str) -> np.ndarray:
    c = controller_vector("pid_rise", config.gains, config.plant.cylinders)
    for index, value in VARIANTS[column].items():
        c[index] = value
    return c


def source_vector(config: Config, column: str) -> np.ndarray:
    fa = replace(config.gains.force_adjust, source=column)
    return controller_vector("pid_rise", replace(config.gains, force_adjust=fa),
                             config.plant.cylinders)


def markdown(config: Config) -> list[str]:
    """The ablation section of the reproduce report."""
    return [
        "## Ablation: what each term of pid_rise does, and its e_f source",
        "",
        "Cells: max |y1 - y2| over the 10-30 s and 30-50 s windows in mm, and in brackets its",
        "ratio to pid's. pid_rise is u_F = -kr e_f - ∫(kr k1 e_f + K sign(e_f)) dt (eq. 16 with",
        "k2 = kr); each column of the first table switches terms off in the controller's",
        "parameter vector, nothing else. The second keeps every term and gain and changes what",
        "e_f is measured from; a ratio above 10 is a loop that does not settle (the load cell",
        "alone, fed back at these gains, excites the coupled mode). docs/paper-notes.md,",
        "sections 2-3, says what the tables show.",
        "",
        "### The terms (blended e_f)",
        "",
        *table(config, {v: v for v in VARIANTS}, term_vector),
        "",
        "### The signal (all terms, the same gains)",
        "",
        *table(config, SOURCES, source_vector),
        "",
    ]
