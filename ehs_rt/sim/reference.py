"""An independent reference of the plant: plain Python equations, ``scipy.integrate.solve_ivp``.

This exists to check :mod:`ehs_rt.plant.model` (numba RK4) and to be the baseline of
``ehs-rt bench --sim``. The equations are written here again from the paper (eq. 1-11) plus
the load coupling F_c, and read the typed :class:`PlantConfig` directly, so neither the
numba kernel nor the parameter packing of :mod:`ehs_rt.plant.params` is trusted::

    m ÿ_i = P1 A1 - P2 A2 - B ẏ_i - A_f tanh(ẏ_i / v_f) - f_i(y_i, ẏ_i, t) ∓ F_c
    Ṗ1    = β / (V01 + A1 y_i) (-A1 ẏ_i - C_l (P1 - P2) + Q1)
    Ṗ2    = β / (V02 - A2 y_i) ( A2 ẏ_i + C_l (P1 - P2) - Q2)
    F_c   = k_c (y_1 - y_2) + c_c (ẏ_1 - ẏ_2)     (cylinder 1 gets -F_c, cylinder 2 +F_c)

Integration is piecewise, one ``solve_ivp`` call per control period with the valve input
held (zero-order hold); the right-hand side is smooth within a period because the orifice
branch s(u) only changes with u. At each period boundary pressures are clamped to [Pr, Ps]
and the inelastic end stops applied, which is what the numba model does after every RK4
step (the same thing when it takes one step per period).

State layout, as in the numba model: for cylinder i at offset 4*i: position_m, velocity_m_s,
p1_pa (cap side), p2_pa (rod side). scipy is imported only when integrating: it is a test
and benchmark dependency, not a runtime one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ehs_rt import signals
from ehs_rt.config.schema import Config, CylinderParams, PlantConfig
from ehs_rt.control import kernels as ck
from ehs_rt.control import layout
from ehs_rt.control.controllers import controller_vector
from ehs_rt.control.trajectory import reference_m, trajectory_vector
from ehs_rt.record import TEL, TEL_COLUMNS, RunRecord, n_periods

# Named as the telemetry columns, so a state row drops into a telemetry row by name.
STATE_NAMES = (
    "position1_m", "velocity1_m_s", "p1_cyl1_pa", "p2_cyl1_pa",
    "position2_m", "velocity2_m_s", "p1_cyl2_pa", "p2_cyl2_pa",
)
N_STATES = len(STATE_NAMES)


@dataclass(frozen=True)
class Tolerance:
    """solve_ivp settings; one absolute tolerance per kind of state, in that state's unit."""

    method: str = "DOP853"
    rtol: float = 1e-11
    atol_position_m: float = 1e-13
    atol_velocity_m_s: float = 1e-13
    atol_pressure_pa: float = 1e-5

    def atol_vector(self) -> np.ndarray:
        """The per-state atol of solve_ivp, in the state layout."""
        one = [self.atol_position_m, self.atol_velocity_m_s, self.atol_pressure_pa,
               self.atol_pressure_pa]
        return np.array(one + one)


# Close to exact: what the numba kernel is checked against.
TIGHT = Tolerance()
# What a careful user would pick for a study (scipy's default method, micrometre-level
# positions): the baseline of the benchmark.
BENCH = Tolerance(method="RK45", rtol=1e-6, atol_position_m=1e-9, atol_velocity_m_s=1e-9,
                  atol_pressure_pa=1.0)


def initial_state(plant: PlantConfig) -> np.ndarray:
    """Both cylinders at rest at the configured position and chamber pressures."""
    ini = plant.initial
    one = [ini.position_m, 0.0, ini.pressure_cap_pa, ini.pressure_rod_pa]
    return np.array(one + one)


def saturated_valve_v(plant: PlantConfig, command_v: np.ndarray) -> tuple[float, float]:
    """The valve inputs after the ±valve_limit_v saturation of each amplifier."""
    return tuple(min(max(float(u), -c.valve_limit_v), c.valve_limit_v)
                 for u, c in zip(command_v, plant.cylinders, strict=True))


def _orifice_flows_m3_s(c: CylinderParams, valve_v: float, p_cap_pa: float,
                        p_rod_pa: float) -> tuple[float, float]:
    """Q1 (into the cap side) and Q2 (out of the rod side), eq. (8)-(11)."""
    ps = c.supply_pressure_pa
    pr = c.return_pressure_pa
    # A solver stage may step a pressure just past Pr or Ps; the flow there is zero, not NaN.
    if valve_v >= 0.0:
        root_cap = math.sqrt(max(ps - p_cap_pa, 0.0))
        root_rod = math.sqrt(max(p_rod_pa - pr, 0.0))
    else:
        root_cap = math.sqrt(max(p_cap_pa - pr, 0.0))
        root_rod = math.sqrt(max(ps - p_rod_pa, 0.0))
    return c.valve_gain * valve_v * root_cap, c.valve_gain * valve_v * root_rod


def _cylinder_rates(c: CylinderParams, t_s: float, position_m: float, velocity_m_s: float,
                    p_cap_pa: float, p_rod_pa: float, valve_v: float,
                    coupling_force_n: float) -> tuple[float, float, float, float]:
    q_cap, q_rod = _orifice_flows_m3_s(c, valve_v, p_cap_pa, p_rod_pa)
    leakage_m3_s = c.leakage_m5_n_s * (p_cap_pa - p_rod_pa)
    disturbance_n = (c.disturbance_constant_n
                     + c.disturbance_amplitude_n
                     * math.sin(2.0 * math.pi * c.disturbance_frequency_hz * t_s)
                     + c.disturbance_position_n_m * position_m
                     + c.disturbance_velocity_n_s_m * velocity_m_s)
    force_n = (p_cap_pa * c.area_cap_m2 - p_rod_pa * c.area_rod_m2
               - c.viscous_damping_n_s_m * velocity_m_s
               - c.coulomb_friction_n * math.tanh(velocity_m_s / c.friction_velocity_m_s)
               - disturbance_n + coupling_force_n)
    volume_cap_m3 = c.volume_cap_m3 + c.area_cap_m2 * position_m
    volume_rod_m3 = c.volume_rod_m3 - c.area_rod_m2 * position_m
    return (velocity_m_s,
            force_n / c.mass_kg,
            c.bulk_modulus_pa / volume_cap_m3
            * (-c.area_cap_m2 * velocity_m_s - leakage_m3_s + q_cap),
            c.bulk_modulus_pa / volume_rod_m3
            * (c.area_rod_m2 * velocity_m_s + leakage_m3_s - q_rod))


def coupling_force_n(plant: PlantConfig, state: np.ndarray) -> float:
    """F_c, positive when cylinder 1 leads cylinder 2 (what the load cell reads)."""
    k = plant.coupling
    return (k.stiffness_n_m * (state[0] - state[4])
            + k.damping_n_s_m * (state[1] - state[5]))


def derivatives(t_s: float, state: np.ndarray, plant: PlantConfig,
                valve_v: tuple[float, float]) -> list[float]:
    """dx/dt of the eight states for saturated valve inputs ``valve_v`` (V); the argument
    order is solve_ivp's ``fun(t, y, *args)``."""
    f_c = coupling_force_n(plant, state)
    c1, c2 = plant.cylinders
    return [*_cylinder_rates(c1, t_s, state[0], state[1], state[2], state[3], valve_v[0], -f_c),
            *_cylinder_rates(c2, t_s, state[4], state[5], state[6], state[7], valve_v[1], f_c)]


def apply_limits(plant: PlantConfig, state: np.ndarray) -> None:
    """Clamp pressures into [Pr, Ps]; at an end stop the rod keeps no velocity into the stop."""
    for i, c in enumerate(plant.cylinders):
        s = 4 * i
        for j in (s + 2, s + 3):
            state[j] = min(max(state[j], c.return_pressure_pa), c.supply_pressure_pa)
        if state[s] <= c.stroke_min_m:
            state[s] = c.stroke_min_m
            state[s + 1] = max(state[s + 1], 0.0)
        elif state[s] >= c.stroke_max_m:
            state[s] = c.stroke_max_m
            state[s + 1] = min(state[s + 1], 0.0)


class PiecewisePlant:
    """The plant advanced one control period at a time by ``solve_ivp``."""

    def __init__(self, plant: PlantConfig, tolerance: Tolerance = TIGHT):
        # scipy is the test extra's, not a core dependency: imported by whoever runs this.
        from scipy.integrate import solve_ivp

        self._solve_ivp = solve_ivp
        self.plant = plant
        self.tolerance = tolerance
        self._atol = tolerance.atol_vector()

    def advance(self, state: np.ndarray, command_v: np.ndarray, t_s: float,
                period_s: float) -> np.ndarray:
        """The state one period after ``state`` at t_s, valve command held over the period."""
        valve_v = saturated_valve_v(self.plant, command_v)
        sol = self._solve_ivp(derivatives, (t_s, t_s + period_s), state,
                              method=self.tolerance.method, rtol=self.tolerance.rtol,
                              atol=self._atol, args=(self.plant, valve_v))
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at t = {t_s} s: {sol.message}")
        end = sol.y[:, -1].copy()
        apply_limits(self.plant, end)
        return end


def simulate_open_loop(plant: PlantConfig, command_v: np.ndarray, period_s: float,
                       state0: np.ndarray | None = None,
                       tolerance: Tolerance = TIGHT) -> np.ndarray:
    """States at t = 0, T, ..., nT for valve commands ``command_v`` of shape (n, 2), volts.

    Command k is held over [kT, (k+1)T). Returns shape (n + 1, 8), row 0 the initial state.
    """
    commands = np.asarray(command_v, dtype=float)
    if commands.ndim != 2 or commands.shape[1] != 2:
        raise ValueError(f"command_v must have shape (n, 2), got {commands.shape}")
    stepper = PiecewisePlant(plant, tolerance)
    states = np.empty((commands.shape[0] + 1, N_STATES))
    states[0] = initial_state(plant) if state0 is None else state0
    for k, command in enumerate(commands):
        states[k + 1] = stepper.advance(states[k], command, k * period_s, period_s)
    return states


def simulate_closed_loop(config: Config, case: str, controller: str,
                         duration_s: float | None = None, tolerance: Tolerance = TIGHT,
                         progress: Callable[[int, int], None] | None = None) -> RunRecord:
    """The closed loop of :func:`ehs_rt.sim.offline.simulate`, with this reference plant.

    The controller is the same numba kernel, stepped once per period on ideal measurements
    taken at t_k; ``progress(k, n)`` is called every 1000 periods and at the end.
    """
    if case not in config.cases:
        raise ValueError(f"unknown case {case!r}; known: {', '.join(config.cases)}")
    spec = config.cases[case]
    period_s = config.period_s
    n = n_periods(duration_s if duration_s is not None else spec.duration_s, period_s)
    plant = config.plant
    ctrl_params = controller_vector(controller, config.gains, plant.cylinders)
    ctrl_state = np.zeros(layout.N_CTRL_STATE)
    ctrl_out = np.zeros(layout.N_CTRL_OUT)
    meas = np.zeros(signals.N_CONTROL)
    traj = trajectory_vector(spec.trajectory)
    stepper = PiecewisePlant(plant, tolerance)
    state = initial_state(plant)
    tel = np.zeros((n, len(TEL_COLUMNS)))
    for k in range(n):
        t_s = k * period_s
        force_n = coupling_force_n(plant, state)
        meas[signals.POSITION1_M] = state[0]
        meas[signals.POSITION2_M] = state[4]
        meas[signals.P1_CYL1_PA] = state[2]
        meas[signals.P2_CYL1_PA] = state[3]
        meas[signals.P1_CYL2_PA] = state[6]
        meas[signals.P2_CYL2_PA] = state[7]
        meas[signals.FORCE_N] = force_n
        ref_m = reference_m(traj, t_s)
        ck.controller_step(ctrl_params, ctrl_state, meas, ref_m, period_s, ctrl_out)
        command_v = ctrl_out[[layout.OUT_U1_V, layout.OUT_U2_V]]
        row = tel[k]
        row[TEL["time_s"]] = t_s
        row[TEL["reference_m"]] = ref_m
        for j, name in enumerate(STATE_NAMES):
            row[TEL[name]] = state[j]
        row[TEL["internal_force_n"]] = force_n
        row[TEL["command1_v"]] = command_v[0]
        row[TEL["command2_v"]] = command_v[1]
        row[TEL["force_adjust_v"]] = ctrl_out[layout.OUT_UF_V]
        row[TEL["e_f"]] = ctrl_out[layout.OUT_EF]
        state = stepper.advance(state, command_v, t_s, period_s)
        if progress is not None and ((k + 1) % 1000 == 0 or k + 1 == n):
            progress(k + 1, n)
    return RunRecord(case=case, controller=controller, gains=config.gains.name,
                     period_s=period_s, telemetry=tel)
