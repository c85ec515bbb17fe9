"""The internal-force adjustment u_F of the paper (eq. 16) and its force signal e_f (numba).

Cylinder 1 gets +u_F, cylinder 2 gets -u_F::

    u_F = u_F2 + u_F3,  u_F2 = -k2 e_f,  u_F3 = -∫ (kr k1 e_f + K sign(e_f)) dt   (eq. 16)

e_f is positive when cylinder 1 leads (pushes the load against cylinder 2), so a positive e_f
takes command away from cylinder 1 and gives it to cylinder 2. ``MODE_PROP`` is u_F2 alone
(the paper's C2, with its own k2), ``MODE_RISE`` both terms. The kernel takes k2 as a
parameter; ``pid_rise`` sets it to kr (eq. 17, the loop Theorem 1 is proved for:
du_F/dt = -kr r - K sign(e_f) with r = de_f/dt + k1 e_f), see
:func:`ehs_rt.control.controllers.controller_vector`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt import signals
from ehs_rt.control.filters import lowpass, sign_with_deadband
from ehs_rt.control.layout import (
    FA_AREAS_M2,
    FA_CROSSOVER_S,
    FA_EF_TAU_S,
    FA_K1_1_S,
    FA_K2_V_N,
    FA_K_V_S,
    FA_KR,
    FA_MASS_KG,
    FA_MASSES_KG,
    FA_MODE,
    FA_OBSERVER_FILTER,
    FA_SIGN_DEADBAND_N,
    FA_SOURCE,
    FA_UF3_LIMIT_V,
    FILTER_TRACKING3,
    MODE_NONE,
    MODE_RISE,
    SOURCE_ACCELERATION,
    SOURCE_BLENDED,
    SOURCE_COUPLING,
    ST_ACC_FILT_M_S2,
    ST_BLEND_LP2_N,
    ST_BLEND_LP3_N,
    ST_BLEND_LP_N,
    ST_DDIFF_FILT_M_S,
    ST_DDIFF_PREV_M_S,
    ST_DIFF_PREV_M,
    ST_EF_FILT,
    ST_EF_SAMPLES,
    ST_OBS_CELL_N,
    ST_OBS_HALF_N,
    ST_OBS_SAMPLES,
    ST_OBS_Y1_M,
    ST_UF3_V,
)


@njit(cache=True, error_model="numpy")
def _external_mismatch(c: np.ndarray, st: np.ndarray, half_n: float, cell_n: float,
                       y1_m: float, y2_m: float, dt_s: float) -> float:
    """(F_1 - F_2) / 2 - F_c - (m1 ÿ1 - m2 ÿ2) / 2 one period back (N): by eq. (1) half the
    difference of what the cylinders carry besides the coupling (external loads, friction,
    viscous damping), in which the coupled mode's resonance cancels. The accelerations are
    central second differences, so the terms are taken at k-1, all at the same instant.
    Until two samples are stored: (F_1 - F_2) / 2 - F_c."""
    o = ST_OBS_Y1_M
    n = st[ST_OBS_SAMPLES]
    gap = half_n - cell_n
    if n >= 2.0:
        a1 = (y1_m - 2.0 * st[o] + st[o + 1]) / (dt_s * dt_s)
        a2 = (y2_m - 2.0 * st[o + 2] + st[o + 3]) / (dt_s * dt_s)
        gap = (st[ST_OBS_HALF_N] - st[ST_OBS_CELL_N]
               - 0.5 * (c[FA_MASSES_KG] * a1 - c[FA_MASSES_KG + 1] * a2))
    st[ST_OBS_SAMPLES] = min(n + 1.0, 2.0)
    st[o + 1] = st[o] if n > 0.0 else y1_m
    st[o] = y1_m
    st[o + 3] = st[o + 2] if n > 0.0 else y2_m
    st[o + 2] = y2_m
    st[ST_OBS_HALF_N] = half_n
    st[ST_OBS_CELL_N] = cell_n
    return gap


@njit(cache=True, error_model="numpy")
def _tracking_step(st: np.ndarray, gap_n: float, stage_s: float, dt_s: float) -> None:
    """One period of the third-order tracking filter of the load estimate::

        D(s) = (1 + 3 s a) / (1 + s a)^3 gap(s),   a = stage_s

    as a loop on the miss m = gap - D: D' = rate, rate' = 3 m / a^2 + push - 3 rate / a,
    push' = m / a^3. Its error
    1 - (1 + 3 s a) / (1 + s a)^3 = s^2 a^2 (3 + s a) / (1 + s a)^3 has a double zero at s = 0:
    it follows a load that ramps without a lag, and one varying at w with the relative error
    3 (w a)^2 (two first-order stages: 2 w a). Above 1/a it rolls off as 3 / (s a)^2, as the
    two stages do (as 1 / (s a)^2). Forward Euler: dt / a is 0.1 at 200 Hz and the default
    crossover, 0.2 at 100 Hz."""
    w = 1.0 / stage_s
    estimate = st[ST_BLEND_LP2_N]
    rate = st[ST_BLEND_LP_N]
    push = st[ST_BLEND_LP3_N]
    miss = gap_n - estimate
    st[ST_BLEND_LP2_N] = estimate + dt_s * rate
    st[ST_BLEND_LP_N] = rate + dt_s * (3.0 * w * w * miss + push - 3.0 * w * rate)
    st[ST_BLEND_LP3_N] = push + dt_s * (w * w * w * miss)


@njit(cache=True, error_model="numpy")
def blended_force(c: np.ndarray, st: np.ndarray, half_difference_n: float, load_cell_n: float,
                  y1_m: float, y2_m: float, dt_s: float) -> float:
    """The internal force, seen by the load cell at low frequencies and by the pressures at
    high ones (N)::

        e_f = h - D,   D = LP(h - F_cell - (m1 ÿ1 - m2 ÿ2) / 2),   h = (F_1 - F_2) / 2

    By eq. (1), h = F_c + (m1 ÿ1 - m2 ÿ2) / 2 + d with d half the difference of everything
    else the cylinders carry (external loads, friction, viscous damping). LP's input is d:
    a disturbance estimate, from which the coupled mode's resonance has cancelled, so the
    filter can be short. Then e_f = F_c + (m1 ÿ1 - m2 ÿ2) / 2 + (1 - LP) d: within LP's band
    the load cell's F_c plus the inertial force read as the pressures see it (the valve
    commands enter its derivative directly, g3 u of eq. 13, and its feedback damps the
    coupled mode, where the load cell alone lags the mode by its resonance); above it, h.
    What of d stays in e_f is (1 - LP) d, and an integral on e_f drives that residual, not
    F_c, to zero. LP (``observer_filter``, a = crossover_s / 2):

    - ``tracking3``: (1 + 3 s a) / (1 + s a)^3 (:func:`_tracking_step`): the residual of a
      load that follows the motion at w is 3 (w a)^2 of it (0.8 % at 1 rad/s), none of a ramp;
    - ``lowpass2``: 1 / (1 + s a)^2: the residual is 2 w a (10 % at 1 rad/s), a load that
      follows the velocity leaves F_c at 2 a times its rate of change.

    NaN in, NaN out, the state untouched.
    """
    total = half_difference_n + load_cell_n + y1_m + y2_m
    if total != total:
        return total
    gap = _external_mismatch(c, st, half_difference_n, load_cell_n, y1_m, y2_m, dt_s)
    tracking = c[FA_OBSERVER_FILTER] == FILTER_TRACKING3
    if st[ST_EF_SAMPLES] == 0.0:
        st[ST_BLEND_LP_N] = 0.0 if tracking else gap
        st[ST_BLEND_LP2_N] = gap
        st[ST_BLEND_LP3_N] = 0.0
    stage_s = 0.5 * c[FA_CROSSOVER_S]
    if tracking:
        _tracking_step(st, gap, stage_s, dt_s)
    else:
        st[ST_BLEND_LP_N] = lowpass(st[ST_BLEND_LP_N], gap, stage_s, dt_s)
        st[ST_BLEND_LP2_N] = lowpass(st[ST_BLEND_LP2_N], st[ST_BLEND_LP_N], stage_s, dt_s)
    return half_difference_n - st[ST_BLEND_LP2_N]


@njit(cache=True, error_model="numpy")
def internal_force_error(c: np.ndarray, st: np.ndarray, meas: np.ndarray, dt_s: float) -> float:
    """e_f = F - F_d with F_d = 0, from the configured source (N): the load cell
    (``coupling``), F_1 - F_2 from the pressures (``hydraulic``), m (ÿ1 - ÿ2)
    (``acceleration``), or :func:`blended_force` (``blended``).

    A NaN input returns NaN and leaves the estimator's state as it was, so one bad sample
    cannot poison a filter; the caller decides what a NaN means (the safety layer faults).
    Until the estimator has the samples it needs (2 for the acceleration source) it returns 0.
    """
    source = int(c[FA_SOURCE])
    tau = c[FA_EF_TAU_S]
    if source == SOURCE_ACCELERATION:
        # F = m ÿ of eq. (12)-(14), applied to the difference of the two rods: two filtered
        # differentiators of y1 - y2 (the velocity filter shares the e_f time constant).
        diff = meas[signals.POSITION1_M] - meas[signals.POSITION2_M]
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
        ddiff = lowpass(st[ST_DDIFF_FILT_M_S], velocity, tau, dt_s)
        acc = (ddiff - st[ST_DDIFF_PREV_M_S]) / dt_s
        st[ST_DDIFF_FILT_M_S] = ddiff
        st[ST_DDIFF_PREV_M_S] = ddiff
        st[ST_ACC_FILT_M_S2] = lowpass(st[ST_ACC_FILT_M_S2], acc, tau, dt_s)
        return c[FA_MASS_KG] * st[ST_ACC_FILT_M_S2]
    if source == SOURCE_COUPLING:
        raw = meas[signals.FORCE_N]
    else:
        a = FA_AREAS_M2
        f1 = meas[signals.P1_CYL1_PA] * c[a] - meas[signals.P2_CYL1_PA] * c[a + 1]
        f2 = meas[signals.P1_CYL2_PA] * c[a + 2] - meas[signals.P2_CYL2_PA] * c[a + 3]
        raw = f1 - f2
        if source == SOURCE_BLENDED:
            raw = blended_force(c, st, 0.5 * raw, meas[signals.FORCE_N],
                                meas[signals.POSITION1_M], meas[signals.POSITION2_M], dt_s)
    if raw != raw:
        return raw
    if st[ST_EF_SAMPLES] == 0.0:
        st[ST_EF_FILT] = raw
        st[ST_EF_SAMPLES] = 1.0
    st[ST_EF_FILT] = lowpass(st[ST_EF_FILT], raw, tau, dt_s)
    return st[ST_EF_FILT]


@njit(cache=True, error_model="numpy")
def force_adjustment(c: np.ndarray, st: np.ndarray, meas: np.ndarray, dt_s: float) -> tuple:
    """(u_F in V, e_f in N) of one period; (0, 0) for the plain PID (MODE_NONE)."""
    mode = int(c[FA_MODE])
    if mode == MODE_NONE:
        return 0.0, 0.0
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
    return u_f, e_f
