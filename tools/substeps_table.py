#!/usr/bin/env python3
"""Evidence for ``substeps: auto`` (ehs_rt/plant/stability.py): for each coupling stiffness
and control rate, the substeps auto chooses, the fewest that are stable at all, and how far
the run with auto's count is from a run with 100 substeps.

    python tools/substeps_table.py [--config DIR] [--reference 100]

Prints a Markdown table (docs/paper-notes.md, section 8 quotes it). Deviations, worst over
the cases sine / pid, sine / pid_rise and square / pid_rise: "windows" is the largest
relative difference of a per-window max |y1 - y2| or max |r - y| (the numbers of Tables II
and III), "force" the largest difference of the internal force over the run relative to
its peak, "position" the largest difference of y1 or y2 in metres.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ehs_rt import record as rec  # noqa: E402
from ehs_rt.config import Config, load_config  # noqa: E402
from ehs_rt.plant.stability import step_need, substeps_for  # noqa: E402
from ehs_rt.sim.offline import simulate  # noqa: E402

STIFFNESS_N_M = (1e3, 1e5, 1e6, 1e7, 1e8)
RATES_HZ = (100.0, 200.0, 1000.0)
RUNS = (("sine", "pid"), ("sine", "pid_rise"), ("square", "pid_rise"))
METRICS = ("sync_error_max_m", "tracking_error_max_m")


def deviations(config: Config, substeps: int, reference: int) -> tuple[float, float, float]:
    """(windows, force, position) of the module docstring, worst over RUNS."""
    windows = force = position = 0.0
    ref_config = replace(config, plant=replace(config.plant, substeps=reference))
    run_config = replace(config, plant=replace(config.plant, substeps=substeps))
    y = [rec.COL_POSITION1_M, rec.COL_POSITION2_M]
    f = rec.COL_INTERNAL_FORCE_N
    for case, controller in RUNS:
        ref = simulate(ref_config, case, controller)
        run = simulate(run_config, case, controller)
        m_ref = ref.metrics(config.runtime.windows_s)
        m_run = run.metrics(config.runtime.windows_s)
        windows = max(windows, *(abs(m_run[k][w] / m_ref[k][w] - 1.0)
                                 for k in METRICS for w in m_ref[k]))
        force = max(force, float(np.abs(run.telemetry[:, f] - ref.telemetry[:, f]).max()
                                 / np.abs(ref.telemetry[:, f]).max()))
        position = max(position, float(np.abs(run.telemetry[:, y] - ref.telemetry[:, y]).max()))
    return windows, force, position


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=None, help="config directory (default: config/)")
    parser.add_argument("--reference", type=int, default=100, help="substeps of the reference")
    args = parser.parse_args()
    base = load_config(args.config)
    base = replace(base, plant=replace(base.plant, substeps="auto"))
    print("| k_c / N/m | rate / Hz | fastest mode / rad/s | stable from | auto | windows | "
          "force | position / m |")
    print("|---|---|---|---|---|---|---|---|")
    for stiffness in STIFFNESS_N_M:
        plant = replace(base.plant, coupling=replace(base.plant.coupling,
                                                     stiffness_n_m=stiffness))
        for rate in RATES_HZ:
            config = replace(base, plant=plant, runtime=replace(base.runtime, rate_hz=rate))
            need = step_need(plant, config.period_s)
            n = substeps_for(plant, config.period_s)
            windows, force, position = deviations(config, n, args.reference)
            k_c = f"{stiffness:.0e}".replace("e+0", "e")
            print(f"| {k_c} | {rate:g} | {need.fastest_rad_s:.0f} | {need.stable_from} | {n} "
                  f"| {100 * windows:.2g} % | {100 * force:.2g} % | {position:.1e} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
