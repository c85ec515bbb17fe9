# The paper's own gains (Section V), kept to report what they give on this plant model.
# k2 is not given in Section V; eq. (17) substitutes u_F2 = -k_r e_f, so k2 = k_r here.
# These gains break the paper's own Theorem 1: k1 kr = 3e-8 < 1/4, so Lambda of eq. (24)
# is not positive definite. That is why the stability check is switched off for this set.

pid:
  kp_v_m: 10.0
  ki_v_m_s: 120.0
  kd_v_s_m: 0.0
  derivative_filter_s: 0.01
  output_limit_v: 10.0

force_adjust:
  source: hydraulic
  k2_v_n: 3.0e-5
  kr: 3.0e-5
  k1_1_s: 1.0e-3
  robust_gain_v_s: 0.05
  uf3_limit_v: 5.0
  filter_s: 0.0
  sign_deadband_n: 0.0
  enforce_stability_conditions: false
