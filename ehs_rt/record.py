"""The telemetry schema and the run record, shared by offline and real-time runs.

One row per control period: the values at t_k and the command sent then. Kernels write rows
by column name through the ``COL_*`` constants (numba reads module-level ints as
compile-time constants); Python code uses :data:`TEL`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehs_rt import signals
from ehs_rt.metrics import saturated_fraction, sync_and_tracking

TEL_COLUMNS = (
    "time_s", "reference_m",
    "position1_m", "position2_m", "velocity1_m_s", "velocity2_m_s",
    "p1_cyl1_pa", "p2_cyl1_pa", "p1_cyl2_pa", "p2_cyl2_pa",
    "internal_force_n", "command1_v", "command2_v", "force_adjust_v", "e_f",
    "setpoint_m",  # what a PLC's set-point frame carried (source can; NaN: none, or no PLC)
)
TEL = {name: j for j, name in enumerate(TEL_COLUMNS)}
N_TEL = len(TEL_COLUMNS)
COL_TIME_S = TEL["time_s"]
COL_REFERENCE_M = TEL["reference_m"]
COL_POSITION1_M = TEL["position1_m"]
COL_POSITION2_M = TEL["position2_m"]
COL_VELOCITY1_M_S = TEL["velocity1_m_s"]
COL_VELOCITY2_M_S = TEL["velocity2_m_s"]
COL_P1_CYL1_PA = TEL["p1_cyl1_pa"]
COL_P2_CYL1_PA = TEL["p2_cyl1_pa"]
COL_P1_CYL2_PA = TEL["p1_cyl2_pa"]
COL_P2_CYL2_PA = TEL["p2_cyl2_pa"]
COL_INTERNAL_FORCE_N = TEL["internal_force_n"]
COL_COMMAND1_V = TEL["command1_v"]
COL_COMMAND2_V = TEL["command2_v"]
COL_FORCE_ADJUST_V = TEL["force_adjust_v"]
COL_E_F = TEL["e_f"]
COL_SETPOINT_M = TEL["setpoint_m"]
# The telemetry column of each measurement slot (ehs_rt.signals order); the load cell's
# force_n is recorded as internal_force_n.
SIGNAL_COLUMNS = np.array([TEL["internal_force_n" if name == "force_n" else name]
                           for name in signals.SIGNAL_NAMES], dtype=np.int64)
# A real-time run records two more per cycle: its state (index into the runtime's state
# names) and the cause code of the latched fault (ehs_rt.safety.CAUSES, 0: none).
SAFETY_COLUMNS = ("state", "fault_code")


def n_periods(duration_s: float, period_s: float) -> int:
    """Control periods in a run of duration_s (rounded, so 50 s at 5 ms is 10,000)."""
    return max(1, round(duration_s / period_s))


@dataclass
class RunRecord:
    """What a run produced: one telemetry row per period, and what produced it."""

    case: str
    controller: str
    gains: str
    period_s: float
    telemetry: np.ndarray  # (n, N_TEL); columns named in TEL_COLUMNS

    def column(self, name: str) -> np.ndarray:
        return self.telemetry[:, TEL[name]]

    def metrics(self, windows_s: tuple[tuple[float, float], ...]) -> dict[str, dict[str, float]]:
        return sync_and_tracking(self.column("time_s"), self.column("reference_m"),
                                 self.column("position1_m"), self.column("position2_m"),
                                 windows_s)

    def valve_saturated_fraction(self, limits_v: tuple[float, float]) -> float:
        """The share of rows in which either valve command is at its limit."""
        return saturated_fraction(self.telemetry[:, [COL_COMMAND1_V, COL_COMMAND2_V]],
                                  np.asarray(limits_v))

    def save_npz(self, path: str | Path) -> None:
        """One array per telemetry column, plus what produced them, into exactly ``path``
        (numpy given a name would add ``.npz`` to it: a file other than the one named)."""
        with open(path, "wb") as f:
            np.savez_compressed(
                f, **{name: self.column(name) for name in TEL_COLUMNS},
                case=self.case, controller=self.controller, gains=self.gains,
                period_s=self.period_s)
