"""Numba kernels of the controllers: PID per cylinder plus the internal-force adjustment u_F.

The same kernels run in the offline simulation (called from inside the fused numba loop) and
in the real-time loop (called through :class:`ehs_rt.control.controllers.Controller`).
They take and return preallocated float64 arrays; nothing is allocated per step.

Command law (cylinder 1 gets +u_F, cylinder 2 gets -u_F)::

    u_1 = sat(PID_1(r - y_1) + u_F)
    u_2 = sat(PID_2(r - y_2) - u_F)
    u_F = u_F2 + u_F3,  u_F2 = -k2 e_f,  u_F3 = -∫ (kr k1 e_f + K sign(e_f)) dt   (eq. 16)

e_f is positive when cylinder 1 leads (pushes the load against cylinder 2), so a positive e_f
takes command away from cylinder 1 and gives it to cylinder 2.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# --- controller parameter vector (float64[N_CTRL_PARAMS]) ---------------------------------
# PID block for cylinder i at offset PID_STRIDE * i.
KP_V_M = 0
KI_V_M_S = 1
KD_V_S_M = 2
DERIV_TAU_S = 3  # first-order filter of the measured velocity used by the D term
U_MIN_V = 4
U_MAX_V = 5
PID_STRIDE = 6
# Internal-force adjustment block.
FA_MODE = 2 * PID_STRIDE  # MODE_NONE | MODE_PROP | MODE_RISE
FA_K2_V_N = FA_MODE + 1
FA_KR = FA_MODE + 2
FA_K1_1_S = FA_MODE + 3
FA_K_V_S = FA_MODE + 4  # robust gain K: slope of the sign integral, V/s
FA_UF3_LIMIT_V = FA_MODE + 5
FA_SOURCE = FA_MODE + 6  # SOURCE_COUPLING | SOURCE_HYDRAULIC | SOURCE_ACCELERATION
FA_EF_TAU_S = FA_MODE + 7  # first-order filter on e_f; 0 = none
FA_MASS_KG = FA_MODE + 8  # m in F = m ÿ (acceleration source): mean of the two masses
FA_SIGN_DEADBAND_N = FA_MODE + 9  # |e_f| below this counts as sign 0
FA_AREAS_M2 = FA_MODE + 10  # hydraulic source: A1, A2 of cylinder 1, then A1, A2 of cylinder 2
N_CTRL_PARAMS = FA_MODE + 14

MODE_NONE = 0
MODE_PROP = 1
MODE_RISE = 2

SOURCE_COUPLING = 0
SOURCE_HYDRAULIC = 1
SOURCE_ACCELERATION = 2

# --- measurement vector (float64[N_MEAS]) --------------------------------------------------
MEAS_Y1_M = 0
MEAS_Y2_M = 1
MEAS_P1A_PA = 2  # cylinder 1, cap side
MEAS_P2A_PA = 3  # cylinder 1, rod side
MEAS_P1B_PA = 4  # cylinder 2, cap side
MEAS_P2B_PA = 5  # cylinder 2, rod side
MEAS_FORCE_N = 6  # load cell on the coupling, positive when cylinder 1 leads
N_MEAS = 7

# --- controller state (float64[N_CTRL_STATE]) ----------------------------------------------
ST_INTEGRAL_V = 0  # per cylinder, offset ST_PID_STRIDE * i: ki ∫e dt, in volts
ST_Y_PREV_M = 1
ST_DY_FILT_M_S = 2
ST_PID_STRIDE = 3
ST_UF3_V = 2 * ST_PID_STRIDE
ST_EF_FILT = ST_UF3_V + 1
ST_DIFF_PREV_M = ST_UF3_V + 2  # y1 - y2 at the previous step (acceleration source)
ST_DDIFF_FILT_M_S = ST_UF3_V + 3
ST_DDIFF_PREV_M_S = ST_UF3_V + 4
ST_ACC_FILT_M_S2 = ST_UF3_V + 5
ST_PRIMED = ST_UF3_V + 6  # 0 until the first step has stored previous samples
ST_EF_SAMPLES = ST_UF3_V + 7  # valid samples seen by the e_f estimator, counted up to 2
N_CTRL_STATE = ST_UF3_V + 8

# --- output vector (float64[N_CTRL_OUT]) ---------------------------------------------------
OUT_U1_V = 0
OUT_U2_V = 1
OUT_UF_V = 2
OUT_EF = 3
OUT_UF3_V = 4
N_CTRL_OUT = 5


@njit(cache=True, inline="always", error_model="numpy")
def _lowpass(prev: float, value: float, tau_s: float, dt_s: float) -> float:
    if tau_s <= 0.0:
        return value
    return prev + dt_s / (tau_s + dt_s) * (value - prev)


@njit(cache=True, inline="always", error_model="numpy")
def sign_with_deadband(value: float, deadband: float) -> float:
    if value > deadband:
        return 1.0
    if value < -deadband:
        return -1.0
    return 0.0


@njit(cache=True, error_model="numpy")
def internal_force_error(c: np.ndarray, st: np.ndarray, meas: np.ndarray, dt_s: float) -> float:
    """e_f = F - F_d with F_d = 0, from the configured source (N).

    A NaN input returns NaN and leaves the estimator's state as it was, so one bad sample
    cannot poison a filter; the caller decides what a NaN means (the safety layer faults).
    Until the estimator has the samples it needs (2 for the acceleration source) it returns 0.
    """
    source = int(c[FA_SOURCE])
    tau = c[FA_EF_TAU_S]
    if source == SOURCE_ACCELERATION:
        # F = m ÿ of eq. (12)-(14), applied to the difference of the two rods: two filtered
        # differentiators of y1 - y2 (the velocity filter shares the e_f time constant).
        diff = meas[MEAS_Y1_M] - meas[MEAS_Y2_M]
        if diff != diff:
            return diff
        n = st[ST_EF_SAMPLES]
        st[ST_EF_SAMPLES] = min(n + 1.0, 2.0)
        if n == 0.0:
            st[ST_DIFF_PREV_M] = diff
            return 0.0
        velocity = (diff - st[ST_DIFF_PREV_M]) / dt_s
        st[ST_DIFF_PREV_M] = diff
        if n == 1.0:
            # The first velocity sample seeds both filters: no acceleration is known yet.
            st[ST_DDIFF_FILT_M_S] = velocity
            st[ST_DDIFF_PREV_M_S] = velocity
            return 0.0
        ddiff = _lowpass(st[ST_DDIFF_FILT_M_S], velocity, tau, dt_s)
        acc = (ddiff - st[ST_DDIFF_PREV_M_S]) / dt_s
        st[ST_DDIFF_FILT_M_S] = ddiff
        st[ST_DDIFF_PREV_M_S] = ddiff
        st[ST_ACC_FILT_M_S2] = _lowpass(st[ST_ACC_FILT_M_S2], acc, tau, dt_s)
        return c[FA_MASS_KG] * st[ST_ACC_FILT_M_S2]
    if source == SOURCE_COUPLING:
        raw = meas[MEAS_FORCE_N]
    else:
        a = FA_AREAS_M2
        f1 = meas[MEAS_P1A_PA] * c[a] - meas[MEAS_P2A_PA] * c[a + 1]
        f2 = meas[MEAS_P1B_PA] * c[a + 2] - meas[MEAS_P2B_PA] * c[a + 3]
        raw = f1 - f2
    if raw != raw:
        return raw
    if st[ST_EF_SAMPLES] == 0.0:
        st[ST_EF_FILT] = raw
        st[ST_EF_SAMPLES] = 1.0
    st[ST_EF_FILT] = _lowpass(st[ST_EF_FILT], raw, tau, dt_s)
    return st[ST_EF_FILT]


@njit(cache=True, error_model="numpy")
def controller_step(c: np.ndarray, st: np.ndarray, meas: np.ndarray, ref_m: float, dt_s: float,
                    out: np.ndarray) -> None:
    """One control period: measurements and reference in, saturated valve commands out (V)."""
    mode = int(c[FA_MODE])
    u_f = 0.0
    e_f = 0.0
    if mode != MODE_NONE:
        e_f = internal_force_error(c, st, meas, dt_s)
        if e_f != e_f:  # NaN never reaches an integrator; safety handles the fault
            e_f = 0.0
        u_f = -c[FA_K2_V_N] * e_f
        if mode == MODE_RISE:
            uf3 = st[ST_UF3_V] - dt_s * (c[FA_KR] * c[FA_K1_1_S] * e_f
                                         + c[FA_K_V_S] * sign_with_deadband(
                                             e_f, c[FA_SIGN_DEADBAND_N]))
            lim = c[FA_UF3_LIMIT_V]
            st[ST_UF3_V] = min(max(uf3, -lim), lim)
            u_f += st[ST_UF3_V]
    for i in range(2):
        o = PID_STRIDE * i
        s = ST_PID_STRIDE * i
        y = meas[MEAS_Y1_M + i]
        if st[ST_PRIMED] == 0.0:
            st[s + ST_Y_PREV_M] = y
        e = ref_m - y
        dy = _lowpass(st[s + ST_DY_FILT_M_S], (y - st[s + ST_Y_PREV_M]) / dt_s,
                      c[o + DERIV_TAU_S], dt_s)
        st[s + ST_DY_FILT_M_S] = dy
        st[s + ST_Y_PREV_M] = y
        share = u_f if i == 0 else -u_f
        old = st[s + ST_INTEGRAL_V]
        integral = old + c[o + KI_V_M_S] * e * dt_s
        rest = c[o + KP_V_M] * e - c[o + KD_V_S_M] * dy + share
        lo = c[o + U_MIN_V]
        hi = c[o + U_MAX_V]
        # Clamping anti-windup: integrate only up to where the output meets its limit, and
        # never further into a saturated output (the integrator may always unwind).
        if e > 0.0 and rest + integral > hi:
            integral = max(old, hi - rest)
        elif e < 0.0 and rest + integral < lo:
            integral = min(old, lo - rest)
        u = rest + integral
        st[s + ST_INTEGRAL_V] = integral
        out[OUT_U1_V + i] = min(max(u, lo), hi)
    st[ST_PRIMED] = 1.0
    out[OUT_UF_V] = u_f
    out[OUT_EF] = e_f
    out[OUT_UF3_V] = st[ST_UF3_V]


@njit(cache=True, error_model="numpy")
def controller_reset(st: np.ndarray) -> None:
    for j in range(st.shape[0]):
        st[j] = 0.0
