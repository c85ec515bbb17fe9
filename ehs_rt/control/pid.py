"""The PID position law of one cylinder (numba, arrays in and out), one instance per axis.

Named terms, as in LinuxCNC's pid: P on the error, I on the error with clamping anti-windup,
D on the filtered measured velocity (not on the error, so a reference step kicks nothing),
plus an additive share (the internal-force adjustment) and the output limits::

    u_i = sat(v + deadband sign(v)),   v = g(u0) + bias,   e = r - y_i
    u0 = kp e - kd dy_filt + ki ∫e dt + ff1 dr/dt + ff2 d²r/dt² + share
    g(u0) = u0 for u0 >= 0, retract_gain u0 below (area-ratio compensation)

The feed-forward terms difference the set-point over the periods (0 until it has the samples
a difference needs); each of ff1, ff2, bias and deadband is 0, and retract_gain 1, in the
paper's gains.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt.control.filters import lowpass
from ehs_rt.control.layout import (
    BIAS_V,
    DEADBAND_V,
    DERIV_TAU_S,
    FF1_V_S_M,
    FF2_V_S2_M,
    KD_V_S_M,
    KI_V_M_S,
    KP_V_M,
    PID_STRIDE,
    RETRACT_GAIN,
    ST_DR_PREV_M_S,
    ST_DY_FILT_M_S,
    ST_INTEGRAL_V,
    ST_PID_STRIDE,
    ST_R_PREV_M,
    ST_R_SAMPLES,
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
    # The set-point's velocity and acceleration, by differences (0 until there are samples).
    samples = st[s + ST_R_SAMPLES] if primed else 0.0
    dr = (ref_m - st[s + ST_R_PREV_M]) / dt_s if samples >= 1.0 else 0.0
    ddr = (dr - st[s + ST_DR_PREV_M_S]) / dt_s if samples >= 2.0 else 0.0
    st[s + ST_R_PREV_M] = ref_m
    st[s + ST_DR_PREV_M_S] = dr
    st[s + ST_R_SAMPLES] = min(samples + 1.0, 2.0)
    old = st[s + ST_INTEGRAL_V]
    integral = old + c[o + KI_V_M_S] * e * dt_s
    # The flow the axis asks for, in volts; the valve's null offset is added after the
    # retract gain (it is the spool's, whatever the direction).
    rest = (c[o + KP_V_M] * e - c[o + KD_V_S_M] * dy + share_v + c[o + FF1_V_S_M] * dr
            + c[o + FF2_V_S2_M] * ddr)
    bias = c[o + BIAS_V]
    retract = c[o + RETRACT_GAIN]
    lo = c[o + U_MIN_V]
    hi = c[o + U_MAX_V]
    # Clamping anti-windup: integrate only up to where the output meets its limit, and
    # never further into a saturated output (the integrator may always unwind). The limits
    # as the flow demand meets them: less the bias, the lower one before the retract gain.
    if e > 0.0 and rest + integral > hi - bias:
        integral = max(old, hi - bias - rest)
    elif e < 0.0 and rest + integral < (lo - bias) / retract:
        integral = min(old, (lo - bias) / retract - rest)
    st[s + ST_INTEGRAL_V] = integral
    u0 = rest + integral
    if u0 < 0.0:
        u0 *= retract
    u0 += bias
    db = c[o + DEADBAND_V]
    if u0 > 0.0:
        u0 += db
    elif u0 < 0.0:
        u0 -= db
    return min(max(u0, lo), hi)
