"""The day-ahead LP's formulation settings (``dayahead.profile`` and each departure from the
paper as a named setting): the config resolves them, errors name their YAML path, and each
setting changes the LP as it says, checked by hand-solved numbers and by the cvxpy peer.

Load convention: positive = consuming/charging, GCP p0 > 0 = import.
"""

from __future__ import annotations

import importlib.util
from dataclasses import replace

import numpy as np
import pytest
import yaml

from evdispatch.controller.config import load_config, parse_config
from evdispatch.controller.dayahead import lp
from evdispatch.controller.dayahead.lp import Alphas, ProblemData, solve_monolithic
from evdispatch.controller.dayahead.plan import lp_formulation
from evdispatch.errors import ConfigError
from evdispatch.paths import CONFIG_DIR
from tests.dayahead.test_problem import _bess, _copper, _ev, _hand_case, _quantities, _station
from tests.support.synth import synthetic_data

ELL = CONFIG_DIR / "ell.yaml"

OURS = {"bess_soc_terminal": "at_least_init", "ev_shortfall_cost": "energy",
        "ev_shortfall_per_plug": False, "ev_cost_over_scenarios": False,
        "scenario_weights": "probability", "bess_q_cost": True}
PAPER = {"bess_soc_terminal": "free", "ev_shortfall_cost": "soc",
         "ev_shortfall_per_plug": True, "ev_cost_over_scenarios": True,
         "scenario_weights": "uniform", "bess_q_cost": False}


def _cfg(**dayahead):
    raw = yaml.safe_load(ELL.read_text())
    raw["dayahead"].update(dayahead)
    return parse_config(raw)


def _problems(**dayahead) -> list[str]:
    with pytest.raises(ConfigError) as info:
        _cfg(**dayahead)
    return info.value.problems


# --------------------------------------------------------------------------------------------
# the config
# --------------------------------------------------------------------------------------------
def test_shipped_site_plans_with_our_defaults():
    cfg = load_config(ELL)
    assert cfg.dayahead.profile == "evdispatch"
    assert cfg.dayahead.formulation.model_dump() == OURS


def test_paper_profile_and_a_setting_that_overrides_it():
    assert _cfg(profile="paper").dayahead.formulation.model_dump() == PAPER
    form = _cfg(profile="paper", bess_soc_terminal="at_least_init").dayahead.formulation
    assert form.model_dump() == {**PAPER, "bess_soc_terminal": "at_least_init"}
    # a setting given with our profile is a single departure from our defaults
    form = _cfg(ev_shortfall_cost="soc").dayahead.formulation
    assert form.model_dump() == {**OURS, "ev_shortfall_cost": "soc"}


@pytest.mark.parametrize("key, value", [("profile", "papers"), ("bess_soc_terminal", "none"),
                                        ("ev_shortfall_cost", "kwh"),
                                        ("scenario_weights", "equal"),
                                        ("ev_shortfall_per_plug", "sometimes")])
def test_bad_setting_names_its_yaml_path(key, value):
    found = _problems(**{key: value})
    assert len(found) == 1, found
    assert found[0].startswith(f"dayahead.{key}:"), found[0]
    assert value in found[0]


def test_lp_formulation_maps_each_setting():
    w = np.array([0.5, 0.3, 0.2])
    alphas, lw, opts = lp_formulation(_cfg().dayahead, w)
    assert alphas == Alphas(disp=1.0, q=0.01, evcs=1.0, bess=0.01, bess_q=0.001)
    assert lw is not None and np.array_equal(lw, w)
    # our defaults are ProblemData's own defaults: a plan without the settings is unchanged
    defaults = ProblemData.__dataclass_fields__
    assert opts == {k: defaults[k].default for k in opts}
    alphas, lw, opts = lp_formulation(_cfg(profile="paper").dayahead, w)
    assert alphas.bess_q == 0.0 and alphas.bess == 0.01
    np.testing.assert_array_equal(lw, np.full(3, 1 / 3))
    assert opts == {"bess_soc_terminal": False, "bess_soc_terminal_ref": None,
                    "ev_shortfall_cost": "soc", "ev_shortfall_per_plug": True,
                    "ev_cost_scale": pytest.approx(1 / 3)}
    _, _, opts = lp_formulation(_cfg(bess_soc_terminal="at_least_reference",
                                     bess_soc_reference=0.4).dayahead, w)
    assert opts["bess_soc_terminal"] is True and opts["bess_soc_terminal_ref"] == 0.4


# --------------------------------------------------------------------------------------------
# each setting changes the LP as intended (hand-solved)
# --------------------------------------------------------------------------------------------
def _one_ev(S: int = 1, **kw) -> ProblemData:
    """T = 2 one-hour slots, the plan fixed at the uncontrolled 5 kW (every kWh charged is a
    kWh of tracking error, alpha_disp = 1); one EV (10 kWh, SoC 0.5 -> 0.9, <= 2 kW) on a
    station of L = 2 plugs; alpha_evcs = 3; S identical scenarios of equal weight.

    Charging p in both slots costs 2p of tracking, 3 * 2p / ((T-1) L) = 3p of power steps
    (0 -> p -> p -> 0) and leaves (0.4 - 0.2p) of SoC short. Ours prices it at
    3 * E / dt = 30 per unit of SoC: 12 - p in total, so p = 2 (cost 10, no shortfall). The
    paper's 3600 / dt = 1 per unit of SoC: 1.2 - 0.6 p + 5p, so p = 0 (cost 1.2)."""
    ev = _ev(0, 2, 2.0, e_kwh=10.0, soc_arrival=0.5, soc_target=0.9)
    return _copper([[5.0, 5.0]] * S, evcs=[_station(p_max_kw=50.0, n_plugs=2)],
                   ev=[[ev]] * S, alphas=Alphas(disp=1.0, q=0.0, evcs=3.0, bess=0.0),
                   p_disp_fixed=np.full(2, 5.0), **kw)


@pytest.mark.parametrize("options, objective, short", [
    ({}, 10.0, 0.0),  # ours: the EV charges fully
    ({"ev_shortfall_cost": "soc"}, 1.2, 0.4),  # the paper's factor: the EV is not charged
    ({"ev_shortfall_cost": "soc", "ev_shortfall_per_plug": True}, 0.6, 0.4),  # / L_i
    ({"ev_shortfall_cost": "soc", "ev_cost_scale": 0.5}, 0.6, 0.4),  # / |Omega|, S = 2
])
def test_ev_shortfall_scalings(options, objective, short):
    data = _one_ev(S=2, **options)
    sol = solve_monolithic(data)
    assert sol.objective == pytest.approx(objective, abs=1e-8)
    for s in range(2):
        assert sol.ev_soc_shortfall(s, 0) == pytest.approx(short, abs=1e-8)
        np.testing.assert_allclose(sol.ev_p_kw(s, 0), np.full(2, 2.0 * (short == 0)),
                                   atol=1e-7)


def test_ev_cost_scale_moves_the_trade_off():
    """Ours, with the EV terms times 1/|Omega| for |Omega| = 20: the shortfall costs
    30/20 = 1.5 per unit of SoC, charging p costs 2p + 3p/20 and saves 0.3p: p = 0."""
    sol = solve_monolithic(_one_ev(S=1, ev_cost_scale=1 / 20))
    assert sol.ev_soc_shortfall(0, 0) == pytest.approx(0.4, abs=1e-8)
    assert sol.objective == pytest.approx(0.4 * 30 / 20, abs=1e-8)


def test_free_terminal_soc_ends_below_the_start():
    """Scenario B wants 4 kW for one hour from a 20 kWh battery at SoC 0.5: with the
    terminal row the energy comes back in slot 1 (SoC 0.5), without it the day ends at 0.3."""
    data = _copper([[12.0, 12.0], [16.0, 12.0]], weights=[0.75, 0.25],
                   bess=[_bess(e_kwh=20.0, s_kva=10.0, soc_init=0.5)])
    held = _quantities(data, solve_monolithic(data), 1)["soc"][0]
    free = replace(data, bess_soc_terminal=False)
    soc = _quantities(free, solve_monolithic(free), 1)["soc"][0]
    assert held[-1] == pytest.approx(0.5, abs=1e-9)
    assert soc[-1] == pytest.approx(0.3, abs=1e-9)


def test_terminal_reference_lets_a_high_start_end_lower():
    """A 20 kWh battery starting at SoC 0.8 that B wants to discharge by 4 kWh: with the
    terminal row at its start it must recharge (ends at 0.8); with a reference of 0.5 it
    ends at 0.6 (the discharge is all it wants); a reference above the start, 0.9, makes it
    charge to 0.9."""
    base = _copper([[12.0, 12.0], [16.0, 12.0]], weights=[0.75, 0.25],
                   bess=[_bess(e_kwh=20.0, s_kva=10.0, soc_init=0.8, soc_max=0.95)])
    ends = {}
    for ref in (None, 0.5, 0.9):
        data = replace(base, bess_soc_terminal_ref=ref)
        ends[ref] = _quantities(data, solve_monolithic(data), 1)["soc"][0][-1]
    assert ends[None] == pytest.approx(0.8, abs=1e-9)
    assert ends[0.5] == pytest.approx(0.6, abs=1e-9)
    assert ends[0.9] == pytest.approx(0.9, abs=1e-9)


def test_terminal_reference_outside_a_fraction_names_its_path():
    found = _problems(bess_soc_reference=1.5)
    assert len(found) == 1 and found[0].startswith("dayahead.bess_soc_reference:"), found


def test_uniform_weights_change_the_hand_case():
    """The hand case of test_problem (weights 0.75 / 0.25, optimum 6.2) with the paper's
    equal weights: both scenarios cost 6 of EV, and with p_disp = [12 + x, 12 + y] the two
    batteries cost 0.05 (|x| + |y| + |x - 4| + |y + 4|) >= 0.4: 6.4 (at any x in [0, 4],
    y in [-4, 0], so the plan is no longer unique)."""
    data = _hand_case()
    sol = solve_monolithic(replace(data, weights=np.array([0.5, 0.5])))
    assert sol.objective == pytest.approx(6.4, abs=1e-8)
    x, y = sol.p_disp_kw - 12.0
    assert -1e-7 <= x <= 4 + 1e-7 and -4 - 1e-7 <= y <= 1e-7


@pytest.mark.skipif(importlib.util.find_spec("cvxpy") is None, reason="cvxpy not installed")
@pytest.mark.parametrize("options", [
    {"ev_shortfall_cost": "soc", "ev_shortfall_per_plug": True, "ev_cost_scale": 0.5,
     "bess_soc_terminal": False},
    {"ev_shortfall_cost": "soc", "ev_shortfall_per_plug": True},
    {"bess_soc_terminal_ref": 0.7},
])
def test_cvxpy_peer_agrees_on_the_paper_scalings(options):
    from tests.support.dayahead_cvxpy import solve_cvxpy

    data = replace(synthetic_data(S=2, T=48, seed=2), **options)
    base = solve_monolithic(synthetic_data(S=2, T=48, seed=2), lazy=False)
    ours = solve_monolithic(data, lazy=False)
    peer = solve_cvxpy(data)
    assert peer["status"] == "optimal"
    assert peer["objective"] == pytest.approx(ours.objective, rel=1e-6)
    assert abs(ours.objective - base.objective) > 1e-3 * abs(base.objective)  # it matters


# --------------------------------------------------------------------------------------------
# on the ELL site: the settings reach the plan
# --------------------------------------------------------------------------------------------
def test_ell_plan_without_terminal_constraint_ends_below_start():
    """Day 1, 2 EV x 2 load x 1 PV scenarios: with our terminal row every battery ends the
    day at or above its starting SoC in every scenario; the paper's free terminal SoC lets at
    least one end lower (the plan is cheaper by the LP's own measure), and the plan keeps
    the scenario probabilities either way."""
    import datetime as dt

    from evdispatch.controller.dayahead.plan import make_plan
    from evdispatch.controller.forecast.scenarios import build_scenarios

    cfg = load_config(ELL)
    scen = build_scenarios(cfg, dt.date(2016, 6, 16), n_ev=2, n_load=2, n_pv=1, rng=7)
    held = make_plan(cfg, scen, method="monolithic")
    free_cfg = _cfg(bess_soc_terminal="free")
    free = make_plan(free_cfg, scen, method="monolithic")
    ends_held = {b: held.soc_bess[b][:, -1] for b in held.soc_bess}
    ends_free = {b: free.soc_bess[b][:, -1] for b in free.soc_bess}
    soc0 = {b.id: b.soc_init for b in cfg.resources.bess}
    for b, end in ends_held.items():
        assert end.min() >= soc0[b] - 1e-6, (b, end)
    lowest = min(float((end - soc0[b]).min()) for b, end in ends_free.items())
    assert lowest < -0.01, ends_free
    assert free.stats["objective"] < held.stats["objective"]
    np.testing.assert_allclose(free.weights, scen.weights)
    assert free.meta["formulation"]["bess_soc_terminal"] == "free"
    assert isinstance(free.problem, lp.ProblemData) and not free.problem.bess_soc_terminal


def test_block_costs_follow_each_setting():
    """The LP's own cost coefficients of one scenario (weight 0.25, 5-min slots): the
    shortfall column (per unit of SoC), a power-step column, a battery q column."""
    from evdispatch.controller.dayahead.lp import build_block

    ev = _ev(0, 4, 20.0, e_kwh=60.0, soc_arrival=0.2, soc_target=0.8)
    data = _copper([[5.0] * 4] * 4, bess=[_bess(e_kwh=50.0, s_kva=20.0)],
                   evcs=[_station(p_max_kw=50.0, n_plugs=5)], ev=[[ev]] * 4, dt_s=300.0,
                   alphas=Alphas(disp=1.0, q=0.01, evcs=2.0, bess=0.01, bess_q=0.001))

    def costs(d):
        blk = build_block(d, 0)
        e, b = blk.layout.ev[0], blk.layout.bess[0]
        return blk.c[e.short][0], blk.c[e.dp][0], blk.c[b.q_plus][0]

    w, dt_h, T, L = 0.25, 300.0 / 3600.0, 4, 5
    short, step, q = costs(data)
    assert short == pytest.approx(w * 2.0 * 60.0 / dt_h)  # ours: the kWh short per slot
    assert step == pytest.approx(w * 2.0 / ((T - 1) * L))
    assert q == pytest.approx(w * 0.001)
    short, _, _ = costs(replace(data, ev_shortfall_cost="soc"))
    assert short == pytest.approx(w * 2.0 * 12.0)  # 3600 / dt = 12 per unit of SoC
    short, _, _ = costs(replace(data, ev_shortfall_cost="soc", ev_shortfall_per_plug=True))
    assert short == pytest.approx(w * 2.0 * 12.0 / L)
    short, step, _ = costs(replace(data, ev_cost_scale=0.25))
    assert short == pytest.approx(w * 2.0 * 60.0 / dt_h / 4)
    assert step == pytest.approx(w * 2.0 / ((T - 1) * L) / 4)
    blk = build_block(replace(data, bess_soc_terminal=False), 0)
    assert blk.col_lo[blk.layout.bess[0].soc][-1] == 0.0  # soc_min, not soc_init 0.5
    assert build_block(data, 0).col_lo[blk.layout.bess[0].soc][-1] == 0.5


def test_paper_ev_weight_over_scenarios_is_a_rescaled_alpha():
    """As written, the paper's EV terms weigh alpha_evcs / |Omega|: alpha 3000 over 25
    scenarios is the LP of alpha 120 without the 1/|Omega| (the ablation's two rows agree)."""
    w = np.full(25, 1 / 25)
    a1, _, o1 = lp_formulation(_cfg(profile="paper", weights={"evcs": 3000.0}).dayahead, w)
    a2, _, o2 = lp_formulation(_cfg(profile="paper", ev_cost_over_scenarios=False,
                                    weights={"evcs": 120.0}).dayahead, w)
    assert a1.evcs * o1["ev_cost_scale"] == pytest.approx(a2.evcs * o2["ev_cost_scale"])
    assert {k: v for k, v in o1.items() if k != "ev_cost_scale"} == {
        k: v for k, v in o2.items() if k != "ev_cost_scale"}
