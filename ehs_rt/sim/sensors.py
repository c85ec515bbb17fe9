"""What the offline loop's controller reads: ideal sensors, or the frame map's.

``ideal``: the plant's state as :func:`ehs_rt.plant.model.sample_sensors` gives it.
``frame_map``: what the simulated plant on the CAN bus (drivers/simnode.py) sends and the
controller decodes: the sim node's Gaussian noise (``hardware.yaml: sim_node``
``position_noise_m`` / ``pressure_noise_pa`` / ``force_noise_n``), then each value encoded at
its DBC signal's scaling and decoded again: rounded to the resolution, saturated to the
range, NaN as the in-range value closest to 0 (``FrameCodec.quantize``, bit for bit). The
noise comes from numba's generator seeded with ``sim_node.seed`` at the start of each run:
a run repeats exactly, but it is not the sim node's numpy stream.

The valve commands stay unquantized (on the bus the amplifier decodes them at the DBC's
1 mV): with zero noise, that is the only difference from a lockstep run over the bus, which
the same run with the commands quantized too reproduces bit for bit.

The model is one float64[N_ROWS, N_CONTROL] table, so the loop takes it as an argument and
allocates nothing per step.
"""

from __future__ import annotations

import os
from functools import lru_cache

import numpy as np
from numba import njit

from ehs_rt import signals
from ehs_rt.config.schema import EHS_PROFILE, Config, SimNodeConfig
from ehs_rt.drivers.codec import (
    SENSOR_FRAMES,
    SENSOR_SLOTS,
    FrameMap,
    FrameMapError,
    frame_map,
)

IDEAL = "ideal"
FRAME_MAP = "frame_map"
SENSORS = (IDEAL, FRAME_MAP)
# Rows of the table, per slot: the DBC scaling and raw range of the slot's signal, and the
# standard deviation of its noise.
SCALE, OFFSET, RAW_MIN, RAW_MAX, NOISE_STD = range(5)
N_ROWS = 5
MAX_BITS = 53  # raw values are float64 here, exact up to 2**53 (as in the frame kernel)


def noise_std(sim: SimNodeConfig | None) -> np.ndarray:
    """float64[N_CONTROL]: the sim node's noise per slot (0 without a sim_node section)."""
    std = np.zeros(signals.N_CONTROL)
    if sim is not None:
        std[[signals.POSITION1_M, signals.POSITION2_M]] = sim.position_noise_m
        std[list(signals.PRESSURES)] = sim.pressure_noise_pa
        std[signals.FORCE_N] = sim.force_noise_n
    return std


def scaling(frame_map: FrameMap) -> np.ndarray:
    """float64[4, N_CONTROL]: SCALE, OFFSET, RAW_MIN, RAW_MAX of each slot's signal in the
    frame map (codec.SENSOR_SLOTS says which signal carries which slot)."""
    table = np.full((4, signals.N_CONTROL), np.nan)
    for name in SENSOR_FRAMES:
        codec = frame_map[name]
        for signal_name, slot in SENSOR_SLOTS[name]:
            if slot >= signals.N_CONTROL or signal_name not in codec.index:
                continue
            s = codec.signals[codec.signal(signal_name)]
            if s.length_bits > MAX_BITS:
                raise FrameMapError(f"signal {s.name} of {name} has {s.length_bits} bits; "
                                    f"the offline sensors take at most {MAX_BITS}")
            table[:, slot] = (s.scale, s.offset, s.raw_min, s.raw_max)
    return table


@lru_cache(maxsize=16)
def _scaling_of(path: str, mtime_ns: int, size: int) -> np.ndarray:
    # Keyed by the file's stat too, so that a DBC edited between two runs is read again.
    table = scaling(FrameMap(path))
    table.flags.writeable = False
    return table


def sensor_table(config: Config, sensors: str) -> np.ndarray:
    """The table of ``sensors`` (IDEAL: unused by the loop, zeros) for ``config``."""
    if sensors not in SENSORS:
        raise ValueError(f"unknown sensors {sensors!r}; known: {', '.join(SENSORS)}")
    table = np.zeros((N_ROWS, signals.N_CONTROL))
    if sensors == IDEAL:
        return table
    if config.hardware is None:
        raise ValueError("sensors='frame_map' needs hardware.yaml (the DBC and the sim node)")
    if config.hardware.profile == EHS_PROFILE:
        stat = os.stat(config.dbc_path)
        table[:NOISE_STD] = _scaling_of(config.dbc_path, stat.st_mtime_ns, stat.st_size)
    else:  # a profile's map, from the EDS files parsed with the config
        table[:NOISE_STD] = scaling(frame_map(config))
    table[NOISE_STD] = noise_std(config.hardware.sim_node)
    return table


@njit(cache=True, error_model="numpy")
def quantize(q: np.ndarray, slot: int, value: float) -> float:
    """``value`` encoded and decoded at slot's scaling (FrameCodec.quantize's rules)."""
    scale = q[SCALE, slot]
    offset = q[OFFSET, slot]
    raw_min = q[RAW_MIN, slot]
    raw_max = q[RAW_MAX, slot]
    if value != value:
        raw = min(max(np.rint(-offset / scale), raw_min), raw_max)
    else:
        r = (value - offset) / scale
        if r < raw_min - 0.5:
            raw = raw_min
        elif r > raw_max + 0.5:
            raw = raw_max
        else:
            raw = min(max(np.rint(r), raw_min), raw_max)
    return raw * scale + offset


@njit(cache=True, error_model="numpy")
def frame_map_sensors(q: np.ndarray, noisy: bool, meas: np.ndarray) -> None:
    """The ideal readings in ``meas`` (N_CONTROL slots) as the frames carry them, in place:
    noise first (the sim node adds it before encoding), then the frame's quantization."""
    for slot in range(signals.N_CONTROL):
        value = meas[slot]
        if noisy:  # every slot draws, so one slot's stream does not depend on another's std
            value += q[NOISE_STD, slot] * np.random.standard_normal()
        meas[slot] = quantize(q, slot, value)
