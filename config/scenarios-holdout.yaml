# A second suite for `ehs-rt evaluate --suite config/scenarios-holdout.yaml` (docs/evaluate.md,
# "The holdout suite"): the same classes as scenarios.yaml, none of its scenarios. No gain
# and no choice in config/gains was made on it: it checks that what holds on the default
# suite is not fitted to that suite's values. Format as scenarios.yaml.

scenarios:
  # --- unequal external loads: other sizes, signs, cylinders and cases -------------------------
  - name: load_c1_const_+250n
    class: load
    case: sine
    set: {plant.cylinder1.disturbance_constant_n: 250}
  - name: load_c2_const_-80n_square
    class: load
    case: square
    set: {plant.cylinder2.disturbance_constant_n: -80}
  - name: load_c1_velocity_-150ns_m
    class: load
    case: sine
    set: {plant.cylinder1.disturbance_velocity_n_s_m: -150}
  - name: load_c2_sine_60n_0.3hz
    class: load
    case: sine
    set: {plant.cylinder2.disturbance_amplitude_n: 60, plant.cylinder2.disturbance_frequency_hz: 0.3}
  - name: load_c1_position_-100n_m_square
    class: load
    case: square
    set: {plant.cylinder1.disturbance_position_n_m: -100}
  - name: load_opposite_-200+200n_trapezoid
    class: load
    case: trapezoid
    set: {plant.cylinder1.disturbance_constant_n: -200, plant.cylinder2.disturbance_constant_n: 200}

  # --- wear: other factors, the other cylinder, together -----------------------------------------
  - name: wear_leakage_c2_x3
    class: wear
    case: sine
    set: {plant.cylinder2.leakage_m5_n_s: 1.2e-10}
  - name: wear_leakage_c1_x5
    class: wear
    case: sine
    set: {plant.cylinder1.leakage_m5_n_s: 4.5e-11}
  - name: wear_leakage_c2_x5_square
    class: wear
    case: square
    set: {plant.cylinder2.leakage_m5_n_s: 2.0e-10}
  - name: wear_friction_c1_x3
    class: wear
    case: sine
    set: {plant.cylinder1.coulomb_friction_n: 30}
  - name: wear_bulk_modulus_c1_half_square
    class: wear
    case: square
    set: {plant.cylinder1.bulk_modulus_pa: 1.0e8}
  - name: wear_damping_c2_x2
    class: wear
    case: sine
    set: {plant.cylinder2.viscous_damping_n_s_m: 280}
  - name: wear_leakage_c1_x4_damping_c2_x2
    class: wear
    case: sine
    set: {plant.cylinder1.leakage_m5_n_s: 3.6e-11, plant.cylinder2.viscous_damping_n_s_m: 280}

  # --- coupling stiffness between the default suite's values -------------------------------------
  - name: coupling_5e3_square
    class: coupling
    case: square
    set: {plant.coupling.stiffness_n_m: 5.0e3}
  - name: coupling_5e4_square
    class: coupling
    case: square
    set: {plant.coupling.stiffness_n_m: 5.0e4}
  - name: coupling_3e5
    class: coupling
    case: sine
    set: {plant.coupling.stiffness_n_m: 3.0e5}
  - name: coupling_3e6
    class: coupling
    case: sine
    set: {plant.coupling.stiffness_n_m: 3.0e6}

  # --- control rate ------------------------------------------------------------------------------
  - name: rate_250hz_square
    class: rate
    case: square
    set: {runtime.rate_hz: 250}
  - name: rate_750hz
    class: rate
    case: sine
    set: {runtime.rate_hz: 750}

  # --- sensors -------------------------------------------------------------------------------------
  - name: noise_position_2um_square
    class: noise
    case: square
    sensors: frame_map
    set: {hardware.sim_node.position_noise_m: 2.0e-6}
  - name: noise_force_2n
    class: noise
    case: sine
    sensors: frame_map
    set: {hardware.sim_node.force_noise_n: 2.0}

  # --- other trajectories with a load or wear --------------------------------------------------
  - name: traj_slow_sine_load_c2_+150n
    class: trajectory
    case: slow_sine
    set: {plant.cylinder2.disturbance_constant_n: 150}
  - name: traj_square_ramped_leakage_c2_x3
    class: trajectory
    case: square_ramped
    set: {plant.cylinder2.leakage_m5_n_s: 1.2e-10}
