"""PIQP's interior point on the stacked LP, and the plan and multipliers read from it.

The interior point gives a near-optimal plan and the duals of every scenario's rows; the
multipliers of the plan copies built from them certify a lower bound
(:mod:`evdispatch.controller.dayahead.lp.certificate`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from evdispatch.controller.dayahead.lp.block import Block, build_block
from evdispatch.controller.dayahead.lp.data import ProblemData
from evdispatch.controller.dayahead.lp.stacked import StackedLp


def p_disp_bounds(data: ProblemData) -> tuple[np.ndarray, np.ndarray]:
    """Per-slot range [kW] that contains an optimal plan.

    The tracking term is a weighted L1 distance, so an optimal ``p_disp[t]`` lies within the
    range of the achievable GCP powers of the scenarios: no more than the uncontrolled power
    plus every charger and battery at full power, no less than minus the batteries.
    """
    g = data.grid
    up = sum(b.s_kva for b in data.bess) + sum(e.p_max_kw for e in data.evcs)
    dn = sum(b.s_kva for b in data.bess)
    slack = 1.1  # headroom for losses/sensitivities != 1
    lo = g.p0_c.min(0) - slack * dn - 1.0
    hi = g.p0_c.max(0) + slack * up + 1.0
    pm = data.p_disp_max_kw
    return np.maximum(lo, -pm), np.minimum(hi, pm)


def plan_box(data: ProblemData, blocks: list[Block]) -> tuple[np.ndarray, np.ndarray]:
    """The plan's box [p_lo, p_hi]: :func:`p_disp_bounds` (an optimum lies inside), or the
    fixed plan's bounds."""
    T = data.n_slots
    if data.p_disp_fixed is None:
        return p_disp_bounds(data)
    return blocks[0].col_lo[:T].copy(), blocks[0].col_hi[:T].copy()


#: PIQP exit states and the names the caller tests
_PIQP_STATUS = {
    "PIQP_SOLVED": "Solved",
    "PIQP_PRIMAL_INFEASIBLE": "PrimalInfeasible",
    "PIQP_DUAL_INFEASIBLE": "DualInfeasible",
    "PIQP_MAX_ITER_REACHED": "MaxIterations",
    "PIQP_NUMERICS": "Numerics",
    "PIQP_UNSOLVED": "Unsolved",
    "PIQP_INVALID_SETTINGS": "InvalidSettings",
}


#: PIQP's iteration limit (:func:`ipm`'s default). On this LP PIQP converges in 25-50
#: iterations, or else crawls: with a GCP cap binding in many slots it took 239 iterations
#: to 1e-4, while after 40 its dual bound was already within 1e-4 of the optimum. A point
#: stopped at the limit serves as it is: as the next operating point, or certified (the
#: certificate decides; :func:`~.certificate.solve_interior_certified`).
IPM_MAX_ITER = 60
#: The iteration limit of a retry after a stopped point whose certificate did not close
#: (PIQP's own default).
IPM_MAX_ITER_RETRY = 250
#: The largest relative duality gap of a point stopped at the limit that is still certified.
STOPPED_GAP_REL = 1e-2


def ipm(lp: StackedLp, tol, settings=None, max_iter: int | None = None):
    """Solve the LP with PIQP's interior point; return (status, x, row duals of ``a``, iterations).

    PIQP takes variable bounds and two-sided rows as they are (no bound rows in its KKT
    system, unlike a conic solver). The duals of every row use HiGHS' sign convention
    (reduced costs ``c - a^T y``). ``max_iter``: PIQP's iteration limit (None:
    :data:`IPM_MAX_ITER`). ``status`` is "Stopped" when PIQP reached that limit
    with primal and dual residuals within ``tol`` and a relative duality gap within
    :data:`STOPPED_GAP_REL`: a near-optimal point that a certificate can still close.
    """
    import piqp

    lo, hi, c, clo, chi = lp.row_lo, lp.row_hi, lp.c, lp.col_lo, lp.col_hi
    n = lp.a.shape[1]
    eq = np.isfinite(lo) & (lo == hi)
    a = lp.a.tocsr()
    solver = piqp.SparseSolver()
    st = solver.settings
    st.verbose = False
    st.eps_abs = st.eps_rel = tol
    st.eps_duality_gap_abs = st.eps_duality_gap_rel = tol
    st.max_iter = int(IPM_MAX_ITER if max_iter is None else max_iter)
    for k, v in (settings or {}).items():
        setattr(st, k, v)
    solver.setup(sp.csc_matrix((n, n)), np.asarray(c, float), a[eq].tocsc(), hi[eq],
                 a[~eq].tocsc(), lo[~eq], hi[~eq], clo, chi)
    status = _PIQP_STATUS.get(str(solver.solve()).split(".")[-1], "Unknown")
    res = solver.result
    info = res.info
    if (status == "MaxIterations" and info.primal_res <= tol and info.dual_res <= tol
            and info.duality_gap_rel <= STOPPED_GAP_REL):
        status = "Stopped"
    y = np.zeros(a.shape[0])
    y[eq] = -np.asarray(res.y)
    y[~eq] = np.asarray(res.z_l) - np.asarray(res.z_u)
    return status, np.asarray(res.x), y, int(res.info.iter)


def dual_bound(lp: StackedLp, y: np.ndarray) -> float:
    """A lower bound on the LP's optimum from ANY row duals ``y`` (HiGHS signs): the
    Lagrangian dual function, exact arithmetic on the LP's own data, no solve.

    ``min c.x`` over ``row_lo <= a x <= row_hi`` and the column box is at least
    ``sum_i y_i (row_lo_i if y_i > 0 else row_hi_i) + sum_j min over the box of d_j x_j``
    with the reduced costs ``d = c - a^T y`` (weak duality). A dual that prices an infinite
    row bound is set to zero first; a reduced cost that prices an infinite column bound makes
    the bound -inf. The stacked LP without some lazy rows is a relaxation of the full LP, so
    its bound holds for the full LP too; with an interior point's duals the bound is within
    about its tolerance of the optimum.
    """
    y = np.asarray(y, float).copy()
    lo, hi = lp.row_lo, lp.row_hi
    y[((y > 0) & ~np.isfinite(lo)) | ((y < 0) & ~np.isfinite(hi))] = 0.0
    d = np.asarray(lp.c, float) - lp.a.T @ y
    rows = np.where(y > 0, y * np.where(y > 0, lo, 0.0), y * np.where(y < 0, hi, 0.0))
    up = d < 0  # the column goes to its upper bound
    edge = np.where(up, lp.col_hi, lp.col_lo)
    if not np.all(np.isfinite(edge[d != 0])):
        return -np.inf
    return float(rows.sum() + np.dot(d[d != 0], edge[d != 0]))


def plan_and_multipliers(data, lp: StackedLp, x, y, p_lo, p_hi):
    """The plan of an interior point (inside its box) and the multipliers (S, T) of the plan
    copies.

    Scenario s's multiplier of ``p_disp[t]`` is the sum over its rows of row dual times the
    row's coefficient of ``p_disp[t]``: the tracking row, and the GCP polygon and power-factor
    rows where they are in the LP. It is clipped to [-w_s alpha_disp, w_s alpha_disp], the
    range of an optimal multiplier (a plan change can always be absorbed by the tracking
    error at that price).
    """
    T = data.n_slots
    S = data.n_scenarios
    pick = sp.csr_matrix((y, (lp.row_scenario, np.arange(y.size))), shape=(S, y.size))
    return np.clip(x[:T], p_lo, p_hi), clip_multipliers(data, (pick @ lp.a[:, :T]).toarray())


def clip_multipliers(data: ProblemData, mu) -> np.ndarray:
    """Plan-copy multipliers (S, T) clipped to [-w_s alpha_disp, w_s alpha_disp]."""
    w_disp = np.asarray(data.weights, float)[:, None] * data.alphas.disp
    return np.clip(np.asarray(mu, float), -w_disp, w_disp)


def stacked_problem(data: ProblemData, blocks: list[Block] | None = None
                    ) -> tuple[StackedLp, np.ndarray, np.ndarray]:
    """The stacked LP of the base rows for the interior point, with the plan's columns boxed
    to [p_lo, p_hi] (:func:`plan_box`); returns (LP, p_lo, p_hi). ``blocks``: the scenario
    blocks of ``data`` if already built."""
    if blocks is None:
        blocks = [build_block(data, s) for s in range(data.n_scenarios)]
    lp = StackedLp.of(blocks, data.n_slots)
    p_lo, p_hi = plan_box(data, blocks)
    lp.col_lo[: data.n_slots], lp.col_hi[: data.n_slots] = p_lo, p_hi
    return lp, p_lo, p_hi
