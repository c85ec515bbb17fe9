"""The closed loop offline: controller at the control rate, plant integrated between samples.

One numba function runs the whole experiment so that 50 s of the paper's case take
milliseconds; it calls the very same plant and controller kernels as the real-time loop.
The controller sees the state sampled at t_k and its command is held until t_{k+1}
(zero-order hold), as in the loop where the command follows the SYNC-sampled frames.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt.control import kernels as ck
from ehs_rt.control.trajectory import reference_m
from ehs_rt.plant import model as pm

# Telemetry columns, one row per control period (the values at t_k and the command sent then).
TEL_COLUMNS = (
    "time_s", "reference_m",
    "position1_m", "position2_m", "velocity1_m_s", "velocity2_m_s",
    "p1_cyl1_pa", "p2_cyl1_pa", "p1_cyl2_pa", "p2_cyl2_pa",
    "internal_force_n", "command1_v", "command2_v", "force_adjust_v", "e_f",
)
TEL = {name: j for j, name in enumerate(TEL_COLUMNS)}
N_TEL = len(TEL_COLUMNS)


@njit(cache=True, error_model="numpy")
def sample_measurements(p: np.ndarray, x: np.ndarray, meas: np.ndarray) -> None:
    """What ideal sensors read from plant state x (quantization is the CAN layer's job)."""
    meas[ck.MEAS_Y1_M] = x[0]
    meas[ck.MEAS_Y2_M] = x[4]
    meas[ck.MEAS_P1A_PA] = x[2]
    meas[ck.MEAS_P2A_PA] = x[3]
    meas[ck.MEAS_P1B_PA] = x[6]
    meas[ck.MEAS_P2B_PA] = x[7]
    meas[ck.MEAS_FORCE_N] = pm.coupling_force_n(p, x)


@njit(cache=True, error_model="numpy")
def run_closed_loop(p: np.ndarray, x: np.ndarray, c: np.ndarray, st: np.ndarray,
                    tr: np.ndarray, dt_s: float, substeps: int, tel: np.ndarray) -> None:
    """Run tel.shape[0] control periods from state x (modified in place) into ``tel``."""
    work = np.zeros((6, pm.N_STATES))
    meas = np.zeros(ck.N_MEAS)
    out = np.zeros(ck.N_CTRL_OUT)
    u = np.zeros(2)
    for k in range(tel.shape[0]):
        t = k * dt_s
        sample_measurements(p, x, meas)
        r = reference_m(tr, t)
        ck.controller_step(c, st, meas, r, dt_s, out)
        u[0] = out[ck.OUT_U1_V]
        u[1] = out[ck.OUT_U2_V]
        row = tel[k]
        row[0] = t
        row[1] = r
        row[2] = x[0]
        row[3] = x[4]
        row[4] = x[1]
        row[5] = x[5]
        row[6] = x[2]
        row[7] = x[3]
        row[8] = x[6]
        row[9] = x[7]
        row[10] = meas[ck.MEAS_FORCE_N]
        row[11] = u[0]
        row[12] = u[1]
        row[13] = out[ck.OUT_UF_V]
        row[14] = out[ck.OUT_EF]
        pm.rk4_advance(p, x, u, t, dt_s, substeps, work)


# Telemetry column <- measurement slot (ehs_rt.hal layout) for the loop's rows.
MEAS_COLUMNS = np.array([TEL[n] for n in (
    "position1_m", "position2_m", "p1_cyl1_pa", "p2_cyl1_pa", "p1_cyl2_pa", "p2_cyl2_pa",
    "internal_force_n", "velocity1_m_s", "velocity2_m_s")], dtype=np.int64)


@njit(cache=True)
def loop_control(c: np.ndarray, st: np.ndarray, values: np.ndarray, tr: np.ndarray,
                 t_s: float, t_ref_s: float, dt_s: float, out: np.ndarray, valve_v: np.ndarray,
                 tel: np.ndarray, index: int, meas_columns: np.ndarray) -> float:
    """The numeric part of one real-time cycle in a single call: reference at t_ref_s (the
    trajectory's own time, from activation), the controller on the measurement slots
    ``values`` (whose first entries are the controller's measurement layout), the valve
    commands into ``valve_v``, telemetry row ``index`` (time column: the cycle's t_s).
    Returns |y1 - y2|. One dispatch instead of a dozen small numpy operations per cycle."""
    r = reference_m(tr, t_ref_s)
    ck.controller_step(c, st, values, r, dt_s, out)
    valve_v[0] = out[ck.OUT_U1_V]
    valve_v[1] = out[ck.OUT_U2_V]
    row = tel[index]
    row[0] = t_s
    row[1] = r
    for j in range(meas_columns.shape[0]):
        row[meas_columns[j]] = values[j]
    row[11] = out[ck.OUT_U1_V]
    row[12] = out[ck.OUT_U2_V]
    row[13] = out[ck.OUT_UF_V]
    row[14] = out[ck.OUT_EF]
    return abs(values[0] - values[1])
