# Modbus TCP register map of a BESS converter, read by BOTH drivers/bess_modbus.py (client)
# and sim_devices/bess.py (server): one definition of the wire.
#
# All registers are holding registers (read with function code 3, written with 16), address
# 0-based as on the wire. Values are scaled integers: engineering = raw * scale.
# Multi-register types (int32/uint32) are big-endian words (high word first) unless
# word_order says little.
# Sign: LOAD convention -- p > 0 means the battery charges (draws from the grid), p < 0
# discharges; q > 0 is reactive power drawn (inductive load behaviour).
# access: r (measurement, read-only: a write is refused by the device), rw (command).
name: bess-converter
word_order: big
registers:
  # --- measurements (read-only) ---
  p_kw:               {address: 0,   type: int32,  scale: 0.01,   unit: kW,   access: r,
                       description: measured active power (charging > 0)}
  q_kvar:             {address: 2,   type: int32,  scale: 0.01,   unit: kvar, access: r,
                       description: measured reactive power}
  soc:                {address: 4,   type: uint16, scale: 0.0001, unit: "1",  access: r,
                       description: state of charge (fraction 0..1)}
  p_charge_max_kw:    {address: 5,   type: uint16, scale: 0.1,    unit: kW,   access: r,
                       description: "live charge power limit (0 at soc_max or in fault)"}
  p_discharge_max_kw: {address: 6,   type: uint16, scale: 0.1,    unit: kW,   access: r,
                       description: "live discharge power limit as a magnitude (0 at soc_min)"}
  s_max_kva:          {address: 7,   type: uint16, scale: 0.1,    unit: kVA,  access: r,
                       description: apparent power available now}
  status:             {address: 8,   type: uint16, scale: 1,      unit: "",   access: r,
                       description: status word (see status_values)}
  alarms:             {address: 9,   type: uint16, scale: 1,      unit: "",   access: r,
                       description: alarm bits (see alarm_bits)}
  heartbeat_echo:     {address: 10,  type: uint16, scale: 1,      unit: "",   access: r,
                       description: last heartbeat value the converter received}
  # --- commands (read-write) ---
  p_set_kw:           {address: 100, type: int32,  scale: 0.01,   unit: kW,   access: rw,
                       description: active power set-point (charging > 0)}
  q_set_kvar:         {address: 102, type: int16,  scale: 0.1,    unit: kvar, access: rw,
                       description: reactive power set-point}
  enable:             {address: 103, type: uint16, scale: 1,      unit: "",   access: rw,
                       description: "1 follows the set-points; 0 holds 0 kW"}
  heartbeat:          {address: 104, type: uint16, scale: 1,      unit: "",   access: rw,
                       description: "written with an incrementing value every poll; when it
                         stops changing for heartbeat_timeout_s the converter ramps to 0 kW"}
status_values:
  0: "off"
  1: standby
  2: running
  3: fault
  4: heartbeat_timeout
alarm_bits:
  0: overtemperature
  1: dc_fault
  2: grid_fault
  3: soc_low
  4: soc_high
  5: heartbeat_timeout
