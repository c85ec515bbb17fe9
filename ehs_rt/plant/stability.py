"""How many RK4 steps per control period the plant needs: from its fastest modes.

One explicit RK4 step per period is unstable once h λ leaves RK4's stability region
|R(z)| <= 1, R(z) = 1 + z + z²/2 + z³/6 + z⁴/24, for an eigenvalue λ of the plant's Jacobian
(h the step). The stiff mode of this plant is the difference mode of the coupled rods,
ω ≈ sqrt(2 (k_c + hydraulic stiffness) / m): 707 rad/s at k_c = 1e7 N/m, where one step per
5 ms (h ω = 3.5 > 2√2) lets the rods ring up until they hit the end stops, silently.

:func:`substeps_for` is the one place that turns ``plant.yaml: substeps`` and a control
period into a step count: ``auto`` picks the smallest count with margin (logged when it is
more than 1), an explicit count that is too small is a ConfigError that says how many are
needed. It runs once at start-up (finite differences and numpy eigenvalues, ~1 ms; cached),
never in the loop.

Operating points (:func:`operating_points`): the configured initial state, both rods at
rest, with the valves closed and at ±their limit (the flow gain's pressure slope grows with
|u|), at the configured position and near both stroke ends (smallest chamber volume: the
stiffest oil column). Velocity 0 is where the friction law tanh(v / v_f) is steepest.
Pressures are kept 5 % of (Ps - Pr) inside [Pr, Ps]: the square-root orifice law's slope
is unbounded at Ps and Pr, but a chamber meeting them (a rod stalled at a stop) is a
one-sided saturation that the model's clamp handles, not a mode the steps must resolve.

Margin (:data:`STEP_MARGIN` = 4): n is chosen so that 4 λ h / n, not only λ h / n, lies in
the stability region: the step could be four times longer and still be stable. Not the
boundary, because the difference mode is near-undamped (ζ ≈ 0.02 at k_c = 1e7 N/m), so h λ
sits next to the imaginary axis, where |R| climbs steeply past 2√2 (|R(2.85i)| = 1.055 per
step: e-fold in 20 steps; an eigenvalue a few percent above the estimate diverges), and
where just inside it RK4 damps the mode hard (|R(2.4i)| = 0.52 per step): the load cell would
not see the ringing the plant has. A factor 2 (h |λ| <= 1.41) is stable but still adds an
artificial damping ratio of 0.031, more than the mode's own; a factor 4 (h |λ| <= 0.71) adds
0.0012 and a phase error of 0.17 % per radian, and leaves the default plant at one step from
100 to 1000 Hz. Measured against 100 substeps (docs/paper-notes.md): the per-window errors
of Tables II/III within 0.5 % (2 % at k_c = 1e8 and 100 Hz), the internal force within 2 %.
Growing modes (Re λ > 0, e.g. a negative disturbance stiffness) are the plant's own
instability, not the integrator's: only their oscillatory part is checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ehs_rt import log
from ehs_rt.config.schema import MAX_SUBSTEPS, ConfigError, PlantConfig
from ehs_rt.plant import model as pm
from ehs_rt.plant.params import initial_state, plant_vector

AUTO = "auto"
STEP_MARGIN = 4.0  # n such that STEP_MARGIN * h λ / n is still inside the stability region
# RK4's stability region lies within |z| < 2.96 (its widest point, near arg z = 100°): a
# lower bound for the search.
_REGION_RADIUS = 2.96
_STROKE_INSET = 1e-3  # operating points this share of the stroke inside the end stops
_PRESSURE_INSET = 0.05  # ... and this share of Ps - Pr inside [Pr, Ps]
_FD_RELATIVE = 1e-6  # finite-difference step, relative to each state's scale


def rk4_amplification(z: complex | np.ndarray) -> np.ndarray:
    """|R(z)| of one RK4 step for z = h λ (the scalar test equation x' = λ x)."""
    z = np.asarray(z, dtype=complex)
    return np.abs(1.0 + z * (1.0 + z * (0.5 + z * (1.0 / 6.0 + z / 24.0))))


def jacobian(p: np.ndarray, x: np.ndarray, u_v: np.ndarray, t_s: float = 0.0) -> np.ndarray:
    """d(dx/dt)/dx at (x, u_v) by central differences, float64[8, 8]."""
    n = pm.N_STATES
    scale = _state_scales(p)
    jac = np.empty((n, n))
    f_plus = np.empty(n)
    f_minus = np.empty(n)
    u = np.ascontiguousarray(u_v, dtype=float)
    for j in range(n):
        delta = _FD_RELATIVE * scale[j]
        xp = np.array(x, dtype=float)
        xm = xp.copy()
        xp[j] += delta
        xm[j] -= delta
        pm.derivatives(p, xp, u, t_s, f_plus)
        pm.derivatives(p, xm, u, t_s, f_minus)
        jac[:, j] = (f_plus - f_minus) / (2.0 * delta)
    return jac


def _state_scales(p: np.ndarray) -> np.ndarray:
    """A typical size of each state: the stroke, the friction law's velocity, Ps - Pr."""
    scale = np.empty(pm.N_STATES)
    for i in range(2):
        o = pm.CYL_STRIDE * i
        s = 4 * i
        scale[s + pm.POS] = p[o + pm.STROKE_MAX_M] - p[o + pm.STROKE_MIN_M]
        scale[s + pm.VEL] = p[o + pm.FRICTION_VELOCITY_M_S]
        scale[s + pm.P1] = scale[s + pm.P2] = p[o + pm.SUPPLY_PA] - p[o + pm.RETURN_PA]
    return scale


def operating_points(p: np.ndarray, x0: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(state, valve input) pairs where the modes are taken (see the module docstring)."""
    points = []
    for where in ("initial", "min", "max"):
        x = np.array(x0, dtype=float)
        for i in range(2):
            o = pm.CYL_STRIDE * i
            s = 4 * i
            low, high = p[o + pm.STROKE_MIN_M], p[o + pm.STROKE_MAX_M]
            inset = _STROKE_INSET * (high - low)
            y = {"initial": x[s + pm.POS], "min": low, "max": high}[where]
            x[s + pm.POS] = min(max(y, low + inset), high - inset)
            x[s + pm.VEL] = 0.0
            pr, ps = p[o + pm.RETURN_PA], p[o + pm.SUPPLY_PA]
            margin = _PRESSURE_INSET * (ps - pr)
            for k in (pm.P1, pm.P2):
                x[s + k] = min(max(x[s + k], pr + margin), ps - margin)
        for sign in (0.0, 1.0, -1.0):
            u = sign * np.array([p[pm.VALVE_LIMIT_V], p[pm.CYL_STRIDE + pm.VALVE_LIMIT_V]])
            points.append((x, u))
    return points


def plant_eigenvalues(p: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Every eigenvalue (1/s) of the Jacobian at every operating point, one flat array."""
    return np.concatenate([np.linalg.eigvals(jacobian(p, x, u))
                           for x, u in operating_points(p, x0)])


def _checked(eigenvalues_1_s: np.ndarray) -> np.ndarray:
    # A growing mode's real part is physics, not the integrator's doing (module docstring).
    return np.minimum(eigenvalues_1_s.real, 0.0) + 1j * eigenvalues_1_s.imag


def stable_substeps(eigenvalues_1_s: np.ndarray, period_s: float,
                    margin: float = STEP_MARGIN) -> int:
    """The smallest n <= MAX_SUBSTEPS with every margin * λ period / n inside RK4's
    stability region; MAX_SUBSTEPS + 1 if there is none."""
    z = _checked(np.asarray(eigenvalues_1_s)) * (margin * period_s)
    if z.size == 0:
        return 1
    largest = float(np.max(np.abs(z)))
    first = max(1, math.ceil(largest / _REGION_RADIUS))
    for n in range(first, MAX_SUBSTEPS + 1):
        if np.all(rk4_amplification(z / n) <= 1.0):
            return n
    return MAX_SUBSTEPS + 1


@dataclass(frozen=True)
class StepNeed:
    """What the plant needs at one control period."""

    needed: int  # with STEP_MARGIN: what auto chooses, the least an explicit count may be
    stable_from: int  # the least count that is stable at all (no margin)
    fastest_rad_s: float  # |λ| of the mode that sets the count (the largest |λ| if n = 1)
    coupling_stiffness_n_m: float


@lru_cache(maxsize=256)
def _need(p_bytes: bytes, x0_bytes: bytes, period_s: float) -> StepNeed:
    # Writable copies: a read-only array would be one more numba specialization to compile.
    p = np.frombuffer(p_bytes).copy()
    eig = plant_eigenvalues(p, np.frombuffer(x0_bytes).copy())
    per_mode = [stable_substeps(eig[j:j + 1], period_s) for j in range(eig.size)]
    # The mode that sets the count: the one needing the most substeps on its own (of those,
    # the fastest), which is the fastest mode when one step is enough.
    binding = max(range(eig.size), key=lambda j: (per_mode[j], abs(eig[j])))
    return StepNeed(needed=stable_substeps(eig, period_s),
                    stable_from=stable_substeps(eig, period_s, margin=1.0),
                    fastest_rad_s=float(abs(eig[binding])),
                    coupling_stiffness_n_m=float(p[pm.COUPLING_STIFFNESS_N_M]))


def step_need(plant: PlantConfig, period_s: float,
              plant_vec: np.ndarray | None = None) -> StepNeed:
    """The substeps ``plant`` (or ``plant_vec``, its packed and maybe perturbed parameters)
    needs at ``period_s``."""
    p = plant_vector(plant) if plant_vec is None else np.asarray(plant_vec, dtype=np.float64)
    return _need(p.tobytes(), initial_state(plant).tobytes(), float(period_s))


def _short(x: float) -> str:
    """1e7, not 1e+07."""
    text = f"{x:.3g}"
    mantissa, e, exponent = text.partition("e")
    return f"{mantissa}e{int(exponent)}" if e else text


def substeps_problem(plant: PlantConfig, period_s: float, plant_vec: np.ndarray | None = None,
                     file: str | Path = "plant.yaml") -> str | None:
    """The problem with ``plant.substeps`` at ``period_s`` as a config-file message, or None
    (``auto``, or an explicit count that is enough)."""
    if plant.substeps == AUTO:
        need = step_need(plant, period_s, plant_vec)
        if need.needed > MAX_SUBSTEPS:
            return (f"{file}: substeps: auto: this plant needs more than {MAX_SUBSTEPS} RK4 "
                    f"steps per {period_s * 1e3:g} ms period (fastest mode "
                    f"{need.fastest_rad_s:.0f} rad/s, coupling stiffness "
                    f"{_short(need.coupling_stiffness_n_m)} N/m): too stiff to simulate")
        return None
    n = int(plant.substeps)
    need = step_need(plant, period_s, plant_vec)
    if n >= need.needed:
        return None
    verb = "are" if n > 1 else "is"
    verdict = (f"{verb} unstable" if n < need.stable_from
               else f"{verb} within a factor {STEP_MARGIN:g} of RK4's stability limit")
    needed = (f"at least {need.needed}" if need.needed <= MAX_SUBSTEPS
              else f"more than {MAX_SUBSTEPS}")
    return (f"{file}: substeps: {n} RK4 step{'s' if n > 1 else ''} per {period_s * 1e3:g} ms "
            f"period {verdict} for this plant (fastest mode {need.fastest_rad_s:.0f} rad/s, "
            f"coupling stiffness {_short(need.coupling_stiffness_n_m)} N/m); needs {needed}, "
            "or substeps: auto")


def substeps_for(plant: PlantConfig, period_s: float, plant_vec: np.ndarray | None = None,
                 file: str | Path = "plant.yaml") -> int:
    """RK4 steps per period of ``period_s`` for ``plant`` (parameters ``plant_vec`` if
    given): ``plant.substeps`` if it is enough, the chosen count for ``auto``.

    Every user of ``plant.substeps`` calls this rather than reading the field. ConfigError
    (naming ``file``) if an explicit count is too small, with the count needed; an ``auto``
    choice above 1 is logged (event ``plant_substeps``).
    """
    problem = substeps_problem(plant, period_s, plant_vec, file)
    if problem is not None:
        raise ConfigError([problem])
    if plant.substeps != AUTO:
        return int(plant.substeps)
    need = step_need(plant, period_s, plant_vec)
    if need.needed > 1:
        _log_choice(need, float(period_s))
    return need.needed


@lru_cache(maxsize=256)
def _log_choice(need: StepNeed, period_s: float) -> None:
    # Once per distinct choice in a process: a tuning sweep simulates the same plant often.
    log.get().info("plant_substeps", substeps=need.needed, period_ms=period_s * 1e3,
                   fastest_mode_rad_s=round(need.fastest_rad_s, 1),
                   coupling_stiffness_n_m=need.coupling_stiffness_n_m,
                   stable_from=need.stable_from)
