"""The value checks of one cycle in a single numba call (pure: arrays in, a code out).

``limits`` is packed once from the config (:func:`pack_limits`); ``state`` holds what the
frozen-position check remembers between cycles. The return value is 0 when nothing is past a
limit or a warning level; otherwise ``FAULT_SHIFT * code + slot`` for the first fault (code
of ehs_rt.safety.CAUSES, slot the measurement slot), or, without a fault, the bit set
``WARN_*`` of the warning levels passed.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt import signals

# limits vector
L_STROKE_MIN, L_STROKE_MAX, L_WARN_STROKE_MIN, L_WARN_STROKE_MAX = 0, 1, 2, 3
L_P_MAX, L_WARN_P, L_SYNC_MAX, L_WARN_SYNC = 4, 5, 6, 7
L_FROZEN_CYCLES, L_FROZEN_MIN_V = 8, 9
N_LIMITS = 10
# state vector: per axis the last position and how many cycles it stayed
S_FROZEN_VALUE, S_FROZEN_RUN = 0, 2
N_STATE = 4

FAULT_SHIFT = 16  # code * FAULT_SHIFT + slot; slots are < 16
WARN_STROKE, WARN_PRESSURE, WARN_SYNC = 1, 2, 4
# cause codes (ehs_rt.safety.CAUSES)
OUT_OF_RANGE, FROZEN, STROKE, PRESSURE, SYNC = 5, 6, 7, 8, 10
SYNC_SLOT = 15  # no measurement slot: the pair


def pack_limits(stroke_min_m: float, stroke_max_m: float, warn_stroke_min_m: float,
                warn_stroke_max_m: float, pressure_max_pa: float, warn_pressure_pa: float,
                sync_max_m: float, warn_sync_m: float, frozen_cycles: int,
                frozen_min_command_v: float) -> np.ndarray:
    lim = np.zeros(N_LIMITS)
    lim[:] = (stroke_min_m, stroke_max_m, warn_stroke_min_m, warn_stroke_max_m,
              pressure_max_pa, warn_pressure_pa, sync_max_m, warn_sync_m, frozen_cycles,
              frozen_min_command_v)
    return lim


def new_state() -> np.ndarray:
    state = np.zeros(N_STATE)
    state[S_FROZEN_VALUE:S_FROZEN_VALUE + 2] = np.nan
    return state


@njit(cache=True)
def check_values(lim: np.ndarray, st: np.ndarray, v: np.ndarray, command1_v: float,
                 command2_v: float) -> int:
    for i in range(signals.N_CONTROL):
        x = v[i]
        if not np.isfinite(x):
            return OUT_OF_RANGE * FAULT_SHIFT + i
    warn = 0
    for axis in range(2):
        slot = signals.POSITION1_M if axis == 0 else signals.POSITION2_M
        y = v[slot]
        if y < lim[L_STROKE_MIN] or y > lim[L_STROKE_MAX]:
            return STROKE * FAULT_SHIFT + slot
        if y < lim[L_WARN_STROKE_MIN] or y > lim[L_WARN_STROKE_MAX]:
            warn |= WARN_STROKE
        u = command1_v if axis == 0 else command2_v
        if y == st[S_FROZEN_VALUE + axis] and abs(u) >= lim[L_FROZEN_MIN_V]:
            st[S_FROZEN_RUN + axis] += 1.0
            if st[S_FROZEN_RUN + axis] >= lim[L_FROZEN_CYCLES]:
                return FROZEN * FAULT_SHIFT + slot
        else:
            st[S_FROZEN_RUN + axis] = 0.0
            st[S_FROZEN_VALUE + axis] = y
    for slot in (signals.P1_CYL1_PA, signals.P2_CYL1_PA, signals.P1_CYL2_PA, signals.P2_CYL2_PA):
        p = v[slot]
        if p > lim[L_WARN_P]:
            if p > lim[L_P_MAX]:
                return PRESSURE * FAULT_SHIFT + slot
            warn |= WARN_PRESSURE
    sync = abs(v[signals.POSITION1_M] - v[signals.POSITION2_M])
    if sync > lim[L_WARN_SYNC]:
        if sync > lim[L_SYNC_MAX]:
            return SYNC * FAULT_SHIFT + SYNC_SLOT
        warn |= WARN_SYNC
    return warn
