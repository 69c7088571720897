"""The LOPF iterations where a voltage limit binds: how many, how close, and the plan's
voltages by an independent load flow (pandapower)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from evdispatch.controller.config import load_config
from evdispatch.controller.dayahead.plan import make_plan
from evdispatch.controller.forecast.scenarios import build_scenarios
from evdispatch.controller.grid.network import build_network
from evdispatch.controller.paths import CONFIG_DIR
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
