"""The day-ahead plan on the ELL network: LOPF iterations, true load flow, evaluation, CLI."""

from __future__ import annotations

import datetime as dt
import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from evdispatch.controller.cli import main
from evdispatch.controller.config import load_config
from evdispatch.controller.dayahead import linearization as lin_mod
from evdispatch.controller.dayahead import lp
from evdispatch.controller.dayahead import plan as plan_mod
from evdispatch.controller.dayahead.evaluate import (
    BESS_ONLY_NICE,
    BessOnlyCase,
    evaluate,
    tracking_metrics,
    uee_curves,
)
from evdispatch.controller.dayahead.plan import (
    certify_in_trust_region,
    ev_windows,
    make_plan,
    plan_meta,
    trust_radius,
    uncontrolled_ev_kw,
)
from evdispatch.controller.forecast.ev import EvSession
from evdispatch.controller.forecast.scenarios import build_scenarios
from evdispatch.paths import CONFIG_DIR
from evdispatch.physics import loadflow
from evdispatch.physics.network import build_network
from tests.support.synth import synthetic_data

ELL = CONFIG_DIR / "ell.yaml"
DAY = dt.date(2016, 6, 16)


@pytest.fixture(scope="module")
def cfg():
    return load_config(ELL)


@pytest.fixture(scope="module")
def small(cfg):
    """A 1 EV x 2 load x 1 PV day, its plan and its evaluation (monolithic LP)."""
    scen = build_scenarios(cfg, DAY, n_ev=1, n_load=2, n_pv=1, rng=7)
    plan = make_plan(cfg, scen, method="monolithic")
    ev = evaluate(cfg, scen, plan, method="monolithic")
    return scen, plan, ev


def _true_loadflow(cfg, scen, plan):
    """The true load flow of a plan's injections (uncontrolled + BESS + EVCS)."""
    net = build_network(cfg)
    p, q = scen.p_kw.copy(), scen.q_kvar.copy()
    for b in cfg.resources.bess:
        p[:, :, net.resource_bus[b.id]] += plan.p_bess_kw[b.id]
        q[:, :, net.resource_bus[b.id]] += plan.q_bess_kvar[b.id]
    for e in cfg.resources.evcs:
        p[:, :, net.resource_bus[e.id]] += plan.p_evcs_kw[e.id]
    return net, loadflow.solve(net, p, q)


# ------------------------------------------------------------------------- EV on the slots
def _session(arr, dep, **kw):
    base = dict(station_id="EVCS1", plug_id="CCS1", e_kwh=60.0, soc_arrival=0.2,
                soc_target=0.8, p_max_kw=100.0)
    base.update(kw)
    return EvSession(arrival=pd.Timestamp(arr, tz="UTC"), departure=pd.Timestamp(dep, tz="UTC"),
                     **base)


def test_ev_windows_use_connected_fraction_of_slots(cfg):
    times = pd.date_range("2016-06-15 22:00", periods=288, freq="5min", tz="UTC")
    s = _session("2016-06-16 08:02:30", "2016-06-16 08:20:00")
    (w,) = ev_windows(cfg, times, 300.0, {"EVCS1": [s]})
    k = int((pd.Timestamp("2016-06-16 08:00", tz="UTC") - times[0]).total_seconds() // 300)
    assert (w.k0, w.k1) == (k, k + 4)
    np.testing.assert_allclose(w.p_max_kw, [50.0, 100.0, 100.0, 100.0])
    assert w.soc_target == pytest.approx(0.8) and w.station == 0


def test_ev_window_past_the_day_keeps_the_share_of_its_need(cfg):
    times = pd.date_range("2016-06-15 22:00", periods=288, freq="5min", tz="UTC")
    s = _session("2016-06-16 21:00", "2016-06-16 23:00")  # 1 h in the day, 1 h after
    (w,) = ev_windows(cfg, times, 300.0, {"EVCS1": [s]})
    assert w.k1 == 288
    assert w.soc_target == pytest.approx(0.2 + 0.6 * 0.5)
    # a session entirely outside the day is dropped
    assert ev_windows(cfg, times, 300.0, {"EVCS1": [_session("2016-06-17 01:00",
                                                             "2016-06-17 02:00")]}) == []


def test_uncontrolled_charging_energy_and_station_limit():
    evcs = [lp.EvcsParams("EVCS1", 0, 172.5, 2, 2)]
    T, dt_s = 24, 300.0
    w1 = lp.EvWindow(0, "CCS1", 2, 14, np.full(12, 150.0), 60.0, 0.2, 0.8)
    w2 = lp.EvWindow(0, "CCS2", 4, 20, np.full(16, 150.0), 50.0, 0.5, 0.9)
    p, soc = uncontrolled_ev_kw([w1, w2], evcs, T, dt_s)
    assert p.max() <= 172.5 + 1e-9
    assert p[0, 2] == pytest.approx(150.0)  # alone: full power on arrival
    assert p[0, 4] == pytest.approx(172.5)  # both: the station limit is shared
    np.testing.assert_allclose(soc, [0.8, 0.9], atol=1e-12)  # both reach their target
    delivered = p.sum() * dt_s / 3600
    assert delivered == pytest.approx(0.6 * 60 + 0.4 * 50)


# ------------------------------------------------------------------------- metrics
def test_tracking_metrics_by_hand():
    p_gcp = np.array([[10.0, 20.0, 30.0], [14.0, 12.0, 35.0]])
    dp = np.array([12.0, 15.0, 30.0])
    m = tracking_metrics(p_gcp, dp, 1800.0)  # half-hour slots
    # errors: [[-2, 5, 0], [2, -3, 5]] -> max over s: [2, 5, 5], min: [-2, -3, 0]
    assert m["uee_plus_kwh"] == pytest.approx((2 + 5 + 5) * 0.5)
    assert m["uee_minus_kwh"] == pytest.approx((-2 - 3) * 0.5)
    assert m["mae_kw"] == pytest.approx(5.0)
    assert m["mpp_kw"] == pytest.approx(35.0)
    up, dn = uee_curves(p_gcp, dp, 1800.0)
    np.testing.assert_allclose(up, [1.0, 3.5, 6.0])
    np.testing.assert_allclose(dn, [-1.0, -2.5, -2.5])


# ------------------------------------------------------------------------- the plan
def test_plan_shape_and_true_loadflow_consistency(cfg, small):
    scen, plan, _ = small
    S, T = scen.n_scenarios, len(scen.times)
    assert plan.p_disp_kw.shape == (T,) and plan.p_gcp_kw.shape == (S, T)
    assert T == 288
    # the stored GCP power is the true load flow of the stored injections
    _, lf = _true_loadflow(cfg, scen, plan)
    np.testing.assert_allclose(lf.p_gcp_kw, plan.p_gcp_kw, atol=1e-6)
    # SoC integrates the BESS power exactly, inside its window
    for b in cfg.resources.bess:
        soc = b.soc_init + np.cumsum(plan.p_bess_kw[b.id], axis=1) * 300 / 3600 / b.e_kwh
        np.testing.assert_allclose(plan.soc_bess[b.id], soc, atol=1e-9)
        assert plan.soc_bess[b.id].min() >= b.soc_min - 1e-7
        assert plan.soc_bess[b.id].max() <= b.soc_max + 1e-7
        s = np.hypot(plan.p_bess_kw[b.id], plan.q_bess_kvar[b.id])
        assert s.max() <= b.s_kva * (1 + 1e-6)
    # EV powers: no V2G, never above the plug cap, station limit respected
    for e in cfg.resources.evcs:
        assert plan.p_evcs_kw[e.id].min() >= -1e-7
        assert plan.p_evcs_kw[e.id].max() <= e.p_max_kw + 1e-6
    # the LOPF iterations converge (the trust region from the second on, at most the halving
    # schedule), and report every step
    it = plan.iterations
    assert it[0]["iteration"] == 1 and 2 <= len(it) <= cfg.dayahead.lopf_max_iter
    assert it[-1]["v_mismatch_pu"] < cfg.dayahead.lopf_tol_pu
    assert all(r["v_mismatch_pu"] >= cfg.dayahead.lopf_tol_pu for r in it[:-1])
    frac = cfg.dayahead.lopf_trust_frac
    assert it[0]["trust_frac"] is None
    assert all(0 < r["trust_frac"] <= frac / 2**k + 1e-12 for k, r in enumerate(it[1:]))
    assert plan.meta["true_loadflow_violations"] == {"v_below_min": 0, "v_above_max": 0,
                                                    "overloaded": 0, "gcp_over_limit": 0}


def test_trust_radius_follows_the_quadratic_error_model():
    """The next radius: the step just taken times sqrt(target tol / mismatch), at most the cap
    (the halving schedule); idle (None) previous columns count as zero."""
    data = synthetic_data(S=2, T=12, seed=0)
    sol = lp.solve_monolithic(data)
    step = max(float(np.max(np.abs(x[b.inj_col]) / b.inj_rating))
               for b, x in zip(sol.blocks, sol.x, strict=True))
    assert 0 < step <= 1 + 1e-9
    # a mismatch 16x the tolerance: a quarter of the step gives target = 1 (1/16 of it)
    assert trust_radius(sol, None, 16e-4, 1e-4, cap=1.0, target=1.0) == pytest.approx(step / 4)
    assert trust_radius(sol, None, 16e-4, 1e-4, cap=0.01, target=1.0) == 0.01
    # the same columns as before: no step, the cap
    assert trust_radius(sol, sol.x, 16e-4, 1e-4, cap=0.3) == 0.3
    half = [x * 0.5 for x in sol.x]
    assert trust_radius(sol, half, 4e-4, 1e-4, cap=1.0, target=1.0) == pytest.approx(step / 4)


@pytest.mark.slow
def test_decomposed_plan_certifies_only_its_last_iteration(cfg):
    """With the interior-point LP (4 scenarios) the intermediate LOPF iterations stop at the
    interior point and the last one is certified; the plan's stored GCP power is the true
    load flow of the CERTIFIED columns, and the LP objective is the monolithic optimum of the
    last iteration's LP."""
    scen = build_scenarios(cfg, DAY, n_ev=2, n_load=2, n_pv=1, rng=3)
    plan = make_plan(cfg, scen)
    it = plan.iterations
    assert len(it) >= 2
    assert [r["lp_status"] for r in it] == ["Interior"] * (len(it) - 1) + ["Optimal"]
    assert it[-1]["lp_gap_rel"] <= 1e-4 and it[-1]["v_mismatch_pu"] < cfg.dayahead.lopf_tol_pu
    assert all(r["lp_ipm_iterations"] > 0 and r["lp_s"] > 0 for r in it)  # the last one's too
    np.testing.assert_allclose(_true_loadflow(cfg, scen, plan)[1].p_gcp_kw, plan.p_gcp_kw,
                               atol=1e-6)
    ref = lp.solve_monolithic(plan.problem)
    assert plan.stats["objective"] == pytest.approx(ref.objective, rel=1e-4)
    # weights.bess_q > 0: no reactive power circulates between the two batteries (with q
    # free, the LP had them exchange up to ~20 kvar at night)
    q1, q2 = plan.q_bess_kvar["BESS1"], plan.q_bess_kvar["BESS2"]
    assert cfg.dayahead.weights.bess_q > 0
    assert np.all(np.minimum(np.abs(q1), np.abs(q2))[q1 * q2 < 0] < 0.5)


def test_iteration_cap_certifies_the_last_iteration(tmp_path, caplog):
    """Stopped by lopf_max_iter (a tolerance no LOPF reaches), the plan is still certified:
    the last iteration's LP, and the log says where it stopped."""
    path = tmp_path / "cap.yaml"
    path.write_text(f"extends: {ELL}\ndayahead: {{lopf_tol_pu: 1.0e-12, lopf_max_iter: 2}}\n")
    cfg_cap = load_config(path)
    scen = build_scenarios(cfg_cap, DAY, n_ev=2, n_load=2, n_pv=1, rng=3)
    with caplog.at_level("WARNING", logger="evdispatch.controller.dayahead.plan"):
        plan = make_plan(cfg_cap, scen)
    assert [r["lp_status"] for r in plan.iterations] == ["Interior", "Optimal"]
    assert plan.iterations[-1]["lp_gap_rel"] <= 1e-4
    assert "stopped at the cap (2)" in caplog.text


@pytest.mark.slow
def test_predicted_convergence_certifies_before_the_load_flow(cfg, monkeypatch):
    """From the second iteration, when the square law predicts convergence, the interior
    point is certified at once: one load flow per iteration (plus the idle operating
    point's), not two in the last."""
    calls = []
    real = lin_mod._loadflow
    monkeypatch.setattr(lin_mod, "_loadflow",
                        lambda *a, **k: calls.append(a[-1]) or real(*a, **k))
    scen = build_scenarios(cfg, DAY, n_ev=2, n_load=2, n_pv=1, rng=3)
    plan = make_plan(cfg, scen)
    it = plan.iterations
    assert [r["lp_status"] for r in it] == ["Interior"] * (len(it) - 1) + ["Optimal"]
    assert it[-1]["v_mismatch_pu"] < cfg.dayahead.lopf_tol_pu
    assert len(calls) == 1 + len(it)
    np.testing.assert_allclose(_true_loadflow(cfg, scen, plan)[1].p_gcp_kw, plan.p_gcp_kw,
                               atol=1e-6)


@pytest.mark.slow
def test_workers_started_beside_the_interior_point_give_the_same_plan(cfg, monkeypatch):
    """The certified iteration starts its scenario workers before its interior point and the
    certificate uses them: the plan, its objective and its certificate are exactly those of
    workers started after the interior point (PRESTART_POOL off)."""
    scen = build_scenarios(cfg, DAY, n_ev=2, n_load=2, n_pv=1, rng=3)
    events = []
    real_pool, real_ipm = lp.ScenarioPool.__init__, lp.solve.__globals__["ipm"]

    def pool_init(self, *a, **k):
        events.append("pool")
        real_pool(self, *a, **k)

    def ipm(*a, **k):
        events.append("ipm")
        return real_ipm(*a, **k)

    monkeypatch.setattr(lp.ScenarioPool, "__init__", pool_init)
    monkeypatch.setitem(lp.solve.__globals__, "ipm", ipm)
    monkeypatch.setattr(plan_mod, "PRESTART_POOL", False)
    after = make_plan(cfg, scen)
    events_after, events[:] = list(events), []
    monkeypatch.setattr(plan_mod, "PRESTART_POOL", True)
    beside = make_plan(cfg, scen)
    # iteration 1 alone, then the certified one: after = ipm, ipm, pool; beside = ipm, pool, ipm
    assert events_after == ["ipm", "ipm", "pool"]
    assert events == ["ipm", "pool", "ipm"]
    assert [r["lp_status"] for r in beside.iterations] == ["Interior", "Optimal"]
    np.testing.assert_array_equal(beside.p_disp_kw, after.p_disp_kw)
    assert beside.stats["objective"] == after.stats["objective"]
    assert beside.stats["lower_bound"] == after.stats["lower_bound"]
    for b in beside.p_bess_kw:
        np.testing.assert_array_equal(beside.p_bess_kw[b], after.p_bess_kw[b])


@pytest.mark.slow
def test_a_certified_step_that_does_not_converge_is_the_next_operating_point(tmp_path,
                                                                             monkeypatch):
    """Every iteration from the second certified before its load flow, none converging (a
    tolerance no LOPF reaches): each certified point is the next trust-region center, the
    iterations go on to the cap, and the plan is the last certified one, consistent with its
    true load flow."""
    monkeypatch.setattr(plan_mod, "SPECULATE_BELOW", np.inf)
    path = tmp_path / "cap.yaml"
    path.write_text(f"extends: {ELL}\ndayahead: {{lopf_tol_pu: 1.0e-12, lopf_max_iter: 3}}\n")
    cfg_cap = load_config(path)
    scen = build_scenarios(cfg_cap, DAY, n_ev=2, n_load=2, n_pv=1, rng=3)
    plan = make_plan(cfg_cap, scen)
    it = plan.iterations
    assert [r["lp_status"] for r in it] == ["Interior", "Optimal", "Optimal"]
    assert all(r["lp_gap_rel"] <= 1e-4 for r in it[1:])
    # the third LP's box is centred on the second's certified columns: the mismatch falls
    assert it[2]["v_mismatch_pu"] < it[1]["v_mismatch_pu"] < it[0]["v_mismatch_pu"]
    assert it[2]["trust_frac"] < it[1]["trust_frac"]
    np.testing.assert_allclose(_true_loadflow(cfg_cap, scen, plan)[1].p_gcp_kw, plan.p_gcp_kw,
                               atol=1e-6)
    ref = lp.solve_monolithic(plan.problem)
    assert plan.stats["objective"] == pytest.approx(ref.objective, rel=1e-4)


def test_voltage_limits_bind_and_hold_in_the_true_loadflow(tmp_path):
    """Tight voltage limits: the plan must change and the TRUE load flow must stay inside."""
    y = tmp_path / "tight.yaml"
    y.write_text(f"extends: {ELL}\ngrid:\n  limits: {{v_min_pu: 0.995, v_max_pu: 1.006}}\n")
    cfg = load_config(y)
    scen = build_scenarios(cfg, dt.date(2016, 6, 26), n_ev=1, n_load=1, n_pv=1, rng=3)
    plan = make_plan(cfg, scen, method="monolithic")
    # the limits hold in the true load flow exactly (the LP's band is tightened by the LOPF
    # error of the previous iteration), not only in the LOPF
    assert plan.v_max_pu.max() <= 1.006 + 1e-9
    assert plan.v_min_pu.min() >= 0.995 - 1e-9
    assert plan.meta["true_loadflow_violations"]["v_above_max"] == 0
    # without the tight limits the same day goes outside [0.995, 1.006]
    free = make_plan(load_config(ELL), scen, method="monolithic")
    tol = 5 * cfg.dayahead.lopf_tol_pu
    assert free.v_max_pu.max() > 1.006 + tol or free.v_min_pu.min() < 0.995 - tol


@pytest.mark.slow
def test_gcp_limit_binds_and_holds_in_the_true_loadflow(tmp_path):
    """An 80 kVA GCP transformer: the plan's true GCP apparent power stays inside the circle
    in every scenario and slot (without the limit the same day draws more)."""
    y = tmp_path / "cap.yaml"
    y.write_text(f"extends: {ELL}\ngrid:\n  limits: {{gcp_s_max_kva: 80.0}}\n")
    cfg = load_config(y)
    scen = build_scenarios(cfg, DAY, n_ev=2, n_load=1, n_pv=1, rng=5)
    plan = make_plan(cfg, scen, method="monolithic")
    assert np.hypot(plan.p_gcp_kw, plan.q_gcp_kvar).max() <= 80.0 + 1e-9
    assert plan.meta["true_loadflow_violations"]["gcp_over_limit"] == 0
    free = make_plan(load_config(ELL), scen, method="monolithic")
    assert np.hypot(free.p_gcp_kw, free.q_gcp_kvar).max() > 85.0


@pytest.mark.slow
def test_current_limit_binds_and_holds_in_the_true_loadflow(tmp_path):
    """A 150 A cable to the level-3 station: the plan's true current on it stays within its
    ampacity (without the limit the same day draws more)."""
    raw = yaml.safe_load(ELL.read_text())
    lines = [dict(ln, ampacity_a=150.0) if ln["id"] == "L05-06" else ln
             for ln in raw["grid"]["lines"]]
    y = tmp_path / "thin.yaml"
    y.write_text(f"extends: {ELL}\n" + yaml.safe_dump({"grid": {"lines": lines}}))
    cfg = load_config(y)
    scen = build_scenarios(cfg, DAY, n_ev=2, n_load=1, n_pv=1, rng=5)
    plan = make_plan(cfg, scen, method="monolithic")
    net, lf = _true_loadflow(cfg, scen, plan)
    k = list(net.branch_ids).index("L05-06")
    assert lf.i_a[..., k].max() <= 150.0 + 1e-9
    assert plan.meta["true_loadflow_violations"]["overloaded"] == 0
    free = make_plan(load_config(ELL), scen, method="monolithic")
    _, lf_free = _true_loadflow(cfg, scen, free)
    assert lf_free.i_a[..., k].max() > 160.0


def test_evaluation_cases(small):
    scen, plan, ev = small
    tab = ev.table()
    assert list(tab["case"]) == ["no_control", "bess", "bess_evcs"]
    nc, b, be = (tab.iloc[i] for i in range(3))
    # no control: the plan is the weighted scenario mean, so errors go both ways
    np.testing.assert_allclose(ev.cases["no_control"].p_disp_kw,
                               scen.weights @ ev.cases["no_control"].p_gcp_kw)
    assert nc.uee_plus_kwh > 0 > nc.uee_minus_kwh
    # control reduces the uncovered energy and the largest error
    for case in (b, be):
        assert case.uee_plus_kwh < 0.5 * nc.uee_plus_kwh
        assert case.mae_kw < 0.5 * nc.mae_kw
    # uncontrolled EVs reach their targets whenever their stay allows it
    assert ev.cases["no_control"].ev["shortfall_pp"].min() >= 0.0
    # the controlled EV energy: every session's delivered energy matches its SoC change
    for recs in plan.ev:
        for r in recs:
            assert r["soc_departure"] == pytest.approx(r["soc_arrival"] + r["energy_kwh"]
                                                       / r["e_kwh"])
            assert r["soc_departure"] <= 1.0 + 1e-9


def test_ev_figure_draws_each_ev_soc_of_the_most_probable_scenario(small):
    """The EV figure's SoC panel, read back from the drawn lines: per station one line per EV
    of the most probable scenario with control and one without, each from its SoC at arrival
    to its SoC at departure (the evaluation's numbers), rising only (no V2G) and never above
    100 %; the no-control line reaches the target where the evaluation says it does."""
    import matplotlib.pyplot as plt

    from evdispatch.controller.dayahead import figures

    _scen, plan, ev = small
    s = figures.representative_scenario(plan.weights)
    assert plan.weights[s] == plan.weights.max()
    fig = figures.make_ev_figure(ev, plan, plan.tz)
    try:
        axes = [a for a in fig.axes if a.get_ylabel() == "EV SoC [%]"]
        assert len(axes) == len(plan.p_evcs_kw)
        n_drawn = 0
        for ax, st in zip(axes, plan.p_evcs_kw, strict=True):
            lines = [ln for ln in ax.get_lines() if len(ln.get_ydata()) > 1]
            cases = (("bess_evcs", plan.ev[s], "-"),
                     ("no_control", ev.cases["no_control"].extra["ev"][s], "--"))
            for _name, recs, ls in cases:
                mine = [r for r in recs if r["station"] == st]
                drawn = [ln for ln in lines if ln.get_linestyle() == ls]
                assert len(drawn) == len(mine)
                for ln, r in zip(drawn, mine, strict=True):
                    y = np.asarray(ln.get_ydata(), float)
                    assert y.size == r["k1"] - r["k0"] + 1
                    assert y[0] == pytest.approx(100 * r["soc_arrival"])
                    assert y[-1] == pytest.approx(100 * r["soc_departure"], abs=1e-6)
                    assert np.all(np.diff(y) >= -1e-9) and y.max() <= 100 + 1e-6
                n_drawn += len(mine)
        assert n_drawn > 0
    finally:
        plt.close(fig)


@pytest.mark.parametrize("day, n", [(dt.date(2016, 3, 27), 276), (dt.date(2016, 10, 30), 300)])
def test_plan_length_on_dst_days(cfg, day, n):
    scen = build_scenarios(cfg, day, n_ev=1, n_load=1, n_pv=1, rng=1)
    plan = make_plan(cfg, scen, method="monolithic")
    assert plan.n_slots == n and plan.p_disp_kw.shape == (n,)
    local = plan.times.tz_convert(cfg.tz)
    assert local[0].date() == day and local[-1].date() == day
    for b in cfg.resources.bess:  # the terminal SoC holds on a short or long day too
        assert plan.soc_bess[b.id][:, -1].min() >= b.soc_init - 1e-7


# ------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_plan_command_writes_outputs(tmp_path, capsys):
    out = tmp_path / "plan"
    rc = main(["plan", "--config", str(ELL), "--date", "2016-06-26", "--scenarios", "1x2x1",
               "--out", str(out), "--method", "monolithic", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "no_control" in text and "bess_evcs" in text
    plan = pd.read_csv(out / "plan.csv")
    assert list(plan.columns) == ["slot", "start_utc", "start_local", "p_disp_kw"]
    assert len(plan) == 288 and plan.start_local.iloc[0].startswith("2016-06-26T00:00:00")
    evl = pd.read_csv(out / "evaluation.csv")
    assert list(evl.columns) == ["case", "uee_plus_kwh", "uee_minus_kwh", "mae_kw", "mpp_kw",
                                 "soc_shortfall_mean_pp", "soc_shortfall_max_pp"]
    assert list(evl.case) == ["no_control", "bess", "bess_evcs"]
    sc = pd.read_csv(out / "scenarios.csv")
    assert len(sc) == 2 * 288 and {"p_gcp_kw", "soc_BESS1", "p_EVCS1_kw"} <= set(sc.columns)
    info = json.loads((out / "run.json").read_text())
    assert info["scenarios"]["total"] == 2 and info["slots"] == 288
    for name in ("gcp.png", "bess.png", "uee.png", "ev.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plan_command_reports_infeasibility_with_its_family(tmp_path, capsys):
    """Voltages can not be held under 0.97 pu with the slack at 1.0 pu: no plan, exit 1."""
    y = tmp_path / "low-vmax.yaml"
    y.write_text(f"extends: {ELL}\ngrid:\n  limits: {{v_min_pu: 0.9, v_max_pu: 0.97}}\n")
    rc = main(["plan", "--config", str(y), "--date", "2016-06-16", "--scenarios", "1x1x1",
               "--out", str(tmp_path / "x"), "--method", "monolithic", "--quiet",
               "--no-evaluate", "--models", str(CONFIG_DIR / "models")])
    assert rc == 1
    err = capsys.readouterr().err
    assert "no plan for 2016-06-16" in err and "voltage" in err
    assert not (tmp_path / "x" / "plan.csv").exists()


def _charging_all_day(data, interior) -> list:
    """The interior point's blocks with every battery charging at full power in every slot
    (beyond its SoC window: a center no small box can repair)."""
    centers = []
    for blk, x in zip(interior.blocks, interior.x, strict=True):
        c = x.copy()
        for b, bp in enumerate(data.bess):
            c[blk.layout.bess[b].p_plus] = bp.s_kva
        centers.append(c)
    return centers


def test_certification_infeasible_in_the_box_falls_back_to_the_open_lp():
    """When the full LP has no point inside the trust region (here a box of 0.1 % of rating
    around batteries charging at full power all day, beyond their SoC window), the interior
    point's LP is certified without the box: the open LP's certified optimum."""
    data = synthetic_data(S=4, T=24, seed=2)
    interior = lp.solve(data, method="interior", certify=False)
    centers = _charging_all_day(data, interior)
    boxed = replace(data, trust=lp.TrustRegion(centers, 1e-3))
    used, sol = certify_in_trust_region(boxed, interior, method="interior")
    assert used.trust is None and sol.stats.status == "Optimal"
    assert sol.objective == pytest.approx(lp.solve_monolithic(data).objective, rel=1e-4)


def test_lp_infeasible_in_its_box_is_solved_in_a_wider_box_before_the_open_lp():
    """A center that the box cannot repair (batteries charging at full power all day, beyond
    their SoC window) but a box twice or four times as wide can: the LP is solved in the
    narrowest such box, not without one (a bounded step keeps the LOPF error bounded)."""
    data = synthetic_data(S=2, T=24, seed=2)
    interior = lp.solve(data, method="interior", certify=False)
    centers = _charging_all_day(data, interior)
    # BESS1 (150 kVA, 120 kWh of room) must average at most 5 kW net over 24 h: p+ >= (1 - f)
    # s and p- <= f s give a net of (1 - 2 f) s, so f = 0.3 fails and f = 0.6 holds
    boxed = replace(data, trust=lp.TrustRegion(centers, 0.15))
    used, sol = plan_mod.solve_in_trust_region(boxed, method="monolithic")
    assert used.trust is not None and used.trust.frac == pytest.approx(0.6)
    for blk, x, c in zip(sol.blocks, sol.x, centers, strict=True):
        dev = np.abs(x[blk.inj_col] - np.clip(c[blk.inj_col], blk.col_lo[blk.inj_col],
                                              blk.col_hi[blk.inj_col]))
        assert np.all(dev <= 0.6 * blk.inj_rating + 1e-6)
    assert sol.objective >= lp.solve_monolithic(data).objective - 1e-6


# ------------------------------------------------------------------ BESS-only case beside
def _same_case(a, b):
    np.testing.assert_array_equal(a.p_disp_kw, b.p_disp_kw)
    np.testing.assert_array_equal(a.p_gcp_kw, b.p_gcp_kw)
    assert a.metrics == b.metrics
    assert a.plan.meta == b.plan.meta
    assert a.plan.stats["objective"] == b.plan.stats["objective"]
    for k in a.plan.p_bess_kw:
        np.testing.assert_array_equal(a.plan.p_bess_kw[k], b.plan.p_bess_kw[k])
        np.testing.assert_array_equal(a.plan.q_bess_kvar[k], b.plan.q_bess_kvar[k])


def test_bess_only_case_beside_the_plan_equals_the_case_solved_after_it(cfg, small):
    scen, plan, ev = small
    with BessOnlyCase(cfg, scen, plan_meta(cfg, scen), method="monolithic") as beside:
        got = evaluate(cfg, scen, plan, method="monolithic", bess_only=beside)
    _same_case(got.cases["bess"], ev.cases["bess"])
    assert got.table().equals(ev.table())


def test_bess_only_case_whose_worker_fails_is_solved_in_this_process(cfg, small):
    scen, plan, ev = small
    # an unknown method makes the worker's solve raise; the caller's own method is valid
    with BessOnlyCase(cfg, scen, plan_meta(cfg, scen), method="no-such-method") as beside:
        assert beside.result() is None
        got = evaluate(cfg, scen, plan, method="monolithic", bess_only=beside)
    _same_case(got.cases["bess"], ev.cases["bess"])


def _descendants(pid: int) -> list[int]:
    """The processes below ``pid`` (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(), [])
        out.extend(kids)
        todo.extend(kids)
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_bess_only_case_beside_the_plan_runs_below_the_plan_s_priority(cfg, small):
    """The case's worker and every process it starts (its LP's fork server and scenario
    workers) run ``nice`` above the caller's niceness, so the plan wins the cores where the
    two compete; the result is the case's all the same."""
    scen, plan, ev = small
    assert BESS_ONLY_NICE > 0
    base = os.nice(0)
    seen = {}
    with BessOnlyCase(cfg, scen, plan_meta(cfg, scen), method="interior", nice=5) as beside:
        pid = beside._proc.pid
        while not beside._conn.poll(0.005):  # sample until its plan is sent
            for p in [pid, *_descendants(pid)]:
                try:
                    seen[p] = os.getpriority(os.PRIO_PROCESS, p)
                except (ProcessLookupError, PermissionError):
                    pass
        got = beside.result()
    assert seen.pop(pid) == base + 5
    assert len(seen) >= 2, "the case's certificate started no worker processes"
    assert set(seen.values()) == {base + 5}
    assert got is not None
    assert got.stats["objective"] == pytest.approx(ev.cases["bess"].plan.stats["objective"],
                                                   rel=1e-6)
