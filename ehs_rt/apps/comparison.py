"""The paper's comparison: every case with the three controllers, offline, and its claim.

Shared by ``ehs-rt reproduce`` (the tables and figures) and ``reproduce --robustness`` (the
same comparison on perturbed plants).
"""

from __future__ import annotations

from ehs_rt.config.schema import Config
from ehs_rt.record import RunRecord
from ehs_rt.sim.offline import simulate

CONTROLLER_ORDER = ("pid", "pid_prop", "pid_rise")
# The paper's two test cases (Section V): what the comparison runs unless told otherwise;
# cases.yaml holds more (other trajectories, for ehs-rt evaluate's scenarios).
PAPER_CASES = ("sine", "square")


def run_comparison(config: Config, cases: tuple[str, ...] | None = None
                   ) -> tuple[dict[str, dict[str, dict[str, float]]],
                              dict[str, dict[str, RunRecord]]]:
    """The paper's cases (or ``cases``) with the three controllers: ({case: {controller:
    {window: max |y1-y2|}}}, {case: {controller: RunRecord}})."""
    table: dict[str, dict[str, dict[str, float]]] = {}
    runs: dict[str, dict[str, RunRecord]] = {}
    for case in cases or PAPER_CASES:
        table[case] = {}
        runs[case] = {}
        for controller in CONTROLLER_ORDER:
            result = simulate(config, case, controller)
            runs[case][controller] = result
            table[case][controller] = result.metrics(config.runtime.windows_s)[
                "sync_error_max_m"]
    return table, runs


def claim_holds(table: dict[str, dict[str, dict[str, float]]],
                windows: tuple[str, ...] = ("10-30", "30-50"), margin: float = 0.2) -> bool:
    """The paper's headline: pid_rise below pid and pid_prop, and >= margin below pid."""
    for case in table.values():
        for w in windows:
            rise = case["pid_rise"][w]
            if not (rise < case["pid_prop"][w] and rise <= (1 - margin) * case["pid"][w]):
                return False
    return True
