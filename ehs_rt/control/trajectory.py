"""Position references r(t) in metres, evaluated by a numba kernel from a parameter vector.

Kinds: constant, sine, square (optionally rate limited), ramp. Pure functions of time, so the
offline simulation and the real-time loop compute the same reference for the same t.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ehs_rt.config.schema import TrajectoryConfig

KIND_CONSTANT = 0
KIND_SINE = 1
KIND_SQUARE = 2
KIND_RAMP = 3
KINDS = {"constant": KIND_CONSTANT, "sine": KIND_SINE, "square": KIND_SQUARE, "ramp": KIND_RAMP}

# Parameter vector (float64[N_TRAJ_PARAMS]).
TR_KIND = 0
TR_AMPLITUDE_M = 1  # sine / square amplitude; ramp: final value relative to offset
TR_FREQUENCY_HZ = 2  # sine
TR_PERIOD_S = 3  # square
TR_OFFSET_M = 4
TR_PHASE_RAD = 5  # sine
TR_RATE_LIMIT_M_S = 6  # square; 0 = ideal steps
TR_SLOPE_M_S = 7  # ramp
TR_START_S = 8  # ramp: start time; before it r = offset
N_TRAJ_PARAMS = 9


@njit(cache=True, error_model="numpy")
def _square_level(a: float, period: float, t: float) -> float:
    # +A in the first half period, -A in the second; t < 0 counts as the first half.
    if t < 0.0:
        return a
    return a if (t % period) < 0.5 * period else -a


@njit(cache=True, error_model="numpy")
def reference_m(tr: np.ndarray, t_s: float) -> float:
    """The reference position in m at time t_s."""
    kind = int(tr[TR_KIND])
    off = tr[TR_OFFSET_M]
    if kind == KIND_SINE:
        return off + tr[TR_AMPLITUDE_M] * math.sin(
            2.0 * math.pi * tr[TR_FREQUENCY_HZ] * t_s + tr[TR_PHASE_RAD])
    if kind == KIND_SQUARE:
        a = tr[TR_AMPLITUDE_M]
        period = tr[TR_PERIOD_S]
        rate = tr[TR_RATE_LIMIT_M_S]
        level = _square_level(a, period, t_s)
        if rate <= 0.0:
            return off + level
        # Rate limited: a follower that moves toward the current level at `rate`, from 0 at
        # t = 0. With R = rate * half period it starts each half period from y1 = min(R, A)
        # (odd halves) or y2 = max(y1 - R, -A) (even halves after the first): the sequence
        # of edge values is periodic from the first edge on, whether or not R reaches 2A.
        half = 0.5 * period
        n = math.floor(t_s / half) if t_s > 0.0 else 0
        reach = rate * half
        y1 = min(reach, a)
        if n == 0:
            start = 0.0
        elif n % 2 == 1:
            start = y1
        else:
            start = max(y1 - reach, -a)
        moved = rate * (t_s - n * half)
        if level > start:
            return off + min(start + moved, level)
        return off + max(start - moved, level)
    if kind == KIND_RAMP:
        dt = t_s - tr[TR_START_S]
        if dt <= 0.0:
            return off
        travel = tr[TR_SLOPE_M_S] * dt
        final = tr[TR_AMPLITUDE_M]
        if final >= 0.0:
            return off + min(travel, final)
        return off + max(-travel, final)
    return off


def trajectory_vector(traj: TrajectoryConfig) -> np.ndarray:
    """The float64[N_TRAJ_PARAMS] vector of a configured trajectory."""
    tr = np.zeros(N_TRAJ_PARAMS)
    tr[TR_KIND] = KINDS[traj.kind]
    tr[TR_AMPLITUDE_M] = traj.amplitude_m
    tr[TR_FREQUENCY_HZ] = traj.frequency_hz
    tr[TR_PERIOD_S] = traj.period_s
    tr[TR_OFFSET_M] = traj.offset_m
    tr[TR_PHASE_RAD] = traj.phase_rad
    tr[TR_RATE_LIMIT_M_S] = traj.rate_limit_m_s
    tr[TR_SLOPE_M_S] = traj.slope_m_s
    tr[TR_START_S] = traj.start_s
    return tr
