"""The paper's Table IV: tracking metrics of a dispatch plan in three control cases.

Cases, each on the same scenarios (load convention, GCP > 0 = import):

- ``no_control``: BESS idle, every EV charges at its maximum power from arrival until its
  target SoC (a station shares its power limit in proportion to the plugs' demands); the
  dispatch plan is the probability-weighted scenario mean of the GCP power;
- ``bess``: EVs as in ``no_control`` (uncontrollable), the LP (with LOPF iterations) over the
  batteries only;
- ``bess_evcs``: the LP over batteries and EV chargers (the plan itself).

Metrics, with ``e[s, t] = p_gcp[s, t] - p_disp[t]`` and the slot length ``dt_h``:

- ``uee_plus_kwh = sum_t max(max_s e[s, t], 0) dt_h`` and ``uee_minus_kwh = sum_t
  min(min_s e[s, t], 0) dt_h`` (<= 0): the cumulative worst-case uncovered energy above / below
  the plan over the day (the paper's UEE+ / UEE-, Fig. 7);
- ``mae_kw = max |e|``, the largest power error; ``mpp_kw = max |p_gcp|``, the largest GCP power;
- EV service: ``soc_target - soc_departure`` in percentage points per session (>= 0 when the
  target is missed; a session charged beyond its target counts 0), mean and max over the
  sessions of all scenarios weighted by scenario probability, also per 6-h period of departure.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from evdispatch.controller.dayahead import lp
from evdispatch.controller.dayahead.plan import (
    DispatchPlan,
    ProgressFn,
    scenario_windows,
    solve_dispatch,
    uncontrolled_ev_trajectories,
)
from evdispatch.errors import ConvergenceError, SolverError
from evdispatch.physics import loadflow
from evdispatch.physics.network import Network, build_network

log = logging.getLogger(__name__)

CASES = ("no_control", "bess", "bess_evcs")
COLUMNS = ("case", "uee_plus_kwh", "uee_minus_kwh", "mae_kw", "mpp_kw", "soc_shortfall_mean_pp",
           "soc_shortfall_max_pp")


def tracking_metrics(p_gcp_kw: np.ndarray, p_disp_kw: np.ndarray, dt_s: float) -> dict:
    """UEE+, UEE- [kWh], MAE, MPP [kW] of GCP scenarios (S, T) against a plan (T,)."""
    p_gcp_kw = np.atleast_2d(np.asarray(p_gcp_kw, float))
    up, dn = uee_curves(p_gcp_kw, p_disp_kw, dt_s)
    return {
        "uee_plus_kwh": float(up[-1]),
        "uee_minus_kwh": float(dn[-1]),
        "mae_kw": float(np.abs(p_gcp_kw - np.asarray(p_disp_kw, float)[None, :]).max()),
        "mpp_kw": float(np.abs(p_gcp_kw).max()),
    }


def uee_curves(p_gcp_kw: np.ndarray, p_disp_kw: np.ndarray, dt_s: float):
    """Cumulative UEE+ and UEE- over the day (T,) each [kWh] (for the figure)."""
    e = np.atleast_2d(p_gcp_kw) - np.asarray(p_disp_kw)[None, :]
    dt_h = dt_s / 3600.0
    return np.cumsum(np.maximum(e.max(0), 0.0)) * dt_h, np.cumsum(np.minimum(e.min(0), 0.0)) * dt_h


def shortfall_table(records: list[list[dict]], weights: np.ndarray, times: pd.DatetimeIndex,
                    tz) -> pd.DataFrame:
    """One row per (scenario, session): weight, station, departure period, shortfall [pp]."""
    rows = []
    T = len(times)
    local = times.tz_convert(tz)
    for s, recs in enumerate(records):
        for r in recs:
            k = min(max(r["k1"] - 1, 0), T - 1)
            short = max(r["soc_target"] - r["soc_departure"], 0.0) * 100.0
            rows.append({"scenario": s, "weight": float(weights[s]), "station": r["station"],
                         "plug": r["plug"], "departure_period": f"{(local[k].hour // 6) * 6:02d}-"
                         f"{(local[k].hour // 6) * 6 + 6:02d}h",
                         "soc_target": r["soc_target"], "soc_departure": r["soc_departure"],
                         "shortfall_pp": short})
    return pd.DataFrame(rows, columns=["scenario", "weight", "station", "plug",
                                       "departure_period", "soc_target", "soc_departure",
                                       "shortfall_pp"])


def _shortfall_stats(tab: pd.DataFrame) -> tuple[float, float]:
    if tab.empty:
        return 0.0, 0.0
    w = tab["weight"].to_numpy()
    x = tab["shortfall_pp"].to_numpy()
    return float((w * x).sum() / w.sum()), float(x.max())


@dataclass
class CaseResult:
    """GCP scenarios and plan of one case, with its metrics and EV service table."""

    case: str
    p_disp_kw: np.ndarray
    p_gcp_kw: np.ndarray
    metrics: dict
    ev: pd.DataFrame
    plan: DispatchPlan | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class Evaluation:
    """The three cases of Table IV for one set of scenarios."""

    cases: dict
    dt_s: float
    times: pd.DatetimeIndex
    #: wall time [s] of each case's computation (no_control: its load flow; bess: its plan,
    #: or the wait for it when it was solved beside the plan by :class:`BessOnlyCase`)
    timings_s: dict = field(default_factory=dict)

    def table(self) -> pd.DataFrame:
        """``evaluation.csv``: one row per case, the columns of :data:`COLUMNS`."""
        rows = []
        for name in CASES:
            c = self.cases[name]
            mean, mx = _shortfall_stats(c.ev)
            rows.append({"case": name, **c.metrics, "soc_shortfall_mean_pp": mean,
                         "soc_shortfall_max_pp": mx})
        return pd.DataFrame(rows, columns=list(COLUMNS))

    def reductions_pct(self, case: str = "bess_evcs") -> dict:
        """Reduction of |UEE+|, |UEE-|, MAE, MPP of ``case`` versus ``no_control`` [%]."""
        base = self.cases["no_control"].metrics
        new = self.cases[case].metrics
        out = {}
        for k in ("uee_plus_kwh", "uee_minus_kwh", "mae_kw", "mpp_kw"):
            b = abs(base[k])
            out[k] = float(100.0 * (1.0 - abs(new[k]) / b)) if b > 0 else float("nan")
        return out

    def shortfall_by_period(self) -> pd.DataFrame:
        """Shortfall [pp] per case and 6-h departure period (weighted mean, max, count)."""
        frames = []
        for name in CASES:
            tab = self.cases[name].ev
            if tab.empty:
                continue
            g = tab.groupby("departure_period")
            frames.append(pd.DataFrame({
                "case": name,
                "mean_pp": g.apply(lambda d: float((d.weight * d.shortfall_pp).sum()
                                                   / d.weight.sum()), include_groups=False),
                "max_pp": g["shortfall_pp"].max(),
                "sessions": g.size(),
            }).reset_index())
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def uncontrolled_injections(cfg, net: Network, scen, windows) -> tuple[np.ndarray, dict, list]:
    """Uncontrollable injections plus uncontrolled EV charging (S, T, n_bus).

    Returns (p_kw, per-station EV power {id: (S, T)}, EV records per scenario: dicts as
    :attr:`~evdispatch.controller.dayahead.plan.DispatchPlan.ev`, without the energy and
    session fields).
    """
    S, T = scen.n_scenarios, len(scen.times)
    evcs = [lp.EvcsParams(e.id, 0, e.p_max_kw, len(e.plugs), e.max_active_plugs)
            for e in cfg.resources.evcs]
    p = scen.p_kw.copy()
    p_st = {e.id: np.zeros((S, T)) for e in cfg.resources.evcs}
    records = []
    cache = {}
    for s in range(S):
        key = id(windows[s])
        if key not in cache:
            cache[key] = uncontrolled_ev_trajectories(windows[s], evcs, T, scen.dt_s)
        p_ev, pw, soc_dep = cache[key]
        recs = []
        for i, e in enumerate(cfg.resources.evcs):
            p[s, :, net.resource_bus[e.id]] += pw[i]
            p_st[e.id][s] = pw[i]
        for j, w in enumerate(windows[s]):
            recs.append({"station": cfg.resources.evcs[w.station].id, "plug": w.plug,
                         "k0": w.k0, "k1": w.k1, "e_kwh": w.e_kwh, "soc_arrival": w.soc_arrival,
                         "soc_target": w.soc_target, "soc_departure": float(soc_dep[j]),
                         "ev": j, "p_kw": p_ev[j, w.k0:w.k1]})
        records.append(recs)
    return p, p_st, records


def bess_only_plan(cfg, scen, meta: dict, net: Network | None = None, method: str = "auto",
                   progress: ProgressFn | None = None, **options) -> DispatchPlan:
    """The ``bess`` case's plan: the LP over the batteries alone, EVs charging uncontrolled
    (``options``: ``prestart_pool``, ``dual_bound``, ``ipm_max_iter`` as in
    :func:`~evdispatch.controller.dayahead.plan.solve_dispatch`)."""
    net = net or build_network(cfg)
    p_unc, _p_st, _recs = uncontrolled_injections(cfg, net, scen, scenario_windows(cfg, scen))
    return bess_only_dispatch(cfg, scen.times, p_unc, scen.q_kvar, scen.weights, net,
                              method=method, progress=progress,
                              meta={**meta, "control": "bess"}, **options)


#: The room [relative] that :func:`limits_of_uncontrolled` leaves above the uncontrolled
#: case's worst current and apparent power, and [pu] beyond its worst voltage: more than the
#: LOPF iterations' margins, so that the batteries' LP is not infeasible by them.
UNCONTROLLED_ROOM = 0.05
UNCONTROLLED_ROOM_PU = 0.01


def bess_only_dispatch(cfg, times, p_unc_kw, q_unc_kvar, weights, net: Network,
                       **kw) -> DispatchPlan:
    """The BESS-only plan of uncontrollable injections that include the uncontrolled EVs
    (``kw`` as :func:`~evdispatch.controller.dayahead.plan.solve_dispatch` takes them).

    Where the uncontrolled charging alone breaks a grid limit that the batteries cannot
    restore (the campus's garage cable, sized below its stations on purpose), the LP is
    infeasible; it is then solved once more under :func:`limits_of_uncontrolled`, so that the
    case exists and is compared like any other (logged). A feasible case is unchanged.
    """
    try:
        return solve_dispatch(cfg, times, p_unc_kw, q_unc_kvar, weights, None, net=net, **kw)
    except SolverError as exc:
        cfg_w, net_w, what = limits_of_uncontrolled(cfg, net, p_unc_kw, q_unc_kvar)
        if not what:
            raise
        log.warning("BESS-only case infeasible (%s): uncontrolled charging breaks %s; solved "
                    "with those limits widened to the uncontrolled case's worst values",
                    exc, ", ".join(what))
        plan = solve_dispatch(cfg_w, times, p_unc_kw, q_unc_kvar, weights, None, net=net_w,
                              **kw)
        plan.meta["limits_widened"] = what
        return plan


def limits_of_uncontrolled(cfg, net: Network, p_unc_kw, q_unc_kvar):
    """(site, network, names of the limits changed): the voltage band, the branch ampacities
    and the GCP limit widened to what the uncontrolled injections' true load flow reaches
    (plus :data:`UNCONTROLLED_ROOM`), each only where that load flow breaks it; the
    batteries cannot be asked to restore what they cannot reach, and must not go beyond the
    uncontrolled case's worst."""
    lf = loadflow.solve(net, p_unc_kw, q_unc_kvar)
    lim = cfg.grid.limits
    what = []
    real = {b.id for b in cfg.grid.buses}
    rows = [i for i in net.pq if net.bus_ids[i] in real]
    v = lf.v_pu[..., rows]
    new = {}
    if v.size and v.min() < lim.v_min_pu:
        new["v_min_pu"] = float(v.min() - UNCONTROLLED_ROOM_PU)
        what.append(f"v_min_pu {lim.v_min_pu:g} (reaches {v.min():.4f})")
    if v.size and v.max() > lim.v_max_pu:
        new["v_max_pu"] = float(v.max() + UNCONTROLLED_ROOM_PU)
        what.append(f"v_max_pu {lim.v_max_pu:g} (reaches {v.max():.4f})")
    s_gcp = float(np.hypot(lf.p_gcp_kw, lf.q_gcp_kvar).max())
    if s_gcp > lim.gcp_s_max_kva:
        new["gcp_s_max_kva"] = s_gcp * (1 + UNCONTROLLED_ROOM)
        what.append(f"gcp_s_max_kva {lim.gcp_s_max_kva:g} (reaches {s_gcp:.0f})")
    i_max = lf.i_a.reshape(-1, lf.i_a.shape[-1]).max(0)
    amp = np.asarray(net.ampacity_a, float)
    over = i_max > amp
    what += [f"{net.branch_ids[b]} {amp[b]:.0f} A (reaches {i_max[b]:.0f} A)"
             for b in np.flatnonzero(over)]
    net_w = replace(net, ampacity_a=np.where(over, i_max * (1 + UNCONTROLLED_ROOM), amp))
    if new:
        limits = lim.model_copy(update=new)
        cfg = cfg.model_copy(update={"grid": cfg.grid.model_copy(update={"limits": limits})})
    return cfg, net_w, what


#: How much nicer than its caller the BESS-only case beside the plan runs: where the two
#: compete for a core (the plan's certificate workers, its sensitivity threads), the plan goes
#: first, and the case takes the core that the plan's single-threaded interior point leaves
#: idle.
BESS_ONLY_NICE = 10


def _niceness() -> int:
    """This process's niceness (0 where the OS has none)."""
    return os.nice(0) if hasattr(os, "nice") else 0


def _lower_priority(to: int) -> None:
    """Raise this process's niceness to ``to`` (never lowers it; a no-op where the OS has no
    niceness). The processes that it starts later inherit it, the LP's worker processes
    too: they come from a fork server that this process starts."""
    now = _niceness()
    if hasattr(os, "nice") and to > now:
        with contextlib.suppress(OSError):
            os.nice(to - now)


def _bess_only_worker(conn, cfg, scen, meta, method, options, nice) -> None:
    _lower_priority(nice)
    try:
        plan = bess_only_plan(cfg, scen, meta, method=method, **options)
        plan.problem = None  # large, and only the benchmarks read it (of the main plan)
        conn.send(plan)
    except BaseException as exc:  # noqa: BLE001 - the caller recomputes to raise it itself
        log.debug("BESS-only plan in its worker failed: %r", exc)
        try:
            conn.send(None)
        except OSError:
            pass
    finally:
        conn.close()


class BessOnlyCase:
    """The evaluation's ``bess`` case (:func:`bess_only_plan`), solved in a worker process
    while the caller solves the plan itself.

    The two LOPF runs are independent, and each leaves a core idle for much of its time
    (its interior point is single-threaded), so side by side they take little more than the
    longer one, the plan, when the case runs at a lower priority. Pass it to
    :func:`evaluate`; always use as a context manager (the worker is ended on exit). Should
    the worker fail, :meth:`result` gives None and :func:`evaluate` solves the case in this
    process, where the error is raised as usual. ``meta``: the
    plan's ``meta`` as :func:`~evdispatch.controller.dayahead.plan.make_plan` gives it
    (:func:`~evdispatch.controller.dayahead.plan.plan_meta`); ``options`` as in
    :func:`bess_only_plan`. ``nice``: how much nicer than the caller the worker and its own
    LP workers run (:data:`BESS_ONLY_NICE`; 0 = the caller's priority): the plan is the
    longer of the two runs, so where they compete for a core the plan should win.
    """

    def __init__(self, cfg, scen, meta: dict, method: str = "auto", nice: int = BESS_ONLY_NICE,
                 **options):
        from evdispatch.controller.dayahead.lp.scenario import worker_context

        ctx = worker_context()
        self._conn, child = ctx.Pipe(duplex=False)
        # not a daemon: it starts the LP's own worker processes
        self._proc = ctx.Process(target=_bess_only_worker,
                                 args=(child, cfg, scen, meta, method, options,
                                       _niceness() + max(int(nice), 0)),
                                 daemon=False)
        self._proc.start()
        child.close()
        self._done = False
        self._plan = None

    def result(self) -> DispatchPlan | None:
        """The worker's plan (waits for it), or None if the worker failed."""
        if not self._done:
            try:
                self._plan = self._conn.recv()
            except EOFError:
                self._plan = None
            self._done = True
            self._proc.join()
        return self._plan

    def close(self) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join()
        self._conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def evaluate(cfg, scen, plan: DispatchPlan, net: Network | None = None, method: str = "auto",
             progress: ProgressFn | None = None, bess_only: BessOnlyCase | None = None
             ) -> Evaluation:
    """Evaluate the three cases of Table IV on the plan's scenarios ``scen``.

    ``bess_only``: the ``bess`` case already under way beside the plan (its result is the
    same as solving it here)."""
    say = progress or (lambda _m: None)
    net = net or build_network(cfg)
    windows = scenario_windows(cfg, scen)
    p_unc, p_st, recs_unc = uncontrolled_injections(cfg, net, scen, windows)
    w = scen.weights
    dt_s = scen.dt_s
    ev_unc = shortfall_table(recs_unc, w, scen.times, cfg.tz)

    say("evaluation: no control (BESS idle, EVs at full power on arrival)")
    t0 = time.perf_counter()
    lf = loadflow.solve(net, p_unc, scen.q_kvar)
    if not lf.all_converged:
        raise ConvergenceError("load flow of the uncontrolled case did not converge")
    dp0 = w @ lf.p_gcp_kw
    cases = {"no_control": CaseResult("no_control", dp0, lf.p_gcp_kw,
                                      tracking_metrics(lf.p_gcp_kw, dp0, dt_s), ev_unc,
                                      extra={"p_evcs_kw": p_st, "ev": recs_unc})}

    timings = {"no_control": time.perf_counter() - t0}
    t0 = time.perf_counter()
    plan_b = None
    if bess_only is not None:
        say("evaluation: BESS only (EVs uncontrolled), solved beside the plan")
        plan_b = bess_only.result()
    if plan_b is None:
        say("evaluation: BESS only (EVs uncontrolled)")
        plan_b = bess_only_dispatch(cfg, scen.times, p_unc, scen.q_kvar, w, net,
                                    method=method, progress=progress,
                                    meta={**plan.meta, "control": "bess"})
    cases["bess"] = CaseResult("bess", plan_b.p_disp_kw, plan_b.p_gcp_kw,
                               tracking_metrics(plan_b.p_gcp_kw, plan_b.p_disp_kw, dt_s), ev_unc,
                               plan=plan_b, extra={"p_evcs_kw": p_st})
    ev_ctl = shortfall_table(plan.ev, w, scen.times, cfg.tz)
    cases["bess_evcs"] = CaseResult("bess_evcs", plan.p_disp_kw, plan.p_gcp_kw,
                                    tracking_metrics(plan.p_gcp_kw, plan.p_disp_kw, dt_s), ev_ctl,
                                    plan=plan, extra={"p_evcs_kw": plan.p_evcs_kw})
    timings["bess"] = time.perf_counter() - t0
    return Evaluation(cases, dt_s, scen.times, timings)
