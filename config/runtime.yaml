rate_hz: 200.0                  # control rate; the paper's simulation step is 0.005 s
windows_s:                      # evaluation windows of Tables II and III
  - [0.0, 10.0]
  - [10.0, 30.0]
  - [30.0, 50.0]

# The fixed-rate loop (ehs_rt/loop) and the real-time setup of the process. Each setting
# that needs a privilege says so at start when it is missing, and the run carries on.
loop:
  spin_s: 0.0                   # spin this long on the clock before each deadline (0: sleep)
  max_consecutive_overruns: 10  # that many cycles in a row ending past the next deadline fault
  fifo_priority: 0              # SCHED_FIFO priority 1..99 (0: default scheduler)
  cpu_affinity: []              # e.g. [1]: keep the loop on CPU 1
  lock_memory: false            # mlockall: no page faults in the loop
  freeze_gc: true               # no garbage-collector pauses inside the loop

# Where the set-point comes from (ehs-rt run --setpoint SOURCE sets it; docs/commissioning.md,
# "Set-point sources"), and the limits every source goes through before the controller: the
# soft stroke of safety.yaml, then velocity and acceleration.
setpoint:
  source: auto                  # auto: the sine case on the virtual backend (a simulated plant
                                # in the process), hold on every other: nothing moves a rig
                                # unless motion is asked for. hold: the position at activation;
                                # case:NAME (cases.yaml); file:PATH (CSV; relative to this
                                # directory); can (a PLC's set-point frame); chirp; steps
  velocity_max_m_s: 1.2         # the sine case needs 1.0
  acceleration_max_m_s2: 5.0    # the sine case needs 1.0; the square's ideal steps are limited
  can_hold_cycles: 10           # can: cycles without a fresh set-point held, then the fault
  chirp:                        # about the position at activation
    amplitude_m: 0.01
    start_hz: 0.1
    end_hz: 2.0
    duration_s: 60.0
  steps:                        # each level (relative to the position at activation) held
    levels_m: [0.01, -0.01, 0.02, -0.02]  # dwell_s, then back to it
    dwell_s: 2.0

# ehs-rt commission (docs/commissioning.md, "Commission"): the limits of each step, shown at
# its prompt for the operator to confirm (--yes takes them as they are).
commission:
  settle_s: 0.25                # at rest, valves at their safe command, before a step's motion
  # 1. sensors, the valves at their safe command, over sensor_window_s:
  sensor_window_s: 1.0
  pressure_margin_pa: 5.0e5     # each chamber within [return - margin, supply + margin]
  position_noise_max_m: 1.0e-4  # standard deviations at rest
  pressure_noise_max_pa: 1.0e5
  force_noise_max_n: 50.0
  force_at_rest_max_n: 500.0    # |load cell| at rest: its zero
  # 2. valves open loop: one valve at a time (the other at its safe command), each level for
  # pulse_s, + then -, at rest pulse_rest_s after each: direction of motion and of the
  # pressures against the command's sign, the command where motion starts (deadband, null)
  pulse_levels_v: [0.02, 0.05, 0.1, 0.2]
  pulse_s: 0.1
  pulse_rest_s: 0.3
  motion_min_m: 2.0e-4          # a pulse that moves its rod less did not move it
  stiffness_ratio_max: 3.0      # load cell / (y1 - y2) within 1/3..3 x plant.yaml's coupling
  # 3. closed loop, a step on one axis (the other valve at its safe command), then the
  # other, then both; 4. the same step of both with the force adjustment (RISE) on
  axis_step_m: 0.002            # one axis: the other stays, so the sync error grows with it
  both_step_m: 0.005
  axis_loop_s: 1.0              # one axis's step, after settle_s: it must reach 90 % of the
                                # step, in its direction, within overshoot_max_fraction; it
                                # need not settle (gains for both axes: on the Table I plant
                                # the default PID alone, against the other rod's leakage,
                                # oscillates with a growing amplitude)
  closed_loop_s: 3.0            # the steps of both axes, after settle_s: reach, and decay:
  decay_ratio_max: 0.8          # max |r - y| over the last half of the step's time at most
                                # this much of the first half's (from the set-point's arrival):
                                # a stable loop, however lightly damped (tuning is not this)
  overshoot_max_fraction: 1.5   # beyond the step's target, of the step
  sync_error_max_m: 2.0e-3      # |y1 - y2| in the steps of both axes

# A long run's files (ehs_rt/storage.py; docs/operator.md, "Long runs"): the telemetry of
# --run-dir / --runs-dir and the --record recording rotate by size or age (0: not by that;
# the file being written keeps its name, the closed parts become NAME.part0000.SUFFIX, ...),
# and two caps (0: none) bound the disk they take: when one is exceeded the oldest closed
# parts (max_run_bytes: of the run directory) or the oldest whole runs (max_total_bytes: of
# the --runs-dir state directory) are deleted, each deletion a storage_deleted warning. The
# files being written are never deleted: a cap must be at least twice the two rotation sizes.
storage:
  telemetry_rotate_bytes: 100e6   # ~44 min at 200 Hz (38 kB/s)
  telemetry_rotate_s: 0           # e.g. 3600: hourly parts
  recording_rotate_bytes: 100e6   # a .log recording at 200 Hz: ~15 min
  recording_rotate_s: 0
  max_run_bytes: 0                # e.g. 2e9
  max_total_bytes: 10e9           # --runs-dir (the service's /var/lib/ehs-rt/runs): 10 GB
