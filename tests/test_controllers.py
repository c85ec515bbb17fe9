"""Controller kernels: PID per cylinder and the internal-force adjustment u_F (eq. 14-16).

Every expected value is computed here from the control law written in the docstring of
:mod:`ehs_rt.control.kernels`, never read back from the kernel.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ehs_rt import signals
from ehs_rt.config import DEFAULT_CONFIG_DIR, ConfigError, load_config, load_gains
from ehs_rt.config.loader import cylinder2_share, error_rate_gain_n_v_s, force_rate_gain_n_v_s
from ehs_rt.control import layout
from ehs_rt.control.controllers import CONTROLLERS, Controller, controller_vector
from ehs_rt.sim.offline import open_loop, simulate

DT = 0.005  # s, the paper's step and config/runtime.yaml's 200 Hz
P_BASE = 3.5e6  # Pa, a chamber pressure to build hydraulic forces on
SOURCES = ("coupling", "hydraulic", "acceleration")


# --- helpers --------------------------------------------------------------------------------

def make(config, name="pid_rise", *, gains=None, pid=None, fa=None, cylinders=None):
    """A controller with the default gains (or ``gains``), some fields replaced."""
    base = config.gains if gains is None else gains
    g = replace(base, pid=replace(base.pid, **(pid or {})),
                force_adjust=replace(base.force_adjust, **(fa or {})))
    return Controller(name, g, config.plant.cylinders if cylinders is None else cylinders)


def meas(y1=0.0, y2=0.0, force=0.0, pressures=(P_BASE, P_BASE, P_BASE, P_BASE)):
    m = np.zeros(signals.N_CONTROL)
    m[signals.POSITION1_M] = y1
    m[signals.POSITION2_M] = y2
    m[list(signals.PRESSURES)] = pressures
    m[signals.FORCE_N] = force
    return m


def meas_with_force(source, e_f, area_cap_m2, y1=0.0, y2=0.0):
    """Measurements whose e_f (coupling or hydraulic source) is ``e_f`` newtons."""
    if source == "coupling":
        return meas(y1, y2, force=e_f)
    assert source == "hydraulic"
    # F_1 - F_2 = (P_BASE + e_f / A1) A1 - P_BASE A2 - (P_BASE A1 - P_BASE A2) = e_f
    return meas(y1, y2, pressures=(P_BASE + e_f / area_cap_m2, P_BASE, P_BASE, P_BASE))


def accel_sequence(n, rel_acc_m_s2, common_m=0.01, common_v_m_s=0.02):
    """Positions where y1 - y2 = a t^2 / 2 (constant relative acceleration a from rest at
    t = 0) on top of a common motion of both rods, which must not count."""
    out = []
    for k in range(n):
        t = k * DT
        c = common_m + common_v_m_s * t
        out.append(meas(y1=c + 0.5 * rel_acc_m_s2 * t * t, y2=c))
    return out


def run(ctrl, measurements, refs=0.0):
    """Step through ``measurements``; a (steps, N_CTRL_OUT) array of copied outputs."""
    if np.isscalar(refs):
        refs = [refs] * len(measurements)
    return np.array([ctrl.step(m, r, DT).copy() for m, r in zip(measurements, refs, strict=True)])


def area_cap(config):
    return config.plant.cylinders[0].area_cap_m2


@pytest.fixture(scope="module")
def paper_gains():
    return load_gains(DEFAULT_CONFIG_DIR / "gains" / "paper.yaml")


# --- RISE: u_F3 = -∫ (kr k1 e_f + K sign(e_f)) dt ----------------------------------------------

@pytest.mark.parametrize("gain_file", ["default", "paper"])
@pytest.mark.parametrize("source", ["coupling", "hydraulic"])
@pytest.mark.parametrize("e_f", [0.2, -0.2, 3.0e-3])
def test_rise_integral_of_constant_force_error(config, paper_gains, gain_file, source, e_f):
    gains = config.gains if gain_file == "default" else paper_gains
    ctrl = make(config, gains=gains, fa={"source": source, "filter_s": 0.0})
    fa = ctrl.gains.force_adjust
    n = 100
    out = run(ctrl, [meas_with_force(source, e_f, area_cap(config))] * n)

    np.testing.assert_allclose(out[:, layout.OUT_EF], e_f, rtol=1e-9)
    rate = fa.kr * fa.k1_1_s * e_f + fa.robust_gain_v_s * math.copysign(1.0, e_f)
    k = np.arange(1, n + 1)
    np.testing.assert_allclose(out[:, layout.OUT_UF3_V], -k * DT * rate, rtol=1e-9)
    assert abs(out[-1, layout.OUT_UF3_V]) < fa.uf3_limit_v  # the formula, not the clamp, was tested
    # pid_rise's u_F2 is -kr e_f: k2 = kr (eq. 17), whatever k2_v_n (pid_prop's) says.
    np.testing.assert_allclose(out[:, layout.OUT_UF_V],
                               -fa.kr * e_f + out[:, layout.OUT_UF3_V], rtol=1e-9, atol=1e-15)


def test_rise_integral_acceleration_source(config):
    """m ÿ of y1 - y2 is a second difference: exact from the third sample on (filter_s = 0)."""
    a = 0.02  # m/s², relative acceleration of rod 1 ahead of rod 2
    ctrl = make(config, fa={"source": "acceleration", "filter_s": 0.0})
    fa = ctrl.gains.force_adjust
    mass = config.plant.cylinders[0].mass_kg
    n = 60
    out = run(ctrl, accel_sequence(n, a))
    e_f = mass * a
    np.testing.assert_allclose(out[2:, layout.OUT_EF], e_f, rtol=1e-6)
    rate = fa.kr * fa.k1_1_s * e_f + fa.robust_gain_v_s
    np.testing.assert_allclose(out[2:, layout.OUT_UF3_V] - out[1, layout.OUT_UF3_V],
                               -np.arange(1, n - 1) * DT * rate, rtol=1e-6)


@pytest.mark.parametrize("kr", [0.0, 1e-12])
@pytest.mark.parametrize("robust_gain", [0.05, 0.2])
@pytest.mark.parametrize("e_f", [1e-3, 1.0, 1e3, -1e-3, -1e3])
def test_sign_term_integrates_at_K_volts_per_second(config, kr, robust_gain, e_f):
    ctrl = make(config, fa={"source": "coupling", "kr": kr, "k2_v_n": 0.0,
                            "robust_gain_v_s": robust_gain, "uf3_limit_v": 100.0})
    n = 200
    out = run(ctrl, [meas(force=e_f)] * n)
    uf3 = out[:, layout.OUT_UF3_V]
    slope = np.diff(uf3) / DT
    # Whatever |e_f| (1e-3 N or 1e3 N): the slope is K, with the sign of -e_f.
    np.testing.assert_allclose(slope, -math.copysign(robust_gain, e_f), rtol=1e-6)
    assert uf3[-1] == pytest.approx(-math.copysign(robust_gain, e_f) * n * DT, rel=1e-6)
    np.testing.assert_allclose(out[:, layout.OUT_UF_V], uf3 - kr * e_f, rtol=1e-12, atol=0)


@pytest.mark.parametrize("e_f", [-4.9, -1.0, 0.0, 2.0, 4.9])
def test_sign_deadband_zeroes_sign_term_inside(config, e_f):
    """Inside the deadband only the linear parts act: u_F3 = -n dt kr k1 e_f, u_F2 = -k2 e_f."""
    ctrl = make(config, fa={"source": "coupling", "sign_deadband_n": 5.0,
                            "uf3_limit_v": 100.0})
    fa = ctrl.gains.force_adjust
    n = 50
    out = run(ctrl, [meas(force=e_f)] * n)
    expected = -n * DT * fa.kr * fa.k1_1_s * e_f
    assert out[-1, layout.OUT_UF3_V] == pytest.approx(expected, rel=1e-9, abs=1e-15)
    assert out[-1, layout.OUT_UF_V] == pytest.approx(-fa.kr * e_f + expected, rel=1e-9,
                                                 abs=1e-15)


@pytest.mark.parametrize("e_f", [5.01, -5.01, 50.0])
def test_sign_deadband_passes_sign_outside(config, e_f):
    ctrl = make(config, fa={"source": "coupling", "sign_deadband_n": 5.0, "kr": 0.0,
                            "k2_v_n": 0.0})
    fa = ctrl.gains.force_adjust
    n = 50
    out = run(ctrl, [meas(force=e_f)] * n)
    assert out[-1, layout.OUT_UF3_V] == pytest.approx(
        -math.copysign(fa.robust_gain_v_s, e_f) * n * DT, rel=1e-9)


@pytest.mark.parametrize("limit", [0.5, 5.0])
@pytest.mark.parametrize("e_f", [100.0, -100.0])
def test_uf3_clamp_holds_and_releases_at_once(config, limit, e_f):
    ctrl = make(config, fa={"source": "coupling", "uf3_limit_v": limit})
    fa = ctrl.gains.force_adjust
    out = run(ctrl, [meas(force=e_f)] * 100)
    uf3 = out[:, layout.OUT_UF3_V]
    step = DT * (fa.kr * fa.k1_1_s * abs(e_f) + fa.robust_gain_v_s)
    n_reach = math.ceil(limit / step)
    assert n_reach < 100
    assert np.all(np.abs(uf3) <= limit)
    assert np.all(uf3[n_reach - 1:] == -math.copysign(limit, e_f))
    assert out[-1, layout.OUT_UF_V] == pytest.approx(-fa.kr * e_f - math.copysign(limit, e_f))
    # No windup behind the clamp: one step of a small opposite e_f moves u_F3 off the limit by
    # exactly that step's worth.
    small = -e_f / 100.0
    back = ctrl.step(meas(force=small), 0.0, DT)
    small_step = DT * (fa.kr * fa.k1_1_s * small + fa.robust_gain_v_s * math.copysign(1, small))
    assert small_step < limit
    assert back[layout.OUT_UF3_V] == pytest.approx(-math.copysign(limit, e_f) - small_step,
                                               rel=1e-12)


def test_modes_pid_prop_rise(config):
    e_f = 20.0
    n = 10
    seq = [meas(y1=0.01, y2=0.02, force=e_f)] * n
    outs = {name: run(make(config, name, fa={"source": "coupling"}), seq, refs=0.015)
            for name in CONTROLLERS}
    fa = config.gains.force_adjust

    pid = outs["pid"]
    assert np.all(pid[:, layout.OUT_UF_V] == 0.0)
    assert np.all(pid[:, layout.OUT_UF3_V] == 0.0)

    prop = outs["pid_prop"]
    np.testing.assert_allclose(prop[:, layout.OUT_UF_V], -fa.k2_v_n * e_f, rtol=1e-12)
    assert np.all(prop[:, layout.OUT_UF3_V] == 0.0)

    rise = outs["pid_rise"]
    uf3 = -np.arange(1, n + 1) * DT * (fa.kr * fa.k1_1_s * e_f + fa.robust_gain_v_s)
    np.testing.assert_allclose(rise[:, layout.OUT_UF3_V], uf3, rtol=1e-9)
    np.testing.assert_allclose(rise[:, layout.OUT_UF_V], -fa.kr * e_f + uf3, rtol=1e-9)  # k2 = kr

    for name, out in outs.items():  # applied +u_F / -u_F on top of the same PID
        np.testing.assert_allclose(out[:, layout.OUT_U1_V] - pid[:, layout.OUT_U1_V],
                                   out[:, layout.OUT_UF_V], atol=1e-12, err_msg=name)
        np.testing.assert_allclose(out[:, layout.OUT_U2_V] - pid[:, layout.OUT_U2_V],
                                   -out[:, layout.OUT_UF_V], atol=1e-12, err_msg=name)


@pytest.mark.parametrize("source", SOURCES)
@pytest.mark.parametrize("e_f", [0.0, 1e4, -1e4, float("nan")])
def test_pid_mode_ignores_force_error(config, source, e_f):
    """'pid' (C1) has u_F = 0: its commands are the bare PID whatever e_f would be."""
    ref = 0.015
    if source == "acceleration":
        mass = config.plant.cylinders[0].mass_kg
        seq = accel_sequence(6, 0.0 if math.isnan(e_f) else e_f / mass)
    else:
        seq = [meas_with_force(source, e_f, area_cap(config), 0.01, 0.02)] * 6
    ctrl = make(config, "pid", pid={"kd_v_s_m": 0.0}, fa={"source": source})
    out = run(ctrl, seq, refs=ref)
    assert np.all(out[:, layout.OUT_UF_V] == 0.0)
    assert np.all(out[:, layout.OUT_UF3_V] == 0.0)
    g = ctrl.gains.pid
    for i, col in enumerate((layout.OUT_U1_V, layout.OUT_U2_V)):
        e = ref - np.array([m[signals.POSITION1_M + i] for m in seq])
        expected = g.kp_v_m * e + np.cumsum(g.ki_v_m_s * e * DT)
        assert np.all(np.abs(expected) < g.output_limit_v)
        np.testing.assert_allclose(out[:, col], expected, rtol=1e-9, atol=1e-15)


# --- sign convention ------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["pid_prop", "pid_rise"])
@pytest.mark.parametrize("source", SOURCES)
def test_positive_force_error_moves_command_from_cylinder1_to_cylinder2(config, name, source):
    """e_f > 0 (cylinder 1 leads): u1 - u_pid1 = +u_F, u2 - u_pid2 = -u_F, with u_F < 0."""
    n = 8
    ref = 0.015
    if source == "acceleration":
        seq = accel_sequence(n, 0.02)  # y1 - y2 accelerates positive: e_f = m a > 0
        first = 2  # the second difference needs three samples
    else:
        seq = [meas_with_force(source, 1.0, area_cap(config), y1=0.01, y2=0.02)] * n
        first = 0
    out = run(make(config, name, fa={"source": source, "filter_s": 0.0}), seq, refs=ref)
    pid = run(make(config, "pid", fa={"source": source, "filter_s": 0.0}), seq, refs=ref)
    out, pid = out[first:], pid[first:]
    limit = config.gains.pid.output_limit_v
    assert np.all(np.abs(out[:, [layout.OUT_U1_V, layout.OUT_U2_V]]) < limit)  # nothing saturated
    assert np.all(out[:, layout.OUT_EF] > 0.0)
    assert np.all(out[:, layout.OUT_UF_V] < 0.0)
    u1, u2, uf = layout.OUT_U1_V, layout.OUT_U2_V, layout.OUT_UF_V
    np.testing.assert_allclose(out[:, u1] - pid[:, u1], out[:, uf], rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(out[:, u2] - pid[:, u2], -out[:, uf], rtol=1e-9, atol=1e-14)
    assert np.all(out[:, layout.OUT_U1_V] < pid[:, layout.OUT_U1_V])
    assert np.all(out[:, layout.OUT_U2_V] > pid[:, layout.OUT_U2_V])


@pytest.mark.parametrize("name", ["pid_prop", "pid_rise"])
@pytest.mark.parametrize("share", [0.0, 0.2, 0.5, 0.8, 1.0])
def test_cylinder2_share_splits_u_f_and_keeps_the_difference(config, name, share):
    """u1 - u_pid1 = 2 (1 - s) u_F, u2 - u_pid2 = -2 s u_F: the valves' difference is 2 u_F
    whatever s, which moves only their mean; 0.5 (the default) is eq. (16)'s +u_F, -u_F."""
    seq = [meas_with_force("hydraulic", 1.0, area_cap(config), y1=0.01, y2=0.02)] * 8
    out = run(make(config, name, fa={"source": "hydraulic", "cylinder2_share": share}), seq,
              refs=0.015)
    pid = run(make(config, "pid", fa={"source": "hydraulic"}), seq, refs=0.015)
    u1, u2, uf = layout.OUT_U1_V, layout.OUT_U2_V, layout.OUT_UF_V
    assert np.all(out[:, uf] < 0.0)
    np.testing.assert_allclose(out[:, u1] - pid[:, u1], 2 * (1 - share) * out[:, uf],
                               rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(out[:, u2] - pid[:, u2], -2 * share * out[:, uf],
                               rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose((out[:, u1] - out[:, u2]) - (pid[:, u1] - pid[:, u2]),
                               2 * out[:, uf], rtol=1e-9, atol=1e-14)


def test_more_of_u_f_on_a_leaky_cylinder_keeps_the_pair_on_its_path(config):
    """docs/paper-notes.md section 3: cylinder 2 with ten times Table I's leakage answers a
    volt with much less flow; the equal split then drives the pair's mean (both valves
    saturate, the rods overshoot the sine by a third of a metre) and pid_rise synchronizes
    worse than the plain PID. With 0.8 of the differential on cylinder 2 it is below the
    PID again and tracks within 3x of it."""
    leaky = replace(config, plant=replace(config.plant, cylinders=(
        config.plant.cylinders[0],
        replace(config.plant.cylinders[1], leakage_m5_n_s=4.0e-10))))

    def figures(name, share):
        cfg = replace(leaky, gains=replace(leaky.gains, force_adjust=replace(
            leaky.gains.force_adjust, cylinder2_share=share)))
        m = simulate(cfg, "sine", name).metrics(((30.0, 50.0),))
        return m["sync_error_max_m"]["30-50"], m["tracking_error_max_m"]["30-50"]

    pid_sync, pid_track = figures("pid", 0.5)
    equal_sync, equal_track = figures("pid_rise", 0.5)
    split_sync, split_track = figures("pid_rise", 0.8)
    assert equal_sync > 1.3 * pid_sync and equal_track > 5 * pid_track
    assert split_sync < 0.5 * pid_sync and split_track < 3 * pid_track
    # auto: 400 / 409 of it on cylinder 2, from the leakages; the mean then tracks as the PID's
    auto_sync, auto_track = figures("pid_rise", "auto")
    assert auto_sync < 0.5 * pid_sync and auto_track < 1.1 * pid_track


def test_the_auto_share_keeps_u_f_out_of_the_mean(config):
    """auto: s = k1 A1 C_l2 / (k1 A1 C_l2 + k2 A2 C_l1) (config.cylinder2_share), the share at
    which the load u_F moves between the rods leaks away without moving either. Table I's
    leakages give 40/49; on the trapezoid (0.2 m/s ramps) the equal split's u_F drags the
    pair's mean (tracking more than 10 % above the PID's), auto's does not (below it)."""
    fa = replace(config.gains.force_adjust, cylinder2_share="auto")
    c1, c2 = config.plant.cylinders
    assert cylinder2_share(fa, (c1, c2)) == pytest.approx(40.0 / 49.0)
    assert cylinder2_share(fa, (c1, c1)) == 0.5
    dry = replace(c1, leakage_m5_n_s=0.0)
    assert cylinder2_share(fa, (dry, dry)) == 0.5
    assert cylinder2_share(fa, (dry, c2)) == 1.0  # only cylinder 2 leaks: all of u_F on it
    weak_valve = replace(c1, valve_gain=0.5 * c1.valve_gain)  # half the flow per volt
    assert cylinder2_share(fa, (c1, weak_valve)) == pytest.approx(2.0 / 3.0)  # twice the volts
    assert cylinder2_share(replace(fa, cylinder2_share=0.3), (c1, c2)) == 0.3
    numeric = replace(fa, cylinder2_share=40.0 / 49.0)
    assert error_rate_gain_n_v_s(fa, config.plant) == pytest.approx(
        error_rate_gain_n_v_s(numeric, config.plant))
    assert make(config, "pid_rise", fa={"cylinder2_share": "auto"}).params[
        layout.FA_CYLINDER2_SHARE] == pytest.approx(40.0 / 49.0)

    def tracking(name, share):
        cfg = replace(config, gains=replace(config.gains, force_adjust=replace(
            config.gains.force_adjust, cylinder2_share=share)))
        return simulate(cfg, "trapezoid", name).metrics(((10.0, 50.0),))[
            "tracking_error_max_m"]["10-50"]

    pid = tracking("pid", 0.5)
    assert tracking("pid_rise", 0.5) > 1.1 * pid
    assert tracking("pid_rise", "auto") < pid


@pytest.mark.parametrize("value", ["1.5", "-0.1", "half"])
def test_a_share_outside_0_to_1_is_refused_naming_the_key(value):
    with pytest.raises(ConfigError) as err:
        load_config(None, overrides=[f"gains.force_adjust.cylinder2_share={value}"])
    assert "force_adjust.cylinder2_share" in str(err.value)
    assert ("a number from 0 to 1" if value != "half" else "a number") in str(err.value)


def test_theorem_1s_g3_is_the_split_s_input_gain(config):
    """u_F moves e_f by 2 (1 - s) g3_1 + 2 s g3_2 (half that for the blended e_f): the Λ
    check-config tests is the one of the loop that runs."""
    fa = config.gains.force_adjust
    g3_1, g3_2 = (force_rate_gain_n_v_s(c, config.plant.initial) for c in config.plant.cylinders)
    assert g3_1 != pytest.approx(g3_2)  # Table I's bulk moduli differ
    assert error_rate_gain_n_v_s(fa, config.plant) == pytest.approx(0.5 * (g3_1 + g3_2))
    for share in (0.0, 0.3, 1.0):
        split = replace(fa, cylinder2_share=share)
        assert error_rate_gain_n_v_s(split, config.plant) == pytest.approx(
            0.5 * (2 * (1 - share) * g3_1 + 2 * share * g3_2))


def test_hydraulic_force_error_uses_cap_and_rod_areas(config):
    """e_f = (P1a A1 - P2a A2) - (P1b A1 - P2b A2), with unequal A1, A2 so a swap shows."""
    a1, a2 = 3.0e-4, 1.0e-4
    cyl = replace(config.plant.cylinders[0], area_cap_m2=a1, area_rod_m2=a2)
    ctrl = make(config, "pid_prop", fa={"source": "hydraulic", "filter_s": 0.0},
                cylinders=(cyl, cyl))
    p1a, p2a, p1b, p2b = 4.0e6, 1.0e6, 3.0e6, 2.5e6
    out = ctrl.step(meas(pressures=(p1a, p2a, p1b, p2b)), 0.0, DT)
    expected = (p1a * a1 - p2a * a2) - (p1b * a1 - p2b * a2)  # 1100 N - 650 N
    assert expected == pytest.approx(450.0)  # swapped areas would give 550 N
    assert out[layout.OUT_EF] == pytest.approx(expected, rel=1e-12)
    assert out[layout.OUT_UF_V] == pytest.approx(-ctrl.gains.force_adjust.k2_v_n * expected)


def test_coupling_force_error_is_the_load_cell(config):
    ctrl = make(config, "pid_prop", fa={"source": "coupling", "filter_s": 0.0})
    out = ctrl.step(meas(force=-123.5, pressures=(7e6, 0.0, 0.0, 7e6)), 0.0, DT)
    assert out[layout.OUT_EF] == -123.5  # the pressures play no part


def test_force_error_filter_is_first_order(config):
    """filter_s = tau: e_f,k = F (1 - (tau/(tau+dt))^k) after a step of F from 0, primed at 0."""
    tau = 0.02
    ctrl = make(config, "pid_prop", fa={"source": "coupling", "filter_s": tau})
    ctrl.step(meas(force=0.0), 0.0, DT)
    out = run(ctrl, [meas(force=10.0)] * 30)
    k = np.arange(1, 31)
    np.testing.assert_allclose(out[:, layout.OUT_EF], 10.0 * (1.0 - (tau / (tau + DT)) ** k),
                               rtol=1e-12)


# --- NaN in e_f -----------------------------------------------------------------------------

@pytest.mark.parametrize("source", ["coupling", "hydraulic"])
def test_nan_force_error_does_not_poison_rise_integral(config, source):
    good = meas_with_force(source, 2.0, area_cap(config))
    bad = good.copy()
    if source == "coupling":
        bad[signals.FORCE_N] = np.nan
    else:
        bad[signals.P2_CYL2_PA] = np.nan
    ctrl = make(config, fa={"source": source, "filter_s": 0.0})
    fa = ctrl.gains.force_adjust
    out = run(ctrl, [good, good, bad, good, good])
    assert np.all(np.isfinite(out))
    assert out[2, layout.OUT_EF] == 0.0
    assert out[2, layout.OUT_UF3_V] == out[1, layout.OUT_UF3_V]  # the NaN step adds nothing
    per_step = DT * (fa.kr * fa.k1_1_s * 2.0 + fa.robust_gain_v_s)
    assert out[-1, layout.OUT_UF3_V] == pytest.approx(-4 * per_step, rel=1e-9)
    assert out[-1, layout.OUT_EF] == pytest.approx(2.0, rel=1e-9)  # back after the fault


def test_nan_force_error_with_filter_recovers(config):
    ctrl = make(config, "pid_rise", fa={"source": "coupling", "filter_s": 0.02})
    seq = [meas(force=10.0)] * 5 + [meas(force=np.nan)] + [meas(force=10.0)] * 200
    out = run(ctrl, seq)
    assert np.all(np.isfinite(ctrl.state))
    # 200 steps = 50 filter time constants after the fault: e_f is the measured 10 N again.
    assert out[-1, layout.OUT_EF] == pytest.approx(10.0, rel=1e-3)


def test_acceleration_source_no_kick_at_constant_relative_velocity(config):
    """y1 - y2 grows at a constant 0.1 m/s: the relative acceleration, hence e_f, is zero."""
    ctrl = make(config, "pid_rise", fa={"source": "acceleration", "filter_s": 0.0})
    seq = [meas(y1=0.3 + 0.1 * k * DT, y2=0.3) for k in range(10)]
    out = run(ctrl, seq)
    np.testing.assert_allclose(out[:, layout.OUT_EF], 0.0, atol=1e-6)
    np.testing.assert_allclose(out[:, layout.OUT_UF3_V], 0.0, atol=1e-3)


# --- PID ------------------------------------------------------------------------------------

def pid_only(config, **pid):
    return make(config, "pid", pid={"kp_v_m": 0.0, "ki_v_m_s": 0.0, "kd_v_s_m": 0.0,
                                    "derivative_filter_s": 0.0, "output_limit_v": 100.0, **pid})


def test_proportional_part_per_cylinder(config):
    ctrl = pid_only(config, kp_v_m=10.0)
    out = run(ctrl, [meas(y1=0.01, y2=-0.02)] * 5, refs=0.03)
    np.testing.assert_allclose(out[:, layout.OUT_U1_V], 10.0 * (0.03 - 0.01), rtol=1e-12)
    np.testing.assert_allclose(out[:, layout.OUT_U2_V], 10.0 * (0.03 + 0.02), rtol=1e-12)


def test_integral_part_accumulates_ki_e_dt(config):
    ki = 120.0
    ctrl = pid_only(config, ki_v_m_s=ki)
    n = 40
    out = run(ctrl, [meas(y1=0.01, y2=0.04)] * n, refs=0.02)
    k = np.arange(1, n + 1)
    np.testing.assert_allclose(out[:, layout.OUT_U1_V], k * ki * 0.01 * DT, rtol=1e-9)
    np.testing.assert_allclose(out[:, layout.OUT_U2_V], k * ki * -0.02 * DT, rtol=1e-9)
    assert ctrl.state[layout.ST_INTEGRAL_V] == pytest.approx(n * ki * 0.01 * DT, rel=1e-9)
    assert ctrl.state[layout.ST_PID_STRIDE + layout.ST_INTEGRAL_V] == pytest.approx(
        n * ki * -0.02 * DT, rel=1e-9)


@pytest.mark.parametrize("tau", [0.0, 0.005, 0.02])
def test_derivative_part_is_first_order_lowpass_of_velocity(config, tau):
    """y1 = v k dt: u1,k = -kd v (1 - (tau / (tau + dt))^k), the backward-Euler low-pass."""
    kd, v = 2.0, 0.1
    ctrl = pid_only(config, kd_v_s_m=kd, derivative_filter_s=tau)
    n = 40
    out = run(ctrl, [meas(y1=0.2 + v * k * DT, y2=0.2) for k in range(n + 1)], refs=0.2)
    k = np.arange(1, n + 1)
    expected = -kd * v * (1.0 - (tau / (tau + DT)) ** k)
    assert out[0, layout.OUT_U1_V] == 0.0  # primed: no velocity from the first sample
    np.testing.assert_allclose(out[1:, layout.OUT_U1_V], expected, rtol=1e-6)
    np.testing.assert_allclose(out[:, layout.OUT_U2_V], 0.0, atol=0)
    if tau > 0:  # a low-pass, not a pass-through: the first step is dt/(tau+dt) of the way
        assert out[1, layout.OUT_U1_V] == pytest.approx(-kd * v * DT / (tau + DT), rel=1e-6)


def test_derivative_on_measurement_no_kick_on_reference_step(config):
    kp, kd = 10.0, 5.0
    ctrl = pid_only(config, kp_v_m=kp, kd_v_s_m=kd, derivative_filter_s=0.01)
    y = 0.1
    refs = [0.1] * 5 + [0.6] * 5
    out = run(ctrl, [meas(y1=y, y2=y)] * 10, refs=refs)
    np.testing.assert_allclose(out[:, layout.OUT_U1_V], kp * (np.array(refs) - y), atol=1e-12)
    np.testing.assert_allclose(out[:, layout.OUT_U2_V], kp * (np.array(refs) - y), atol=1e-12)
    # ...while the same step in the measurement does act through the D term.
    kick = ctrl.step(meas(y1=y + 0.05, y2=y), 0.6, DT)
    assert kick[layout.OUT_U1_V] == pytest.approx(
        kp * (0.6 - y - 0.05) - kd * (0.05 / DT) * DT / (0.01 + DT), rel=1e-9)


def steps_to_leave(u_p, integral, ki_e_dt, hi, max_steps=100_000):
    """Steps until kp e + (integral + k ki e dt) drops below hi (e < 0 after the reversal)."""
    for k in range(1, max_steps):
        if u_p + integral + k * ki_e_dt < hi:
            return k
    raise AssertionError("never leaves saturation")


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_anti_windup_clamps_integrator_and_releases_promptly(config, sign):
    # Binary-exact numbers: ki e dt = 0.25 V per step, kp e = 4 V, limit 10 V: the output
    # reaches the limit exactly after 24 steps.
    dt, kp, ki, limit = 2.0 ** -7, 8.0, 64.0, 10.0
    e = 0.5 * sign
    ctrl = pid_only(config, kp_v_m=kp, ki_v_m_s=ki, output_limit_v=limit)
    n = 400
    u = np.array([ctrl.step(meas(y1=0.0, y2=0.0), e, dt)[layout.OUT_U1_V] for _ in range(n)])
    assert np.all(u[23:] == sign * limit)
    assert np.all(np.abs(u) <= limit)
    integral = ctrl.state[layout.ST_INTEGRAL_V]
    unclamped = n * ki * e * dt  # what a PI without anti-windup would have integrated: 100 V
    assert integral == sign * (limit - kp * abs(e))  # 6 V: stopped where the limit was reached
    assert abs(unclamped) > 10 * abs(integral)

    # The error reverses (e2 = -e/4): the output leaves the limit within the computed steps.
    e2 = -e / 4
    expected = steps_to_leave(sign * kp * e2, sign * integral, sign * ki * e2 * dt, limit)
    windup = steps_to_leave(sign * kp * e2, sign * unclamped, sign * ki * e2 * dt, limit)
    assert expected == 1
    assert windup > 500
    left = None
    for k in range(1, windup):
        u_k = ctrl.step(meas(y1=0.0, y2=0.0), e2, dt)[layout.OUT_U1_V]
        if abs(u_k) < limit:
            left = k
            break
    assert left == expected
    assert u_k == pytest.approx(kp * e2 + integral + ki * e2 * dt, rel=1e-12)


def test_anti_windup_output_reaches_the_limit_under_persistent_error(config):
    # kp e = 5 V, ki e dt = 0.3 V per step: 16 steps give 9.8 V, the 17th would give 10.1 V.
    ctrl = pid_only(config, kp_v_m=10.0, ki_v_m_s=60.0, output_limit_v=10.0)
    out = np.array([ctrl.step(meas(), 0.5, 0.01)[layout.OUT_U1_V] for _ in range(100)])
    assert out[-1] == pytest.approx(10.0, abs=1e-9)


@pytest.mark.parametrize("name", list(CONTROLLERS))
@pytest.mark.parametrize("error", [5.0, -5.0])
def test_output_limits_both_signs(config, name, error):
    limit = config.gains.pid.output_limit_v
    ctrl = make(config, name, fa={"source": "coupling"})
    out = run(ctrl, [meas(y1=0.0, y2=0.0, force=0.0)] * 20, refs=error)
    assert np.all(out[:, layout.OUT_U1_V] == math.copysign(limit, error))
    assert np.all(out[:, layout.OUT_U2_V] == math.copysign(limit, error))
    # A large u_F pushes the two commands to opposite limits.
    ctrl = make(config, name, pid={"kp_v_m": 0.0, "ki_v_m_s": 0.0},
                fa={"source": "coupling", "k2_v_n": 1.0, "kr": 1.0})
    out = ctrl.step(meas(force=error * 100.0), 0.0, DT)
    if name == "pid":
        assert out[layout.OUT_U1_V] == out[layout.OUT_U2_V] == 0.0
    else:
        assert out[layout.OUT_U1_V] == -math.copysign(limit, error)
        assert out[layout.OUT_U2_V] == math.copysign(limit, error)


# --- reset ----------------------------------------------------------------------------------

def rich_gains(source):
    """Every state in use: D with filter, e_f filter, RISE."""
    return dict(pid={"kd_v_s_m": 0.5, "derivative_filter_s": 0.01},
                fa={"source": source, "filter_s": 0.01})


def random_sequence(rng, n):
    seq, refs = [], []
    y = rng.uniform(-0.1, 0.1, size=2)
    for _ in range(n):
        y = y + rng.normal(0.0, 1e-3, size=2)
        p = P_BASE + rng.normal(0.0, 1e4, size=4)
        seq.append(meas(y1=y[0], y2=y[1], force=rng.normal(0.0, 50.0), pressures=tuple(p)))
        refs.append(rng.uniform(-0.1, 0.1))
    return seq, refs


@pytest.mark.parametrize("name", list(CONTROLLERS))
@pytest.mark.parametrize("source", SOURCES)
def test_reset_then_same_inputs_is_bit_identical_to_fresh(config, name, source):
    rng = np.random.default_rng(1234)
    before, before_refs = random_sequence(rng, 80)
    seq, refs = random_sequence(rng, 80)

    used = make(config, name, **rich_gains(source))
    run(used, before, before_refs)
    assert np.any(used.state != 0.0)
    used.reset()
    assert np.all(used.output == 0.0)
    after = run(used, seq, refs)

    fresh = run(make(config, name, **rich_gains(source)), seq, refs)
    assert np.array_equal(after, fresh)
    assert np.any(after[:, layout.OUT_UF_V] != 0.0) == (name != "pid")


def test_first_step_after_reset_has_no_derivative_kick(config):
    kp, kd = 2.0, 1.0
    ctrl = pid_only(config, kp_v_m=kp, kd_v_s_m=kd, derivative_filter_s=0.01)
    run(ctrl, [meas(y1=0.03 * k, y2=-0.03 * k) for k in range(10)])  # last sample: ±0.27 m
    stale = make(config, "pid")  # control: without reset the same sample kicks
    stale.params[:] = ctrl.params
    stale.state[:] = ctrl.state
    kicked = stale.step(meas(y1=0.0, y2=0.0), 0.1, DT)
    assert abs(kicked[layout.OUT_U1_V] - kp * 0.1) > 1.0

    ctrl.reset()
    out = ctrl.step(meas(y1=0.0, y2=0.0), 0.1, DT)
    assert out[layout.OUT_U1_V] == pytest.approx(kp * 0.1, rel=1e-12)
    assert out[layout.OUT_U2_V] == pytest.approx(kp * 0.1, rel=1e-12)


# --- construction -----------------------------------------------------------------------------

def test_unknown_controller_name_lists_the_known_ones(config):
    with pytest.raises(ValueError, match="unknown controller") as info:
        Controller("pid_smc", config.gains, config.plant.cylinders)
    message = str(info.value)
    assert "pid_smc" in message
    for name in ("pid", "pid_prop", "pid_rise"):
        assert name in message


def test_parameter_vector_carries_gains_and_plant(config):
    ctrl = make(config, "pid_rise", fa={"source": "acceleration", "sign_deadband_n": 0.7})
    c = ctrl.params
    g, fa, cyl = ctrl.gains.pid, ctrl.gains.force_adjust, config.plant.cylinders[0]
    for i in range(2):
        o = layout.PID_STRIDE * i
        assert c[o + layout.KP_V_M] == g.kp_v_m
        assert c[o + layout.KI_V_M_S] == g.ki_v_m_s
        assert c[o + layout.KD_V_S_M] == g.kd_v_s_m
        assert c[o + layout.DERIV_TAU_S] == g.derivative_filter_s
        assert c[o + layout.U_MIN_V] == -g.output_limit_v
        assert c[o + layout.U_MAX_V] == g.output_limit_v
    assert c[layout.FA_MODE] == layout.MODE_RISE
    assert c[layout.FA_SOURCE] == layout.SOURCE_ACCELERATION
    assert c[layout.FA_K2_V_N] == fa.kr  # pid_rise: k2 = kr (eq. 17)
    assert make(config, "pid_prop").params[layout.FA_K2_V_N] == fa.k2_v_n  # C2's own
    assert c[layout.FA_KR] == fa.kr
    assert c[layout.FA_K1_1_S] == fa.k1_1_s
    assert c[layout.FA_K_V_S] == fa.robust_gain_v_s
    assert c[layout.FA_UF3_LIMIT_V] == fa.uf3_limit_v
    assert c[layout.FA_EF_TAU_S] == fa.filter_s
    assert c[layout.FA_SIGN_DEADBAND_N] == 0.7
    assert c[layout.FA_MASS_KG] == cyl.mass_kg  # both cylinders carry 40 kg: the mean is 40 kg
    cyl2 = config.plant.cylinders[1]
    assert list(c[layout.FA_AREAS_M2:layout.FA_AREAS_M2 + 4]) == [
        cyl.area_cap_m2, cyl.area_rod_m2, cyl2.area_cap_m2, cyl2.area_rod_m2]
    assert c[layout.FA_CROSSOVER_S] == fa.crossover_s
    assert list(c[layout.FA_MASSES_KG:layout.FA_MASSES_KG + 2]) == [cyl.mass_kg, cyl2.mass_kg]
    assert c[layout.FA_OBSERVER_FILTER] == layout.FILTER_TRACKING3  # the default
    lowpass = replace(config.gains, force_adjust=replace(
        config.gains.force_adjust, observer_filter="lowpass2"))
    assert (controller_vector("pid_rise", lowpass, config.plant.cylinders)
            [layout.FA_OBSERVER_FILTER] == layout.FILTER_LOWPASS2)


# --- feed-forward, valve bias, deadband (the hydraulic axis's terms) ----------------------------

HYDRAULIC_TERMS = ("velocity_ff_v_s_m", "acceleration_ff_v_s2_m", "bias_v", "deadband_v",
                   "area_ratio_compensation")


@pytest.mark.parametrize("name", ["default", "paper", "tuning-base"])
def test_the_shipped_gain_sets_have_the_hydraulic_terms_off(name):
    pid = load_gains(DEFAULT_CONFIG_DIR / "gains" / f"{name}.yaml").pid
    assert all(getattr(pid, term) == 0.0 for term in HYDRAULIC_TERMS)


def test_feed_forward_acts_on_the_set_points_differences(config):
    off = {"kp_v_m": 0.0, "ki_v_m_s": 0.0, "kd_v_s_m": 0.0}
    ctrl = make(config, "pid", pid={**off, "velocity_ff_v_s_m": 2.0,
                                    "acceleration_ff_v_s2_m": 0.1})
    refs = [0.0, 0.001, 0.003, 0.006]  # 0.2, 0.4, 0.6 m/s: 40 m/s^2
    out = [ctrl.step(meas(), r, DT)[layout.OUT_U1_V] for r in refs]
    assert out[0] == 0.0  # no difference yet
    assert out[1] == pytest.approx(2.0 * 0.2)  # velocity only: no second difference yet
    assert out[2] == pytest.approx(2.0 * 0.4 + 0.1 * 40.0)
    assert out[3] == pytest.approx(2.0 * 0.6 + 0.1 * 40.0)
    ctrl.reset()
    assert ctrl.step(meas(), 0.5, DT)[layout.OUT_U1_V] == 0.0  # a reset forgets the set-point


def test_bias_and_deadband(config):
    ctrl = make(config, "pid", pid={"kp_v_m": 10.0, "ki_v_m_s": 0.0, "kd_v_s_m": 0.0,
                                    "bias_v": 0.2, "deadband_v": 0.5})
    assert ctrl.step(meas(), 0.0, DT)[layout.OUT_U1_V] == pytest.approx(0.2 + 0.5)
    assert ctrl.step(meas(y1=0.1), 0.0, DT)[layout.OUT_U1_V] == pytest.approx(-1.0 + 0.2 - 0.5)
    ctrl = make(config, "pid", pid={"kp_v_m": 10.0, "ki_v_m_s": 0.0, "kd_v_s_m": 0.0,
                                    "deadband_v": 0.5})
    assert ctrl.step(meas(), 0.0, DT)[layout.OUT_U1_V] == 0.0  # none asked: none added
    assert ctrl.step(meas(y1=-0.01), 0.0, DT)[layout.OUT_U1_V] == pytest.approx(0.1 + 0.5)


def test_velocity_feed_forward_cuts_the_sines_tracking_error(config):
    """docs/tuning.md, "Feed-forward": ff1 = A / (g sqrt(Ps / 2)) of Table I, 3.78 V s/m."""
    cyl = config.plant.cylinders[0]
    ff1 = cyl.area_cap_m2 / (cyl.valve_gain * math.sqrt(cyl.supply_pressure_pa / 2))
    assert ff1 == pytest.approx(3.78, abs=0.01)
    with_ff = replace(config, gains=replace(config.gains, pid=replace(
        config.gains.pid, velocity_ff_v_s_m=ff1)))
    windows = config.runtime.windows_s
    before = simulate(config, "sine", "pid_rise").metrics(windows)
    after = simulate(with_ff, "sine", "pid_rise").metrics(windows)
    for window in ("10-30", "30-50"):
        assert after["tracking_error_max_m"][window] < 0.2 * before["tracking_error_max_m"][window]
        # the synchronization stays what it was
        assert after["sync_error_max_m"][window] == pytest.approx(
            before["sync_error_max_m"][window], rel=0.1)


# --- area-ratio compensation (differential cylinders) -------------------------------------------

def _differential(config, alpha=0.5):
    """Both cylinders with A2 = alpha A1."""
    cylinders = tuple(replace(c, area_rod_m2=alpha * c.area_cap_m2)
                      for c in config.plant.cylinders)
    return replace(config, plant=replace(config.plant, cylinders=cylinders))


def test_a_symmetric_valve_retracts_a_differential_cylinder_slower_by_sqrt_alpha(config):
    """The physics behind the retract gain: eq. (8)-(11) with the chambers' force balance
    give, without load and leakage, v_in / v_out = sqrt(A2 / A1) per volt. Open loop,
    uncoupled, the mean velocity over 1-3 s at +-1 V. (Table I's cross-port leakage, which
    flows rod to cap in both directions here, makes it 0.28 instead of 0.71.)"""
    diff = _differential(config).plant
    diff = replace(diff, coupling=replace(diff.coupling, stiffness_n_m=0.0, damping_n_s_m=0.0),
                   cylinders=tuple(replace(c, disturbance_constant_n=0.0, leakage_m5_n_s=0.0,
                                           disturbance_amplitude_n=0.0) for c in diff.cylinders))
    a, b = round(1.0 / DT), round(3.0 / DT)
    mean_m_s = {}
    for u_v in (1.0, -1.0):
        y_m = open_loop(diff, np.tile([u_v, u_v], (b, 1)), DT)[:, 0]
        mean_m_s[u_v] = (y_m[b] - y_m[a]) / ((b - a) * DT)
    assert mean_m_s[1.0] > 0 > mean_m_s[-1.0]
    assert -mean_m_s[-1.0] / mean_m_s[1.0] == pytest.approx(math.sqrt(0.5), rel=0.02)


def test_area_ratio_compensation_scales_retracting_commands_only(config):
    diff = _differential(config)
    kp = {"kp_v_m": 10.0, "ki_v_m_s": 0.0, "kd_v_s_m": 0.0, "area_ratio_compensation": True}
    ctrl = make(diff, "pid", pid=kp)
    assert ctrl.step(meas(), 0.01, DT)[layout.OUT_U1_V] == pytest.approx(0.1)
    ctrl = make(diff, "pid", pid=kp)
    assert ctrl.step(meas(), -0.01, DT)[layout.OUT_U1_V] == pytest.approx(-0.1 * math.sqrt(2))
    # the valve's null offset is the spool's: added after the gain, whatever the direction
    ctrl = make(diff, "pid", pid={**kp, "bias_v": 0.2})
    assert ctrl.step(meas(), -0.01, DT)[layout.OUT_U1_V] == pytest.approx(
        -0.1 * math.sqrt(2) + 0.2)
    off = controller_vector("pid_rise", diff.gains, diff.plant.cylinders)
    assert off[layout.RETRACT_GAIN] == off[layout.PID_STRIDE + layout.RETRACT_GAIN] == 1.0


def test_area_ratio_compensation_does_nothing_on_table_i_and_halves_the_lag_on_a_differential_pair(
        config):
    """Table I's cylinders have A1 = A2: the term is 1 there, the run bit-identical. On a pair
    with A2 = A1 / 2 the sine's tracking error drops (docs/tuning.md: 76.6 -> 44.9 mm)."""

    def on(cfg):
        return replace(cfg, gains=replace(cfg.gains, pid=replace(
            cfg.gains.pid, area_ratio_compensation=True)))

    windows = config.runtime.windows_s
    same = [simulate(c, "sine", "pid_rise").metrics(windows) for c in (config, on(config))]
    assert same[0] == same[1]
    diff = _differential(config)
    before = simulate(diff, "sine", "pid_rise").metrics(windows)
    after = simulate(on(diff), "sine", "pid_rise").metrics(windows)
    for window in ("10-30", "30-50"):
        assert after["tracking_error_max_m"][window] < 0.7 * before["tracking_error_max_m"][window]
        assert after["sync_error_max_m"][window] <= before["sync_error_max_m"][window]


def test_the_example_rigs_feed_forward_is_the_models_value(config):
    """config/gains/example-rig.yaml (docs/tuning.md): ff1 = A1 / (g sqrt(Ps / 2)) of the
    shipped plant, to the 0.01 V s/m it is written with; the rest as the default set."""
    rig = load_gains(DEFAULT_CONFIG_DIR / "gains" / "example-rig.yaml")
    cyl = config.plant.cylinders[0]
    ff1 = cyl.area_cap_m2 / (cyl.valve_gain * math.sqrt(cyl.supply_pressure_pa / 2))
    assert rig.pid.velocity_ff_v_s_m == pytest.approx(ff1, abs=0.01)
    assert rig.pid.area_ratio_compensation and rig.pid.acceleration_ff_v_s2_m == 0.0
    default = load_gains(DEFAULT_CONFIG_DIR / "gains" / "default.yaml")
    assert rig.force_adjust == default.force_adjust
    assert replace(rig.pid, velocity_ff_v_s_m=0.0, area_ratio_compensation=False) == default.pid
