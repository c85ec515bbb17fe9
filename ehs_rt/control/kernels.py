"""One control period of the synchronous controllers: PID per cylinder plus u_F (numba).

The same kernel runs in the offline simulation (called from inside its fused numba loop) and
in the real-time cycle. It takes and returns preallocated float64 arrays (layouts in
:mod:`ehs_rt.control.layout`, measurements in the slots of :mod:`ehs_rt.signals`); nothing
is allocated per step. The laws are :mod:`ehs_rt.control.pid` and
:mod:`ehs_rt.control.force_adjust`::

    u_1 = sat(PID_1(r - y_1) + 2 (1 - s) u_F)
    u_2 = sat(PID_2(r - y_2) - 2 s u_F)

with s = 1/2, eq. (16)'s equal split, unless the gains give cylinder 2 another share of the
differential command (``force_adjust.cylinder2_share``, docs/paper-notes.md section 3).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt import signals
from ehs_rt.control.force_adjust import force_adjustment
from ehs_rt.control.layout import (
    FA_CYLINDER2_SHARE,
    OUT_EF,
    OUT_U1_V,
    OUT_U2_V,
    OUT_UF3_V,
    OUT_UF_V,
    ST_PRIMED,
    ST_UF3_V,
)
from ehs_rt.control.pid import pid_axis


@njit(cache=True, error_model="numpy")
def controller_step(c: np.ndarray, st: np.ndarray, meas: np.ndarray, ref_m: float, dt_s: float,
                    out: np.ndarray) -> None:
    """One control period: measurements and reference in, saturated valve commands out (V)."""
    u_f, e_f = force_adjustment(c, st, meas, dt_s)
    primed = st[ST_PRIMED] != 0.0
    share2 = c[FA_CYLINDER2_SHARE]  # 0.5: 1.0 * u_f on each, exactly eq. (16)
    out[OUT_U1_V] = pid_axis(c, st, 0, meas[signals.POSITION1_M], ref_m,
                             2.0 * (1.0 - share2) * u_f, dt_s, primed)
    out[OUT_U2_V] = pid_axis(c, st, 1, meas[signals.POSITION2_M], ref_m,
                             -2.0 * share2 * u_f, dt_s, primed)
    st[ST_PRIMED] = 1.0
    out[OUT_UF_V] = u_f
    out[OUT_EF] = e_f
    out[OUT_UF3_V] = st[ST_UF3_V]


@njit(cache=True, error_model="numpy")
def controller_reset(st: np.ndarray) -> None:
    for j in range(st.shape[0]):
        st[j] = 0.0
