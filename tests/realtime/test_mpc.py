"""The real-time MPC: hand-derived set-points, limits never exceeded, failures reported."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evdispatch.controller.config import SiteConfig
from evdispatch.controller.realtime.estimator import exact_estimate
from evdispatch.controller.realtime.mpc import Mpc, MpcOptions
from evdispatch.controller.realtime.types import (
    BessInput,
    GridEstimate,
    MpcInputs,
    PlanView,
    PlugInput,
    ShortTermForecast,
)
from evdispatch.messages import SolverStats, decode, encode
from evdispatch.physics import loadflow
from evdispatch.physics.network import build_network

T_SLOT = dt.datetime(2016, 6, 16, 10, 0, tzinfo=dt.UTC)
DAY0 = dt.datetime(2016, 6, 16, 0, 0, tzinfo=dt.UTC)


def small_cfg(station_kw: float = 22.0, n_plugs: int = 1) -> SiteConfig:
    """One LV feeder with a load, a battery and a charger behind a nearly lossless cable."""
    plugs = [{"id": f"P{i + 1}", "p_max_kw": 22.0} for i in range(n_plugs)]
    return SiteConfig.model_validate({
        "site": {"id": "t", "timezone": "UTC", "latitude": 46.5, "longitude": 6.5},
        "grid": {"base_kva": 1000,
                 "limits": {"v_min_pu": 0.9, "v_max_pu": 1.1, "gcp_s_max_kva": 1000},
                 "buses": [{"id": "B1", "kv": 0.4, "slack": True}, {"id": "B2", "kv": 0.4}],
                 "lines": [{"id": "L12", "from": "B1", "to": "B2", "r_ohm_per_km": 0.001,
                            "x_ohm_per_km": 0.001, "length_km": 0.01, "ampacity_a": 3000}]},
        "resources": {
            "loads": [{"id": "L", "bus": "B2", "p_peak_kw": 100}],
            "bess": [{"id": "BESS", "bus": "B2", "e_kwh": 100, "s_kva": 100, "soc_min": 0.1,
                      "soc_max": 0.9}],
            "evcs": [{"id": "EV", "bus": "B2", "max_active_plugs": n_plugs,
                      "p_max_kw": station_kw, "plugs": plugs}]},
    })


def estimate_at(net, p_kw, q_kvar, t) -> GridEstimate:
    """The true load flow of these injections, as the estimator would report it."""
    return exact_estimate(net, p_kw, q_kvar, t)


def flat_plan(p_kw: float, n: int = 288) -> PlanView:
    return PlanView(t0=DAY0, dt_s=300.0, p_dp_kw=np.full(n, p_kw))


# ----------------------------------------------------------------------------- scripted


# The battery covers the slot's remaining energy C [kWh] over the H = 240 s left at a steady
# power; with the regularization w_b p^2 H against w_t d^2, d = C - p H, the optimum is
# p = C / (H + w_b / w_t), i.e. the exact-tracking power shrunk by H / (H + w_b / w_t).
H_H = 240.0 / 3600.0
SHRINK = H_H / (H_H + MpcOptions().w_bess_p / MpcOptions().w_track)


@pytest.mark.parametrize(("ev_now_kw", "p_bess_kw", "ev_step0_kw"), [
    # EV already at its limit: slot remainder 3.5 kWh in 240 s = 52.5 kW = 50 + 22 + p_bess
    (22.0, -19.5 * SHRINK, 22.0),
    # EV arriving: it follows the new 22 kW limit only after the 10-s lag, so in the slot it
    # takes 22 kW x 230 s; p_bess = (3.5 kWh x 3600 - 50 x 240 - 22 x 230) / 240 and the first
    # step's GCP power carries only 20/30 of the EV's limit
    (0.0, (3.5 * 3600 - 50 * 240 - 22 * 230) / 240 * SHRINK, 22 * 20 / 30),
])
def test_scripted_case_gives_hand_derived_setpoints(ev_now_kw, p_bess_kw, ev_step0_kw):
    cfg = small_cfg()
    net = build_network(cfg)
    # no terminal-SoC preference: the current slot is then tracked exactly by the battery
    mpc = Mpc(cfg, net, MpcOptions.from_config(cfg, w_terminal=0.0))
    t = T_SLOT + dt.timedelta(seconds=60)  # 60 s into a slot: 8 fine steps of 30 s remain
    p = np.array([0.0, 50.0 + ev_now_kw])  # load 50 kW + the EV's metered power
    est = estimate_at(net, p, np.zeros(2), t)
    dep = t + dt.timedelta(seconds=2400)
    ev = PlugInput(connected=True, p_kw=ev_now_kw, limit_kw=ev_now_kw or None, departure=dep,
                   e_need_kwh=22.0 * 2400 / 3600)  # needs full power until it leaves
    inp = MpcInputs(t=t, plan=flat_plan(60.0), e_slot_kwh=1.5,
                    bess={"BESS": BessInput(soc=0.5)}, plugs={"EV/P1": ev}, grid=est)
    d = mpc.step(inp)
    assert d.ok, d.detail
    assert d.limits_kw == {"EV": {"P1": pytest.approx(22.0, abs=0.05)}}
    p_b, q_b = d.bess["BESS"]
    assert p_b == pytest.approx(p_bess_kw, abs=0.02)
    assert q_b == pytest.approx(0.0, abs=0.05)
    assert d.p_gcp_kw[0] == pytest.approx(50.0 + ev_step0_kw + p_bess_kw, abs=0.05)
    assert d.e_slot_pred_kwh == pytest.approx(5.0, abs=0.01)
    assert d.e_slot_plan_kwh == pytest.approx(5.0)
    assert d.stats.softened == ()
    # after the EV has left (coarse steps from 2640 s on) the battery takes its place
    assert d.p_gcp_kw[-1] == pytest.approx(60.0, abs=0.1)


def test_plan_slot_energy_already_flowed_counts():
    cfg = small_cfg()
    net = build_network(cfg)
    mpc = Mpc(cfg, net, MpcOptions.from_config(cfg, w_terminal=0.0))
    t = T_SLOT + dt.timedelta(seconds=150)
    est = estimate_at(net, np.array([0.0, 40.0]), np.zeros(2), t)
    out = []
    for e_slot in (2.5, 3.0):  # on plan so far / 0.5 kWh ahead of it
        inp = MpcInputs(t=t, plan=flat_plan(60.0), e_slot_kwh=e_slot,
                        bess={"BESS": BessInput(soc=0.5)}, plugs={"EV/P1": None}, grid=est)
        d = mpc.step(inp)
        assert d.ok
        out.append(d.bess["BESS"][0])
    h = 150.0 / 3600.0
    shrink = h / (h + MpcOptions().w_bess_p)
    assert out[0] == pytest.approx(20.0 * shrink, abs=0.02)
    # 0.5 kWh too much so far: 2.0 kWh left for 150 s = 48 kW at the GCP
    assert out[1] == pytest.approx(8.0 * shrink, abs=0.02)


def test_ev_without_forecast_is_served_and_tracking_gives_way():
    cfg = small_cfg()
    net = build_network(cfg)
    mpc = Mpc(cfg, net)
    t = T_SLOT
    est = estimate_at(net, np.array([0.0, 30.0]), np.zeros(2), t)
    # the plan expects 30 kW (no EV); the battery is empty, an unplanned EV must leave soon
    ev = PlugInput(connected=True, p_kw=0.0, departure=t + dt.timedelta(seconds=900),
                   e_ev_kwh=40.0, soc=0.5, soc_target=0.6)  # 4 kWh in 15 min: 16 kW
    inp = MpcInputs(t=t, plan=flat_plan(30.0), e_slot_kwh=0.0,
                    bess={"BESS": BessInput(soc=0.1)}, plugs={"EV/P1": ev}, grid=est)
    d = mpc.step(inp)
    assert d.ok
    assert d.e_ev_pred_kwh["EV/P1"] == pytest.approx(4.0, abs=0.05)
    assert d.limits_kw["EV"]["P1"] > 1.0  # ramping up from 0 (limited variation)
    assert d.bess["BESS"][0] >= -0.01  # an empty battery cannot discharge below soc_min
    assert "tracking" in d.stats.softened


def test_shortage_is_shared_in_proportion_to_the_needs():
    cfg = small_cfg(station_kw=30.0, n_plugs=2)
    net = build_network(cfg)
    mpc = Mpc(cfg, net)
    t = T_SLOT
    est = estimate_at(net, np.array([0.0, 30.0]), np.zeros(2), t)
    dep = t + dt.timedelta(seconds=2400)  # 30 kW x 40 min = 20 kWh for 30 kWh of needs
    plugs = {"EV/P1": PlugInput(connected=True, p_kw=15.0, limit_kw=15.0, departure=dep,
                                e_need_kwh=10.0),
             "EV/P2": PlugInput(connected=True, p_kw=15.0, limit_kw=15.0, departure=dep,
                                e_need_kwh=20.0)}
    inp = MpcInputs(t=t, plan=flat_plan(60.0), e_slot_kwh=0.0,
                    bess={"BESS": BessInput(soc=0.5)}, plugs=plugs, grid=est)
    d = mpc.step(inp)
    assert d.ok
    e1, e2 = d.e_ev_pred_kwh["EV/P1"], d.e_ev_pred_kwh["EV/P2"]
    assert e1 + e2 == pytest.approx(20.0, abs=0.1)
    assert e1 / 10.0 == pytest.approx(e2 / 20.0, abs=0.02)
    assert "ev_service" in d.stats.softened
    assert sum(d.limits_kw["EV"].values()) <= 30.0 + 1e-9


def test_ev_limit_changes_are_smooth():
    cfg = small_cfg()
    net = build_network(cfg)
    t = T_SLOT
    est = estimate_at(net, np.array([0.0, 30.0]), np.zeros(2), t)
    ev = PlugInput(connected=True, p_kw=20.0, limit_kw=20.0, e_need_kwh=15.0,
                   departure=t + dt.timedelta(hours=3))
    inp = MpcInputs(t=t, plan=flat_plan(30.0), e_slot_kwh=0.0,
                    bess={"BESS": BessInput(soc=0.5)}, plugs={"EV/P1": ev}, grid=est)
    smooth = Mpc(cfg, net).step(inp)
    rough = Mpc(cfg, net, MpcOptions.from_config(cfg, w_ev_var=0.0)).step(inp)
    assert smooth.ok and rough.ok
    # with the variation penalty the limit stays closer to the one in force
    assert abs(smooth.limits_kw["EV"]["P1"] - 20.0) <= abs(rough.limits_kw["EV"]["P1"] - 20.0)
    assert abs(smooth.limits_kw["EV"]["P1"] - 20.0) < 6.0


# ----------------------------------------------------------------------------- grid limits


def test_voltage_limit_binds_on_the_ell_network(ell_cfg, ell_net):
    net = ell_net
    t = T_SLOT
    p = np.zeros(net.n_bus)
    p[net.resource_bus["L1-ELLA"]] = 15.0
    est = estimate_at(net, p, np.zeros(net.n_bus), t)
    plugs = {f"EVCS1/CCS{i}": PlugInput(connected=True, p_kw=0.0, e_need_kwh=80.0,
                                        departure=t + dt.timedelta(hours=1)) for i in (1, 2)}
    inp = MpcInputs(t=t, plan=flat_plan(300.0), e_slot_kwh=0.0,
                    bess={"BESS1": BessInput(soc=0.5), "BESS2": BessInput(soc=0.5)},
                    plugs=plugs, grid=est)
    def true_v_b06(dec):
        p2, q2 = p.copy(), np.zeros(net.n_bus)
        p2[net.resource_bus["EVCS1"]] += sum(dec.limits_kw["EVCS1"].values())
        for b, (pb, qb) in dec.bess.items():
            p2[net.resource_bus[b]] += pb
            q2[net.resource_bus[b]] += qb
        return float(np.abs(loadflow.solve(net, p2, q2).v[net.bus_index("B06")]))

    free = Mpc(ell_cfg, net).step(inp)
    assert free.ok
    full = sum(free.limits_kw["EVCS1"].values())
    assert full == pytest.approx(172.5, abs=0.5)  # the station's rating
    # the same case with a v_min 2 per mille above what full EV power gives at the station
    v_min = true_v_b06(free) + 2e-3
    tight = ell_cfg.model_copy(update={"grid": ell_cfg.grid.model_copy(update={
        "limits": ell_cfg.grid.limits.model_copy(update={"v_min_pu": v_min})})})
    d = Mpc(tight, net).step(inp)
    assert d.ok
    assert sum(d.limits_kw["EVCS1"].values()) < full - 10.0
    # the true load flow of the set-points keeps v_min up to the LOPF error (linearized at
    # EVs off, predicting ~150 kW more: a second-order error of a few 1e-4 pu)
    assert true_v_b06(d) >= v_min - 6e-4
    assert true_v_b06(d) > true_v_b06(free) + 1.4e-3


# ----------------------------------------------------------------------------- failures


def _ell_inputs(net, t, plan_kw=100.0):
    p = np.zeros(net.n_bus)
    p[net.resource_bus["L1-ELLA"]] = 15.0
    est = estimate_at(net, p, np.zeros(net.n_bus), t)
    return MpcInputs(t=t, plan=flat_plan(plan_kw), e_slot_kwh=0.0,
                     bess={"BESS1": BessInput(soc=0.5), "BESS2": None},
                     plugs={"EVCS1/CCS1": PlugInput(connected=True, p_kw=0.0, e_need_kwh=20.0)},
                     grid=est)


def test_timeout_is_reported_for_the_fallback(ell_cfg, ell_net):
    mpc = Mpc(ell_cfg, ell_net, MpcOptions.from_config(ell_cfg, time_limit_s=1e-7))
    d = mpc.step(_ell_inputs(ell_net, T_SLOT))
    assert d.status == "timeout" and not d.ok
    assert d.bess == {} and d.limits_kw == {}
    msg = decode(encode(d.to_message(seq=1)), SolverStats)
    assert msg.fallback is True and msg.status.startswith("timeout")


def test_a_grid_limit_no_decision_can_keep_gives_way_least(ell_cfg, ell_net):
    """A v_max below every bus's voltage: the step still solves (no fallback that knows
    nothing of the grid), says it softened the grid, and its set-points lower the true
    load flow's highest voltage as far as the devices can (the EV at its limit, the battery
    charging, absorbing reactive power), which is the optimum of the elastic QP (HiGHS on
    the exported problem)."""
    bad = ell_cfg.model_copy(update={"grid": ell_cfg.grid.model_copy(update={
        "limits": ell_cfg.grid.limits.model_copy(update={"v_max_pu": 0.97})})})
    mpc = Mpc(bad, ell_net, MpcOptions.from_config(bad, time_limit_s=60.0))
    inp = _ell_inputs(ell_net, T_SLOT, plan_kw=0.0)  # the plan asks for no import at all
    d = mpc.step(inp)
    assert d.ok and "grid" in d.stats.softened
    _assert_production_solve_is_highs_optimum(mpc, mpc.last_problem)
    p_b, _ = d.bess["BESS1"]
    assert p_b > 0.0  # against the plan of 0 kW: the limit outweighs tracking
    assert sum(d.limits_kw["EVCS1"].values()) > 10.0

    def overvoltage_pu(bess_kw, bess_kvar, ev_kw):
        """The true load flow's overvoltage summed over the buses."""
        p, q = np.array(inp.grid.p_kw, float), np.array(inp.grid.q_kvar, float)
        p[ell_net.resource_bus["BESS1"]] += bess_kw
        q[ell_net.resource_bus["BESS1"]] += bess_kvar
        p[ell_net.resource_bus["EVCS1"]] += ev_kw
        v = np.abs(loadflow.solve(ell_net, p, q).v)
        return float(np.clip(np.delete(v, ell_net.slack) - 0.97, 0.0, None).sum())

    assert overvoltage_pu(*d.bess["BESS1"], sum(d.limits_kw["EVCS1"].values())) < \
        overvoltage_pu(0.0, 0.0, 0.0) - 0.01
    # a limit the devices can keep is kept without softening (the same inputs, v_max 1.05)
    ok = Mpc(ell_cfg, ell_net).step(inp)
    assert ok.ok and "grid" not in ok.stats.softened


def test_no_plan_and_no_state_are_reported(ell_cfg, ell_net):
    mpc = Mpc(ell_cfg, ell_net)
    inp = _ell_inputs(ell_net, T_SLOT)
    late = MpcInputs(**{**inp.__dict__, "t": DAY0 + dt.timedelta(days=2)})
    assert mpc.step(late).status == "no_plan"
    blind = MpcInputs(**{**inp.__dict__, "grid": None})
    assert mpc.step(blind).status == "no_state"
    ok = mpc.step(inp)
    assert ok.ok and "BESS2" not in ok.bess  # a stale battery gets no set-point


# ----------------------------------------------------------------------------- property


_MPC_CACHE: dict = {}


def _ell_mpc():
    if "mpc" not in _MPC_CACHE:
        from evdispatch.controller.config import load_config
        from evdispatch.paths import CONFIG_DIR

        cfg = load_config(CONFIG_DIR / "ell.yaml")
        # speed is the benchmark's business: a generous time limit on a loaded machine
        _MPC_CACHE["mpc"] = Mpc(cfg, options=MpcOptions.from_config(cfg, time_limit_s=60.0))
    return _MPC_CACHE["mpc"]


bess_state = st.one_of(st.none(), st.builds(
    BessInput, soc=st.floats(0.0, 1.0), p_kw=st.floats(-30, 30), q_kvar=st.floats(-5, 5),
    p_charge_max_kw=st.one_of(st.none(), st.floats(0, 200)),
    p_discharge_max_kw=st.one_of(st.none(), st.floats(0, 200)),
    s_max_kva=st.one_of(st.none(), st.floats(0, 200))))
plug_state = st.one_of(st.none(), st.builds(
    PlugInput, connected=st.booleans(), p_kw=st.floats(0, 150),
    limit_kw=st.one_of(st.none(), st.floats(0, 150)),
    departure=st.one_of(st.none(), st.integers(-600, 20000).map(
        lambda s: T_SLOT + dt.timedelta(seconds=s))),
    e_need_kwh=st.one_of(st.none(), st.floats(0, 80)),
    p_ev_max_kw=st.one_of(st.none(), st.floats(0, 200))))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(bess=st.tuples(bess_state, bess_state), plugs=st.tuples(*[plug_state] * 4),
       plan_kw=st.floats(-100, 400), e_slot=st.floats(-5, 30), offset_s=st.floats(0, 299),
       load_kw=st.floats(0, 25), pv_frac=st.floats(0, 1), trend=st.floats(-20, 20))
def test_setpoints_never_exceed_any_limit(bess, plugs, plan_kw, e_slot, offset_s, load_kw,
                                          pv_frac, trend):
    mpc = _ell_mpc()
    cfg, net = mpc.cfg, mpc.net
    t = T_SLOT + dt.timedelta(seconds=offset_s)
    p = np.zeros(net.n_bus)
    p[net.resource_bus["L1-ELLA"]] += load_kw
    for pv in cfg.resources.pv:
        p[net.resource_bus[pv.id]] -= pv_frac * pv.kwp
    keys = mpc.plug_keys
    est = estimate_at(net, p, np.zeros(net.n_bus), t)
    off = np.array([0.0, 1800.0, 3600.0])
    fp = np.stack([p + trend * (h / 3600.0) * (np.arange(net.n_bus) == 1) for h in off])
    fc = ShortTermForecast(t, off, fp, np.zeros_like(fp))
    inp = MpcInputs(t=t, plan=flat_plan(plan_kw), e_slot_kwh=e_slot,
                    bess=dict(zip(["BESS1", "BESS2"], bess, strict=True)),
                    plugs=dict(zip(keys, plugs, strict=True)), grid=est, forecast=fc)
    d = mpc.step(inp)
    assert d.status in ("ok", "failed")
    if not d.ok:
        assert d.bess == {} and d.limits_kw == {}
        return
    dt0 = d.step_s[0]
    for r, x in zip(cfg.resources.bess, bess, strict=True):
        if x is None:
            assert r.id not in d.bess
            continue
        pb, qb = d.bess[r.id]
        s_max = min(r.s_kva, x.s_max_kva if x.s_max_kva is not None else r.s_kva)
        assert math.hypot(pb, qb) <= s_max + 1e-6
        p_ch = min(s_max, x.p_charge_max_kw if x.p_charge_max_kw is not None else s_max)
        p_dis = min(s_max, x.p_discharge_max_kw if x.p_discharge_max_kw is not None else s_max)
        assert -p_dis - 1e-9 <= pb <= p_ch + 1e-9
        soc_next = x.soc + pb * dt0 / 3600.0 / r.e_kwh
        assert min(r.soc_min, x.soc) - 1e-9 <= soc_next <= max(r.soc_max, x.soc) + 1e-9
    for st_cfg in cfg.resources.evcs:
        lims = d.limits_kw.get(st_cfg.id, {})
        assert sum(lims.values()) <= st_cfg.p_max_kw + 1e-9
        for pl in st_cfg.plugs:
            x = inp.plugs[f"{st_cfg.id}/{pl.id}"]
            if x is None:
                assert pl.id not in lims
                continue
            u = lims[pl.id]
            cap = pl.p_max_kw if x.p_ev_max_kw is None else min(pl.p_max_kw, x.p_ev_max_kw)
            assert 0.0 <= u <= cap + 1e-9
            if not x.connected:
                assert u == 0.0


# ----------------------------------------------------------------------------- sparsity


def _assert_production_solve_is_highs_optimum(mpc, problem):
    """PIQP's last production solve has HiGHS's optimal objective on the exported QP."""
    from benchmarks.mpc import highs_solve

    # the oracle's time is not under test: a loaded machine may need minutes
    _, obj, status = highs_solve(problem, mpc.n_var, time_limit_s=3600.0)
    assert status == "Optimal"
    p_mat, q, *_ = problem
    x = mpc._qp.x_last  # the production solve of that step
    assert x.shape == (mpc.n_var,)
    piqp_obj = 0.5 * x @ (p_mat @ x + p_mat.T @ x - p_mat.diagonal() * x) + q @ x
    assert piqp_obj == pytest.approx(obj, rel=1e-5, abs=1e-5)


def test_the_pattern_stores_no_structural_zero_and_solves_the_whole_problem(ell_cfg, ell_net):
    """The constraint pattern leaves out the entries that are zero whatever the state
    (a branch current against an injection not below the branch), PIQP leaves out the
    columns of plugs without an EV, and the step still solves the whole QP: HiGHS on the
    exported matrices (every entry, stored zeros included) finds the same optimum."""

    mpc = Mpc(ell_cfg, ell_net, MpcOptions.from_config(ell_cfg, time_limit_s=60.0))
    t = T_SLOT  # the start of a slot: every fine step is used
    plugs = {f"EVCS1/CCS{i}": PlugInput(connected=True, p_kw=20.0, e_need_kwh=30.0,
                                        departure=t + dt.timedelta(hours=2)) for i in (1, 2)}
    inp = MpcInputs(t=t, plan=flat_plan(120.0), e_slot_kwh=0.0,
                    bess={"BESS1": BessInput(soc=0.5), "BESS2": BessInput(soc=0.6)},
                    plugs=plugs, grid=_ell_inputs(ell_net, t).grid)
    d = mpc.step(inp)
    assert d.ok
    _, _, a_mat, _, _ = mpc.last_problem
    # the branch-current rows hold only the injections below each branch (B01-B02's the
    # whole site's, a feeder's its own resources'): far fewer than one per resource
    n_ctrl = 2 * len(mpc.bess) + len(mpc.plugs)
    per_step = a_mat.tocsr()[mpc.r_i[0]].nnz
    assert per_step < 0.6 * mpc.r_i.shape[1] * n_ctrl
    # one plug's EV leaves: a new pattern for PIQP, the same optimum as the whole QP's
    inp2 = MpcInputs(**{**inp.__dict__, "plugs": {**plugs, "EVCS1/CCS2": None}})
    d2 = mpc.step(inp2)
    assert d2.ok
    problem = mpc.last_problem
    _assert_production_solve_is_highs_optimum(mpc, problem)


@pytest.mark.parametrize("site", ["ell.yaml", "campus.yaml"])
def test_series_branches_keep_one_current_row_whose_limit_binds_first(site):
    """A branch left out of the current rows carries the very current (per unit) of a kept
    branch (the true load flow at a random operating point) whose ampacity is not larger."""
    from evdispatch.controller.config import load_config
    from evdispatch.controller.realtime.mpc import _limited_rows
    from evdispatch.paths import CONFIG_DIR

    net = build_network(load_config(CONFIG_DIR / site))
    _, kept = _limited_rows(net)
    assert 0 < kept.size < net.n_branch
    rng = np.random.default_rng(1)
    p = np.zeros(net.n_bus)
    for bus in set(net.resource_bus.values()):  # injections where the site has resources
        p[bus] = rng.uniform(-30.0, 60.0)
    lf = loadflow.solve(net, p, 0.2 * p)
    i_pu = lf.i_a / net.i_base_a  # a transformer's amperes are its hv side's
    amp_pu = net.ampacity_a / net.i_base_a
    for b in sorted(set(range(net.n_branch)) - set(kept.tolist())):
        same = np.flatnonzero(np.isclose(i_pu[kept], i_pu[b], rtol=1e-9, atol=1e-12))
        assert same.size, net.branch_ids[b]
        assert min(amp_pu[kept[same]]) <= amp_pu[b]


def test_grid_rows_hold_a_station_column_not_each_plug_and_every_plug_full_solves():
    """On the campus with an EV at every plug, a voltage or current row holds only station
    and battery columns, none of a plug (plug x step would fill the KKT system in as one dense
    block), each station column is its plugs' settled power within the station's rating, and
    the production solve is HiGHS's optimum of the same QP."""
    from evdispatch.controller.config import load_config
    from evdispatch.paths import CONFIG_DIR

    cfg = load_config(CONFIG_DIR / "campus.yaml")
    net = build_network(cfg)
    mpc = Mpc(cfg, net, MpcOptions.from_config(cfg, time_limit_s=60.0))
    t = T_SLOT
    res = cfg.resources
    p = np.zeros(net.n_bus)
    for ld in res.loads:
        p[net.resource_bus[ld.id]] += 0.6 * ld.p_peak_kw
    plugs = {f"{e.id}/{pl.id}": PlugInput(connected=True, p_kw=0.0, e_need_kwh=40.0,
                                          departure=t + dt.timedelta(hours=6))
             for e in res.evcs for pl in e.plugs}
    inp = MpcInputs(t=t, plan=flat_plan(400.0), e_slot_kwh=0.0,
                    bess={b.id: BessInput(soc=0.5) for b in res.bess}, plugs=plugs,
                    grid=estimate_at(net, p, 0.1 * p, t))
    d = mpc.step(inp)
    assert d.ok, d.detail
    problem = mpc.last_problem
    a_mat = problem[2].tocsr()
    allowed = set(np.concatenate([mpc.i_y.ravel(), mpc.i_pb.ravel(), mpc.i_qb.ravel(),
                                  mpc.i_gv.ravel(), mpc.i_gi.ravel()]))
    assert len(mpc.plugs) > 3 * len(mpc.stations)
    for rows in (mpc.r_v, mpc.r_i):
        for k in range(mpc.n_steps):
            row = a_mat[rows[k]]
            assert set(row.indices) <= allowed
            # per step at most one column per station, two per battery and the row's own
            # elastic columns (a voltage row's under- and overvoltage, a current row's one)
            assert max(np.diff(row.indptr)) <= len(mpc.stations) + 2 * len(mpc.bess) + 2
    x = mpc._qp.x_last
    for s, (st_cfg, js) in enumerate(mpc._station_plugs):
        assert np.all(x[mpc.i_y[s]] <= st_cfg.p_max_kw + 1e-6)
        settled = sum(x[mpc.i_u[j]] for j in js)  # every plug's EV settled: pres = 1
        np.testing.assert_allclose(x[mpc.i_y[s]], settled, atol=1e-5)
    _assert_production_solve_is_highs_optimum(mpc, problem)
