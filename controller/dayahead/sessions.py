"""EV sessions on the plan's slots, and how they charge without control.

:func:`ev_windows` puts an EV session on the plan's slots: an EV plugged in during a part of a
slot gets that fraction of its power cap as the slot-average cap. A session that departs after
the end of the planned day keeps the share of its energy need proportional to the part of its
stay inside the day (the rest is tomorrow's plan's business).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from evdispatch.controller.dayahead import lp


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
    window (n_win,)); :func:`uncontrolled_ev_trajectories` also gives each EV's power.
    """
    _p_ev, p_st, soc = uncontrolled_ev_trajectories(windows, evcs, T, dt_s)
    return p_st, soc


def uncontrolled_ev_trajectories(windows: list[lp.EvWindow], evcs: list[lp.EvcsParams], T: int,
                                 dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`uncontrolled_ev_kw` with each EV's power: (per-window power (n_win, T) [kW],
    per-station power (n_st, T) [kW], SoC at departure per window (n_win,))."""
    dt_h = dt_s / 3600.0
    n_st = len(evcs)
    p_st = np.zeros((n_st, T))
    p_ev = np.zeros((len(windows), T))
    soc = np.array([w.soc_arrival for w in windows], float)
    target = np.array([w.soc_target for w in windows], float)
    if not windows:
        return p_ev, p_st, soc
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
                p_ev[j, t] = demand[j]
    return p_ev, p_st, soc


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
