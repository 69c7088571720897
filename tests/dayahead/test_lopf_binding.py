"""The LOPF iterations where a voltage limit binds: how many, how close, and the plan's
voltages by an independent load flow (pandapower)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from evdispatch.controller.config import load_config
from evdispatch.controller.dayahead.plan import make_plan
from evdispatch.controller.forecast.scenarios import build_scenarios
from evdispatch.paths import CONFIG_DIR
from evdispatch.physics.network import build_network
from tests.support.grid import run_pandapower, to_pandapower

ELL = CONFIG_DIR / "ell.yaml"
V_MIN, V_MAX = 0.995, 1.006


@pytest.fixture(scope="module")
def tight(tmp_path_factory):
    """The ELL with a voltage band that its uncontrolled day leaves, a 1 x 2 x 1 day and its
    plan (monolithic LP)."""
    y = tmp_path_factory.mktemp("tight") / "tight.yaml"
    y.write_text(f"extends: {ELL}\ngrid:\n  limits: {{v_min_pu: {V_MIN}, v_max_pu: {V_MAX}}}\n")
    cfg = load_config(y)
    scen = build_scenarios(cfg, dt.date(2016, 6, 26), n_ev=1, n_load=2, n_pv=1, rng=3)
    return cfg, scen, make_plan(cfg, scen, method="monolithic")


def test_iterations_settle_where_the_voltage_limit_binds(tight):
    """The band binds (the plan's extreme true voltages reach it), and the iterations still
    settle in at most 3 with the mismatch below the tolerance and falling at every step."""
    cfg, _scen, plan = tight
    it = plan.iterations
    tol = cfg.dayahead.lopf_tol_pu
    assert len(it) <= 3
    assert it[-1]["v_mismatch_pu"] < tol
    dv = [r["v_mismatch_pu"] for r in it]
    assert all(b < a for a, b in zip(dv, dv[1:], strict=False))
    # binding: some slot within 10 tolerances of a bound
    gap = np.minimum(plan.v_min_pu - V_MIN, V_MAX - plan.v_max_pu)
    assert gap.min() < 10 * tol


def test_plan_voltages_hold_in_an_independent_load_flow(tight):
    """pandapower on the plan's injections at its slots nearest the band: every bus inside
    the band and the plan's own extreme voltages reproduced."""
    cfg, scen, plan = tight
    net = build_network(cfg)
    gap = np.minimum(plan.v_min_pu - V_MIN, V_MAX - plan.v_max_pu)
    s_t = np.argsort(gap, axis=None)[:4]
    pos = {b: i for i, b in enumerate(net.bus_ids)}
    for s, t in zip(*np.unravel_index(s_t, gap.shape), strict=True):
        p, q = scen.p_kw[s, t].copy(), scen.q_kvar[s, t].copy()
        for b in cfg.resources.bess:
            p[net.resource_bus[b.id]] += plan.p_bess_kw[b.id][s, t]
            q[net.resource_bus[b.id]] += plan.q_bess_kvar[b.id][s, t]
        for e in cfg.resources.evcs:
            p[net.resource_bus[e.id]] += plan.p_evcs_kw[e.id][s, t]
        ids = [b.id for b in cfg.grid.buses]
        vm, _va, _p, _q = run_pandapower(to_pandapower(
            cfg, np.array([p[pos[b]] for b in ids]), np.array([q[pos[b]] for b in ids])))
        real = np.array([not b.slack for b in cfg.grid.buses])
        assert vm[real].min() >= V_MIN - 1e-6 and vm[real].max() <= V_MAX + 1e-6
        assert vm[real].min() == pytest.approx(plan.v_min_pu[s, t], abs=1e-6)
        assert vm[real].max() == pytest.approx(plan.v_max_pu[s, t], abs=1e-6)


def test_bess_only_limits_widen_only_what_uncontrolled_charging_breaks(tmp_path):
    """The BESS-only case's fallback limits: a branch that the uncontrolled injections
    overload gets their worst current plus the room, the others keep their ampacity; a band
    they leave is widened beyond their worst voltage; nothing else changes."""
    from dataclasses import replace

    from evdispatch.controller.dayahead.evaluate import (
        UNCONTROLLED_ROOM,
        UNCONTROLLED_ROOM_PU,
        limits_of_uncontrolled,
    )
    from evdispatch.physics import loadflow

    y = tmp_path / "band.yaml"
    y.write_text(f"extends: {ELL}\ngrid:\n  limits: {{v_min_pu: 0.999}}\n")
    cfg = load_config(y)
    net = build_network(cfg)
    p = np.zeros((1, 2, net.n_bus))
    q = np.zeros_like(p)
    p[0, 1, net.resource_bus[cfg.resources.evcs[0].id]] = 150.0
    lf = loadflow.solve(net, p, q)
    i_max = lf.i_a.reshape(-1, net.n_branch).max(0)
    low = np.where(i_max > 1.0, 0.5 * i_max, net.ampacity_a)  # every loaded branch overloaded
    cfg_w, net_w, what = limits_of_uncontrolled(cfg, replace(net, ampacity_a=low), p, q)
    over = i_max > low
    assert over.any() and len([w for w in what if " A (reaches" in w]) == int(over.sum())
    np.testing.assert_allclose(net_w.ampacity_a[over], i_max[over] * (1 + UNCONTROLLED_ROOM))
    np.testing.assert_array_equal(net_w.ampacity_a[~over], low[~over])
    v_min = lf.v_pu[..., [i for i in net.pq if net.bus_ids[i] in
                          {b.id for b in cfg.grid.buses}]].min()
    assert v_min < 0.999
    assert cfg_w.grid.limits.v_min_pu == pytest.approx(v_min - UNCONTROLLED_ROOM_PU)
    assert cfg_w.grid.limits.v_max_pu == cfg.grid.limits.v_max_pu
    assert cfg_w.grid.limits.gcp_s_max_kva == cfg.grid.limits.gcp_s_max_kva
