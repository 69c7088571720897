# The ELL site on loopback simulators (ell-sim.yaml) with EVCS2 reached over OCPP 1.6J instead
# of CAN: its two Type 2 plugs are the connectors 1 and 2 of one charge point that connects to
# the driver at ws://127.0.0.1:19000/EVCS2-CP1 with HTTP basic auth (security profile 1; the
# password is a simulator's, never a real charger's).
extends: ell-sim.yaml

devices:
  - {id: BESS1, driver: bess_modbus, host: 127.0.0.1, port: 15021, unit: 1,
     registers: registers/bess.yaml, poll_s: 1.0}
  - {id: BESS2, driver: bess_modbus, host: 127.0.0.1, port: 15022, unit: 1,
     registers: registers/bess.yaml, poll_s: 1.0}
  - {id: EVCS1, driver: evcs_can, interface: socketcand, channel: vcan0,
     host: 127.0.0.1, port: 29536, dbc: can/evcs.dbc}
  - id: EVCS2
    driver: evcs_ocpp16
    host: 127.0.0.1
    port: 19000
    security_profile: 1
    charge_points:
      - {id: EVCS2-CP1, password: sim-only-0123456789, connectors: {1: T2-1, 2: T2-2},
         phases: 3, voltage_v: 230}
    heartbeat_s: 60
    meter_interval_s: 5
  - {id: PMU-B01, driver: pmu_c37118, host: 127.0.0.1, port: 4712, idcode: 1, bus: B01}
  - {id: PMU-B02, driver: pmu_c37118, host: 127.0.0.1, port: 4713, idcode: 2, bus: B02}
  - {id: PMU-B03, driver: pmu_c37118, host: 127.0.0.1, port: 4714, idcode: 3, bus: B03}
  - {id: PMU-B04, driver: pmu_c37118, host: 127.0.0.1, port: 4715, idcode: 4, bus: B04}
