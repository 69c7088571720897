"""The fast day-ahead LP path (IPM + exact certificate) against the monolithic HiGHS optimum."""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import replace

import numpy as np
import pytest

from evdispatch.controller.dayahead.lp import (
    FEAS_TOL,
    BessParams,
    EvcsParams,
    build_block,
    certify,
    max_violation,
    solve,
    solve_interior_certified,
    solve_monolithic,
)
from evdispatch.controller.dayahead.lp.interior import ipm, stacked_problem
from evdispatch.controller.dayahead.plan import IPM_TOL
from evdispatch.errors import SolverError
from tests.support.synth import synthetic_data

T = 48
TOL = 1e-6  # feasibility of a returned point [kW, SoC]


def tight_bess(**kw):
    """Small batteries: the SoC bounds bind."""
    bess = [BessParams("B1", 0, 30.0, 20.0, 0.1, 0.9, 0.5),
            BessParams("B2", 1, 10.0, 10.0, 0.1, 0.9, 0.5)]
    return synthetic_data(S=5, T=T, seed=3, bess=bess, **kw)


def tight_station(**kw):
    """Low station limits with 150 kW plugs: the station rows bind."""
    evcs = [EvcsParams("EVCS1", 0, 40.0, 2, 2), EvcsParams("EVCS2", 1, 10.0, 2, 2)]
    return synthetic_data(S=4, T=T, seed=5, evcs=evcs, **kw)


INSTANCES = {
    "base": lambda: synthetic_data(S=5, T=T, seed=1),
    "tight_bess": tight_bess,
    "tight_station": tight_station,
    "fewer_ev_scenarios": lambda: synthetic_data(S=6, T=T, seed=2, n_ev_scen=2),
}


def _assert_feasible(data, sol):
    """Every base row, column bound and lazy row of the full LP holds at the returned point."""
    for s, (blk, x) in enumerate(zip(sol.blocks, sol.x, strict=True)):
        ax = blk.a @ x
        assert np.all(ax >= blk.row_lo - TOL) and np.all(ax <= blk.row_hi + TOL)
        assert np.all(x >= blk.col_lo - TOL) and np.all(x <= blk.col_hi + TOL)
        assert np.allclose(x[: data.n_slots], sol.p_disp_kw, atol=TOL)
        viol = max_violation(data, s, blk, x)
        # lazy rows hold to FEAS_TOL relative to their limit (a converter polygon: its kVA)
        assert viol.pop("bess_polygon") <= FEAS_TOL * max(b.s_kva for b in data.bess)
        assert max(viol.values()) <= TOL


@pytest.mark.parametrize("name", sorted(INSTANCES))
def test_decomposed_matches_monolithic(name):
    data = INSTANCES[name]()
    ref = solve_monolithic(data)
    sol = solve_interior_certified(data, n_workers=2)
    assert sol.objective == pytest.approx(ref.objective, rel=1e-5)
    # certified: gap within tolerance and the lower bound is valid (<= the true optimum)
    st = sol.stats
    assert st.gap_rel <= 1e-4
    assert st.lower_bound <= ref.objective * (1 + 1e-6) + 1e-6
    assert st.objective - st.lower_bound <= 1e-4 * abs(st.objective) + 1e-6
    _assert_feasible(data, sol)
    # the returned plan achieves the objective when it is fixed
    fixed = solve_monolithic(replace(data, p_disp_fixed=sol.p_disp_kw))
    assert fixed.objective == pytest.approx(sol.objective, rel=1e-6)
    assert not mp.active_children()


def test_tight_instances_bind():
    """The tight variants really exercise the SoC bounds and the station limit."""
    data = tight_bess()
    sol = solve_interior_certified(data, n_workers=1)
    soc = np.concatenate([sol.bess_soc(s, b) for s in range(data.n_scenarios)
                          for b in range(2)])
    assert np.isclose(soc, 0.1, atol=1e-6).any() or np.isclose(soc, 0.9, atol=1e-6).any()

    data = tight_station()
    sol = solve_interior_certified(data, n_workers=1)
    hit = False
    for s in range(data.n_scenarios):
        tot = np.zeros(T)
        for j, w in enumerate(data.ev[s]):
            if w.station == 1:
                tot[w.k0 : w.k1] += sol.ev_p_kw(s, j)
        hit |= bool(np.isclose(tot, 10.0, atol=1e-6).any())
        assert tot.max() <= 10.0 + TOL
    assert hit


def test_in_process_and_workers_agree():
    data = synthetic_data(S=4, T=T, seed=7)
    one = solve_interior_certified(data, n_workers=1)
    two = solve_interior_certified(data, n_workers=2)
    assert one.objective == pytest.approx(two.objective, rel=1e-6)
    assert not mp.active_children()


def test_fixed_plan_is_kept():
    data = synthetic_data(S=4, T=T, seed=8)
    plan = np.full(T, 15.0)
    sol = solve_interior_certified(replace(data, p_disp_fixed=plan))
    assert np.allclose(sol.p_disp_kw, plan)
    ref = solve_monolithic(replace(data, p_disp_fixed=plan))
    assert sol.objective == pytest.approx(ref.objective, rel=1e-6)
    assert sol.stats.gap_rel <= 1e-4


def test_auto_picks_the_fast_path_by_size():
    data = synthetic_data(S=5, T=T, seed=9)
    assert solve(data).stats.method.startswith("ipm")
    small = synthetic_data(S=2, T=T, seed=9)
    assert solve(small).stats.method.startswith("monolithic")
    assert not mp.active_children()


def test_infeasible_raises_with_family_and_joins_workers():
    bad = [BessParams("B1", 0, 300.0, 150.0, 0.1, 0.9, 0.95),  # terminal SoC >= 0.95 > max
           BessParams("B2", 1, 25.0, 25.0, 0.1, 0.9, 0.5)]
    data = synthetic_data(S=4, T=T, seed=4, bess=bad)
    with pytest.raises(SolverError) as err:
        solve_interior_certified(data, n_workers=2)
    assert err.value.family == "soc_terminal"
    assert not mp.active_children()


def test_warm_start_certificate_is_valid_and_skips_the_ipm_when_tight():
    """The previous plan and multipliers: on the same LP they certify it without an interior
    point; on a changed LP (as between LOPF iterations) their bounds still bracket the optimum,
    and when the gap is too wide the interior point runs and reaches the optimum."""
    d = synthetic_data(S=5, T=T, seed=2)
    first = solve_interior_certified(d, n_workers=1)
    assert first.duals is not None and first.duals.shape == (5, T)
    same = solve_interior_certified(d, n_workers=1, warm=(first.p_disp_kw, first.duals))
    assert [h[0] for h in same.stats.history] == [0]  # certified, no interior point run
    assert same.objective == pytest.approx(first.objective, rel=1e-6)
    g = d.grid
    d2 = replace(d, grid=replace(g, p0_c=g.p0_c * 1.002, dp0_dp=g.dp0_dp * 1.001))
    ref = solve_monolithic(d2).objective
    warm = solve_interior_certified(d2, n_workers=1, warm=(first.p_disp_kw, first.duals))
    ub0, lb0 = warm.stats.history[0][1:3]
    assert lb0 <= ref + 1e-6 * abs(ref) and ub0 >= ref - 1e-6 * abs(ref)
    assert len(warm.stats.history) >= 2  # the warm gap was too wide: the IPM ran
    assert warm.objective == pytest.approx(ref, rel=1e-5)


def test_interior_point_failure_falls_back_to_the_exact_simplex(caplog):
    """An interior point that stops early (here: an iteration limit of 3) never returns an
    uncertified plan: the whole LP is solved by HiGHS simplex instead, and the log says so."""
    data = synthetic_data(S=4, T=T, seed=6)
    ref = solve_monolithic(data)
    with caplog.at_level("WARNING", logger="evdispatch.controller.dayahead.lp"):
        sol = solve_interior_certified(data, n_workers=2, ipm_settings={"max_iter": 3})
    assert "MaxIterations" in sol.stats.method and sol.stats.method.startswith("monolithic")
    assert "interior point status 'MaxIterations'" in caplog.text
    assert sol.objective == pytest.approx(ref.objective, rel=1e-9)
    _assert_feasible(data, sol)
    assert not mp.active_children()


def test_a_point_stopped_near_the_optimum_is_certified_exactly(caplog):
    """An interior point that reaches its iteration limit close to the optimum (the crawl
    PIQP shows with a binding GCP cap) is not thrown away: the uncertified iteration uses it
    as it is, and its certificate returns the exact optimum. One stopped far from the optimum
    (limit 3) stays a failure."""
    data = _gcp_limited()
    ref = solve_monolithic(data)
    lp_, _lo, _hi = stacked_problem(data)
    status, *_rest, n_full = ipm(lp_, 1e-6)
    assert status == "Solved" and n_full > 6
    assert ipm(lp_, 1e-6, max_iter=3)[0] == "MaxIterations"  # the gap is still wide
    assert ipm(lp_, 1e-6, max_iter=n_full - 2)[0] == "Stopped"
    with caplog.at_level("INFO", logger="evdispatch.controller.dayahead.lp"):
        sol = solve(data, method="interior", certify=False, ipm_tol=1e-6,
                    ipm_max_iter=n_full - 2)
    assert "stopped at its iteration limit" in caplog.text
    assert sol.stats.status == "Interior" and sol.stats.iterations == n_full - 2
    assert sol.objective == pytest.approx(ref.objective, rel=1e-2)
    exact = solve_interior_certified(data, n_workers=2, ipm_max_iter=n_full - 2)
    assert exact.stats.history[0][3] == n_full - 2  # its first round: the stopped point
    assert exact.stats.status == "Optimal" and exact.stats.gap_rel <= 1e-4
    assert exact.objective == pytest.approx(ref.objective, rel=1e-4)
    _assert_feasible(data, exact)
    assert not mp.active_children()


def _gcp_limited(S=4, seed=1, s_max_kva=30.0):
    """A GCP transformer that the EV charging would overload: its polygon rows bind."""
    data = synthetic_data(S=S, T=T, seed=seed)
    return replace(data, grid=replace(data.grid, gcp_s_max_kva=s_max_kva))


def _pf_limited(S=4, seed=1, pf_min=0.98):
    """A minimum GCP power factor that binds: its lazy rows are found by the interior point."""
    data = synthetic_data(S=S, T=T, seed=seed)
    return replace(data, grid=replace(data.grid, gcp_pf_min=pf_min))


@pytest.mark.parametrize("name", ["base", "gcp_limited", "pf_limited"])
@pytest.mark.parametrize("ipm_tol", [1e-6, IPM_TOL])
def test_interior_point_alone_is_near_optimal_and_its_certificate_is_exact(name, ipm_tol):
    """``certify=False`` stops at the interior point (the intermediate LOPF iterations): its
    objective is within the interior-point tolerance of the optimum and the lazy rows it
    violated were added; certifying it needs no further interior point and returns the
    exact, feasible optimum, also from the looser tolerance of the LOPF loop's interior
    points that may be certified (``plan.IPM_TOL``)."""
    data = {"base": INSTANCES["base"], "gcp_limited": _gcp_limited,
            "pf_limited": _pf_limited}[name]()
    ref = solve_monolithic(data)
    sol = solve(data, method="interior", certify=False, ipm_tol=ipm_tol)
    assert sol.stats.status == "Interior" and np.isnan(sol.stats.gap_rel)
    assert sol.duals.shape == (data.n_scenarios, T)
    assert sol.objective == pytest.approx(ref.objective, rel=max(1e-4, 10 * ipm_tol))
    for s, (blk, x) in enumerate(zip(sol.blocks, sol.x, strict=True)):
        viol = max_violation(data, s, blk, x)
        assert max(viol.values()) <= max(1e-4, ipm_tol) * 150.0  # the tolerance, in kVA
    if name == "gcp_limited":  # the polygon's vertex faces are base rows: one round
        assert [h[0] for h in sol.stats.history] == [1]
    if name == "pf_limited":
        assert sol.stats.lazy_rows["gcp_pf"] > 0
        assert [h[0] for h in sol.stats.history] == [1, 2]  # re-solved with those rows
    exact = certify(data, sol, n_workers=2)
    assert [h[0] for h in exact.stats.history] == [0]  # the interior point's plan certified
    assert exact.stats.status == "Optimal" and exact.stats.gap_rel <= 1e-4
    assert exact.objective == pytest.approx(ref.objective, rel=1e-4)
    _assert_feasible(data, exact)
    again = certify(data, exact)  # a certified solution is returned as it is: no new round
    assert again.stats.history == exact.stats.history
    assert np.array_equal(again.p_disp_kw, exact.p_disp_kw) and again.objective == exact.objective
    assert not mp.active_children()


def test_certificate_of_a_loose_interior_point_falls_back_to_a_tighter_one():
    """An interior point stopped far too early (tolerance 0.1): its certificate does not
    close, so certifying it runs a tighter interior point and still returns the exact
    optimum (a loose tolerance costs time, never exactness)."""
    data = INSTANCES["base"]()
    ref = solve_monolithic(data)
    sol = solve(data, method="interior", certify=False, ipm_tol=0.1)
    exact = certify(data, sol, n_workers=2)
    rounds = [h[0] for h in exact.stats.history]
    assert rounds[0] == 0 and len(rounds) >= 2  # the warm certificate, then interior points
    assert exact.stats.history[0][1] - exact.stats.history[0][2] > 1e-4 * abs(ref.objective)
    assert exact.stats.status == "Optimal" and exact.stats.gap_rel <= 1e-4
    assert exact.objective == pytest.approx(ref.objective, rel=1e-4)
    _assert_feasible(data, exact)
    assert not mp.active_children()


def test_binding_gcp_rows_enter_the_plan_multipliers():
    """The GCP polygon rows contain the plan's columns: their duals are part of the plan
    copies' multipliers. With them the certificate closes in two rounds (with the tracking
    rows' duals alone its lower bound stalled 9 % below the optimum)."""
    data = _gcp_limited()
    ref = solve_monolithic(data)
    sol = solve_interior_certified(data, n_workers=1)
    assert sol.stats.status == "Optimal" and sol.stats.gap_rel <= 1e-4
    assert len(sol.stats.history) <= 3
    assert sol.stats.lower_bound == pytest.approx(ref.objective, rel=1e-4)
    _assert_feasible(data, sol)


def test_interior_solve_that_fails_returns_a_certified_solution(caplog):
    """An interior point that stops early in an uncertified solve (iteration limit 3) is not
    used as an operating point: the LP is solved with the certificate instead, logged."""
    data = synthetic_data(S=4, T=T, seed=6)
    with caplog.at_level("WARNING", logger="evdispatch.controller.dayahead.lp"):
        sol = solve(data, method="interior", certify=False, ipm_settings={"max_iter": 3})
    assert "interior point status 'MaxIterations'" in caplog.text
    assert sol.stats.status == "Optimal"
    assert sol.objective == pytest.approx(solve_monolithic(data).objective, rel=1e-4)
    assert not mp.active_children()


def test_interior_rounds_exhausted_keep_the_duals_of_the_rows_solved(caplog):
    """When the interior point still violates grid rows after its last round, those rows are
    left to the certificate (logged), the multipliers are those of the LP actually solved,
    and the certificate still returns the exact optimum with every row."""
    data = _pf_limited()
    with caplog.at_level("WARNING", logger="evdispatch.controller.dayahead.lp"):
        sol = solve(data, method="interior", certify=False, max_rounds=1)
    assert "lazy rows still violated after 1 interior-point rounds" in caplog.text
    assert sol.stats.status == "Interior" and sol.stats.lazy_rows["gcp_pf"] == 0
    assert sol.duals.shape == (data.n_scenarios, T)
    exact = certify(data, sol, n_workers=2)
    assert exact.stats.status == "Optimal" and exact.stats.gap_rel <= 1e-4
    assert exact.objective == pytest.approx(solve_monolithic(data).objective, rel=1e-4)
    _assert_feasible(data, exact)
    assert not mp.active_children()


def test_certificate_reuses_the_blocks_of_its_own_data_only():
    """``certify`` reuses the interior point's scenario blocks when it was solved from the
    very same data object, and builds them from any other: certifying the interior point of
    one LP against a changed LP gives the changed LP's optimum, with its rows, not the
    first one's; the certified optimum of an equal copy is the same either way."""
    data = INSTANCES["base"]()
    sol = solve(data, method="interior", certify=False, ipm_tol=IPM_TOL)
    same = certify(data, sol, n_workers=1)
    other = certify(replace(data), sol, n_workers=1)
    assert same.objective == pytest.approx(other.objective, rel=1e-9)
    assert same.stats.n_rows == other.stats.n_rows == sum(b.a.shape[0] for b in sol.blocks)
    g = data.grid
    changed = replace(data, grid=replace(g, p0_c=g.p0_c * 1.3))
    got = certify(changed, sol, n_workers=1)
    assert got.objective == pytest.approx(solve_monolithic(changed).objective, rel=1e-4)
    assert got.objective != pytest.approx(same.objective, rel=1e-4)
    for s, blk in enumerate(got.blocks):
        assert np.array_equal(blk.row_lo, build_block(changed, s).row_lo)
    _assert_feasible(changed, got)


def test_a_first_solve_starts_from_the_basis_of_a_scenario_of_the_same_structure():
    """Scenarios with the same EV windows share their structure: the optimal basis of one's
    first solve is accepted as the start of the next, which reaches the same optimum as a
    cold start (the simplex iterations it saves: ``python -m benchmarks.dayahead_lp
    --warm-start``); a basis is only taken before the first solve."""
    from evdispatch.controller.dayahead.lp import ScenarioSolver, p_disp_bounds

    data = synthetic_data(S=3, T=T, seed=2, n_ev_scen=1)  # one EV scenario: same windows
    p = 0.5 * np.add(*p_disp_bounds(data))
    first = ScenarioSolver(data, 0)
    first.solve(p)
    cold, warm = ScenarioSolver(data, 1), ScenarioSolver(data, 1)
    assert warm.structure == first.structure and first.first_basis is not None
    assert warm.start_from(first.first_basis)
    _, obj_cold, _ = cold.solve(p)
    _, obj_warm, _ = warm.solve(p)
    assert obj_warm == pytest.approx(obj_cold, rel=1e-9)
    assert not warm.start_from(first.first_basis)  # only before the first solve
    other = synthetic_data(S=2, T=T, seed=2, n_ev_scen=2)  # other EV windows: other structure
    assert ScenarioSolver(other, 1).structure != first.structure
