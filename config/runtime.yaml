rate_hz: 200.0                  # control rate; the paper's simulation step is 0.005 s
windows_s:                      # evaluation windows of Tables II and III
  - [0.0, 10.0]
  - [10.0, 30.0]
  - [30.0, 50.0]
