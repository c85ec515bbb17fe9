"""Controller objects: the paper's C1 (pid), C2 (pid_prop) and the proposed pid_rise.

Each object owns preallocated parameter, state and output vectors for the numba kernel of
:mod:`ehs_rt.control.kernels`. Neither loop calls :meth:`Controller.step`: the real-time
cycle passes :attr:`params`, :attr:`state` and :attr:`output` to its control phase
(:mod:`ehs_rt.runtime.kernel`, which also checks and records), the offline simulation to its
fused loop. ``step()`` runs the same kernel on its own, for tests and tools.
"""

from __future__ import annotations

import math

import numpy as np

from ehs_rt import signals
from ehs_rt.config.loader import cylinder2_share
from ehs_rt.config.schema import CylinderParams, GainSet
from ehs_rt.control import kernels as ck
from ehs_rt.control import layout

CONTROLLERS = {
    "pid": layout.MODE_NONE,  # C1: PID per cylinder
    "pid_prop": layout.MODE_PROP,  # C2: PID + u_F2 with its own k2
    "pid_rise": layout.MODE_RISE,  # proposed: PID + u_F2 + u_F3 (eq. 16), k2 = kr (eq. 17)
}
SOURCES = {
    "coupling": layout.SOURCE_COUPLING,
    "hydraulic": layout.SOURCE_HYDRAULIC,
    "acceleration": layout.SOURCE_ACCELERATION,
    "blended": layout.SOURCE_BLENDED,
}
OBSERVER_FILTERS = {
    "lowpass2": layout.FILTER_LOWPASS2,
    "tracking3": layout.FILTER_TRACKING3,
}


def controller_vector(name: str, gains: GainSet,
                      cylinders: tuple[CylinderParams, CylinderParams]) -> np.ndarray:
    """The float64[N_CTRL_PARAMS] vector of controller ``name`` with ``gains``.

    pid_prop (C2) runs u_F = -k2 e_f with its own k2 (``k2_v_n``); pid_rise runs eq. (16)
    with k2 = kr, eq. (17), the loop Theorem 1 is proved for. Both see the same e_f. The
    hydraulic and blended e_f use each cylinder's own piston areas; the acceleration e_f,
    F = m (ÿ1 - ÿ2), uses the mean of the two load masses (equal in Table I).
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
    c = np.zeros(layout.N_CTRL_PARAMS)
    pid = gains.pid
    for i in range(2):
        o = layout.PID_STRIDE * i
        c[o + layout.KP_V_M] = pid.kp_v_m
        c[o + layout.KI_V_M_S] = pid.ki_v_m_s
        c[o + layout.KD_V_S_M] = pid.kd_v_s_m
        c[o + layout.DERIV_TAU_S] = pid.derivative_filter_s
        c[o + layout.U_MIN_V] = -pid.output_limit_v
        c[o + layout.U_MAX_V] = pid.output_limit_v
        c[o + layout.FF1_V_S_M] = pid.velocity_ff_v_s_m
        c[o + layout.FF2_V_S2_M] = pid.acceleration_ff_v_s2_m
        c[o + layout.BIAS_V] = pid.bias_v
        c[o + layout.DEADBAND_V] = pid.deadband_v
        cyl = cylinders[i]
        c[o + layout.RETRACT_GAIN] = (math.sqrt(cyl.area_cap_m2 / cyl.area_rod_m2)
                                      if pid.area_ratio_compensation else 1.0)
    fa = gains.force_adjust
    c[layout.FA_MODE] = CONTROLLERS[name]
    c[layout.FA_K2_V_N] = fa.kr if name == "pid_rise" else fa.k2_v_n
    c[layout.FA_KR] = fa.kr
    c[layout.FA_K1_1_S] = fa.k1_1_s
    c[layout.FA_K_V_S] = fa.robust_gain_v_s
    c[layout.FA_UF3_LIMIT_V] = fa.uf3_limit_v
    c[layout.FA_SOURCE] = SOURCES[fa.source]
    c[layout.FA_EF_TAU_S] = fa.filter_s
    c[layout.FA_MASS_KG] = 0.5 * (cylinders[0].mass_kg + cylinders[1].mass_kg)
    for i, cyl in enumerate(cylinders):
        c[layout.FA_AREAS_M2 + 2 * i] = cyl.area_cap_m2
        c[layout.FA_AREAS_M2 + 2 * i + 1] = cyl.area_rod_m2
    c[layout.FA_SIGN_DEADBAND_N] = fa.sign_deadband_n
    c[layout.FA_CROSSOVER_S] = fa.crossover_s
    c[layout.FA_OBSERVER_FILTER] = OBSERVER_FILTERS[fa.observer_filter]
    c[layout.FA_CYLINDER2_SHARE] = cylinder2_share(fa, cylinders)
    for i, cyl in enumerate(cylinders):
        c[layout.FA_MASSES_KG + i] = cyl.mass_kg
    return c


def with_fixed_axes(params: np.ndarray, fixed_v: tuple[float | None, float | None],
                    force_adjust: bool = True) -> np.ndarray:
    """A copy of the controller vector ``params`` in which each axis whose ``fixed_v`` is a
    number gives that constant command (V), open loop: its P, I, D, feed-forward and
    deadband gains 0, the bias the command. ``force_adjust`` False: no internal-force share
    on either axis (MODE_NONE). Commissioning drives the valves one at a time with it,
    through the same control phase as any run (ehs-rt commission)."""
    c = params.copy()
    for axis, command_v in enumerate(fixed_v):
        if command_v is None:
            continue
        o = layout.PID_STRIDE * axis
        for key in (layout.KP_V_M, layout.KI_V_M_S, layout.KD_V_S_M, layout.FF1_V_S_M,
                    layout.FF2_V_S2_M, layout.DEADBAND_V):
            c[o + key] = 0.0
        c[o + layout.BIAS_V] = float(command_v)
    if not force_adjust or any(v is not None for v in fixed_v):
        # An axis held open loop must not get the other's share of u_F either.
        c[layout.FA_MODE] = layout.MODE_NONE
    return c


class Controller:
    """One of the three synchronous controllers, stepping over preallocated arrays.

    ``step(meas, ref_m, dt_s)`` takes the measurement vector (layout ``kernels.MEAS_*``:
    positions in m, chamber pressures in Pa, load-cell force in N) and returns the output
    vector (``kernels.OUT_*``: valve commands in V, u_F in V, e_f in N). The returned array
    is owned by the controller and overwritten by the next step.
    """

    def __init__(self, name: str, gains: GainSet,
                 cylinders: tuple[CylinderParams, CylinderParams]):
        self.name = name
        self.gains = gains
        self.params = controller_vector(name, gains, cylinders)
        self.state = np.zeros(layout.N_CTRL_STATE)
        self.output = np.zeros(layout.N_CTRL_OUT)

    def reset(self) -> None:
        """Forget integrators, filters and previous samples (bumpless restart from zero)."""
        ck.controller_reset(self.state)
        self.output[:] = 0.0

    def step(self, meas: np.ndarray, ref_m: float, dt_s: float) -> np.ndarray:
        ck.controller_step(self.params, self.state, meas, ref_m, dt_s, self.output)
        return self.output

    def warm_up(self) -> None:
        """Compile (or load from cache) the kernels, then reset: no JIT inside the loop."""
        self.step(np.zeros(signals.N_CONTROL), 0.0, 0.005)
        self.reset()
