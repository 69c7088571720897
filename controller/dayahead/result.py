"""The dispatch plan as a result: :class:`DispatchPlan` and its assembly from an LP solution
and the true load flow at it."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from evdispatch.controller.dayahead import lp
from evdispatch.messages import PlanMessage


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
        e_kwh, soc_arrival, soc_target, soc_departure, energy_kwh, and ``p_kw`` (k1 - k0,) the
        EV's power in its slots [kW])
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


def assemble(cfg, net, lay, times, dt_s, weights, sol, lf, windows, bess, evcs, iterations,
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
                         "ev": j, "p_kw": p.copy()})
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


def plan_from_outputs(folder: Path, cfg, day: dt.date) -> PlanMessage:
    """The :class:`PlanMessage` of an ``evdispatch plan`` output folder.

    ``p_dp_kw`` from ``plan.csv``; ``p_bess_kw`` / ``p_evcs_kw`` are the scenario-weighted
    mean schedules of ``scenarios.csv`` when it is there, ``p_lo_kw`` / ``p_hi_kw`` its
    scenarios' lowest and highest GCP power per slot (the scenario band), ``p_base_kw`` /
    ``q_base_kvar`` the real-time forecast's baseline from ``baseline.csv`` when it is there.
    """
    plan = pd.read_csv(folder / "plan.csv")
    t = pd.to_datetime(plan["start_utc"], utc=True)
    dt_s = float((t.iloc[1] - t.iloc[0]).total_seconds()) if len(t) > 1 else \
        float(cfg.dayahead.dt_s)
    p_bess: dict[str, list[float]] = {}
    p_evcs: dict[str, list[float]] = {}
    p_lo: list[float] = []
    p_hi: list[float] = []
    scen_path = folder / "scenarios.csv"
    if scen_path.exists():
        sc = pd.read_csv(scen_path)
        if "p_gcp_kw" in sc:  # the scenario band: the plan's scenarios that can happen
            g = sc[sc["weight"] > 0].groupby("slot")["p_gcp_kw"]
            p_lo = [float(x) for x in g.min().reindex(plan["slot"]).ffill().bfill()]
            p_hi = [float(x) for x in g.max().reindex(plan["slot"]).ffill().bfill()]
        w = sc.groupby("slot")["weight"].sum()
        for group, out in ((cfg.resources.bess, p_bess), (cfg.resources.evcs, p_evcs)):
            for r in group:
                col = f"p_{r.id}_kw"
                if col in sc:
                    mean = (sc[col] * sc["weight"]).groupby(sc["slot"]).sum() / w
                    out[r.id] = [float(x) for x in mean.reindex(plan["slot"]).fillna(0.0)]
    p_base: dict[str, list[float]] = {}
    q_base: dict[str, list[float]] = {}
    base_path = folder / "baseline.csv"
    if base_path.exists():
        base = pd.read_csv(base_path)
        for bus, rows in base.groupby("bus", sort=False):
            rows = rows.set_index("slot").reindex(plan["slot"]).ffill().bfill()
            p_base[str(bus)] = [float(x) for x in rows["p_kw"]]
            q_base[str(bus)] = [float(x) for x in rows["q_kvar"]]
    return PlanMessage(site=cfg.site.id, day=day, t0=t.iloc[0].to_pydatetime(), dt_s=dt_s,
                       p_dp_kw=[float(x) for x in plan["p_disp_kw"]], p_bess_kw=p_bess,
                       p_evcs_kw=p_evcs, p_lo_kw=p_lo, p_hi_kw=p_hi, p_base_kw=p_base,
                       q_base_kvar=q_base, status="ok")
