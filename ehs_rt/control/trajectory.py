"""Position references r(t) in metres, evaluated by a numba kernel from a parameter vector.

Kinds: constant, sine, square (optionally rate limited), ramp, trapezoid (point-to-point moves
with a speed and an acceleration limit, and a dwell at each end). Pure functions of time, so
the offline simulation and the real-time loop compute the same reference for the same t.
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
KIND_TRAPEZOID = 4
KINDS = {"constant": KIND_CONSTANT, "sine": KIND_SINE, "square": KIND_SQUARE, "ramp": KIND_RAMP,
         "trapezoid": KIND_TRAPEZOID}

# Parameter vector (float64[N_TRAJ_PARAMS]).
TR_KIND = 0
TR_AMPLITUDE_M = 1  # sine / square amplitude; ramp, trapezoid: travel relative to offset
TR_FREQUENCY_HZ = 2  # sine
TR_PERIOD_S = 3  # square
TR_OFFSET_M = 4
TR_PHASE_RAD = 5  # sine
TR_RATE_LIMIT_M_S = 6  # square; 0 = ideal steps
TR_SLOPE_M_S = 7  # ramp; trapezoid: speed limit of a move
TR_START_S = 8  # ramp: start time; before it r = offset
TR_ACCELERATION_M_S2 = 9  # trapezoid: acceleration limit; 0 = the speed at once
TR_DWELL_S = 10  # trapezoid: rest at each end of the travel
N_TRAJ_PARAMS = 11


@njit(cache=True, error_model="numpy")
def _square_level(a: float, period: float, t: float) -> float:
    # +A in the first half period, -A in the second; t < 0 counts as the first half.
    if t < 0.0:
        return a
    return a if (t % period) < 0.5 * period else -a


@njit(cache=True, error_model="numpy")
def move_profile_s(travel_m: float, speed_m_s: float, accel_m_s2: float) -> tuple[float, float]:
    """(duration, time spent accelerating) of one trapezoid move of ``travel_m`` >= 0 from
    rest to rest: a triangle when the speed limit is not reached half way; no acceleration
    phase when ``accel_m_s2`` is 0."""
    if accel_m_s2 <= 0.0:
        return travel_m / speed_m_s, 0.0
    t_acc = min(speed_m_s / accel_m_s2, math.sqrt(travel_m / accel_m_s2))
    if t_acc <= 0.0:
        return 0.0, 0.0
    return travel_m / (accel_m_s2 * t_acc) + t_acc, t_acc


@njit(cache=True, error_model="numpy")
def moved_m(travel: float, speed: float, accel: float, tau: float) -> float:
    # Distance covered tau seconds into that move.
    duration, t_acc = move_profile_s(travel, speed, accel)
    if tau <= 0.0:
        return 0.0
    if tau >= duration:
        return travel
    if accel <= 0.0:
        return speed * tau
    if tau < t_acc:
        return 0.5 * accel * tau * tau
    if tau > duration - t_acc:
        rest = duration - tau
        return travel - 0.5 * accel * rest * rest
    return 0.5 * accel * t_acc * t_acc + accel * t_acc * (tau - t_acc)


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
    if kind == KIND_TRAPEZOID:
        # From rest at the offset: dwell, move to offset + travel, dwell, move back, ...
        travel = tr[TR_AMPLITUDE_M]
        length = abs(travel)
        direction = 1.0 if travel >= 0.0 else -1.0
        speed = tr[TR_SLOPE_M_S]
        accel = tr[TR_ACCELERATION_M_S2]
        dwell = tr[TR_DWELL_S]
        move, _t_acc = move_profile_s(length, speed, accel)
        cycle = 2.0 * (dwell + move)
        if t_s <= 0.0 or cycle <= 0.0:
            return off
        phase = t_s % cycle
        if phase < dwell:
            return off
        if phase < dwell + move:
            return off + direction * moved_m(length, speed, accel, phase - dwell)
        if phase < 2.0 * dwell + move:
            return off + travel
        return off + travel - direction * moved_m(length, speed, accel,
                                                  phase - 2.0 * dwell - move)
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
    tr[TR_ACCELERATION_M_S2] = traj.acceleration_m_s2
    tr[TR_DWELL_S] = traj.dwell_s
    return tr
