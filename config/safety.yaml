# Watchdogs and limits, checked every cycle (ehs_rt/safety; docs/safety.md has the table of
# faults, their detection time and the reaction). A check past its limit is a fault: the valves
# get hardware.yaml's safe_command_v in the same cycle, and the fault is latched until a reset
# (SIGUSR1 to `ehs-rt run`). Below a limit, at warn_fraction of it, a warning is logged.

max_missing_cycles: 3            # a sensor frame missing / late / rejected in up to 3 cycles in
                                 # a row: the controller holds (no step, no valve frame, the
                                 # amplifiers keep their last set-point); the 4th faults
max_stale_cycles: 0              # a repeated counter is a stuck sensor: the first faults
frozen_position_cycles: 20       # a position bit-identical for 20 cycles (0.1 s) while its
frozen_min_command_v: 0.5        # valve is driven at >= 0.5 V (~0.13 m/s): frozen sensor or
                                 # blocked axis
frozen_pressure_cycles: 600      # a chamber pressure bit-identical over 3 s of its valve driven
                                 # (cycles at rest pause the count: a pressure may hold there);
                                 # a slow steady motion holds one within its 1 kPa DBC step for
                                 # up to 1.5 s (the paper's cases without noise: slow_sine, pid)
frozen_force_cycles: 100         # the coupling force (0.01 N steps) over 0.5 s of a valve
                                 # driven (the paper's cases: at most 9 cycles)
max_frames_lost_fraction: 0.5    # a sensor's frames missing / late / rejected in more than half
frames_lost_window_s: 1.0        # of the last second fault, even when never 4 in a row
babbling_margin: 2.0             # frames faster than twice what the frame map expects (sensor
                                 # frames, our own echoed, heartbeats): a babbling bus
max_stall_s: 0.05                # a cycle ending 50 ms after its deadline faults: hardware.yaml's
                                 # sim_node.valve_timeout_s, the amplifiers' own timeout
soft_stroke_min_m: -1.35         # inside the end stops of plant.yaml (+-1.5 m); the sine
soft_stroke_max_m: 1.35          # case reaches 1.05 m, below the 80 % warning
pressure_max_pa: 6.5e6           # supply is 7 MPa; the paper's cases stay below 5.1 MPa
following_error_max_m: 0.3       # |r - y|: the square wave's 0.2 m steps reach 0.21 m
sync_error_max_m: 0.005          # |y1 - y2|: the cases stay below 1.8 mm with every controller
heartbeat_timeout_s: 0.25        # 2.5 heartbeat periods (DBC GenMsgCycleTime 100 ms)
max_bus_errors_per_s: 10         # error frames + send / receive errors; bus-off faults at once
activation_timeout_s: 1.0        # every sensor must report plausibly within 1 s of start
on_fault: hold                   # hold: cycle on in the safe state until reset / stop;
                                 # exit: end the run (status 3)
warn_fraction: 0.8               # warn at 80 % of a limit,
warn_interval_s: 1.0             # at most once a second per kind
telemetry_required: false        # true: a telemetry row (--run-dir) or recorded frame
                                 # (--record) that cannot be written, e.g. a full disk, is a
                                 # fault; false: a warning (the cause at once, then every 10 s)
                                 # and the count in the metrics (telemetry_lost)
