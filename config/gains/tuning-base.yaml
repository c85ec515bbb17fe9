# The starting point of `python tools/tune_defaults.py` (which writes gains/default.yaml): the
# paper's PID, the blended e_f with a 0.1 s crossover, and one magnitude for both laws' gains
# (k2 = kr = 0.01 V/N), k1 = 20 1/s, K = 0.05 V/s (the paper's). Chosen by hand from the
# physics (docs/paper-notes.md section 2): the crossover is long enough that the load cell's
# lag behind the coupled mode stays outside the loop's bandwidth.

pid:
  kp_v_m: 10.0                   # paper: k_p = 10
  ki_v_m_s: 120.0                # paper: k_i = 120
  kd_v_s_m: 0.0                  # paper: k_d = 0
  derivative_filter_s: 0.01
  output_limit_v: 10.0

force_adjust:
  source: blended                # load cell below 1/crossover_s, (F_1 - F_2) / 2 above
  crossover_s: 0.1
  observer_filter: tracking3     # the load estimate d: type-2 tracking filter
  cylinder2_share: 0.5           # u_F on the valves: +u_F on 1, -u_F on 2 (eq. 16's equal split)
  k2_v_n: 0.01                   # pid_prop (C2): u_F = -k2 e_f
  kr: 0.01                       # pid_rise: u_F2 = -kr e_f (k2 = kr, eq. 17), V/N
  k1_1_s: 20.0                   # integral kr k1 = 0.2 V/(N s)
  robust_gain_v_s: 0.05          # K, the paper's value
  uf3_limit_v: 5.0
  filter_s: 0.0
  sign_deadband_n: 0.0
  enforce_stability_conditions: true
