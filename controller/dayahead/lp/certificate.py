"""An exact certificate of an interior point's plan from the scenario LPs alone.

The scenario LPs with the plan fixed sum to the objective of a feasible point (an upper
bound). The lower bound is the interior point's own dual bound
(:func:`~evdispatch.controller.dayahead.lp.interior.dual_bound`, no solve) when that closes
the gap, and otherwise the Lagrangian of the plan copies, priced with the interior point's
multipliers (a second solve of every scenario LP). :func:`solve_interior_certified` alternates interior points on the whole
stacked LP and certificates until the gap closes.
"""

from __future__ import annotations

import contextlib
import logging
import time

import numpy as np

from evdispatch.controller.dayahead.lp import highs
from evdispatch.controller.dayahead.lp.block import Block, build_block
from evdispatch.controller.dayahead.lp.data import LAZY_FAMILIES, ProblemData
from evdispatch.controller.dayahead.lp.interior import (
    IPM_MAX_ITER_RETRY,
    clip_multipliers,
    dual_bound,
    ipm,
    plan_and_multipliers,
    plan_box,
    stacked_problem,
)
from evdispatch.controller.dayahead.lp.monolithic import raise_scenario_infeasible, solve_monolithic
from evdispatch.controller.dayahead.lp.scenario import ScenarioPool
from evdispatch.controller.dayahead.lp.solution import LpSolution, SolveStats

log = logging.getLogger(__name__)

#: Worker processes of the scenario LPs (:func:`solve_interior_certified`'s default).
N_WORKERS = 2
#: Certify with the interior point's dual bound when it closes the gap (False: always the
#: priced scenario LPs, the previous method; :func:`solve_interior_certified`'s default).
DUAL_BOUND = True


def _certificate(data, pool, p, mu, p_lo, p_hi, lb_dual: float = -np.inf,
                 tol_rel: float = 0.0) -> tuple[float, float]:
    """Exact bounds at plan ``p`` with multipliers ``mu`` (S, T): (upper, lower).

    Upper: the scenario LPs with the plan fixed. Lower: ``lb_dual`` (a bound already known,
    e.g. :func:`~evdispatch.controller.dayahead.lp.interior.dual_bound` of the interior
    point) when it closes the gap to ``tol_rel``; otherwise also the Lagrangian of the plan
    copies, ``sum_s min (f_s + mu_s . p_s) + min_p (-sum_s mu_s) . p`` over the box
    [p_lo, p_hi] (a second solve of every scenario LP), and the larger of the two.
    """
    up = pool.upper(p)
    _raise_if_not_optimal(data, pool, up)
    ub = float(sum(r[2] for r in up))
    if ub - lb_dual <= tol_rel * max(abs(ub), 1.0):
        return ub, lb_dual
    low = pool.lower(mu, p_lo, p_hi)
    _raise_if_not_optimal(data, pool, low)
    r_sum = mu.sum(0)
    lb = float(sum(r[2] for r in low)) - float(np.sum(np.where(r_sum > 0, r_sum * p_hi,
                                                               r_sum * p_lo)))
    return ub, max(lb, lb_dual)


def _raise_if_not_optimal(data, pool, res) -> None:
    bad = [r for r in res if not highs.optimal(r[1])]
    if bad:
        raise_scenario_infeasible(data, pool, bad[0][0], bad[0][1])


def solve_interior_certified(
    data: ProblemData,
    tol_rel: float = 1e-4,
    max_rounds: int = 6,
    n_workers: int = N_WORKERS,
    ipm_tol: float = 1e-6,
    ipm_settings: dict | None = None,
    options: dict | None = None,
    progress=None,
    warm: tuple | None = None,
    warm_tol_rel: float | None = None,
    warm_lb: float = -np.inf,
    blocks: list[Block] | None = None,
    pool: ScenarioPool | None = None,
    use_dual_bound: bool | None = None,
    ipm_max_iter: int | None = None,
) -> LpSolution:
    """Interior point on the whole LP, then an exact certificate from the scenario LPs.

    1. The stacked LP (base rows plus the lazy rows found so far) is solved by PIQP's
       interior point: a near-optimal plan ``p`` and the multipliers ``mu_s`` of the plan
       copies (:func:`~evdispatch.controller.dayahead.lp.interior.plan_and_multipliers`).
    2. Every scenario LP is solved exactly by HiGHS with the plan fixed at ``p`` (lazy rows
       added until every row of the full LP holds): their sum is the objective of a feasible
       point, the upper bound ``U``.
    3. With these ``mu_s`` the Lagrangian of the copies ``p_s = p`` gives the lower bound
       ``L = sum_s min_{x_s, p_s} (f_s + mu_s . p_s) + min_p (-sum_s mu_s) . p`` over the
       box of :func:`~evdispatch.controller.dayahead.lp.interior.p_disp_bounds` (it contains
       an optimal plan), each scenario term solved exactly by HiGHS (warm, from step 2's
       basis). These solves are skipped when the interior point's own dual bound
       (:func:`~evdispatch.controller.dayahead.lp.interior.dual_bound`, weak duality on the
       stacked LP, no solve) already closes the gap.

    Stop when ``(U - L) <= tol_rel * max(|U|, 1)``; otherwise the lazy rows violated by the
    interior point are added and the tolerance tightened (at most ``max_rounds`` rounds).

    Parameters
    ----------
    tol_rel : certified relative gap.
    n_workers : processes over which the scenario LPs are split (1: in this process).
    ipm_tol : initial interior-point tolerance (residuals and duality gap).
    ipm_settings : further ``piqp.Settings`` attributes.
    progress : callable(round, upper, lower), called after each round.
    warm : (plan (T,), duals (S, T)) of a nearby LP (e.g. the previous LOPF iteration's
        ``LpSolution.p_disp_kw`` and ``.duals``): they are certified first, and when their
        gap is within ``warm_tol_rel`` (default ``tol_rel``) no interior point is run (and
        the stacked LP is not built).
    warm_lb : a lower bound of this LP already known with ``warm`` (e.g. the
        :func:`~evdispatch.controller.dayahead.lp.interior.dual_bound` of the interior point
        that gave it); -inf: none.
    blocks : the scenario blocks of ``data`` if already built (e.g. by the interior point
        that gave ``warm``).
    pool : a :class:`~evdispatch.controller.dayahead.lp.scenario.ScenarioPool` of ``data``
        (and ``blocks``) already started, e.g. beside the interior point that gave ``warm``;
        the caller closes it. None: one is started here (``n_workers``) and closed.
    use_dual_bound : take the interior point's dual bound (and ``warm_lb``) as the lower
        bound when it closes the gap (None: :data:`DUAL_BOUND`); the plan is the same
        either way.
    ipm_max_iter : the first interior point's iteration limit (None:
        :data:`~evdispatch.controller.dayahead.lp.interior.IPM_MAX_ITER`); a point stopped
        there near the optimum is certified as it is, and should its gap not close, the next
        interior point has :data:`~evdispatch.controller.dayahead.lp.interior.IPM_MAX_ITER_RETRY`.

    Returns
    -------
    LpSolution at the plan ``p``; its columns satisfy every row of the full LP;
    ``stats.gap_rel`` is the certified gap.
    """
    t0 = time.perf_counter()
    use_dual_bound = DUAL_BOUND if use_dual_bound is None else bool(use_dual_bound)
    if not use_dual_bound:
        warm_lb = -np.inf
    if blocks is None:
        blocks = [build_block(data, s) for s in range(data.n_scenarios)]
    box = plan_box(data, blocks)
    run = _Rounds(data, box, SolveStats(method=f"ipm+certificate(workers="
                                              f"{n_workers if pool is None else pool.n_workers})"),
                  tol_rel, progress)
    run.stats.build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    own = pool is None
    got = None
    with (ScenarioPool(data, n_workers, options, blocks) if own
          else contextlib.nullcontext(pool)) as pool:
        wtol = tol_rel if warm_tol_rel is None else warm_tol_rel
        if warm is not None:
            run.warm_round(pool, warm, warm_lb, wtol)
        if not run.closed(wtol):
            run.interior_rounds(pool, blocks, max_rounds, ipm_tol, ipm_settings, ipm_max_iter,
                                use_dual_bound)
        if run.best is not None:
            if not np.array_equal(run.best[0], run.last_p):  # the returned columns: the best's
                pool.upper(run.best[0])
            got = pool.results()
    if got is None:
        # the interior point gave up (iteration limit, numerical trouble) before any plan was
        # certified: the exact simplex on the whole LP, slower but never approximate
        log.warning("day-ahead LP: interior point status '%s'; solving the whole LP with HiGHS "
                    "simplex instead", run.failed)
        sol = solve_monolithic(data, options=options)
        sol.stats.method += f" (interior point: {run.failed})"
        return sol
    stats = run.stats
    stats.solve_s = time.perf_counter() - t1
    ub = run.best[1]
    stats.objective = ub
    stats.gap_rel = (ub - stats.lower_bound) / max(abs(ub), 1.0)
    stats.status = "Optimal" if stats.gap_rel <= max(tol_rel, warm_tol_rel or 0.0) else "gap"
    stats.lazy_rows = {f: run.lazy_count[f] + sum(r[1][f] for r in got) for f in LAZY_FAMILIES}
    stats.n_subsolves = int(sum(r[2] for r in got))
    stats.worker_peak_rss_mb = float(max(r[3] for r in got))
    _count_size(stats, run.lp, blocks, data.n_slots)
    return LpSolution(run.best[0].copy(), [r[0] for r in got], blocks, ub, stats,
                      duals=run.best_mu, source=data)


def _count_size(stats: SolveStats, lp, blocks: list[Block], T: int) -> None:
    """The LP's columns, rows and nonzeros: the stacked LP's as solved, else (no interior
    point ran) the stacked base rows counted from the blocks."""
    if lp is not None:
        stats.n_cols, stats.n_rows, stats.nnz = lp.n_cols, int(lp.a.shape[0]), int(lp.a.nnz)
    else:
        stats.n_cols = T + sum(b.c.size - T for b in blocks)
        stats.n_rows = sum(b.a.shape[0] for b in blocks)
        stats.nnz = sum(b.a.nnz for b in blocks)


class _Rounds:
    """The certificate rounds' state: the best certified plan (plan, upper bound) and its
    multipliers, the lower bound (in ``stats``), the stacked LP once built and its lazy
    rows."""

    def __init__(self, data: ProblemData, box: tuple, stats: SolveStats, tol_rel: float,
                 progress):
        self.data, self.box, self.stats = data, box, stats
        self.tol_rel, self.progress = tol_rel, progress
        self.best = self.best_mu = self.last_p = None
        self.failed = None  # the interior point's status when it gave up
        self.lp = None  # the stacked LP, built for the first interior-point round
        self.lazy_count = {f: 0 for f in LAZY_FAMILIES}
        stats.lower_bound = -np.inf

    def closed(self, tol: float) -> bool:
        return (self.best is not None
                and self.best[1] - self.stats.lower_bound <= tol * max(abs(self.best[1]), 1.0))

    def warm_round(self, pool, warm: tuple, warm_lb: float, wtol: float) -> None:
        """Round 0: certify the plan and multipliers of a nearby LP."""
        p_lo, p_hi = self.box
        p = np.clip(np.asarray(warm[0], float), p_lo, p_hi)
        mu = clip_multipliers(self.data, warm[1])
        t_r = time.perf_counter()
        ub, lb = _certificate(self.data, pool, p, mu, p_lo, p_hi, warm_lb, wtol)
        self.last_p = p
        self.stats.history.append((0, ub, lb, 0, 0.0, time.perf_counter() - t_r))
        self.best, self.best_mu, self.stats.lower_bound = (p.copy(), ub), mu, lb
        if self.progress is not None:
            self.progress(0, ub, lb)

    def interior_rounds(self, pool, blocks, max_rounds: int, ipm_tol: float, ipm_settings,
                        max_iter, use_dual_bound: bool) -> None:
        """Interior point, certificate, lazy rows, until the gap closes or ``max_rounds``."""
        data, stats, (p_lo, p_hi) = self.data, self.stats, self.box
        tol = ipm_tol
        for rnd in range(max_rounds):
            if self.lp is None:
                t_b = time.perf_counter()
                self.lp, _, _ = stacked_problem(data, blocks)
                stats.build_s += time.perf_counter() - t_b
            lp = self.lp
            t_r = time.perf_counter()
            status, x, y, n_it = ipm(lp, tol, ipm_settings, max_iter=max_iter)
            t_ipm = time.perf_counter() - t_r
            stats.iterations += n_it
            if status == "Stopped":
                # near the optimum at the iteration limit: certified as it is; should the
                # gap not close, the next round has PIQP's own limit
                max_iter = IPM_MAX_ITER_RETRY
            elif status != "Solved":
                if status == "PrimalInfeasible":
                    raise_scenario_infeasible(data, pool)
                self.failed = status
                return
            p, mu = plan_and_multipliers(data, lp, x, y, p_lo, p_hi)
            lb_dual = dual_bound(lp, y) if use_dual_bound else -np.inf
            ub, lb = _certificate(data, pool, p, mu, p_lo, p_hi, lb_dual, self.tol_rel)
            self.last_p = p
            stats.history.append((rnd + 1, ub, lb, n_it, t_ipm,
                                  time.perf_counter() - t_r - t_ipm))
            if self.progress is not None:
                self.progress(rnd + 1, ub, lb)
            if self.best is None or ub < self.best[1]:
                self.best, self.best_mu = (p.copy(), ub), mu
            stats.lower_bound = max(stats.lower_bound, lb)
            if self.closed(self.tol_rel):
                return
            new = lp.lazy_rows(data, lp.split(x), self.lazy_count)
            lp.add_rows(new)
            if not new:
                tol = max(tol * 0.01, 1e-12)
