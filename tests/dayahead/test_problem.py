"""Semantics of the day-ahead scenario LP (controller/dayahead/lp/, paper Sec. III-B).

Small instances only. Every result is checked by formulas written here (SoC integration,
grid quantities from the LOPF coefficients, the objective), not by the LP's own rows; the
cvxpy model in tests/support/dayahead_cvxpy.py is an independent second formulation.
Load convention: positive = consuming/charging, GCP p0 > 0 = import.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import replace

import numpy as np
import pytest

from evdispatch.controller.dayahead.lp import (
    Alphas,
    BessParams,
    EvcsParams,
    EvWindow,
    GridModel,
    ProblemData,
    TrustRegion,
    build_block,
    q_max_in_polygon,
    solve,
    solve_monolithic,
)
from evdispatch.controller.dayahead.lp.block import _polygon
from evdispatch.errors import SolverError
from tests.support.synth import synthetic_data

TOL = 1e-6  # [kW, kvar, pu, A] feasibility tolerance of a returned point (HiGHS: 1e-7)
SOC_TOL = 1e-7  # [-] SoC bounds: HiGHS' primal tolerance on the SoC columns


# --------------------------------------------------------------------------------------------
# instance builders
# --------------------------------------------------------------------------------------------
def _copper(p_kw, q_kvar=None, weights=None, bess=(), evcs=(), ev=None, alphas=None,
            dt_s=3600.0, s_max_kva=np.inf, pf_min=0.0, **kw) -> ProblemData:
    """One controllable bus on a copper plate; ``p_kw`` (S, T) uncontrolled GCP power."""
    p = np.atleast_2d(np.asarray(p_kw, float))
    S, _ = p.shape
    q = np.zeros_like(p) if q_kvar is None else np.atleast_2d(np.asarray(q_kvar, float))
    grid = GridModel.lossless(p, q, n_c=1, gcp_s_max_kva=s_max_kva, gcp_pf_min=pf_min)
    return ProblemData(
        dt_s=dt_s,
        weights=np.full(S, 1.0 / S) if weights is None else np.asarray(weights, float),
        alphas=alphas or Alphas(),
        bess=list(bess),
        evcs=list(evcs),
        ev=[[] for _ in range(S)] if ev is None else ev,
        grid=grid,
        **kw,
    )


def _feeder(p_kw, q_kvar=None, v_min=0.9, v_max=1.1, i_max=np.inf) -> GridModel:
    """2-bus feeder: slack bus - line - bus 1 holding the load and every controllable device.

    LOPF coefficients of a resistive-inductive line (load convention): consuming lowers the
    voltage and raises the current; the GCP sees 2 % active and 5 % reactive losses and a
    small P->Q cross term. Constants are the values at zero controllable injection.
    """
    p = np.atleast_2d(np.asarray(p_kw, float))
    S, T = p.shape
    q = np.zeros_like(p) if q_kvar is None else np.atleast_2d(np.asarray(q_kvar, float))
    dv_dp, dv_dq, di_dp, di_dq = -1e-3, -6e-4, 1.5, 0.3
    full = np.ones((S, T, 1))
    return GridModel(
        ctrl_bus=["bus1"],
        p0_c=1.02 * p,
        q0_c=1.05 * q + 0.01 * p,
        dp0_dp=1.02 * full,
        dp0_dq=0.0 * full,
        dq0_dp=0.01 * full,
        dq0_dq=1.05 * full,
        v_c=(1.0 + dv_dp * p + dv_dq * q)[..., None],
        dv_dp=np.full((S, T, 1, 1), dv_dp),
        dv_dq=np.full((S, T, 1, 1), dv_dq),
        v_min_pu=np.array([v_min]),
        v_max_pu=np.array([v_max]),
        i_c=(di_dp * p + di_dq * q)[..., None],
        di_dp=np.full((S, T, 1, 1), di_dp),
        di_dq=np.full((S, T, 1, 1), di_dq),
        i_max_a=np.array([i_max]),
    )


def _bess(e_kwh=10.0, s_kva=5.0, soc_min=0.0, soc_max=1.0, soc_init=0.5, bus=0):
    return BessParams("BESS", bus, e_kwh, s_kva, soc_min, soc_max, soc_init)


def _station(p_max_kw=50.0, n_plugs=2, bus=0):
    return EvcsParams("EVCS", bus, p_max_kw, n_plugs, n_plugs)


def _ev(k0, k1, p_max_kw, e_kwh=10.0, soc_arrival=0.5, soc_target=0.9, plug="P0", station=0):
    return EvWindow(station, plug, k0, k1, np.full(k1 - k0, float(p_max_kw)), e_kwh,
                    soc_arrival, soc_target)


# --------------------------------------------------------------------------------------------
# independent recomputation from the solution columns
# --------------------------------------------------------------------------------------------
def _quantities(data: ProblemData, sol, s: int) -> dict:
    """Physical quantities of scenario ``s`` recomputed from the decision columns."""
    T, dt_h, g = data.n_slots, data.dt_h, data.grid
    n_c = g.dp0_dp.shape[2]
    out = {"p_bess": [], "q_bess": [], "soc": [], "ev_p": [], "ev_soc_dep": []}
    P = np.zeros((T, n_c))
    Q = np.zeros((T, n_c))
    for b, bp in enumerate(data.bess):
        p = sol.bess_p_kw(s, b)
        q = sol.bess_q_kvar(s, b)
        out["p_bess"].append(p)
        out["q_bess"].append(q)
        out["soc"].append(bp.soc_init + np.cumsum(p) * dt_h / bp.e_kwh)
        P[:, bp.bus] += p
        Q[:, bp.bus] += q
    station = np.zeros((len(data.evcs), T))
    for j, w in enumerate(data.ev[s]):
        p = sol.ev_p_kw(s, j)
        out["ev_p"].append(p)
        out["ev_soc_dep"].append(w.soc_arrival + p.sum() * dt_h / w.e_kwh)
        P[w.k0 : w.k1, data.evcs[w.station].bus] += p
        station[w.station, w.k0 : w.k1] += p
    out["station"] = station
    out["p0"] = g.p0_c[s] + np.einsum("tc,tc->t", g.dp0_dp[s], P) + np.einsum(
        "tc,tc->t", g.dp0_dq[s], Q)
    out["q0"] = g.q0_c[s] + np.einsum("tc,tc->t", g.dq0_dp[s], P) + np.einsum(
        "tc,tc->t", g.dq0_dq[s], Q)
    if g.v_c is not None:
        out["v"] = g.v_c[s] + np.einsum("tnc,tc->tn", g.dv_dp[s], P) + np.einsum(
            "tnc,tc->tn", g.dv_dq[s], Q)
    if g.i_c is not None:
        out["i"] = g.i_c[s] + np.einsum("tnc,tc->tn", g.di_dp[s], P) + np.einsum(
            "tnc,tc->tn", g.di_dq[s], Q)
    return out


def _scenario_cost(data: ProblemData, sol, s: int) -> float:
    """Cost of scenario ``s`` by the ProblemData docstring, from the physical quantities."""
    T, dt_h, al = data.n_slots, data.dt_h, data.alphas
    x = _quantities(data, sol, s)
    cost = al.disp * np.abs(sol.p_disp_kw - x["p0"]).sum() + al.q * np.abs(x["q0"]).sum()
    cost += al.bess * sum(np.abs(p).sum() for p in x["p_bess"])
    for w, p, soc_dep in zip(data.ev[s], x["ev_p"], x["ev_soc_dep"], strict=True):
        short_kwh = max(w.soc_target - soc_dep, 0.0) * w.e_kwh
        steps = np.abs(np.diff(np.concatenate([[0.0], p, [0.0]]))).sum()  # 0 before/after
        cost += al.evcs * (short_kwh / dt_h + steps / ((T - 1) * data.evcs[w.station].n_plugs))
    return float(cost)


def _expected_cost(data: ProblemData, sol) -> float:
    return float(sum(w * _scenario_cost(data, sol, s) for s, w in enumerate(data.weights)))


def _assert_feasible(data: ProblemData, sol, tol: float = TOL) -> None:
    """Every constraint family of the full problem holds at ``sol`` (own formulas)."""
    g = data.grid
    n = data.polygon_sides
    normal_ang = (2 * np.arange(n) + 1) * np.pi / n  # faces of the inscribed n-gon
    for s in range(data.n_scenarios):
        x = _quantities(data, sol, s)
        for b, bp in enumerate(data.bess):
            p, q, soc = x["p_bess"][b], x["q_bess"][b], x["soc"][b]
            assert np.abs(p).max() <= bp.s_kva + tol
            assert np.hypot(p, q).max() <= bp.s_kva * (1 + 1e-9) + tol
            assert soc.min() >= bp.soc_min - SOC_TOL and soc.max() <= bp.soc_max + SOC_TOL
            if data.bess_soc_terminal:
                assert soc[-1] >= max(bp.soc_init, bp.soc_min) - SOC_TOL
        for w, p, soc_dep in zip(data.ev[s], x["ev_p"], x["ev_soc_dep"], strict=True):
            assert p.min() >= -tol and (p - w.p_max_kw).max() <= tol
            assert soc_dep <= 1.0 + 1e-9
        for k, st in enumerate(data.evcs):
            assert x["station"][k].max() <= st.p_max_kw + tol
        if np.isfinite(g.gcp_s_max_kva):
            faces = np.outer(x["p0"], np.cos(normal_ang)) + np.outer(x["q0"], np.sin(normal_ang))
            assert faces.max() <= g.gcp_s_max_kva * np.cos(np.pi / n) + tol
            assert np.hypot(x["p0"], x["q0"]).max() <= g.gcp_s_max_kva + tol
        if g.gcp_pf_min > 0:
            s_kva = np.hypot(x["p0"], x["q0"])
            assert (np.abs(x["p0"]) - g.gcp_pf_min * s_kva).min() >= -tol
        if "v" in x:
            assert x["v"].min() >= g.v_min_pu.min() - 1e-9
            assert x["v"].max() <= g.v_max_pu.max() + 1e-9
        if "i" in x:
            assert x["i"].max() <= g.i_max_a.max() + tol


@pytest.fixture(scope="module")
def solve_cvxpy():
    """The cvxpy peer (importing cvxpy alone takes seconds, once per module)."""
    if importlib.util.find_spec("cvxpy") is None:
        if os.environ.get("CI", "").lower() in {"1", "true", "yes"}:
            pytest.fail("cvxpy (test extra) is missing in CI")
        pytest.skip("cvxpy is not installed (pip install -e .[test])")
    from tests.support.dayahead_cvxpy import solve_cvxpy

    return solve_cvxpy


# --------------------------------------------------------------------------------------------
# a case solved by hand
# --------------------------------------------------------------------------------------------
def _hand_case() -> ProblemData:
    return _copper(
        [[10.0, 10.0], [14.0, 6.0]],
        weights=[0.75, 0.25],
        bess=[_bess(e_kwh=10.0, s_kva=5.0, soc_init=0.5)],
        evcs=[_station(p_max_kw=50.0, n_plugs=2)],
        ev=[[_ev(0, 2, 2.0, e_kwh=10.0, soc_arrival=0.5, soc_target=0.9)]] * 2,
        alphas=Alphas(disp=1.0, q=0.01, evcs=3.0, bess=0.1),
    )


@pytest.mark.parametrize("lazy", [True, False])
def test_hand_solved_two_scenarios(lazy):
    """T = 2 one-hour slots, scenarios A (w 0.75, load [10, 10] kW) and B (w 0.25, [14, 6]).
    BESS 10 kWh / 5 kVA at SoC 0.5 (terminal SoC >= 0.5), one EV (10 kWh, 0.5 -> 0.9 wanted,
    2 kW cap, station with L = 2 plugs) in both slots of both scenarios; alpha = (disp 1,
    q 0.01, evcs 3, bess 0.1). No reactive load, so q = 0 is optimal and costs nothing.

    EV: cost 3 * (4 kWh - e + max(p1, p2)) (shortfall kWh per 1-h slot plus the power steps
    0 -> p1 -> p2 -> 0 times 1/((T-1) L) = 1/2). With deficits d_k = 2 - p_k >= 0 it is
    6 + 3 max(d1, d2), while a deficit can save at most d1 + d2 <= 2 max(d) of tracking
    error: the EV charges [2, 2] in both scenarios, cost 6 each. GCP before the BESS:
    A [12, 12], B [16, 8]. Setting p_disp = [12 + x, 12 + y], BESS A = (x, y) and
    BESS B = (x - 4, y + 4) tracks both exactly (net BESS energy x + y >= 0 keeps the
    terminal SoC) at a weighted BESS cost 0.075 (|x| + |y|) + 0.025 (|x - 4| + |y + 4|),
    minimal (0.2) only at x = y = 0; any tracking error costs >= 0.25/kW, 10x a kW of BESS B.
    Optimum: p_disp = [12, 12], objective 0.75 * 6 + 0.25 * (6 + 0.1 * 8) = 6.2.
    """
    data = _hand_case()
    sol = solve_monolithic(data, lazy=lazy)
    assert sol.objective == pytest.approx(6.2, abs=1e-8)
    np.testing.assert_allclose(sol.p_disp_kw, [12.0, 12.0], atol=1e-7)
    xa, xb = _quantities(data, sol, 0), _quantities(data, sol, 1)
    np.testing.assert_allclose(xa["p_bess"][0], [0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(xb["p_bess"][0], [-4.0, 4.0], atol=1e-7)
    np.testing.assert_allclose(xb["soc"][0], [0.1, 0.5], atol=1e-9)
    for x in (xa, xb):
        np.testing.assert_allclose(x["ev_p"][0], [2.0, 2.0], atol=1e-7)
        np.testing.assert_allclose(x["p0"], [12.0, 12.0], atol=1e-7)
    assert _expected_cost(data, sol) == pytest.approx(6.2, abs=1e-8)


def test_auto_solve_matches_hand_case():
    data = _hand_case()
    sol = solve(data)
    assert sol.objective == pytest.approx(6.2, abs=1e-8)
    np.testing.assert_allclose(sol.p_disp_kw, [12.0, 12.0], atol=1e-6)


# --------------------------------------------------------------------------------------------
# integration identities
# --------------------------------------------------------------------------------------------
def test_bess_soc_integrates_and_ev_energy_and_shortfall():
    data = synthetic_data(S=2, T=48, seed=3)
    # chargers at 6 % of their power: some sessions end short, others reach the target
    data.ev = [[replace(w, p_max_kw=0.06 * w.p_max_kw) for w in sc] for sc in data.ev]
    sol = solve_monolithic(data)
    _assert_feasible(data, sol)
    dt_h = data.dt_h
    n_short = n_full = 0
    for s in range(data.n_scenarios):
        for b, bp in enumerate(data.bess):
            p = sol.bess_p_kw(s, b)
            soc = sol.bess_soc(s, b)
            prev = np.concatenate([[bp.soc_init], soc[:-1]])
            np.testing.assert_allclose(soc, prev + p * dt_h / bp.e_kwh, rtol=0, atol=1e-9)
        for j, w in enumerate(data.ev[s]):
            p = sol.ev_p_kw(s, j)
            assert p.shape == (w.k1 - w.k0,)
            e_kwh = float(np.sum(p * dt_h))
            soc_dep = w.soc_arrival + e_kwh / w.e_kwh
            short = sol.ev_soc_shortfall(s, j)
            assert short == pytest.approx(max(w.soc_target - soc_dep, 0.0), abs=1e-9)
            n_short += short > 1e-3
            n_full += soc_dep >= w.soc_target - 1e-9
    assert n_short > 0 and n_full > 0


def test_weighted_objective_equals_recomputed_cost():
    data = synthetic_data(S=3, T=48, seed=1, weights=np.array([0.5, 0.3, 0.2]),
                          alphas=Alphas(disp=1.0, q=0.05, evcs=2.0, bess=0.02))
    sol = solve_monolithic(data)
    per = np.array([_scenario_cost(data, sol, s) for s in range(3)])
    assert per.min() > 0 and np.ptp(per) > 1e-3 * per.max()  # weights matter
    assert sol.objective == pytest.approx(float(per @ data.weights), rel=1e-9, abs=1e-9)
    # the same point with uniform weights is costed differently
    assert abs(float(per.mean()) - sol.objective) > 1e-6


@pytest.mark.parametrize("seed", [0, 4])
def test_lazy_rows_give_the_full_optimum(seed):
    data = synthetic_data(S=2, T=48, seed=seed)
    data.grid.gcp_s_max_kva = 60.0  # a transformer that binds at the synthetic peak
    data.grid.gcp_pf_min = 0.8
    lazy = solve_monolithic(data)
    full = solve_monolithic(data, lazy=False)
    assert lazy.objective == pytest.approx(full.objective, rel=1e-7)
    _assert_feasible(data, lazy)
    _assert_feasible(data, full)
    assert sum(lazy.stats.lazy_rows.values()) > 0  # rows were really generated lazily
    assert lazy.stats.n_rows < full.stats.n_rows


# --------------------------------------------------------------------------------------------
# constraint families, one by one: binding and respected
# --------------------------------------------------------------------------------------------
def _binding_pair(data, relaxed, lazy=True):
    """Solve ``data`` and its relaxed copy; the relaxation must be strictly cheaper."""
    sol = solve_monolithic(data, lazy=lazy)
    _assert_feasible(data, sol)
    loose = solve_monolithic(relaxed, lazy=lazy)
    assert loose.objective < sol.objective - 1e-6
    return sol


def test_bess_power_bound_binds():
    """Scenario B wants -20/+20 kW of BESS to follow scenario A's plan; 5 kVA caps it."""
    data = _copper([[10.0, 10.0], [30.0, -10.0]], weights=[0.75, 0.25],
                   bess=[_bess(e_kwh=100.0, s_kva=5.0)])
    sol = _binding_pair(data, replace(data, bess=[_bess(e_kwh=100.0, s_kva=50.0)]))
    p = _quantities(data, sol, 1)["p_bess"][0]
    np.testing.assert_allclose(p, [-5.0, 5.0], atol=1e-7)
    np.testing.assert_allclose(sol.bess_q_kvar(1, 0), 0.0, atol=1e-7)  # on the vertex


@pytest.mark.parametrize("n_sides", [16, 32])
@pytest.mark.parametrize("lazy", [True, False])
def test_bess_converter_polygon_is_inscribed(n_sides, lazy):
    """Fixed plan 0 against a 100 kW export and 100 kvar reactive load, alpha_bess = 0: the
    cost is 100 a_p + 100 a_q - (a_p p + a_q q), so the LP maximizes (a_p, a_q).(p, q) over
    the converter polygon (s = 10 kVA).

    - direction 45 deg (a vertex of the 16- and 32-gon): optimum p = q = s/sqrt(2), on the
      circle p^2 + q^2 = s^2 (the polygon touches the circle: inscribed);
    - direction pi/n (a face normal): optimal value s cos(pi/n) |a|, below s |a| (a
      circumscribed polygon would reach s |a|).
    """
    s = 10.0
    for a_q, direction in ((1.0, np.pi / 4), (np.tan(np.pi / n_sides), np.pi / n_sides)):
        data = _copper([[-100.0, -100.0]], q_kvar=[[-100.0, -100.0]],
                       bess=[_bess(e_kwh=1e4, s_kva=s)], bess_soc_terminal=False,
                       alphas=Alphas(disp=1.0, q=a_q, evcs=1.0, bess=0.0),
                       polygon_sides=n_sides, p_disp_fixed=np.zeros(2))
        sol = solve_monolithic(data, lazy=lazy)
        x = _quantities(data, sol, 0)
        p, q = x["p_bess"][0], x["q_bess"][0]
        norm_a = np.hypot(1.0, a_q)
        best = s * norm_a * (1.0 if direction == np.pi / 4 else np.cos(np.pi / n_sides))
        assert sol.objective == pytest.approx(2 * (100.0 + 100.0 * a_q - best), abs=1e-7)
        assert np.hypot(p, q).max() <= s * (1 + 1e-9)
        if direction == np.pi / 4:
            np.testing.assert_allclose(p, s / np.sqrt(2), atol=1e-7)
            np.testing.assert_allclose(q, s / np.sqrt(2), atol=1e-7)
            np.testing.assert_allclose(np.hypot(p, q), s, atol=1e-7)
        else:
            np.testing.assert_allclose(p * np.cos(direction) + q * np.sin(direction),
                                       s * np.cos(np.pi / n_sides), atol=1e-7)


def test_bess_soc_bounds_bind():
    """B wants -4, +4, +4, -4 kW against A's flat plan: a 5 kWh BESS hits both SoC bounds."""
    bess = _bess(e_kwh=5.0, s_kva=10.0, soc_min=0.2, soc_max=0.9, soc_init=0.5)
    data = _copper([[12.0] * 4, [16.0, 8.0, 8.0, 16.0]], weights=[0.75, 0.25], bess=[bess])
    wide = replace(bess, soc_min=0.0, soc_max=1.0, e_kwh=50.0)
    sol = _binding_pair(data, replace(data, bess=[wide]))
    soc = _quantities(data, sol, 1)["soc"][0]
    np.testing.assert_allclose(sol.bess_soc(1, 0), soc, atol=1e-9)
    assert soc.min() == pytest.approx(0.2, abs=1e-9)
    assert soc.max() == pytest.approx(0.9, abs=1e-9)


def test_bess_terminal_soc_binds():
    """B wants to discharge 4 kW in slot 0 only: the terminal row forces the energy back."""
    data = _copper([[12.0, 12.0], [16.0, 12.0]], weights=[0.75, 0.25],
                   bess=[_bess(e_kwh=20.0, s_kva=10.0, soc_init=0.5)])
    sol = _binding_pair(data, replace(data, bess_soc_terminal=False))
    soc = _quantities(data, sol, 1)["soc"][0]
    assert soc[-1] == pytest.approx(0.5, abs=1e-9)
    free = solve_monolithic(replace(data, bess_soc_terminal=False))
    assert _quantities(data, free, 1)["soc"][0][-1] == pytest.approx(0.3, abs=1e-9)


def test_ev_plug_bound_binds_and_shortfall_is_the_rest():
    """Needs 6 kWh in 2 one-hour slots at <= 2 kW: full power, SoC shortfall 0.2."""
    ev = _ev(0, 2, 2.0, e_kwh=10.0, soc_arrival=0.3, soc_target=0.9)
    data = _copper([[5.0, 5.0]], evcs=[_station()], ev=[[ev]])
    sol = _binding_pair(data, replace(data, ev=[[_ev(0, 2, 3.0, 10.0, 0.3, 0.9)]]))
    np.testing.assert_allclose(sol.ev_p_kw(0, 0), [2.0, 2.0], atol=1e-7)
    assert sol.ev_soc_shortfall(0, 0) == pytest.approx(0.2, abs=1e-9)


def test_ev_soc_at_most_one():
    """A fixed 50 kW plan pulls every kW it can into the EV: it stops at SoC 1 (2 kWh)."""
    ev = _ev(0, 3, 10.0, e_kwh=10.0, soc_arrival=0.8, soc_target=0.9)
    data = _copper([[0.0, 0.0, 0.0]], evcs=[_station()], ev=[[ev]],
                   p_disp_fixed=np.full(3, 50.0))
    sol = solve_monolithic(data)
    _assert_feasible(data, sol)
    x = _quantities(data, sol, 0)
    assert x["ev_soc_dep"][0] == pytest.approx(1.0, abs=1e-9)
    assert x["ev_p"][0].sum() * data.dt_h == pytest.approx(2.0, abs=1e-8)
    assert sol.ev_soc_shortfall(0, 0) == pytest.approx(0.0, abs=1e-9)


def test_station_power_limit_binds():
    """Two EVs of 10 kW each on a 12 kW station, both short of energy."""
    evs = [_ev(0, 3, 10.0, 40.0, 0.2, 0.8, plug="P0"), _ev(1, 4, 10.0, 40.0, 0.2, 0.8, plug="P1")]
    data = _copper([[5.0] * 4], evcs=[_station(p_max_kw=12.0)], ev=[evs])
    sol = _binding_pair(data, replace(data, evcs=[_station(p_max_kw=20.0)]))
    st = _quantities(data, sol, 0)["station"][0]
    assert st.max() == pytest.approx(12.0, abs=1e-7)
    assert (st[1:3] >= 12.0 - 1e-7).all()  # both plugged in slots 1, 2


def _feeder_data(grid, p_disp_fixed, bess_s_kva=50.0):
    """The 2-bus feeder with a BESS and an EV at bus 1 (slot 0 only), fixed plan."""
    S, T = grid.p0_c.shape
    return ProblemData(
        dt_s=3600.0, weights=np.full(S, 1.0 / S), alphas=Alphas(),
        bess=[_bess(e_kwh=100.0, s_kva=bess_s_kva)], evcs=[_station(p_max_kw=50.0)],
        ev=[[_ev(0, 1, 22.0, e_kwh=60.0, soc_arrival=0.2, soc_target=0.9)]] * S,
        grid=grid, bess_soc_terminal=False, p_disp_fixed=np.asarray(p_disp_fixed, float))


def test_voltage_limits_bind_on_a_two_bus_feeder():
    """Slot 0: 40 kW load (0.96 pu at no control) and an EV that wants 22 kW, v >= 0.95.
    Slot 1: 40 kW PV (1.04 pu) and a plan of -80 kW export pulling the BESS, v <= 1.05."""
    load = [[40.0, -40.0]]
    plan = [1.02 * 62.0, -80.0]
    data = _feeder_data(_feeder(load, v_min=0.95, v_max=1.05), plan)
    sol = _binding_pair(data, _feeder_data(_feeder(load, v_min=0.9, v_max=1.1), plan),
                        lazy=False)
    v = _quantities(data, sol, 0)["v"][:, 0]
    np.testing.assert_allclose(v, [0.95, 1.05], atol=1e-9)
    lazy = solve_monolithic(data)
    assert lazy.objective == pytest.approx(sol.objective, rel=1e-7)
    _assert_feasible(data, lazy)


def test_current_limit_binds_on_a_two_bus_feeder():
    """40 kW + 10 kvar load = 63 A; i <= 80 A binds for the EV that wants 22 kW although
    the BESS injects reactive power to make room."""
    load = [[40.0, 10.0]]
    plan = [1.02 * 62.0, 10.2]
    data = _feeder_data(_feeder(load, i_max=80.0), plan)
    sol = _binding_pair(data, _feeder_data(_feeder(load, i_max=200.0), plan))
    i = _quantities(data, sol, 0)["i"][:, 0]
    assert i[0] == pytest.approx(80.0, abs=1e-6)
    assert i.max() <= 80.0 + TOL


def test_gcp_transformer_circle_binds():
    """30 kW + 20 kvar of load on a 25 kVA GCP: the BESS must cover the excess."""
    data = _copper([[30.0, 30.0]], q_kvar=[[20.0, 20.0]], s_max_kva=25.0,
                   bess=[_bess(e_kwh=100.0, s_kva=40.0)], bess_soc_terminal=False)
    sol = _binding_pair(data, replace(data, grid=replace(data.grid, gcp_s_max_kva=np.inf)))
    x = _quantities(data, sol, 0)
    assert np.hypot(x["p0"], x["q0"]).max() <= 25.0 + TOL
    n = data.polygon_sides
    ang = (2 * np.arange(n) + 1) * np.pi / n
    faces = np.outer(x["p0"], np.cos(ang)) + np.outer(x["q0"], np.sin(ang))
    np.testing.assert_allclose(faces.max(1), 25.0 * np.cos(np.pi / n), atol=1e-7)


def test_gcp_minimum_power_factor_binds():
    """10 kW + 10 kvar import, PF >= 0.9, no BESS: only EV charging can raise p0 to
    |q0| / tan(acos 0.9) = 20.65 kW; the EV needs no energy, so it charges just that."""
    ev = _ev(0, 2, 22.0, e_kwh=100.0, soc_arrival=0.2, soc_target=0.2)
    data = _copper([[10.0, 10.0]], q_kvar=[[10.0, 10.0]], pf_min=0.9, evcs=[_station()],
                   ev=[[ev]])
    sol = _binding_pair(data, replace(data, grid=replace(data.grid, gcp_pf_min=0.0)))
    x = _quantities(data, sol, 0)
    pf = x["p0"] / np.hypot(x["p0"], x["q0"])
    np.testing.assert_allclose(pf, 0.9, atol=1e-7)
    np.testing.assert_allclose(x["p0"], 10.0 / np.tan(np.arccos(0.9)), atol=1e-6)


# --------------------------------------------------------------------------------------------
# infeasible instances name the responsible family
# --------------------------------------------------------------------------------------------
def _infeasible_cases():
    bess = _bess(e_kwh=10.0, s_kva=5.0)
    above = _bess(e_kwh=10.0, s_kva=5.0, soc_max=0.9, soc_init=0.95)
    low_v = _feeder([[10.0, 100.0]], v_min=0.95)  # 0.90 pu in slot 1, 5 kVA cannot lift it
    hot = _feeder([[10.0, 100.0]], i_max=100.0)  # 150 A in slot 1
    return {
        "soc_terminal": _copper([[1.0, 1.0, 1.0]], bess=[above]),
        "voltage": replace(_feeder_data(low_v, [0.0, 0.0]), bess=[bess], ev=[[]]),
        "current": replace(_feeder_data(hot, [0.0, 0.0]), bess=[bess], ev=[[]]),
        "gcp_polygon": _copper([[10.0, 100.0]], s_max_kva=50.0, bess=[bess]),
        "gcp_pf": _copper([[-10.0, -10.0]], q_kvar=[[30.0, 30.0]], pf_min=0.9, bess=[bess]),
    }


@pytest.mark.parametrize("family", ["soc_terminal", "voltage", "current", "gcp_polygon",
                                    "gcp_pf"])
def test_infeasible_names_the_family(family):
    data = _infeasible_cases()[family]
    with pytest.raises(SolverError) as err:
        solve_monolithic(data)
    assert err.value.family == family
    assert f"'{family}'" in str(err.value)
    assert "infeasible" in str(err.value).lower()


# --------------------------------------------------------------------------------------------
# the cvxpy formulation agrees
# --------------------------------------------------------------------------------------------
def _grid_instance(relaxed: bool = False) -> ProblemData:
    """Two scenarios on the feeder with every grid family active (free plan)."""
    load = np.array([[40.0, -40.0, 20.0], [35.0, -30.0, 25.0]])
    lim = dict(v_min=0.0, v_max=2.0) if relaxed else dict(v_min=0.95, v_max=1.05, i_max=80.0)
    grid = _feeder(load, q_kvar=0.2 * np.abs(load), **lim)
    if not relaxed:
        grid.gcp_s_max_kva = 70.0
        grid.gcp_pf_min = 0.3
        grid.p0_sign = np.sign(load)
    data = _feeder_data(grid, np.zeros(3))
    ev = [[_ev(0, 2, 22.0, 60.0, 0.2, 0.9)], [_ev(0, 3, 22.0, 60.0, 0.3, 0.8)]]
    return replace(data, p_disp_fixed=None, weights=np.array([0.6, 0.4]), ev=ev,
                   bess_soc_terminal=True)


@pytest.mark.parametrize("case", ["synthetic", "grid", "hand"])
def test_cvxpy_formulation_agrees(case, solve_cvxpy):
    data = {"synthetic": lambda: synthetic_data(S=2, T=48), "grid": _grid_instance,
            "hand": _hand_case}[case]()
    ours = solve_monolithic(data, lazy=False)
    peer = solve_cvxpy(data)
    assert peer["status"] == "optimal"
    assert peer["objective"] == pytest.approx(ours.objective, rel=1e-6)
    assert peer["p_disp_kw"].shape == (data.n_slots,)
    if case == "grid":
        _assert_feasible(data, ours)
        # the grid instance is constrained: without the grid rows it is cheaper
        assert solve_monolithic(_grid_instance(relaxed=True)).objective < ours.objective - 1e-6


def test_auto_solve_decomposes_many_scenarios_to_the_same_optimum():
    """S = 5 goes to the certified interior point: its certified gap holds against the monolithic LP
    and its point is feasible and costed as our own formula says."""
    data = synthetic_data(S=5, T=24, seed=2, weights=np.array([0.3, 0.25, 0.2, 0.15, 0.1]))
    ref = solve_monolithic(data, lazy=False)
    sol = solve(data)
    assert not sol.stats.method.startswith("monolithic")
    assert sol.stats.gap_rel <= 1e-4
    # both points are feasible within HiGHS' primal tolerance (1e-7): not below by more
    assert ref.objective * (1 - 1e-7) <= sol.objective <= ref.objective * (1 + 1e-4)
    assert sol.stats.lower_bound <= ref.objective * (1 + 1e-7)
    _assert_feasible(data, sol)
    assert _expected_cost(data, sol) == pytest.approx(sol.objective, rel=1e-6)


@pytest.mark.parametrize("v_max", [np.inf, None])
@pytest.mark.parametrize("lazy", [True, False])
def test_one_sided_voltage_limit_is_kept(v_max, lazy):
    """Only a lower voltage limit (upper limit infinite or None) must act exactly like a far
    finite upper limit: v >= 0.95 binds in slot 0 of the feeder case."""
    load, plan = [[40.0, -40.0]], [1.02 * 62.0, -80.0]
    ref = solve_monolithic(_feeder_data(_feeder(load, v_min=0.95, v_max=2.0), plan), lazy=lazy)
    grid = _feeder(load, v_min=0.95)
    grid.v_max_pu = None if v_max is None else np.array([v_max])
    data = _feeder_data(grid, plan)
    sol = solve_monolithic(data, lazy=lazy)
    v = _quantities(data, sol, 0)["v"][:, 0]
    assert v.min() >= 0.95 - 1e-9
    assert sol.objective == pytest.approx(ref.objective, rel=1e-7)


def _rating(data: ProblemData, blk) -> np.ndarray:
    """Per injection column of ``blk``: the device rating the trust region scales with."""
    r = np.zeros(blk.inj_col.size)
    k = 0
    for bp in data.bess:  # p+, p-, q+, q-
        r[k : k + 4 * data.n_slots] = bp.s_kva
        k += 4 * data.n_slots
    for w in (e.window for e in blk.layout.ev):
        n = w.k1 - w.k0
        r[k : k + n] = w.p_max_kw
        k += n
    assert k == r.size
    return r


def test_trust_region_bounds_the_injections_and_nothing_else():
    """LOPF iterations >= 2 keep every injection within ``frac`` of its rating of the previous
    solution; a box that covers the whole range changes nothing; the box propagates to the
    scenario LPs of the certified interior point."""
    data = synthetic_data(S=4, T=36, seed=5)
    free = solve_monolithic(data)
    # centred on the optimum with a box over the whole range: the same optimum
    wide = replace(data, trust=TrustRegion([x.copy() for x in free.x], 2.0))
    assert solve_monolithic(wide).objective == pytest.approx(free.objective, rel=1e-9)
    # centred on "everything idle" with 10 % of rating: the box binds and is respected
    idle = [np.zeros_like(x) for x in free.x]
    boxed = replace(data, trust=TrustRegion(idle, 0.1))
    sol = solve_monolithic(boxed)
    assert sol.objective > free.objective * (1 + 1e-3)
    binding = 0
    for s, blk in enumerate(sol.blocks):
        r = 0.1 * _rating(data, blk)
        x = sol.x[s][blk.inj_col]
        assert np.all(np.abs(x) <= r + 1e-9)
        binding += int(np.sum(np.abs(x) >= r - 1e-7))
        ref = build_block(data, s)  # every other column keeps its bounds
        other = np.setdiff1d(np.arange(ref.col_lo.size), blk.inj_col)
        np.testing.assert_array_equal(blk.col_lo[other], ref.col_lo[other])
        np.testing.assert_array_equal(blk.col_hi[other], ref.col_hi[other])
    assert binding > 0
    dec = solve(boxed, method="interior")
    assert dec.objective == pytest.approx(sol.objective, rel=1e-4)
    for s, blk in enumerate(dec.blocks):
        assert np.all(np.abs(dec.x[s][blk.inj_col]) <= 0.1 * _rating(data, blk) + 1e-7)


def test_trust_region_infeasible_falls_back_to_the_open_lp():
    """A box around a point the LP cannot stay near (both batteries charging at full power
    all day, far beyond their SoC window) is infeasible; the LOPF loop's solve then drops the
    box and returns the open LP's optimum."""
    from evdispatch.controller.dayahead.plan import solve_in_trust_region

    data = synthetic_data(S=2, T=36, seed=5)
    free = solve_monolithic(data)
    centers = []
    for blk, x in zip(free.blocks, free.x, strict=True):
        c = x.copy()
        for b, bp in enumerate(data.bess):
            c[blk.layout.bess[b].p_plus] = bp.s_kva
            c[blk.layout.bess[b].p_minus] = 0.0
        centers.append(c)
    boxed = replace(data, trust=TrustRegion(centers, 0.01))
    with pytest.raises(SolverError):
        solve_monolithic(boxed)
    used, sol = solve_in_trust_region(boxed, method="monolithic")
    assert used.trust is None
    assert sol.objective == pytest.approx(free.objective, rel=1e-9)
    # a feasible box is kept
    near = replace(data, trust=TrustRegion([x.copy() for x in free.x], 0.5))
    used, sol = solve_in_trust_region(near, method="monolithic")
    assert used.trust is not None and used.trust.frac == near.trust.frac
    assert all(np.array_equal(a, b) for a, b in zip(used.trust.center, near.trust.center,
                                                    strict=True))
    assert sol.objective == pytest.approx(free.objective, rel=1e-9)


def test_q_max_in_polygon_is_on_the_polygon_boundary():
    """(p, q_max(p)) lies on the inscribed 16-gon: the largest face value equals the face
    offset; q_max(0) is the vertex (0, s), q_max(+-s) the vertices (+-s, 0)."""
    s_kva, n = 150.0, 16
    cos, sin, off = _polygon(n)
    p = np.linspace(-s_kva, s_kva, 41)
    q = q_max_in_polygon(p, s_kva, n)
    faces = np.outer(p, cos) + np.outer(q, sin)
    np.testing.assert_allclose(faces.max(1), s_kva * off, rtol=1e-12)
    assert q[20] == pytest.approx(s_kva, rel=1e-12)
    assert abs(q[0]) < 1e-9 and abs(q[-1]) < 1e-9


def test_trust_region_center_outside_the_polygon_keeps_the_lp_feasible():
    """A center with full reactive power at 20 % active power in the first two slots (outside
    the converter polygon, as an interior point without the polygon rows can be) and a box of
    0.1 % of rating: the center's q is scaled into the polygon, so the LP stays feasible, its
    active powers inside the box."""
    data = synthetic_data(S=2, T=24, seed=4)
    free = solve_monolithic(data)
    centers = []
    for s, blk in enumerate(free.blocks):
        x = np.zeros_like(free.x[s])
        L = blk.layout
        for b, bp in enumerate(data.bess):
            x[L.bess[b].p_plus.start] = 0.2 * bp.s_kva  # charge, then give it back
            x[L.bess[b].p_minus.start + 1] = 0.2 * bp.s_kva
            x[L.bess[b].q_plus] = bp.s_kva
        centers.append(x)
    sol = solve_monolithic(replace(data, trust=TrustRegion(centers, 1e-3)))
    for s in range(data.n_scenarios):
        for b, bp in enumerate(data.bess):
            p = sol.bess_p_kw(s, b)
            q = sol.bess_q_kvar(s, b)
            want = np.zeros(data.n_slots)
            want[:2] = [0.2 * bp.s_kva, -0.2 * bp.s_kva]
            assert np.all(np.abs(p - want) <= 2e-3 * bp.s_kva + 1e-9)
            assert np.all(np.abs(q) <= q_max_in_polygon(p, bp.s_kva, data.polygon_sides) + 1e-6)


def test_alphas_take_every_configured_weight():
    """``Alphas.of`` maps every objective weight of the config, the non-paper ``bess_q`` too
    (a weight left out would silently fall back to its default)."""
    from evdispatch.controller.config import Weights

    w = Weights(disp=2.0, q=0.3, evcs=0.4, bess=0.05, bess_q=0.006)
    assert Alphas.of(w) == Alphas(disp=2.0, q=0.3, evcs=0.4, bess=0.05, bess_q=0.006)


def test_gcp_vertex_faces_are_base_rows_where_the_limit_can_bind():
    """The two GCP polygon faces at the import vertex are base rows in exactly the slots where
    the uncontrolled power plus the batteries and plugged EVs at full power (10 % headroom)
    can reach the limit, the two at the export vertex where the export can; none without a
    finite limit or with the family disabled."""
    from evdispatch.controller.dayahead.lp import gcp_vertex_faces

    data = synthetic_data(S=2, T=48, seed=1)
    assert gcp_vertex_faces(data, 0) == []  # no transformer limit
    capped = replace(data, grid=replace(data.grid, gcp_s_max_kva=240.0))
    assert gcp_vertex_faces(replace(capped, disabled=frozenset({"gcp_polygon"})), 0) == []
    cos, _sin, off = _polygon(capped.polygon_sides)
    lim = 240.0 * off
    for s in range(2):
        faces = gcp_vertex_faces(capped, s)
        ev = np.zeros((2, 48))
        for w in capped.ev[s]:
            ev[w.station, w.k0:w.k1] += w.p_max_kw
        up = 175.0 + np.minimum(ev, [[172.5], [44.0]]).sum(0)
        want_in = np.flatnonzero(capped.grid.p0_c[s] + 1.1 * up >= 0.98 * lim)
        want_out = np.flatnonzero(capped.grid.p0_c[s] - 1.1 * 175.0 <= -0.98 * lim)
        assert 0 < want_in.size < 48 and want_out.size == 0  # some slots, not all
        assert [k for k, _ in faces] == sorted(np.argsort(cos)[-2:])  # the +p vertex
        assert all(np.array_equal(tt, want_in) for _, tt in faces)
        extra = build_block(capped, s).a.shape[0] - build_block(data, s).a.shape[0]
        assert extra == 2 * want_in.size
    small = replace(data, grid=replace(data.grid, gcp_s_max_kva=30.0))  # reachable both ways
    faces = gcp_vertex_faces(small, 0)
    assert [k for k, _ in faces] == sorted(np.argsort(cos)[-2:]) + sorted(np.argsort(cos)[:2])
    assert all(tt.size == 48 for _, tt in faces)
    assert build_block(small, 0).a.shape[0] - build_block(data, 0).a.shape[0] == 4 * 48
