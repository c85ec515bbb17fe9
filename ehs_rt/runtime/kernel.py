"""The control phase of a real-time cycle in one numba call (pure: arrays in, a code out).

After the checks that need Python (bus, heartbeats, frame status), one call does what the
measurements allow: the value checks of :func:`ehs_rt.safety.kernel.check_values`, then, if
none faulted, the reference, the control law, the telemetry row and the quick test of the
outputs that :meth:`ehs_rt.safety.SafetyMonitor.check_outputs` makes in full. A cold cache
meets one dispatch instead of three calls and a dozen Python steps.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt import record as rec
from ehs_rt import signals
from ehs_rt.control import layout
from ehs_rt.control.kernels import controller_step
from ehs_rt.control.setpoint import limit_setpoint, source_m
from ehs_rt.safety.kernel import FAULT_SHIFT, check_values

# Bit of the result: the outputs need SafetyMonitor.check_outputs (a following error past its
# warning level, or a valve command that is not a number). Above every check_values result.
CHECK_OUTPUTS = 1 << 20
# The values checked faulted: nothing was computed (result & VALUES_MASK is check_values').
VALUES_MASK = CHECK_OUTPUTS - 1


@njit(cache=True)
def control_phase(limits: np.ndarray, checks: np.ndarray, values: np.ndarray,
                  command_in_v: np.ndarray, c: np.ndarray, st: np.ndarray, sp: np.ndarray,
                  t_s: float, t_ref_s: float, dt_s: float, out: np.ndarray,
                  valve_v: np.ndarray, tel: np.ndarray, index: int,
                  following_warn_m: float, sync_peak_m: np.ndarray, table: np.ndarray,
                  ls: np.ndarray) -> int:
    """check_values on ``values`` (the valve command in force: ``command_in_v``); unless that
    faulted, the controller for the set-point of source ``sp`` (``table``: its points) at
    ``t_ref_s`` (the source's own time), through the limiter (state ``ls``,
    :mod:`ehs_rt.control.setpoint`),
    the valve commands into ``valve_v`` and telemetry row ``index`` (time column ``t_s``).
    Returns check_values' result, with CHECK_OUTPUTS set when the outputs need a closer look;
    when they need none, the new command is the one in force (``command_in_v``) and
    ``sync_peak_m[0]`` is raised to this cycle's |y1 - y2|.
    """
    r = check_values(limits, checks, values, command_in_v[0], command_in_v[1])
    if r >= FAULT_SHIFT:
        return r
    ref = limit_setpoint(sp, ls, source_m(sp, table, t_ref_s), dt_s)
    controller_step(c, st, values, ref, dt_s, out)
    u1 = out[layout.OUT_U1_V]
    u2 = out[layout.OUT_U2_V]
    valve_v[0] = u1
    valve_v[1] = u2
    row = tel[index]
    row[rec.COL_TIME_S] = t_s
    row[rec.COL_REFERENCE_M] = ref
    for slot in range(signals.N_SIGNALS):
        row[rec.SIGNAL_COLUMNS[slot]] = values[slot]
    row[rec.COL_COMMAND1_V] = u1
    row[rec.COL_COMMAND2_V] = u2
    row[rec.COL_FORCE_ADJUST_V] = out[layout.OUT_UF_V]
    row[rec.COL_E_F] = out[layout.OUT_EF]
    y1 = values[signals.POSITION1_M]
    y2 = values[signals.POSITION2_M]
    # x - x is 0.0 only for a finite x; a NaN error fails the comparison.
    if (abs(ref - y1) <= following_warn_m and abs(ref - y2) <= following_warn_m
            and u1 - u1 == 0.0 and u2 - u2 == 0.0):
        sync = abs(y1 - y2)
        if sync > sync_peak_m[0]:
            sync_peak_m[0] = sync
        command_in_v[0] = u1  # the command in force from now on: it goes out
        command_in_v[1] = u2
        return r
    return r | CHECK_OUTPUTS
