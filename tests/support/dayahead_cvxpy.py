"""The day-ahead dispatch LP written a second time, with cvxpy expressions.

Benchmark peer and test oracle of :mod:`evdispatch.controller.dayahead.lp`: the same optimization
(paper Sec. III-B, the objective scaling of the ``ProblemData`` docstring) built from
:class:`ProblemData` alone, with EVERY row of the full problem (converter and GCP polygons,
voltage, current and power-factor rows; no lazy rows). Absolute values are written as
``cp.abs``/``cp.pos`` and left to cvxpy's canonicalization, the BESS power is one signed
variable and the SoCs are cumulative sums, so it shares no assembly code with ours.

Sign convention: load convention (positive = consuming, ``soc_t = soc_{t-1} + p_t dt_h / E``).
"""

from __future__ import annotations

import time

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from evdispatch.controller.dayahead.lp import ProblemData


def polygon_faces(n_sides: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals (n, 2) and offsets (n,) of the regular polygon inscribed in the
    circle of ``radius`` with a vertex at angle 0 (derived from its vertices)."""
    ang = 2 * np.pi * np.arange(n_sides) / n_sides
    vert = radius * np.stack([np.cos(ang), np.sin(ang)], 1)
    edge = np.roll(vert, -1, axis=0) - vert
    normal = np.stack([edge[:, 1], -edge[:, 0]], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return normal, np.einsum("ij,ij->i", normal, vert)


def _block_diag(coef: np.ndarray) -> sp.csr_matrix:
    """(T, n_x, n_c) per-slot coefficients -> (T n_x, T n_c) block-diagonal matrix (t-major)."""
    T, nx, nc = coef.shape
    t, i, c = np.indices(coef.shape).reshape(3, -1)
    m = sp.csr_matrix((coef.ravel(), (t * nx + i, t * nc + c)), shape=(T * nx, T * nc))
    m.eliminate_zeros()
    return m


def _in_polygon(p, q, n_sides: int, radius: float) -> cp.Constraint:
    normal, offset = polygon_faces(n_sides, radius)
    return normal @ cp.vstack([p, q]) <= np.repeat(offset[:, None], p.shape[0], axis=1)


def _affine(const, coef_p, coef_q, p_vec, q_vec):
    """``const + dX/dP P + dX/dQ Q`` for a grid quantity, t-major (T n_x,) expression."""
    return _block_diag(coef_p) @ p_vec + _block_diag(coef_q) @ q_vec + const.ravel()


def build_cvxpy(data: ProblemData) -> tuple[cp.Problem, cp.Variable]:
    """The full dispatch LP as a cvxpy problem and its ``p_disp`` [kW] variable."""
    if data.disabled:
        raise ValueError("the cvxpy peer models the full problem (no disabled families)")
    T, S, dt_h = data.n_slots, data.n_scenarios, data.dt_h
    g, al = data.grid, data.alphas
    n_c = g.dp0_dp.shape[2]
    n_b = len(data.bess)
    n_sides = data.polygon_sides

    p_disp = cp.Variable(T, name="p_disp")
    if data.p_disp_fixed is not None:
        cons = [p_disp == np.asarray(data.p_disp_fixed, float)]
    else:
        cons = [p_disp >= -data.p_disp_max_kw, p_disp <= data.p_disp_max_kw]

    e_kwh = np.array([b.e_kwh for b in data.bess])
    s_kva = np.array([b.s_kva for b in data.bess])
    soc_init = np.array([b.soc_init for b in data.bess])
    soc_min = np.tile([b.soc_min for b in data.bess], (T, 1))
    soc_max = np.tile([b.soc_max for b in data.bess], (T, 1))
    # (T n_c, T n_b) placement of vec(p_bess) (column-major: index b T + t) on (t, bus)
    tb, bb = np.meshgrid(np.arange(T), np.arange(n_b), indexing="ij")
    bus_b = np.array([b.bus for b in data.bess], int)
    place_b = sp.csr_matrix(
        (np.ones(T * n_b), ((tb * n_c + bus_b[bb]).ravel(), (bb * T + tb).ravel())),
        shape=(T * n_c, T * n_b),
    )

    expected = 0
    for s in range(S):
        cost = 0
        p_vec = np.zeros(T * n_c)
        q_vec = np.zeros(T * n_c)
        if n_b:
            pb = cp.Variable((T, n_b), name=f"p_bess{s}")
            qb = cp.Variable((T, n_b), name=f"q_bess{s}")
            soc = cp.cumsum(pb, axis=0) @ np.diag(dt_h / e_kwh) + np.tile(soc_init, (T, 1))
            cons += [soc >= soc_min, soc <= soc_max, pb <= s_kva, pb >= -s_kva,
                     qb <= s_kva, qb >= -s_kva]
            if data.bess_soc_terminal:
                ref = data.bess_soc_terminal_ref
                floor = soc_init if ref is None else np.clip(ref, soc_min[0], soc_max[0])
                cons.append(soc[T - 1, :] >= floor)
            cons += [_in_polygon(pb[:, b], qb[:, b], n_sides, s_kva[b]) for b in range(n_b)]
            cost += al.bess * cp.sum(cp.abs(pb)) + al.bess_q * cp.sum(cp.abs(qb))
            p_vec = place_b @ cp.vec(pb, order="F") + p_vec
            q_vec = place_b @ cp.vec(qb, order="F") + q_vec

        wins = data.ev[s]
        if wins:
            n = np.array([w.k1 - w.k0 for w in wins])
            start = np.concatenate([[0], np.cumsum(n)])
            N = int(start[-1])
            j_of = np.repeat(np.arange(len(wins)), n)  # window of each EV column
            t_of = np.concatenate([np.arange(w.k0, w.k1) for w in wins])
            st_of = np.array([w.station for w in wins])[j_of]
            pe = cp.Variable(N, name=f"p_ev{s}")
            cons += [pe >= 0, pe <= np.concatenate([np.asarray(w.p_max_kw, float) for w in wins])]
            e_ev = np.array([w.e_kwh for w in wins])
            soc_arr = np.array([w.soc_arrival for w in wins])
            soc_tgt = np.array([w.soc_target for w in wins])
            energy = sp.csr_matrix((np.full(N, dt_h), (j_of, np.arange(N))), shape=(len(wins), N))
            soc_dep = sp.diags(1.0 / e_ev) @ (energy @ pe) + soc_arr
            cons.append(soc_dep <= np.maximum(1.0, soc_arr))
            # the EV terms' scalings: ours (kWh short per slot) or the paper's (3600 / dt per
            # unit of SoC, per plug, times 1/|Omega|)
            n_plugs = np.array([max(data.evcs[w.station].n_plugs, 1) for w in wins])
            per_soc = (e_ev if data.ev_shortfall_cost == "energy" else np.ones(len(wins))) / dt_h
            if data.ev_shortfall_per_plug:
                per_soc = per_soc / n_plugs
            al_ev = al.evcs * data.ev_cost_scale
            cost += al_ev * cp.sum(cp.multiply(per_soc, cp.pos(soc_tgt - soc_dep)))
            # power steps of each window padded with 0 before arrival and after departure:
            # n_j + 1 rows per window, row r of window j is p_r - p_{r-1}
            rows, cols, vals = [], [], []
            for j in range(len(wins)):
                r0 = start[j] + j
                idx = np.arange(n[j])
                rows += [r0 + idx, r0 + idx + 1]
                cols += [start[j] + idx, start[j] + idx]
                vals += [np.ones(n[j]), -np.ones(n[j])]
            steps = sp.csr_matrix(
                (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                shape=(N + len(wins), N),
            )
            w_step = np.repeat(1.0 / ((T - 1) * n_plugs), n + 1)
            cost += al_ev * cp.sum(cp.multiply(w_step, cp.abs(steps @ pe)))
            bus_of = np.array([data.evcs[k].bus for k in st_of], int)
            place_e = sp.csr_matrix((np.ones(N), (t_of * n_c + bus_of, np.arange(N))),
                                    shape=(T * n_c, N))
            p_vec = place_e @ pe + p_vec
            n_st = len(data.evcs)
            station = sp.csr_matrix((np.ones(N), (st_of * T + t_of, np.arange(N))),
                                    shape=(n_st * T, N))
            cons.append(station @ pe <= np.repeat([e.p_max_kw for e in data.evcs], T))

        p0 = _affine(g.p0_c[s], g.dp0_dp[s][:, None, :], g.dp0_dq[s][:, None, :], p_vec, q_vec)
        q0 = _affine(g.q0_c[s], g.dq0_dp[s][:, None, :], g.dq0_dq[s][:, None, :], p_vec, q_vec)
        cost += al.disp * cp.sum(cp.abs(p_disp - p0)) + al.q * cp.sum(cp.abs(q0))
        if np.isfinite(g.gcp_s_max_kva):
            cons.append(_in_polygon(p0, q0, n_sides, g.gcp_s_max_kva))
        if g.gcp_pf_min > 0:
            ref = g.p0_sign[s] if g.p0_sign is not None else g.p0_c[s]
            sgn = np.where(np.sign(ref) == 0, 1.0, np.sign(ref))
            tan_phi = np.tan(np.arccos(g.gcp_pf_min))
            cons.append(cp.abs(q0) <= tan_phi * cp.multiply(sgn, p0))
        if g.v_c is not None:
            v = _affine(g.v_c[s], g.dv_dp[s], g.dv_dq[s], p_vec, q_vec)
            n_v = g.v_c.shape[2]
            if g.v_min_pu is not None:
                cons.append(v >= np.tile(np.broadcast_to(g.v_min_pu, (n_v,)), T))
            if g.v_max_pu is not None:
                cons.append(v <= np.tile(np.broadcast_to(g.v_max_pu, (n_v,)), T))
        if g.i_c is not None and g.i_max_a is not None:
            i_max = np.tile(np.broadcast_to(g.i_max_a, (g.i_c.shape[2],)), T)
            fin = np.flatnonzero(np.isfinite(i_max))
            if fin.size:
                i = _affine(g.i_c[s], g.di_dp[s], g.di_dq[s], p_vec, q_vec)
                cons.append(i[fin] <= i_max[fin])
        expected += float(data.weights[s]) * cost

    return cp.Problem(cp.Minimize(expected), cons), p_disp


def solve_cvxpy(data: ProblemData, solver: str = "HIGHS", solver_options: dict | None = None
                ) -> dict:
    """Build and solve the LP with cvxpy.

    Parameters
    ----------
    solver : a cvxpy solver name.
    solver_options : options of the solver (for HiGHS its option names, e.g. ``time_limit``).

    Returns
    -------
    dict with ``objective`` (nan unless cvxpy reports an optimum), ``p_disp_kw`` (T,) [kW], ``build_s``
    (expressions and cvxpy's compilation to solver form) and ``solve_s`` (the solver call)
    [s], and cvxpy's ``status`` ("optimal" when solved).
    """
    opts = dict(solver_options or {})
    if solver == "HIGHS" and opts:
        opts = {"highs_options": opts}
    t0 = time.perf_counter()
    prob, p_disp = build_cvxpy(data)
    t1 = time.perf_counter()
    prob.solve(solver=solver, canon_backend="SCIPY", **opts)
    t2 = time.perf_counter()
    compile_s = float(prob.compilation_time or 0.0)
    # a time-limited solve returns an iterate whose value is meaningless: no objective
    solved = prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and p_disp.value is not None
    return {
        "objective": float(prob.value) if solved else float("nan"),
        "p_disp_kw": (np.asarray(p_disp.value, float).copy() if solved
                      else np.full(data.n_slots, np.nan)),
        "build_s": (t1 - t0) + compile_s,
        "solve_s": (t2 - t1) - compile_s,
        "status": str(prob.status),
    }
