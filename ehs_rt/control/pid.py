"""The PID position law of one cylinder (numba, arrays in and out), one instance per axis.

Named terms, as in LinuxCNC's pid: P on the error, I on the error with clamping anti-windup,
D on the filtered measured velocity (not on the error, so a reference step kicks nothing),
plus an additive share (the internal-force adjustment) and the output limits::

    u_i = sat(kp e - kd dy_filt + ki ∫e dt + share),   e = r - y_i
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt.control.filters import lowpass
from ehs_rt.control.layout import (
    DERIV_TAU_S,
    KD_V_S_M,
    KI_V_M_S,
    KP_V_M,
    PID_STRIDE,
    ST_DY_FILT_M_S,
    ST_INTEGRAL_V,
    ST_PID_STRIDE,
    ST_Y_PREV_M,
    U_MAX_V,
    U_MIN_V,
)


@njit(cache=True, error_model="numpy")
def pid_axis(c: np.ndarray, st: np.ndarray, axis: int, position_m: float, ref_m: float,
             share_v: float, dt_s: float, primed: bool) -> float:
    """One period of the PID of ``axis`` (0 or 1): the saturated valve command, V.
    ``primed`` is False on the first step after a reset (no previous sample yet)."""
    o = PID_STRIDE * axis
    s = ST_PID_STRIDE * axis
    if not primed:
        st[s + ST_Y_PREV_M] = position_m
    e = ref_m - position_m
    dy = lowpass(st[s + ST_DY_FILT_M_S], (position_m - st[s + ST_Y_PREV_M]) / dt_s,
                 c[o + DERIV_TAU_S], dt_s)
    st[s + ST_DY_FILT_M_S] = dy
    st[s + ST_Y_PREV_M] = position_m
    old = st[s + ST_INTEGRAL_V]
    integral = old + c[o + KI_V_M_S] * e * dt_s
    rest = c[o + KP_V_M] * e - c[o + KD_V_S_M] * dy + share_v
    lo = c[o + U_MIN_V]
    hi = c[o + U_MAX_V]
    # Clamping anti-windup: integrate only up to where the output meets its limit, and
    # never further into a saturated output (the integrator may always unwind).
    if e > 0.0 and rest + integral > hi:
        integral = max(old, hi - rest)
    elif e < 0.0 and rest + integral < lo:
        integral = min(old, lo - rest)
    st[s + ST_INTEGRAL_V] = integral
    return min(max(rest + integral, lo), hi)
