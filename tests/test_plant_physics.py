"""Physical properties the numba plant must have, whatever the controller does."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

from ehs_rt.config import Config, load_config
from ehs_rt.config.schema import CylinderParams, PlantConfig
from ehs_rt.plant import model as pm
from ehs_rt.plant.params import initial_state, plant_vector
from ehs_rt.sim.offline import open_loop, simulate

CONFIG = load_config()
PERIOD_S = CONFIG.period_s
CASES = ("sine", "square")
CONTROLLERS = ("pid", "pid_prop", "pid_rise")
PRESSURE_COLUMNS = (("p1_cyl1_pa", "p2_cyl1_pa"), ("p1_cyl2_pa", "p2_cyl2_pa"))


def _with_plant(config: Config, **changes: object) -> Config:
    return dataclasses.replace(config, plant=dataclasses.replace(config.plant, **changes))


def _uncoupled(plant: PlantConfig) -> PlantConfig:
    return dataclasses.replace(
        plant, coupling=dataclasses.replace(plant.coupling, stiffness_n_m=0.0, damping_n_s_m=0.0))


def _with_load_n(plant: PlantConfig, force_n: float) -> PlantConfig:
    """The same constant external force f on both cylinders (eq. 1: it opposes +y)."""
    return dataclasses.replace(plant, cylinders=tuple(
        dataclasses.replace(c, disturbance_constant_n=force_n) for c in plant.cylinders))


def numba_open_loop(plant: PlantConfig, command_v: np.ndarray, substeps: int = 1,
                    state0: np.ndarray | None = None) -> np.ndarray:
    """States at every period boundary (row 0: the initial state), through pm.rk4_advance."""
    return open_loop(plant, command_v, PERIOD_S, substeps, state0)


def _held_v(duration_s: float, u1_v: float, u2_v: float) -> np.ndarray:
    return np.tile([u1_v, u2_v], (round(duration_s / PERIOD_S), 1))


def _assert_within_limits(plant: PlantConfig, states: np.ndarray) -> None:
    assert np.all(np.isfinite(states))
    for i, c in enumerate(plant.cylinders):
        s = 4 * i
        assert np.all(states[:, s] >= c.stroke_min_m)
        assert np.all(states[:, s] <= c.stroke_max_m)
        assert np.all(states[:, s + 2:s + 4] >= c.return_pressure_pa)
        assert np.all(states[:, s + 2:s + 4] <= c.supply_pressure_pa)


# --- closed loop -----------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_identical_cylinders_stay_in_sync(case: str, controller: str) -> None:
    c1 = CONFIG.plant.cylinders[0]
    assert (c1.disturbance_constant_n, c1.disturbance_amplitude_n, c1.disturbance_position_n_m,
            c1.disturbance_velocity_n_s_m) == (0.0, 0.0, 0.0, 0.0)
    result = simulate(_with_plant(CONFIG, cylinders=(c1, c1)), case, controller)
    sync_m = np.abs(result.column("position1_m") - result.column("position2_m"))
    assert np.max(sync_m) < 1e-12
    assert np.ptp(result.column("position1_m")) > 0.1  # it did move


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_closed_loop_pressures_within_supply_and_return(case: str, controller: str) -> None:
    result = simulate(CONFIG, case, controller)
    for c, names in zip(CONFIG.plant.cylinders, PRESSURE_COLUMNS, strict=True):
        for name in names:
            pressure_pa = result.column(name)
            assert np.all(np.isfinite(pressure_pa))
            assert np.all(pressure_pa >= c.return_pressure_pa)
            assert np.all(pressure_pa <= c.supply_pressure_pa)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_one_rk4_step_per_period_gives_the_same_sync_errors(case: str, controller: str) -> None:
    # docs/architecture.md: one RK4 step per 5 ms gives the same tables as 50 substeps.
    windows = CONFIG.runtime.windows_s
    one = simulate(CONFIG, case, controller).metrics(windows)["sync_error_max_m"]
    fine = simulate(_with_plant(CONFIG, substeps=50), case, controller).metrics(windows)[
        "sync_error_max_m"]
    assert one.keys() == fine.keys() and len(one) == len(windows)
    for window, error_m in fine.items():
        assert one[window] == pytest.approx(error_m, rel=0.02), window


# --- open loop: limits -----------------------------------------------------------------------

def _bang_bang_v(duration_s: float, half_period_s: float, level_v: float) -> np.ndarray:
    n = round(duration_s / PERIOD_S)
    half = round(half_period_s / PERIOD_S)
    level = np.where((np.arange(n) // half) % 2 == 0, level_v, -level_v)
    return np.stack([level, level], axis=1)


def test_saturated_bang_bang_keeps_pressures_within_limits() -> None:
    # Reversing a saturated valve at 1 m/s drains one chamber below Pr and would pump the
    # other past Ps: the clamps must hold, and this input must actually reach them.
    plant = CONFIG.plant
    states = numba_open_loop(plant, _bang_bang_v(6.0, 0.25, 20.0))
    _assert_within_limits(plant, states)
    pressures = states[:, [2, 3, 6, 7]]
    assert np.any(pressures == plant.cylinders[0].supply_pressure_pa)
    assert np.any(pressures == plant.cylinders[0].return_pressure_pa)


@pytest.mark.parametrize("substeps", [1, 50])
@pytest.mark.parametrize("coupled", [True, False])
def test_end_stops_hold(substeps: int, coupled: bool) -> None:
    # Saturated into one end, then the other. Uncoupled, the cylinders go opposite ways.
    plant = CONFIG.plant if coupled else _uncoupled(CONFIG.plant)
    sign2 = 1.0 if coupled else -1.0
    command_v = np.concatenate([_held_v(2.0, 20.0, 20.0 * sign2),
                                _held_v(2.0, -20.0, -20.0 * sign2)])
    states = numba_open_loop(plant, command_v, substeps)
    _assert_within_limits(plant, states)
    half = command_v.shape[0] // 2
    c1, c2 = plant.cylinders
    ends = ((c1.stroke_max_m, c1.stroke_min_m),
            (c2.stroke_max_m, c2.stroke_min_m) if coupled else (c2.stroke_min_m, c2.stroke_max_m))
    for i, (first_end_m, second_end_m) in enumerate(ends):
        assert states[half, 4 * i] == first_end_m
        assert states[half, 4 * i + 1] == 0.0  # inelastic: the rod rests at the stop
        assert states[-1, 4 * i] == second_end_m
        assert states[-1, 4 * i + 1] == 0.0


def _end_stop_gap_pa(c: CylinderParams, valve_v: float) -> float:
    """Ps - P1 = P2 - Pr at rest at the extended stop with a held valve.

    v = 0 in eq. (2)-(3): Q1 = C_l (P1 - P2) = Q2, with eq. (8)-(11) for u > 0:
    g u sqrt(Ps - P1) = g u sqrt(P2 - Pr) = C_l (P1 - P2), so both gaps equal one d with
    g u sqrt(d) = C_l (Ps - Pr - 2 d); the left side rises and the right falls in d: bisect.
    """
    span_pa = c.supply_pressure_pa - c.return_pressure_pa
    low, high = 0.0, 0.5 * span_pa
    for _ in range(200):
        d = 0.5 * (low + high)
        if c.valve_gain * valve_v * math.sqrt(d) < c.leakage_m5_n_s * (span_pa - 2.0 * d):
            low = d
        else:
            high = d
    return 0.5 * (low + high)


@pytest.mark.parametrize("substeps", [1, 200])
def test_pressures_at_rest_against_the_stop(substeps: int) -> None:
    plant = CONFIG.plant
    valve_v = plant.cylinders[0].valve_limit_v
    states = numba_open_loop(plant, _held_v(3.0, valve_v, valve_v), substeps)
    for i, c in enumerate(plant.cylinders):
        s = 4 * i
        assert states[-1, s] == c.stroke_max_m
        gap_pa = _end_stop_gap_pa(c, valve_v)
        assert c.supply_pressure_pa - states[-1, s + 2] == pytest.approx(gap_pa, rel=0.01)
        assert states[-1, s + 3] - c.return_pressure_pa == pytest.approx(gap_pa, rel=0.01)


@pytest.mark.parametrize("substeps", [1, 50])
@pytest.mark.parametrize(("p_cap", "p_rod", "velocity_m_s", "valve_v"), [
    ("supply", "return", 0.0, 50.0),
    ("supply", "return", -1.0, 50.0),   # moving into the full cap side: P1 pushed past Ps
    ("return", "supply", 0.0, -50.0),
    ("return", "supply", 1.0, -50.0),
    ("supply", "supply", 0.5, 50.0),
    ("return", "return", -0.5, -50.0),
])
def test_orifice_at_the_pressure_bounds_gives_no_nan(p_cap: str, p_rod: str,
                                                     velocity_m_s: float, valve_v: float,
                                                     substeps: int) -> None:
    plant = CONFIG.plant
    bound_pa = {"supply": plant.cylinders[0].supply_pressure_pa,
                "return": plant.cylinders[0].return_pressure_pa}
    state0 = initial_state(plant)
    for s in (0, 4):
        state0[s + 1] = velocity_m_s
        state0[s + 2] = bound_pa[p_cap]
        state0[s + 3] = bound_pa[p_rod]
    states = numba_open_loop(plant, _held_v(1.0, valve_v, valve_v), substeps, state0)
    _assert_within_limits(plant, states)


def test_derivatives_finite_when_a_stage_overshoots_the_bounds() -> None:
    # RK4 stages are not clamped: the orifice must see pressures beyond [Pr, Ps] safely.
    p = plant_vector(CONFIG.plant)
    ps_pa = CONFIG.plant.cylinders[0].supply_pressure_pa
    dx = np.zeros(pm.N_STATES)
    for valve_v in (10.0, -10.0):
        for p_cap_pa, p_rod_pa in ((ps_pa + 1e5, -1e5), (-1e5, ps_pa + 1e5)):
            x = np.array([0.0, 0.0, p_cap_pa, p_rod_pa] * 2)
            pm.derivatives(p, x, np.array([valve_v, valve_v]), 0.0, dx)
            assert np.all(np.isfinite(dx))


# --- open loop: centred valve and leakage ----------------------------------------------------

@pytest.mark.parametrize("coupled", [True, False])
def test_centred_valve_holds_position(coupled: bool) -> None:
    plant = CONFIG.plant if coupled else _uncoupled(CONFIG.plant)
    states = numba_open_loop(plant, _held_v(10.0, 0.0, 0.0))
    assert np.max(np.abs(states[:, [0, 4]] - plant.initial.position_m)) < 1e-9
    assert np.max(np.abs(states[:, [1, 5]])) < 1e-9


def _creep_resistance_n(c: CylinderParams, velocity_m_s: float) -> float:
    """The force a centred cylinder resists steady motion with.

    At steady creep ÿ = 0 and Ṗ1 = Ṗ2 = 0. With A1 = A2 = A and Q = 0, eq. (2) and (3) both
    say A ẏ = -C_l P_L (the oil the piston displaces leaks across it), so P_L A = -A² ẏ / C_l,
    and eq. (1) leaves f = -(A²/C_l + B) ẏ - A_f tanh(ẏ / v_f) ∓ F_c. This returns
    (A²/C_l + B) v + A_f tanh(v / v_f).
    """
    area_m2 = c.area_cap_m2
    return ((area_m2 ** 2 / c.leakage_m5_n_s + c.viscous_damping_n_s_m) * velocity_m_s
            + c.coulomb_friction_n * math.tanh(velocity_m_s / c.friction_velocity_m_s))


def _steady_creep_m_s(residual: Callable[[float], float]) -> float:
    """The root of the increasing ``residual(v)`` in [-10, 0] m/s, by bisection."""
    low, high = -10.0, 0.0
    assert residual(low) < 0.0 < residual(high)
    for _ in range(200):
        mid = 0.5 * (low + high)
        if residual(mid) < 0.0:
            low = mid
        else:
            high = mid
    return 0.5 * (low + high)


LOAD_N = 100.0
CREEP_S = 10.0  # the slowest transient (cylinder 1) decays at ~2.8 /s: e^-28 by the end


def test_leakage_creep_uncoupled() -> None:
    plant = _with_load_n(_uncoupled(CONFIG.plant), LOAD_N)
    for c in plant.cylinders:
        assert c.area_cap_m2 == c.area_rod_m2  # the derivation needs equal areas
    states = numba_open_loop(plant, _held_v(CREEP_S, 0.0, 0.0))
    _assert_within_limits(plant, states)
    last_second = round(1.0 / PERIOD_S)
    for i, c in enumerate(plant.cylinders):
        s = 4 * i
        creep_m_s = _steady_creep_m_s(lambda v, c=c: _creep_resistance_n(c, v) + LOAD_N)
        assert states[-1, s + 1] == pytest.approx(creep_m_s, rel=1e-6)
        travel_m = states[-1, s] - states[-1 - last_second, s]
        assert travel_m == pytest.approx(creep_m_s * 1.0, rel=1e-6)
        load_pressure_pa = states[-1, s + 2] - states[-1, s + 3]
        assert load_pressure_pa == pytest.approx(
            -c.area_cap_m2 * creep_m_s / c.leakage_m5_n_s, rel=1e-6)


def test_leakage_creep_coupled() -> None:
    # Coupled, both creep at one speed: summing eq. (1) over the cylinders cancels F_c;
    # cylinder 2's own balance then gives the spring force F_c = k_c (y1 - y2).
    plant = _with_load_n(CONFIG.plant, LOAD_N)
    c1, c2 = plant.cylinders
    states = numba_open_loop(plant, _held_v(CREEP_S, 0.0, 0.0))
    _assert_within_limits(plant, states)
    creep_m_s = _steady_creep_m_s(
        lambda v: _creep_resistance_n(c1, v) + _creep_resistance_n(c2, v) + 2.0 * LOAD_N)
    coupling_force_n = _creep_resistance_n(c2, creep_m_s) + LOAD_N
    assert states[-1, 1] == pytest.approx(creep_m_s, rel=1e-6)
    assert states[-1, 5] == pytest.approx(creep_m_s, rel=1e-6)
    stretch_m = states[-1, 0] - states[-1, 4]
    assert plant.coupling.stiffness_n_m * stretch_m == pytest.approx(coupling_force_n, rel=1e-6)
