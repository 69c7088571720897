"""EV sessions on a local day: the session types, placing sampled sessions on the day, the
greedy plug assignment and the day features the scenarios are clustered on."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd

from evdispatch.controller.forecast.ev_data import FEATURE_INDEX as _IX


@dataclass(frozen=True)
class EvSession:
    """One EV charging session at a plug.

    Attributes
    ----------
    station_id, plug_id : str
        Identifiers from the site config.
    arrival, departure : pandas.Timestamp
        Plug-in and plug-out times, tz-aware UTC, ``departure > arrival``.
    e_kwh : float
        EV battery energy capacity [kWh].
    soc_arrival, soc_target : float
        SoC at arrival and target SoC [-], ``0 <= soc_arrival <= soc_target <= 1``.
    p_max_kw : float
        ``min(EV max power, plug max, station max)`` [kW].
    """

    station_id: str
    plug_id: str
    arrival: pd.Timestamp
    departure: pd.Timestamp
    e_kwh: float
    soc_arrival: float
    soc_target: float
    p_max_kw: float

    @property
    def e_need_kwh(self) -> float:
        """Energy to deliver to reach the target ``(soc_target - soc_arrival) e_kwh`` [kWh]."""
        return (self.soc_target - self.soc_arrival) * self.e_kwh


@dataclass(frozen=True)
class EvScenario:
    """A concrete day of sessions of one station and its probability ``weight`` [-]."""

    sessions: list[EvSession]
    weight: float



def _tzinfo(tz) -> ZoneInfo:
    return tz if isinstance(tz, dt.tzinfo) else ZoneInfo(str(tz))


def day_bounds(day_local: dt.date, tz) -> tuple[pd.Timestamp, pd.Timestamp]:
    """UTC start and end of the local day (23, 24 or 25 h long)."""
    z = _tzinfo(tz)
    start = pd.Timestamp(dt.datetime.combine(day_local, dt.time(0), tzinfo=z)).tz_convert("UTC")
    nxt = day_local + dt.timedelta(days=1)
    end = pd.Timestamp(dt.datetime.combine(nxt, dt.time(0), tzinfo=z)).tz_convert("UTC")
    return start, end


def _place_on_day(feats: np.ndarray, day_local: dt.date, tz):
    """Arrival/departure [s since local midnight, elapsed] of sampled sessions on a day.

    The arrival is the local wall-clock time ``arrival_h`` (a non-existent time on the
    spring DST day is shifted forward, an ambiguous one takes the first occurrence); the
    departure is the arrival plus the stay, cut at the end of the local day.
    """
    start, end = day_bounds(day_local, tz)
    day_s = (end - start).total_seconds()
    if feats.shape[0] == 0:
        e = np.empty(0)
        return e, e, start, end
    wall = pd.Timestamp(day_local) + pd.to_timedelta(feats[:, _IX["arrival_h"]] * 3600.0, unit="s")
    local = pd.DatetimeIndex(wall).round("s").tz_localize(
        _tzinfo(tz), nonexistent="shift_forward", ambiguous=np.ones(len(wall), dtype=bool)
    )
    arr_s = (local.tz_convert("UTC") - start).total_seconds().to_numpy()
    arr_s = np.clip(arr_s, 0.0, day_s - 60.0)
    dep_s = np.minimum(arr_s + np.round(feats[:, _IX["stay_h"]] * 3600.0), day_s)
    return arr_s, dep_s, start, end


def assign_plugs(
    arrival_s: np.ndarray, departure_s: np.ndarray, n_plugs: int, max_active: int
) -> np.ndarray:
    """Greedy plug assignment of sessions sorted by arrival.

    A session gets the first plug (config order) that is free at its arrival (the plug's
    last session departed at or before it), provided fewer than ``max_active`` accepted
    sessions are connected at that time; otherwise it is dropped (``-1``). Because sessions
    come in arrival order, checking the count at the arrival is enough: no accepted session
    starts later inside the interval.

    Parameters
    ----------
    arrival_s, departure_s : ndarray
        Times [s], sorted by arrival, ``departure > arrival``.
    n_plugs : int
        Plugs of the station.
    max_active : int
        Maximum number of EVs connected at once.

    Returns
    -------
    ndarray of int
        Plug index per session, ``-1`` for a dropped session.
    """
    n = len(arrival_s)
    out = np.full(n, -1, dtype=int)
    plug_free_at = np.full(n_plugs, -np.inf)
    accepted_dep: list[float] = []
    for i in range(n):
        a, d = float(arrival_s[i]), float(departure_s[i])
        if d <= a:
            continue
        active = sum(1 for x in accepted_dep if x > a)
        if active >= max_active:
            continue
        free = np.flatnonzero(plug_free_at <= a)
        if free.size == 0:
            continue
        p = int(free[0])
        out[i] = p
        plug_free_at[p] = d
        accepted_dep.append(d)
    return out


#: Occupancy periods of the k-means features [h since local midnight].
OCCUPANCY_EDGES_H = (0, 4, 8, 12, 16, 20, 24)


def day_features(
    sessions: list[EvSession], start: pd.Timestamp, end: pd.Timestamp, max_active: int
) -> np.ndarray:
    """k-means features of a day of sessions (paper Sec. III-A).

    Returns
    -------
    ndarray, shape (10,)
        Number of sessions [-], total stay [h], total energy demand [kWh], total power
        capacity (sum of ``p_max_kw``) [kW], and the occupancy rate [-] of the six 4-h
        periods (plug-hours used / (4 h * ``max_active``); the last period runs to the end
        of the local day).
    """
    edges = np.array(OCCUPANCY_EDGES_H, dtype=float) * 3600.0
    edges[-1] = max(edges[-1], (end - start).total_seconds())
    occ = np.zeros(len(edges) - 1)
    stay = energy = power = 0.0
    for s in sessions:
        a = (s.arrival - start).total_seconds()
        d = (s.departure - start).total_seconds()
        stay += (d - a) / 3600.0
        energy += s.e_need_kwh
        power += s.p_max_kw
        occ += np.clip(np.minimum(d, edges[1:]) - np.maximum(a, edges[:-1]), 0.0, None)
    occ /= np.diff(edges) * max_active
    return np.concatenate([[len(sessions), stay, energy, power], occ])

