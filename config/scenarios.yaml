# The default scenario suite of `ehs-rt evaluate` (docs/evaluate.md): every scenario runs with
# pid, pid_prop and pid_rise. `set` takes what --set takes (FILE.key.path: VALUE); the
# nominal plant is plant.yaml (coupling k_c = 1e5 N/m, Table I's B, beta_e and C_l).
# Classes: nominal, load, wear, coupling, rate, noise, trajectory.

scenarios:
  # --- the paper's two cases -----------------------------------------------------------------
  - {name: paper_sine, class: nominal, case: sine}
  - {name: paper_square, class: nominal, case: square}

  # --- unequal external loads f(y, y', t) of eq. (1): tens to hundreds of newtons ------------
  - name: load_c1_const_+100n
    class: load
    case: sine
    set: {plant.cylinder1.disturbance_constant_n: 100}
  - name: load_c2_const_-300n
    class: load
    case: sine
    set: {plant.cylinder2.disturbance_constant_n: -300}
  - name: load_c1_const_-50n_square
    class: load
    case: square
    set: {plant.cylinder1.disturbance_constant_n: -50}
  - name: load_c2_const_+200n_square
    class: load
    case: square
    set: {plant.cylinder2.disturbance_constant_n: 200}
  - name: load_opposite_+-100n
    class: load
    case: sine
    set: {plant.cylinder1.disturbance_constant_n: 100, plant.cylinder2.disturbance_constant_n: -100}
  - name: load_c1_sine_80n_0.5hz
    class: load
    case: sine
    set: {plant.cylinder1.disturbance_amplitude_n: 80, plant.cylinder1.disturbance_frequency_hz: 0.5}
  - name: load_c2_sine_-150n_0.1hz
    class: load
    case: square
    set: {plant.cylinder2.disturbance_amplitude_n: -150, plant.cylinder2.disturbance_frequency_hz: 0.1}
  - name: load_c1_velocity_200ns_m
    class: load
    case: sine
    set: {plant.cylinder1.disturbance_velocity_n_s_m: 200}
  - name: load_c2_velocity_-100ns_m
    class: load
    case: sine
    set: {plant.cylinder2.disturbance_velocity_n_s_m: -100}
  - name: load_c1_position_150n_m
    class: load
    case: sine
    set: {plant.cylinder1.disturbance_position_n_m: 150}
  - name: load_c2_position_-200n_m
    class: load
    case: sine
    set: {plant.cylinder2.disturbance_position_n_m: -200}

  # --- wear beyond Table I: friction, leakage, bulk modulus, damping -------------------------
  - name: wear_friction_c2_x5
    class: wear
    case: sine
    set: {plant.cylinder2.coulomb_friction_n: 50}
  - name: wear_friction_c1_x10_square
    class: wear
    case: square
    set: {plant.cylinder1.coulomb_friction_n: 100}
  - name: wear_leakage_c2_x10
    class: wear
    case: sine
    set: {plant.cylinder2.leakage_m5_n_s: 4.0e-10}
  - name: wear_leakage_c1_x20_square
    class: wear
    case: square
    set: {plant.cylinder1.leakage_m5_n_s: 1.8e-10}
  - name: wear_bulk_modulus_c2_half
    class: wear
    case: sine
    set: {plant.cylinder2.bulk_modulus_pa: 7.5e7}
  - name: wear_damping_c1_x3
    class: wear
    case: sine
    set: {plant.cylinder1.viscous_damping_n_s_m: 240}

  # --- coupling stiffness: from about the hydraulic stiffness to rigid -----------------------
  - name: coupling_3e3
    class: coupling
    case: sine
    set: {plant.coupling.stiffness_n_m: 3.0e3}
  - name: coupling_1e4
    class: coupling
    case: sine
    set: {plant.coupling.stiffness_n_m: 1.0e4}
  - name: coupling_3e4
    class: coupling
    case: sine
    set: {plant.coupling.stiffness_n_m: 3.0e4}
  - name: coupling_1e6
    class: coupling
    case: sine
    set: {plant.coupling.stiffness_n_m: 1.0e6}
  - name: coupling_1e7
    class: coupling
    case: sine
    set: {plant.coupling.stiffness_n_m: 1.0e7}
  - name: coupling_1e7_square
    class: coupling
    case: square
    set: {plant.coupling.stiffness_n_m: 1.0e7}

  # --- control rate ----------------------------------------------------------------------------
  - name: rate_100hz
    class: rate
    case: sine
    set: {runtime.rate_hz: 100}
  - name: rate_500hz
    class: rate
    case: sine
    set: {runtime.rate_hz: 500}
  - name: rate_1khz
    class: rate
    case: sine
    set: {runtime.rate_hz: 1000}
  - name: rate_1khz_square
    class: rate
    case: square
    set: {runtime.rate_hz: 1000}

  # --- sensors: the frame map's quantization (1 um, 1 kPa, 0.01 N), then Gaussian noise -----
  - {name: noise_frame_map, class: noise, case: sine, sensors: frame_map}
  - name: noise_position_5um
    class: noise
    case: sine
    sensors: frame_map
    set: {hardware.sim_node.position_noise_m: 5.0e-6}
  - name: noise_pressure_20kpa
    class: noise
    case: sine
    sensors: frame_map
    set: {hardware.sim_node.pressure_noise_pa: 2.0e4}
  - name: noise_all_square
    class: noise
    case: square
    sensors: frame_map
    set: {hardware.sim_node.position_noise_m: 1.0e-5, hardware.sim_node.pressure_noise_pa: 5.0e4,
          hardware.sim_node.force_noise_n: 5.0}

  # --- other trajectories ----------------------------------------------------------------------
  - {name: traj_slow_sine, class: trajectory, case: slow_sine}
  - {name: traj_square_ramped, class: trajectory, case: square_ramped}
  - {name: traj_trapezoid, class: trajectory, case: trapezoid}
  - name: traj_trapezoid_load_c1_+100n
    class: trajectory
    case: trapezoid
    set: {plant.cylinder1.disturbance_constant_n: 100}
