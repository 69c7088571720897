"""The day-ahead dispatch plan: forecast scenarios -> LOPF -> LP -> true load flow -> repeat.

The paper's Sec. III-B: the power-flow sensitivity coefficients are first computed at the
forecast operating point of every (slot, scenario) (uncontrollable injections only), the
scenario LP (:mod:`evdispatch.controller.dayahead.lp`) is solved, the TRUE load flow of every scenario
is run at the solution, and the coefficients are recomputed there, until the largest
difference between the load-flow voltages and the LOPF voltages is below
``cfg.dayahead.lopf_tol_pu`` or ``cfg.dayahead.lopf_max_iter`` is reached.

The LOPF error grows with the square of the distance from its operating point, and the LP is
degenerate (EV energy and battery power can move between slots at equal cost): unbounded, the
iterations jump between equivalent optima and the mismatch stalls. From the second iteration
on, the injections therefore stay in a trust region around the previous solution
(``cfg.dayahead.lopf_trust_frac`` of each device's rating, halved at every iteration, and
smaller where the last step's mismatch predicts it: :func:`trust_radius`), so the mismatch
falls with the step; if the previous point is infeasible for the new
linearization, that iteration is solved without the box. With the trust region, the voltage
band, the ampacities and the GCP circle of each iteration's LP are tightened by the LOPF error
expected of its step: the previous iteration's error (measured by its true load flow) scaled
by the same square law, (radius / previous step)^2. So the TRUE load flow of the final
solution keeps the limits, not only its linearization. (The first iteration's error can be
as large as a whole branch current, where the operating point carries none: |I| has no
derivative at zero, so its linearization there is flat.)

Only the last iteration's LP is certified
(:func:`~evdispatch.controller.dayahead.lp.solve_interior_certified`: exact scenario LPs,
certified gap); the earlier ones stop at the interior point
(:func:`~evdispatch.controller.dayahead.lp.solve_interior`), whose solution serves only as the
next operating point and trust-region center. The iteration whose interior point passes the
mismatch test is certified from that point's plan and multipliers and its load flow is run
again on the certified columns (they lie in the same trust region); that load flow decides.
This saves the certificate in all but one iteration. When the
square law predicts that an iteration converges (the last mismatch scaled to the new trust
radius is below :data:`SPECULATE_BELOW` of the tolerance), its interior point is certified at
once and only the certified columns' load flow is run; should it not converge after all, the
certified point is the next operating point.

The interior points stop early (:data:`IPM_TOL_FIRST`, :data:`IPM_TOL`): the tail of an
interior point on this LP is long, and the first iteration, linearized at the idle operating
point, is rarely the last; from the second on, an interior point is likely to be certified,
and 1e-4 leaves its certificate a gap well inside the certified tolerance. Whenever a
certificate's gap does not close, a tighter interior point follows
(:func:`~evdispatch.controller.dayahead.lp.solve_interior_certified`): looser tolerances cost
time, never exactness.

Everything is in load convention (positive = consumption / charging, GCP > 0 = import).

EV sessions are put on the plan's slots by :func:`ev_windows`: an EV plugged in during a part
of a slot gets that fraction of its power cap as the slot-average cap. A session that departs
after the end of the planned day keeps the share of its energy need proportional to the part of
its stay inside the day (the rest is tomorrow's plan's business).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from evdispatch.controller.dayahead import lp
from evdispatch.controller.grid import loadflow, sensitivity
from evdispatch.controller.grid.network import Network, build_network
from evdispatch.errors import ConvergenceError, SolverError

log = logging.getLogger(__name__)

#: Interior-point tolerance of the first LOPF iteration (only a linearization point).
IPM_TOL_FIRST = 1e-2
#: Interior-point tolerance of the later iterations (their point may be certified).
IPM_TOL = 1e-4
#: An iteration whose predicted voltage mismatch (the last one's, scaled by the square law
#: to the trust radius) is below this fraction of ``lopf_tol_pu`` is certified before its
#: load flow.
SPECULATE_BELOW = 0.5

__all__ = ["DispatchPlan", "ev_windows", "make_plan", "plan_meta", "solve_dispatch",
           "uncontrolled_ev_kw"]


# --------------------------------------------------------------------------------------------
# EV sessions on the slots
# --------------------------------------------------------------------------------------------
def ev_windows(cfg, times: pd.DatetimeIndex, dt_s: float, sessions_by_station: dict
               ) -> list[lp.EvWindow]:
    """EV sessions of one scenario as :class:`~evdispatch.controller.dayahead.lp.EvWindow` objects.

    Parameters
    ----------
    cfg : SiteConfig
    times : DatetimeIndex (UTC), slot starts of the day (length T)
    dt_s : slot length [s]
    sessions_by_station : dict station id -> list of EvSession

    Sessions that do not overlap the day are dropped. The order is the config's station order,
    then the given session order; ``EvWindow.session_index`` is the index in the station's list.
    """
    T = len(times)
    t0 = times[0]
    out = []
    for st_i, st in enumerate(cfg.resources.evcs):
        for k, ses in enumerate(sessions_by_station.get(st.id, [])):
            a = (ses.arrival - t0).total_seconds() / dt_s
            d = (ses.departure - t0).total_seconds() / dt_s
            a_c, d_c = max(a, 0.0), min(d, float(T))
            if d_c - a_c <= 1e-9:
                continue
            k0 = int(np.floor(a_c))
            k1 = int(np.ceil(d_c - 1e-9))
            slots = np.arange(k0, k1)
            frac = np.minimum(slots + 1, d_c) - np.maximum(slots, a_c)
            need = max(ses.soc_target - ses.soc_arrival, 0.0)
            share = (d_c - a_c) / max(d - a, 1e-9)  # part of the stay inside the day
            out.append(lp.EvWindow(
                station=st_i, plug=ses.plug_id, k0=k0, k1=k1,
                p_max_kw=np.clip(frac, 0.0, 1.0) * float(ses.p_max_kw),
                e_kwh=float(ses.e_kwh), soc_arrival=float(ses.soc_arrival),
                soc_target=float(ses.soc_arrival + need * min(share, 1.0)),
                session_index=k))
    return out


def uncontrolled_ev_kw(windows: list[lp.EvWindow], evcs: list[lp.EvcsParams], T: int,
                       dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """EVs charging at their maximum power from arrival until their target SoC.

    The station's power limit is shared in proportion to the plugs' demands (what a charger
    without a schedule does). Returns (per-station power (n_st, T) [kW], SoC at departure per
    window (n_win,)).
    """
    dt_h = dt_s / 3600.0
    n_st = len(evcs)
    p_st = np.zeros((n_st, T))
    soc = np.array([w.soc_arrival for w in windows], float)
    target = np.array([w.soc_target for w in windows], float)
    if not windows:
        return p_st, soc
    for t in range(T):
        demand = np.zeros(len(windows))
        for j, w in enumerate(windows):
            if w.k0 <= t < w.k1 and soc[j] < target[j] - 1e-12:
                e_left = (target[j] - soc[j]) * w.e_kwh
                demand[j] = min(w.p_max_kw[t - w.k0], e_left / dt_h)
        if not demand.any():
            continue
        for si, st in enumerate(evcs):
            sel = np.array([w.station == si for w in windows]) & (demand > 0)
            tot = demand[sel].sum()
            if tot > st.p_max_kw:
                demand[sel] *= st.p_max_kw / tot
        for j, w in enumerate(windows):
            if demand[j] > 0:
                soc[j] += demand[j] * dt_h / w.e_kwh
                p_st[w.station, t] += demand[j]
    return p_st, soc


# --------------------------------------------------------------------------------------------
# The plan
# --------------------------------------------------------------------------------------------
@dataclass
class DispatchPlan:
    """A day-ahead dispatch plan and the scenario trajectories behind it.

    Attributes
    ----------
    times : DatetimeIndex (UTC), slot starts (T = 288, or 276 / 300 on DST change days)
    tz : str, the site time zone
    dt_s : slot length [s]
    p_disp_kw : (T,) the dispatch plan at the GCP [kW] (> 0 = import)
    weights : (S,) scenario probabilities
    p_gcp_kw, q_gcp_kvar : (S, T) GCP power of each scenario by the TRUE load flow at the plan
    p_bess_kw, q_bess_kvar, soc_bess : dict BESS id -> (S, T); SoC at the END of each slot
    p_evcs_kw : dict EVCS id -> (S, T) station power
    ev : list per scenario of EV session records (dicts: station, plug, session, k0, k1,
        e_kwh, soc_arrival, soc_target, soc_departure, energy_kwh)
    v_min_pu, v_max_pu : (S, T) extreme bus voltages by the true load flow
    loading_max_pct : (S, T) largest branch loading by the true load flow
    iterations : list of dicts (iteration, objective, v_mismatch_pu, p_gcp_mismatch_kw, times)
    stats : dict of the last LP's solver statistics
    timings_s : dict stage -> seconds (coefficients, lp_build, lp_solve, loadflow)
    meta : dict (site, day, scenario counts, control case, ...)
    """

    times: pd.DatetimeIndex
    tz: str
    dt_s: float
    p_disp_kw: np.ndarray
    weights: np.ndarray
    p_gcp_kw: np.ndarray
    q_gcp_kvar: np.ndarray
    p_bess_kw: dict
    q_bess_kvar: dict
    soc_bess: dict
    p_evcs_kw: dict
    ev: list
    v_min_pu: np.ndarray
    v_max_pu: np.ndarray
    loading_max_pct: np.ndarray
    iterations: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    #: the LP of the last LOPF iteration (for benchmarks and diagnosis; not written out)
    problem: lp.ProblemData | None = field(default=None, repr=False)

    @property
    def n_slots(self) -> int:
        return len(self.times)

    @property
    def n_scenarios(self) -> int:
        return int(self.weights.size)

    def plan_frame(self) -> pd.DataFrame:
        """``slot, start_utc, start_local, p_disp_kw`` (the plan.csv table)."""
        return pd.DataFrame({
            "slot": np.arange(self.n_slots),
            "start_utc": self.times.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "start_local": self.times.tz_convert(self.tz).strftime("%Y-%m-%dT%H:%M:%S%z"),
            "p_disp_kw": np.round(self.p_disp_kw, 4),
        })

    def scenario_frame(self) -> pd.DataFrame:
        """One row per (scenario, slot): weight, GCP p/q, each BESS p/q/SoC, each EVCS p."""
        S, T = self.p_gcp_kw.shape
        cols = {
            "scenario": np.repeat(np.arange(S), T),
            "slot": np.tile(np.arange(T), S),
            "start_utc": np.tile(self.times.strftime("%Y-%m-%dT%H:%M:%SZ"), S),
            "weight": np.repeat(self.weights, T),
            "p_gcp_kw": self.p_gcp_kw.ravel(),
            "q_gcp_kvar": self.q_gcp_kvar.ravel(),
        }
        for b in self.p_bess_kw:
            cols[f"p_{b}_kw"] = self.p_bess_kw[b].ravel()
            cols[f"q_{b}_kvar"] = self.q_bess_kvar[b].ravel()
            cols[f"soc_{b}"] = self.soc_bess[b].ravel()
        for e in self.p_evcs_kw:
            cols[f"p_{e}_kw"] = self.p_evcs_kw[e].ravel()
        cols["v_min_pu"] = self.v_min_pu.ravel()
        cols["v_max_pu"] = self.v_max_pu.ravel()
        cols["loading_max_pct"] = self.loading_max_pct.ravel()
        return pd.DataFrame(cols).round(6)


# --------------------------------------------------------------------------------------------
# LOPF -> GridModel
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Layout:
    """Where the controllable resources inject: ``ctrl`` bus indices (axis n_c)."""

    ctrl: np.ndarray  # (n_c,) network bus index of each controllable bus
    bess_c: list  # per BESS: index on the n_c axis
    evcs_c: list  # per EVCS: index on the n_c axis
    v_rows: np.ndarray  # buses whose voltage is limited (real, non-slack)


def _layout(cfg, net: Network, control_ev: bool) -> _Layout:
    buses = [net.resource_bus[b.id] for b in cfg.resources.bess]
    ev_buses = [net.resource_bus[e.id] for e in cfg.resources.evcs] if control_ev else []
    ctrl = sorted(set(buses) | set(ev_buses))
    pos = {b: i for i, b in enumerate(ctrl)}
    real = {b.id for b in cfg.grid.buses}
    v_rows = np.array([i for i in net.pq if net.bus_ids[i] in real], int)
    return _Layout(np.array(ctrl, int), [pos[b] for b in buses], [pos[b] for b in ev_buses],
                   v_rows)


def grid_model(cfg, net: Network, lay: _Layout, p_unc_kw, q_unc_kvar, p_op_kw, q_op_kvar,
               result=None, margins: dict | None = None) -> lp.GridModel:
    """LOPF coefficients at the operating point ``p_op/q_op`` (S, T, n_bus) as a GridModel.

    The constants are evaluated at zero controllable injection on top of the uncontrollable
    ``p_unc/q_unc``: ``X = X_c + dX_dp @ P_c + dX_dq @ Q_c`` (load convention).
    ``margins`` (LOPF errors ``v_pu``, ``i_a``, ``s_kva`` expected at the solution) tighten
    the voltage band, the ampacities and the GCP circle by that much, so that the TRUE load
    flow of the solution keeps the limits, not only the LOPF. ``result``: the load flow of
    exactly ``p_op/q_op`` if already solved. Only the controllable buses' columns of the
    sensitivities are computed (the operating point differs from ``p_unc/q_unc`` only there).
    """
    res = result if result is not None else _loadflow(net, p_op_kw, q_op_kvar, None,
                                                      "the operating point")
    cb = lay.ctrl
    sens = sensitivity.compute(net, res.v, columns=cb)
    # the constants are the load flow minus the controllable injections' linear part: the
    # operating point differs from the uncontrollable injections only at those buses
    dp = p_op_kw[..., cb] - p_unc_kw[..., cb]
    dq = q_op_kvar[..., cb] - q_unc_kvar[..., cb]
    dv_dp, dv_dq = sens.dv_dp[..., lay.v_rows, :], sens.dv_dq[..., lay.v_rows, :]
    di_dp, di_dq = sens.di_dp, sens.di_dq
    dp0_dp, dp0_dq = sens.dpgcp_dp, sens.dpgcp_dq
    dq0_dp, dq0_dq = sens.dqgcp_dp, sens.dqgcp_dq

    def const(x0, d_p, d_q):
        return _affine(x0, d_p, d_q, dp, dq, -1.0)

    lim = cfg.grid.limits
    nv = lay.v_rows.size
    mg = {"v_pu": 0.0, "i_a": 0.0, "s_kva": 0.0, **(margins or {})}
    return lp.GridModel(
        ctrl_bus=[net.bus_ids[i] for i in cb],
        p0_c=const(res.p_gcp_kw, dp0_dp, dp0_dq), q0_c=const(res.q_gcp_kvar, dq0_dp, dq0_dq),
        dp0_dp=dp0_dp, dp0_dq=dp0_dq, dq0_dp=dq0_dp, dq0_dq=dq0_dq,
        v_c=const(res.v_pu[..., lay.v_rows], dv_dp, dv_dq), dv_dp=dv_dp, dv_dq=dv_dq,
        v_min_pu=np.full(nv, lim.v_min_pu + mg["v_pu"]),
        v_max_pu=np.full(nv, lim.v_max_pu - mg["v_pu"]),
        i_c=const(res.i_a, di_dp, di_dq), di_dp=di_dp, di_dq=di_dq,
        i_max_a=np.maximum(np.asarray(net.ampacity_a, float) - mg["i_a"], 0.0),
        gcp_s_max_kva=max(float(lim.gcp_s_max_kva) - mg["s_kva"], 0.0),
        gcp_pf_min=float(lim.gcp_pf_min),
        p0_sign=np.sign(res.p_gcp_kw),
    )


def _loadflow(net: Network, p_kw, q_kvar, v0, where: str):
    """The load flow of per-bus injections; ConvergenceError naming ``where`` if any
    (scenario, slot) point does not converge."""
    lf = loadflow.solve(net, p_kw, q_kvar, v0=v0)
    if not lf.all_converged:
        raise ConvergenceError(
            f"load flow at {where} did not converge in {int((~lf.converged).sum())} of "
            f"{lf.converged.size} (scenario, slot) points")
    return lf


def _affine(x0, d_p, d_q, p, q, sign: float = 1.0):
    """``x0 + sign (d_p @ p) + sign (d_q @ q)`` over the controllable axis (the last of ``p``,
    ``q``): matrix coefficients (..., n, c) give (..., n), vector ones (..., c) give (...)."""
    sub = "...ij,...j->...i" if d_p.ndim > p.ndim else "...j,...j->..."
    return x0 + sign * np.einsum(sub, d_p, p) + sign * np.einsum(sub, d_q, q)


def _injections(sol: lp.LpSolution, S: int, T: int, n_c: int) -> np.ndarray:
    """Controllable injections (S, T, n_c, 2) [kW, kvar] of a solution (load convention)."""
    out = np.zeros((S, T, max(n_c, 1), 2))
    for s in range(S):
        blk = sol.blocks[s]
        np.add.at(out[s], (blk.inj_t, blk.inj_bus, blk.inj_kind),
                  sol.x[s][blk.inj_col] * blk.inj_sign)
    return out[:, :, :n_c]


# --------------------------------------------------------------------------------------------
# The LOPF iterations
# --------------------------------------------------------------------------------------------
ProgressFn = Callable[[str], None]


def solve_dispatch(
    cfg,
    times: pd.DatetimeIndex,
    p_unc_kw: np.ndarray,
    q_unc_kvar: np.ndarray,
    weights: np.ndarray,
    windows: list[list[lp.EvWindow]] | None,
    net: Network | None = None,
    method: str = "auto",
    progress: ProgressFn | None = None,
    meta: dict | None = None,
) -> DispatchPlan:
    """Solve the grid-aware scenario LP with LOPF iterations (see the module docstring).

    Parameters
    ----------
    cfg : SiteConfig
    times : slot starts (UTC), length T
    p_unc_kw, q_unc_kvar : (S, T, n_bus) uncontrollable injections (load convention), on the
        network's bus axis; they include any EV power that is NOT controlled.
    weights : (S,) scenario probabilities
    windows : per scenario the controllable EV windows; None = EVs are not controlled
    """
    say = progress or (lambda _msg: None)
    net = net or build_network(cfg)
    da = cfg.dayahead
    S, T, _ = p_unc_kw.shape
    dt_s = float((times[1] - times[0]).total_seconds()) if T > 1 else float(da.dt_s)
    control_ev = windows is not None
    lay = _layout(cfg, net, control_ev)
    bess = [lp.BessParams(b.id, lay.bess_c[i], b.e_kwh, b.s_kva,
                          b.soc_min, b.soc_max, b.soc_init)
            for i, b in enumerate(cfg.resources.bess)]
    evcs = [lp.EvcsParams(e.id, lay.evcs_c[i] if control_ev else 0, e.p_max_kw, len(e.plugs),
                          e.max_active_plugs) for i, e in enumerate(cfg.resources.evcs)]
    alphas = lp.Alphas.of(da.weights)
    timings = {"coefficients": 0.0, "lp_build": 0.0, "lp_solve": 0.0, "loadflow": 0.0}
    iterations = []

    p_op, q_op = p_unc_kw, q_unc_kvar
    lf = None
    sol = None
    trust = None
    prev_x = None  # the previous solution's columns (None: the first operating point, idle)
    margins = None  # the grid limits' back-off, the LOPF error predicted for the next step
    predicted = np.inf  # the voltage mismatch that the square law predicts for this step

    def certified(data, sol):
        t0 = time.perf_counter()
        data, sol = certify_in_trust_region(data, sol, method)
        timings["lp_solve"] += time.perf_counter() - t0
        return data, sol

    for it in range(1, da.lopf_max_iter + 1):
        t0 = time.perf_counter()
        g = grid_model(cfg, net, lay, p_unc_kw, q_unc_kvar, p_op, q_op, result=lf,
                       margins=margins)
        timings["coefficients"] += time.perf_counter() - t0
        data = lp.ProblemData(
            dt_s=dt_s, weights=np.asarray(weights, float), alphas=alphas, bess=bess, evcs=evcs,
            ev=windows if control_ev else [[] for _ in range(S)], grid=g, trust=trust,
            )
        t0 = time.perf_counter()
        # an intermediate iteration's LP only gives the next linearization point and trust
        # region: its interior point is not certified; the last one is (see the docstring);
        # the previous plan's multipliers are no warm start (their certificate does not close)
        data, sol = solve_in_trust_region(data, method, certify=False,
                                          ipm_tol=IPM_TOL_FIRST if it == 1 else IPM_TOL)
        interior = sol
        timings["lp_build"] += sol.stats.build_s
        timings["lp_solve"] += time.perf_counter() - t0 - sol.stats.build_s
        if (predicted < SPECULATE_BELOW * da.lopf_tol_pu and data.trust is not None
                and sol.stats.status == "Interior"):
            # the step is predicted to converge: certify first, and let the load flow of
            # the certified columns decide (one load flow less; if it does not converge,
            # the certified point is the next operating point)
            data, sol = certified(data, sol)
        lf, mm, op = _check(net, lay, g, sol, p_unc_kw, q_unc_kvar, lf, timings)
        dv, dp = mm["v_pu"], mm["p_kw"]
        stop = dv < da.lopf_tol_pu or it == da.lopf_max_iter
        stalled = not stop and _stalled([*iterations, _iteration_row(it, data, sol, dv, dp)])
        if (stop or stalled) and sol.stats.status == "Interior":
            data, sol = certified(data, sol)
            # the certified columns differ from the interior point's (inside the same trust
            # region): their own load flow decides
            lf, mm, op = _check(net, lay, g, sol, p_unc_kw, q_unc_kvar, lf, timings)
            dv, dp = mm["v_pu"], mm["p_kw"]
            stop = dv < da.lopf_tol_pu or it == da.lopf_max_iter
        iterations.append(_iteration_row(it, data, sol, dv, dp,
                                         None if sol is interior else interior))
        say(f"LOPF iteration {it}: objective {sol.objective:.4f}, max |v_lf - v_lopf| "
            f"{dv:.2e} pu, max |p0_lf - p0_lopf| {dp:.3f} kW"
            + ("" if sol.stats.status != "Interior" else " (interior point)"))
        if stop:
            break
        if stalled:
            log.info("LOPF iterations stalled at a voltage mismatch of %.2e pu (the LP moves "
                     "between equivalent optima)", dv)
            break
        p_op, q_op = op
        if da.lopf_trust_frac is not None:
            radius = trust_radius(sol, prev_x, dv, da.lopf_tol_pu,
                                  da.lopf_trust_frac / 2 ** (it - 1))
            trust = lp.TrustRegion([x.copy() for x in sol.x], radius)
            # the limits' back-off: the LOPF error that the same square law predicts for a
            # step of at most that radius
            step = max_step(sol, prev_x)
            scale = min(1.0, (radius / step) ** 2) if step > 0 else 1.0
            margins = {k: v * scale for k, v in mm.items()}
            predicted = dv * scale
        prev_x = sol.x
    if dv >= da.lopf_tol_pu and not stalled:
        log.warning("LOPF iterations stopped at the cap (%d) with a voltage mismatch of %.2e pu",
                    da.lopf_max_iter, dv)

    plan = _assemble(cfg, net, lay, times, dt_s, weights, sol, lf, windows, bess, evcs,
                     iterations, timings, meta or {})
    plan.problem = data
    return plan


def trust_radius(sol: lp.LpSolution, prev_x, mismatch_pu: float, tol_pu: float,
                 cap: float, target: float = 0.25) -> float:
    """The next LOPF trust-region radius [fraction of rating].

    The LOPF error grows with the square of the step from the linearization point: the step
    just taken, ``d`` (the largest injection change from ``prev_x``, None = all idle, relative
    to its rating), produced ``mismatch_pu``; a step of ``d sqrt(target tol / mismatch)``
    should then give ``target`` times the tolerance. The radius is that, at most ``cap`` (the
    halving schedule, which bounds the iterations whatever the model).
    """
    step = max_step(sol, prev_x)
    if mismatch_pu <= 0 or step <= 0:
        return cap
    return float(min(cap, step * np.sqrt(target * tol_pu / mismatch_pu)))


def max_step(sol: lp.LpSolution, prev_x) -> float:
    """The largest injection change of ``sol`` from ``prev_x`` (None = all idle), relative
    to the injection's rating."""
    step = 0.0
    for s, blk in enumerate(sol.blocks):
        if blk.inj_col.size == 0:
            continue
        x = sol.x[s][blk.inj_col]
        x0 = 0.0 if prev_x is None else prev_x[s][blk.inj_col]
        ok = blk.inj_rating > 0
        step = max(step, float(np.max(np.abs(x - x0)[ok] / blk.inj_rating[ok], initial=0.0)))
    return step


def _operating_point(lay: _Layout, inj: np.ndarray, p_unc_kw, q_unc_kvar):
    """The per-bus injections (S, T, n_bus): uncontrolled + the controlled ``inj``
    (:func:`_injections`)."""
    p_tot = p_unc_kw.copy()
    q_tot = q_unc_kvar.copy()
    for c, b in enumerate(lay.ctrl):
        p_tot[:, :, b] += inj[:, :, c, 0]
        q_tot[:, :, b] += inj[:, :, c, 1]
    return p_tot, q_tot


def _check(net, lay, g, sol, p_unc_kw, q_unc_kvar, lf_prev, timings):
    """True load flow at an LP solution and its mismatch to the LOPF prediction.

    Returns (load flow, mismatches, (p, q) per-bus injections of the solution); the
    mismatches are the largest |true - LOPF| of the limited bus voltages ``v_pu``, of each
    branch current ``i_a`` [A] (per branch), of the GCP active power ``p_kw`` and apparent
    power ``s_kva`` (of the (p, q) error vector). Raises ConvergenceError when a load flow
    does not converge.
    """
    S, T, _ = p_unc_kw.shape
    inj = _injections(sol, S, T, lay.ctrl.size)
    p_tot, q_tot = _operating_point(lay, inj, p_unc_kw, q_unc_kvar)
    t0 = time.perf_counter()
    lf = _loadflow(net, p_tot, q_tot, lf_prev.v if lf_prev is not None else None,
                   "the LP solution (true load flow)")
    timings["loadflow"] += time.perf_counter() - t0
    P, Q = inj[..., 0], inj[..., 1]
    v_lopf = _affine(g.v_c, g.dv_dp, g.dv_dq, P, Q)
    p0_lopf = _affine(g.p0_c, g.dp0_dp, g.dp0_dq, P, Q)
    q0_lopf = _affine(g.q0_c, g.dq0_dp, g.dq0_dq, P, Q)
    i_lopf = _affine(g.i_c, g.di_dp, g.di_dq, P, Q)
    mm = {
        "v_pu": float(np.max(np.abs(lf.v_pu[..., lay.v_rows] - v_lopf))) if lay.v_rows.size
        else 0.0,
        "i_a": np.abs(lf.i_a - i_lopf).reshape(-1, lf.i_a.shape[-1]).max(0),  # per branch
        "p_kw": float(np.max(np.abs(lf.p_gcp_kw - p0_lopf))),
        "s_kva": float(np.max(np.hypot(lf.p_gcp_kw - p0_lopf, lf.q_gcp_kvar - q0_lopf))),
    }
    return lf, mm, (p_tot, q_tot)


def solve_in_trust_region(data: lp.ProblemData, method: str = "auto", certify: bool = True,
                          ipm_tol: float | None = None):
    """Solve the LP; if it is infeasible inside its trust region, solve it once more without.

    The previous solution, the center of the box, can violate a grid row of the new
    linearization (a limit that binds); the box is then dropped for that iteration. Returns
    the data actually solved (``trust`` None after a fallback) and the solution; a problem
    infeasible without the box raises the usual :class:`SolverError`. ``ipm_tol``: the
    interior point's tolerance (interior method; None = its default).
    """
    kw = {} if ipm_tol is None else {"ipm_tol": ipm_tol}

    def again(d):
        return lp.solve(d, method=method, certify=certify, **kw)

    return _without_box_if_infeasible(data, again, again, "")


def _without_box_if_infeasible(data: lp.ProblemData, first, retry, why: str):
    """(data, first(data)); if that raises SolverError inside a trust region, (the data
    without the box, retry(that data)), logged with ``why``."""
    try:
        return data, first(data)
    except SolverError:
        if data.trust is None:
            raise
        log.info("LP infeasible inside the LOPF trust region (radius %.3g of rating)%s; solved "
                 "without it", data.trust.frac, why)
        data = replace(data, trust=None)
        return data, retry(data)


def _iteration_row(it: int, data: lp.ProblemData, sol: lp.LpSolution, dv: float,
                   dp: float, interior: lp.LpSolution | None = None) -> dict:
    """One row of ``iterations.csv``; ``interior``: the interior point that ``sol``
    certifies (its iterations and time are the iteration's too)."""
    before = [] if interior is None else [interior.stats]
    return {"iteration": it, "objective": sol.objective, "v_mismatch_pu": dv,
            "trust_frac": data.trust.frac if data.trust is not None else None,
            "p_gcp_mismatch_kw": dp, "lp_status": sol.stats.status,
            "lp_gap_rel": sol.stats.gap_rel, "lp_method": sol.stats.method,
            "lp_ipm_iterations": sum(st.iterations for st in [*before, sol.stats]),
            "lp_s": sum(st.build_s + st.solve_s for st in [*before, sol.stats])}


def certify_in_trust_region(data: lp.ProblemData, sol: lp.LpSolution, method: str = "auto"):
    """Certify an interior-point solution (:func:`evdispatch.controller.dayahead.lp.certify`); if
    the full LP (with the converter polygons that the interior point left out) is infeasible
    inside the trust region, solve it certified without the box. Returns (data, solution)."""
    return _without_box_if_infeasible(data, lambda d: lp.certify(d, sol),
                                      lambda d: lp.solve(d, method=method),
                                      " once the converter polygons are in")


def _stalled(iterations: list, window: int = 3) -> bool:
    """True when the voltage mismatch has not improved by 10 % over the last ``window`` steps.

    A degenerate LP (e.g. EV energy that can move between slots at equal cost) can alternate
    between equivalent optima whose linearization errors are the same size: more iterations
    then change nothing, and the true load flow of the returned solution is what counts.
    """
    if len(iterations) <= window:
        return False
    best_before = min(r["v_mismatch_pu"] for r in iterations[:-window])
    recent = min(r["v_mismatch_pu"] for r in iterations[-window:])
    return recent > 0.9 * best_before


def _assemble(cfg, net, lay, times, dt_s, weights, sol, lf, windows, bess, evcs, iterations,
              timings, meta) -> DispatchPlan:
    S = len(sol.x)
    T = len(times)
    dt_h = dt_s / 3600.0
    p_bess, q_bess, soc_bess = {}, {}, {}
    for b, bp in enumerate(bess):
        p = np.stack([sol.bess_p_kw(s, b) for s in range(S)])
        p_bess[bp.id] = p
        q_bess[bp.id] = np.stack([sol.bess_q_kvar(s, b) for s in range(S)])
        soc_bess[bp.id] = bp.soc_init + np.cumsum(p, axis=1) * dt_h / bp.e_kwh
    p_evcs = {e.id: np.zeros((S, T)) for e in evcs}
    ev_records = []
    for s in range(S):
        recs = []
        for j, evc in enumerate(sol.blocks[s].layout.ev):
            evw = evc.window
            p = sol.x[s][evc.p]
            st = cfg.resources.evcs[evw.station].id
            p_evcs[st][s, evw.k0:evw.k1] += p
            e = float(p.sum() * dt_h)
            recs.append({"station": st, "plug": evw.plug, "session": evw.session_index,
                         "k0": evw.k0, "k1": evw.k1, "e_kwh": evw.e_kwh,
                         "soc_arrival": evw.soc_arrival, "soc_target": evw.soc_target,
                         "soc_departure": evw.soc_arrival + e / evw.e_kwh, "energy_kwh": e,
                         "ev": j})
        ev_records.append(recs)
    v = lf.v_pu[..., lay.v_rows] if lay.v_rows.size else np.ones((S, T, 1))
    loading = 100.0 * lf.i_a / np.asarray(net.ampacity_a)
    meta = dict(meta)
    meta.setdefault("control", "bess_evcs" if windows is not None else "bess")
    meta["bess_soc_init"] = {bp.id: bp.soc_init for bp in bess}
    meta["bess_soc_window"] = {bp.id: (bp.soc_min, bp.soc_max) for bp in bess}
    lim = cfg.grid.limits
    meta["true_loadflow_violations"] = {
        "v_below_min": int((v.min(-1) < lim.v_min_pu - 1e-6).sum()),
        "v_above_max": int((v.max(-1) > lim.v_max_pu + 1e-6).sum()),
        "overloaded": int((loading.max(-1) > 100.0 + 1e-6).sum()),
        "gcp_over_limit": int((np.hypot(lf.p_gcp_kw, lf.q_gcp_kvar)
                               > lim.gcp_s_max_kva * (1 + 1e-9) + 1e-6).sum()),
    }
    return DispatchPlan(
        times=times, tz=str(cfg.tz), dt_s=dt_s, p_disp_kw=np.asarray(sol.p_disp_kw, float),
        weights=np.asarray(weights, float), p_gcp_kw=np.asarray(lf.p_gcp_kw),
        q_gcp_kvar=np.asarray(lf.q_gcp_kvar), p_bess_kw=p_bess, q_bess_kvar=q_bess,
        soc_bess=soc_bess, p_evcs_kw=p_evcs, ev=ev_records, v_min_pu=v.min(-1),
        v_max_pu=v.max(-1), loading_max_pct=loading.max(-1), iterations=iterations,
        stats=sol.stats.to_dict(), timings_s=timings, meta=meta)


# --------------------------------------------------------------------------------------------
# From the site config and a day
# --------------------------------------------------------------------------------------------
def scenario_windows(cfg, scen) -> list[list[lp.EvWindow]]:
    """EV windows of every scenario of a ScenarioSet (computed once per EV scenario)."""
    cache = {}
    out = []
    for s in range(scen.n_scenarios):
        i_ev = int(scen.members[s, 0])
        if i_ev not in cache:
            cache[i_ev] = ev_windows(cfg, scen.times, scen.dt_s, scen.ev[s])
        out.append(cache[i_ev])
    return out


def make_plan(cfg, scen, net: Network | None = None, method: str = "auto",
              progress: ProgressFn | None = None) -> DispatchPlan:
    """The BESS + EVCS dispatch plan of a ScenarioSet (the paper's controlled case)."""
    net = net or build_network(cfg)
    _check_axes(net, scen)
    windows = scenario_windows(cfg, scen)
    return solve_dispatch(cfg, scen.times, scen.p_kw, scen.q_kvar, scen.weights, windows,
                          net=net, method=method, progress=progress, meta=plan_meta(cfg, scen))


def plan_meta(cfg, scen) -> dict:
    """The ``meta`` that :func:`make_plan` starts its plan's from."""
    return {"site": cfg.site.id, "day": str(scen.day), "scenarios": list(scen.shape),
            "n_scenarios": scen.n_scenarios, "control": "bess_evcs"}


def _check_axes(net: Network, scen) -> None:
    if list(scen.bus_ids) != list(net.bus_ids):
        raise ValueError("the scenario set's bus axis differs from the network's "
                         f"({scen.bus_ids} vs {net.bus_ids})")
