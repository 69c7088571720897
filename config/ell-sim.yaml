# The ELL site (config/ell.yaml) on loopback simulators: every device is a process or task of
# `evdispatch sim` on 127.0.0.1, speaking the real protocol (Modbus TCP, CAN via socketcand,
# IEEE C37.118 over TCP). Only the device addresses and the bus endpoints differ from ell.yaml.
extends: ell.yaml

devices:
  - {id: BESS1, driver: bess_modbus, host: 127.0.0.1, port: 15021, unit: 1,
     registers: registers/bess.yaml, poll_s: 1.0}
  - {id: BESS2, driver: bess_modbus, host: 127.0.0.1, port: 15022, unit: 1,
     registers: registers/bess.yaml, poll_s: 1.0}
  - {id: EVCS1, driver: evcs_can, interface: socketcand, channel: vcan0,
     host: 127.0.0.1, port: 29536, dbc: can/evcs.dbc}
  - {id: EVCS2, driver: evcs_can, interface: socketcand, channel: vcan1,
     host: 127.0.0.1, port: 29536, dbc: can/evcs.dbc}
  - {id: PMU-B01, driver: pmu_c37118, host: 127.0.0.1, port: 4712, idcode: 1, bus: B01}
  - {id: PMU-B02, driver: pmu_c37118, host: 127.0.0.1, port: 4713, idcode: 2, bus: B02}
  - {id: PMU-B03, driver: pmu_c37118, host: 127.0.0.1, port: 4714, idcode: 3, bus: B03}
  - {id: PMU-B04, driver: pmu_c37118, host: 127.0.0.1, port: 4715, idcode: 4, bus: B04}

bus: {prefix: ell, zenoh: {mode: peer, listen: ["tcp/127.0.0.1:17447"], multicast: false}}
