r"""Real-time MPC: tracks the dispatch plan's 5-min energy with the BESS and EV chargers.

``Mpc(cfg)`` is built once per configuration: network, variable and constraint layout and
the sparsity pattern of the QP. ``Mpc.step(MpcInputs) -> MpcDecision`` linearizes the grid
at the estimated state, writes the new data into the same pattern and re-solves: with PIQP
(default, ``realtime.solver``) by ``update`` of the set-up solver, which keeps its symbolic
factorization; with OSQP by ``update`` and a warm start. The interior point takes a steady
~20 iterations whatever the state, where the ADMM's count varies with it by two orders of
magnitude, so its worst case, not its median, sets the MPC's p99 (see benchmarks/mpc.py).
``step`` never raises on a solver failure: a failed, infeasible or timed-out solve comes
back as ``status != "ok"`` with no set-points, so the loop can take its fallback.

Time grid
---------
From now to the end of the current plan slot, fine steps of ``period_s`` (the last one
shorter; unused fine steps have length 0 and carry no energy), then one coarse step per
following plan slot until ``horizon_s`` is covered. With ``period_s = 30``, a 300-s plan
and a 3600-s horizon: 10 fine + 12 coarse steps, a fixed layout for every cycle.

Model (load convention; per step k of length ``dt_k``)
-----------------------------------------------------
- Decisions: BESS ``p_b,k``, ``q_b,k``; EV limits ``u_e,k`` (a plug's limit = the power the
  EV draws once it follows it); GCP ``p_k``, ``q_k``; BESS SoC at the step end; per plan
  slot j the tracking error ``d_j`` [kWh]; per plug the EV shortfalls [kWh].
- Charger actuation lag (IEC 61851: PWM updated at most every 5 s, then the EV's own
  response): in the first step the EV keeps its metered power for ``ev_lag_s``, so its mean
  power is ``(lag p_meas + (dt_0 - lag) u_0) / dt_0``; a plug whose EV leaves inside a step
  counts that step's fraction before departure.
- LOPF at the estimated state (:func:`evdispatch.controller.grid.lopf.linearize` at the
  estimated bus injections): ``y_k = y0 + A (x_k - x0)`` for the bus voltages, branch
  currents and GCP power, with ``x_k`` the forecast uncontrollable injections (their change
  from now, added to the estimated state) plus the controllable ones. Hard limits:
  ``v_min <= |E| <= v_max``, ``|I| <= ampacity``, GCP and BESS apparent power inside
  inscribed polygons of their circles.
- Tracking: slot 0: ``e_slot + sum_fine p_k dt_k - E_dp,0 = d_0`` (what has already flowed
  counts); later slots ``p_k dt - E_dp,j = d_j``.
- BESS: ``soc_k = soc_{k-1} + p_k dt_k / E`` inside its window (widened to include the
  present SoC so that a battery outside it is feasible and may only move back), live power
  limits, and a soft terminal SoC toward the plan's trajectory at the horizon end.
- EVs: energy need from the session (target SoC or energy; a default where the session
  does not say) by the departure (a default dwell after arrival where unknown). Within the
  horizon the EV must get what it could no longer get after the horizon ("must" shortfall)
  and its pro-rata share of the need ("fair" shortfall, per unit of its need so that the
  EVs share a shortage in proportion to their needs); the change of the limit from step to
  step is penalized. Plug, EV and station ratings are bounds.

IEC 61851 (no binaries in a QP)
-------------------------------
An AC plug's limit is 0 or at least 6 A per phase (``Plug.p_min_kw``), and at most
``max_active_plugs`` plugs of a station charge at once. Only the first step's limit is
sent, so only it must obey: the later steps stay relaxed (their mean power between 0 and
the minimum is what switching the EV on and off inside the step would give). The step is
solved relaxed; where a first-step limit lands strictly between 0 and the minimum, or more
plugs than allowed are on, :func:`~evdispatch.controller.realtime.envelope.station_limits`
decides (the nearer of 0 and the minimum; the largest limits stay on) and the step is
re-solved with those bounds fixed, so that the rest of the plan (BESS, other EVs, later
steps) takes up the energy the rounding moved. The envelope applies the same rule to every
set-point, whatever proposed it.

Softening order
---------------
Everything but the grid limits is a penalty, lightest first: the terminal SoC preference,
the tracking error (``w_track``), the EVs' fair share (``w_ev_fair``), the EVs' must-have
energy (``w_ev_must``), so tracking gives way first and EV service last. The grid limits
are hard. Where no decision can keep them (uncontrolled charging or a PV peak beyond what
the batteries and chargers can offset, a limit set below the grid's state) the solve is
primal infeasible, and the step is solved once more with the limits elastic: each bus's
undervoltage and overvoltage and each branch's overload, per step and in percent, a column
of its own with a linear and a quadratic penalty (``w_grid_lin``, ``w_grid``) far above
every other term, summed over the rows, so that a violation that no decision can reduce at
one bus does not leave the others unattended. The step then takes the decisions that break
the limits least, instead of failing to a fallback that knows nothing of the grid, and
``stats.softened`` names ``grid``. The elastic columns are in the layout always, pinned to
zero and out of the solver's pattern in the first solve, so a feasible step solves the QP
it solved without them (PIQP, with them always live, took up to its iteration limit on
hard steps of the 4x ELL, or stopped on a false "primal infeasible" at lighter weights).
"""

from __future__ import annotations

import datetime as dt
import math
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from evdispatch.controller.grid import lopf
from evdispatch.controller.realtime.envelope import station_bounds, station_limits
from evdispatch.controller.realtime.types import (
    MpcDecision,
    MpcInputs,
    MpcStats,
    PlugInput,
    plug_key,
)
from evdispatch.errors import ConvergenceError
from evdispatch.physics.network import Network, build_network

__all__ = ["Mpc", "MpcOptions"]

#: Largest violation an elastic row can take: a voltage's [%] and a branch current's [% of
#: its ampacity], far beyond any state the load flow converges for (bounded, so that PIQP
#: never takes the recession of a voltage row's two columns for infeasibility).
GRID_SLACK_MAX_PCT = (50.0, 1000.0)


@dataclass(frozen=True)
class MpcOptions:
    """Settings of the MPC.

    Attributes
    ----------
    period_s : float
        MPC period = length of the fine steps [s] (``realtime.period_s``).
    horizon_s : float
        Prediction horizon [s] (``realtime.horizon_s``).
    slot_s : float
        Plan slot length [s] (``dayahead.dt_s``).
    ev_lag_s : float
        Actuation lag of a charger: time before an EV follows a new limit [s] (IEC 61851
        PWM update at most every 5 s plus the EV's own response, ~5 s).
    default_dwell_s : float
        Assumed stay of an EV whose departure is unknown, from its arrival [s].
    default_e_need_kwh : float
        Energy assumed wanted by an EV whose session gives neither target SoC nor energy.
    time_limit_s : float
        OSQP time limit; a solve that hits it is reported as ``timeout`` [s].
    w_track : float
        Weight of the squared slot-energy tracking error [1/kWh^2].
    w_terminal : float
        Weight of the squared terminal BESS energy deviation from the plan [1/kWh^2].
    w_ev_must, w_ev_fair : float
        Weights of the squared EV shortfalls divided by the need [1/kWh].
    w_ev_must_lin : float
        Linear (exact-penalty) weight of the must-have shortfall [1/kWh]: EV service wins
        over tracking while the tracking error is below ``w_ev_must_lin / (2 w_track)``
        kWh, at no cost in solver conditioning (a large quadratic weight slows ADMM).
    w_ev_var : float
        Weight of the squared change of an EV limit between steps, per plug rating^2 [-].
    w_bess_p, w_bess_q : float
        Regularization of the BESS active / reactive energy [1/(kW^2 h)].
    w_station_p : float
        Regularization of each station's settled power, as the BESS's [1/(kW^2 h)]: without
        it the station columns have no curvature and PIQP took more iterations and at times
        stopped on a false "primal infeasible".
    w_bess_var : float
        Weight of the squared change of the BESS power between the fine steps of the
        current slot [1/kW^2] (a steady set-point over the slot's remainder).
    w_grid_lin, w_grid : float
        Linear and quadratic weights of a bus's or branch's grid-limit violation in one step,
        per percent of voltage or of ampacity [1/%, 1/%^2], in the elastic re-solve of a
        step whose limits no decision can keep.
    polygon_sides : int
        Sides of the inscribed polygons of the apparent-power circles.
    eps_abs, eps_rel : float
        OSQP tolerances.
    max_iter : int
        OSQP iteration limit (reported as ``failed`` when hit).
    solver : {"piqp", "osqp"}
        QP solver (``realtime.solver``): PIQP's interior point (default: a steady ~20
        iterations whatever the state, so a short p99) or OSQP's warm-started ADMM.
    ipm_eps : float
        PIQP's absolute and relative tolerances of the residuals (its duality-gap test
        keeps its tighter defaults: at 1e-6 it stops short of the optimum of EV shares).
    ipm_max_iter : int
        PIQP iteration limit (reported as ``failed`` when hit).
    iec_rounding : {"energy", "nearest"}
        How a first-step AC limit between 0 and the IEC 61851 minimum is rounded
        (``realtime.iec_rounding``): to the nearer of the two, or (``energy``) up to the
        minimum for an EV that still needs energy when the batteries can take the
        difference.
    """

    period_s: float = 30.0
    horizon_s: float = 3600.0
    slot_s: float = 300.0
    ev_lag_s: float = 10.0
    default_dwell_s: float = 4 * 3600.0
    default_e_need_kwh: float = 20.0
    time_limit_s: float = 1.0
    w_track: float = 1.0
    w_terminal: float = 0.01
    w_ev_must: float = 10.0
    w_ev_must_lin: float = 20.0
    w_ev_fair: float = 0.3
    w_ev_var: float = 0.02
    w_bess_p: float = 1e-4
    w_bess_var: float = 1e-2
    w_bess_q: float = 1e-4
    w_station_p: float = 1e-4
    w_grid_lin: float = 1e3
    w_grid: float = 1.0
    polygon_sides: int = 8
    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    max_iter: int = 20000
    solver: str = "piqp"
    ipm_eps: float = 1e-6
    ipm_max_iter: int = 200
    ipm_kkt: str = "sparse_ldlt"
    iec_rounding: str = "nearest"

    @classmethod
    def from_config(cls, cfg, **overrides) -> MpcOptions:
        """Options from the config's ``realtime`` and ``dayahead`` blocks."""
        base = {"period_s": float(cfg.realtime.period_s),
                "horizon_s": float(cfg.realtime.horizon_s),
                "slot_s": float(cfg.dayahead.dt_s), "solver": str(cfg.realtime.solver),
                "iec_rounding": str(cfg.realtime.iec_rounding)}
        base.update(overrides)
        return cls(**base)


# --------------------------------------------------------------------------- one step's data


@dataclass(frozen=True)
class Devices:
    """The devices now, in the MPC's order (a stale device as None).

    ``meas_p_kw``, ``meas_q_kvar`` (n_bus,): their metered injections per bus; ``c_now``
    (2 nb + ne,): BESS p, BESS q and plug powers now; ``p_ev_kw`` (ne,): each connected
    EV's metered power."""

    bess: list
    plugs: list
    meas_p_kw: np.ndarray
    meas_q_kvar: np.ndarray
    c_now: np.ndarray
    p_ev_kw: np.ndarray


@dataclass(frozen=True)
class EvTargets:
    """Per plug (rows) and step (columns): presence and the actuation lag, and the energy
    the EVs are to get.

    The mean EV power of step k is ``alpha u_k + gamma u_prev(k) + beta`` (``beta`` in step
    0: the metered power held during the lag); the settled power (limits) is ``pres u_k``.
    ``u_hi``: the limit's upper bound [kW]; ``e_must``, ``e_fair``, ``e_need`` [kWh];
    ``u_prev``: the last limit [kW]; ``p_ref``: the scale of the limit-change penalty [kW].
    """

    pres: np.ndarray
    alpha: np.ndarray
    gamma: np.ndarray
    beta: np.ndarray
    prev_of: np.ndarray
    u_hi: np.ndarray
    e_must: np.ndarray
    e_fair: np.ndarray
    e_need: np.ndarray
    u_prev: np.ndarray
    p_ref: np.ndarray


@dataclass(frozen=True)
class PlanTargets:
    """What the plan asks over the horizon: slot energies ``e_dp`` [kWh] with their weights
    (0 past the plan's end), and each BESS's capacity, SoC now and SoC target at the horizon
    end (``term_w`` 0 for a stale BESS)."""

    e_dp: np.ndarray
    slot_w: np.ndarray
    e_cap: np.ndarray
    soc_now: np.ndarray
    soc_target: np.ndarray
    term_w: np.ndarray


@dataclass(frozen=True)
class StepData:
    """The numbers one step writes into the fixed pattern of the QP (``_assemble_a``,
    ``_assemble_p``): step lengths, the scaled LOPF blocks and the EV and plan weights.
    ``any_prev`` marks the pattern's data (every fine step may be the last used one)."""

    dt_s: np.ndarray
    a_v: np.ndarray
    a_i: np.ndarray
    a_p: np.ndarray
    a_q: np.ndarray
    alpha: np.ndarray
    gamma: np.ndarray
    pres: np.ndarray
    prev_of: np.ndarray
    e_cap_kwh: np.ndarray
    e_need_kwh: np.ndarray
    p_ref_kw: np.ndarray
    slot_w: np.ndarray
    term_w: np.ndarray
    any_prev: bool = False


@dataclass(frozen=True)
class LopfConstants:
    """The constant part of the LOPF rows per step: voltages [% of nominal], branch
    currents [per ampacity], GCP power [kW], [kvar]."""

    v_pct: np.ndarray
    i_pu: np.ndarray
    p_gcp_kw: np.ndarray
    q_gcp_kvar: np.ndarray


@dataclass(frozen=True)
class Bounds:
    """The QP's bounds and linear cost of one step: ``lo <= A x <= hi``, cost ``q'x``."""

    lo: np.ndarray
    hi: np.ndarray
    q: np.ndarray

    def fixed(self, i_lo: dict, i_hi: dict) -> Bounds:
        """A copy with the variables ``i_lo`` raised to and ``i_hi`` lowered to the given
        values (the IEC 61851 rounding)."""
        lo, hi = self.lo.copy(), self.hi.copy()
        for i, v in i_lo.items():
            lo[i] = v
        for i, v in i_hi.items():
            hi[i] = v
        return Bounds(lo, hi, self.q)


class _Entries:
    """Sparse entries in a fixed emission order (the pattern), values refreshed per step.

    Built once with indices (the pattern); with ``layout`` (that build's :meth:`layout`)
    only the values are kept, each block written into its slice of one array (the per-cycle
    path: no index arrays and no Python-level broadcasting)."""

    def __init__(self, layout: list | None = None):
        self._layout = layout
        self.r: list[np.ndarray] = []
        self.c: list[np.ndarray] = []
        self.v: list = []
        self.shapes: list[tuple] = []

    def add(self, rows, cols, vals):
        if self._layout is not None:
            self.v.append(vals)
            return
        rows, cols, vals = np.broadcast_arrays(np.atleast_1d(rows), np.atleast_1d(cols),
                                               np.atleast_1d(np.asarray(vals, float)))
        self.shapes.append(rows.shape)
        self.r.append(rows.ravel())
        self.c.append(cols.ravel())
        self.v.append(vals.ravel())

    def layout(self) -> list[tuple[int, int, tuple]]:
        """(start, end, shape) of each block in the values."""
        out, a = [], 0
        for r, shape in zip(self.r, self.shapes, strict=True):
            out.append((a, a + r.size, shape))
            a += r.size
        return out

    def values(self) -> np.ndarray:
        if self._layout is None:
            return np.concatenate([np.atleast_1d(v) for v in self.v])
        out = np.empty(self._layout[-1][1] if self._layout else 0)
        for (a, b, shape), v in zip(self._layout, self.v, strict=True):
            out[a:b].reshape(shape)[...] = v  # broadcasts as the pattern's build did
        return out

    def arrays(self):
        return (np.concatenate(self.r).astype(np.int64), np.concatenate(self.c).astype(np.int64),
                self.values())


class _Pattern:
    """CSC matrix with a fixed pattern; ``data(vals)`` orders new values as its ``data``."""

    def __init__(self, rows, cols, shape):
        key = rows * shape[1] + cols
        if np.unique(key).size != key.size:
            raise ValueError("duplicate entries in the QP pattern")
        probe = sp.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)),
                              shape=shape)
        probe.sort_indices()
        self.perm = probe.data.astype(np.int64) - 1
        self.shape = shape
        self.indices = probe.indices.copy()
        self.indptr = probe.indptr.copy()

    def data(self, vals: np.ndarray) -> np.ndarray:
        return np.asarray(vals, float)[self.perm]

    def matrix(self, vals: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((self.data(vals), self.indices.copy(), self.indptr.copy()),
                             shape=self.shape)


def _limited_rows(net: Network) -> tuple[np.ndarray, np.ndarray]:
    """The buses whose voltage and the branches whose current the MPC limits.

    Every non-slack bus's voltage. Of branches in series (joined at a bus with no resource,
    no shunt and no other branch) the current is one and the same phasor in per unit, so only
    the one with the smallest ampacity (per unit) of each such chain needs its row: the
    others can never bind first. On the campus site that leaves 38 of its 63 current rows.
    """
    n_bus, n_br = net.n_bus, net.n_branch
    v_rows = np.array([i for i in range(n_bus) if i != net.slack])
    deg = np.zeros(n_bus, int)
    np.add.at(deg, net.branch_from, 1)
    np.add.at(deg, net.branch_to, 1)
    with_res = set(int(b) for b in net.resource_bus.values())
    shunt = np.abs(np.asarray(net.b_shunt_pu)) > 0
    parent = list(range(n_br))

    def root(b):
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        return b

    at_bus: dict[int, list[int]] = {}
    for b in range(n_br):
        at_bus.setdefault(int(net.branch_from[b]), []).append(b)
        at_bus.setdefault(int(net.branch_to[b]), []).append(b)
    for bus, brs in at_bus.items():
        if (bus != net.slack and deg[bus] == 2 and bus not in with_res
                and not shunt[brs].any()):
            parent[root(brs[0])] = root(brs[1])
    # in per unit of each branch's own base: a transformer's amperes are its hv side's
    amp = np.where(np.isfinite(net.ampacity_a), net.ampacity_a, np.inf) / net.i_base_a
    keep: dict[int, int] = {}
    for b in range(n_br):
        r = root(b)
        if r not in keep or amp[b] < amp[keep[r]]:
            keep[r] = b
    return v_rows, np.array(sorted(keep.values()), dtype=np.int64)


@dataclass(frozen=True)
class _Solution:
    """What a QP back end returns: its status text, the primal point and statistics."""

    status: str
    x: np.ndarray | None
    iterations: int
    objective: float
    run_ms: float


def _inf(a: np.ndarray) -> np.ndarray:
    """Bounds clipped at +-1e20 (the layout's "no bound") back to +-inf."""
    return np.where(np.abs(a) >= 1e19, np.copysign(np.inf, a), a)


class _OsqpQp:
    """OSQP (ADMM) on the whole pattern, set up once, then ``update`` and warm start."""

    name = "osqp"

    def __init__(self, mpc: Mpc):
        self.mpc = mpc
        self._solver = None
        self._have_solution = False

    def solve(self, p_vals, q, a_vals, lo, hi, warm: bool, live=None) -> _Solution:
        m, o = self.mpc, self.mpc.options
        if self._solver is None:
            self._solver = osqp.OSQP()
            self._solver.setup(m.p_pattern.matrix(p_vals), q, m.a_pattern.matrix(a_vals), lo, hi,
                               verbose=False, eps_abs=o.eps_abs, eps_rel=o.eps_rel,
                               max_iter=o.max_iter, time_limit=o.time_limit_s, polishing=True,
                               warm_starting=True)
        else:
            self._solver.update(q=q, l=lo, u=hi, Px=m.p_pattern.data(p_vals),
                                Ax=m.a_pattern.data(a_vals))
        if not warm or not self._have_solution:
            self._solver.warm_start(x=np.zeros(m.n_var), y=np.zeros(m.n_con))
        res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        self._have_solution = status in ("solved", "solved inaccurate")
        return _Solution(status, res.x if self._have_solution else None, int(res.info.iter),
                         float(res.info.obj_val), float(res.info.run_time) * 1000.0)


#: PIQP exit states as the status texts the step tests (OSQP's where they mean the same)
_PIQP_STATUS = {"PIQP_SOLVED": "solved", "PIQP_PRIMAL_INFEASIBLE": "primal infeasible",
                "PIQP_DUAL_INFEASIBLE": "dual infeasible",
                "PIQP_MAX_ITER_REACHED": "maximum iterations reached",
                "PIQP_NUMERICS": "numerical problems", "PIQP_UNSOLVED": "unsolved",
                "PIQP_INVALID_SETTINGS": "invalid settings"}


class _PiqpQp:
    """PIQP (proximal interior point) on the same QP split as it wants it.

    The identity rows become variable bounds, the rows that are equalities by construction
    (GCP power definitions, SoC dynamics, slot energies) its ``A x = b``, the others its
    ``h_l <= G x <= h_u``; each block keeps a fixed pattern so that ``update`` reuses the
    symbolic factorization. An interior point has no warm start; ``warm=False`` sets the
    solver up afresh (the benchmark's cold start).

    The entries of a plug without an EV are zero (its limit is pinned to 0), so they are
    left out of the factorization: the solver is set up anew when the set of plugs with an
    EV changes (an arrival or a departure), and updated in every other cycle. The elastic
    grid columns are left out of the problem altogether unless their entries are live (the
    re-solve of a step whose limits no decision keeps): as bounded variables they cost the
    interior point iterations even at zero. ``x_last`` is the last solution over every
    column (the left-out ones at 0).
    """

    name = "piqp"

    def __init__(self, mpc: Mpc):
        self.mpc = mpc
        data = mpc._dummy_data()
        r, c, _ = mpc._assemble_a(data).arrays()
        self._r, self._c = r[mpc._a_keep], c[mpc._a_keep]
        self._pr, self._pc, _ = mpc._assemble_p(data).arrays()
        self._elastic_cols = np.zeros(mpc.n_var, bool)
        self._elastic_cols[mpc.i_gv.ravel()] = self._elastic_cols[mpc.i_gi.ravel()] = True
        self._live: np.ndarray | None = None
        self.x_last: np.ndarray | None = None
        self._split(np.ones(self._r.size, bool))

    def _split(self, live: np.ndarray) -> None:
        """The columns, and the equality and inequality patterns, of the live entries."""
        mpc = self.mpc
        self._live = live
        self.cols = np.ones(mpc.n_var, bool)
        if not live[mpc._elastic_entries].any():
            self.cols &= ~self._elastic_cols
        new = np.cumsum(self.cols) - 1  # a kept column's index in the solver's problem
        n = int(self.cols.sum())
        self.p_sel = self.cols[self._pr] & self.cols[self._pc]
        self.p_pattern = _Pattern(new[self._pr[self.p_sel]], new[self._pc[self.p_sel]], (n, n))
        r, c = self._r[live], new[self._c[live]]
        eq = np.zeros(mpc.n_con, bool)
        for rows in (mpc.r_pg, mpc.r_qg, mpc.r_soc, mpc.r_trk, mpc.r_w, mpc.r_y):
            eq[np.asarray(rows, dtype=np.int64).ravel()] = True
        box = np.zeros(mpc.n_con, bool)
        box[mpc.r_box] = True
        self.rows_eq = np.flatnonzero(eq)
        self.rows_in = np.flatnonzero(~eq & ~box)
        sel_eq, sel_in = eq[r], ~eq[r] & ~box[r]
        # selections over all kept entries (the step's a_vals)
        self.sel_eq = np.zeros(live.size, bool)
        self.sel_in = np.zeros(live.size, bool)
        self.sel_eq[np.flatnonzero(live)[sel_eq]] = True
        self.sel_in[np.flatnonzero(live)[sel_in]] = True
        pos = np.zeros(mpc.n_con, dtype=np.int64)
        pos[self.rows_eq] = np.arange(self.rows_eq.size)
        pos[self.rows_in] = np.arange(self.rows_in.size)
        self.eq_pattern = _Pattern(pos[r[sel_eq]], c[sel_eq], (self.rows_eq.size, n))
        self.in_pattern = _Pattern(pos[r[sel_in]], c[sel_in], (self.rows_in.size, n))
        self._solver = None

    def solve(self, p_vals, q, a_vals, lo, hi, warm: bool, live=None) -> _Solution:
        import piqp

        m, o = self.mpc, self.mpc.options
        if live is not None and not np.array_equal(live, self._live):
            self._split(live)  # another set of plugs with an EV: a new pattern
        lo, hi = _inf(lo), _inf(hi)
        n, cols = m.n_var, self.cols
        mats = (self.p_pattern.matrix(p_vals[self.p_sel]),
                self.eq_pattern.matrix(a_vals[self.sel_eq]),
                self.in_pattern.matrix(a_vals[self.sel_in]))
        vecs = (hi[self.rows_eq], lo[self.rows_in], hi[self.rows_in], lo[:n][cols],
                hi[:n][cols])
        q = q[cols]
        if self._solver is None or not warm:
            self._solver = piqp.SparseSolver()
            st = self._solver.settings
            st.verbose = False
            st.eps_abs, st.eps_rel = o.ipm_eps, o.ipm_eps
            st.max_iter = o.ipm_max_iter
            st.kkt_solver = getattr(piqp.KKTSolver, o.ipm_kkt)
            self._solver.setup(mats[0], q, mats[1], vecs[0], mats[2], *vecs[1:])
        else:
            self._solver.update(P=mats[0], c=q, A=mats[1], b=vecs[0], G=mats[2], h_l=vecs[1],
                                h_u=vecs[2], x_l=vecs[3], x_u=vecs[4])
        t0 = time.perf_counter()
        code = str(self._solver.solve()).split(".")[-1]
        run_ms = (time.perf_counter() - t0) * 1000.0
        res = self._solver.result
        status = _PIQP_STATUS.get(code, code.lower())
        if status == "solved" and run_ms > o.time_limit_s * 1000.0:
            status = "run time exceeded the time limit"  # solved, but too late to use
        self.x_last = np.zeros(n)
        self.x_last[cols] = res.x
        x = self.x_last.copy() if status == "solved" else None
        return _Solution(status, x, int(res.info.iter), float(res.info.primal_obj), run_ms)


class Mpc:
    """The real-time MPC of one site, built once and re-solved every cycle.

    Parameters
    ----------
    cfg : SiteConfig
    net : Network, optional
        Default ``build_network(cfg)``.
    options : MpcOptions, optional
        Default :meth:`MpcOptions.from_config`.
    """

    def __init__(self, cfg, net: Network | None = None, options: MpcOptions | None = None):
        self.cfg = cfg
        self.net = net if net is not None else build_network(cfg)
        self.options = options or MpcOptions.from_config(cfg)
        o = self.options
        self.bess = list(cfg.resources.bess)
        self.stations = list(cfg.resources.evcs)
        self.plugs = [(st, pl) for st in self.stations for pl in st.plugs]
        self.plug_keys = [plug_key(st.id, pl.id) for st, pl in self.plugs]
        self.n_fine = max(1, math.ceil(o.slot_s / o.period_s - 1e-9))
        self.n_coarse = max(0, math.ceil(o.horizon_s / o.slot_s - 1e-9))
        self.n_steps = self.n_fine + self.n_coarse
        self.n_slots = 1 + self.n_coarse
        lim = cfg.grid.limits
        self.v_min_pu, self.v_max_pu = float(lim.v_min_pu), float(lim.v_max_pu)
        self.gcp_s_max_kva = float(lim.gcp_s_max_kva)
        n_sides = o.polygon_sides
        ang = 2 * np.pi * np.arange(n_sides) / n_sides
        self._cos, self._sin = np.cos(ang), np.sin(ang)
        self._shrink = math.cos(math.pi / n_sides)
        pq_pos = {int(b): j for j, b in enumerate(self.net.pq)}
        m = len(self.net.pq)

        def cols(rid):
            k = self.net.resource_bus[rid]
            if k not in pq_pos:
                raise ValueError(f"resource {rid} is at the slack bus: not supported by the MPC")
            return pq_pos[k], m + pq_pos[k]

        self._bess_cols = [cols(b.id) for b in self.bess]
        self._plug_cols = [cols(st.id)[0] for st, _ in self.plugs]
        self._station_cols = [cols(st.id)[0] for st in self.stations]
        self._p_min_kw = np.array([pl.p_min_kw for _, pl in self.plugs])
        self._station_plugs = [(st, [j for j, (s, _) in enumerate(self.plugs) if s is st])
                               for st in self.stations]
        #: station_limits' bounds per station
        self._station_bounds = {st.id: station_bounds(st) for st in self.stations}
        #: energy rows [kWh] are multiplied by this so that their coefficients are ~1
        self._row_scale = 3600.0 / o.slot_s
        self._v_rows, self._i_rows = _limited_rows(self.net)
        self._layout()
        self._structure = self._lopf_structure()
        data = self._dummy_data()
        entries = self._assemble_a(data)
        self._a_layout = entries.layout()
        rows, cols, vals = entries.arrays()
        # Entries that are zero in every step are left out of the pattern: a branch current
        # depends only on the injections below it, and PIQP's factorization (and OSQP's) pays
        # for every stored zero (on the 4x ELL: 19,744 stored inequality entries, 6,091 not zero)
        self._a_keep = vals != 0.0
        self.a_pattern = _Pattern(rows[self._a_keep], cols[self._a_keep],
                                  (self.n_con, self.n_var))
        # per plug: the kept entries in its columns (limits and last-fine-step limit) outside
        # the variable bounds, all zero while the plug has no EV
        kept_r, kept_c = rows[self._a_keep], cols[self._a_keep]
        not_box = kept_r >= self.n_var
        self._plug_entries = np.stack(
            [np.isin(kept_c, np.append(self.i_u[j], self.i_w[j])) & not_box
             for j in range(len(self.plugs))]) if self.plugs else \
            np.zeros((0, kept_r.size), bool)
        # the elastic grid columns' entries: out of the pattern unless the limits give way
        self._elastic_entries = np.isin(kept_c, np.concatenate([self.i_gv.ravel(),
                                                                self.i_gi.ravel()]))
        entries = self._assemble_p(data)
        self._p_layout = entries.layout()
        self.p_pattern = _Pattern(*entries.arrays()[:2], (self.n_var, self.n_var))
        self._last = None
        backends = {"piqp": _PiqpQp, "osqp": _OsqpQp}
        if self.options.solver not in backends:
            raise ValueError(f"MpcOptions.solver: unknown solver {self.options.solver!r} "
                             f"(expected one of {', '.join(backends)})")
        self._qp = backends[self.options.solver](self)

    def _live_entries(self, pres: np.ndarray) -> np.ndarray:
        """The kept entries of A that are not those of a plug without an EV this step, nor
        of the elastic grid columns."""
        absent = ~(pres > 0).any(axis=1)
        live = ~self._elastic_entries
        if absent.any():
            live &= ~self._plug_entries[absent].any(axis=0)
        return live

    def _elastic(self, bnd: Bounds, live: np.ndarray) -> tuple[Bounds, np.ndarray]:
        """The step's bounds and live entries with the grid limits elastic."""
        o = self.options
        lo, hi, q = bnd.lo.copy(), bnd.hi.copy(), bnd.q.copy()
        hi[self.i_gv], hi[self.i_gi] = GRID_SLACK_MAX_PCT
        q[self.i_gv] = q[self.i_gi] = o.w_grid_lin
        return Bounds(lo, hi, q), live | self._elastic_entries

    @property
    def last_problem(self):
        """The QP of the last step as ``(P, q, A, l, u)`` (P upper triangular, CSC), or None:
        OSQP minimizes ``1/2 x'Px + q'x`` subject to ``l <= Ax <= u``; the first ``n_var``
        rows of A are the identity (variable bounds)."""
        if self._last is None:
            return None
        p_vals, q, a_vals, lo, hi = self._last
        return (self.p_pattern.matrix(p_vals), q.copy(), self.a_pattern.matrix(a_vals),
                lo.copy(), hi.copy())

    # ------------------------------------------------------------------ layout

    def _layout(self):
        K, nb, ne, n_st = self.n_steps, len(self.bess), len(self.plugs), len(self.stations)
        nxt = iter(range(10**9))

        def block(*shape):
            size = int(np.prod(shape)) if shape else 1
            return np.array([next(nxt) for _ in range(size)], dtype=np.int64).reshape(shape)

        self.i_pb = block(nb, K)
        self.i_qb = block(nb, K)
        self.i_u = block(ne, K)
        self.i_pg = block(K)
        self.i_qg = block(K)
        self.i_soc = block(nb, K)  # stored energy at the step end [kWh]
        self.i_d = block(self.n_slots)
        self.i_sm = block(ne)
        self.i_sf = block(ne)
        # per plug the limit of the last used fine step: the first coarse step's "previous
        # step", which moves with the time in the slot; one row per plug picks it, so that no
        # grid or energy row holds every fine step of every plug
        self.i_w = block(ne)
        # per station and step its plugs' settled power: the voltage and current rows hold a
        # station's one column instead of each plug's, so that the KKT system stays sparse
        # when every plug has an EV (plug x step otherwise fills in as one dense block)
        self.i_y = block(n_st, K)
        # per limited row and step its undervoltage and overvoltage [%] or overload [% of
        # ampacity]: each in one row only, so the KKT system stays as sparse as before
        nv, nbr = len(self._v_rows), len(self._i_rows)
        self.i_gv = block(2, K, nv)
        self.i_gi = block(K, nbr)
        self.n_var = next(nxt)
        rows = iter(range(10**9))
        nv, nbr, ns = len(self._v_rows), len(self._i_rows), len(self._cos)
        self.r_box = np.arange(self.n_var)
        for _ in range(self.n_var):
            next(rows)
        self.r_pg = np.array([next(rows) for _ in range(K)])
        self.r_qg = np.array([next(rows) for _ in range(K)])
        self.r_v = np.array([next(rows) for _ in range(K * nv)]).reshape(K, nv)
        self.r_i = np.array([next(rows) for _ in range(K * nbr)]).reshape(K, nbr)
        self.r_gpoly = np.array([next(rows) for _ in range(K * ns)]).reshape(K, ns)
        self.r_bpoly = np.array([next(rows) for _ in range(nb * K * ns)]).reshape(nb, K, ns)
        self.r_soc = np.array([next(rows) for _ in range(nb * K)]).reshape(nb, K)
        self.r_y = np.array([next(rows) for _ in range(n_st * K)]).reshape(n_st, K)
        self.r_trk = np.array([next(rows) for _ in range(self.n_slots)])
        self.r_em = np.array([next(rows) for _ in range(ne)])
        self.r_ef = np.array([next(rows) for _ in range(ne)])
        self.r_w = np.array([next(rows) for _ in range(ne)])
        self.n_con = next(rows)

    # ------------------------------------------------------------------ data of one step

    def _lopf_structure(self) -> dict[str, np.ndarray]:
        """Where the LOPF blocks can be non-zero (1.0) and where they are zero whatever the
        operating point (0.0): the union of the non-zeros at no load and at a random one.

        In a radial network a branch current does not change with an injection that is not
        below the branch; numerically such a sensitivity is a rounding residue, so entries
        below 1e-9 of their block's largest are zeros."""
        n = self.net.n_bus
        rng = np.random.default_rng(0)
        out: dict[str, np.ndarray] = {}
        for p_kw in (np.zeros(n), rng.uniform(-0.02, 0.02, n) * self.net.base_kva):
            model = lopf.linearize(self.net, p_kw, 0.3 * p_kw)
            for name, a in (("a_v", model.a_v), ("a_i", model.a_i), ("a_p", model.a_pgcp),
                            ("a_q", model.a_qgcp)):
                a = np.abs(np.asarray(a, float))
                nz = a > 1e-9 * max(float(a.max(initial=0.0)), 1e-300)
                out[name] = nz | out[name] if name in out else nz
        return {k: v.astype(float) for k, v in out.items()}

    def _dummy_data(self) -> StepData:
        """Step data whose non-zeros are every entry a step can make non-zero (the pattern)."""
        K, ne, nb = self.n_steps, len(self.plugs), len(self.bess)
        st = self._structure
        ones = np.ones((ne, K))
        return StepData(dt_s=np.full(K, 1.0), a_v=st["a_v"], a_i=st["a_i"], a_p=st["a_p"],
                        a_q=st["a_q"], alpha=ones, gamma=ones, pres=ones,
                        prev_of=np.arange(K) - 1, e_cap_kwh=np.ones(nb),
                        e_need_kwh=np.ones(ne), p_ref_kw=np.ones(ne),
                        slot_w=np.ones(self.n_slots), term_w=np.ones(nb), any_prev=True)

    def _mean_weights(self, d: StepData, j, w) -> tuple[np.ndarray, float]:
        """The weights of ``sum_k w_k (mean EV power of step k)`` on the variables ``u_j,k``
        and on the plug's last-fine-step limit ``w_j``."""
        out = d.alpha[j] * w
        nf = self.n_fine
        k = np.array([k for k in range(1, self.n_steps) if k != nf], dtype=np.int64)
        np.add.at(out, k - 1, d.gamma[j][k] * w[k])
        w_prev = d.gamma[j][nf] * w[nf] if nf < self.n_steps else 0.0
        return out, w_prev

    def _assemble_a(self, d: StepData, values_only: bool = False) -> _Entries:
        """Constraint matrix entries in a fixed order (values from ``d``)."""
        e = _Entries(self._a_layout if values_only else None)
        K, dt_s, alpha, pres = self.n_steps, d.dt_s, d.alpha, d.pres
        rs = self._row_scale
        nf = self.n_fine
        # the previous step of step k >= 1 is k - 1, except for the first coarse step (w_j)
        k_on = np.array([k for k in range(1, K) if k != nf], dtype=np.int64)
        # the pattern holds every fine step as the last used one; a step's data only its own
        last = (np.ones(nf) if d.any_prev
                else (np.arange(nf) == d.prev_of[nf]).astype(float)) if nf < K else None

        def u_mean(rows, j, coef):
            """Mean EV power of step k: ``alpha u_k + gamma u_prev(k)`` (the lag)."""
            coef = np.broadcast_to(np.asarray(coef, float), (K,))
            e.add(rows, self.i_u[j], alpha[j] * coef)
            e.add(rows[k_on], self.i_u[j][k_on - 1], d.gamma[j][k_on] * coef[k_on])
            if last is not None:
                e.add(rows[nf], self.i_w[j], d.gamma[j][nf] * coef[nf])

        e.add(self.r_box, np.arange(self.n_var), 1.0)
        # controllable columns: coefficient of each decision in an injection row vector a
        for name, rows, scale in (("a_p", self.r_pg, 1.0), ("a_q", self.r_qg, 1.0)):
            a = getattr(d, name)
            e.add(rows, self.i_pg if name == "a_p" else self.i_qg, 1.0)
            for b, (cp, cq) in enumerate(self._bess_cols):
                e.add(rows, self.i_pb[b], -scale * a[cp])
                e.add(rows, self.i_qb[b], -scale * a[cq])
            for j, cp in enumerate(self._plug_cols):
                u_mean(rows, j, -scale * a[cp])
        for name, rows, sel in (("a_v", self.r_v, self._v_rows),
                                ("a_i", self.r_i, self._i_rows)):
            a = getattr(d, name)[sel]  # (n_rows, 2m), already scaled
            for b, (cp, cq) in enumerate(self._bess_cols):
                e.add(rows, self.i_pb[b][:, None], np.broadcast_to(a[:, cp], rows.shape))
                e.add(rows, self.i_qb[b][:, None], np.broadcast_to(a[:, cq], rows.shape))
            for s, cp in enumerate(self._station_cols):  # settled power (after the lag)
                e.add(rows, self.i_y[s][:, None], np.broadcast_to(a[:, cp], rows.shape))
        # elastic grid rows: v + s_under - s_over in [v_min, v_max], i - s_overload <= 1
        e.add(self.r_v, self.i_gv[0], 1.0)
        e.add(self.r_v, self.i_gv[1], -1.0)
        e.add(self.r_i, self.i_gi, -0.01)
        e.add(self.r_gpoly, self.i_pg[:, None], np.broadcast_to(self._cos, self.r_gpoly.shape))
        e.add(self.r_gpoly, self.i_qg[:, None], np.broadcast_to(self._sin, self.r_gpoly.shape))
        for b in range(len(self.bess)):
            rp = self.r_bpoly[b]
            e.add(rp, self.i_pb[b][:, None], np.broadcast_to(self._cos, rp.shape))
            e.add(rp, self.i_qb[b][:, None], np.broadcast_to(self._sin, rp.shape))
            e.add(self.r_soc[b], self.i_soc[b], rs)
            e.add(self.r_soc[b][1:], self.i_soc[b][:-1], -rs)
            e.add(self.r_soc[b], self.i_pb[b], -dt_s / 3600.0 * rs)
        for s, (_, plugs) in enumerate(self._station_plugs):  # y = sum of pres u
            e.add(self.r_y[s], self.i_y[s], 1.0)
            for j in plugs:
                e.add(self.r_y[s], self.i_u[j], -pres[j])
        nf = self.n_fine
        e.add(self.r_trk[0], self.i_pg[:nf], dt_s[:nf] / 3600.0 * rs)
        e.add(self.r_trk[1:], self.i_pg[nf:], dt_s[nf:] / 3600.0 * rs)
        e.add(self.r_trk, self.i_d, -rs)
        for j in range(len(self.plugs)):
            w, w_prev = self._mean_weights(d, j, dt_s / 3600.0 * rs)
            for r, slack in ((self.r_em[j], self.i_sm[j]), (self.r_ef[j], self.i_sf[j])):
                e.add(r, self.i_u[j], w)
                e.add(r, self.i_w[j], w_prev)
                e.add(r, slack, rs)
            # w_j = the limit of the last used fine step
            e.add(self.r_w[j], self.i_w[j], 1.0)
            if last is not None:
                e.add(self.r_w[j], self.i_u[j][:nf], -last)
        return e

    def _assemble_p(self, d: StepData, values_only: bool = False) -> _Entries:
        """Upper-triangular Hessian entries (OSQP minimizes 1/2 x'Px + q'x)."""
        o, e = self.options, _Entries(self._p_layout if values_only else None)
        K, dt_h = self.n_steps, d.dt_s / 3600.0
        diag = np.full(self.n_var, 1e-9)
        diag[self.i_soc] = 0.0
        # unused fine steps (length 0) carry no energy: pin their free variables (a
        # direction without cost slows ADMM down)
        idle = (d.dt_s <= 0).astype(float)
        for blk in (self.i_pb, self.i_qb, self.i_u):
            diag[blk] += idle[None, :]
        diag[self.i_pg] += idle
        diag[self.i_qg] += idle
        diag[self.i_pb] += 2 * o.w_bess_p * dt_h[None, :]
        diag[self.i_qb] += 2 * o.w_bess_q * dt_h[None, :]
        diag[self.i_y] += 2 * o.w_station_p * dt_h[None, :]
        diag[self.i_gv] += 2 * o.w_grid
        diag[self.i_gi] += 2 * o.w_grid
        diag[self.i_d] += 2 * o.w_track * d.slot_w
        diag[self.i_sm] += 2 * o.w_ev_must / d.e_need_kwh
        diag[self.i_sf] += 2 * o.w_ev_fair / d.e_need_kwh
        diag[self.i_soc[:, -1]] += 2 * o.w_terminal * d.term_w
        wv = 2 * o.w_ev_var / d.p_ref_kw ** 2  # per plug
        n_diff = np.full(K, 2.0)
        n_diff[-1] = 1.0
        diag[self.i_u] += wv[:, None] * n_diff[None, :]
        # BESS power held steady over the rest of the current slot (used fine steps only)
        nf = self.n_fine
        both = ((d.dt_s[:nf - 1] > 0) & (d.dt_s[1:nf] > 0)).astype(float)
        wb = 2 * o.w_bess_var * both
        for b in range(len(self.bess)):
            diag[self.i_pb[b, :nf - 1]] += wb
            diag[self.i_pb[b, 1:nf]] += wb
        e.add(np.arange(self.n_var), np.arange(self.n_var), diag)
        for b in range(len(self.bess)):
            if nf > 1:
                e.add(self.i_pb[b, :nf - 1], self.i_pb[b, 1:nf], -wb)
        if K > 1:
            e.add(self.i_u[:, :-1], self.i_u[:, 1:], np.broadcast_to(-wv[:, None],
                                                                     self.i_u[:, 1:].shape))
        return e

    # ------------------------------------------------------------------ the step

    def _on_off(self, x, bnd: Bounds, dev: Devices, ev: EvTargets,
                dt0_s: float) -> dict[int, bool]:
        """Plugs whose first limit the relaxed solution ``x`` leaves where no charger can
        put it, with the decision (True: on at its minimum or more, False: off).

        A value strictly between 0 and the IEC 61851 minimum goes to the nearer of the two,
        and beyond ``max_active_plugs`` (or the station rating's room for the minimums) the
        smallest limits go to 0, as :func:`station_limits` decides. With
        ``iec_rounding="energy"`` an EV that would go to 0 although it still needs energy
        is switched on at its minimum instead, as long as the station has room for it and
        the batteries can discharge the difference in the first step (greatest need first):
        it charges now, at the minimum, rather than waiting until its fair share has grown
        past half the minimum."""
        out = {}
        room_kw = (self._bess_room_kw(x, bnd, dev, dt0_s)
                   if self.options.iec_rounding == "energy" else 0.0)
        for st, js in self._station_plugs:
            live = [j for j in js if dev.plugs[j] is not None and ev.u_hi[j, 0] > 0]
            props = {self.plugs[j][1].id: max(float(x[self.i_u[j, 0]]), 0.0) for j in live}
            bounds = self._bounds(st, live, ev.u_hi)
            lim = station_limits(props, bounds)[0]
            for j in live:
                u0, v = props[self.plugs[j][1].id], lim[self.plugs[j][1].id]
                if v <= 0.0 and u0 > 1e-6:
                    out[j] = False
                elif v > 0.0 and u0 < self._p_min_kw[j] - 1e-6:
                    out[j] = True
            wanting = sorted((j for j in live if out.get(j) is False and ev.e_fair[j] > 1e-3
                              and self._p_min_kw[j] <= ev.u_hi[j, 0]),
                             key=lambda j: -ev.e_need[j])
            for j in wanting:
                pid = self.plugs[j][1].id
                extra = self._p_min_kw[j] - props[pid]
                trial = {**props, pid: float(self._p_min_kw[j])}
                if extra <= room_kw and station_limits(trial, bounds)[0][pid] > 0.0:
                    out[j], props, room_kw = True, trial, room_kw - extra
        return out

    def _bess_room_kw(self, x, bnd: Bounds, dev: Devices, dt0_s: float) -> float:
        """How much more the batteries can discharge in the first step than ``x`` has them
        do [kW]: their power boxes and the SoC window over the step."""
        room = 0.0
        for b, (r, xin) in enumerate(zip(self.bess, dev.bess, strict=True)):
            if xin is None:
                continue
            i = self.i_pb[b, 0]
            p_lo = float(bnd.lo[i])
            if dt0_s > 0:
                e_lo = float(bnd.lo[self.i_soc[b, 0]])
                p_lo = max(p_lo, (e_lo - xin.soc * r.e_kwh) * 3600.0 / dt0_s)
            room += max(0.0, float(x[i]) - p_lo)
        return room

    def _bounds(self, st, js, u_hi):
        """:func:`station_limits`' bounds of station ``st`` with its plugs ``js`` capped at
        the first step's ``u_hi`` (an EV that takes less than its plug's minimum gets 0)."""
        return self._station_bounds[st.id].capped(
            {self.plugs[j][1].id: float(u_hi[j, 0]) for j in js})

    def _time_grid(self, t: dt.datetime, plan) -> tuple[int, np.ndarray, np.ndarray]:
        """Current slot index, step lengths [s] and step starts [s after t]."""
        o = self.options
        j0 = plan.slot_at(t)
        rem = (plan.slot_start(j0 + 1) - t).total_seconds()
        rem = min(max(rem, 0.0), o.slot_s)
        fine = np.clip(rem - o.period_s * np.arange(self.n_fine), 0.0, o.period_s)
        dt_s = np.concatenate([fine, np.full(self.n_coarse, o.slot_s)])
        start = np.concatenate([[0.0], np.cumsum(dt_s)[:-1]])
        return j0, dt_s, start

    def _operating_point(self, inp: MpcInputs, meas_p, meas_q):
        """Per-bus (p, q) now and the LOPF model there; None if there is no state."""
        net = self.net
        if inp.grid is not None and inp.grid.valid:
            p0, q0 = np.array(inp.grid.p_kw, float), np.array(inp.grid.q_kvar, float)
        elif inp.forecast is not None:
            p0 = np.array(inp.forecast.p_kw[0], float) + meas_p
            q0 = np.array(inp.forecast.q_kvar[0], float) + meas_q
        else:
            return None
        p0[net.slack] = 0.0
        q0[net.slack] = 0.0
        # the estimate's own voltages start the load flow: it then converges in one step
        v0 = inp.grid.v if inp.grid is not None and inp.grid.valid else None
        try:
            model = lopf.linearize(net, p0, q0, v0=v0)
        except ConvergenceError:
            return None
        return p0, q0, model

    def step(self, inputs: MpcInputs, warm: bool = True) -> MpcDecision:
        """Solve one MPC step.

        Parameters
        ----------
        inputs : MpcInputs
        warm : bool
            Warm-start from the previous solution (False: from zero, for benchmarks).

        Returns
        -------
        MpcDecision
            ``status`` ``ok`` with set-points, or ``no_plan`` / ``no_state`` / ``failed`` /
            ``timeout`` without.
        """
        t_start = time.perf_counter()
        inp, plan = inputs, inputs.plan
        j0 = plan.slot_at(inp.t) if plan is not None else -1
        if plan is None or not 0 <= j0 < plan.n_slots:
            return MpcDecision("no_plan", inp.t, detail="no plan slot covers now",
                               stats=MpcStats(self.options.solver, "not run", _ms(t_start)))
        j0, dt_s, start_s = self._time_grid(inp.t, plan)
        dev = self._devices(inp)
        op = self._operating_point(inp, dev.meas_p_kw, dev.meas_q_kvar)
        if op is None:
            return MpcDecision("no_state", inp.t, detail="no valid grid estimate or forecast",
                               stats=MpcStats(self.options.solver, "not run", _ms(t_start)))
        model = op[2]
        ev = self._ev_targets(inp, dev, dt_s, start_s)
        tgt = self._plan_targets(plan, j0, dt_s, dev)
        amp = np.where(np.isfinite(self.net.ampacity_a), self.net.ampacity_a, 1e9)
        # LOPF blocks, scaled: voltages in percent, currents per ampacity
        data = StepData(dt_s=dt_s, a_v=model.a_v * 100.0, a_i=model.a_i / amp[:, None],
                        a_p=model.a_pgcp, a_q=model.a_qgcp, alpha=ev.alpha, gamma=ev.gamma,
                        pres=ev.pres, prev_of=ev.prev_of, e_cap_kwh=tgt.e_cap,
                        e_need_kwh=ev.e_need, p_ref_kw=ev.p_ref, slot_w=tgt.slot_w,
                        term_w=tgt.term_w)
        a_vals = self._assemble_a(data, values_only=True).values()[self._a_keep]
        p_vals = self._assemble_p(data, values_only=True).values()
        dx_unc = self._uncontrollable(inp, dt_s, start_s)
        bnd = self._step_bounds(inp, model, data, dev, ev, tgt, dx_unc, amp)
        self._last = (p_vals, bnd.q, a_vals, bnd.lo, bnd.hi)
        live = self._live_entries(ev.pres)
        sol = self._qp.solve(p_vals, bnd.q, a_vals, bnd.lo, bnd.hi, warm, live)
        iterations, run_ms = sol.iterations, sol.run_ms
        if sol.status == "primal infeasible":  # no decision keeps the grid limits
            bnd, live = self._elastic(bnd, live)
            self._last = (p_vals, bnd.q, a_vals, bnd.lo, bnd.hi)
            sol = self._qp.solve(p_vals, bnd.q, a_vals, bnd.lo, bnd.hi, warm, live)
            iterations, run_ms = iterations + sol.iterations, run_ms + sol.run_ms
        stats_kw = {"solver": self._qp.name, "status": sol.status, "solve_ms": _ms(t_start),
                    "iterations": iterations, "objective": sol.objective,
                    "solver_ms": run_ms, "n_var": self.n_var, "n_con": self.n_con,
                    "warm": bool(warm)}
        if sol.x is None:
            kind = "timeout" if "time limit" in sol.status else "failed"
            return MpcDecision(kind, inp.t, stats=MpcStats(**stats_kw),
                               detail=f"{self._qp.name.upper()}: {sol.status}", step_s=dt_s)
        x, bnd = self._rounded(sol.x, bnd, dev, ev, float(dt_s[0]), p_vals, a_vals, live,
                               stats_kw)
        stats_kw["softened"] = self._softened(x, tgt)
        stats_kw["solve_ms"] = _ms(t_start)
        return self._decision(inp, x, bnd, dev, ev, tgt, dt_s, sol.status, stats_kw)

    # ------------------------------------------------------------------ the step's stages

    def _devices(self, inp: MpcInputs) -> Devices:
        """The devices now and their metered injections per bus."""
        net, nb, ne = self.net, len(self.bess), len(self.plugs)
        bess_in = [inp.bess.get(b.id) for b in self.bess]
        plug_in: list[PlugInput | None] = [inp.plugs.get(k) for k in self.plug_keys]
        meas_p, meas_q = np.zeros(net.n_bus), np.zeros(net.n_bus)
        c_now = np.zeros(2 * nb + ne)
        for b, (r, x) in enumerate(zip(self.bess, bess_in, strict=True)):
            if x is not None:
                k = net.resource_bus[r.id]
                meas_p[k] += x.p_kw
                meas_q[k] += x.q_kvar
                c_now[b], c_now[nb + b] = x.p_kw, x.q_kvar
        p_ev = np.zeros(ne)
        for j, ((st, _), x) in enumerate(zip(self.plugs, plug_in, strict=True)):
            if x is not None:
                meas_p[net.resource_bus[st.id]] += x.p_kw
                p_ev[j] = x.p_kw if x.connected else 0.0
                c_now[2 * nb + j] = x.p_kw
        return Devices(bess_in, plug_in, meas_p, meas_q, c_now, p_ev)

    def _uncontrollable(self, inp: MpcInputs, dt_s, start_s) -> np.ndarray:
        """The forecast change of the uncontrollable injections over the steps, (K, 2m)."""
        net = self.net
        dx_unc = np.zeros((self.n_steps, 2 * len(net.pq)))
        fc = inp.forecast
        if fc is not None:
            lead0 = max(0.0, (inp.t - fc.t).total_seconds())
            p_f0, q_f0 = fc.mean_over(lead0, lead0)
            for k in range(self.n_steps):
                a = lead0 + start_s[k]
                pk, qk = fc.mean_over(a, a + dt_s[k])
                dx_unc[k] = lopf.stack_x(net.pq, pk - p_f0, qk - q_f0)
        return dx_unc

    def _ev_targets(self, inp: MpcInputs, dev: Devices, dt_s, start_s) -> EvTargets:
        """Presence, actuation lag and energy targets of every plug over the steps."""
        o, K, ne = self.options, self.n_steps, len(self.plugs)
        pres, alpha, gamma, beta = (np.zeros((ne, K)) for _ in range(4))
        n_used = int(np.count_nonzero(dt_s[:self.n_fine] > 0))
        prev_of = np.arange(K) - 1
        prev_of[0] = 0
        if self.n_coarse:
            prev_of[self.n_fine] = max(n_used - 1, 0)
        safe_dt = np.where(dt_s > 0, dt_s, 1.0)
        lag_frac = np.where(dt_s > 0, np.minimum(o.ev_lag_s, dt_s) / safe_dt, 0.0)
        u_hi = np.zeros((ne, K))
        e_must, e_fair, e_need, u_prev = np.zeros(ne), np.zeros(ne), np.ones(ne), np.zeros(ne)
        t_h = start_s[-1] + dt_s[-1]
        for j, ((st, pl), x) in enumerate(zip(self.plugs, dev.plugs, strict=True)):
            if x is None or not x.connected:
                continue
            p_cap = min(pl.p_max_kw, st.p_max_kw,
                        x.p_ev_max_kw if x.p_ev_max_kw is not None else pl.p_max_kw)
            dep = x.departure or ((x.arrival or inp.t)
                                  + dt.timedelta(seconds=o.default_dwell_s))
            t_dep = max((dep - inp.t).total_seconds(), o.period_s)
            present = np.where(dt_s > 0, np.clip((t_dep - start_s) / safe_dt, 0.0, 1.0),
                               (start_s < t_dep).astype(float))
            pres[j] = present
            alpha[j] = present * (1.0 - lag_frac)
            gamma[j, 1:] = present[1:] * lag_frac[1:]
            beta[j, 0] = present[0] * lag_frac[0] * dev.p_ev_kw[j]
            u_hi[j] = np.where(present > 0, max(p_cap, 0.0), 0.0)
            need = x.energy_needed_kwh()
            need = o.default_e_need_kwh if need is None else need
            e_need[j] = max(need, 0.1)
            if t_dep <= t_h:
                e_must[j] = e_fair[j] = need
            else:
                e_must[j] = max(0.0, need - p_cap * (t_dep - t_h) / 3600.0)
                e_fair[j] = need * t_h / t_dep
            u_prev[j] = x.limit_kw if x.limit_kw is not None else x.p_kw
        p_ref = np.array([max(pl.p_max_kw, 1.0) for _, pl in self.plugs])
        return EvTargets(pres, alpha, gamma, beta, prev_of, u_hi, e_must, e_fair, e_need,
                         u_prev, p_ref)

    def _plan_targets(self, plan, j0: int, dt_s, dev: Devices) -> PlanTargets:
        """The plan's slot energies over the horizon and each BESS's terminal SoC target."""
        slot_idx = j0 + np.arange(self.n_slots)
        in_plan = slot_idx < plan.n_slots
        p_dp = np.where(in_plan, np.asarray(plan.p_dp_kw)[np.minimum(slot_idx, plan.n_slots - 1)],
                        0.0)
        e_cap = np.array([b.e_kwh for b in self.bess], float)
        soc_now = np.array([x.soc if x is not None else 0.5 for x in dev.bess])
        term_w = np.array([1.0 if x is not None else 0.0 for x in dev.bess])
        soc_target = soc_now.copy()
        j_end = min(j0 + self.n_coarse, plan.n_slots - 1)
        for b, r in enumerate(self.bess):
            if r.id in plan.soc_bess:
                soc_target[b] = float(np.asarray(plan.soc_bess[r.id])[j_end])
            elif r.id in plan.p_bess_kw:
                pb_plan = np.asarray(plan.p_bess_kw[r.id], float)
                e = pb_plan[j0] * dt_s[:self.n_fine].sum() + pb_plan[j0 + 1:j_end + 1].sum() \
                    * plan.dt_s
                soc_target[b] = soc_now[b] + e / 3600.0 / r.e_kwh
            soc_target[b] = float(np.clip(soc_target[b], r.soc_min, r.soc_max))
        return PlanTargets(p_dp * plan.dt_s / 3600.0, in_plan.astype(float), e_cap, soc_now,
                           soc_target, term_w)

    def _lopf_constants(self, model, dev: Devices, ev: EvTargets, dx_unc,
                        amp) -> LopfConstants:
        """The constant part of every LOPF row, ``y0 + A (dx_unc + C (beta - c_now))``:
        voltages and currents at the settled powers, the GCP at the step means (energy)."""
        nb, ne, n2 = len(self.bess), len(self.plugs), 2 * len(self.net.pq)
        c_mat = np.zeros((n2, 2 * nb + ne))
        for b, (cp, cq) in enumerate(self._bess_cols):
            c_mat[cp, b] += 1.0
            c_mat[cq, nb + b] += 1.0
        for j, cp in enumerate(self._plug_cols):
            c_mat[cp, 2 * nb + j] += 1.0
        settled = dx_unc - (c_mat @ dev.c_now)[None, :]
        mean = settled + (c_mat[:, 2 * nb:] @ ev.beta).T
        const_v = (model.v0_pu * 100.0)[None, :] + settled @ (model.a_v * 100.0).T
        const_i = (model.i0_a / amp)[None, :] + settled @ (model.a_i / amp[:, None]).T
        return LopfConstants(const_v, const_i, model.p_gcp0_kw + mean @ model.a_pgcp,
                             model.q_gcp0_kvar + mean @ model.a_qgcp)

    def _bess_bounds(self, lo, hi, q_lin, dev: Devices, tgt: PlanTargets) -> None:
        """Each BESS's power box (live limits), SoC window and terminal cost, in place."""
        o = self.options
        for b, (r, x) in enumerate(zip(self.bess, dev.bess, strict=True)):
            if x is None:
                lo[self.i_pb[b]] = hi[self.i_pb[b]] = 0.0
                lo[self.i_qb[b]] = hi[self.i_qb[b]] = 0.0
                continue
            s_max = min(r.s_kva, x.s_max_kva if x.s_max_kva is not None else r.s_kva)
            p_ch = min(s_max, x.p_charge_max_kw if x.p_charge_max_kw is not None else s_max)
            p_dis = min(s_max, x.p_discharge_max_kw if x.p_discharge_max_kw is not None
                        else s_max)
            lo[self.i_pb[b]], hi[self.i_pb[b]] = -p_dis, p_ch
            lo[self.i_qb[b]], hi[self.i_qb[b]] = -s_max, s_max
            lo[self.i_soc[b]] = min(r.soc_min, x.soc) * r.e_kwh
            hi[self.i_soc[b]] = max(r.soc_max, x.soc) * r.e_kwh
            hi[self.r_bpoly[b]] = s_max * self._shrink
            q_lin[self.i_soc[b, -1]] = -2 * o.w_terminal * tgt.e_cap[b] * tgt.soc_target[b]
        # SoC dynamics: soc_0 - p_0 dt/E = soc_now
        for b in range(len(self.bess)):
            lo[self.r_soc[b]] = hi[self.r_soc[b]] = 0.0
            lo[self.r_soc[b, 0]] = hi[self.r_soc[b, 0]] = \
                tgt.soc_now[b] * tgt.e_cap[b] * self._row_scale

    def _step_bounds(self, inp: MpcInputs, model, d: StepData, dev: Devices, ev: EvTargets,
                     tgt: PlanTargets, dx_unc, amp) -> Bounds:
        """The step's bounds: variable boxes, grid limits on the LOPF rows, tracking and EV
        energy rows, and the linear cost."""
        o, rs = self.options, self._row_scale
        lo, hi = np.full(self.n_con, -np.inf), np.full(self.n_con, np.inf)
        q_lin = np.zeros(self.n_var)
        self._bess_bounds(lo, hi, q_lin, dev, tgt)
        lo[self.i_u], hi[self.i_u] = 0.0, ev.u_hi
        lo[self.r_w] = hi[self.r_w] = 0.0
        lo[self.i_sm] = lo[self.i_sf] = 0.0
        c = self._lopf_constants(model, dev, ev, dx_unc, amp)
        lo[self.r_pg] = hi[self.r_pg] = c.p_gcp_kw
        lo[self.r_qg] = hi[self.r_qg] = c.q_gcp_kvar
        lo[self.r_v] = self.v_min_pu * 100.0 - c.v_pct[:, self._v_rows]
        hi[self.r_v] = self.v_max_pu * 100.0 - c.v_pct[:, self._v_rows]
        hi[self.r_i] = 1.0 - c.i_pu[:, self._i_rows]
        hi[self.r_gpoly] = self.gcp_s_max_kva * self._shrink
        lo[self.r_y] = hi[self.r_y] = 0.0
        # pinned to 0 until the limits give way (_elastic); PIQP leaves them out of its
        # problem then, OSQP and the exported QP (last_problem) see them pinned
        lo[self.i_gv] = hi[self.i_gv] = lo[self.i_gi] = hi[self.i_gi] = 0.0
        for s, st in enumerate(self.stations):
            hi[self.i_y[s]] = st.p_max_kw
        lo[self.r_trk] = hi[self.r_trk] = tgt.e_dp * rs
        lo[self.r_trk[0]] = hi[self.r_trk[0]] = (tgt.e_dp[0] - float(inp.e_slot_kwh)) * rs
        e_beta = (ev.beta * d.dt_s[None, :]).sum(axis=1) / 3600.0
        lo[self.r_em] = (ev.e_must - e_beta) * rs
        lo[self.r_ef] = (ev.e_fair - e_beta) * rs
        # EV limit variation: w (u_0 - u_prev)^2 -> linear term
        wv = 2 * o.w_ev_var / ev.p_ref**2
        q_lin[self.i_u[:, 0]] += -wv * ev.u_prev
        q_lin[self.i_sm] = o.w_ev_must_lin
        return Bounds(np.maximum(lo, -1e20), np.minimum(hi, 1e20), q_lin)

    def _rounded(self, x, bnd: Bounds, dev: Devices, ev: EvTargets, dt0_s: float, p_vals,
                 a_vals, live, stats_kw: dict) -> tuple[np.ndarray, Bounds]:
        """The IEC 61851 rounding of the first limits (:meth:`_on_off`) and the re-solve
        with them fixed; the relaxed point when the re-solve fails."""
        on_off = self._on_off(x, bnd, dev, ev, dt0_s)
        if not on_off:
            return x, bnd
        i_lo = {self.i_u[j, 0]: self._p_min_kw[j] for j, on in on_off.items() if on}
        i_hi = {self.i_u[j, 0]: 0.0 for j, on in on_off.items() if not on}
        fixed = bnd.fixed(i_lo, i_hi)
        sol = self._qp.solve(p_vals, fixed.q, a_vals, fixed.lo, fixed.hi, True, live)
        stats_kw["iterations"] += sol.iterations
        stats_kw["solver_ms"] += sol.run_ms
        if sol.x is None:  # the relaxed point, rounded by station_limits like any other
            return x, bnd
        stats_kw["objective"] = sol.objective
        self._last = (p_vals, fixed.q, a_vals, fixed.lo, fixed.hi)
        return sol.x, fixed

    def _softened(self, x, tgt: PlanTargets) -> tuple[str, ...]:
        """Which soft targets the solution gave way on, lightest first."""
        out = []
        if abs(x[self.i_d[0]]) > 0.05:
            out.append("tracking")
        if self.options.w_terminal > 0 and np.any(
                np.abs(x[self.i_soc[:, -1]] - tgt.soc_target * tgt.e_cap) * tgt.term_w > 1.0):
            out.append("bess_terminal")
        if np.any(x[self.i_sf] > 0.1):
            out.append("ev_fair")
        if np.any(x[self.i_sm] > 0.1):
            out.append("ev_service")
        if max(float(x[self.i_gv].max(initial=0.0)), float(x[self.i_gi].max(initial=0.0))) > 1e-3:
            out.append("grid")
        return tuple(out)

    def _bess_setpoints(self, x, bnd: Bounds, dev: Devices, dt_s) -> dict:
        """The first step's BESS set-points, kept inside their boxes and SoC window."""
        lo, hi = bnd.lo, bnd.hi
        out = {}
        for b, (r, xin) in enumerate(zip(self.bess, dev.bess, strict=True)):
            if xin is None:
                continue
            p = float(np.clip(x[self.i_pb[b, 0]], lo[self.i_pb[b, 0]], hi[self.i_pb[b, 0]]))
            if dt_s[0] > 0:  # keep the SoC inside its window over the first step
                h0, e0 = dt_s[0] / 3600.0, xin.soc * r.e_kwh
                p = float(np.clip(p, (lo[self.i_soc[b, 0]] - e0) / h0,
                                  (hi[self.i_soc[b, 0]] - e0) / h0))
            qv = float(np.clip(x[self.i_qb[b, 0]], lo[self.i_qb[b, 0]], hi[self.i_qb[b, 0]]))
            s_max = hi[self.i_qb[b, 0]]
            s = math.hypot(p, qv)
            if s > s_max > 0:
                p, qv = p * s_max / s, qv * s_max / s
            out[r.id] = (p, qv)
        return out

    def _decision(self, inp: MpcInputs, x, bnd: Bounds, dev: Devices, ev: EvTargets,
                  tgt: PlanTargets, dt_s, status: str, stats_kw: dict) -> MpcDecision:
        """Set-points of the first step and the horizon's predictions."""
        limits: dict[str, dict[str, float]] = {}
        for st, js in self._station_plugs:
            props = {self.plugs[j][1].id: float(np.clip(x[self.i_u[j, 0]], 0.0, ev.u_hi[j, 0]))
                     for j in js if dev.plugs[j] is not None}
            if props:
                limits[st.id] = station_limits(props, self._bounds(st, js, ev.u_hi))[0]
        e_ev = {}
        for j, key in enumerate(self.plug_keys):
            if dev.plugs[j] is not None:
                u = x[self.i_u[j]]
                mean = ev.alpha[j] * u + ev.gamma[j] * u[ev.prev_of] + ev.beta[j]
                e_ev[key] = float((mean * dt_s).sum() / 3600.0)
        nf = self.n_fine
        pg = x[self.i_pg]
        e_slot = float(inp.e_slot_kwh)
        return MpcDecision(
            "ok", inp.t, bess=self._bess_setpoints(x, bnd, dev, dt_s), limits_kw=limits,
            stats=MpcStats(**stats_kw), detail=status, p_gcp_kw=pg.copy(), step_s=dt_s,
            e_slot_pred_kwh=e_slot + float(pg[:nf] @ dt_s[:nf]) / 3600.0,
            e_slot_plan_kwh=float(tgt.e_dp[0]), e_ev_pred_kwh=e_ev,
        )


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0
