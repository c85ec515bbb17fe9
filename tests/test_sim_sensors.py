"""The offline loop's sensors (ehs_rt/sim/sensors.py): ``simulate(sensors="frame_map")``
reads what the sim node's frames carry, the DBC's quantization (bit for bit the codec's)
after the configured Gaussian noise, seeded; ``"ideal"`` is the state itself, as before."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from ehs_rt import record as rec
from ehs_rt import signals
from ehs_rt.apps.cli import main
from ehs_rt.config import Config
from ehs_rt.drivers.codec import SENSOR_SLOTS, FrameMap
from ehs_rt.plant.params import plant_vector
from ehs_rt.sim import sensors as sn
from ehs_rt.sim.offline import simulate

# Slot -> (frame, signal) of the frame map, for the control slots.
SLOT_SIGNAL = {slot: (frame, signal) for frame, pairs in SENSOR_SLOTS.items()
               for signal, slot in pairs if slot < signals.N_CONTROL}
NOISE = {"position_noise_m": 2e-4, "pressure_noise_pa": 5e4, "force_noise_n": 3.0}


@pytest.fixture(scope="module")
def frame_map(config: Config) -> FrameMap:
    return FrameMap(config.dbc_path)


def with_sim_node(config: Config, **changes: object) -> Config:
    hardware = config.hardware
    return replace(config, hardware=replace(hardware,
                                            sim_node=replace(hardware.sim_node, **changes)))


def codec_quantize(frame_map: FrameMap, slot: int, value: float) -> float:
    frame, signal = SLOT_SIGNAL[slot]
    codec = frame_map[frame]
    return codec.quantize(codec.signal(signal), value)


@njit(cache=False)
def _noisy_readings(q, seed, values, out):
    np.random.seed(seed)
    meas = np.empty(values.size)
    for k in range(out.shape[0]):
        meas[:] = values
        sn.frame_map_sensors(q, True, meas)
        out[k] = meas


def sensor_columns(tel: np.ndarray) -> np.ndarray:
    return tel[:, [rec.SIGNAL_COLUMNS[s] for s in range(signals.N_CONTROL)]]


# --- quantization ------------------------------------------------------------------------------


def test_the_table_is_the_frame_map_s_scaling(config: Config, frame_map: FrameMap):
    q = sn.sensor_table(config, sn.FRAME_MAP)
    assert q.shape == (sn.N_ROWS, signals.N_CONTROL)
    for slot, (frame, signal) in SLOT_SIGNAL.items():
        s = frame_map[frame].signals[frame_map[frame].signal(signal)]
        assert tuple(q[:sn.NOISE_STD, slot]) == (s.scale, s.offset, s.raw_min, s.raw_max)
    # 1 um, 1000 Pa, 0.01 N (config/ehs.dbc)
    assert q[sn.SCALE, signals.POSITION1_M] == 1e-6
    assert q[sn.SCALE, signals.P2_CYL2_PA] == 1000.0
    assert q[sn.SCALE, signals.FORCE_N] == 0.01


@settings(max_examples=300, deadline=None)
@given(slot=st.integers(0, signals.N_CONTROL - 1),
       value=st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                       st.floats(-6e7, 6e7), st.floats(-3.0, 3.0), st.floats(-1e5, 1e5)))
def test_quantization_is_the_codec_s(config: Config, frame_map: FrameMap, slot: int,
                                     value: float):
    q = sn.sensor_table(config, sn.FRAME_MAP)
    expected = codec_quantize(frame_map, slot, value)
    assert sn.quantize(q, slot, value) == expected  # bit for bit, NaN included (it saturates)


def test_quantization_at_ties_and_limits(config: Config, frame_map: FrameMap):
    q = sn.sensor_table(config, sn.FRAME_MAP)
    rng = np.random.default_rng(7)
    for slot in range(signals.N_CONTROL):
        scale, offset = q[sn.SCALE, slot], q[sn.OFFSET, slot]
        raw_min, raw_max = q[sn.RAW_MIN, slot], q[sn.RAW_MAX, slot]
        raws = np.concatenate([rng.integers(raw_min, raw_max, 200), [raw_min, raw_max]])
        # Half-way between two raw values (rounded half to even), just inside and outside
        # the range, and random values over and beyond it.
        values = np.concatenate([(raws + 0.5) * scale + offset, (raws - 0.5) * scale + offset,
                                 raws * scale + offset,
                                 [(raw_min - 0.5) * scale, (raw_max + 0.5) * scale,
                                  (raw_min - 0.51) * scale, (raw_max + 0.51) * scale],
                                 rng.uniform(2 * raw_min * scale, 2 * raw_max * scale, 500)])
        for v in values:
            assert sn.quantize(q, slot, v) == codec_quantize(frame_map, slot, float(v)), (slot, v)


def test_a_whole_reading_quantized_as_the_frames_do(config: Config, frame_map: FrameMap):
    q = sn.sensor_table(config, sn.FRAME_MAP)
    rng = np.random.default_rng(3)
    for _ in range(200):
        meas = np.concatenate([rng.uniform(-2.5, 2.5, 2), rng.uniform(-1e6, 5e7, 4),
                               rng.uniform(-6e4, 6e4, 1)])
        expected = [codec_quantize(frame_map, s, meas[s]) for s in range(signals.N_CONTROL)]
        sn.frame_map_sensors(q, False, meas)
        assert meas.tolist() == expected


# --- noise -------------------------------------------------------------------------------------


def test_the_noise_is_the_sim_node_s(config: Config):
    cfg = with_sim_node(config, **NOISE, seed=5)
    q = sn.sensor_table(cfg, sn.FRAME_MAP)
    std = {signals.POSITION1_M: 2e-4, signals.POSITION2_M: 2e-4, signals.FORCE_N: 3.0}
    std.update(dict.fromkeys(signals.PRESSURES, 5e4))
    assert q[sn.NOISE_STD].tolist() == [std[s] for s in range(signals.N_CONTROL)]
    values = np.array([0.1, -0.2, 3.5e6, 3.4e6, 2.0e6, 1.0e6, 12.0])
    n = 20000
    out = np.empty((n, signals.N_CONTROL))
    _noisy_readings(q, 5, values, out)
    for slot in range(signals.N_CONTROL):
        # Sample deviation within 3 % (its own deviation is 0.5 % at n = 20000; the
        # quantization adds step / sqrt(12), a 1e-5 share here), mean within 5 sigma / sqrt(n).
        assert out[:, slot].std() == pytest.approx(std[slot], rel=0.03), slot
        assert abs(out[:, slot].mean() - values[slot]) < 5 * std[slot] / math.sqrt(n), slot
        # ... and every reading is on the frame's grid.
        grid = (out[:, slot] - q[sn.OFFSET, slot]) / q[sn.SCALE, slot]
        np.testing.assert_allclose(grid, np.rint(grid), rtol=0, atol=1e-6)
    # The slots draw independently (no shared draw between the two positions).
    assert abs(np.corrcoef(out[:, 0], out[:, 1])[0, 1]) < 0.05


def test_noise_follows_the_seed(config: Config):
    q = sn.sensor_table(with_sim_node(config, **NOISE), sn.FRAME_MAP)
    values = np.array([0.1, -0.2, 3.5e6, 3.4e6, 2.0e6, 1.0e6, 12.0])
    a, b, c = (np.empty((50, signals.N_CONTROL)) for _ in range(3))
    _noisy_readings(q, 11, values, a)
    _noisy_readings(q, 11, values, b)
    _noisy_readings(q, 12, values, c)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


# --- whole runs --------------------------------------------------------------------------------


def test_ideal_is_the_default_and_the_state_itself(config: Config):
    default = simulate(config, "sine", "pid_rise", 5.0).telemetry
    ideal = simulate(config, "sine", "pid_rise", 5.0, sensors="ideal").telemetry
    assert default.tobytes() == ideal.tobytes()
    # The position columns are the state (not on any grid).
    assert not np.all(default[:, rec.COL_POSITION1_M] * 1e6 == np.rint(
        default[:, rec.COL_POSITION1_M] * 1e6))


def test_a_frame_map_run_reads_the_frames(config: Config, frame_map: FrameMap):
    run = simulate(config, "square", "pid_rise", 12.0, sensors="frame_map").telemetry
    ideal = simulate(config, "square", "pid_rise", 12.0).telemetry
    readings = sensor_columns(run)
    for slot in range(signals.N_CONTROL):
        column = readings[:, slot]
        # Every reading is one the frames can carry ...
        assert all(codec_quantize(frame_map, slot, v) == v for v in column[::7]), slot
    # ... the run differs from the ideal one by about the resolution, not more.
    assert not np.array_equal(run, ideal)
    assert np.abs(run[:, rec.COL_POSITION1_M] - ideal[:, rec.COL_POSITION1_M]).max() < 5e-5
    metrics = simulate(config, "square", "pid_rise", 12.0, sensors="frame_map").metrics(
        config.runtime.windows_s)
    reference = simulate(config, "square", "pid_rise", 12.0).metrics(config.runtime.windows_s)
    for window, value in reference["tracking_error_max_m"].items():
        assert metrics["tracking_error_max_m"][window] == pytest.approx(value, rel=0.01)


def test_a_frame_map_run_without_noise_repeats(config: Config):
    a = simulate(config, "sine", "pid", 3.0, sensors="frame_map").telemetry
    b = simulate(config, "sine", "pid", 3.0, sensors="frame_map").telemetry
    assert a.tobytes() == b.tobytes()


def test_a_seeded_noisy_run_repeats_exactly(config: Config):
    noisy = with_sim_node(config, **NOISE, seed=42)
    a = simulate(noisy, "sine", "pid_rise", 3.0, sensors="frame_map").telemetry
    b = simulate(noisy, "sine", "pid_rise", 3.0, sensors="frame_map").telemetry
    # Another run in between must not shift the stream: each run seeds its own.
    simulate(with_sim_node(config, **NOISE, seed=1), "sine", "pid", 1.0, sensors="frame_map")
    c = simulate(noisy, "sine", "pid_rise", 3.0, sensors="frame_map").telemetry
    other = simulate(with_sim_node(config, **NOISE, seed=43), "sine", "pid_rise", 3.0,
                     sensors="frame_map").telemetry
    assert a.tobytes() == b.tobytes() == c.tobytes()
    assert not np.array_equal(a, other)
    # The noise is there: position readings scatter by about position_noise_m around the
    # (smooth) true position, whose velocity the row also records.
    y = a[:, rec.COL_POSITION1_M]
    y_true_step = a[:, rec.COL_VELOCITY1_M_S] * config.period_s
    scatter = np.diff(y) - y_true_step[:-1]
    assert np.std(scatter) == pytest.approx(math.sqrt(2) * 2e-4, rel=0.1)


def test_a_large_seed_is_taken(config: Config):
    noisy = with_sim_node(config, **NOISE, seed=2**40 + 3)
    a = simulate(noisy, "sine", "pid", 0.5, sensors="frame_map").telemetry
    assert np.isfinite(a).all()


def test_unknown_sensors_are_refused(config: Config):
    with pytest.raises(ValueError, match="unknown sensors 'noisy'; known: ideal, frame_map"):
        simulate(config, "sine", "pid", 1.0, sensors="noisy")


def test_the_frame_map_table_is_read_once(config: Config):
    # The DBC is parsed once per file version, not per run (a scenario suite runs many).
    sn._scaling_of.cache_clear()
    for _ in range(3):
        simulate(config, "sine", "pid", 0.1, sensors="frame_map")
    assert sn._scaling_of.cache_info().misses == 1
    assert plant_vector(config.plant).shape  # (the plant is untouched by the sensors)


def test_the_simulate_command_takes_sensors(capsys: pytest.CaptureFixture[str]):
    assert main(["simulate", "--duration", "1", "--sensors", "frame_map"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("case sine, controller pid_rise, gains default, 200 periods of 5 ms, "
                          "sensors frame_map\n")
    assert main(["simulate", "--duration", "1"]) == 0
    assert ", sensors" not in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["simulate", "--sensors", "perfect"])
