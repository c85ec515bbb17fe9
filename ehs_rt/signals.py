"""The one vocabulary of the measured signals: slot numbers, names, units, validity codes.

Every layer that handles a measurement uses these slots: the hardware interface's
Measurements, the controller and safety kernels, the backends' frame kernel, the simulated
plant's sensors and the telemetry schema (:mod:`ehs_rt.record`). The first ``N_CONTROL``
slots are what the controller needs; the rest are optional (NaN unless a sensor sends them).
"""

from __future__ import annotations

POSITION1_M = 0
POSITION2_M = 1
P1_CYL1_PA = 2  # cylinder 1, cap side
P2_CYL1_PA = 3  # cylinder 1, rod side
P1_CYL2_PA = 4  # cylinder 2, cap side
P2_CYL2_PA = 5  # cylinder 2, rod side
FORCE_N = 6  # load cell on the coupling, positive when cylinder 1 leads
N_CONTROL = 7
VELOCITY1_M_S = 7
VELOCITY2_M_S = 8
SETPOINT_M = 9  # a PLC's set-point frame (runtime.yaml setpoint.source: can)
N_SIGNALS = 10
SIGNAL_NAMES = ("position1_m", "position2_m", "p1_cyl1_pa", "p2_cyl1_pa", "p1_cyl2_pa",
                "p2_cyl2_pa", "force_n", "velocity1_m_s", "velocity2_m_s", "setpoint_m")
PRESSURES = (P1_CYL1_PA, P2_CYL1_PA, P1_CYL2_PA, P2_CYL2_PA)

# Per-signal status of one cycle (Measurements.status): why a signal is not valid.
OK = 0
MISSING = 1  # no frame in the receive window
LATE = 2  # no frame in the window, but the last cycle's came after its window closed
STALE = 3  # the frame repeated its counter: a stuck sensor
COUNTER_JUMP = 4  # the counter skipped: frames were lost
WRONG_DLC = 5
OUT_OF_RANGE = 6  # a value outside its DBC range
# Two frames of the sensor carried the counter of one SYNC: a second sender on its ID, and
# which of the two is the sensor cannot be known.
DUPLICATE_SOURCE = 7
STATUS_NAMES = ("ok", "missing", "late", "stale", "counter_jump", "wrong_dlc", "out_of_range",
                "duplicate_source")
