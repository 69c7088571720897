"""Entry points: :func:`solve` by method, :func:`solve_interior` (uncertified) and
:func:`certify`."""

from __future__ import annotations

import logging
import time

import numpy as np

from evdispatch.controller.dayahead.lp.certificate import solve_interior_certified
from evdispatch.controller.dayahead.lp.data import GRID_FAMILIES, LAZY_FAMILIES, ProblemData
from evdispatch.controller.dayahead.lp.interior import (
    dual_bound,
    ipm,
    plan_and_multipliers,
    stacked_problem,
)
from evdispatch.controller.dayahead.lp.monolithic import raise_scenario_infeasible, solve_monolithic
from evdispatch.controller.dayahead.lp.solution import LpSolution, SolveStats

log = logging.getLogger(__name__)

#: The values of ``solve(method=...)`` (and of ``evdispatch plan --method``).
METHODS = ("auto", "monolithic", "interior")
#: Scenario count from which ``solve(method="auto")`` uses the certified interior point.
AUTO_INTERIOR_FROM = 4


def solve_interior(data: ProblemData, ipm_tol: float = 1e-6, max_rounds: int = 6,
                   ipm_settings: dict | None = None, blocks=None,
                   ipm_max_iter: int | None = None) -> LpSolution:
    """PIQP's interior point on the stacked LP alone: a near-optimal, UNCERTIFIED solution.

    For LOPF iterations whose solution only serves as the next linearization point and
    trust-region center (:func:`evdispatch.controller.dayahead.plan.solve_dispatch`
    certifies the last one with :func:`certify`, warm from this plan and these
    multipliers). Lazy rows of the GRID families (voltage, current, GCP polygon and power
    factor) that the interior point violates are added and the LP solved again (at most
    ``max_rounds`` times). The converter polygons are left to the certificate: where the
    battery reactive power is (nearly) free, an interior point (the centre of the optimal
    face) spreads it and crosses some polygon faces, and every such round would cost a whole
    interior point for an operating point whose active powers, SoC and grid rows are right.
    The columns satisfy the base rows and the grid rows within the interior point's
    tolerance ``ipm_tol``, not exactly. ``stats.status`` is "Interior", ``stats.gap_rel``
    NaN, ``stats.lower_bound`` the point's :func:`dual_bound` (it holds for the full LP too);
    ``duals`` are the multipliers of the plan copies. ``blocks``: the scenario blocks of
    ``data`` if already built (e.g. for a :class:`ScenarioPool` started beside this solve).
    ``ipm_max_iter``: the interior point's iteration limit (None:
    :data:`~evdispatch.controller.dayahead.lp.interior.IPM_MAX_ITER`); a point stopped there
    near the optimum is used as it is.
    """
    T = data.n_slots
    t0 = time.perf_counter()
    lp, p_lo, p_hi = stacked_problem(data, blocks)
    stats = SolveStats(method="ipm (uncertified)", status="Interior")
    stats.lazy_rows = {f: 0 for f in LAZY_FAMILIES}
    stats.build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    for rnd in range(max_rounds):
        t_r = time.perf_counter()
        status, x, y, n_it = ipm(lp, ipm_tol, ipm_settings, max_iter=ipm_max_iter)
        stats.iterations += n_it
        stats.history.append((rnd + 1, np.nan, np.nan, n_it, time.perf_counter() - t_r, 0.0))
        if status == "PrimalInfeasible":
            raise_scenario_infeasible(data)
        if status == "Stopped":
            log.info("day-ahead LP: interior point stopped at its iteration limit (%d) near "
                     "the optimum; its point is used as it is", n_it)
        elif status != "Solved":
            log.warning("day-ahead LP: interior point status '%s'; solving the LP with the "
                        "certificate instead", status)
            return solve_interior_certified(data, ipm_max_iter=ipm_max_iter)
        found = {f: 0 for f in LAZY_FAMILIES}
        new = lp.lazy_rows(data, lp.split(x), found, only_if_violated=True,
                           families=GRID_FAMILIES)
        if not new:
            break
        if rnd == max_rounds - 1:  # the point and duals stay those of the rows solved
            log.warning("day-ahead LP: lazy rows still violated after %d interior-point "
                        "rounds (left to the certificate)", max_rounds)
            break
        stats.lazy_rows = {f: stats.lazy_rows[f] + found[f] for f in LAZY_FAMILIES}
        lp.add_rows(new)
    p, mu = plan_and_multipliers(data, lp, x, y, p_lo, p_hi)
    stats.lower_bound = dual_bound(lp, y)  # the certificate may need no exact lower bound
    x = x.copy()
    x[:T] = p
    stats.solve_s = time.perf_counter() - t1
    stats.objective = float(lp.c @ x)
    stats.n_cols, stats.n_rows, stats.nnz = lp.n_cols, int(lp.a.shape[0]), int(lp.a.nnz)
    return LpSolution(p.copy(), lp.split(x), lp.blocks, stats.objective, stats, duals=mu,
                      source=data)


def solve(data: ProblemData, method: str = "auto", certify: bool = True, **kw) -> LpSolution:
    """Solve the dispatch LP: ``monolithic`` (HiGHS simplex on the whole LP), ``interior``
    (:func:`solve_interior_certified`) or ``auto`` (by size).

    ``certify=False`` lets the interior method stop at the interior point
    (:func:`solve_interior`); the monolithic solve is exact anyway.
    """
    if method == "auto":
        method = "monolithic" if data.n_scenarios < AUTO_INTERIOR_FROM else "interior"
    if method == "monolithic":
        return solve_monolithic(data, options=kw.get("options"))
    if method != "interior":
        raise ValueError(f"unknown method '{method}' (expected one of {', '.join(METHODS)})")
    if not certify:
        return solve_interior(data, **{k: v for k, v in kw.items()
                                       if k in ("ipm_tol", "max_rounds", "ipm_settings",
                                                "blocks", "ipm_max_iter")})
    return solve_interior_certified(data, **kw)


def certify(data: ProblemData, sol: LpSolution, **kw) -> LpSolution:
    """The certified solution of ``data`` from an uncertified one (:func:`solve_interior`):
    the certificate at its plan and multipliers; if that gap does not close, the full
    :func:`solve_interior_certified`. Certified solutions are returned as they are. The
    scenario blocks of ``sol`` are reused when it was solved from this very ``data``
    object, and rebuilt otherwise; so is a ``pool`` (``kw``) only for its own ``data``."""
    if sol.stats.status != "Interior":
        return sol
    mine = sol.source is data  # solved from this very data: its blocks and bound hold
    return solve_interior_certified(
        data, warm=(sol.p_disp_kw, sol.duals), blocks=sol.blocks if mine else None,
        warm_lb=sol.stats.lower_bound if mine and np.isfinite(sol.stats.lower_bound)
        else -np.inf, **kw)
