"""The value checks of one cycle in a single numba call (pure: arrays in, a code out).

``limits`` is packed once from the config (:func:`pack_limits`); ``state`` holds what the
frozen-value checks remember between cycles. The return value is 0 when nothing is past a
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
L_FROZEN_P_CYCLES, L_FROZEN_F_CYCLES = 10, 11
N_LIMITS = 12
# state vector: per control slot the last value and how many cycles it stayed
S_FROZEN_VALUE, S_FROZEN_RUN = 0, signals.N_CONTROL
N_STATE = 2 * signals.N_CONTROL

FAULT_SHIFT = 16  # code * FAULT_SHIFT + slot; slots are < 16
WARN_STROKE, WARN_PRESSURE, WARN_SYNC = 1, 2, 4
# cause codes (ehs_rt.safety.CAUSES)
OUT_OF_RANGE, FROZEN, STROKE, PRESSURE, SYNC, VALUE_FROZEN = 5, 6, 7, 8, 10, 23
SYNC_SLOT = 15  # no measurement slot: the pair


def pack_limits(stroke_min_m: float, stroke_max_m: float, warn_stroke_min_m: float,
                warn_stroke_max_m: float, pressure_max_pa: float, warn_pressure_pa: float,
                sync_max_m: float, warn_sync_m: float, frozen_cycles: int,
                frozen_min_command_v: float, frozen_pressure_cycles: int,
                frozen_force_cycles: int) -> np.ndarray:
    lim = np.zeros(N_LIMITS)
    lim[:] = (stroke_min_m, stroke_max_m, warn_stroke_min_m, warn_stroke_max_m,
              pressure_max_pa, warn_pressure_pa, sync_max_m, warn_sync_m, frozen_cycles,
              frozen_min_command_v, frozen_pressure_cycles, frozen_force_cycles)
    return lim


def new_state() -> np.ndarray:
    state = np.zeros(N_STATE)
    state[S_FROZEN_VALUE:S_FROZEN_VALUE + signals.N_CONTROL] = np.nan
    return state


@njit(cache=True)
def _frozen(st: np.ndarray, slot: int, x: float, driven: bool, cycles: float,
            pause: bool) -> bool:
    """Slot's value bit-identical for ``cycles`` cycles with a valve driven: an undriven
    cylinder at rest may legitimately repeat its values. Such a cycle restarts the count, or
    with ``pause`` keeps it: a chamber pressure holds at rest, then has to move once driven,
    so the driven cycles since it last changed count, however the drive came and went."""
    if x == st[S_FROZEN_VALUE + slot]:
        if driven:
            st[S_FROZEN_RUN + slot] += 1.0
            return st[S_FROZEN_RUN + slot] >= cycles
        if pause:
            return False
    st[S_FROZEN_RUN + slot] = 0.0
    st[S_FROZEN_VALUE + slot] = x
    return False


@njit(cache=True)
def check_values(lim: np.ndarray, st: np.ndarray, v: np.ndarray, command1_v: float,
                 command2_v: float) -> int:
    for i in range(signals.N_CONTROL):
        x = v[i]
        if not np.isfinite(x):
            return OUT_OF_RANGE * FAULT_SHIFT + i
    warn = 0
    min_v = lim[L_FROZEN_MIN_V]
    driven1 = abs(command1_v) >= min_v
    driven2 = abs(command2_v) >= min_v
    for axis in range(2):
        slot = signals.POSITION1_M if axis == 0 else signals.POSITION2_M
        y = v[slot]
        if y < lim[L_STROKE_MIN] or y > lim[L_STROKE_MAX]:
            return STROKE * FAULT_SHIFT + slot
        if y < lim[L_WARN_STROKE_MIN] or y > lim[L_WARN_STROKE_MAX]:
            warn |= WARN_STROKE
        if _frozen(st, slot, y, driven1 if axis == 0 else driven2, lim[L_FROZEN_CYCLES],
                   False):
            return FROZEN * FAULT_SHIFT + slot
    for slot in (signals.P1_CYL1_PA, signals.P2_CYL1_PA, signals.P1_CYL2_PA, signals.P2_CYL2_PA):
        p = v[slot]
        if p > lim[L_WARN_P]:
            if p > lim[L_P_MAX]:
                return PRESSURE * FAULT_SHIFT + slot
            warn |= WARN_PRESSURE
        driven = driven1 if slot == signals.P1_CYL1_PA or slot == signals.P2_CYL1_PA else driven2
        if _frozen(st, slot, p, driven, lim[L_FROZEN_P_CYCLES], True):
            return VALUE_FROZEN * FAULT_SHIFT + slot
    # The coupling force answers to either cylinder's motion.
    if _frozen(st, signals.FORCE_N, v[signals.FORCE_N], driven1 or driven2,
               lim[L_FROZEN_F_CYCLES], True):
        return VALUE_FROZEN * FAULT_SHIFT + signals.FORCE_N
    sync = abs(v[signals.POSITION1_M] - v[signals.POSITION2_M])
    if sync > lim[L_WARN_SYNC]:
        if sync > lim[L_SYNC_MAX]:
            return SYNC * FAULT_SHIFT + SYNC_SLOT
        warn |= WARN_SYNC
    return warn
