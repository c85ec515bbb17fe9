"""Reference trajectories r(t): constant, sine, square (optionally rate limited), ramp,
trapezoid."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehs_rt.config import TrajectoryConfig
from ehs_rt.control import trajectory as tj


def traj(kind, **fields):
    return tj.trajectory_vector(TrajectoryConfig(kind=kind, **fields))


def r(tr, t):
    return tj.reference_m(tr, float(t))


# --- constant -------------------------------------------------------------------------------

@pytest.mark.parametrize("t", [-1.0, 0.0, 0.3, 1e3])
def test_constant_is_the_offset(t):
    # Amplitude and frequency are set but do not belong to a constant.
    tr = traj("constant", offset_m=0.25, amplitude_m=1.0, frequency_hz=1.0)
    assert r(tr, t) == 0.25


# --- sine -----------------------------------------------------------------------------------

def test_sine_values_at_known_times():
    amp, f, off = 0.3, 0.5, 0.1  # period 2 s
    tr = traj("sine", amplitude_m=amp, frequency_hz=f, offset_m=off)
    assert r(tr, 0.0) == pytest.approx(off, abs=1e-15)
    assert r(tr, 0.5) == pytest.approx(off + amp, abs=1e-15)  # quarter period
    assert r(tr, 1.0) == pytest.approx(off, abs=1e-15)
    assert r(tr, 1.5) == pytest.approx(off - amp, abs=1e-15)
    assert r(tr, 2.5) == pytest.approx(off + amp, abs=1e-15)  # periodic
    assert r(tr, 1.0 / 6.0) == pytest.approx(off + amp * 0.5, abs=1e-14)  # sin(π/6)


def test_sine_phase():
    tr = traj("sine", amplitude_m=2.0, frequency_hz=0.25, phase_rad=math.pi / 2)
    assert r(tr, 0.0) == pytest.approx(2.0, abs=1e-15)  # a cosine
    assert r(tr, 1.0) == pytest.approx(0.0, abs=1e-15)
    assert r(tr, 2.0) == pytest.approx(-2.0, abs=1e-15)


def test_sine_case_of_the_paper_is_sin_t(config):
    tr = tj.trajectory_vector(config.cases["sine"].trajectory)
    for t in np.linspace(0.0, 50.0, 37):
        assert r(tr, t) == pytest.approx(math.sin(t), abs=1e-12)


# --- square ---------------------------------------------------------------------------------

@pytest.mark.parametrize(("t", "level"), [
    (0.0, 1), (1.0, 1), (4.999, 1),  # first half period: +A
    (5.0, -1), (7.5, -1), (9.999, -1),  # second half: -A
    (10.0, 1), (14.999, 1), (15.0, -1), (45.0, -1), (49.999, -1),
])
def test_square_levels(t, level):
    tr = traj("square", amplitude_m=0.1, period_s=10.0, offset_m=0.02)
    assert r(tr, t) == pytest.approx(0.02 + level * 0.1, abs=1e-15)


def test_square_case_of_the_paper(config):
    tr = tj.trajectory_vector(config.cases["square"].trajectory)
    t = np.arange(0.0, 50.0, 0.005)
    values = np.array([r(tr, x) for x in t])
    assert set(np.round(values, 12)) == {0.1, -0.1}
    edges = np.flatnonzero(np.diff(values) != 0.0) + 1
    np.testing.assert_allclose(t[edges], np.arange(5.0, 50.0, 5.0), atol=1e-9)


def test_rate_limited_square_shape():
    amp, period, rate, off = 0.1, 10.0, 0.05, -0.2  # 2 s from 0 to A, 4 s from A to -A
    tr = traj("square", amplitude_m=amp, period_s=period, rate_limit_m_s=rate, offset_m=off)
    assert r(tr, 0.0) == pytest.approx(off, abs=1e-15)  # starts from 0, not from +A
    for t in (0.1, 0.5, 1.0, 1.9):  # rising at exactly the rate limit
        assert r(tr, t) == pytest.approx(off + rate * t, abs=1e-12)
    for t in (2.0, 3.0, 4.999):  # the level is reached and held
        assert r(tr, t) == pytest.approx(off + amp, abs=1e-12)
    for t in (5.0, 5.5, 7.0, 8.9):  # falling from +A at the rate limit
        assert r(tr, t) == pytest.approx(off + amp - rate * (t - 5.0), abs=1e-12)
    for t in (9.0, 9.5, 9.999):
        assert r(tr, t) == pytest.approx(off - amp, abs=1e-12)
    for t in (10.0, 11.0, 13.9):  # rising from -A: the next period starts from -A, not 0
        assert r(tr, t) == pytest.approx(off - amp + rate * (t - 10.0), abs=1e-12)
    assert r(tr, 14.0) == pytest.approx(off + amp, abs=1e-12)
    # Slope between two samples inside one ramp is exactly the rate limit.
    assert (r(tr, 6.0) - r(tr, 5.5)) / 0.5 == pytest.approx(-rate, rel=1e-9)
    assert (r(tr, 12.0) - r(tr, 11.0)) / 1.0 == pytest.approx(rate, rel=1e-9)


@settings(max_examples=150, deadline=None)
@given(
    amp=st.floats(1e-3, 1.0),
    period=st.floats(0.1, 20.0),
    rate_factor=st.floats(1.0, 50.0),
    off=st.floats(-1.0, 1.0),
    dt=st.floats(1e-4, 1e-2),
    t0_periods=st.floats(0.0, 4.0),
)
def test_rate_limited_square_respects_rate_and_bounds(amp, period, rate_factor, off, dt,
                                                      t0_periods):
    """Where a ramp fits in a half period (rate >= 2A / (T/2)), consecutive samples never change
    faster than the rate limit, and r stays within offset ± A."""
    rate = rate_factor * 4.0 * amp / period
    tr = traj("square", amplitude_m=amp, period_s=period, rate_limit_m_s=rate, offset_m=off)
    t = t0_periods * period + dt * np.arange(400)
    values = np.array([r(tr, x) for x in t])
    tol = 1e-9 * (1.0 + abs(off) + amp)
    assert np.all(np.abs(np.diff(values)) <= rate * dt * (1.0 + 1e-9) + tol)
    assert np.all(values <= off + amp + tol)
    assert np.all(values >= off - amp - tol)


def test_rate_limited_square_is_continuous_when_the_ramp_does_not_finish():
    amp, period, rate, dt = 1.0, 1.0, 1.0, 1e-3
    tr = traj("square", amplitude_m=amp, period_s=period, rate_limit_m_s=rate)
    t = dt * np.arange(3000)
    values = np.array([r(tr, x) for x in t])
    assert np.max(np.abs(np.diff(values))) <= rate * dt * (1 + 1e-9) + 1e-12


# --- ramp -----------------------------------------------------------------------------------

@pytest.mark.parametrize("final", [0.5, -0.5])
def test_ramp(final):
    off, slope, start = 0.1, 0.2, 1.0
    tr = traj("ramp", amplitude_m=final, slope_m_s=slope, start_s=start, offset_m=off)
    sign = math.copysign(1.0, final)
    for t in (-1.0, 0.0, 0.5, 1.0):  # before (and at) the start: the offset
        assert r(tr, t) == off
    for t in (1.5, 2.0, 3.0, 3.4):  # moving at the slope toward the final value
        assert r(tr, t) == pytest.approx(off + sign * slope * (t - start), abs=1e-12)
    for t in (3.5, 4.0, 100.0):  # (final / slope = 2.5 s after the start): holds the final
        assert r(tr, t) == pytest.approx(off + final, abs=1e-12)


def test_ramp_zero_travel_stays_at_offset():
    tr = traj("ramp", amplitude_m=0.0, slope_m_s=1.0, offset_m=0.3)
    assert r(tr, 5.0) == 0.3


# --- trapezoid ------------------------------------------------------------------------------

def test_trapezoid_moves_dwells_and_returns():
    # 0.5 m at 0.1 m/s with 0.2 m/s^2: 0.5 s to full speed (0.025 m), 4.5 s cruising, 0.5 s
    # braking: 5.5 s a move; 2 s dwell; a cycle of 2 (2 + 5.5) = 15 s.
    off, travel, speed, accel, dwell = 0.05, 0.5, 0.1, 0.2, 2.0
    tr = traj("trapezoid", amplitude_m=travel, slope_m_s=speed, acceleration_m_s2=accel,
              dwell_s=dwell, offset_m=off)
    for t in (-1.0, 0.0, 1.0, 1.999):  # rest at the offset first
        assert r(tr, t) == off
    assert r(tr, 2.25) == pytest.approx(off + 0.5 * accel * 0.25 ** 2, abs=1e-15)
    for t in (3.0, 4.0, 6.0):  # cruising at the speed limit
        assert r(tr, t) == pytest.approx(off + 0.025 + speed * (t - 2.5), abs=1e-12)
    assert r(tr, 7.25) == pytest.approx(off + travel - 0.5 * accel * 0.25 ** 2, abs=1e-12)
    for t in (7.5, 8.0, 9.499):  # the far end, held for the dwell
        assert r(tr, t) == pytest.approx(off + travel, abs=1e-12)
    assert r(tr, 12.0) == pytest.approx(off + travel - 0.025 - speed * 2.0, abs=1e-12)
    for t in (15.0, 16.9):  # back at the offset: the next cycle
        assert r(tr, t) == pytest.approx(off, abs=1e-12)
    assert r(tr, 15.0 + 4.0) == pytest.approx(r(tr, 4.0), abs=1e-12)


def test_trapezoid_triangle_and_negative_travel():
    # 0.1 m at up to 1 m/s with 1 m/s^2: the speed limit is never reached, a triangle of
    # 2 sqrt(0.1) s; a negative travel moves down.
    tr = traj("trapezoid", amplitude_m=-0.1, slope_m_s=1.0, acceleration_m_s2=1.0, dwell_s=1.0)
    half = math.sqrt(0.1)
    assert r(tr, 1.0 + half) == pytest.approx(-0.05, abs=1e-12)
    assert r(tr, 1.0 + 2 * half) == pytest.approx(-0.1, abs=1e-12)
    assert tj.move_profile_s(0.1, 1.0, 1.0) == pytest.approx((2 * half, half), abs=1e-15)


def test_trapezoid_without_acceleration_limit_is_ramps_and_dwells():
    tr = traj("trapezoid", amplitude_m=0.2, slope_m_s=0.1, dwell_s=0.5)  # 2 s a move
    assert r(tr, 1.5) == pytest.approx(0.1, abs=1e-15)
    assert r(tr, 3.0) == pytest.approx(0.2, abs=1e-15)
    assert r(tr, 4.0) == pytest.approx(0.1, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    travel=st.floats(-1.0, 1.0).filter(lambda x: abs(x) > 1e-3),
    speed=st.floats(0.01, 1.0),
    accel=st.floats(0.0, 5.0),
    dwell=st.floats(0.0, 3.0),
    off=st.floats(-0.5, 0.5),
)
def test_trapezoid_respects_its_limits(travel, speed, accel, dwell, off):
    """Continuous, never faster than the speed limit, never outside [offset, offset + travel];
    with an acceleration limit the speed changes no faster than it."""
    tr = traj("trapezoid", amplitude_m=travel, slope_m_s=speed, acceleration_m_s2=accel,
              dwell_s=dwell, offset_m=off)
    dt = 1e-3
    t = dt * np.arange(20000)
    values = np.array([r(tr, x) for x in t])
    tol = 1e-9 * (1.0 + abs(off) + abs(travel))
    assert np.all(np.abs(np.diff(values)) <= speed * dt * (1 + 1e-9) + tol)
    assert values.min() >= min(off, off + travel) - tol
    assert values.max() <= max(off, off + travel) + tol
    if accel > 0:
        velocity = np.diff(values) / dt
        assert np.all(np.abs(np.diff(velocity)) <= accel * dt * (1 + 1e-6) + 1e-6)


# --- parameter vector -----------------------------------------------------------------------

FIELD_INDEX = {
    "amplitude_m": tj.TR_AMPLITUDE_M,
    "frequency_hz": tj.TR_FREQUENCY_HZ,
    "period_s": tj.TR_PERIOD_S,
    "offset_m": tj.TR_OFFSET_M,
    "phase_rad": tj.TR_PHASE_RAD,
    "rate_limit_m_s": tj.TR_RATE_LIMIT_M_S,
    "slope_m_s": tj.TR_SLOPE_M_S,
    "start_s": tj.TR_START_S,
    "acceleration_m_s2": tj.TR_ACCELERATION_M_S2,
    "dwell_s": tj.TR_DWELL_S,
}


def test_field_index_covers_every_trajectory_field():
    names = {f.name for f in dataclasses.fields(TrajectoryConfig)} - {"kind"}
    assert names == set(FIELD_INDEX)
    assert sorted([tj.TR_KIND, *FIELD_INDEX.values()]) == list(range(tj.N_TRAJ_PARAMS))


@pytest.mark.parametrize("kind", list(tj.KINDS))
def test_trajectory_vector_round_trips_each_field(kind):
    # Distinct values, so a field written to another's slot shows.
    values = {name: 1.5 + 0.25 * j for j, name in enumerate(FIELD_INDEX)}
    tr = tj.trajectory_vector(TrajectoryConfig(kind=kind, **values))
    assert tr.shape == (tj.N_TRAJ_PARAMS,)
    assert tr.dtype == np.float64
    assert tr[tj.TR_KIND] == tj.KINDS[kind]
    for name, index in FIELD_INDEX.items():
        assert tr[index] == values[name], name


@pytest.mark.parametrize("name", list(FIELD_INDEX))
def test_trajectory_vector_one_field_at_a_time(name):
    tr = tj.trajectory_vector(TrajectoryConfig(kind="sine", **{name: -7.75}))
    for other, index in FIELD_INDEX.items():
        assert tr[index] == (-7.75 if other == name else 0.0), other
