"""Offline simulation of one case with one controller, as fast as the machine runs it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehs_rt.config.schema import Config, PlantConfig
from ehs_rt.control import kernels as ck
from ehs_rt.control.controllers import controller_vector
from ehs_rt.control.trajectory import trajectory_vector
from ehs_rt.metrics import sync_and_tracking
from ehs_rt.plant.model import new_work, rk4_advance
from ehs_rt.plant.params import initial_state, plant_vector
from ehs_rt.sim.kernel import TEL, TEL_COLUMNS, run_closed_loop


@dataclass
class SimResult:
    case: str
    controller: str
    gains: str
    period_s: float
    telemetry: np.ndarray  # (n, len(TEL_COLUMNS)); columns named in TEL_COLUMNS

    def column(self, name: str) -> np.ndarray:
        return self.telemetry[:, TEL[name]]

    def metrics(self, windows_s: tuple[tuple[float, float], ...]) -> dict[str, dict[str, float]]:
        return sync_and_tracking(self.column("time_s"), self.column("reference_m"),
                                 self.column("position1_m"), self.column("position2_m"),
                                 windows_s)

    def save_npz(self, path: str | Path) -> None:
        """One array per telemetry column, plus what produced them."""
        np.savez_compressed(
            path, **{name: self.column(name) for name in TEL_COLUMNS},
            case=self.case, controller=self.controller, gains=self.gains,
            period_s=self.period_s)


def n_periods(duration_s: float, period_s: float) -> int:
    """Control periods in a run of duration_s (rounded, so 50 s at 5 ms is 10,000)."""
    return max(1, round(duration_s / period_s))


def simulate(config: Config, case: str, controller: str, duration_s: float | None = None,
             plant_vec: np.ndarray | None = None) -> SimResult:
    """Run ``case`` with ``controller`` offline; ``plant_vec`` overrides the configured plant
    (a perturbed copy, for instance)."""
    if case not in config.cases:
        raise ValueError(f"unknown case {case!r}; known: {', '.join(config.cases)}")
    spec = config.cases[case]
    period = config.period_s
    n = n_periods(duration_s if duration_s is not None else spec.duration_s, period)
    p = plant_vector(config.plant) if plant_vec is None else plant_vec
    c = controller_vector(controller, config.gains, config.plant.cylinders)
    tel = np.zeros((n, len(TEL_COLUMNS)))
    run_closed_loop(p, initial_state(config.plant), c, np.zeros(ck.N_CTRL_STATE),
                    trajectory_vector(spec.trajectory), period, config.plant.substeps, tel)
    return SimResult(case=case, controller=controller, gains=config.gains.name,
                     period_s=period, telemetry=tel)


def open_loop(plant: PlantConfig, command_v: np.ndarray, period_s: float, substeps: int = 1,
              state0: np.ndarray | None = None) -> np.ndarray:
    """The plant alone under valve commands command_v[k] (V, shape (n, 2)) held over period k:
    the state at every period boundary, row 0 being the initial state."""
    p = plant_vector(plant)
    x = initial_state(plant) if state0 is None else np.array(state0, dtype=float)
    work = new_work()
    states = np.empty((command_v.shape[0] + 1, len(x)))
    states[0] = x
    for k in range(command_v.shape[0]):
        rk4_advance(p, x, np.ascontiguousarray(command_v[k], dtype=float), k * period_s,
                    period_s, substeps, work)
        states[k + 1] = x
    return states
