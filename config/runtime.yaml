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
