"""The numba plant (RK4) against the independent scipy reference of ehs_rt.sim.reference."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehs_rt.config import Config, load_config
from ehs_rt.config.schema import PlantConfig
from ehs_rt.plant import model as pm
from ehs_rt.plant.params import plant_vector
from ehs_rt.record import RunRecord
from ehs_rt.sim import reference as ref
from ehs_rt.sim.offline import open_loop, simulate

pytest.importorskip("scipy")  # the reference integrates with solve_ivp

CONFIG = load_config()
PERIOD_S = CONFIG.period_s
OPEN_LOOP_S = 3.0
CLOSED_LOOP_S = 10.0
# 50 RK4 steps per 5 ms period: h = 0.1 ms, far inside the regime where RK4's h^4 error is
# below 1e-13 m for the plant's fastest mode (coupling mode, ~75 rad/s), so differences at
# the tolerances below are the model's, not the integrator's.
FINE_SUBSTEPS = 50


def _with_plant(config: Config, **changes: object) -> Config:
    return dataclasses.replace(config, plant=dataclasses.replace(config.plant, **changes))


def _uncoupled(plant: PlantConfig) -> PlantConfig:
    return dataclasses.replace(
        plant, coupling=dataclasses.replace(plant.coupling, stiffness_n_m=0.0, damping_n_s_m=0.0))


def _damped_and_disturbed(plant: PlantConfig) -> PlantConfig:
    """Every term the default config leaves at zero: coupling damping, all parts of f."""
    c1, c2 = plant.cylinders
    c1 = dataclasses.replace(c1, disturbance_constant_n=30.0, disturbance_amplitude_n=50.0,
                             disturbance_frequency_hz=1.3, disturbance_position_n_m=200.0,
                             disturbance_velocity_n_s_m=40.0)
    c2 = dataclasses.replace(c2, disturbance_constant_n=-20.0, disturbance_amplitude_n=80.0,
                             disturbance_frequency_hz=0.7, disturbance_position_n_m=-100.0,
                             disturbance_velocity_n_s_m=15.0)
    return dataclasses.replace(plant, cylinders=(c1, c2),
                               coupling=dataclasses.replace(plant.coupling, damping_n_s_m=500.0))


PLANTS = {
    "default": CONFIG.plant,
    "uncoupled": _uncoupled(CONFIG.plant),
    "damped_disturbed": _damped_and_disturbed(CONFIG.plant),
}


def _time_s(n: int) -> np.ndarray:
    return np.arange(n) * PERIOD_S


def _steps_v(n: int) -> np.ndarray:
    """Steps of both signs and a short stretch beyond the valve limit (saturation)."""
    t = _time_s(n)
    # The last level brakes gently: centring the valve at ~2 m/s would cavitate a chamber
    # (a clamp at Pr), which the two sides apply at different instants by design.
    u1 = np.select([t < 1.0, t < 2.0, t < 2.1], [2.0, -3.0, 12.0], 1.0)
    u2 = np.select([t < 1.0, t < 2.0, t < 2.1], [-1.5, 2.5, -12.0], -1.0)
    return np.stack([u1, u2], axis=1)


def _sines_v(n: int) -> np.ndarray:
    t = _time_s(n)
    return np.stack([3.0 * np.sin(2.0 * np.pi * 0.5 * t),
                     0.5 - 2.0 * np.sin(2.0 * np.pi * 0.8 * t + 0.3)], axis=1)


def _random_holds_v(n: int) -> np.ndarray:
    """Independent random levels in ±4 V held for 0.1 s: many sign changes of s(u)."""
    rng = np.random.default_rng(20240605)
    levels = rng.uniform(-4.0, 4.0, size=(n // 20 + 1, 2))
    return np.repeat(levels, 20, axis=0)[:n]


INPUTS = {"steps": _steps_v, "sines": _sines_v, "random_holds": _random_holds_v}


def numba_open_loop(plant: PlantConfig, command_v: np.ndarray, substeps: int = 1,
                    state0: np.ndarray | None = None) -> np.ndarray:
    """States at every period boundary (row 0: the initial state), through pm.rk4_advance."""
    return open_loop(plant, command_v, PERIOD_S, substeps, state0)


def _assert_limits_not_reached(plant: PlantConfig, states: np.ndarray) -> None:
    # The reference applies limits once per period, the numba side once per substep; the
    # comparison is only exact while neither has anything to clamp.
    for i, c in enumerate(plant.cylinders):
        s = 4 * i
        assert np.all(states[:, s] > c.stroke_min_m) and np.all(states[:, s] < c.stroke_max_m)
        pressures = states[:, s + 2:s + 4]
        assert np.all(pressures > c.return_pressure_pa)
        assert np.all(pressures < c.supply_pressure_pa)


# Per-state absolute tolerances (m, m/s, Pa, Pa per cylinder): with rtol 1e-9 below they
# are ~1e-9 of each state's scale (1 m, 1 m/s, 3.5 MPa). Measured: <1e-11 m, <2e-10 m/s,
# <1.3e-4 Pa.
STATE_ATOL = np.array([1e-10, 1e-9, 1e-3, 1e-3] * 2)


def _assert_close(actual: np.ndarray, expected: np.ndarray, rtol: float,
                  atol: np.ndarray) -> None:
    """assert_allclose with one atol per column, naming the worst column on failure."""
    excess = np.abs(actual - expected) - (atol + rtol * np.abs(expected))
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess[worst] <= 0.0, (
        f"column {worst[1]} row {worst[0]}: {actual[worst]!r} vs {expected[worst]!r}")


@pytest.mark.parametrize("plant_name", sorted(PLANTS))
@pytest.mark.parametrize("input_name", sorted(INPUTS))
def test_open_loop_matches_reference(plant_name: str, input_name: str) -> None:
    plant = PLANTS[plant_name]
    command_v = INPUTS[input_name](round(OPEN_LOOP_S / PERIOD_S))
    expected = ref.simulate_open_loop(plant, command_v, PERIOD_S)
    actual = numba_open_loop(plant, command_v, FINE_SUBSTEPS)
    _assert_limits_not_reached(plant, expected)
    # The case must move: a plant at rest would agree trivially.
    assert np.ptp(expected[:, 0]) > 0.05 and np.ptp(expected[:, 4]) > 0.05
    _assert_close(actual, expected, rtol=1e-9, atol=STATE_ATOL)


def test_valve_saturation_matches_reference() -> None:
    command_v = np.array([[25.0, -25.0], [-10.0, 10.0], [9.5, -0.5]])
    plant = CONFIG.plant
    p = plant_vector(plant)
    for row in command_v:
        out = np.zeros(2)
        pm.saturate_valve(p, row, out)
        assert tuple(out) == ref.saturated_valve_v(plant, row)


@settings(max_examples=200, deadline=None)
@given(position_m=st.floats(-1.4, 1.4), velocity_m_s=st.floats(-3.0, 3.0),
       p_cap_pa=st.floats(0.0, 7.0e6), p_rod_pa=st.floats(0.0, 7.0e6),
       valve_v=st.floats(-10.0, 10.0), t_s=st.floats(0.0, 50.0),
       offset_m=st.floats(-0.05, 0.05), dv_m_s=st.floats(-0.5, 0.5))
def test_derivatives_match_pointwise(position_m: float, velocity_m_s: float, p_cap_pa: float,
                                     p_rod_pa: float, valve_v: float, t_s: float,
                                     offset_m: float, dv_m_s: float) -> None:
    plant = PLANTS["damped_disturbed"]
    state = np.array([position_m, velocity_m_s, p_cap_pa, p_rod_pa,
                      position_m - offset_m, velocity_m_s - dv_m_s, p_rod_pa, p_cap_pa])
    valve = np.array([valve_v, -0.5 * valve_v])
    actual = np.zeros(pm.N_STATES)
    pm.derivatives(plant_vector(plant), state, valve, t_s, actual)
    expected = np.array(ref.derivatives(t_s, state, plant, (valve[0], valve[1])))
    # Roundoff scale of each rate: accelerations ~1e3 N / 40 kg, pressure rates ~β/V * 1e-4.
    _assert_close(actual[None, :], expected[None, :], rtol=1e-12,
                  atol=np.array([1e-15, 1e-9, 1e-3, 1e-3] * 2))


@pytest.fixture(scope="module", params=["sine", "square"])
def closed_loop_reference(request: pytest.FixtureRequest) -> tuple[str, RunRecord]:
    case = request.param
    return case, ref.simulate_closed_loop(CONFIG, case, "pid_rise", CLOSED_LOOP_S)


def _max_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)))


def test_closed_loop_matches_reference_fine_steps(
        closed_loop_reference: tuple[str, RunRecord]) -> None:
    case, expected = closed_loop_reference
    actual = simulate(_with_plant(CONFIG, substeps=FINE_SUBSTEPS), case, "pid_rise",
                      CLOSED_LOOP_S)
    assert actual.telemetry.shape == expected.telemetry.shape
    np.testing.assert_array_equal(actual.column("time_s"), expected.column("time_s"))
    # 1e-9 m: with h = 0.1 ms RK4's global error is ~1e-14 m here (measured: 6e-14 m for
    # the square), so this leaves five decades for the reference's own tolerance and for
    # the loop amplifying differences, and is still 1e-5 of the sync errors being reported.
    for name in ("position1_m", "position2_m"):
        assert _max_abs_diff(actual.column(name), expected.column(name)) < 1e-9, name
    for name in ("p1_cyl1_pa", "p2_cyl1_pa", "p1_cyl2_pa", "p2_cyl2_pa"):
        assert _max_abs_diff(actual.column(name), expected.column(name)) < 1e-3, name
    for name in ("command1_v", "command2_v"):
        assert _max_abs_diff(actual.column(name), expected.column(name)) < 1e-8, name


def test_closed_loop_matches_reference_one_step(
        closed_loop_reference: tuple[str, RunRecord]) -> None:
    case, expected = closed_loop_reference
    actual = simulate(CONFIG, case, "pid_rise", CLOSED_LOOP_S)
    # The shipped config takes one RK4 step per 5 ms period. Its global error over 10 s is
    # what is measured here: 0.26 µm (sine) and 2.9 µm (square, whose steps excite the
    # pressure mode hardest). 1e-5 m bounds both and is still 1/30 of the smallest sync
    # error the controllers reach (~3e-4 m), so the tables cannot move because of it.
    for name in ("position1_m", "position2_m"):
        assert _max_abs_diff(actual.column(name), expected.column(name)) < 1e-5, name
