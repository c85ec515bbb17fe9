# Default gains: the paper's PID (C1) with an internal-force adjustment tuned for this plant
# model (docs/paper-notes.md, "Gains"). Used by all three controllers: pid uses `pid` only,
# pid_prop adds u_F2 = -k2 e_f, pid_rise adds u_F2 + u_F3 (eq. 16).

pid:
  kp_v_m: 10.0                   # paper: k_p = 10
  ki_v_m_s: 120.0                # paper: k_i = 120
  kd_v_s_m: 0.0                  # paper: k_d = 0
  derivative_filter_s: 0.01
  output_limit_v: 10.0

force_adjust:
  source: hydraulic              # e_f = F_1 - F_2, F_i = P1 A1 - P2 A2 (paper eq. 12-13)
  k2_v_n: 3.0e-6                 # u_F2 = -k2 e_f
  kr: 0.3                        # with k1: kr k1 = 3 V / (N s) on the integral of e_f
  k1_1_s: 10.0                   # Lambda = [[10, -1/2], [-1/2, 0.3]] is positive definite
  robust_gain_v_s: 0.05          # K, the paper's value
  uf3_limit_v: 5.0
  filter_s: 0.0
  sign_deadband_n: 0.0
  enforce_stability_conditions: true
