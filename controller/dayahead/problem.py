"""The day-ahead scenario dispatch LP (paper Sec. III-B) as sparse matrices, solved with HiGHS.

Sign convention: LOAD convention everywhere. A positive BESS power charges the battery
(``soc_t = soc_{t-1} + p_t dt / E``), EV plug powers are >= 0 (no V2G), the GCP power
``p0 > 0`` is an import.

Structure
---------
Only the dispatch plan ``p_disp[t]`` couples the scenarios. For a fixed plan every scenario is
an independent LP (:func:`build_block`), so the problem is a two-stage stochastic LP with a
288-dimensional first stage. Two solvers are offered:

- :func:`solve_monolithic`: every scenario block stacked around the shared ``p_disp`` columns,
  one HiGHS solve (for small instances, tests and the reference optimum);
- :func:`solve_decomposed`: PIQP's interior point on the same stacked LP gives a
  near-optimal plan and the duals of every scenario's tracking rows; an EXACT certificate
  follows from the scenario LPs alone (persistent HiGHS models, split over forked workers):
  their sum at the fixed plan is an upper bound, the Lagrangian of the plan copies priced
  with the IPM duals a lower bound. (Multi-cut Benders was tried and dropped: with the L1
  tracking term on a 288-dimensional first stage it had not converged after 300 iterations
  on 10 scenarios.)

Equality-defined quantities are eliminated: the GCP powers ``p0, q0`` and the voltages and
currents are affine in the decisions given the LOPF, so they are substituted, never variables.
EV SoCs are eliminated too (charging is monotone, so only the departure SoC matters: one row).
Rows of the families that rarely bind (BESS converter polygon, voltage and current limits,
GCP transformer polygon and minimum power factor) are generated LAZILY (except the GCP
polygon's faces at its import and export vertices, in the slots where the GCP power can reach
them: :func:`gcp_vertex_faces`): a solution is checked
against every row of the full problem and only violated or nearly binding rows are added before
re-solving warm. A returned solution satisfies every row of the full LP (within ``feas_tol``).

:func:`solve_interior` stops at the interior point (no certificate): the LOPF iterations that
only need an operating point (:mod:`evdispatch.controller.dayahead.plan`) use it, and :func:`certify`
turns its plan and multipliers into the certified solution.

Measured (2 cores, synthetic ELL-like days, T = 288, ``benchmarks/dayahead_lp.py``, 2026-12-16):
the decomposed solve takes 6.9 s for S = 25, 21 s for S = 75, 39 s for S = 125 and 83 s for
S = 250 (linear in S); HiGHS simplex on the whole LP takes 34 s at S = 25, Clarabel's interior
point (conic form, a bound row per variable) 3-4x longer than PIQP's. Certified gap <= 1e-4.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
import time
from dataclasses import dataclass, field, fields

import highspy
import numpy as np
import scipy.sparse as sp

from evdispatch.errors import SolverError

log = logging.getLogger(__name__)

#: Lazily generated constraint families, in the order used by the diagnostics.
LAZY_FAMILIES = ("bess_polygon", "voltage", "current", "gcp_polygon", "gcp_pf")
#: The lazy families of the grid (all but the converter polygons).
GRID_FAMILIES = LAZY_FAMILIES[1:]

#: Relative feasibility tolerance of the lazy-row check (HiGHS' primal tolerance is 1e-7).
FEAS_TOL = 1e-6


# --------------------------------------------------------------------------------------------
# Input data (pure arrays)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BessParams:
    """One battery. ``bus`` indexes the controllable-bus axis of :class:`GridModel`."""

    id: str
    bus: int
    e_kwh: float
    s_kva: float
    soc_min: float
    soc_max: float
    soc_init: float


@dataclass(frozen=True)
class EvcsParams:
    """One charging station: station power limit [kW] and the number of plugs ``n_plugs``."""

    id: str
    bus: int
    p_max_kw: float
    n_plugs: int
    max_active_plugs: int


@dataclass(frozen=True)
class EvWindow:
    """One EV session discretized on the plan's slots.

    ``k0 .. k1-1`` are the slots it is connected in; ``p_max_kw`` (k1-k0,) is the slot-average
    power cap [kW] (the EV/plug limit times the connected fraction of the slot).
    """

    station: int
    plug: str
    k0: int
    k1: int
    p_max_kw: np.ndarray
    e_kwh: float
    soc_arrival: float
    soc_target: float
    session_index: int = -1


@dataclass
class GridModel:
    """Affine (LOPF) model of the grid quantities in the controllable injections.

    For every (scenario s, slot t) a quantity X is ``X = X_c + dX_dp @ P_c + dX_dq @ Q_c``
    where ``P_c, Q_c`` [kW, kvar] are the controllable injections (load convention) summed per
    controllable bus (axis ``n_c``, buses ``ctrl_bus``). Constants are the value at zero
    controllable injection. Shapes: ``p0_c`` (S, T) [kW], ``dp0_dp`` (S, T, n_c) [kW/kW],
    ``v_c`` (S, T, n_v) [pu], ``dv_dp`` (S, T, n_v, n_c) [pu/kW], ``i_c`` (S, T, n_br) [A],
    ``di_dp`` (S, T, n_br, n_c) [A/kW].
    """

    ctrl_bus: list[str]
    p0_c: np.ndarray
    q0_c: np.ndarray
    dp0_dp: np.ndarray
    dp0_dq: np.ndarray
    dq0_dp: np.ndarray
    dq0_dq: np.ndarray
    v_c: np.ndarray | None = None
    dv_dp: np.ndarray | None = None
    dv_dq: np.ndarray | None = None
    v_min_pu: np.ndarray | None = None
    v_max_pu: np.ndarray | None = None
    i_c: np.ndarray | None = None
    di_dp: np.ndarray | None = None
    di_dq: np.ndarray | None = None
    i_max_a: np.ndarray | None = None
    gcp_s_max_kva: float = np.inf
    gcp_pf_min: float = 0.0
    #: sign of p0 at the operating point (S, T), selects the PF wedge when gcp_pf_min > 0
    p0_sign: np.ndarray | None = None

    @classmethod
    def lossless(cls, p_unc_kw, q_unc_kvar, n_c, gcp_s_max_kva=np.inf, gcp_pf_min=0.0):
        """Copper-plate model: p0 = sum of all injections (no voltage/current rows)."""
        p_unc_kw = np.asarray(p_unc_kw, float)
        S, T = p_unc_kw.shape
        one = np.ones((S, T, n_c))
        zero = np.zeros((S, T, n_c))
        return cls(
            ctrl_bus=[str(c) for c in range(n_c)],
            p0_c=p_unc_kw,
            q0_c=np.asarray(q_unc_kvar, float),
            dp0_dp=one,
            dp0_dq=zero,
            dq0_dp=zero.copy(),
            dq0_dq=one.copy(),
            gcp_s_max_kva=gcp_s_max_kva,
            gcp_pf_min=gcp_pf_min,
        )


@dataclass(frozen=True)
class Alphas:
    """Objective weights (cfg.dayahead.weights)."""

    disp: float = 1.0
    q: float = 0.01
    evcs: float = 1.0
    bess: float = 0.01
    #: per kvar of battery reactive power (ours, not the paper's): without it the batteries'
    #: q is free and the LP degenerate (two batteries can exchange reactive power at no cost)
    bess_q: float = 0.0

    @classmethod
    def of(cls, weights) -> Alphas:
        """The weights of an object with one attribute per field (``cfg.dayahead.weights``)."""
        return cls(**{f.name: float(getattr(weights, f.name)) for f in fields(cls)})


@dataclass(frozen=True)
class TrustRegion:
    """A box around a previous solution on the controllable injection columns.

    Sequential linear programming: the LOPF is exact at its operating point and its error grows
    with the square of the distance from it, so the LOPF iterations bound how far the
    injections may move from the previous LP solution. ``center[s]`` is that solution's
    column vector of scenario ``s`` (the block layout does not change between LOPF
    iterations); every injection column stays within ``frac`` of its device rating (BESS
    ``s_kva``, the plug's ``p_max_kw``) of the center.
    """

    center: list
    frac: float


@dataclass
class ProblemData:
    """Everything the LP needs, as arrays. ``weights`` (S,) sum to one.

    The objective is the scenario expectation of
    ``alpha_disp sum_t |p_disp - p0| + alpha_q sum_t |q0| + alpha_bess sum_t |p_bess|
    + alpha_bess_q sum_t |q_bess| + alpha_evcs (sum_ev shortfall_kwh / dt_h + 1/((T-1) L) sum |delta p_ev|)``:
    the SoC shortfall at departure is turned into an equivalent power (kWh per slot, the paper's
    "terms of the same nature"), the charging-power variation carries the paper's
    ``1/((T-1) L_i)`` factor.
    """

    dt_s: float
    weights: np.ndarray
    alphas: Alphas
    bess: list[BessParams]
    evcs: list[EvcsParams]
    ev: list[list[EvWindow]]
    grid: GridModel
    p_disp_max_kw: float = 1e4
    polygon_sides: int = 16
    bess_soc_terminal: bool = True
    #: constraint families switched off (used by the infeasibility diagnosis)
    disabled: frozenset = frozenset()
    #: optional fixed dispatch plan (T,) (e.g. evaluation of the "no control" DP)
    p_disp_fixed: np.ndarray | None = None
    #: optional trust region on the injections (LOPF iterations after the first)
    trust: TrustRegion | None = None

    @property
    def n_scenarios(self) -> int:
        return int(np.asarray(self.weights).shape[0])

    @property
    def n_slots(self) -> int:
        return int(self.grid.p0_c.shape[1])

    @property
    def dt_h(self) -> float:
        return self.dt_s / 3600.0


# --------------------------------------------------------------------------------------------
# One scenario block
# --------------------------------------------------------------------------------------------
@dataclass
class Block:
    """The LP of one scenario with the shared ``p_disp`` as its first T columns.

    ``a`` (CSR), ``row_lo``/``row_hi``, ``c``, ``col_lo``/``col_hi``; ``layout`` gives the column
    slices; ``inj_*`` list the controllable injection columns (column, slot, bus, kind 0=p 1=q,
    sign) used to build grid rows.
    """

    a: sp.csr_matrix
    row_lo: np.ndarray
    row_hi: np.ndarray
    c: np.ndarray
    col_lo: np.ndarray
    col_hi: np.ndarray
    layout: dict
    inj_col: np.ndarray
    inj_t: np.ndarray
    inj_bus: np.ndarray
    inj_kind: np.ndarray
    inj_sign: np.ndarray
    ev_cols: list = field(default_factory=list)
    #: per injection column: the device rating [kVA, kW] that the trust region scales with
    inj_rating: np.ndarray | None = None


def _plug_caps_kw(data: ProblemData, s: int) -> np.ndarray:
    """The summed power caps of scenario ``s``'s plugged EVs per station and slot
    (n_stations, T) [kW]."""
    cap = np.zeros((len(data.evcs), data.n_slots))
    for w in data.ev[s]:
        cap[w.station, w.k0:w.k1] += w.p_max_kw
    return cap


def gcp_vertex_faces(data: ProblemData, s: int) -> list[tuple[int, np.ndarray]]:
    """The GCP polygon faces that are base rows of scenario ``s``: [(face, slots)].

    The two faces at the polygon's import vertex (+p axis) in the slots where the GCP import
    can reach the limit (the uncontrolled power plus every battery and the scenario's plugged
    EVs at full power, with 10 % headroom), and the two at its export vertex where the export
    can (minus the batteries). Where a transformer limit binds, it binds there (q0 is small:
    it costs ``alphas.q``), and the interior point needs them all at once: found lazily, each
    round found the slots that the EV energy had just moved to (on Day 1 with a 45 kVA cap,
    15 scenarios: 95 and 139 interior-point iterations in the two LOPF iterations with every
    face lazy, 23 and 31 with these). Empty without a finite limit or with the family
    disabled.
    """
    g = data.grid
    if "gcp_polygon" in data.disabled or not np.isfinite(g.gcp_s_max_kva):
        return []
    cos, _sin, off = _polygon(data.polygon_sides)
    lim = g.gcp_s_max_kva * off
    dn = sum(b.s_kva for b in data.bess)
    st_max = np.array([e.p_max_kw for e in data.evcs], float)[:, None]
    up = dn + np.minimum(_plug_caps_kw(data, s), st_max).sum(0)
    near = 0.98 * lim  # within the lazy rows' margin (2 %) of the faces
    reach_in = np.flatnonzero(g.p0_c[s] + 1.1 * up >= near)
    reach_out = np.flatnonzero(g.p0_c[s] - 1.1 * dn <= -near)
    order = np.argsort(cos)  # the faces nearest the -p axis first, the +p axis last
    out = []
    for faces, tt in ((order[-2:], reach_in), (order[:2], reach_out)):
        if tt.size:
            out.extend((int(k), tt) for k in sorted(faces))
    return out


def _polygon(n_sides: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Face normals (cos, sin) of the regular polygon INSCRIBED in the unit circle with a
    vertex on the +p axis, and the face offset cos(pi/n) (so every point is inside the circle)."""
    theta = (2 * np.arange(n_sides) + 1) * np.pi / n_sides
    return np.cos(theta), np.sin(theta), float(np.cos(np.pi / n_sides))


def q_max_in_polygon(p_kw: np.ndarray, s_kva: float, n_sides: int) -> np.ndarray:
    """The largest |q| [kvar] at active power ``p_kw`` inside the converter polygon (the
    inscribed regular polygon of :func:`_polygon`, symmetric about the p axis)."""
    cos, sin, off = _polygon(n_sides)
    up = sin > 1e-12
    p = np.asarray(p_kw, float)[..., None]
    q = (s_kva * off - cos[up] * p) / sin[up]
    return np.maximum(q.min(-1), 0.0)


def _center_in_polygons(data: ProblemData, layout: dict, x0: np.ndarray) -> np.ndarray:
    """A trust-region center with each battery's reactive power scaled into its converter
    polygon (active power, hence SoC, kept). An interior point of the LP without the polygon
    rows (:func:`solve_interior`) can lie outside; a small box around it could then miss the
    polygon and make the next LP infeasible."""
    x0 = x0.copy()
    for b, bp in enumerate(data.bess):
        qp, qn = layout[f"bess{b}_q_plus"], layout[f"bess{b}_q_minus"]
        p = x0[layout[f"bess{b}_p_plus"]] - x0[layout[f"bess{b}_p_minus"]]
        q = np.abs(x0[qp] - x0[qn])
        q_max = q_max_in_polygon(np.clip(p, -bp.s_kva, bp.s_kva), bp.s_kva, data.polygon_sides)
        k = np.where(q > q_max, q_max / np.maximum(q, 1e-300), 1.0)
        x0[qp] *= k
        x0[qn] *= k
    return x0


def _filled(x, n: int) -> np.ndarray:
    """A new float array of length ``n`` from a scalar or an array broadcastable to it."""
    if isinstance(x, (float, int)):
        return np.full(n, float(x))
    return np.broadcast_to(np.asarray(x, float), (n,)).copy()


def build_block(data: ProblemData, s: int) -> Block:
    """Assemble the base (always present) rows of scenario ``s`` as a sparse block."""
    T = data.n_slots
    dt_h = data.dt_h
    w = float(data.weights[s])
    al = data.alphas
    g = data.grid
    t_idx = np.arange(T)
    rows, cols, vals = [], [], []
    lo, hi = [], []
    nrow = 0
    ncol = 0
    c = []
    clo, chi = [], []
    layout = {}

    def add_cols(name, n, cost, lb, ub):
        nonlocal ncol
        sl = slice(ncol, ncol + n)
        layout[name] = sl
        c.append(_filled(cost, n))
        clo.append(_filled(lb, n))
        chi.append(_filled(ub, n))
        ncol += n
        return np.arange(sl.start, sl.stop)

    # first-stage columns (shared)
    pm = data.p_disp_max_kw
    pd_cols = add_cols("p_disp", T, 0.0, -pm, pm)
    ep = add_cols("e_plus", T, w * al.disp, 0.0, np.inf)
    em = add_cols("e_minus", T, w * al.disp, 0.0, np.inf)
    fp = add_cols("q_plus", T, w * al.q, 0.0, np.inf)
    fm = add_cols("q_minus", T, w * al.q, 0.0, np.inf)

    inj_col, inj_t, inj_bus, inj_kind, inj_sign = [], [], [], [], []
    inj_rating = []
    soc_rows = []
    for b, bp in enumerate(data.bess):
        pp = add_cols(f"bess{b}_p_plus", T, w * al.bess, 0.0, bp.s_kva)
        pn = add_cols(f"bess{b}_p_minus", T, w * al.bess, 0.0, bp.s_kva)
        qp = add_cols(f"bess{b}_q_plus", T, w * al.bess_q, 0.0, bp.s_kva)
        qn = add_cols(f"bess{b}_q_minus", T, w * al.bess_q, 0.0, bp.s_kva)
        soc_lo = np.full(T, bp.soc_min)
        if data.bess_soc_terminal and "soc_terminal" not in data.disabled:
            soc_lo[-1] = max(bp.soc_min, bp.soc_init)
        if "soc_bounds" in data.disabled:
            soc = add_cols(f"bess{b}_soc", T, 0.0, -np.inf, np.inf)
        else:
            soc = add_cols(f"bess{b}_soc", T, 0.0, soc_lo, bp.soc_max)
        for cc, kind, sign in ((pp, 0, 1.0), (pn, 0, -1.0), (qp, 1, 1.0), (qn, 1, -1.0)):
            inj_col.append(cc)
            inj_t.append(t_idx)
            inj_bus.append(np.full(T, bp.bus))
            inj_kind.append(np.full(T, kind))
            inj_sign.append(np.full(T, sign))
            inj_rating.append(np.full(T, bp.s_kva))
        soc_rows.append((pp, pn, soc, bp))

    ev_cols = []
    ev_list = data.ev[s]
    for j, evw in enumerate(ev_list):
        n = evw.k1 - evw.k0
        st = data.evcs[evw.station]
        var_cost = w * al.evcs / ((T - 1) * max(st.n_plugs, 1))
        cost = np.zeros(n)
        cost[0] += var_cost  # ramp from 0 at arrival
        cost[-1] += var_cost  # ramp to 0 at departure
        pc = add_cols(f"ev{j}_p", n, cost, 0.0, np.asarray(evw.p_max_kw, float))
        uc = add_cols(f"ev{j}_dp", max(n - 1, 0), var_cost, 0.0, np.inf)
        e_short = max(evw.soc_target - evw.soc_arrival, 0.0)
        sc = add_cols(f"ev{j}_short", 1, w * al.evcs * evw.e_kwh / dt_h, 0.0, e_short)
        ev_cols.append((pc, uc, sc, evw))
        inj_col.append(pc)
        inj_t.append(np.arange(evw.k0, evw.k1))
        inj_bus.append(np.full(n, st.bus))
        inj_kind.append(np.zeros(n, int))
        inj_sign.append(np.ones(n))
        inj_rating.append(np.broadcast_to(np.asarray(evw.p_max_kw, float), (n,)))

    inj_col = np.concatenate(inj_col) if inj_col else np.zeros(0, int)
    inj_t = np.concatenate(inj_t) if inj_t else np.zeros(0, int)
    inj_bus = np.concatenate(inj_bus).astype(int) if inj_bus else np.zeros(0, int)
    inj_kind = np.concatenate(inj_kind).astype(int) if inj_kind else np.zeros(0, int)
    inj_sign = np.concatenate(inj_sign) if inj_sign else np.zeros(0)
    inj_rating = np.concatenate(inj_rating) if inj_rating else np.zeros(0)

    def add_rows(r, cc, v, rlo, rhi):
        nonlocal nrow
        rows.append(np.asarray(r) + nrow)
        cols.append(np.asarray(cc))
        vals.append(np.asarray(v, float))
        n = len(rlo)
        lo.append(np.asarray(rlo, float))
        hi.append(np.asarray(rhi, float))
        nrow += n

    # tracking rows: p_disp - e+ + e- - (dp0 @ x) = p0_c   (so p_disp - p0 = e+ - e-)
    # q rows:        f+ - f- - (dq0 @ x) = q0_c           (so q0 = f+ - f-)
    kp = np.where(inj_kind == 0, g.dp0_dp[s, inj_t, inj_bus], g.dp0_dq[s, inj_t, inj_bus])
    kq = np.where(inj_kind == 0, g.dq0_dp[s, inj_t, inj_bus], g.dq0_dq[s, inj_t, inj_bus])
    add_rows(
        np.concatenate([t_idx, t_idx, t_idx, inj_t]),
        np.concatenate([pd_cols, ep, em, inj_col]),
        np.concatenate([np.ones(T), -np.ones(T), np.ones(T), -kp * inj_sign]),
        g.p0_c[s],
        g.p0_c[s],
    )
    add_rows(
        np.concatenate([t_idx, t_idx, inj_t]),
        np.concatenate([fp, fm, inj_col]),
        np.concatenate([np.ones(T), -np.ones(T), -kq * inj_sign]),
        g.q0_c[s],
        g.q0_c[s],
    )
    # BESS SoC dynamics: soc_t - soc_{t-1} - dt/E (p+ - p-) = 0 (soc_{-1} = soc_init)
    for pp, pn, soc, bp in soc_rows:
        k = dt_h / bp.e_kwh
        rhs = np.zeros(T)
        rhs[0] = bp.soc_init
        add_rows(
            np.concatenate([t_idx, t_idx[1:], t_idx, t_idx]),
            np.concatenate([soc, soc[:-1], pp, pn]),
            np.concatenate([np.ones(T), -np.ones(T - 1), -k * np.ones(T), k * np.ones(T)]),
            rhs,
            rhs,
        )
    # EV: departure SoC (shortfall) and SoC <= 1, charging-power variation epigraph
    for pc, uc, sc, evw in ev_cols:
        n = len(pc)
        k = dt_h / evw.e_kwh
        need = max(evw.soc_target - evw.soc_arrival, 0.0)
        add_rows(
            np.concatenate([np.zeros(n, int), [0], np.ones(n, int)]),
            np.concatenate([pc, sc, pc]),
            np.concatenate([np.full(n, k), [1.0], np.full(n, k)]),
            [need, -np.inf],
            [np.inf, max(1.0 - evw.soc_arrival, 0.0)],
        )
        if n > 1:
            m = n - 1
            r = np.arange(m)
            # u_k - (p_{k+1} - p_k) >= 0  and  u_k + (p_{k+1} - p_k) >= 0
            add_rows(
                np.concatenate([r, r, r, m + r, m + r, m + r]),
                np.concatenate([uc, pc[1:], pc[:-1], uc, pc[1:], pc[:-1]]),
                np.concatenate([np.ones(m), -np.ones(m), np.ones(m), np.ones(m), np.ones(m), -np.ones(m)]),
                np.zeros(2 * m),
                np.full(2 * m, np.inf),
            )
    # GCP polygon: the two faces at its import (+p) and export (-p) vertices in every slot
    # where the GCP active power can reach them; the other faces stay lazy
    faces = gcp_vertex_faces(data, s)
    if faces:
        cos_, sin_, off_ = _polygon(data.polygon_sides)
    for k, tt in faces:
        n = tt.size
        add_rows(
            np.tile(np.arange(n), 5),
            np.concatenate([pd_cols[tt], ep[tt], em[tt], fp[tt], fm[tt]]),
            np.repeat([cos_[k], -cos_[k], cos_[k], sin_[k], -sin_[k]], n),
            np.full(n, -np.inf),
            np.full(n, g.gcp_s_max_kva * off_),
        )
    # station power limit: sum of plug powers <= p_max (only slots where it can bind)
    if "station_limit" not in data.disabled:
        plug_caps = _plug_caps_kw(data, s)
        for si, st in enumerate(data.evcs):
            tt = np.flatnonzero(plug_caps[si] > st.p_max_kw + 1e-9)
            if tt.size == 0:
                continue
            rmap = -np.ones(T, int)
            rmap[tt] = np.arange(tt.size)
            rr, cc_ = [], []
            for pc, _uc, _sc, evw in ev_cols:
                if evw.station != si:
                    continue
                ts = np.arange(evw.k0, evw.k1)
                sel = rmap[ts] >= 0
                rr.append(rmap[ts[sel]])
                cc_.append(pc[sel])
            rr = np.concatenate(rr)
            add_rows(rr, np.concatenate(cc_), np.ones(rr.size), np.full(tt.size, -np.inf),
                     np.full(tt.size, st.p_max_kw))

    a = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(nrow, ncol)
    )
    col_lo = np.concatenate(clo)
    col_hi = np.concatenate(chi)
    if data.p_disp_fixed is not None:
        col_lo[:T] = data.p_disp_fixed
        col_hi[:T] = data.p_disp_fixed
    if data.trust is not None and inj_col.size:
        x0 = np.asarray(data.trust.center[s], float)
        if x0.shape != col_lo.shape:
            raise ValueError(f"trust region center of scenario {s} has {x0.size} columns, "
                             f"the block {col_lo.size}")
        x0 = _center_in_polygons(data, layout, x0)
        ctr = np.clip(x0[inj_col], col_lo[inj_col], col_hi[inj_col])
        r = data.trust.frac * inj_rating
        col_lo[inj_col] = np.maximum(col_lo[inj_col], ctr - r)
        col_hi[inj_col] = np.minimum(col_hi[inj_col], ctr + r)
    return Block(a, np.concatenate(lo), np.concatenate(hi), np.concatenate(c), col_lo, col_hi,
                 layout, inj_col, inj_t, inj_bus, inj_kind, inj_sign, ev_cols, inj_rating)


# --------------------------------------------------------------------------------------------
# Lazy rows: evaluate the full problem's rows at a solution, return the violated ones
# --------------------------------------------------------------------------------------------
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
        for b, bp in enumerate(data.bess):
            p = x[L[f"bess{b}_p_plus"]] - x[L[f"bess{b}_p_minus"]]
            q = x[L[f"bess{b}_q_plus"]] - x[L[f"bess{b}_q_minus"]]
            lhs = np.outer(p, cos) + np.outer(q, sin)  # (T, n_sides)
            lim = bp.s_kva * off
            tt, kk = np.nonzero(lhs > lim * (1 - margin) + FEAS_TOL * max(lim, 1.0))
            if tt.size:
                n = tt.size
                r = np.repeat(np.arange(n), 4)
                cc = np.stack([L[f"bess{b}_{v}"].start + tt
                               for v in ("p_plus", "p_minus", "q_plus", "q_minus")], 1).ravel()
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

    p_disp = x[L["p_disp"]]
    p0 = p_disp - x[L["e_plus"]] + x[L["e_minus"]]
    q0 = x[L["q_plus"]] - x[L["q_minus"]]
    if "gcp_polygon" in fam and np.isfinite(g.gcp_s_max_kva):
        lhs = np.outer(p0, cos) + np.outer(q0, sin)
        lim = g.gcp_s_max_kva * off
        tt, kk = np.nonzero(lhs > lim * (1 - margin) + FEAS_TOL * max(lim, 1.0))
        if tt.size:
            n = tt.size
            r = np.repeat(np.arange(n), 5)
            cc = np.stack([L["p_disp"].start + tt, L["e_plus"].start + tt, L["e_minus"].start + tt,
                           L["q_plus"].start + tt, L["q_minus"].start + tt], 1).ravel()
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
            cc = np.stack([L["p_disp"].start + tt, L["e_plus"].start + tt, L["e_minus"].start + tt,
                           L["q_plus"].start + tt, L["q_minus"].start + tt], 1).ravel()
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


# --------------------------------------------------------------------------------------------
# HiGHS helpers
# --------------------------------------------------------------------------------------------
_banner_shown = False


def _first_highs() -> highspy.Highs:
    """The first Highs object of a process, built with the C++ stdout muted: HiGHS prints its
    banner on construction, before ``output_flag`` can be set, once per process (so once in
    every worker), into the middle of the command's progress output."""
    global _banner_shown
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        h = highspy.Highs()
        try:
            ctypes.CDLL(None).fflush(None)  # C stdio buffer, while it still goes to null
        except (OSError, AttributeError):
            pass
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)
    _banner_shown = True
    return h


def _new_highs(options: dict | None = None) -> highspy.Highs:
    h = highspy.Highs() if _banner_shown else _first_highs()
    h.setOptionValue("output_flag", False)
    for k, v in (options or {}).items():
        h.setOptionValue(k, v)
    return h


def _pass_lp(h, a: sp.csr_matrix, row_lo, row_hi, c, col_lo, col_hi):
    lp = highspy.HighsLp()
    a = a.tocsc()
    lp.num_col_ = a.shape[1]
    lp.num_row_ = a.shape[0]
    lp.col_cost_ = np.asarray(c, float)
    lp.col_lower_ = np.asarray(col_lo, float)
    lp.col_upper_ = np.asarray(col_hi, float)
    lp.row_lower_ = np.asarray(row_lo, float)
    lp.row_upper_ = np.asarray(row_hi, float)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_ = a.indptr.astype(np.int32)
    lp.a_matrix_.index_ = a.indices.astype(np.int32)
    lp.a_matrix_.value_ = a.data.astype(float)
    lp.a_matrix_.num_col_ = a.shape[1]
    lp.a_matrix_.num_row_ = a.shape[0]
    status = h.passModel(lp)
    if status == highspy.HighsStatus.kError:
        raise SolverError("HiGHS rejected the LP (passModel failed)", status="model_error")


def _add_rows(h, rb: RowBatch, col_offset: int = 0, n_cols: int | None = None):
    a = rb.a.tocsr()
    idx = a.indices.astype(np.int32)
    if col_offset:
        idx = np.where(idx >= 0, idx, idx)  # placeholder, offsets applied by caller
    h.addRows(rb.n, rb.lo, rb.hi, a.nnz, a.indptr[:-1].astype(np.int32), idx, a.data.astype(float))


def _run(h) -> str:
    h.run()
    st = h.getModelStatus()
    return h.modelStatusToString(st)


@dataclass
class SolveStats:
    """Solver statistics of one LP solve (whatever the method)."""

    method: str
    status: str = ""
    objective: float = np.nan
    lower_bound: float = np.nan
    gap_rel: float = np.nan
    n_cols: int = 0
    n_rows: int = 0
    nnz: int = 0
    lazy_rows: dict = field(default_factory=dict)
    iterations: int = 0
    n_subsolves: int = 0
    build_s: float = 0.0
    solve_s: float = 0.0
    history: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, np.floating) else v) for k, v in self.__dict__.items()}


@dataclass
class LpSolution:
    """Solution of the dispatch LP: the plan and each scenario's local column values."""

    p_disp_kw: np.ndarray
    x: list[np.ndarray]
    blocks: list[Block]
    objective: float
    stats: SolveStats
    #: multipliers (S, T) of the plan copies that certify the lower bound (decomposed solve)
    duals: np.ndarray | None = None
    #: the ProblemData that ``blocks`` were built from (lets :func:`certify` reuse them)
    source: ProblemData | None = field(default=None, repr=False, compare=False)

    def column(self, s: int, name: str) -> np.ndarray:
        """Scenario ``s``'s values of column family ``name``; ``bess{b}_p`` / ``bess{b}_q``
        are the net powers (``_plus`` minus ``_minus``)."""
        lay = self.blocks[s].layout
        if name not in lay and f"{name}_plus" in lay:
            return self.x[s][lay[f"{name}_plus"]] - self.x[s][lay[f"{name}_minus"]]
        return self.x[s][lay[name]]


def _optimal(status: str) -> bool:
    return status == "Optimal"


def diagnose_infeasible(data: ProblemData, method: str = "monolithic") -> str | None:
    """Find the constraint family whose removal makes the LP feasible (None if not found)."""
    from dataclasses import replace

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
    fam = diagnose_infeasible(data) if status in ("Infeasible", "Primal infeasible or unbounded") else None
    hint = f"; the LP becomes feasible without the '{fam}' constraints" if fam else ""
    raise SolverError(f"day-ahead LP {where}: HiGHS status '{status}'{hint}", family=fam,
                      status=status)


# --------------------------------------------------------------------------------------------
# Monolithic solve
# --------------------------------------------------------------------------------------------
def _stack(blocks: list[Block], T: int, extra: list[RowBatch | None] | None = None):
    """Stack scenario blocks around the shared first T columns."""
    offs = [T]
    for b in blocks:
        offs.append(offs[-1] + b.c.size - T)
    n = offs[-1]
    mats, lo, hi = [], [], []
    c = np.zeros(n)
    clo = np.zeros(n)
    chi = np.zeros(n)
    clo[:T] = blocks[0].col_lo[:T]
    chi[:T] = blocks[0].col_hi[:T]

    for s, b in enumerate(blocks):
        mats.append(_to_stacked(b.a, T, offs[s], n))
        lo.append(b.row_lo)
        hi.append(b.row_hi)
        c[offs[s] : offs[s + 1]] = b.c[T:]
        clo[offs[s] : offs[s + 1]] = b.col_lo[T:]
        chi[offs[s] : offs[s + 1]] = b.col_hi[T:]
        if extra is not None and extra[s] is not None:
            mats.append(_to_stacked(extra[s].a, T, offs[s], n))
            lo.append(extra[s].lo)
            hi.append(extra[s].hi)
    return sp.vstack(mats).tocsr(), np.concatenate(lo), np.concatenate(hi), c, clo, chi, offs


def _to_stacked(a: sp.spmatrix, T: int, off: int, n: int) -> sp.csr_matrix:
    """Rows in a block's local columns -> the stacked LP's columns (the first T are shared,
    the block's own columns start at ``off``; ``n`` columns in all)."""
    m = a.tocoo()
    col = np.where(m.col < T, m.col, m.col - T + off)
    return sp.csr_matrix((m.data, (m.row, col)), shape=(m.shape[0], n))


def _count_families(counts: dict, rb: RowBatch) -> None:
    for fi in np.unique(rb.family):
        counts[LAZY_FAMILIES[fi]] += int((rb.family == fi).sum())


def _stacked_lazy_rows(data, blocks, xs, offs, n_cols, counts, margin=0.02,
                       only_if_violated=False, families=LAZY_FAMILIES):
    """The lazy rows of every scenario at its columns ``xs`` (violated or within ``margin``
    of binding), in the stacked LP's columns: [(scenario, matrix, lo, hi)]; ``counts`` per
    family are increased. ``only_if_violated``: a scenario contributes only when a row is
    violated. ``families``: the lazy families considered."""
    T = data.n_slots
    out = []
    for s, blk in enumerate(blocks):
        if only_if_violated and lazy_rows(data, s, blk, xs[s], 0.0, families) is None:
            continue
        rb = lazy_rows(data, s, blk, xs[s], margin, families)
        if rb is None:
            continue
        out.append((s, _to_stacked(rb.a, T, offs[s], n_cols), rb.lo, rb.hi))
        _count_families(counts, rb)
    return out


def _split(xfull, blocks, offs, T):
    return [np.concatenate([xfull[:T], xfull[offs[s] : offs[s + 1]]]) for s in range(len(blocks))]


def _solve_monolithic_raw(data, check=True, lazy=True, options=None, full_rows=False):
    T = data.n_slots
    S = data.n_scenarios
    t0 = time.perf_counter()
    blocks = [build_block(data, s) for s in range(S)]
    extra = [all_lazy_rows(data, s, b) for s, b in enumerate(blocks)] if (full_rows or not lazy) else None
    a, lo, hi, c, clo, chi, offs = _stack(blocks, T, extra)
    stats = SolveStats(method="monolithic" + ("" if extra is not None else "+lazy"))
    stats.build_s = time.perf_counter() - t0
    h = _new_highs(options)
    _pass_lp(h, a, lo, hi, c, clo, chi)
    lazy_count = {f: 0 for f in LAZY_FAMILIES}
    t1 = time.perf_counter()
    for _round in range(50):
        status = _run(h)
        if not _optimal(status):
            stats.status = status
            if not check:
                raise SolverError(status, status=status)
            _raise_infeasible(data, status, "(monolithic)")
        x = np.asarray(h.getSolution().col_value)
        objective = float(h.getInfo().objective_function_value)
        if extra is not None:
            break
        new = _stacked_lazy_rows(data, blocks, _split(x, blocks, offs, T), offs, a.shape[1],
                                 lazy_count, only_if_violated=True)
        for _s, mm, lo_, hi_ in new:
            h.addRows(mm.shape[0], lo_, hi_, mm.nnz, mm.indptr[:-1].astype(np.int32),
                      mm.indices.astype(np.int32), mm.data)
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
    xs = _split(x, blocks, offs, T)
    return LpSolution(x[:T].copy(), xs, blocks, stats.objective, stats)


def solve_monolithic(data: ProblemData, lazy: bool = True, options: dict | None = None) -> LpSolution:
    """Solve the whole scenario LP at once (lazy rows by default, ``lazy=False``: all rows).

    Raises
    ------
    SolverError
        if HiGHS does not report an optimal solution; ``family`` names the constraint family
        without which the problem becomes feasible (when one is found).
    """
    return _solve_monolithic_raw(data, check=True, lazy=lazy, options=options)


# --------------------------------------------------------------------------------------------
# Scenario subproblems (HiGHS, persistent, warm re-solves), optionally in worker processes
# --------------------------------------------------------------------------------------------
def _scenario_data(data: ProblemData, s: int) -> ProblemData:
    """The one-scenario instance of scenario ``s`` (weight one), e.g. for diagnostics."""
    from dataclasses import replace

    g = data.grid
    sl = slice(s, s + 1)
    arrays = {k: (v[sl] if isinstance(v, np.ndarray) and v.ndim >= 2 else v)
              for k, v in g.__dict__.items() if k not in ("v_min_pu", "v_max_pu", "i_max_a")}
    trust = (None if data.trust is None
             else TrustRegion([data.trust.center[s]], data.trust.frac))
    return replace(data, weights=np.ones(1), ev=[data.ev[s]], grid=replace(g, **arrays),
                   trust=trust)


class ScenarioSolver:
    """Persistent HiGHS model of one scenario; its ``p_disp`` columns are fixed or priced.

    :meth:`solve` evaluates the recourse at a fixed plan (an upper-bound piece and a point
    feasible for every row of the full LP), :meth:`solve_priced` frees the plan columns and
    prices them with ``mu`` (the scenario's Lagrangian term: a lower-bound piece).

    ``structure`` identifies scenarios with the same columns and base rows (the same EV
    windows): the optimal basis of one's first solve (:attr:`first_basis`) is a warm start
    for the first solve of the next (:meth:`start_from`; scenarios that differ only in load
    and PV: 612 instead of 1728 dual simplex iterations at a 125-scenario plan).
    """

    def __init__(self, data: ProblemData, s: int, options: dict | None = None,
                 block: Block | None = None):
        self.data = data
        self.s = s
        self.T = data.n_slots
        self.blk = block if block is not None else build_block(data, s)
        self.h = _new_highs({"solver": "simplex", "simplex_strategy": 1, "presolve": "off",
                             **(options or {})})
        _pass_lp(self.h, self.blk.a, self.blk.row_lo, self.blk.row_hi, self.blk.c,
                 self.blk.col_lo, self.blk.col_hi)
        self.idx = np.arange(self.T, dtype=np.int32)
        self.lazy_count = {f: 0 for f in LAZY_FAMILIES}
        self.x = None
        self.n_solves = 0
        self.first_basis = None
        self.structure = (self.blk.a.shape, tuple((k, v.start, v.stop)
                                                  for k, v in self.blk.layout.items()))

    def start_from(self, basis) -> bool:
        """Warm-start the first solve from another scenario's :attr:`first_basis` (same
        ``structure``); False (and a cold start) if HiGHS rejects it."""
        if self.n_solves or basis is None:
            return False
        return self.h.setBasis(basis) == highspy.HighsStatus.kOk

    def _lazy_loop(self, margin):
        for _ in range(30):
            status = _run(self.h)
            self.n_solves += 1
            if not _optimal(status):
                return status, np.inf, None
            if self.n_solves == 1:
                self.first_basis = self.h.getBasis()
            obj = float(self.h.getInfo().objective_function_value)
            x = np.asarray(self.h.getSolution().col_value)
            if lazy_rows(self.data, self.s, self.blk, x, margin=0.0) is None:
                return status, obj, x
            rb = lazy_rows(self.data, self.s, self.blk, x, margin=margin)
            a = rb.a.tocsr()
            self.h.addRows(rb.n, rb.lo, rb.hi, a.nnz, a.indptr[:-1].astype(np.int32),
                           a.indices.astype(np.int32), a.data)
            _count_families(self.lazy_count, rb)
        raise SolverError("scenario LP: lazy rows did not settle in 30 rounds", status="lazy")

    def solve(self, p_disp: np.ndarray, margin: float = 0.02) -> tuple[str, float, np.ndarray]:
        """Return (status, objective, subgradient w.r.t. p_disp) at the plan ``p_disp``."""
        self.h.changeColsCost(self.T, self.idx, np.zeros(self.T))
        self.h.changeColsBounds(self.T, self.idx, p_disp, p_disp)
        status, obj, x = self._lazy_loop(margin)
        if x is None:
            return status, obj, np.zeros(self.T)
        self.x = x
        return status, obj, np.asarray(self.h.getSolution().col_dual)[: self.T].copy()

    def solve_priced(self, mu: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                     margin: float = 0.02) -> tuple[str, float]:
        """min (scenario cost + mu . p_disp) over p_disp in [lo, hi] (every row of the LP)."""
        self.h.changeColsCost(self.T, self.idx, mu)
        self.h.changeColsBounds(self.T, self.idx, lo, hi)
        status, obj, _x = self._lazy_loop(margin)
        return status, obj


def _certify_part(solvers, p_disp, mu, lo, hi):
    """Upper and Lagrangian lower pieces of the given scenario solvers (a first solve
    starts from the basis of the last scenario of the same structure)."""
    out = []
    bases = {}
    for k, sv in enumerate(solvers):
        sv.start_from(bases.get(sv.structure))
        st_u, ub, _g = sv.solve(p_disp)
        if sv.first_basis is not None:
            bases[sv.structure] = sv.first_basis
        if not _optimal(st_u):
            out.append((sv.s, st_u, np.inf, -np.inf))
            continue
        st_l, lb = sv.solve_priced(mu[k], lo, hi)
        out.append((sv.s, st_l, ub, lb))
    return out


def _worker(conn, data, scen, options, blocks):
    try:
        solvers = [ScenarioSolver(data, s, options, None if blocks is None else blocks[s])
                   for s in scen]
        while True:
            msg = conn.recv()
            if msg is None:
                break
            cmd, arg = msg
            if cmd == "certify":
                conn.send(_certify_part(solvers, *arg))
            elif cmd == "x":
                conn.send([(sv.x, sv.lazy_count, sv.n_solves) for sv in solvers])
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        conn.close()


class _Pool:
    """Scenario solvers, in this process (n_workers=1) or split over forked worker processes.

    Always use as a context manager: the workers are joined (or terminated) on exit.
    ``blocks``: the scenario blocks of ``data`` if already built (the forked workers inherit
    them).
    """

    def __init__(self, data, n_workers, options, blocks=None):
        S = data.n_scenarios
        self.S = S
        self.n_workers = max(1, min(n_workers, S))
        self.procs, self.conns, self.local = [], [], None
        self.parts = np.array_split(np.arange(S), self.n_workers)
        if self.n_workers == 1:
            self.local = [ScenarioSolver(data, s, options, None if blocks is None else blocks[s])
                          for s in range(S)]
            return
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        try:
            for part in self.parts:
                a, b = ctx.Pipe()
                p = ctx.Process(target=_worker, args=(b, data, list(part), options, blocks),
                                daemon=True)
                p.start()
                b.close()
                self.conns.append(a)
                self.procs.append(p)
        except BaseException:
            self.close()
            raise

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def certify(self, p_disp, mu, lo, hi):
        """[(s, status, upper piece, lower piece)] of every scenario, in scenario order."""
        if self.local is not None:
            return _certify_part(self.local, p_disp, mu, lo, hi)
        for c, part in zip(self.conns, self.parts, strict=True):
            c.send(("certify", (p_disp, mu[part], lo, hi)))
        out = []
        for c in self.conns:
            out.extend(c.recv())
        return out

    def results(self):
        if self.local is not None:
            return [(sv.x, sv.lazy_count, sv.n_solves) for sv in self.local]
        for c in self.conns:
            c.send(("x", None))
        out = []
        for c in self.conns:
            out.extend(c.recv())
        return out

    def close(self):
        for c in self.conns:
            try:
                c.send(None)
            except (OSError, BrokenPipeError):
                pass
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join()
        for c in self.conns:
            c.close()
        self.procs, self.conns = [], []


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


# --------------------------------------------------------------------------------------------
# Interior point on the whole LP + exact certificate
# --------------------------------------------------------------------------------------------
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


def _ipm(a, lo, hi, c, clo, chi, tol, settings=None):
    """Solve the LP with PIQP's interior point; return (status, x, row duals of ``a``, iterations).

    PIQP takes variable bounds and two-sided rows as they are (no bound rows in its KKT
    system, unlike a conic solver: 3.7x faster than Clarabel on the 25-scenario LP). The duals
    of every row use HiGHS' sign convention (reduced costs ``c - a^T y``).
    """
    import piqp

    n = a.shape[1]
    eq = np.isfinite(lo) & (lo == hi)
    a = a.tocsr()
    solver = piqp.SparseSolver()
    st = solver.settings
    st.verbose = False
    st.eps_abs = st.eps_rel = tol
    st.eps_duality_gap_abs = st.eps_duality_gap_rel = tol
    for k, v in (settings or {}).items():
        setattr(st, k, v)
    solver.setup(sp.csc_matrix((n, n)), np.asarray(c, float), a[eq].tocsc(), hi[eq],
                 a[~eq].tocsc(), lo[~eq], hi[~eq], clo, chi)
    status = _PIQP_STATUS.get(str(solver.solve()).split(".")[-1], "Unknown")
    res = solver.result
    y = np.zeros(a.shape[0])
    y[eq] = -np.asarray(res.y)
    y[~eq] = np.asarray(res.z_l) - np.asarray(res.z_u)
    return status, np.asarray(res.x), y, int(res.info.iter)


def _certificate(data, pool, p, mu, p_lo, p_hi) -> tuple[float, float]:
    """Exact bounds at plan ``p`` with multipliers ``mu`` (S, T): (upper, lower).

    Upper: the scenario LPs with the plan fixed. Lower: the Lagrangian of the plan copies,
    ``sum_s min (f_s + mu_s . p_s) + min_p (-sum_s mu_s) . p`` over the box [p_lo, p_hi].
    """
    res = pool.certify(p, mu, p_lo, p_hi)
    bad = [r for r in res if not _optimal(r[1])]
    if bad:
        _raise_scenario_infeasible(data, pool, bad[0][0], bad[0][1])
    ub = float(sum(r[2] for r in res))
    r_sum = mu.sum(0)
    lb = float(sum(r[3] for r in res)) - float(np.sum(np.where(r_sum > 0, r_sum * p_hi,
                                                               r_sum * p_lo)))
    return ub, lb


def _plan_box(data: ProblemData, blocks: list[Block]) -> tuple[np.ndarray, np.ndarray]:
    """The plan's box [p_lo, p_hi]: :func:`p_disp_bounds` (an optimum lies inside), or the
    fixed plan's bounds."""
    T = data.n_slots
    if data.p_disp_fixed is None:
        return p_disp_bounds(data)
    return blocks[0].col_lo[:T].copy(), blocks[0].col_hi[:T].copy()


def _stacked_problem(data: ProblemData, blocks: list[Block] | None = None):
    """The stacked LP of the base rows for the interior point.

    Returns (blocks, a, row_lo, row_hi, c, col_lo, col_hi, offs, row_scenario, p_lo, p_hi);
    the plan's columns are boxed to [p_lo, p_hi] (:func:`_plan_box`). ``blocks``: the
    scenario blocks of ``data`` if already built.
    """
    T = data.n_slots
    if blocks is None:
        blocks = [build_block(data, s) for s in range(data.n_scenarios)]
    a, lo, hi, c, clo, chi, offs = _stack(blocks, T)
    row_scen = np.repeat(np.arange(len(blocks)), [b.a.shape[0] for b in blocks])
    p_lo, p_hi = _plan_box(data, blocks)
    clo[:T], chi[:T] = p_lo, p_hi
    return blocks, a, lo, hi, c, clo, chi, offs, row_scen, p_lo, p_hi


def _add_stacked(a, lo, hi, row_scen, new):
    """Append the rows of :func:`_stacked_lazy_rows` to the stacked LP."""
    if not new:
        return a, lo, hi, row_scen
    return (sp.vstack([a, *(m for _, m, _, _ in new)]).tocsr(),
            np.concatenate([lo, *(r for _, _, r, _ in new)]),
            np.concatenate([hi, *(r for _, _, _, r in new)]),
            np.concatenate([row_scen, *(np.full(m.shape[0], s) for s, m, _, _ in new)]))


def _plan_and_multipliers(data, a, row_scen, x, y, p_lo, p_hi):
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
    pick = sp.csr_matrix((y, (row_scen, np.arange(y.size))), shape=(S, y.size))
    return np.clip(x[:T], p_lo, p_hi), _clip_multipliers(data, (pick @ a[:, :T]).toarray())


def _clip_multipliers(data: ProblemData, mu) -> np.ndarray:
    """Plan-copy multipliers (S, T) clipped to [-w_s alpha_disp, w_s alpha_disp]."""
    w_disp = np.asarray(data.weights, float)[:, None] * data.alphas.disp
    return np.clip(np.asarray(mu, float), -w_disp, w_disp)


def solve_interior(data: ProblemData, ipm_tol: float = 1e-6, max_rounds: int = 6,
                   ipm_settings: dict | None = None) -> LpSolution:
    """PIQP's interior point on the stacked LP alone: a near-optimal, UNCERTIFIED solution.

    For LOPF iterations whose solution only serves as the next linearization point and
    trust-region center (:func:`evdispatch.controller.dayahead.plan.solve_dispatch` certifies the last
    one with :func:`solve_decomposed`, warm from this plan and these multipliers). Lazy rows
    of the GRID families (voltage, current, GCP polygon and power factor) that the interior
    point violates are added and the LP solved again (at most ``max_rounds`` times). The
    converter polygons are left to the certificate: where the battery reactive power is
    (nearly) free, an interior point (the centre of the optimal face) spreads it and crosses
    some polygon faces, and every such round would cost a whole interior point (measured on
    Day 1, 10 scenarios, before ``Alphas.bess_q``: 3-4 rounds per LOPF iteration, for an
    operating point whose active powers, SoC and grid rows are right). The columns satisfy
    the base rows and the grid rows within the interior point's tolerance ``ipm_tol``, not
    exactly.
    ``stats.status`` is "Interior", ``stats.gap_rel`` NaN; ``duals`` are the multipliers of
    the plan copies.
    """
    T = data.n_slots
    t0 = time.perf_counter()
    blocks, a, lo, hi, c, clo, chi, offs, row_scen, p_lo, p_hi = _stacked_problem(data)
    stats = SolveStats(method="ipm (uncertified)", status="Interior")
    stats.lazy_rows = {f: 0 for f in LAZY_FAMILIES}
    stats.build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    for rnd in range(max_rounds):
        t_r = time.perf_counter()
        status, x, y, n_it = _ipm(a, lo, hi, c, clo, chi, ipm_tol, ipm_settings)
        stats.iterations += n_it
        stats.history.append((rnd + 1, np.nan, np.nan, n_it, time.perf_counter() - t_r, 0.0))
        if status == "PrimalInfeasible":
            _raise_scenario_infeasible(data, None)
        if status != "Solved":
            log.warning("day-ahead LP: interior point status '%s'; solving the LP with the "
                        "certificate instead", status)
            return solve_decomposed(data)
        found = {f: 0 for f in LAZY_FAMILIES}
        new = _stacked_lazy_rows(data, blocks, _split(x, blocks, offs, T), offs, c.size,
                                 found, only_if_violated=True, families=GRID_FAMILIES)
        if not new:
            break
        if rnd == max_rounds - 1:  # the point and duals stay those of the rows solved
            log.warning("day-ahead LP: lazy rows still violated after %d interior-point "
                        "rounds (left to the certificate)", max_rounds)
            break
        stats.lazy_rows = {f: stats.lazy_rows[f] + found[f] for f in LAZY_FAMILIES}
        a, lo, hi, row_scen = _add_stacked(a, lo, hi, row_scen, new)
    p, mu = _plan_and_multipliers(data, a, row_scen, x, y, p_lo, p_hi)
    x = x.copy()
    x[:T] = p
    stats.solve_s = time.perf_counter() - t1
    stats.objective = float(c @ x)
    stats.n_cols, stats.n_rows, stats.nnz = int(c.size), int(a.shape[0]), int(a.nnz)
    return LpSolution(p.copy(), _split(x, blocks, offs, T), blocks, stats.objective, stats,
                      duals=mu, source=data)


def solve_decomposed(
    data: ProblemData,
    tol_rel: float = 1e-4,
    max_rounds: int = 6,
    n_workers: int = 2,
    ipm_tol: float = 1e-6,
    ipm_settings: dict | None = None,
    options: dict | None = None,
    progress=None,
    warm: tuple | None = None,
    warm_tol_rel: float | None = None,
    blocks: list[Block] | None = None,
) -> LpSolution:
    """Interior point on the whole LP, then an exact certificate from the scenario LPs.

    1. The stacked LP (base rows plus the lazy rows found so far) is solved by PIQP's
       interior point: a near-optimal plan ``p`` and the multipliers ``mu_s`` of the plan
       copies (:func:`_plan_and_multipliers`: every row's dual times its plan coefficient).
    2. Every scenario LP is solved exactly by HiGHS with the plan fixed at ``p`` (lazy rows
       added until every row of the full LP holds): their sum is the objective of a feasible
       point, the upper bound ``U``.
    3. With these ``mu_s`` the Lagrangian of the copies ``p_s = p`` gives the lower bound
       ``L = sum_s min_{x_s, p_s} (f_s + mu_s . p_s) + min_p (-sum_s mu_s) . p`` over the
       box of :func:`p_disp_bounds` (it contains an optimal plan), each scenario term solved exactly by HiGHS (warm, from step 2's basis).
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
    blocks : the scenario blocks of ``data`` if already built (e.g. by the interior point
        that gave ``warm``).

    Returns
    -------
    LpSolution at the plan ``p``; its columns satisfy every row of the full LP;
    ``stats.gap_rel`` is the certified gap.
    """
    T = data.n_slots
    S = data.n_scenarios
    t0 = time.perf_counter()
    if blocks is None:
        blocks = [build_block(data, s) for s in range(S)]
    p_lo, p_hi = _plan_box(data, blocks)
    a = None  # the stacked LP, built for the first interior-point round
    stats = SolveStats(method=f"ipm+certificate(workers={n_workers})")
    lazy_count = {f: 0 for f in LAZY_FAMILIES}
    stats.build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    best = None
    best_mu = None
    stats.lower_bound = -np.inf
    failed = None
    with _Pool(data, n_workers, options, blocks) as pool:
        tol = ipm_tol
        if warm is not None:
            p = np.clip(np.asarray(warm[0], float), p_lo, p_hi)
            mu = _clip_multipliers(data, warm[1])
            t_r = time.perf_counter()
            ub, lb = _certificate(data, pool, p, mu, p_lo, p_hi)
            last_p = p
            stats.history.append((0, ub, lb, 0, 0.0, time.perf_counter() - t_r))
            best, best_mu, stats.lower_bound = (p.copy(), ub), mu, lb
            if progress is not None:
                progress(0, ub, lb)
        wtol = tol_rel if warm_tol_rel is None else warm_tol_rel
        warm_ok = best is not None and best[1] - stats.lower_bound <= wtol * max(abs(best[1]), 1)
        for rnd in range(0 if warm_ok else max_rounds):
            if a is None:
                t_b = time.perf_counter()
                _, a, lo, hi, c, clo, chi, offs, row_scen, _, _ = _stacked_problem(data, blocks)
                stats.build_s += time.perf_counter() - t_b
            t_r = time.perf_counter()
            status, x, y, n_it = _ipm(a, lo, hi, c, clo, chi, tol, ipm_settings)
            t_ipm = time.perf_counter() - t_r
            stats.iterations += n_it
            if status != "Solved":
                if status == "PrimalInfeasible":
                    _raise_scenario_infeasible(data, pool)
                failed = status
                break
            p, mu = _plan_and_multipliers(data, a, row_scen, x, y, p_lo, p_hi)
            ub, lb = _certificate(data, pool, p, mu, p_lo, p_hi)
            last_p = p
            # (round, upper, lower, IPM iterations, IPM wall [s], certificate wall [s])
            stats.history.append((rnd + 1, ub, lb, n_it, t_ipm, time.perf_counter() - t_r - t_ipm))
            if progress is not None:
                progress(rnd + 1, ub, lb)
            if best is None or ub < best[1]:
                best, best_mu = (p.copy(), ub), mu
            stats.lower_bound = max(stats.lower_bound, lb)
            if best[1] - stats.lower_bound <= tol_rel * max(abs(best[1]), 1.0):
                break
            new = _stacked_lazy_rows(data, blocks, _split(x, blocks, offs, T), offs, c.size,
                                     lazy_count)
            a, lo, hi, row_scen = _add_stacked(a, lo, hi, row_scen, new)
            if not new:
                tol = max(tol * 0.01, 1e-12)
        got = None
        if best is not None:
            if not np.array_equal(best[0], last_p):  # the returned columns: the best plan's
                pool.certify(best[0], np.zeros((S, T)), best[0], best[0])
            got = pool.results()
    if got is None:
        # the interior point gave up (iteration limit, numerical trouble) before any plan was
        # certified: the exact simplex on the whole LP, slower but never approximate
        log.warning("day-ahead LP: interior point status '%s'; solving the whole LP with HiGHS "
                    "simplex instead", failed)
        sol = solve_monolithic(data, options=options)
        sol.stats.method += f" (interior point: {failed})"
        return sol
    stats.solve_s = time.perf_counter() - t1
    ub = best[1]
    stats.objective = ub
    stats.gap_rel = (ub - stats.lower_bound) / max(abs(ub), 1.0)
    stats.status = "Optimal" if stats.gap_rel <= max(tol_rel, warm_tol_rel or 0.0) else "gap"
    stats.lazy_rows = {f: lazy_count[f] + sum(r[1][f] for r in got) for f in LAZY_FAMILIES}
    stats.n_subsolves = int(sum(r[2] for r in got))
    if a is not None:
        stats.n_cols, stats.n_rows, stats.nnz = int(c.size), int(a.shape[0]), int(a.nnz)
    else:  # the stacked LP of the base rows, counted from its blocks
        stats.n_cols = T + sum(b.c.size - T for b in blocks)
        stats.n_rows = sum(b.a.shape[0] for b in blocks)
        stats.nnz = sum(b.a.nnz for b in blocks)
    return LpSolution(best[0].copy(), [r[0] for r in got], blocks, ub, stats, duals=best_mu,
                      source=data)


def _raise_scenario_infeasible(data, pool, s=None, status="Infeasible"):
    """Close the workers (if any), find an infeasible scenario (if not given) and raise
    SolverError."""
    if pool is not None:
        pool.close()
    if s is None:
        for k in range(data.n_scenarios):
            one = _scenario_data(data, k)
            try:
                _solve_monolithic_raw(one, check=False)
            except SolverError:
                s = k
                break
    if s is None:
        raise SolverError("day-ahead LP infeasible (interior point) but no scenario alone is",
                          status=status)
    one = _scenario_data(data, s)
    fam = diagnose_infeasible(one)
    hint = f"; it becomes feasible without the '{fam}' constraints" if fam else ""
    raise SolverError(f"day-ahead LP: scenario {s} is infeasible{hint}", family=fam,
                      status=status)


#: Scenario count from which ``solve(method="auto")`` uses :func:`solve_decomposed`.
AUTO_DECOMPOSED_FROM = 4


def solve(data: ProblemData, method: str = "auto", certify: bool = True, **kw) -> LpSolution:
    """Solve the dispatch LP: ``monolithic``, ``decomposed`` or ``auto`` (by size).

    ``certify=False`` lets the decomposed method stop at the interior point
    (:func:`solve_interior`); the monolithic solve is exact anyway.
    """
    if method == "auto":
        method = "monolithic" if data.n_scenarios < AUTO_DECOMPOSED_FROM else "decomposed"
    if method == "monolithic":
        return solve_monolithic(data, options=kw.get("options"))
    if method != "decomposed":
        raise ValueError(f"unknown method '{method}'")
    if not certify:
        return solve_interior(data, **{k: v for k, v in kw.items()
                                       if k in ("ipm_tol", "max_rounds", "ipm_settings")})
    return solve_decomposed(data, **kw)


def certify(data: ProblemData, sol: LpSolution, **kw) -> LpSolution:
    """The certified solution of ``data`` from an uncertified one (:func:`solve_interior`):
    the certificate at its plan and multipliers; if that gap does not close, the full
    :func:`solve_decomposed`. Certified solutions are returned as they are. The scenario
    blocks of ``sol`` are reused when it was solved from this very ``data`` (identity), and
    rebuilt otherwise."""
    if sol.stats.status != "Interior":
        return sol
    blocks = sol.blocks if sol.source is data else None  # built from this very data
    return solve_decomposed(data, warm=(sol.p_disp_kw, sol.duals), blocks=blocks, **kw)
