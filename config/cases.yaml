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
