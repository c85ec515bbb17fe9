# An example rig's gain set: the default gains (default.yaml, the paper's law with its
# tuned k2 / kr / k1 / K) plus the terms a hydraulic axis needs, as a commissioning engineer
# would set them from the rig's data. The velocity feed-forward is the model's value, not
# tuned on a case; docs/tuning.md ("An example rig's gain set") has its evidence on the
# scenario suite: `ehs-rt evaluate --gains config/gains/example-rig.yaml`.

pid:
  kp_v_m: 10.0
  ki_v_m_s: 120.0
  kd_v_s_m: 0.0
  derivative_filter_s: 0.01
  output_limit_v: 10.0
  # On for this rig (the simulated plant of config/plant.yaml taken as the machine):
  velocity_ff_v_s_m: 3.78       # A1 / (g sqrt(Ps / 2)) of plant.yaml, not tuned
  acceleration_ff_v_s2_m: 0.0   # 0.03-1.0 V s^2/m made the sine's tracking worse here
  bias_v: 0.0                   # the model's valves have no null offset: measure the rig's
  deadband_v: 0.0               # nor overlap (ehs-rt commission estimates both)
  area_ratio_compensation: true # A1 = A2 here, so 1: on for a rig with a rod side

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
