# Which hardware backend carries the control cycle's frames (ehs_rt/hal, drivers/).
backend: virtual                 # virtual: in-process python-can bus; socketcan: real CAN / vcan
channel: ehs0                    # virtual: any name; socketcan: the interface, e.g. vcan0, can0
bitrate_bit_s: 500000            # of the real bus: used for the bus-load figure
profile: ehs                     # ehs: the frame map of dbc_file; canopen: the CANopen nodes
                                 # of canopen/profile.yaml (docs/canopen.md); --profile NAME
dbc_file: ehs.dbc                # the frame map (docs/can.md), relative to this directory
receive_window: 0.4              # wait at most 40 % of the period for the sensor frames
safe_command_v: 0.0              # valve command of the safe state: spool centred
safe_command_band_v: 0.5         # |safe_command_v| above this is refused, unless
allow_safe_command_outside_band: false  # true: a safe state that drives the valves, chosen
allow_network: false             # udp_multicast only in a network namespace whose only
                                 # interface is lo (tools/lo-netns); true: on any network

# The simulated plant as CAN devices: `ehs-rt sim-node`, or in-process with --backend virtual.
# Its nodes' heartbeat period is the DBC's GenMsgCycleTime of the heartbeat messages.
sim_node:
  timing: lockstep               # lockstep | realtime (ehs-rt run --lockstep chooses lockstep)
  valve_timeout_s: 0.05          # 10 periods without a valve frame: fail-safe spool position
  failsafe_command_v: 0.0        # spool centred, as a typical servo amplifier on loss of command
  latency_s: 0.0                 # sensor frames this long after SYNC (realtime mode)
  position_noise_m: 0.0          # Gaussian sensor noise, standard deviations
  pressure_noise_pa: 0.0
  force_noise_n: 0.0
  seed: 0
  inject: []                     # faults to inject, KIND:TARGET@TIME[:ARGS] (docs/safety.md)
