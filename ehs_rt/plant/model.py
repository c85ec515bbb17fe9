"""Nonlinear model of two valve-controlled single-rod cylinders coupled through one load.

Per cylinder i (paper eq. 1-11, with the coupling force F_c added to eq. 1)::

    m ÿ_i   = P1 A1 - P2 A2 - B_i ẏ_i - A_f S_f(ẏ_i) - f_i(y, ẏ, t) ∓ F_c
    Ṗ1      = β_i / V1 (-A1 ẏ_i - C_l,i P_L + Q1),   V1 = V01 + A1 y_i
    Ṗ2      = β_i / V2 ( A2 ẏ_i + C_l,i P_L - Q2),   V2 = V02 - A2 y_i
    Q1      = g u [s(u) √(Ps - P1) + s(-u) √(P1 - Pr)]
    Q2      = g u [s(u) √(P2 - Pr) + s(-u) √(Ps - P2)]
    F_c     = k_c (y_1 - y_2) + c_c (ẏ_1 - ẏ_2)   (cylinder 1 gets -F_c, cylinder 2 +F_c)

F_c is the internal force: the force the load transmits between the two rods. It is zero
when the rods move together, and k_c = c_c = 0 makes the axes independent.

Everything here is pure: arrays in, arrays out, no allocation per step.

State vector ``x`` (float64[8]): for cylinder i at offset 4*i: position_m, velocity_m_s,
p1_pa (cap side), p2_pa (rod side).

Parameter vector ``p`` (float64[N_PARAMS]): per-cylinder blocks of CYL_STRIDE values at
offset CYL_STRIDE*i (indices below), followed by the coupling parameters.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ehs_rt import signals

# Per-cylinder parameter indices (offset CYL_STRIDE * i).
MASS_KG = 0
A1_M2 = 1
A2_M2 = 2
V01_M3 = 3
V02_M3 = 4
COULOMB_N = 5
SUPPLY_PA = 6
RETURN_PA = 7
VALVE_GAIN = 8  # g, m^4 / (s V sqrt(N))
VISCOUS_N_S_M = 9
BULK_MODULUS_PA = 10
LEAKAGE_M5_N_S = 11
FRICTION_VELOCITY_M_S = 12  # S_f(v) = tanh(v / FRICTION_VELOCITY_M_S)
VALVE_LIMIT_V = 13
STROKE_MIN_M = 14
STROKE_MAX_M = 15
DIST_CONST_N = 16
DIST_AMPLITUDE_N = 17
DIST_OMEGA_RAD_S = 18
DIST_POSITION_N_M = 19
DIST_VELOCITY_N_S_M = 20
CYL_STRIDE = 21

COUPLING_STIFFNESS_N_M = 2 * CYL_STRIDE
COUPLING_DAMPING_N_S_M = 2 * CYL_STRIDE + 1
N_PARAMS = 2 * CYL_STRIDE + 2

N_STATES = 8
# State offsets within one cylinder's block.
POS = 0
VEL = 1
P1 = 2
P2 = 3


@njit(cache=True, inline="always", error_model="numpy")
def _orifice_flows(u_v: float, p1_pa: float, p2_pa: float, ps_pa: float, pr_pa: float,
                   g: float) -> tuple[float, float]:
    # max(0, .) keeps the root real even when an integration stage overshoots [Pr, Ps].
    if u_v >= 0.0:
        q1 = g * u_v * math.sqrt(max(ps_pa - p1_pa, 0.0))
        q2 = g * u_v * math.sqrt(max(p2_pa - pr_pa, 0.0))
    else:
        q1 = g * u_v * math.sqrt(max(p1_pa - pr_pa, 0.0))
        q2 = g * u_v * math.sqrt(max(ps_pa - p2_pa, 0.0))
    return q1, q2


@njit(cache=True, inline="always", error_model="numpy")
def coupling_force_n(p: np.ndarray, x: np.ndarray) -> float:
    """Internal force F_c in N; positive when cylinder 1 leads cylinder 2."""
    return (p[COUPLING_STIFFNESS_N_M] * (x[0] - x[4])
            + p[COUPLING_DAMPING_N_S_M] * (x[1] - x[5]))


@njit(cache=True, inline="always", error_model="numpy")
def disturbance_n(p: np.ndarray, o: int, y_m: float, v_m_s: float, t_s: float) -> float:
    """The unmodelled f(y, ẏ, t) of eq. (1) for the cylinder whose parameters start at o."""
    f = (p[o + DIST_CONST_N] + p[o + DIST_POSITION_N_M] * y_m
         + p[o + DIST_VELOCITY_N_S_M] * v_m_s)
    amplitude = p[o + DIST_AMPLITUDE_N]
    if amplitude != 0.0:  # sin() is the costliest call of a step: skip it when unused
        f += amplitude * math.sin(p[o + DIST_OMEGA_RAD_S] * t_s)
    return f


@njit(cache=True, error_model="numpy", inline="always")
def derivatives(p: np.ndarray, x: np.ndarray, u_v: np.ndarray, t_s: float,
                dx: np.ndarray) -> None:
    """Write dx/dt of the eight states into ``dx`` for valve commands ``u_v`` (V, saturated)."""
    f_c = coupling_force_n(p, x)
    for i in range(2):
        o = CYL_STRIDE * i
        s = 4 * i
        y = x[s + POS]
        v = x[s + VEL]
        pa = x[s + P1]
        pb = x[s + P2]
        a1 = p[o + A1_M2]
        a2 = p[o + A2_M2]
        q1, q2 = _orifice_flows(u_v[i], pa, pb, p[o + SUPPLY_PA], p[o + RETURN_PA],
                                p[o + VALVE_GAIN])
        leak = p[o + LEAKAGE_M5_N_S] * (pa - pb)
        v1 = p[o + V01_M3] + a1 * y
        v2 = p[o + V02_M3] - a2 * y
        beta = p[o + BULK_MODULUS_PA]
        sign_c = -1.0 if i == 0 else 1.0
        force = (pa * a1 - pb * a2 - p[o + VISCOUS_N_S_M] * v
                 - p[o + COULOMB_N] * math.tanh(v / p[o + FRICTION_VELOCITY_M_S])
                 - disturbance_n(p, o, y, v, t_s) + sign_c * f_c)
        # Resting on an end stop and pushed into it: the stop carries the force and the rod
        # does not move, so the chambers see v = 0 (otherwise oil would vanish into the stop).
        if (y >= p[o + STROKE_MAX_M] and v >= 0.0 and force >= 0.0) or (
                y <= p[o + STROKE_MIN_M] and v <= 0.0 and force <= 0.0):
            v = 0.0
            force = 0.0
        dx[s + POS] = v
        dx[s + VEL] = force / p[o + MASS_KG]
        dx[s + P1] = beta / v1 * (-a1 * v - leak + q1)
        dx[s + P2] = beta / v2 * (a2 * v + leak - q2)


@njit(cache=True, error_model="numpy")
def saturate_valve(p: np.ndarray, u_cmd_v: np.ndarray, u_v: np.ndarray) -> None:
    """Valve saturation: clip each command to ±VALVE_LIMIT_V into ``u_v``."""
    for i in range(2):
        lim = p[CYL_STRIDE * i + VALVE_LIMIT_V]
        u_v[i] = min(max(u_cmd_v[i], -lim), lim)


@njit(cache=True, error_model="numpy")
def enforce_limits(p: np.ndarray, x: np.ndarray) -> None:
    """Pressures into [Pr, Ps]; inelastic end stops (the rod stops dead at the stroke end)."""
    for i in range(2):
        o = CYL_STRIDE * i
        s = 4 * i
        pr = p[o + RETURN_PA]
        ps = p[o + SUPPLY_PA]
        x[s + P1] = min(max(x[s + P1], pr), ps)
        x[s + P2] = min(max(x[s + P2], pr), ps)
        if x[s + POS] <= p[o + STROKE_MIN_M]:
            x[s + POS] = p[o + STROKE_MIN_M]
            x[s + VEL] = max(x[s + VEL], 0.0)
        elif x[s + POS] >= p[o + STROKE_MAX_M]:
            x[s + POS] = p[o + STROKE_MAX_M]
            x[s + VEL] = min(x[s + VEL], 0.0)


@njit(cache=True, error_model="numpy")
def rk4_advance(p: np.ndarray, x: np.ndarray, u_cmd_v: np.ndarray, t_s: float, dt_s: float,
                substeps: int, work: np.ndarray) -> None:
    """Advance ``x`` in place by dt_s with ``substeps`` RK4 steps, valve input held (ZOH).

    ``work`` is caller-owned scratch of shape (6, N_STATES): k1..k4, a stage state, and the
    saturated valve input in work[5, :2]. Nothing is allocated here.
    """
    u_v = work[5, :2]
    saturate_valve(p, u_cmd_v, u_v)
    h = dt_s / substeps
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    xs = work[4]
    t = t_s
    for _ in range(substeps):
        derivatives(p, x, u_v, t, k1)
        for j in range(N_STATES):
            xs[j] = x[j] + 0.5 * h * k1[j]
        derivatives(p, xs, u_v, t + 0.5 * h, k2)
        for j in range(N_STATES):
            xs[j] = x[j] + 0.5 * h * k2[j]
        derivatives(p, xs, u_v, t + 0.5 * h, k3)
        for j in range(N_STATES):
            xs[j] = x[j] + h * k3[j]
        derivatives(p, xs, u_v, t + h, k4)
        for j in range(N_STATES):
            x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        enforce_limits(p, x)
        t += h


def new_work() -> np.ndarray:
    """Scratch for :func:`rk4_advance`, allocated once by the caller."""
    return np.zeros((6, N_STATES))


@njit(cache=True, error_model="numpy")
def sample_sensors(p: np.ndarray, x: np.ndarray, meas: np.ndarray) -> None:
    """What ideal sensors read from state x, into the slots of :mod:`ehs_rt.signals`
    (quantization and noise are the CAN layer's job)."""
    meas[signals.POSITION1_M] = x[0]
    meas[signals.POSITION2_M] = x[4]
    meas[signals.P1_CYL1_PA] = x[2]
    meas[signals.P2_CYL1_PA] = x[3]
    meas[signals.P1_CYL2_PA] = x[6]
    meas[signals.P2_CYL2_PA] = x[7]
    meas[signals.FORCE_N] = coupling_force_n(p, x)
