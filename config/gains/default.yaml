# Default gains: the paper's PID (C1) for all three controllers, plus the internal-force
# terms on the blended e_f (docs/paper-notes.md, sections 2-3). pid uses `pid` only;
# pid_prop (C2) adds u_F = -k2 e_f with its own k2; pid_rise adds eq. (16) with k2 = kr
# (eq. 17). Written by `python tools/tune_defaults.py`: the same `ehs-rt tune` procedure
# and budget for both laws (sine and square, 1000 samples, x1/10..x10, seed 0,
# guarded by sine, k_c 2e3 N/m and by sine, 100 Hz;
# from gains/tuning-base.yaml; docs/tuning.md, "The default gains"):
# pid_prop: sample 27 of 1000, max |y1-y2| x0.231 of the base set's (sine), x0.350 of the base set's (square)
# pid_rise: sample 897 of 1000, max |y1-y2| x0.421 of the base set's (sine), x0.384 of the base set's (square)

pid:
  kp_v_m: 10.0
  ki_v_m_s: 120.0
  kd_v_s_m: 0.0
  derivative_filter_s: 0.01
  output_limit_v: 10.0
  velocity_ff_v_s_m: 0.0
  acceleration_ff_v_s2_m: 0.0
  bias_v: 0.0
  deadband_v: 0.0
  area_ratio_compensation: false

force_adjust:
  source: blended
  k2_v_n: 0.05574763395721537
  kr: 0.04604203597145544
  k1_1_s: 11.33314249740053
  robust_gain_v_s: 0.12052409858180835
  uf3_limit_v: 5.0
  filter_s: 0.0
  sign_deadband_n: 0.0
  enforce_stability_conditions: true
  crossover_s: 0.1
  observer_filter: tracking3
  cylinder2_share: 0.5
