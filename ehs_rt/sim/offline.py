"""Offline simulation of one case with one controller, as fast as the machine runs it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ehs_rt.config.schema import Config, PlantConfig
from ehs_rt.control import layout
from ehs_rt.control.controllers import controller_vector
from ehs_rt.control.trajectory import trajectory_vector
from ehs_rt.plant.model import new_work, rk4_advance
from ehs_rt.plant.params import initial_state, plant_vector
from ehs_rt.plant.stability import substeps_for
from ehs_rt.record import N_TEL, RunRecord, n_periods
from ehs_rt.sim.kernel import run_closed_loop
from ehs_rt.sim.sensors import FRAME_MAP, IDEAL, sensor_table


def simulate(config: Config, case: str, controller: str, duration_s: float | None = None,
             plant_vec: np.ndarray | None = None, *, sensors: str = IDEAL) -> RunRecord:
    """Run ``case`` with ``controller`` offline; ``plant_vec`` overrides the configured plant
    (a perturbed copy, for instance). ``sensors``: ``"ideal"`` (the state itself) or
    ``"frame_map"`` (what the sim node's frames carry: hardware.yaml's sim_node noise, seeded,
    then the DBC's resolution and range; :mod:`ehs_rt.sim.sensors`)."""
    if case not in config.cases:
        raise ValueError(f"unknown case {case!r}; known: {', '.join(config.cases)}")
    q = sensor_table(config, sensors)
    spec = config.cases[case]
    period = config.period_s
    n = n_periods(duration_s if duration_s is not None else spec.duration_s, period)
    p = plant_vector(config.plant) if plant_vec is None else plant_vec
    substeps = substeps_for(config.plant, period, p, Path(config.directory) / "plant.yaml")
    c = controller_vector(controller, config.gains, config.plant.cylinders)
    tel = np.zeros((n, N_TEL))
    sim = config.hardware.sim_node if config.hardware is not None else None
    # numba's generator takes a 32-bit seed; the sim node's numpy one takes any.
    seed = (sim.seed if sim is not None else 0) & 0xFFFFFFFF
    run_closed_loop(p, initial_state(config.plant), c, np.zeros(layout.N_CTRL_STATE),
                    trajectory_vector(spec.trajectory), period, substeps, tel, q,
                    sensors == FRAME_MAP, seed)
    return RunRecord(case=case, controller=controller, gains=config.gains.name,
                     period_s=period, telemetry=tel)


def open_loop(plant: PlantConfig, command_v: np.ndarray, period_s: float,
              substeps: int | None = None, state0: np.ndarray | None = None) -> np.ndarray:
    """The plant alone under valve commands command_v[k] (V, shape (n, 2)) held over period k:
    the state at every period boundary, row 0 being the initial state. ``substeps`` None:
    what the plant needs (:func:`substeps_for`); a number is taken as given (tests of the
    integrator itself)."""
    p = plant_vector(plant)
    if substeps is None:
        substeps = substeps_for(plant, period_s, p)
    x = initial_state(plant) if state0 is None else np.array(state0, dtype=float)
    work = new_work()
    states = np.empty((command_v.shape[0] + 1, len(x)))
    states[0] = x
    for k in range(command_v.shape[0]):
        rk4_advance(p, x, np.ascontiguousarray(command_v[k], dtype=float), k * period_s,
                    period_s, substeps, work)
        states[k + 1] = x
    return states
