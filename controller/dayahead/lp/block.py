"""One scenario's LP block: its columns (:class:`ColumnLayout`) and its base rows.

Only the dispatch plan ``p_disp[t]`` couples the scenarios: every block has the shared plan
as its first T columns, then the scenario's own columns. Equality-defined quantities are
eliminated: the GCP powers ``p0, q0`` and the voltages and currents are affine in the
decisions given the LOPF, so they are substituted, never variables. EV SoCs are eliminated
too (charging is monotone, so only the departure SoC matters: one row).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from evdispatch.controller.dayahead.lp.data import EvWindow, ProblemData


# --------------------------------------------------------------------------------------------
# Column layout
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BessColumns:
    """Column slices of one battery: charging/discharging power and reactive power split
    into nonnegative parts [kW, kvar], SoC at the end of each slot."""

    p_plus: slice
    p_minus: slice
    q_plus: slice
    q_minus: slice
    soc: slice


@dataclass(frozen=True)
class EvColumns:
    """Column slices of one EV window: plug power [kW] per connected slot, the epigraph of
    its slot-to-slot variation, the SoC shortfall at departure; and the window itself."""

    p: slice
    dp: slice
    short: slice
    window: EvWindow


@dataclass(frozen=True)
class ColumnLayout:
    """Where every quantity of a block lies among its columns.

    ``p_disp`` is the shared plan; ``e_plus - e_minus = p_disp - p0`` the tracking error;
    ``q_plus - q_minus = q0`` the GCP reactive power.
    """

    p_disp: slice
    e_plus: slice
    e_minus: slice
    q_plus: slice
    q_minus: slice
    bess: tuple[BessColumns, ...]
    ev: tuple[EvColumns, ...]
    n_cols: int

    def structure(self) -> tuple:
        """A hashable key equal for blocks with the same columns (the same EV windows'
        lengths)."""
        ev = tuple((e.p.start, e.p.stop, e.dp.stop, e.short.stop) for e in self.ev)
        return (self.n_cols, len(self.bess), ev)


class _Columns:
    """Appends column families, each with its cost and bounds."""

    def __init__(self):
        self.n = 0
        self.c, self.lo, self.hi = [], [], []

    def add(self, n, cost, lb, ub) -> slice:
        sl = slice(self.n, self.n + n)
        self.c.append(_filled(cost, n))
        self.lo.append(_filled(lb, n))
        self.hi.append(_filled(ub, n))
        self.n += n
        return sl


class _Rows:
    """Appends row families as COO pieces in the block's columns."""

    def __init__(self):
        self.n = 0
        self.rows, self.cols, self.vals, self.lo, self.hi = [], [], [], [], []

    def add(self, r, cc, v, rlo, rhi) -> None:
        self.rows.append(np.asarray(r) + self.n)
        self.cols.append(np.asarray(cc))
        self.vals.append(np.asarray(v, float))
        self.lo.append(np.asarray(rlo, float))
        self.hi.append(np.asarray(rhi, float))
        self.n += len(rlo)


def _idx(sl: slice) -> np.ndarray:
    return np.arange(sl.start, sl.stop)


def _filled(x, n: int) -> np.ndarray:
    """A new float array of length ``n`` from a scalar or an array broadcastable to it."""
    if isinstance(x, (float, int)):
        return np.full(n, float(x))
    return np.broadcast_to(np.asarray(x, float), (n,)).copy()


# --------------------------------------------------------------------------------------------
# Polygons
# --------------------------------------------------------------------------------------------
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
    round would find only the slots that the EV energy had just moved to. Empty without a
    finite limit or with the family disabled.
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


def _center_in_polygons(data: ProblemData, layout: ColumnLayout, x0: np.ndarray) -> np.ndarray:
    """A trust-region center with each battery's reactive power scaled into its converter
    polygon (active power, hence SoC, kept). An interior point of the LP without the polygon
    rows can lie outside; a small box around it could then miss the polygon and make the next
    LP infeasible."""
    x0 = x0.copy()
    for bc, bp in zip(layout.bess, data.bess, strict=True):
        p = x0[bc.p_plus] - x0[bc.p_minus]
        q = np.abs(x0[bc.q_plus] - x0[bc.q_minus])
        q_max = q_max_in_polygon(np.clip(p, -bp.s_kva, bp.s_kva), bp.s_kva, data.polygon_sides)
        k = np.where(q > q_max, q_max / np.maximum(q, 1e-300), 1.0)
        x0[bc.q_plus] *= k
        x0[bc.q_minus] *= k
    return x0


# --------------------------------------------------------------------------------------------
# The block
# --------------------------------------------------------------------------------------------
@dataclass
class Block:
    """The LP of one scenario with the shared ``p_disp`` as its first T columns.

    ``a`` (CSR), ``row_lo``/``row_hi``, ``c``, ``col_lo``/``col_hi``; ``layout`` names the
    columns; ``inj_*`` list the controllable injection columns (column, slot, bus, kind 0=p
    1=q, sign, the device rating [kVA, kW] that the trust region scales with) used to build
    grid rows.
    """

    a: sp.csr_matrix
    row_lo: np.ndarray
    row_hi: np.ndarray
    c: np.ndarray
    col_lo: np.ndarray
    col_hi: np.ndarray
    layout: ColumnLayout
    inj_col: np.ndarray
    inj_t: np.ndarray
    inj_bus: np.ndarray
    inj_kind: np.ndarray
    inj_sign: np.ndarray
    inj_rating: np.ndarray


def terminal_floor(data: ProblemData, bp) -> float:
    """The SoC a battery must end the day at or above (with the terminal row): its start, or
    the reference in its window."""
    ref = data.bess_soc_terminal_ref
    return bp.soc_init if ref is None else min(max(ref, bp.soc_min), bp.soc_max)


def _shortfall_cost(data: ProblemData, w_ev: float, evw: EvWindow, st) -> float:
    """The cost of a unit of SoC short at departure (``w_ev``: the EV terms' weight): the kWh
    short per slot (ours) or the paper's 3600 / dt, per plug if asked (the product in the
    order of the code before these settings, so that our defaults give the same floats)."""
    c = w_ev * (evw.e_kwh if data.ev_shortfall_cost == "energy" else 1.0) / data.dt_h
    return c / max(st.n_plugs, 1) if data.ev_shortfall_per_plug else c


def _cat(parts, dtype=None) -> np.ndarray:
    out = np.concatenate(parts) if parts else np.zeros(0, dtype or float)
    return out.astype(dtype) if dtype is not None else out


class _Injections:
    """One entry per injection column: its slot, bus, kind (0 = P, 1 = Q), sign in the
    bus injection and rating, gathered family by family and concatenated once."""

    def __init__(self):
        self.parts: list[tuple] = []

    def add(self, cols: np.ndarray, t: np.ndarray, bus: int, kind: int, sign: float,
            rating) -> None:
        n = len(cols)
        self.parts.append((cols, t, np.full(n, bus), np.full(n, kind), np.full(n, sign),
                           np.broadcast_to(np.asarray(rating, float), (n,))))

    def arrays(self) -> tuple[np.ndarray, ...]:
        """(col, t, bus, kind, sign, rating), each one array."""
        dtypes = (int, int, int, int, None, None)
        return tuple(_cat([p[i] for p in self.parts], dt) for i, dt in enumerate(dtypes))


def _add_columns(data: ProblemData, s: int, cols: _Columns,
                 inj: _Injections) -> ColumnLayout:
    """The columns of scenario ``s``: the first-stage dispatch and its tracking errors, each
    battery's P/Q halves and SoC, each EV window's power, ramp and shortfall."""
    T = data.n_slots
    w = float(data.weights[s])
    al = data.alphas
    t_idx = np.arange(T)
    pm = data.p_disp_max_kw
    pd_sl = cols.add(T, 0.0, -pm, pm)
    ep_sl = cols.add(T, w * al.disp, 0.0, np.inf)
    em_sl = cols.add(T, w * al.disp, 0.0, np.inf)
    fp_sl = cols.add(T, w * al.q, 0.0, np.inf)
    fm_sl = cols.add(T, w * al.q, 0.0, np.inf)

    bess_cols = []
    for bp in data.bess:
        p_plus = cols.add(T, w * al.bess, 0.0, bp.s_kva)
        p_minus = cols.add(T, w * al.bess, 0.0, bp.s_kva)
        q_plus = cols.add(T, w * al.bess_q, 0.0, bp.s_kva)
        q_minus = cols.add(T, w * al.bess_q, 0.0, bp.s_kva)
        soc_lo = np.full(T, bp.soc_min)
        if data.bess_soc_terminal and "soc_terminal" not in data.disabled:
            soc_lo[-1] = max(bp.soc_min, terminal_floor(data, bp))
        if "soc_bounds" in data.disabled:
            soc = cols.add(T, 0.0, -np.inf, np.inf)
        else:
            soc = cols.add(T, 0.0, soc_lo, bp.soc_max)
        for sl, kind, sign in ((p_plus, 0, 1.0), (p_minus, 0, -1.0), (q_plus, 1, 1.0),
                               (q_minus, 1, -1.0)):
            inj.add(_idx(sl), t_idx, bp.bus, kind, sign, bp.s_kva)
        bess_cols.append(BessColumns(p_plus, p_minus, q_plus, q_minus, soc))

    ev_cols = []
    for evw in data.ev[s]:
        n = evw.k1 - evw.k0
        st = data.evcs[evw.station]
        w_ev = w * al.evcs * data.ev_cost_scale
        var_cost = w_ev / ((T - 1) * max(st.n_plugs, 1))
        cost = np.zeros(n)
        cost[0] += var_cost  # ramp from 0 at arrival
        cost[-1] += var_cost  # ramp to 0 at departure
        p_sl = cols.add(n, cost, 0.0, np.asarray(evw.p_max_kw, float))
        dp_sl = cols.add(max(n - 1, 0), var_cost, 0.0, np.inf)
        e_short = max(evw.soc_target - evw.soc_arrival, 0.0)
        short_sl = cols.add(1, _shortfall_cost(data, w_ev, evw, st), 0.0, e_short)
        ev_cols.append(EvColumns(p_sl, dp_sl, short_sl, evw))
        inj.add(_idx(p_sl), np.arange(evw.k0, evw.k1), st.bus, 0, 1.0, evw.p_max_kw)
    return ColumnLayout(pd_sl, ep_sl, em_sl, fp_sl, fm_sl, tuple(bess_cols), tuple(ev_cols),
                        cols.n)


def _tracking_rows(data: ProblemData, s: int, lay: ColumnLayout, inj: tuple,
                   rows: _Rows) -> None:
    """p_disp - e+ + e- - (dp0 @ x) = p0_c (so p_disp - p0 = e+ - e-), and
    f+ - f- - (dq0 @ x) = q0_c (so q0 = f+ - f-)."""
    T = data.n_slots
    g = data.grid
    t_idx = np.arange(T)
    inj_col, inj_t, inj_bus, inj_kind, inj_sign, _ = inj
    kp = np.where(inj_kind == 0, g.dp0_dp[s, inj_t, inj_bus], g.dp0_dq[s, inj_t, inj_bus])
    kq = np.where(inj_kind == 0, g.dq0_dp[s, inj_t, inj_bus], g.dq0_dq[s, inj_t, inj_bus])
    rows.add(
        np.concatenate([t_idx, t_idx, t_idx, inj_t]),
        np.concatenate([_idx(lay.p_disp), _idx(lay.e_plus), _idx(lay.e_minus), inj_col]),
        np.concatenate([np.ones(T), -np.ones(T), np.ones(T), -kp * inj_sign]),
        g.p0_c[s],
        g.p0_c[s],
    )
    rows.add(
        np.concatenate([t_idx, t_idx, inj_t]),
        np.concatenate([_idx(lay.q_plus), _idx(lay.q_minus), inj_col]),
        np.concatenate([np.ones(T), -np.ones(T), -kq * inj_sign]),
        g.q0_c[s],
        g.q0_c[s],
    )


def _bess_rows(data: ProblemData, lay: ColumnLayout, rows: _Rows) -> None:
    """SoC dynamics: soc_t - soc_{t-1} - dt/E (p+ - p-) = 0, with soc_{-1} = soc_init."""
    T = data.n_slots
    t_idx = np.arange(T)
    for bc, bp in zip(lay.bess, data.bess, strict=True):
        pp, pn, soc = _idx(bc.p_plus), _idx(bc.p_minus), _idx(bc.soc)
        k = data.dt_h / bp.e_kwh
        rhs = np.zeros(T)
        rhs[0] = bp.soc_init
        rows.add(
            np.concatenate([t_idx, t_idx[1:], t_idx, t_idx]),
            np.concatenate([soc, soc[:-1], pp, pn]),
            np.concatenate([np.ones(T), -np.ones(T - 1), -k * np.ones(T), k * np.ones(T)]),
            rhs,
            rhs,
        )


def _ev_rows(data: ProblemData, lay: ColumnLayout, rows: _Rows) -> None:
    """Per EV window: the departure SoC (with its shortfall) and SoC <= 1, and the epigraph
    of the charging power's variation."""
    for evc in lay.ev:
        evw = evc.window
        pc, uc, sc = _idx(evc.p), _idx(evc.dp), _idx(evc.short)
        n = len(pc)
        k = data.dt_h / evw.e_kwh
        need = max(evw.soc_target - evw.soc_arrival, 0.0)
        rows.add(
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
            rows.add(
                np.concatenate([r, r, r, m + r, m + r, m + r]),
                np.concatenate([uc, pc[1:], pc[:-1], uc, pc[1:], pc[:-1]]),
                np.concatenate([np.ones(m), -np.ones(m), np.ones(m), np.ones(m), np.ones(m),
                                -np.ones(m)]),
                np.zeros(2 * m),
                np.full(2 * m, np.inf),
            )


def _gcp_vertex_rows(data: ProblemData, s: int, lay: ColumnLayout, rows: _Rows) -> None:
    """The GCP polygon's two faces at its import (+p) and export (-p) vertices in every slot
    where the GCP active power can reach them; the other faces stay lazy."""
    faces = gcp_vertex_faces(data, s)
    if not faces:
        return
    cos_, sin_, off_ = _polygon(data.polygon_sides)
    fam = [_idx(sl) for sl in (lay.p_disp, lay.e_plus, lay.e_minus, lay.q_plus, lay.q_minus)]
    for k, tt in faces:
        n = tt.size
        rows.add(
            np.tile(np.arange(n), 5),
            np.concatenate([c[tt] for c in fam]),
            np.repeat([cos_[k], -cos_[k], cos_[k], sin_[k], -sin_[k]], n),
            np.full(n, -np.inf),
            np.full(n, data.grid.gcp_s_max_kva * off_),
        )


def _station_rows(data: ProblemData, s: int, lay: ColumnLayout, rows: _Rows) -> None:
    """Sum of a station's plug powers <= its p_max, only in the slots where it can bind."""
    if "station_limit" in data.disabled:
        return
    T = data.n_slots
    plug_caps = _plug_caps_kw(data, s)
    for si, st in enumerate(data.evcs):
        tt = np.flatnonzero(plug_caps[si] > st.p_max_kw + 1e-9)
        if tt.size == 0:
            continue
        rmap = -np.ones(T, int)
        rmap[tt] = np.arange(tt.size)
        rr, cc_ = [], []
        for evc in lay.ev:
            evw = evc.window
            if evw.station != si:
                continue
            ts = np.arange(evw.k0, evw.k1)
            sel = rmap[ts] >= 0
            rr.append(rmap[ts[sel]])
            cc_.append(_idx(evc.p)[sel])
        rr = np.concatenate(rr)
        rows.add(rr, np.concatenate(cc_), np.ones(rr.size), np.full(tt.size, -np.inf),
                 np.full(tt.size, st.p_max_kw))


def _column_bounds(data: ProblemData, s: int, lay: ColumnLayout, cols: _Columns,
                   inj: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The columns' bounds, with a fixed dispatch and the trust region around the
    linearization's point applied."""
    T = data.n_slots
    inj_col, rating = inj[0], inj[5]
    col_lo = np.concatenate(cols.lo)
    col_hi = np.concatenate(cols.hi)
    if data.p_disp_fixed is not None:
        col_lo[:T] = data.p_disp_fixed
        col_hi[:T] = data.p_disp_fixed
    if data.trust is not None and inj_col.size:
        x0 = np.asarray(data.trust.center[s], float)
        if x0.shape != col_lo.shape:
            raise ValueError(f"trust region center of scenario {s} has {x0.size} columns, "
                             f"the block {col_lo.size}")
        x0 = _center_in_polygons(data, lay, x0)
        ctr = np.clip(x0[inj_col], col_lo[inj_col], col_hi[inj_col])
        r = data.trust.frac * rating
        col_lo[inj_col] = np.maximum(col_lo[inj_col], ctr - r)
        col_hi[inj_col] = np.minimum(col_hi[inj_col], ctr + r)
    return col_lo, col_hi


def build_block(data: ProblemData, s: int) -> Block:
    """Assemble the base (always present) rows of scenario ``s`` as a sparse block."""
    cols, gathered = _Columns(), _Injections()
    layout = _add_columns(data, s, cols, gathered)
    inj = gathered.arrays()
    rows = _Rows()
    _tracking_rows(data, s, layout, inj, rows)
    _bess_rows(data, layout, rows)
    _ev_rows(data, layout, rows)
    _gcp_vertex_rows(data, s, layout, rows)
    _station_rows(data, s, layout, rows)
    a = sp.csr_matrix(
        (np.concatenate(rows.vals), (np.concatenate(rows.rows), np.concatenate(rows.cols))),
        shape=(rows.n, cols.n),
    )
    col_lo, col_hi = _column_bounds(data, s, layout, cols, inj)
    return Block(a, np.concatenate(rows.lo), np.concatenate(rows.hi), np.concatenate(cols.c),
                 col_lo, col_hi, layout, *inj)
