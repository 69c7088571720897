"""The whole stacked LP in one HiGHS model, and the diagnosis of an infeasible LP.

For small instances, tests and the reference optimum; also the fallback when the interior
point gives up.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from evdispatch.controller.dayahead.lp import highs
from evdispatch.controller.dayahead.lp.block import build_block
from evdispatch.controller.dayahead.lp.data import LAZY_FAMILIES, ProblemData, TrustRegion
from evdispatch.controller.dayahead.lp.lazy import all_lazy_rows
from evdispatch.controller.dayahead.lp.solution import LpSolution, SolveStats
from evdispatch.controller.dayahead.lp.stacked import StackedLp
from evdispatch.errors import SolverError


def _solve_monolithic_raw(data, check=True, lazy=True, options=None, full_rows=False):
    T = data.n_slots
    S = data.n_scenarios
    t0 = time.perf_counter()
    blocks = [build_block(data, s) for s in range(S)]
    extra = ([all_lazy_rows(data, s, b) for s, b in enumerate(blocks)]
             if (full_rows or not lazy) else None)
    lp = StackedLp.of(blocks, T, extra)
    stats = SolveStats(method="monolithic" + ("" if extra is not None else "+lazy"))
    stats.build_s = time.perf_counter() - t0
    h = highs.new_highs(options)
    highs.pass_lp(h, lp.a, lp.row_lo, lp.row_hi, lp.c, lp.col_lo, lp.col_hi)
    lazy_count = {f: 0 for f in LAZY_FAMILIES}
    t1 = time.perf_counter()
    for _round in range(50):
        status = highs.run(h)
        if not highs.optimal(status):
            stats.status = status
            if not check:
                raise SolverError(status, status=status)
            _raise_infeasible(data, status, "(monolithic)")
        x = np.asarray(h.getSolution().col_value)
        objective = float(h.getInfo().objective_function_value)
        if extra is not None:
            break
        new = lp.lazy_rows(data, lp.split(x), lazy_count, only_if_violated=True)
        for _s, mm, lo_, hi_ in new:
            highs.add_rows(h, mm, lo_, hi_)
        stats.iterations += 1
        if not new:
            break
    stats.solve_s = time.perf_counter() - t1
    stats.status = status
    stats.objective = objective
    stats.lower_bound = stats.objective
    stats.gap_rel = 0.0
    stats.n_cols = int(h.getNumCol())
    stats.n_rows = int(h.getNumRow())
    stats.nnz = int(h.getNumNz())
    stats.lazy_rows = lazy_count
    return LpSolution(x[:T].copy(), lp.split(x), blocks, stats.objective, stats)


def solve_monolithic(data: ProblemData, lazy: bool = True, options: dict | None = None
                     ) -> LpSolution:
    """Solve the whole scenario LP at once (lazy rows by default, ``lazy=False``: all rows).

    Raises
    ------
    SolverError
        if HiGHS does not report an optimal solution; ``family`` names the constraint family
        without which the problem becomes feasible (when one is found).
    """
    return _solve_monolithic_raw(data, check=True, lazy=lazy, options=options)


def diagnose_infeasible(data: ProblemData, method: str = "monolithic") -> str | None:
    """Find the constraint family whose removal makes the LP feasible (None if not found)."""
    candidates = ("voltage", "current", "gcp_polygon", "gcp_pf", "soc_terminal", "station_limit",
                  "soc_bounds", "bess_polygon")
    for fam in candidates:
        trial = replace(data, disabled=frozenset(set(data.disabled) | {fam}))
        try:
            _solve_monolithic_raw(trial, check=False)
        except SolverError:
            continue
        return fam
    return None


def _raise_infeasible(data: ProblemData, status: str, where: str):
    fam = (diagnose_infeasible(data)
           if status in ("Infeasible", "Primal infeasible or unbounded") else None)
    hint = f"; the LP becomes feasible without the '{fam}' constraints" if fam else ""
    raise SolverError(f"day-ahead LP {where}: HiGHS status '{status}'{hint}", family=fam,
                      status=status)


def scenario_data(data: ProblemData, s: int) -> ProblemData:
    """The one-scenario instance of scenario ``s`` (weight one), e.g. for diagnostics."""
    g = data.grid
    sl = slice(s, s + 1)
    arrays = {k: (v[sl] if isinstance(v, np.ndarray) and v.ndim >= 2 else v)
              for k, v in g.__dict__.items() if k not in ("v_min_pu", "v_max_pu", "i_max_a")}
    trust = (None if data.trust is None
             else TrustRegion([data.trust.center[s]], data.trust.frac))
    return replace(data, weights=np.ones(1), ev=[data.ev[s]], grid=replace(g, **arrays),
                   trust=trust)


def raise_scenario_infeasible(data, pool=None, s=None, status="Infeasible"):
    """Close the workers (if any), find an infeasible scenario (if not given) and raise
    SolverError."""
    if pool is not None:
        pool.close()
    if s is None:
        for k in range(data.n_scenarios):
            one = scenario_data(data, k)
            try:
                _solve_monolithic_raw(one, check=False)
            except SolverError:
                s = k
                break
    if s is None:
        raise SolverError("day-ahead LP infeasible (interior point) but no scenario alone is",
                          status=status)
    one = scenario_data(data, s)
    fam = diagnose_infeasible(one)
    hint = f"; it becomes feasible without the '{fam}' constraints" if fam else ""
    raise SolverError(f"day-ahead LP: scenario {s} is infeasible{hint}", family=fam,
                      status=status)
