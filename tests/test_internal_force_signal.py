"""The blended internal-force signal against the model's true coupling force F_c.

The closed loop runs with pid_prop at k2 = 0: e_f is computed and recorded every period but
never acts, so what it reads is the signal alone. The plant's sensors are ideal, and the
internal_force_n column is the model's own F_c = k_c (y1 - y2) + c_c (v1 - v2).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ehs_rt import signals
from ehs_rt.config import load_config
from ehs_rt.control import layout
from ehs_rt.control.controllers import Controller
from ehs_rt.record import (
    COL_E_F,
    COL_INTERNAL_FORCE_N,
    COL_P1_CYL1_PA,
    COL_P1_CYL2_PA,
    COL_P2_CYL1_PA,
    COL_P2_CYL2_PA,
    COL_POSITION1_M,
    COL_POSITION2_M,
    COL_TIME_S,
    COL_VELOCITY1_M_S,
    COL_VELOCITY2_M_S,
)
from ehs_rt.sim import offline
from ehs_rt.sim.offline import simulate

LOADS = [
    # constant, either cylinder, either sign
    ("plant.cylinder1.disturbance_constant_n=100",),
    ("plant.cylinder2.disturbance_constant_n=-300",),
    # a sinusoidal load, 0.2 Hz, on cylinder 2
    ("plant.cylinder2.disturbance_amplitude_n=150", "plant.cylinder2.disturbance_frequency_hz=0.2"),
    # velocity- and position-dependent
    ("plant.cylinder1.disturbance_velocity_n_s_m=200",),
    ("plant.cylinder2.disturbance_position_n_m=300",),
]


def listening(case: str, sets: tuple[str, ...], source: str = "blended",
              observer_filter: str = "tracking3"):
    """Telemetry of pid_prop with k2 = 0 on the default plant with ``sets``."""
    config = load_config(overrides=sets)
    fa = dataclasses.replace(config.gains.force_adjust, source=source, k2_v_n=0.0,
                             observer_filter=observer_filter)
    config = dataclasses.replace(config, gains=dataclasses.replace(config.gains,
                                                                   force_adjust=fa))
    return config, simulate(config, case, "pid_prop").telemetry


def half_hydraulic_difference(config, tel: np.ndarray) -> np.ndarray:
    c1, c2 = config.plant.cylinders
    f1 = tel[:, COL_P1_CYL1_PA] * c1.area_cap_m2 - tel[:, COL_P2_CYL1_PA] * c1.area_rod_m2
    f2 = tel[:, COL_P1_CYL2_PA] * c2.area_cap_m2 - tel[:, COL_P2_CYL2_PA] * c2.area_rod_m2
    return 0.5 * (f1 - f2)


@pytest.mark.parametrize("sets", LOADS)
def test_blended_signal_is_the_coupling_force_under_unequal_loads(sets):
    config, tel = listening("sine", sets)
    late = tel[:, COL_TIME_S] >= 10.0
    true_n = tel[late, COL_INTERNAL_FORCE_N]
    e_f = tel[late, COL_E_F]
    error = np.abs(e_f - true_n).max()
    # The hydraulic half-difference carries half the mismatch of what the cylinders carry.
    hydraulic = np.abs(half_hydraulic_difference(config, tel)[late] - true_n).max()
    assert hydraulic > 25.0
    # The blended signal follows F_c within newtons (its residual is the high-pass of the
    # mismatch above the crossover, largest for the 0.2 Hz load), at least 5x closer than the
    # pressures alone.
    assert error < hydraulic / 5.0, (error, hydraulic)


@pytest.mark.parametrize("case", ["sine", "square"])
@pytest.mark.parametrize("sets", LOADS)
def test_the_tracking_filter_leaves_less_of_a_moving_load_in_e_f(sets, case):
    """On the sine every load follows the motion (1 rad/s): what of it stays in e_f is
    (1 - LP) d, about 2 w a = 10 % of d with two first-order stages and 3 (w a)^2 = 0.8 %
    with the tracking filter. Measured against the model's F_c: within 3 N, and at least 3x
    closer than lowpass2 (3.3-7.3x on these loads). The square's steps are a fast d that
    reaches e_f whatever the filter: there the tracking filter is still closer, by 1.2x at
    least (1.24-1.58x). `pytest -rP -k tracking_filter` prints the figures
    (docs/paper-notes.md section 2)."""
    errors = {}
    for observer in ("tracking3", "lowpass2"):
        _config, tel = listening(case, sets, observer_filter=observer)
        late = tel[:, COL_TIME_S] >= 10.0
        errors[observer] = np.abs(tel[late, COL_E_F] - tel[late, COL_INTERNAL_FORCE_N]).max()
    print(f"{case} {sets}: max |e_f - F_c| after 10 s, tracking3 {errors['tracking3']:.2f} N, "
          f"lowpass2 {errors['lowpass2']:.2f} N")
    if case == "sine":
        assert errors["tracking3"] < 3.0, errors
        assert errors["tracking3"] < errors["lowpass2"] / 3.0, errors
    else:
        assert errors["tracking3"] < errors["lowpass2"] / 1.2, errors


@pytest.mark.parametrize("observer", ["tracking3", "lowpass2"])
def test_a_ramping_load_estimate_lags_only_with_the_two_stages(observer):
    """Rods at rest, load cell 0, the pressures' half-difference ramping at 100 N/s: the
    estimate is fed one period late (its accelerations are central differences). Two
    first-order stages of a = crossover / 2 lag by 2 a more: e_f = 100 N/s x (dt + 2 a).
    The tracking filter follows the ramp without a lag, and its forward-Euler update returns
    the estimate one period ahead, which makes up for the late feed: e_f = 0."""
    config = load_config()
    fa = dataclasses.replace(config.gains.force_adjust, observer_filter=observer)
    gains = dataclasses.replace(config.gains, force_adjust=fa)
    ctrl = Controller("pid_prop", gains, config.plant.cylinders)
    dt = config.period_s
    c1, c2 = config.plant.cylinders
    meas = np.zeros(signals.N_CONTROL)
    rate_n_s = 100.0
    for k in range(int(5.0 / dt)):
        meas[signals.P1_CYL1_PA] = 3.5e6 + 2.0 * rate_n_s * k * dt / c1.area_cap_m2
        meas[signals.P2_CYL1_PA] = 3.5e6 * c1.area_cap_m2 / c1.area_rod_m2
        meas[signals.P1_CYL2_PA] = 3.5e6
        meas[signals.P2_CYL2_PA] = 3.5e6 * c2.area_cap_m2 / c2.area_rod_m2
        ctrl.step(meas, 0.0, dt)
    if observer == "tracking3":
        assert abs(ctrl.output[layout.OUT_EF]) < 1e-6
    else:
        assert ctrl.output[layout.OUT_EF] == pytest.approx(rate_n_s * (dt + fa.crossover_s),
                                                           rel=1e-3)


def test_blended_signal_settles_on_the_coupling_force_at_rest():
    """Constant reference, constant unequal load: e_f equals F_c to 0.01 % of the load."""
    config, tel = listening("sine", ("plant.cylinder1.disturbance_constant_n=200",
                                     "cases.sine.trajectory.amplitude_m=0"))
    late = tel[:, COL_TIME_S] >= 40.0
    np.testing.assert_allclose(tel[late, COL_E_F], tel[late, COL_INTERNAL_FORCE_N], atol=0.02)
    # ... while the pressures alone are 100 N off: half the 200 N mismatch
    offset = half_hydraulic_difference(config, tel)[late] - tel[late, COL_INTERNAL_FORCE_N]
    np.testing.assert_allclose(offset, 100.0, atol=0.5)


def test_the_mismatch_estimate_is_free_of_the_coupled_resonance():
    """What the low-pass of the blended signal is fed, (F_1 - F_2)/2 - F_c - (m1 ÿ1 - m2 ÿ2)/2
    with ÿ from second differences of the positions, is by eq. (1) half the difference of
    what the cylinders carry besides the coupling. On the square wave, whose steps ring the
    coupled mode (F_c swings by hundreds of newtons), that is the damping and friction
    mismatch: it follows the velocities, and none of the ringing is left in it."""
    config, tel = listening("square", ())
    c1, c2 = config.plant.cylinders
    dt = config.period_s
    y1, y2 = tel[:, COL_POSITION1_M], tel[:, COL_POSITION2_M]
    a1 = (y1[2:] - 2 * y1[1:-1] + y1[:-2]) / dt**2
    a2 = (y2[2:] - 2 * y2[1:-1] + y2[:-2]) / dt**2
    mid = slice(1, -1)
    gap = (half_hydraulic_difference(config, tel)[mid] - tel[mid, COL_INTERNAL_FORCE_N]
           - 0.5 * (c1.mass_kg * a1 - c2.mass_kg * a2))
    v1, v2 = tel[mid, COL_VELOCITY1_M_S], tel[mid, COL_VELOCITY2_M_S]
    carried = 0.5 * (c1.viscous_damping_n_s_m * v1 - c2.viscous_damping_n_s_m * v2
                     + c1.coulomb_friction_n * np.tanh(v1 / c1.friction_velocity_m_s)
                     - c2.coulomb_friction_n * np.tanh(v2 / c2.friction_velocity_m_s))
    ringing = np.ptp(tel[:, COL_INTERNAL_FORCE_N])
    assert ringing > 100.0
    # the second differences sample the acceleration between the instants: a residual of a
    # few percent of the ringing, against 100 % in F_c itself
    assert np.abs(gap - carried).max() < 0.05 * ringing, (np.abs(gap - carried).max(), ringing)


def test_nan_in_nan_out_and_the_state_untouched():
    config = load_config()
    ctrl = Controller("pid_prop", config.gains, config.plant.cylinders)
    meas = np.zeros(signals.N_CONTROL)
    meas[list(signals.PRESSURES)] = 3.5e6
    for _ in range(5):
        ctrl.step(meas, 0.0, config.period_s)
    before = ctrl.state.copy()
    for slot in (signals.FORCE_N, signals.POSITION1_M, signals.P1_CYL2_PA):
        bad = meas.copy()
        bad[slot] = np.nan
        ctrl.step(bad, 0.0, config.period_s)
        assert ctrl.output[layout.OUT_EF] == 0.0  # NaN never reaches u_F (safety faults)
        np.testing.assert_array_equal(
            ctrl.state[layout.ST_BLEND_LP_N:layout.N_CTRL_STATE],
            before[layout.ST_BLEND_LP_N:layout.N_CTRL_STATE])


@pytest.mark.parametrize("factor", [0.5, 2.0])
def test_a_mass_error_in_the_observer_costs_little(monkeypatch, factor):
    """The observer's masses are plant.yaml's; on a rig they may be off. With the controller's
    masses x0.5 or x2 (the plant's unchanged) pid_rise's sync error in 30-50 s stays within
    15 % of the right masses' on both of the paper's cases (measured: sine 10.7-11.9 µm
    against 11.3, square 220-258 µm against 243)."""
    config = load_config()
    right = {case: simulate(config, case, "pid_rise").metrics(config.runtime.windows_s)
             for case in ("sine", "square")}
    build = offline.controller_vector

    def wrong_masses(name, gains, cylinders):
        c = build(name, gains, cylinders)
        c[layout.FA_MASSES_KG:layout.FA_MASSES_KG + 2] *= factor
        return c

    monkeypatch.setattr(offline, "controller_vector", wrong_masses)
    for case, metrics in right.items():
        off = simulate(config, case, "pid_rise").metrics(config.runtime.windows_s)
        print(f"{case}, masses x{factor}: max |y1-y2| 30-50 s "
              f"{off['sync_error_max_m']['30-50'] * 1e6:.1f} um against "
              f"{metrics['sync_error_max_m']['30-50'] * 1e6:.1f} um")
        assert off["sync_error_max_m"]["30-50"] == pytest.approx(
            metrics["sync_error_max_m"]["30-50"], rel=0.15), case
