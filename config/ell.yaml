# The ELL building network at EPFL (Gupta et al., Part I, Sec. IV-A, Fig. 5, Table I).
#
# Resources and their ratings follow the paper's Table I. The exact line and transformer data
# of the ELL network are NOT public: the cables, lengths and transformer parameters below are a
# plausible reconstruction from the paper's description (one 20 kV MV bus feeding three LV
# systems through transformer-A, transformer-B and transformer-BESS), using standard LV cable
# data (NAYY 4x240 / 4x150 / 4x95 Al, 0.6/1 kV) and typical distribution transformers.
#
#   B01 (20 kV, GCP) --TA--   B02 (L1-ELLA) -- B05 -- B06 (EVCS1, level 3)
#                    --TB--   B03 (L2-ELLB) -- B07 (PV1) -- B08 (PV2)
#                                           -- B09 (PV3)
#                                           -- B10 (EVCS2, level 2) -- B11 (BESS2)
#                    --TBESS- B04 -- B12 (BESS1)
#
# Sign convention: load convention everywhere (positive = consumption or charging; the GCP
# power p0 > 0 is an import from the upstream grid).
site: {id: ell, timezone: Europe/Zurich, latitude: 46.518, longitude: 6.565, altitude_m: 400}

grid:
  base_kva: 1000
  f_hz: 50
  limits: {v_min_pu: 0.95, v_max_pu: 1.05, gcp_s_max_kva: 630, gcp_pf_min: 0.0}
  buses:
    - {id: B01, kv: 20.0, slack: true, v_pu: 1.0}
    - {id: B02, kv: 0.4}
    - {id: B03, kv: 0.4}
    - {id: B04, kv: 0.4}
    - {id: B05, kv: 0.4}
    - {id: B06, kv: 0.4}
    - {id: B07, kv: 0.4}
    - {id: B08, kv: 0.4}
    - {id: B09, kv: 0.4}
    - {id: B10, kv: 0.4}
    - {id: B11, kv: 0.4}
    - {id: B12, kv: 0.4}
  transformers:
    - {id: TA, hv: B01, lv: B02, s_kva: 400, vk_pct: 6.0, vkr_pct: 1.1}
    - {id: TB, hv: B01, lv: B03, s_kva: 250, vk_pct: 4.0, vkr_pct: 1.3}
    - {id: TBESS, hv: B01, lv: B04, s_kva: 250, vk_pct: 4.0, vkr_pct: 1.3}
  lines:
    # feeder A: the level-3 station at the end of a 2 x 4x240 cable pair (ampacity doubled)
    - {id: L02-05, from: B02, to: B05, r_ohm_per_km: 0.0625, x_ohm_per_km: 0.04,
       b_us_per_km: 0.0, length_km: 0.06, ampacity_a: 560}
    - {id: L05-06, from: B05, to: B06, r_ohm_per_km: 0.0625, x_ohm_per_km: 0.04,
       b_us_per_km: 0.0, length_km: 0.03, ampacity_a: 560}
    # feeder B: the microgrid
    - {id: L03-07, from: B03, to: B07, r_ohm_per_km: 0.320, x_ohm_per_km: 0.082,
       b_us_per_km: 0.0, length_km: 0.05, ampacity_a: 215}
    - {id: L07-08, from: B07, to: B08, r_ohm_per_km: 0.320, x_ohm_per_km: 0.082,
       b_us_per_km: 0.0, length_km: 0.04, ampacity_a: 215}
    - {id: L03-09, from: B03, to: B09, r_ohm_per_km: 0.320, x_ohm_per_km: 0.082,
       b_us_per_km: 0.0, length_km: 0.06, ampacity_a: 215}
    - {id: L03-10, from: B03, to: B10, r_ohm_per_km: 0.206, x_ohm_per_km: 0.080,
       b_us_per_km: 0.0, length_km: 0.04, ampacity_a: 270}
    - {id: L10-11, from: B10, to: B11, r_ohm_per_km: 0.320, x_ohm_per_km: 0.082,
       b_us_per_km: 0.0, length_km: 0.02, ampacity_a: 215}
    # feeder BESS
    - {id: L04-12, from: B04, to: B12, r_ohm_per_km: 0.125, x_ohm_per_km: 0.080,
       b_us_per_km: 0.0, length_km: 0.03, ampacity_a: 364}

resources:
  loads:
    - {id: L1-ELLA, bus: B02, p_peak_kw: 20, history: "simbench:G1-A"}
    - {id: L2-ELLB, bus: B03, p_peak_kw: 5, history: "simbench:G1-B"}
  pv:
    - {id: PV1, bus: B07, kwp: 13.0, tilt_deg: 20, azimuth_deg: 180}
    - {id: PV2, bus: B08, kwp: 16.0, tilt_deg: 10, azimuth_deg: 150}
    - {id: PV3, bus: B09, kwp: 13.2, tilt_deg: 30, azimuth_deg: 210}
  bess:
    - {id: BESS1, bus: B12, e_kwh: 300, s_kva: 150, soc_min: 0.1, soc_max: 0.9,
       soc_init: 0.5, r_loss_ohm: 0.0}
    - {id: BESS2, bus: B11, e_kwh: 25, s_kva: 25, soc_min: 0.1, soc_max: 0.9,
       soc_init: 0.5, r_loss_ohm: 0.0}
  evcs:
    # Level-3 station: the paper's EVCS1 has five plugs but two parking spots, so two plugs
    # are active at a time; the controllable ones are the two CCS plugs.
    - {id: EVCS1, bus: B06, max_active_plugs: 2, p_max_kw: 172.5,
       plugs: [{id: CCS1, p_max_kw: 150}, {id: CCS2, p_max_kw: 150}],
       history: desl-level3}
    # Level-2 station: two active Type-2 plugs of 22 kW (3 x 32 A; at least 3 x 6 A when on).
    - {id: EVCS2, bus: B10, max_active_plugs: 2, p_max_kw: 44,
       plugs: [{id: T2-1, p_max_kw: 22, phases: 3}, {id: T2-2, p_max_kw: 22, phases: 3}],
       history: acn-caltech}

# How the lab PC reaches the devices (drivers). Addresses are those of a lab set-up; the
# same site on loopback simulators is config/ell-sim.yaml.
devices:
  - {id: BESS1, driver: bess_modbus, host: 192.0.2.21, port: 502, unit: 1,
     registers: registers/bess.yaml, poll_s: 1.0}
  - {id: BESS2, driver: bess_modbus, host: 192.0.2.22, port: 502, unit: 1,
     registers: registers/bess.yaml, poll_s: 1.0}
  - {id: EVCS1, driver: evcs_can, interface: socketcan, channel: can0, dbc: can/evcs.dbc}
  - {id: EVCS2, driver: evcs_can, interface: socketcan, channel: can1, dbc: can/evcs.dbc}
  - {id: PMU-B01, driver: pmu_c37118, host: 192.0.2.31, port: 4712, idcode: 1, bus: B01}
  - {id: PMU-B02, driver: pmu_c37118, host: 192.0.2.32, port: 4712, idcode: 2, bus: B02}
  - {id: PMU-B03, driver: pmu_c37118, host: 192.0.2.33, port: 4712, idcode: 3, bus: B03}
  - {id: PMU-B04, driver: pmu_c37118, host: 192.0.2.34, port: 4712, idcode: 4, bus: B04}

bus: {prefix: ell, zenoh: {mode: peer, listen: ["tcp/0.0.0.0:7447"], multicast: false}}

dayahead:
  scenarios: {ev: 5, load: 5, pv: 3}
  dt_s: 300
  run_at: "22:00"
  solver: highs
  weights: {disp: 1.0, q: 0.01, evcs: 1.0, bess: 0.01, bess_q: 0.001}
  lopf_tol_pu: 1.0e-4
  lopf_max_iter: 10
  lopf_trust_frac: 0.5   # LOPF iterations >= 2: injections within 50 %, 25 %, ... of rating

realtime: {period_s: 30, horizon_s: 3600, stale_after_s: 5, solver: piqp}
