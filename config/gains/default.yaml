# Default gains: the paper's PID (C1) for all three controllers, plus the internal-force
# terms on the blended e_f (docs/paper-notes.md, sections 2-3). pid uses `pid` only;
# pid_prop (C2) adds u_F = -k2 e_f with its own k2; pid_rise adds eq. (16) with k2 = kr
# (eq. 17). Written by `python tools/tune_defaults.py`: the same `ehs-rt tune` procedure
# and budget for both laws (sine and square, 1000 samples, x1/10..x10, seed 0,
# from gains/tuning-base.yaml; docs/tuning.md, "The default gains"):
# pid_prop: sample 346 of 1000, max |y1-y2| x0.213 of the base set's (sine), x0.363 of the base set's (square)
# pid_rise: sample 549 of 1000, max |y1-y2| x0.665 of the base set's (sine), x0.435 of the base set's (square)

pid:
  kp_v_m: 10.0
  ki_v_m_s: 120.0
  kd_v_s_m: 0.0
  derivative_filter_s: 0.01
  output_limit_v: 10.0

force_adjust:
  source: blended
  k2_v_n: 0.09991166955848256
  kr: 0.043754893506219736
  k1_1_s: 10.219981497426492
  robust_gain_v_s: 0.4149164827911445
  uf3_limit_v: 5.0
  filter_s: 0.0
  sign_deadband_n: 0.0
  enforce_stability_conditions: true
  crossover_s: 0.1
