# A campus-size site (illustrative): a 20 kV connection point feeding three 0.4 kV
# substations and five LV feeders (64 buses): a parking garage of AC charging stations, an
# office block, a laboratory with two DC fast chargers and a battery, a residence and a sports
# centre. 12 AC stations of 4 wallboxes (48 OCPP 1.6J charge points of one 11 or 22 kW plug
# each, four on the port of their station's central system) and 2 DC
# stations of 2 CCS plugs (4 plugs, 150 kW, over CAN), 4 batteries, 11 PV plants, 8 loads from
# the SimBench commercial and household profiles.
#
# Every parameter is ILLUSTRATIVE, not a survey of a real campus: standard NAYY 0.6/1 kV cable
# data (4x240: 0.125 + j0.080 ohm/km, 364 A; 4x150: 0.206 + j0.080 ohm/km, 270 A; 4x95:
# 0.320 + j0.082 ohm/km, 215 A) and typical 20/0.4 kV transformers. The garage feeder's cable
# is sized below its stations' combined rating on purpose, so that the current limit binds
# when every EV charges at once. EV histories: the AC stations replay ACN-Caltech sessions (one
# four-month window per group of stations, so that the groups differ), the DC stations the
# DESL level-3 sessions; the models beside this file are fitted by `evdispatch train`.
#
#   B00 (20 kV, GCP) --T1 (1000 kVA)-- S1 --F1: garage, 6 AC stations, PV on the roof
#                                         --F2: offices, PV, BESS-OF
#                    --T2 (630 kVA)--- S2 --F3: laboratory, 2 DC stations, BESS-LAB
#                                         --F4: residence, 3 AC stations, PV
#                    --T3 (630 kVA)--- S3 --F5: sports centre, 3 AC stations, PV, BESS-SP, BESS-SP2
#
# Sign convention: load convention (positive = consumption or charging; GCP import > 0).
site: {id: campus, timezone: Europe/Zurich, latitude: 46.52, longitude: 6.57, altitude_m: 400}
grid:
  base_kva: 1000
  f_hz: 50
  limits: {v_min_pu: 0.95, v_max_pu: 1.05, gcp_s_max_kva: 1600, gcp_pf_min: 0.0}
  buses:
  - {id: B00, kv: 20.0, slack: true, v_pu: 1.0}
  - {id: S1, kv: 0.4}
  - {id: S2, kv: 0.4}
  - {id: S3, kv: 0.4}
  - {id: F1-01, kv: 0.4}
  - {id: F1-02, kv: 0.4}
  - {id: F1-03, kv: 0.4}
  - {id: F1-04, kv: 0.4}
  - {id: F1-05, kv: 0.4}
  - {id: F1-06, kv: 0.4}
  - {id: F1-07, kv: 0.4}
  - {id: F1-08, kv: 0.4}
  - {id: F1-09, kv: 0.4}
  - {id: F1-10, kv: 0.4}
  - {id: F1-11, kv: 0.4}
  - {id: F1-12, kv: 0.4}
  - {id: F2-01, kv: 0.4}
  - {id: F2-02, kv: 0.4}
  - {id: F2-03, kv: 0.4}
  - {id: F2-04, kv: 0.4}
  - {id: F2-05, kv: 0.4}
  - {id: F2-06, kv: 0.4}
  - {id: F2-07, kv: 0.4}
  - {id: F2-08, kv: 0.4}
  - {id: F2-09, kv: 0.4}
  - {id: F2-10, kv: 0.4}
  - {id: F2-11, kv: 0.4}
  - {id: F2-12, kv: 0.4}
  - {id: F3-01, kv: 0.4}
  - {id: F3-02, kv: 0.4}
  - {id: F3-03, kv: 0.4}
  - {id: F3-04, kv: 0.4}
  - {id: F3-05, kv: 0.4}
  - {id: F3-06, kv: 0.4}
  - {id: F3-07, kv: 0.4}
  - {id: F3-08, kv: 0.4}
  - {id: F3-09, kv: 0.4}
  - {id: F3-10, kv: 0.4}
  - {id: F3-11, kv: 0.4}
  - {id: F3-12, kv: 0.4}
  - {id: F4-01, kv: 0.4}
  - {id: F4-02, kv: 0.4}
  - {id: F4-03, kv: 0.4}
  - {id: F4-04, kv: 0.4}
  - {id: F4-05, kv: 0.4}
  - {id: F4-06, kv: 0.4}
  - {id: F4-07, kv: 0.4}
  - {id: F4-08, kv: 0.4}
  - {id: F4-09, kv: 0.4}
  - {id: F4-10, kv: 0.4}
  - {id: F4-11, kv: 0.4}
  - {id: F4-12, kv: 0.4}
  - {id: F5-01, kv: 0.4}
  - {id: F5-02, kv: 0.4}
  - {id: F5-03, kv: 0.4}
  - {id: F5-04, kv: 0.4}
  - {id: F5-05, kv: 0.4}
  - {id: F5-06, kv: 0.4}
  - {id: F5-07, kv: 0.4}
  - {id: F5-08, kv: 0.4}
  - {id: F5-09, kv: 0.4}
  - {id: F5-10, kv: 0.4}
  - {id: F5-11, kv: 0.4}
  - {id: F5-12, kv: 0.4}
  transformers:
  - {id: T1, hv: B00, lv: S1, s_kva: 1000, vk_pct: 6.0, vkr_pct: 1.0}
  - {id: T2, hv: B00, lv: S2, s_kva: 630, vk_pct: 6.0, vkr_pct: 1.1}
  - {id: T3, hv: B00, lv: S3, s_kva: 630, vk_pct: 6.0, vkr_pct: 1.1}
  lines:
  - {id: LF1-01, from: S1, to: F1-01, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-02, from: F1-01, to: F1-02, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-03, from: F1-02, to: F1-03, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-04, from: F1-03, to: F1-04, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-05, from: F1-04, to: F1-05, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-06, from: F1-05, to: F1-06, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-07, from: F1-06, to: F1-07, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-08, from: F1-07, to: F1-08, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-09, from: F1-08, to: F1-09, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-10, from: F1-09, to: F1-10, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-11, from: F1-10, to: F1-11, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF1-12, from: F1-11, to: F1-12, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.025,
    ampacity_a: 364}
  - {id: LF2-01, from: S1, to: F2-01, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 364}
  - {id: LF2-02, from: F2-01, to: F2-02, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 364}
  - {id: LF2-03, from: F2-02, to: F2-03, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 364}
  - {id: LF2-04, from: F2-03, to: F2-04, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 270}
  - {id: LF2-05, from: F2-04, to: F2-05, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 270}
  - {id: LF2-06, from: F2-05, to: F2-06, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 270}
  - {id: LF2-07, from: F2-04, to: F2-07, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 270}
  - {id: LF2-08, from: F2-07, to: F2-08, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 270}
  - {id: LF2-09, from: F2-08, to: F2-09, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 270}
  - {id: LF2-10, from: F2-09, to: F2-10, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 270}
  - {id: LF2-11, from: F2-10, to: F2-11, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 270}
  - {id: LF2-12, from: F2-11, to: F2-12, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.035,
    ampacity_a: 270}
  - {id: LF3-01, from: S2, to: F3-01, r_ohm_per_km: 0.0625, x_ohm_per_km: 0.04, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 728}
  - {id: LF3-02, from: F3-01, to: F3-02, r_ohm_per_km: 0.0625, x_ohm_per_km: 0.04, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 728}
  - {id: LF3-03, from: F3-02, to: F3-03, r_ohm_per_km: 0.0625, x_ohm_per_km: 0.04, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 728}
  - {id: LF3-04, from: F3-03, to: F3-04, r_ohm_per_km: 0.0625, x_ohm_per_km: 0.04, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 728}
  - {id: LF3-05, from: F3-04, to: F3-05, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 364}
  - {id: LF3-06, from: F3-05, to: F3-06, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 364}
  - {id: LF3-07, from: F3-06, to: F3-07, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 364}
  - {id: LF3-08, from: F3-07, to: F3-08, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 364}
  - {id: LF3-09, from: F3-08, to: F3-09, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 364}
  - {id: LF3-10, from: F3-09, to: F3-10, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 364}
  - {id: LF3-11, from: F3-10, to: F3-11, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 364}
  - {id: LF3-12, from: F3-11, to: F3-12, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 364}
  - {id: LF4-01, from: S2, to: F4-01, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 270}
  - {id: LF4-02, from: F4-01, to: F4-02, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 270}
  - {id: LF4-03, from: F4-02, to: F4-03, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 270}
  - {id: LF4-04, from: F4-03, to: F4-04, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 270}
  - {id: LF4-05, from: F4-04, to: F4-05, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 270}
  - {id: LF4-06, from: F4-05, to: F4-06, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 270}
  - {id: LF4-07, from: F4-04, to: F4-07, r_ohm_per_km: 0.32, x_ohm_per_km: 0.082, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 215}
  - {id: LF4-08, from: F4-07, to: F4-08, r_ohm_per_km: 0.32, x_ohm_per_km: 0.082, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 215}
  - {id: LF4-09, from: F4-08, to: F4-09, r_ohm_per_km: 0.32, x_ohm_per_km: 0.082, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 215}
  - {id: LF4-10, from: F4-09, to: F4-10, r_ohm_per_km: 0.32, x_ohm_per_km: 0.082, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 215}
  - {id: LF4-11, from: F4-10, to: F4-11, r_ohm_per_km: 0.32, x_ohm_per_km: 0.082, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 215}
  - {id: LF4-12, from: F4-11, to: F4-12, r_ohm_per_km: 0.32, x_ohm_per_km: 0.082, b_us_per_km: 0.0, length_km: 0.03,
    ampacity_a: 215}
  - {id: LF5-01, from: S3, to: F5-01, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 364}
  - {id: LF5-02, from: F5-01, to: F5-02, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 364}
  - {id: LF5-03, from: F5-02, to: F5-03, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 364}
  - {id: LF5-04, from: F5-03, to: F5-04, r_ohm_per_km: 0.125, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 364}
  - {id: LF5-05, from: F5-04, to: F5-05, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 270}
  - {id: LF5-06, from: F5-05, to: F5-06, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 270}
  - {id: LF5-07, from: F5-06, to: F5-07, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 270}
  - {id: LF5-08, from: F5-07, to: F5-08, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 270}
  - {id: LF5-09, from: F5-08, to: F5-09, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 270}
  - {id: LF5-10, from: F5-09, to: F5-10, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 270}
  - {id: LF5-11, from: F5-10, to: F5-11, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 270}
  - {id: LF5-12, from: F5-11, to: F5-12, r_ohm_per_km: 0.206, x_ohm_per_km: 0.08, b_us_per_km: 0.0, length_km: 0.04,
    ampacity_a: 270}
resources:
  loads:
  - {id: LD-GAR, bus: F1-01, p_peak_kw: 25, history: 'simbench:G3-A'}
  - {id: LD-OF1, bus: F2-03, p_peak_kw: 90, history: 'simbench:G1-A'}
  - {id: LD-OF2, bus: F2-09, p_peak_kw: 60, history: 'simbench:G1-B'}
  - {id: LD-LAB, bus: F3-02, p_peak_kw: 110, history: 'simbench:G1-C'}
  - {id: LD-RES1, bus: F4-05, p_peak_kw: 45, history: 'simbench:H0-A'}
  - {id: LD-RES2, bus: F4-11, p_peak_kw: 40, history: 'simbench:H0-A'}
  - {id: LD-SPO, bus: F5-03, p_peak_kw: 70, history: 'simbench:G0-A'}
  - {id: LD-CAF, bus: F5-08, p_peak_kw: 35, history: 'simbench:G0-A'}
  pv:
  - {id: PV-GAR1, bus: F1-06, kwp: 60.0, tilt_deg: 10, azimuth_deg: 180}
  - {id: PV-GAR2, bus: F1-12, kwp: 60.0, tilt_deg: 10, azimuth_deg: 180}
  - {id: PV-OF1, bus: F2-05, kwp: 40.0, tilt_deg: 20, azimuth_deg: 160}
  - {id: PV-OF2, bus: F2-12, kwp: 30.0, tilt_deg: 20, azimuth_deg: 200}
  - {id: PV-LAB, bus: F3-10, kwp: 50.0, tilt_deg: 25, azimuth_deg: 180}
  - {id: PV-RES1, bus: F4-03, kwp: 20.0, tilt_deg: 30, azimuth_deg: 135}
  - {id: PV-RES2, bus: F4-08, kwp: 20.0, tilt_deg: 30, azimuth_deg: 225}
  - {id: PV-RES3, bus: F4-12, kwp: 15.0, tilt_deg: 30, azimuth_deg: 180}
  - {id: PV-SP1, bus: F5-06, kwp: 45.0, tilt_deg: 15, azimuth_deg: 170}
  - {id: PV-SP2, bus: F5-10, kwp: 45.0, tilt_deg: 15, azimuth_deg: 190}
  - {id: PV-SP3, bus: F5-12, kwp: 25.0, tilt_deg: 35, azimuth_deg: 180}
  bess:
  - {id: BESS-OF, bus: F2-08, e_kwh: 100, s_kva: 50, soc_min: 0.1, soc_max: 0.9, soc_init: 0.5, r_loss_ohm: 0.0}
  - {id: BESS-LAB, bus: F3-06, e_kwh: 300, s_kva: 150, soc_min: 0.1, soc_max: 0.9, soc_init: 0.5, r_loss_ohm: 0.0}
  - {id: BESS-SP, bus: F5-11, e_kwh: 200, s_kva: 100, soc_min: 0.1, soc_max: 0.9, soc_init: 0.5, r_loss_ohm: 0.0}
  - {id: BESS-SP2, bus: F5-05, e_kwh: 100, s_kva: 50, soc_min: 0.1, soc_max: 0.9, soc_init: 0.5, r_loss_ohm: 0.0}
  evcs:
  - id: AC01
    bus: F1-02
    max_active_plugs: 4
    p_max_kw: 44
    plugs:
    - {id: AC01-P1, p_max_kw: 11, phases: 3}
    - {id: AC01-P2, p_max_kw: 11, phases: 3}
    - {id: AC01-P3, p_max_kw: 11, phases: 3}
    - {id: AC01-P4, p_max_kw: 11, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2019-05-01_2019-08-31
  - id: AC02
    bus: F1-04
    max_active_plugs: 4
    p_max_kw: 44
    plugs:
    - {id: AC02-P1, p_max_kw: 11, phases: 3}
    - {id: AC02-P2, p_max_kw: 11, phases: 3}
    - {id: AC02-P3, p_max_kw: 11, phases: 3}
    - {id: AC02-P4, p_max_kw: 11, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2019-09-01_2019-12-31
  - id: AC03
    bus: F1-06
    max_active_plugs: 4
    p_max_kw: 66
    plugs:
    - {id: AC03-P1, p_max_kw: 22, phases: 3}
    - {id: AC03-P2, p_max_kw: 22, phases: 3}
    - {id: AC03-P3, p_max_kw: 22, phases: 3}
    - {id: AC03-P4, p_max_kw: 22, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2020-02-01_2020-05-31
  - id: AC04
    bus: F1-08
    max_active_plugs: 4
    p_max_kw: 44
    plugs:
    - {id: AC04-P1, p_max_kw: 11, phases: 3}
    - {id: AC04-P2, p_max_kw: 11, phases: 3}
    - {id: AC04-P3, p_max_kw: 11, phases: 3}
    - {id: AC04-P4, p_max_kw: 11, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2019-05-01_2019-08-31
  - id: AC05
    bus: F1-10
    max_active_plugs: 4
    p_max_kw: 44
    plugs:
    - {id: AC05-P1, p_max_kw: 11, phases: 3}
    - {id: AC05-P2, p_max_kw: 11, phases: 3}
    - {id: AC05-P3, p_max_kw: 11, phases: 3}
    - {id: AC05-P4, p_max_kw: 11, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2019-09-01_2019-12-31
  - id: AC06
    bus: F1-12
    max_active_plugs: 4
    p_max_kw: 66
    plugs:
    - {id: AC06-P1, p_max_kw: 22, phases: 3}
    - {id: AC06-P2, p_max_kw: 22, phases: 3}
    - {id: AC06-P3, p_max_kw: 22, phases: 3}
    - {id: AC06-P4, p_max_kw: 22, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2020-02-01_2020-05-31
  - id: AC07
    bus: F4-06
    max_active_plugs: 4
    p_max_kw: 44
    plugs:
    - {id: AC07-P1, p_max_kw: 11, phases: 3}
    - {id: AC07-P2, p_max_kw: 11, phases: 3}
    - {id: AC07-P3, p_max_kw: 11, phases: 3}
    - {id: AC07-P4, p_max_kw: 11, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2019-05-01_2019-08-31
  - id: AC08
    bus: F4-09
    max_active_plugs: 4
    p_max_kw: 44
    plugs:
    - {id: AC08-P1, p_max_kw: 11, phases: 3}
    - {id: AC08-P2, p_max_kw: 11, phases: 3}
    - {id: AC08-P3, p_max_kw: 11, phases: 3}
    - {id: AC08-P4, p_max_kw: 11, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2019-09-01_2019-12-31
  - id: AC09
    bus: F4-12
    max_active_plugs: 4
    p_max_kw: 66
    plugs:
    - {id: AC09-P1, p_max_kw: 22, phases: 3}
    - {id: AC09-P2, p_max_kw: 22, phases: 3}
    - {id: AC09-P3, p_max_kw: 22, phases: 3}
    - {id: AC09-P4, p_max_kw: 22, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2020-02-01_2020-05-31
  - id: AC10
    bus: F5-07
    max_active_plugs: 4
    p_max_kw: 44
    plugs:
    - {id: AC10-P1, p_max_kw: 11, phases: 3}
    - {id: AC10-P2, p_max_kw: 11, phases: 3}
    - {id: AC10-P3, p_max_kw: 11, phases: 3}
    - {id: AC10-P4, p_max_kw: 11, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2019-05-01_2019-08-31
  - id: AC11
    bus: F5-09
    max_active_plugs: 4
    p_max_kw: 44
    plugs:
    - {id: AC11-P1, p_max_kw: 11, phases: 3}
    - {id: AC11-P2, p_max_kw: 11, phases: 3}
    - {id: AC11-P3, p_max_kw: 11, phases: 3}
    - {id: AC11-P4, p_max_kw: 11, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2019-09-01_2019-12-31
  - id: AC12
    bus: F5-12
    max_active_plugs: 4
    p_max_kw: 66
    plugs:
    - {id: AC12-P1, p_max_kw: 22, phases: 3}
    - {id: AC12-P2, p_max_kw: 22, phases: 3}
    - {id: AC12-P3, p_max_kw: 22, phases: 3}
    - {id: AC12-P4, p_max_kw: 22, phases: 3}
    history:
      format: acn
      path: data:acn-caltech-sessions
      windows:
      - 2020-02-01_2020-05-31
  - id: DC1
    bus: F3-08
    max_active_plugs: 2
    p_max_kw: 172.5
    plugs:
    - {id: DC1-CCS1, p_max_kw: 150}
    - {id: DC1-CCS2, p_max_kw: 150}
    history: desl-level3
  - id: DC2
    bus: F3-12
    max_active_plugs: 2
    p_max_kw: 172.5
    plugs:
    - {id: DC2-CCS1, p_max_kw: 150}
    - {id: DC2-CCS2, p_max_kw: 150}
    history: desl-level3
devices:
- {id: BESS-OF, driver: bess_modbus, host: 192.0.2.41, port: 502, unit: 1, registers: registers/bess.yaml,
  poll_s: 1.0}
- {id: BESS-LAB, driver: bess_modbus, host: 192.0.2.42, port: 502, unit: 1, registers: registers/bess.yaml,
  poll_s: 1.0}
- {id: BESS-SP, driver: bess_modbus, host: 192.0.2.43, port: 502, unit: 1, registers: registers/bess.yaml,
  poll_s: 1.0}
- {id: BESS-SP2, driver: bess_modbus, host: 192.0.2.44, port: 502, unit: 1, registers: registers/bess.yaml,
  poll_s: 1.0}
- id: AC01
  driver: evcs_ocpp16
  host: 0.0.0.0
  port: 9001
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
  host: 0.0.0.0
  port: 9002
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
  host: 0.0.0.0
  port: 9003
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
  host: 0.0.0.0
  port: 9004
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
  host: 0.0.0.0
  port: 9005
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
  host: 0.0.0.0
  port: 9006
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
  host: 0.0.0.0
  port: 9007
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
  host: 0.0.0.0
  port: 9008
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
  host: 0.0.0.0
  port: 9009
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
  host: 0.0.0.0
  port: 9010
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
  host: 0.0.0.0
  port: 9011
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
  host: 0.0.0.0
  port: 9012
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
- {id: DC1, driver: evcs_can, interface: socketcan, channel: can0, dbc: can/evcs.dbc}
- {id: DC2, driver: evcs_can, interface: socketcan, channel: can1, dbc: can/evcs.dbc}
- {id: PMU-B00, driver: pmu_c37118, host: 192.0.2.61, port: 4712, idcode: 1, bus: B00}
- {id: PMU-S1, driver: pmu_c37118, host: 192.0.2.62, port: 4712, idcode: 2, bus: S1}
- {id: PMU-S2, driver: pmu_c37118, host: 192.0.2.63, port: 4712, idcode: 3, bus: S2}
- {id: PMU-S3, driver: pmu_c37118, host: 192.0.2.64, port: 4712, idcode: 4, bus: S3}
bus:
  prefix: campus
  zenoh:
    mode: peer
    listen:
    - tcp/0.0.0.0:7448
    multicast: false
dayahead:
  scenarios: {ev: 5, load: 5, pv: 3}
  dt_s: 300
  run_at: '22:00'
  solver: highs
  weights: {disp: 1.0, q: 0.01, evcs: 1.0, bess: 0.01, bess_q: 0.001}
  lopf_tol_pu: 0.0001
  lopf_max_iter: 10
  lopf_trust_frac: 0.5
realtime: {period_s: 30, horizon_s: 3600, stale_after_s: 5, solver: piqp}
