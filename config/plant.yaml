# The dual electro-hydraulic servo plant: paper Table I, plus the choices the paper leaves open
# (docs/paper-notes.md gives the reason for each). SI units throughout; the unit is in each key.
#
# `shared` holds what both cylinders have in common; `cylinder1` / `cylinder2` add or override
# per-cylinder values (Table I gives two values for B, beta_e and C_l to model unequal wear).

shared:
  mass_kg: 40.0                  # m, load mass carried by each cylinder
  area_cap_m2: 2.0e-4            # A1
  area_rod_m2: 2.0e-4            # A2
  volume_cap_m3: 1.0e-3          # V01
  volume_rod_m3: 1.0e-3          # V02
  coulomb_friction_n: 10.0       # A_f
  friction_velocity_m_s: 0.01    # S_f(v) = tanh(v / 0.01 m/s): not in the paper
  supply_pressure_pa: 7.0e6      # P_s
  return_pressure_pa: 0.0        # P_r
  valve_gain: 2.8284271247461903e-08   # g = 4e-8 / sqrt(2), m^4 / (s V sqrt(N)); u in volts
  valve_limit_v: 10.0            # servo-valve input saturation, not in the paper
  stroke_min_m: -1.5             # end stops: the sine case needs +-1 m of travel
  stroke_max_m: 1.5

cylinder1:
  viscous_damping_n_s_m: 80.0    # B1
  bulk_modulus_pa: 2.0e8         # beta_e1
  leakage_m5_n_s: 9.0e-12        # C_l1

cylinder2:
  viscous_damping_n_s_m: 140.0   # B2
  bulk_modulus_pa: 1.5e8         # beta_e2
  leakage_m5_n_s: 40.0e-12       # C_l2

# The load between the two rods, as a spring-damper: F_c = k_c (y1 - y2) + c_c (v1 - v2).
# Not in the paper. 0 / 0 would make the two axes independent (no internal force at all).
coupling:
  stiffness_n_m: 1.0e5
  damping_n_s_m: 0.0

# Both cylinders at rest at mid stroke, chambers balanced at (P_s + P_r) / 2: the static
# equilibrium of eq. (1)-(3) with u = 0 and equal areas.
initial:
  position_m: 0.0
  pressure_cap_pa: 3.5e6
  pressure_rod_pa: 3.5e6

# RK4 steps per control period: auto (the fewest that keep the plant's fastest mode at the
# control rate inside RK4's stability region with a factor 4 margin, logged when above 1;
# 1 for this plant at 100 to 1000 Hz, and 1 gives the same tables as 50), or an integer,
# refused if it is too few for the plant at the rate: a coupling of 1e7 N/m needs 5 at 200 Hz
# (ehs_rt/plant/stability.py, docs/paper-notes.md section 8).
substeps: auto
