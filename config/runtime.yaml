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
