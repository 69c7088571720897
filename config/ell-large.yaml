# The ELL site with EVCS1 as large as the paper's Table I and Table IV make it (Gupta et al.,
# Part I): two CCS plugs of 150 kWp active at once and no station limit below their sum.
#
# Why: the paper's uncontrolled MPP of 287.2 kW (Day 1) and 286.3 kW (Day 2) is more than
# config/ell.yaml can draw (EVCS1 172.5 + EVCS2 44 + loads 25 = 241.5 kW at no PV): with its
# loads and EVCS2 at their ratings, EVCS1 must draw at least 287 - 69 = 218 kW, above the
# 172.5 kW that the DESL data set (the paper's laboratory, the same station type) gives as the
# station's maximum. The paper's Table I lists plug ratings only (2 x CCS 150 kWp, CHAdeMO
# 150 kWp, Type 2 43 and 22 kWp; two plugs active at a time) and no station rating, so this
# variant takes the two CCS plugs at their rating: 300 kW. Everything else is config/ell.yaml
# (feeder A: transformer-A 400 kVA, 2 x 4x240 cable of 560 A, about 388 kVA at 0.4 kV).
# docs/validation.md ("The ELL's size against the paper's figures") has Table IV on both.
extends: ell.yaml

resources:
  evcs:
    - {id: EVCS1, bus: B06, max_active_plugs: 2, p_max_kw: 300.0,
       plugs: [{id: CCS1, p_max_kw: 150}, {id: CCS2, p_max_kw: 150}],
       history: desl-level3}
    - {id: EVCS2, bus: B10, max_active_plugs: 2, p_max_kw: 44,
       plugs: [{id: T2-1, p_max_kw: 22, phases: 3}, {id: T2-2, p_max_kw: 22, phases: 3}],
       history: acn-caltech}
