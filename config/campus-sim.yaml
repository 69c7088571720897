# The campus site (campus.yaml) on loopback simulators: every device is a task of
# `evdispatch sim` on 127.0.0.1 speaking its real protocol (Modbus TCP, OCPP 1.6J with HTTP
# basic auth, CAN via socketcand, IEEE C37.118). Only the device addresses and the bus
# endpoints differ from campus.yaml; the passwords are a simulator's, never a real charger's.
extends: campus.yaml

devices:
- {id: BESS-OF, driver: bess_modbus, host: 127.0.0.1, port: 15101, unit: 1, registers: registers/bess.yaml,
  poll_s: 1.0}
- {id: BESS-LAB, driver: bess_modbus, host: 127.0.0.1, port: 15102, unit: 1, registers: registers/bess.yaml,
  poll_s: 1.0}
- {id: BESS-SP, driver: bess_modbus, host: 127.0.0.1, port: 15103, unit: 1, registers: registers/bess.yaml,
  poll_s: 1.0}
- {id: BESS-SP2, driver: bess_modbus, host: 127.0.0.1, port: 15104, unit: 1, registers: registers/bess.yaml,
  poll_s: 1.0}
- id: AC01
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19101
  security_profile: 1
  charge_points:
  - id: AC01-CP1
    password: sim-only-ac01-cp1-00
    connectors: {1: AC01-P1}
    phases: 3
    voltage_v: 230
  - id: AC01-CP2
    password: sim-only-ac01-cp2-00
    connectors: {1: AC01-P2}
    phases: 3
    voltage_v: 230
  - id: AC01-CP3
    password: sim-only-ac01-cp3-00
    connectors: {1: AC01-P3}
    phases: 3
    voltage_v: 230
  - id: AC01-CP4
    password: sim-only-ac01-cp4-00
    connectors: {1: AC01-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC02
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19102
  security_profile: 1
  charge_points:
  - id: AC02-CP1
    password: sim-only-ac02-cp1-00
    connectors: {1: AC02-P1}
    phases: 3
    voltage_v: 230
  - id: AC02-CP2
    password: sim-only-ac02-cp2-00
    connectors: {1: AC02-P2}
    phases: 3
    voltage_v: 230
  - id: AC02-CP3
    password: sim-only-ac02-cp3-00
    connectors: {1: AC02-P3}
    phases: 3
    voltage_v: 230
  - id: AC02-CP4
    password: sim-only-ac02-cp4-00
    connectors: {1: AC02-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC03
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19103
  security_profile: 1
  charge_points:
  - id: AC03-CP1
    password: sim-only-ac03-cp1-00
    connectors: {1: AC03-P1}
    phases: 3
    voltage_v: 230
  - id: AC03-CP2
    password: sim-only-ac03-cp2-00
    connectors: {1: AC03-P2}
    phases: 3
    voltage_v: 230
  - id: AC03-CP3
    password: sim-only-ac03-cp3-00
    connectors: {1: AC03-P3}
    phases: 3
    voltage_v: 230
  - id: AC03-CP4
    password: sim-only-ac03-cp4-00
    connectors: {1: AC03-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC04
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19104
  security_profile: 1
  charge_points:
  - id: AC04-CP1
    password: sim-only-ac04-cp1-00
    connectors: {1: AC04-P1}
    phases: 3
    voltage_v: 230
  - id: AC04-CP2
    password: sim-only-ac04-cp2-00
    connectors: {1: AC04-P2}
    phases: 3
    voltage_v: 230
  - id: AC04-CP3
    password: sim-only-ac04-cp3-00
    connectors: {1: AC04-P3}
    phases: 3
    voltage_v: 230
  - id: AC04-CP4
    password: sim-only-ac04-cp4-00
    connectors: {1: AC04-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC05
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19105
  security_profile: 1
  charge_points:
  - id: AC05-CP1
    password: sim-only-ac05-cp1-00
    connectors: {1: AC05-P1}
    phases: 3
    voltage_v: 230
  - id: AC05-CP2
    password: sim-only-ac05-cp2-00
    connectors: {1: AC05-P2}
    phases: 3
    voltage_v: 230
  - id: AC05-CP3
    password: sim-only-ac05-cp3-00
    connectors: {1: AC05-P3}
    phases: 3
    voltage_v: 230
  - id: AC05-CP4
    password: sim-only-ac05-cp4-00
    connectors: {1: AC05-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC06
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19106
  security_profile: 1
  charge_points:
  - id: AC06-CP1
    password: sim-only-ac06-cp1-00
    connectors: {1: AC06-P1}
    phases: 3
    voltage_v: 230
  - id: AC06-CP2
    password: sim-only-ac06-cp2-00
    connectors: {1: AC06-P2}
    phases: 3
    voltage_v: 230
  - id: AC06-CP3
    password: sim-only-ac06-cp3-00
    connectors: {1: AC06-P3}
    phases: 3
    voltage_v: 230
  - id: AC06-CP4
    password: sim-only-ac06-cp4-00
    connectors: {1: AC06-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC07
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19107
  security_profile: 1
  charge_points:
  - id: AC07-CP1
    password: sim-only-ac07-cp1-00
    connectors: {1: AC07-P1}
    phases: 3
    voltage_v: 230
  - id: AC07-CP2
    password: sim-only-ac07-cp2-00
    connectors: {1: AC07-P2}
    phases: 3
    voltage_v: 230
  - id: AC07-CP3
    password: sim-only-ac07-cp3-00
    connectors: {1: AC07-P3}
    phases: 3
    voltage_v: 230
  - id: AC07-CP4
    password: sim-only-ac07-cp4-00
    connectors: {1: AC07-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC08
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19108
  security_profile: 1
  charge_points:
  - id: AC08-CP1
    password: sim-only-ac08-cp1-00
    connectors: {1: AC08-P1}
    phases: 3
    voltage_v: 230
  - id: AC08-CP2
    password: sim-only-ac08-cp2-00
    connectors: {1: AC08-P2}
    phases: 3
    voltage_v: 230
  - id: AC08-CP3
    password: sim-only-ac08-cp3-00
    connectors: {1: AC08-P3}
    phases: 3
    voltage_v: 230
  - id: AC08-CP4
    password: sim-only-ac08-cp4-00
    connectors: {1: AC08-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC09
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19109
  security_profile: 1
  charge_points:
  - id: AC09-CP1
    password: sim-only-ac09-cp1-00
    connectors: {1: AC09-P1}
    phases: 3
    voltage_v: 230
  - id: AC09-CP2
    password: sim-only-ac09-cp2-00
    connectors: {1: AC09-P2}
    phases: 3
    voltage_v: 230
  - id: AC09-CP3
    password: sim-only-ac09-cp3-00
    connectors: {1: AC09-P3}
    phases: 3
    voltage_v: 230
  - id: AC09-CP4
    password: sim-only-ac09-cp4-00
    connectors: {1: AC09-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC10
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19110
  security_profile: 1
  charge_points:
  - id: AC10-CP1
    password: sim-only-ac10-cp1-00
    connectors: {1: AC10-P1}
    phases: 3
    voltage_v: 230
  - id: AC10-CP2
    password: sim-only-ac10-cp2-00
    connectors: {1: AC10-P2}
    phases: 3
    voltage_v: 230
  - id: AC10-CP3
    password: sim-only-ac10-cp3-00
    connectors: {1: AC10-P3}
    phases: 3
    voltage_v: 230
  - id: AC10-CP4
    password: sim-only-ac10-cp4-00
    connectors: {1: AC10-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC11
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19111
  security_profile: 1
  charge_points:
  - id: AC11-CP1
    password: sim-only-ac11-cp1-00
    connectors: {1: AC11-P1}
    phases: 3
    voltage_v: 230
  - id: AC11-CP2
    password: sim-only-ac11-cp2-00
    connectors: {1: AC11-P2}
    phases: 3
    voltage_v: 230
  - id: AC11-CP3
    password: sim-only-ac11-cp3-00
    connectors: {1: AC11-P3}
    phases: 3
    voltage_v: 230
  - id: AC11-CP4
    password: sim-only-ac11-cp4-00
    connectors: {1: AC11-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- id: AC12
  driver: evcs_ocpp16
  host: 127.0.0.1
  port: 19112
  security_profile: 1
  charge_points:
  - id: AC12-CP1
    password: sim-only-ac12-cp1-00
    connectors: {1: AC12-P1}
    phases: 3
    voltage_v: 230
  - id: AC12-CP2
    password: sim-only-ac12-cp2-00
    connectors: {1: AC12-P2}
    phases: 3
    voltage_v: 230
  - id: AC12-CP3
    password: sim-only-ac12-cp3-00
    connectors: {1: AC12-P3}
    phases: 3
    voltage_v: 230
  - id: AC12-CP4
    password: sim-only-ac12-cp4-00
    connectors: {1: AC12-P4}
    phases: 3
    voltage_v: 230
  heartbeat_s: 60
  meter_interval_s: 10
- {id: DC1, driver: evcs_can, interface: socketcand, channel: vcan-dc1, host: 127.0.0.1, port: 29601,
  dbc: can/evcs.dbc}
- {id: DC2, driver: evcs_can, interface: socketcand, channel: vcan-dc2, host: 127.0.0.1, port: 29601,
  dbc: can/evcs.dbc}
- {id: PMU-B00, driver: pmu_c37118, host: 127.0.0.1, port: 4801, idcode: 1, bus: B00}
- {id: PMU-S1, driver: pmu_c37118, host: 127.0.0.1, port: 4802, idcode: 2, bus: S1}
- {id: PMU-S2, driver: pmu_c37118, host: 127.0.0.1, port: 4803, idcode: 3, bus: S2}
- {id: PMU-S3, driver: pmu_c37118, host: 127.0.0.1, port: 4804, idcode: 4, bus: S3}
bus:
  prefix: campus
  zenoh:
    mode: peer
    listen:
    - tcp/127.0.0.1:17448
    multicast: false
