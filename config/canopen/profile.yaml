# The canopen profile (hardware.yaml profile: canopen, or --profile canopen): ehs-rt's devices
# as standard CANopen nodes, each with the object dictionary of its EDS (docs/canopen.md).
# The frame map is built from the EDS files' PDO mappings at load time; `ehs-rt dbc --profile
# canopen` writes the same map as a DBC for cantools and candump.

# The controller's SYNC (CiA 301): COB-ID 0x1005, and 0x1019's counter overflow value: the
# SYNC carries a counter 1..N (N in 2..240), or none (0: a SYNC of DLC 0).
sync:
  cob_id: 0x080
  counter_overflow: 240

# The controller as a CANopen node: its heartbeat (0x700 + node_id) every heartbeat_period_ms,
# watched by each valve amplifier's consumer (0x1016) for valve_consumer_ms: longer than two
# or three of its periods, so that one late heartbeat of a loaded controller is no fault,
# while a killed controller puts the valves fail-safe on their own within it.
controller:
  node_id: 100
  heartbeat_period_ms: 50
  valve_consumer_ms: 150
  # Its status PDO, sent every cycle after the valve set-points: the runtime state, the
  # latched fault's cause code (docs/safety.md; 0: none) and the cycle counter, for the
  # monitor, a PLC and the recording. COB-ID 0x180 + 100: TPDO1 of node 100 in CiA 301's
  # predefined connection set. signals: each one's bits, in frame order (little-endian).
  status:
    cob_id: 0x1E4
    signals: {State: 8, FaultCode: 8, Cycle: 32}

# Every node's producer heartbeat time (0x1017), ms: the controller watches each heartbeat.
heartbeat_period_ms: 100

# How long the bring-up waits: for the boot-ups after NMT reset communication, for each SDO
# answer, for a valve's statusword to show each device state (a slow bus or device: more).
bring_up: {boot_timeout_s: 2.0, sdo_timeout_s: 0.3, dsm_timeout_s: 1.0}

# The nodes: a name, the node ID (1..127) and the EDS (relative to this directory).
# sdo_writes: device settings written at bring-up before the PDOs, each {index, subindex
# (0), value, type (the EDS's if omitted: INTEGER8..32, UNSIGNED8..32)}, e.g. a CiA 408
# valve's device mode 0x6042 = 1: set-points from the bus.
nodes:
  valve1:                                          # CiA 408 valve amplifier, axis 1
    node_id: 1
    eds: valve408.eds
    sdo_writes: [{index: 0x6042, value: 1, type: INTEGER8}]
  valve2:                                          # CiA 408 valve amplifier, axis 2
    node_id: 2
    eds: valve408.eds
    sdo_writes: [{index: 0x6042, value: 1, type: INTEGER8}]
  position1: {node_id: 3, eds: position406.eds}    # CiA 406 linear position sensor, axis 1
  position2: {node_id: 4, eds: position406.eds}    # CiA 406 linear position sensor, axis 2
  pressure1: {node_id: 5, eds: pressure404.eds}    # CiA 404 pressure module: cap, rod of axis 1
  pressure2: {node_id: 6, eds: pressure404.eds}    # CiA 404 pressure module: cap, rod of axis 2
  loadcell:  {node_id: 7, eds: loadcell404.eds}    # CiA 404 load cell between the two rods

# ehs-rt's frames (docs/can.md) as the nodes' PDOs: which PDO of which node, and which mapped
# object carries which of ehs-rt's signals, in SI units: value = raw * scale + offset, within
# [minimum, maximum] (outside: rejected as out of range). A mapped object named by no signal
# is decoded and goes nowhere. `counter`: the index of a mapped UNSIGNED8 object that counts
# frames (most standard devices have none: freshness then comes from the SYNC window).
# `transmission_type` overrides the EDS's PDO communication parameter (sub-index 2).
frames:
  AXIS1_POSITION:
    node: position1
    pdo: tpdo1
    signals:
      # 0x6004 in steps of 0x6005 (1000 nm): 1 um; offset: the rod's zero in sensor units.
      Position: {index: 0x6004, scale: 1.0e-6, offset: 0.0, minimum: -2.0, maximum: 2.0, unit: m}
  AXIS2_POSITION:
    node: position2
    pdo: tpdo1
    signals:
      Position: {index: 0x6004, scale: 1.0e-6, offset: 0.0, minimum: -2.0, maximum: 2.0, unit: m}
  AXIS1_PRESSURE:
    node: pressure1
    pdo: tpdo1
    signals:
      # 0x7130 with 2 decimal digits (0x6132) in bar (0x6131): 0.01 bar = 1000 Pa per digit.
      PressureCap: {index: 0x7130, subindex: 1, scale: 1000.0, minimum: 0.0, maximum: 3.2e7,
                    unit: Pa}
      PressureRod: {index: 0x7130, subindex: 2, scale: 1000.0, minimum: 0.0, maximum: 3.2e7,
                    unit: Pa}
  AXIS2_PRESSURE:
    node: pressure2
    pdo: tpdo1
    signals:
      PressureCap: {index: 0x7130, subindex: 1, scale: 1000.0, minimum: 0.0, maximum: 3.2e7,
                    unit: Pa}
      PressureRod: {index: 0x7130, subindex: 2, scale: 1000.0, minimum: 0.0, maximum: 3.2e7,
                    unit: Pa}
  LOADCELL_FORCE:
    node: loadcell
    pdo: tpdo1
    signals:
      # 0x9130 with 2 decimal digits in N: 0.01 N per digit.
      Force: {index: 0x9130, subindex: 1, scale: 0.01, minimum: -50000.0, maximum: 50000.0,
              unit: N}
  # Each valve's controlword (0x6040) in an RPDO of its own, sent only when the runtime
  # enters its safe state: DISABLED (0x0001), the fail-safe spool, besides the safe
  # set-point (docs/canopen.md, "The safe state"); the EDS's transmission type 255: acted
  # on at reception.
  AXIS1_CONTROLWORD:
    node: valve1
    pdo: rpdo2
    signals:
      Controlword: {index: 0x6040, scale: 1.0, minimum: 0.0, maximum: 65535.0}
  AXIS2_CONTROLWORD:
    node: valve2
    pdo: rpdo2
    signals:
      Controlword: {index: 0x6040, scale: 1.0, minimum: 0.0, maximum: 65535.0}
  AXIS1_VALVE:
    node: valve1
    pdo: rpdo1
    # 255: actuated on reception, in the period it was computed for (docs/canopen.md, "PDO
    # transmission types"); 0..240 would hold it to the next SYNC, one period later.
    transmission_type: 255
    signals:
      # 0x6300 in % of 0x4000: 16384 = 100 % = the valve's rated input, 10 V (plant.yaml
      # valve_limit_v), so 10 V / 16384 per digit; the controller keeps commanding volts.
      Command: {index: 0x6300, subindex: 1, scale: 6.103515625e-4, minimum: -10.0,
                maximum: 10.0, unit: V}
  AXIS2_VALVE:
    node: valve2
    pdo: rpdo1
    transmission_type: 255
    signals:
      Command: {index: 0x6300, subindex: 1, scale: 6.103515625e-4, minimum: -10.0,
                maximum: 10.0, unit: V}
