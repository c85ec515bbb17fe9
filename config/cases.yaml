# The paper's two test cases (Section V), 50 s each.

sine:
  trajectory:
    kind: sine
    amplitude_m: 1.0
    frequency_hz: 0.15915494309189535   # y = sin(t): 1 rad/s
  duration_s: 50.0

square:
  trajectory:
    kind: square
    amplitude_m: 0.1                     # +-0.1 m
    period_s: 10.0                       # not in the paper
    rate_limit_m_s: 0.0                  # ideal steps, as in the paper's Fig. 6
  duration_s: 50.0

# Other trajectories, for the scenarios of `ehs-rt evaluate` (config/scenarios.yaml); the
# paper's comparison (`ehs-rt reproduce`) runs the two above only.

slow_sine:
  trajectory:
    kind: sine
    amplitude_m: 0.5
    frequency_hz: 0.05                   # 20 s a period: 0.16 m/s at most, against sine's 1
  duration_s: 50.0

square_ramped:
  trajectory:
    kind: square
    amplitude_m: 0.1
    period_s: 10.0
    rate_limit_m_s: 0.1                  # each 0.2 m step takes 2 s
  duration_s: 50.0

trapezoid:
  trajectory:
    kind: trapezoid
    amplitude_m: 0.8                     # from 0 to 0.8 m and back
    slope_m_s: 0.2                       # cruising speed
    acceleration_m_s2: 0.5               # 0.4 s to reach it
    dwell_s: 2.0                         # at rest at each end: a 4.4 s move, a 12.8 s cycle
  duration_s: 50.0
