"""Lazy rows: the rows of the families that rarely bind, generated where a solution needs them.

The BESS converter polygons, the voltage and current limits, the GCP transformer polygon and
the GCP minimum power factor are checked at a solution against every row of the full problem,
and only violated or nearly binding rows are added before re-solving warm. A returned
solution satisfies every row of the full LP (within :data:`FEAS_TOL`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from evdispatch.controller.dayahead.lp.block import Block, _polygon
from evdispatch.controller.dayahead.lp.data import FEAS_TOL, LAZY_FAMILIES, ProblemData


@dataclass
class RowBatch:
    """Rows in the LOCAL columns of one block (CSR pieces) with their family names."""

    a: sp.csr_matrix
    lo: np.ndarray
    hi: np.ndarray
    family: np.ndarray  # (n_rows,) int index into LAZY_FAMILIES

    @property
    def n(self) -> int:
        return int(self.lo.size)


def _grid_rows(blk, s, t_sel, coef_p, coef_q, n_cols):
    """Rows sum_j coef(t, bus_j, kind_j) * sign_j x_j for each requested slot ``t_sel``.

    ``coef_p``/``coef_q`` (n_rows, n_c): coefficients per controllable bus of each row.
    """
    order = np.argsort(blk.inj_t, kind="stable")
    it = blk.inj_t[order]
    starts = np.searchsorted(it, t_sel, side="left")
    ends = np.searchsorted(it, t_sel, side="right")
    counts = ends - starts
    r = np.repeat(np.arange(t_sel.size), counts)
    pos = np.concatenate([np.arange(a, b) for a, b in zip(starts, ends, strict=True)]) if r.size else np.zeros(0, int)
    j = order[pos]
    bus = blk.inj_bus[j]
    v = np.where(blk.inj_kind[j] == 0, coef_p[r, bus], coef_q[r, bus]) * blk.inj_sign[j]
    return sp.csr_matrix((v, (r, blk.inj_col[j])), shape=(t_sel.size, n_cols))


def lazy_rows(data: ProblemData, s: int, blk: Block, x: np.ndarray, margin: float = 0.0,
              families=LAZY_FAMILIES) -> RowBatch | None:
    """Rows of the lazy families of scenario ``s`` violated by ``x`` (local columns).

    ``margin`` (relative, e.g. 0.02) also returns rows within ``margin`` of binding, so that
    the next solve does not just move to a neighbouring violated row.
    """
    T = data.n_slots
    g = data.grid
    L = blk.layout
    nc = blk.c.size
    out_a, out_lo, out_hi, out_f = [], [], [], []
    cos, sin, off = _polygon(data.polygon_sides)
    fam = [f for f in families if f not in data.disabled]

    if "bess_polygon" in fam:
        for bc, bp in zip(L.bess, data.bess, strict=True):
            p = x[bc.p_plus] - x[bc.p_minus]
            q = x[bc.q_plus] - x[bc.q_minus]
            lhs = np.outer(p, cos) + np.outer(q, sin)  # (T, n_sides)
            lim = bp.s_kva * off
            tt, kk = np.nonzero(lhs > lim * (1 - margin) + FEAS_TOL * max(lim, 1.0))
            if tt.size:
                n = tt.size
                r = np.repeat(np.arange(n), 4)
                cc = np.stack([sl.start + tt for sl in (bc.p_plus, bc.p_minus, bc.q_plus,
                                                        bc.q_minus)], 1).ravel()
                vv = np.stack([cos[kk], -cos[kk], sin[kk], -sin[kk]], 1).ravel()
                out_a.append(sp.csr_matrix((vv, (r, cc)), shape=(n, nc)))
                out_lo.append(np.full(n, -np.inf))
                out_hi.append(np.full(n, lim))
                out_f.append(np.full(n, 0))

    inj = np.zeros((T, max(len(g.ctrl_bus), 1), 2))
    np.add.at(inj, (blk.inj_t, blk.inj_bus, blk.inj_kind), x[blk.inj_col] * blk.inj_sign)
    P, Q = inj[..., 0], inj[..., 1]

    for name, fi, xc, kp, kq, xlo, xhi in (
        ("voltage", 1, g.v_c, g.dv_dp, g.dv_dq, g.v_min_pu, g.v_max_pu),
        ("current", 2, g.i_c, g.di_dp, g.di_dq, None, g.i_max_a),
    ):
        if name not in fam or xc is None:
            continue
        val = xc[s] + np.einsum("tnc,tc->tn", kp[s], P) + np.einsum("tnc,tc->tn", kq[s], Q)
        n_x = val.shape[1]
        # a missing limit is an infinite one; the relative margin and tolerance need a
        # finite scale: the range of the two limits, else the finite one, else 1
        xhi = np.broadcast_to(np.inf if xhi is None else np.asarray(xhi, float), (n_x,))
        if xlo is not None:
            xlo = np.broadcast_to(np.asarray(xlo, float), (n_x,))
        span = np.abs(xhi) if xlo is None else (xhi - xlo)
        if xlo is not None:
            span = np.where(np.isfinite(span), span, np.where(np.isfinite(xhi), np.abs(xhi),
                                                               np.abs(xlo)))
        span = np.where(np.isfinite(span), span, 1.0)
        tol = FEAS_TOL * np.maximum(span, 1e-3)
        viol = val > xhi - margin * span + tol
        if xlo is not None:
            viol |= val < xlo + margin * span - tol
        tt, nn = np.nonzero(viol)
        if tt.size:
            a = _grid_rows(blk, s, tt, kp[s, tt, nn], kq[s, tt, nn], nc)
            base = xc[s, tt, nn]
            out_a.append(a)
            out_lo.append(np.full(tt.size, -np.inf) if xlo is None else xlo[nn] - base)
            out_hi.append(xhi[nn] - base)
            out_f.append(np.full(tt.size, fi))

    p_disp = x[L.p_disp]
    p0 = p_disp - x[L.e_plus] + x[L.e_minus]
    q0 = x[L.q_plus] - x[L.q_minus]
    gcp_starts = np.array([L.p_disp.start, L.e_plus.start, L.e_minus.start, L.q_plus.start,
                           L.q_minus.start])
    if "gcp_polygon" in fam and np.isfinite(g.gcp_s_max_kva):
        lhs = np.outer(p0, cos) + np.outer(q0, sin)
        lim = g.gcp_s_max_kva * off
        tt, kk = np.nonzero(lhs > lim * (1 - margin) + FEAS_TOL * max(lim, 1.0))
        if tt.size:
            n = tt.size
            r = np.repeat(np.arange(n), 5)
            cc = (gcp_starts[None, :] + tt[:, None]).ravel()
            vv = np.stack([cos[kk], -cos[kk], cos[kk], sin[kk], -sin[kk]], 1).ravel()
            out_a.append(sp.csr_matrix((vv, (r, cc)), shape=(n, nc)))
            out_lo.append(np.full(n, -np.inf))
            out_hi.append(np.full(n, lim))
            out_f.append(np.full(n, 3))
    if "gcp_pf" in fam and g.gcp_pf_min > 0:
        k = np.tan(np.arccos(g.gcp_pf_min))
        sgn = np.sign(g.p0_sign[s]) if g.p0_sign is not None else np.sign(g.p0_c[s])
        sgn = np.where(sgn == 0, 1.0, sgn)
        rows_t, rows_sq = [], []
        for sq in (1.0, -1.0):  # sq*q0 - k*sgn*p0 <= 0
            scale = g.gcp_s_max_kva if np.isfinite(g.gcp_s_max_kva) else 1e4
            viol = sq * q0 - k * sgn * p0 > -margin * scale + FEAS_TOL * scale
            tt = np.flatnonzero(viol)
            rows_t.append(tt)
            rows_sq.append(np.full(tt.size, sq))
        tt = np.concatenate(rows_t)
        sq = np.concatenate(rows_sq)
        if tt.size:
            n = tt.size
            ks = k * sgn[tt]
            r = np.repeat(np.arange(n), 5)
            cc = (gcp_starts[None, :] + tt[:, None]).ravel()
            vv = np.stack([-ks, ks, -ks, sq, -sq], 1).ravel()
            out_a.append(sp.csr_matrix((vv, (r, cc)), shape=(n, nc)))
            out_lo.append(np.full(n, -np.inf))
            out_hi.append(np.zeros(n))
            out_f.append(np.full(n, 4))
    if not out_a:
        return None
    return RowBatch(sp.vstack(out_a).tocsr(), np.concatenate(out_lo), np.concatenate(out_hi),
                    np.concatenate(out_f))


def all_lazy_rows(data: ProblemData, s: int, blk: Block) -> RowBatch | None:
    """Every row of the lazy families (the full problem), e.g. for the reference solve."""
    # evaluate at a point where everything counts as binding: margin huge
    x = np.zeros(blk.c.size)
    return lazy_rows(data, s, blk, x, margin=1e9)


def max_violation(data: ProblemData, s: int, blk: Block, x: np.ndarray) -> dict[str, float]:
    """Largest violation per lazy family of scenario ``s`` at ``x`` (0 when satisfied)."""
    rb = all_lazy_rows(data, s, blk)
    out = {f: 0.0 for f in LAZY_FAMILIES}
    if rb is None:
        return out
    ax = rb.a @ x
    v = np.maximum(ax - rb.hi, rb.lo - ax)
    for fi, f in enumerate(LAZY_FAMILIES):
        sel = rb.family == fi
        if sel.any():
            out[f] = float(max(v[sel].max(), 0.0))
    return out


def count_families(counts: dict, rb: RowBatch) -> None:
    for fi in np.unique(rb.family):
        counts[LAZY_FAMILIES[fi]] += int((rb.family == fi).sum())
