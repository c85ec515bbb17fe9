"""The closed loop offline: controller at the control rate, plant integrated between samples.

One numba function runs the whole experiment so that 50 s of the paper's case take
milliseconds; it calls the very same plant and controller kernels as the real-time cycle.
The controller sees the state sampled at t_k and its command is held until t_{k+1}
(zero-order hold), as in the loop where the command follows the SYNC-sampled frames. What
it reads of that state is the sensors' choice (:mod:`ehs_rt.sim.sensors`): ideal, or as the
frames carry it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt import record as rec
from ehs_rt import signals
from ehs_rt.control import layout
from ehs_rt.control.kernels import controller_step
from ehs_rt.control.trajectory import reference_m
from ehs_rt.plant import model as pm
from ehs_rt.sim import sensors as sn


@njit(cache=True, error_model="numpy")
def run_closed_loop(p: np.ndarray, x: np.ndarray, c: np.ndarray, st: np.ndarray,
                    tr: np.ndarray, dt_s: float, substeps: int, tel: np.ndarray,
                    q: np.ndarray, frame_map: bool, seed: int) -> None:
    """Run tel.shape[0] control periods from state x (modified in place) into ``tel``.

    ``frame_map`` False: ideal sensors (``q`` unused); True: the readings noised and
    quantized by the table ``q`` (:func:`ehs_rt.sim.sensors.sensor_table`), numba's
    generator seeded with ``seed`` first, so a run repeats exactly.
    """
    work = np.zeros((6, pm.N_STATES))
    meas = np.zeros(signals.N_CONTROL)
    out = np.zeros(layout.N_CTRL_OUT)
    u = np.zeros(2)
    noisy = frame_map and np.any(q[sn.NOISE_STD] > 0.0)
    if noisy:
        np.random.seed(seed)
    for k in range(tel.shape[0]):
        t = k * dt_s
        pm.sample_sensors(p, x, meas)
        if frame_map:
            sn.frame_map_sensors(q, noisy, meas)
        r = reference_m(tr, t)
        controller_step(c, st, meas, r, dt_s, out)
        u[0] = out[layout.OUT_U1_V]
        u[1] = out[layout.OUT_U2_V]
        row = tel[k]
        row[rec.COL_TIME_S] = t
        row[rec.COL_REFERENCE_M] = r
        for slot in range(signals.N_CONTROL):  # what the sensors read
            row[rec.SIGNAL_COLUMNS[slot]] = meas[slot]
        row[rec.COL_VELOCITY1_M_S] = x[1]
        row[rec.COL_VELOCITY2_M_S] = x[5]
        row[rec.COL_COMMAND1_V] = u[0]
        row[rec.COL_COMMAND2_V] = u[1]
        row[rec.COL_FORCE_ADJUST_V] = out[layout.OUT_UF_V]
        row[rec.COL_E_F] = out[layout.OUT_EF]
        pm.rk4_advance(p, x, u, t, dt_s, substeps, work)
