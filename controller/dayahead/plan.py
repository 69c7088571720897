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
linearization, that iteration is solved in a box twice, then four times as wide, and only
then without one (:func:`_without_box_if_infeasible`). With the trust region, the voltage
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

An iteration that will be certified at once can start the certificate's scenario workers
(:class:`~evdispatch.controller.dayahead.lp.ScenarioPool`) before its interior point, so that
their start and the building of the scenario models overlap the interior point
(:data:`PRESTART_POOL`, off by default; the results are the same either way).

The interior points stop early (:data:`IPM_TOL_FIRST`, :data:`IPM_TOL`): the tail of an
interior point on this LP is long, and the first iteration, linearized at the idle operating
point, is rarely the last; from the second on, an interior point is likely to be certified,
and 1e-4 leaves its certificate a gap well inside the certified tolerance. Whenever a
certificate's gap does not close, a tighter interior point follows
(:func:`~evdispatch.controller.dayahead.lp.solve_interior_certified`): looser tolerances cost
time, never exactness.

Everything is in load convention (positive = consumption / charging, GCP > 0 = import).

Modules beside this one: :mod:`.sessions` (EV sessions on the slots, uncontrolled charging),
:mod:`.linearization` (the LOPF grid model and the true load-flow check), :mod:`.result`
(:class:`DispatchPlan`); their public names are importable from here too.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pandas as pd

from evdispatch.controller.dayahead import lp
from evdispatch.controller.dayahead.linearization import (
    check,
    grid_model,
    layout,
)
from evdispatch.controller.dayahead.result import DispatchPlan, assemble
from evdispatch.controller.dayahead.sessions import (
    ev_windows,
    scenario_windows,
    uncontrolled_ev_kw,
    uncontrolled_ev_trajectories,
)
from evdispatch.errors import SolverError
from evdispatch.physics.network import Network, build_network

log = logging.getLogger(__name__)

#: Interior-point tolerance of the first LOPF iteration (only a linearization point).
IPM_TOL_FIRST = 1e-2
#: Interior-point tolerance of the later iterations (their point may be certified).
IPM_TOL = 1e-4
#: An iteration whose predicted voltage mismatch (the last one's, scaled by the square law
#: to the trust radius) is below this fraction of ``lopf_tol_pu`` is certified before its
#: load flow.
SPECULATE_BELOW = 0.5
#: Start the certificate's scenario workers beside the interior point of an iteration that
#: will be certified at once (False: after it, as :func:`lp.certify` alone does). Off: on a
#: loaded 2-core machine, with the BESS-only case solved beside the plan, the workers'
#: model building competes with the interior point for the cores and the plan took as long
#: or longer (``python -m benchmarks.dayahead --variants current,prestart``).
PRESTART_POOL = False

__all__ = ["DispatchPlan", "ev_windows", "make_plan", "plan_meta", "scenario_windows",
           "solve_dispatch", "uncontrolled_ev_kw", "uncontrolled_ev_trajectories"]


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
    prestart_pool: bool | None = None,
    dual_bound: bool | None = None,
    ipm_max_iter: int | None = None,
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
    prestart_pool : start the certificate's workers beside the interior point (None =
        :data:`PRESTART_POOL`); the plan is the same either way, only its wall time differs
    dual_bound : certify with the interior point's dual bound where it closes the gap
        (None = :data:`lp.DUAL_BOUND`); the plan is the same either way
    ipm_max_iter : the interior points' iteration limit (None =
        :data:`lp.interior.IPM_MAX_ITER`); a point stopped there near the optimum is used
        as it is (the certificate decides)
    """
    prestart_pool = PRESTART_POOL if prestart_pool is None else bool(prestart_pool)
    net = net or build_network(cfg)
    S, T, _ = p_unc_kw.shape
    dt_s = float((times[1] - times[0]).total_seconds()) if T > 1 else float(cfg.dayahead.dt_s)
    control_ev = windows is not None
    lay = layout(cfg, net, control_ev)
    bess = [lp.BessParams(b.id, lay.bess_c[i], b.e_kwh, b.s_kva,
                          b.soc_min, b.soc_max, b.soc_init)
            for i, b in enumerate(cfg.resources.bess)]
    evcs = [lp.EvcsParams(e.id, lay.evcs_c[i] if control_ev else 0, e.p_max_kw, len(e.plugs),
                          e.max_active_plugs) for i, e in enumerate(cfg.resources.evcs)]
    alphas, lp_weights, formulation = lp_formulation(cfg.dayahead, weights)
    base = dict(dt_s=dt_s, weights=lp_weights, alphas=alphas, bess=bess, evcs=evcs,
                ev=windows if control_ev else [[] for _ in range(S)], **formulation)
    run = _Lopf(cfg, net, lay, p_unc_kw, q_unc_kvar, base, method, prestart_pool, dual_bound,
                ipm_max_iter, progress or (lambda _msg: None))
    run.iterate()
    plan = assemble(cfg, net, lay, times, dt_s, weights, run.sol, run.lf, windows, bess, evcs,
                    run.iterations, run.timings, meta or {})
    plan.problem = run.data
    return plan


class _Lopf:
    """The LOPF iterations' state from one iteration to the next: the operating point and
    its load flow, the trust region and the grid limits' back-off, the iteration rows and
    the time spent per stage."""

    def __init__(self, cfg, net, lay, p_unc_kw, q_unc_kvar, base: dict, method: str,
                 prestart_pool: bool, dual_bound, ipm_max_iter, say: ProgressFn):
        self.cfg, self.net, self.lay = cfg, net, lay
        self.unc = (p_unc_kw, q_unc_kvar)
        self.base = base  # the ProblemData fields that no iteration changes
        self.method, self.prestart_pool = method, prestart_pool
        self.dual_bound, self.ipm_max_iter = dual_bound, ipm_max_iter
        self.say = say
        self.timings = {"coefficients": 0.0, "lp_build": 0.0, "lp_solve": 0.0, "loadflow": 0.0}
        self.iterations: list[dict] = []
        self.op = (p_unc_kw, q_unc_kvar)  # the linearization point (first: idle resources)
        self.lf = None
        self.data = self.sol = None
        self.trust = None
        self.prev_x = None  # the previous solution's columns (None: the first point, idle)
        self.margins = None  # the grid limits' back-off, the LOPF error predicted for the step
        self.predicted = np.inf  # the voltage mismatch that the square law predicts
        self.dv = np.inf
        self.stalled = False

    def iterate(self) -> None:
        da = self.cfg.dayahead
        pools = contextlib.ExitStack()  # a pool started beside an interior point (if any)
        with pools:
            for it in range(1, da.lopf_max_iter + 1):
                if self.step(it, pools):
                    break
        if self.dv >= da.lopf_tol_pu and not self.stalled:
            log.warning("LOPF iterations stopped at the cap (%d) with a voltage mismatch of "
                        "%.2e pu", da.lopf_max_iter, self.dv)

    def step(self, it: int, pools: contextlib.ExitStack) -> bool:
        """One iteration: linearize, solve, check with the load flow, and move the point
        and the trust region; True when the iterations end here."""
        da = self.cfg.dayahead
        t0 = time.perf_counter()
        g = grid_model(self.cfg, self.net, self.lay, *self.unc, *self.op, result=self.lf,
                       margins=self.margins)
        self.timings["coefficients"] += time.perf_counter() - t0
        data = lp.ProblemData(grid=g, trust=self.trust, **self.base)
        data, sol, interior = self.solve(it, data, pools)
        pools.close()  # the workers are done with this iteration's LP
        mm, op = self.load_flow(g, sol)
        stop = self.dv < da.lopf_tol_pu or it == da.lopf_max_iter
        self.stalled = not stop and _stalled(
            [*self.iterations, _iteration_row(it, data, sol, self.dv, mm["p_kw"])])
        if (stop or self.stalled) and sol.stats.status == "Interior":
            data, sol = self.certified(data, sol)
            # the certified columns differ from the interior point's (inside the same trust
            # region): their own load flow decides
            mm, op = self.load_flow(g, sol)
            stop = self.dv < da.lopf_tol_pu or it == da.lopf_max_iter
        self.data, self.sol = data, sol
        self.iterations.append(_iteration_row(it, data, sol, self.dv, mm["p_kw"],
                                              None if sol is interior else interior))
        self.say(f"LOPF iteration {it}: objective {sol.objective:.4f}, max |v_lf - v_lopf| "
                 f"{self.dv:.2e} pu, max |p0_lf - p0_lopf| {mm['p_kw']:.3f} kW"
                 + ("" if sol.stats.status != "Interior" else " (interior point)"))
        if stop:
            return True
        if self.stalled:
            log.info("LOPF iterations stalled at a voltage mismatch of %.2e pu (the LP moves "
                     "between equivalent optima)", self.dv)
            return True
        self.op = op
        if da.lopf_trust_frac is not None:
            self.trust, self.margins, self.predicted = next_region(
                sol, self.prev_x, mm, da.lopf_tol_pu, da.lopf_trust_frac / 2 ** (it - 1))
        self.prev_x = sol.x
        return False

    def solve(self, it: int, data, pools: contextlib.ExitStack):
        """(data, solution, the interior point) of this iteration's LP. An intermediate
        iteration's LP only gives the next linearization point and trust region: its interior
        point is not certified, unless the step is predicted to converge (the previous plan's
        multipliers are no warm start: their certificate does not close)."""
        t0 = time.perf_counter()
        speculate = (self.predicted < SPECULATE_BELOW * self.cfg.dayahead.lopf_tol_pu
                     and data.trust is not None)
        blocks, pool = (_prestarted_pool(data, self.method, pools)
                        if speculate and self.prestart_pool else (None, None))
        build_s = time.perf_counter() - t0
        pool_data = data
        data, sol = solve_in_trust_region(data, self.method, certify=False,
                                          ipm_tol=IPM_TOL_FIRST if it == 1 else IPM_TOL,
                                          blocks=blocks, ipm_max_iter=self.ipm_max_iter)
        interior = sol
        if data is not pool_data:
            pool = None  # solved without the box: the pool's data is not this LP's
        self.timings["lp_build"] += build_s + sol.stats.build_s
        self.timings["lp_solve"] += time.perf_counter() - t0 - build_s - sol.stats.build_s
        if speculate and data.trust is not None and sol.stats.status == "Interior":
            # predicted to converge: certify first, and let the load flow of the certified
            # columns decide (one load flow less; if it does not converge, the certified point
            # is the next operating point)
            data, sol = self.certified(data, sol, pool)
        return data, sol, interior

    def certified(self, data, sol, pool=None):
        t0 = time.perf_counter()
        data, sol = certify_in_trust_region(data, sol, self.method, pool=pool,
                                            use_dual_bound=self.dual_bound,
                                            ipm_max_iter=self.ipm_max_iter)
        self.timings["lp_solve"] += time.perf_counter() - t0
        return data, sol

    def load_flow(self, g, sol):
        """The true load flow at ``sol``'s set-points: sets the mismatch ``dv`` and returns
        (the mismatches, the next operating point)."""
        self.lf, mm, op = check(self.net, self.lay, g, sol, *self.unc, self.lf, self.timings)
        self.dv = mm["v_pu"]
        return mm, op


def lp_formulation(da, weights) -> tuple[lp.Alphas, np.ndarray, dict]:
    """(objective weights, the LP's scenario weights, the other ProblemData fields) of the
    formulation ``da.formulation`` (``da``: ``cfg.dayahead``) for scenario probabilities
    ``weights``, so that a profile or setting reaches the LP in one place.

    The uniform weights are the paper's plain sums over Omega scaled by 1/S (which moves no
    optimum); the plan itself keeps the probabilities (its no-control plan, its EV service).
    """
    form = da.formulation
    weights = np.asarray(weights, float)
    S = weights.size
    alphas = lp.Alphas.of(da.weights)
    if not form.bess_q_cost:
        alphas = replace(alphas, bess_q=0.0)
    lp_weights = weights if form.scenario_weights == "probability" else np.full(S, 1.0 / S)
    options = dict(bess_soc_terminal=form.bess_soc_terminal != "free",
                   bess_soc_terminal_ref=(da.bess_soc_reference
                                          if form.bess_soc_terminal == "at_least_reference"
                                          else None),
                   ev_shortfall_cost=form.ev_shortfall_cost,
                   ev_shortfall_per_plug=form.ev_shortfall_per_plug,
                   ev_cost_scale=1.0 / S if form.ev_cost_over_scenarios else 1.0)
    return alphas, lp_weights, options


def next_region(sol: lp.LpSolution, prev_x, mm: dict, tol_pu: float, cap: float):
    """(trust region, limit margins, predicted voltage mismatch) of the next LOPF iteration
    after ``sol`` (a step from ``prev_x``, None = idle) with the mismatches ``mm``
    (:func:`~evdispatch.controller.dayahead.linearization.mismatch`); ``cap``: the largest
    radius [fraction of rating]."""
    dv = mm["v_pu"]
    radius = trust_radius(sol, prev_x, dv, tol_pu, cap)
    # the limits' back-off: the LOPF error that the same square law predicts for a step of at
    # most that radius
    step = max_step(sol, prev_x)
    scale = min(1.0, (radius / step) ** 2) if step > 0 else 1.0
    return (lp.TrustRegion([x.copy() for x in sol.x], radius),
            {k: v * scale for k, v in mm.items()}, dv * scale)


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


def solve_in_trust_region(data: lp.ProblemData, method: str = "auto", certify: bool = True,
                          ipm_tol: float | None = None, blocks=None,
                          ipm_max_iter: int | None = None):
    """Solve the LP; if it is infeasible inside its trust region, solve it again in a wider
    box, and then without one (:func:`_without_box_if_infeasible`).

    The previous solution, the center of the box, can violate a grid row of the new
    linearization (a limit that binds). Returns the data actually solved (its ``trust`` the
    box used, None after the last fallback) and the solution; a problem
    infeasible without the box raises the usual :class:`SolverError`. ``ipm_tol``: the
    interior point's tolerance (interior method; None = its default). ``blocks``: the scenario
    blocks of ``data`` if already built (the uncertified interior point uses them).
    ``ipm_max_iter``: the interior point's iteration limit (None: its default).
    """
    kw = {} if ipm_tol is None else {"ipm_tol": ipm_tol}
    if ipm_max_iter is not None:
        kw["ipm_max_iter"] = ipm_max_iter

    def first(d):
        more = {"blocks": blocks} if blocks is not None and not certify else {}
        return lp.solve(d, method=method, certify=certify, **kw, **more)

    def again(d):
        return lp.solve(d, method=method, certify=certify, **kw)

    return _without_box_if_infeasible(data, first, again, "")


def _prestarted_pool(data: lp.ProblemData, method: str, stack: contextlib.ExitStack):
    """(scenario blocks, their ScenarioPool entered on ``stack``) for an interior-point LP
    that will be certified at once, or (None, None) when the method does not certify.

    The workers start and build their scenario models while this process runs the interior
    point (the models are the same ones the certificate would build after it)."""
    S = data.n_scenarios
    if method == "monolithic" or (method == "auto" and S < lp.AUTO_INTERIOR_FROM):
        return None, None
    blocks = [lp.build_block(data, s) for s in range(S)]
    return blocks, stack.enter_context(lp.ScenarioPool(data, lp.N_WORKERS, None, blocks))


#: How many times an LP infeasible inside its trust region is solved again with the radius
#: doubled before the box is dropped (:func:`_without_box_if_infeasible`).
TRUST_WIDENINGS = 2


def _without_box_if_infeasible(data: lp.ProblemData, first, retry, why: str):
    """(data, first(data)); if that raises SolverError inside a trust region, the same LP with
    the radius doubled, at most :data:`TRUST_WIDENINGS` times, and only then without the box:
    (the data solved, retry(that data)), logged with ``why``.

    The center (the previous solution) can violate a limit of the new linearization by more
    than the box lets it repair: on the campus the first plan's true voltage was 4e-3 pu
    below its limit. Dropping the box at once let the LP jump by the whole degenerate range
    (the mismatch rose from 6.7e-3 to 1.1e-2 pu and stalled there); a wider box repairs
    the violation and keeps the step, hence the LOPF error, bounded.
    """
    try:
        return data, first(data)
    except SolverError:
        if data.trust is None:
            raise
    for k in range(1, TRUST_WIDENINGS + 1):
        frac = data.trust.frac * 2 ** k
        if frac >= 1.0:
            break
        log.info("LP infeasible inside the LOPF trust region (radius %.3g of rating)%s; "
                 "solved with radius %.3g", frac / 2, why, frac)
        wider = replace(data, trust=replace(data.trust, frac=frac))
        try:
            return wider, retry(wider)
        except SolverError:
            pass
    log.info("LP infeasible inside the LOPF trust region (radius %.3g of rating)%s; solved "
             "without it", data.trust.frac, why)
    data = replace(data, trust=None)
    return data, retry(data)


def _iteration_row(it: int, data: lp.ProblemData, sol: lp.LpSolution, dv: float,
                   dp: float, interior: lp.LpSolution | None = None) -> dict:
    """One row of ``iterations.csv``; ``interior``: the interior point that ``sol``
    certifies (its iterations and time are the iteration's too)."""
    before = [] if interior is None else [interior.stats]
    return {"iteration": it, "scenarios": data.n_scenarios, "objective": sol.objective,
            "v_mismatch_pu": dv,
            "trust_frac": data.trust.frac if data.trust is not None else None,
            "p_gcp_mismatch_kw": dp, "lp_status": sol.stats.status,
            "lp_gap_rel": sol.stats.gap_rel, "lp_method": sol.stats.method,
            "lp_ipm_iterations": sum(st.iterations for st in [*before, sol.stats]),
            "lp_s": sum(st.build_s + st.solve_s for st in [*before, sol.stats])}


def certify_in_trust_region(data: lp.ProblemData, sol: lp.LpSolution, method: str = "auto",
                            pool: lp.ScenarioPool | None = None,
                            use_dual_bound: bool | None = None,
                            ipm_max_iter: int | None = None):
    """Certify an interior-point solution (:func:`evdispatch.controller.dayahead.lp.certify`); if
    the full LP (with the converter polygons that the interior point left out) is infeasible
    inside the trust region, solve it certified in a wider box, then without one
    (:func:`_without_box_if_infeasible`). Returns (data, solution).
    ``pool``: the scenario workers of ``data`` already started (:func:`_prestarted_pool`);
    ``use_dual_bound`` and ``ipm_max_iter`` as in :func:`lp.solve_interior_certified`."""
    more = {} if pool is None else {"pool": pool}
    return _without_box_if_infeasible(
        data, lambda d: lp.certify(d, sol, use_dual_bound=use_dual_bound,
                                   ipm_max_iter=ipm_max_iter, **more),
        lambda d: lp.solve(d, method=method, use_dual_bound=use_dual_bound,
                           ipm_max_iter=ipm_max_iter),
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


# --------------------------------------------------------------------------------------------
# From the site config and a day
# --------------------------------------------------------------------------------------------
def make_plan(cfg, scen, net: Network | None = None, method: str = "auto",
              progress: ProgressFn | None = None, prestart_pool: bool | None = None,
              dual_bound: bool | None = None, ipm_max_iter: int | None = None
              ) -> DispatchPlan:
    """The BESS + EVCS dispatch plan of a ScenarioSet (the paper's controlled case);
    ``prestart_pool``, ``dual_bound`` and ``ipm_max_iter`` as in :func:`solve_dispatch`."""
    net = net or build_network(cfg)
    _check_axes(net, scen)
    windows = scenario_windows(cfg, scen)
    return solve_dispatch(cfg, scen.times, scen.p_kw, scen.q_kvar, scen.weights, windows,
                          net=net, method=method, progress=progress, meta=plan_meta(cfg, scen),
                          prestart_pool=prestart_pool, dual_bound=dual_bound,
                          ipm_max_iter=ipm_max_iter)


def plan_meta(cfg, scen) -> dict:
    """The ``meta`` that :func:`make_plan` starts its plan's from."""
    return {"site": cfg.site.id, "day": str(scen.day), "scenarios": list(scen.shape),
            "n_scenarios": scen.n_scenarios, "control": "bess_evcs",
            # the LP's formulation (run.json says which one a plan was made with)
            "profile": cfg.dayahead.profile,
            "formulation": {**cfg.dayahead.formulation.model_dump(),
                            "bess_soc_reference": cfg.dayahead.bess_soc_reference}}


def _check_axes(net: Network, scen) -> None:
    if list(scen.bus_ids) != list(net.bus_ids):
        raise ValueError("the scenario set's bus axis differs from the network's "
                         f"({scen.bus_ids} vs {net.bus_ids})")
