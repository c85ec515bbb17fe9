"""The layout of the controller's vectors: parameters, state and outputs (float64 arrays).

The measurement vector is the hardware interface's: the slots of :mod:`ehs_rt.signals`.
"""

from __future__ import annotations

# --- controller parameter vector (float64[N_CTRL_PARAMS]) ---------------------------------
# PID block for cylinder i at offset PID_STRIDE * i.
KP_V_M = 0
KI_V_M_S = 1
KD_V_S_M = 2
DERIV_TAU_S = 3  # first-order filter of the measured velocity used by the D term
U_MIN_V = 4
U_MAX_V = 5
FF1_V_S_M = 6  # velocity feed-forward
FF2_V_S2_M = 7  # acceleration feed-forward
BIAS_V = 8
DEADBAND_V = 9
RETRACT_GAIN = 10  # a negative (retracting) command times this: sqrt(A1 / A2), or 1 when off
PID_STRIDE = 11
# Internal-force adjustment block.
FA_MODE = 2 * PID_STRIDE  # MODE_NONE | MODE_PROP | MODE_RISE
FA_K2_V_N = FA_MODE + 1
FA_KR = FA_MODE + 2
FA_K1_1_S = FA_MODE + 3
FA_K_V_S = FA_MODE + 4  # robust gain K: slope of the sign integral, V/s
FA_UF3_LIMIT_V = FA_MODE + 5
FA_SOURCE = FA_MODE + 6  # SOURCE_COUPLING | SOURCE_HYDRAULIC | SOURCE_ACCELERATION | SOURCE_BLENDED
FA_EF_TAU_S = FA_MODE + 7  # first-order filter on e_f; 0 = none
FA_MASS_KG = FA_MODE + 8  # m in F = m ÿ (acceleration source): mean of the two masses
FA_SIGN_DEADBAND_N = FA_MODE + 9  # |e_f| below this counts as sign 0
FA_AREAS_M2 = FA_MODE + 10  # hydraulic source: A1, A2 of cylinder 1, then A1, A2 of cylinder 2
FA_CROSSOVER_S = FA_MODE + 14  # blended source: the load cell below 1/crossover, pressures above
FA_MASSES_KG = FA_MODE + 15  # blended source: m of cylinder 1, then of cylinder 2
FA_OBSERVER_FILTER = FA_MODE + 17  # blended source: FILTER_LOWPASS2 | FILTER_TRACKING3
# s: u_F's differential 2 u_F is split 2 (1 - s) u_F on valve 1, -2 s u_F on valve 2
FA_CYLINDER2_SHARE = FA_MODE + 18
N_CTRL_PARAMS = FA_MODE + 19

MODE_NONE = 0
MODE_PROP = 1
MODE_RISE = 2

SOURCE_COUPLING = 0
SOURCE_HYDRAULIC = 1
SOURCE_ACCELERATION = 2
SOURCE_BLENDED = 3

FILTER_LOWPASS2 = 0
FILTER_TRACKING3 = 1

# --- controller state (float64[N_CTRL_STATE]) ----------------------------------------------
ST_INTEGRAL_V = 0  # per cylinder, offset ST_PID_STRIDE * i: ki ∫e dt, in volts
ST_Y_PREV_M = 1
ST_DY_FILT_M_S = 2
ST_R_PREV_M = 3  # the set-point one period back (feed-forward)
ST_DR_PREV_M_S = 4  # its velocity one period back
ST_R_SAMPLES = 5  # set-points seen since the reset, counted up to 2
ST_PID_STRIDE = 6
ST_UF3_V = 2 * ST_PID_STRIDE
ST_EF_FILT = ST_UF3_V + 1
ST_DIFF_PREV_M = ST_UF3_V + 2  # y1 - y2 at the previous step (acceleration source)
ST_DDIFF_FILT_M_S = ST_UF3_V + 3
ST_DDIFF_PREV_M_S = ST_UF3_V + 4
ST_ACC_FILT_M_S2 = ST_UF3_V + 5
ST_PRIMED = ST_UF3_V + 6  # 0 until the first step has stored previous samples
ST_EF_SAMPLES = ST_UF3_V + 7  # valid samples seen by the e_f estimator, counted up to 2
# Blended source, the load estimate D: lowpass2's first stage or tracking3's rate, D itself,
# and tracking3's third state.
ST_BLEND_LP_N = ST_UF3_V + 8
ST_BLEND_LP2_N = ST_UF3_V + 9
# Blended source: y1 and y2 one and two steps back (for the rods' accelerations), the hydraulic
# half-difference and the load cell one step back, and the samples seen (counted up to 2).
ST_OBS_Y1_M = ST_UF3_V + 10  # y1[k-1], y1[k-2], y2[k-1], y2[k-2]
ST_OBS_HALF_N = ST_UF3_V + 14
ST_OBS_CELL_N = ST_UF3_V + 15
ST_OBS_SAMPLES = ST_UF3_V + 16
ST_BLEND_LP3_N = ST_UF3_V + 17
N_CTRL_STATE = ST_UF3_V + 18

# --- output vector (float64[N_CTRL_OUT]) ---------------------------------------------------
OUT_U1_V = 0
OUT_U2_V = 1
OUT_UF_V = 2
OUT_EF = 3
OUT_UF3_V = 4
N_CTRL_OUT = 5
