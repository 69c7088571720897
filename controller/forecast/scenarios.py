"""The combined day-ahead scenario set Omega = N_ev x N_load x N_pv (paper Sec. III-B).

EV, load and PV are independent processes, so every combination of their scenarios is a
scenario of the site, with the product of the three weights:

- EV (``evdispatch.controller.forecast.ev``): each station gives ``n_ev`` weighted session lists sorted
  by decreasing weight; EV scenario ``i`` takes scenario ``i`` of every station (a station
  with fewer distinct scenarios repeats them cyclically and splits their weight); its weight
  is the mean of the stations' weights. EV power is NOT in ``p_kw``: the charging powers are
  decisions of the dispatch problem, the sessions are in ``ev``.
- Load (``evdispatch.controller.forecast.load``): ``n_load`` equally weighted draws per load; load
  scenario ``j`` takes draw ``j`` of every load (independent loads).
- PV (``evdispatch.controller.forecast.pv``): ``n_pv`` quantile levels shared by all plants of the site
  (same weather), weights from :func:`evdispatch.controller.forecast.pv.scenario_levels`.

``p_kw[s, t, b] = sum(load P at bus b) - sum(PV AC at bus b)`` (load convention) and
``q_kvar[s, t, b] = sum(load Q at bus b)`` (PV reactive power is zero day-ahead, as in the
paper). Scenario ``s`` is ``members[s] = (i_ev, i_load, i_pv)`` in C order
(``s = (i_ev * n_load + i_load) * n_pv + i_pv``).
"""

from __future__ import annotations

import datetime as _dt
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from evdispatch.controller.forecast import load as _load
from evdispatch.controller.forecast import pv as _pv
from evdispatch.controller.forecast.load import local_day_times
from evdispatch.errors import DataError
from evdispatch.paths import MODELS_DIR

log = logging.getLogger(__name__)

__all__ = ["ScenarioSet", "build_scenarios", "local_day_times", "bus_order"]


@dataclass
class ScenarioSet:
    """Day-ahead scenarios of the uncontrollable injections and of the EV sessions.

    Attributes
    ----------
    times : DatetimeIndex
        Slot starts, UTC, length T (288, or 276 / 300 on DST change days).
    dt_s : float
        Slot length [s].
    bus_ids : list[str]
        Order of the last axis (= ``Network.bus_ids``).
    p_kw : array (S, T, n_bus)
        Uncontrollable active injections, load convention (load - PV) [kW].
    q_kvar : array (S, T, n_bus)
        Uncontrollable reactive injections, load convention [kvar].
    weights : array (S,)
        Probabilities, summing to 1.
    ev : list[dict[str, list[EvSession]]]
        Per scenario: EVCS id -> its sessions of the day.
    members : array (S, 3) int
        (i_ev, i_load, i_pv) of each combined scenario.
    p_load_kw : dict[str, array (n_load, T)]
        Load scenarios per load id [kW].
    p_pv_kw : dict[str, array (n_pv, T)]
        PV scenarios per plant id (generation, positive) [kW].
    """

    times: pd.DatetimeIndex
    dt_s: float
    bus_ids: list[str]
    p_kw: np.ndarray
    q_kvar: np.ndarray
    weights: np.ndarray
    ev: list[dict]
    members: np.ndarray
    p_load_kw: dict
    p_pv_kw: dict
    # -- extras (for plots and evaluation) ------------------------------------------------
    day: _dt.date | None = None
    q_load_kvar: dict = field(default_factory=dict)
    w_ev: np.ndarray | None = None
    w_load: np.ndarray | None = None
    w_pv: np.ndarray | None = None
    pv_levels: np.ndarray | None = None
    pv_band_kw: dict = field(default_factory=dict)
    load_mean_kw: dict = field(default_factory=dict)
    load_band_kw: dict = field(default_factory=dict)
    ev_by_station: dict = field(default_factory=dict)

    @property
    def n_scenarios(self) -> int:
        return int(self.weights.size)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(n_ev, n_load, n_pv)."""
        return (int(self.members[:, 0].max()) + 1, int(self.members[:, 1].max()) + 1,
                int(self.members[:, 2].max()) + 1)

    def p_gcp_uncontrolled_kw(self) -> np.ndarray:
        """Sum over buses of ``p_kw`` (S, T) [kW] (no losses, no EV, no BESS)."""
        return self.p_kw.sum(axis=2)


def bus_order(cfg) -> list[str]:
    """Bus ids in the grid network's order (``build_network(cfg).bus_ids``)."""
    try:
        from evdispatch.physics.network import build_network
    except ImportError:  # pragma: no cover - grid package absent
        return [b.id for b in cfg.grid.buses]
    return list(build_network(cfg).bus_ids)


def _make_rng(rng, day: _dt.date) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        return np.random.default_rng(day.toordinal())
    return np.random.default_rng(rng)


def _pv_source(forecast_source, models_dir):
    if forecast_source is None:
        return _pv.AnalogEnsembleSource(_pv.load_analog_model(models_dir))
    if isinstance(forecast_source, str | Path):
        return _pv.CsvForecastSource(forecast_source)
    if not hasattr(forecast_source, "quantiles"):
        raise TypeError("forecast_source must be None, a CSV path or an object with quantiles()")
    return forecast_source


def _ev_scenarios(cfg, day, n_ev, models_dir, rng):
    """EV scenarios of all stations -> (list of dict station -> sessions, weights, by station)."""
    stations = list(cfg.resources.evcs)
    if n_ev == 0 or not stations:
        return [{st.id: [] for st in stations}], np.array([1.0]), {}
    from evdispatch.controller.forecast.ev import load_ev_models

    models = load_ev_models(models_dir)
    missing = [st.id for st in stations if st.id not in models]
    if missing:
        raise DataError(
            f"no EV model for station(s) {', '.join(missing)} in {models_dir}: run "
            "`evdispatch train` (or pass n_ev=0 for scenarios without EV sessions)"
        )
    per_station = {}
    for st in stations:
        sc = models[st.id].sample_scenarios(day, n_ev, st, cfg.tz, rng)
        if not sc:
            raise DataError(f"EV model {st.id} returned no scenario for {day}")
        per_station[st.id] = sc
    ev, w = [], np.zeros(n_ev)
    for i in range(n_ev):
        entry = {}
        for sid, sc in per_station.items():
            k = len(sc)
            uses = len(range(i % k, n_ev, k))
            entry[sid] = list(sc[i % k].sessions)
            w[i] += sc[i % k].weight / uses
        ev.append(entry)
    w /= w.sum()
    return ev, w, per_station


def build_scenarios(
    cfg,
    day: _dt.date,
    n_ev: int | None = None,
    n_load: int | None = None,
    n_pv: int | None = None,
    models_dir=MODELS_DIR,
    rng=None,
    forecast_source=None,
    history_dir=None,
) -> ScenarioSet:
    """Build the combined scenario set of a local day of the site.

    Parameters
    ----------
    cfg : SiteConfig
    day : datetime.date
        Local day of the site (``cfg.tz``).
    n_ev, n_load, n_pv : int, optional
        Scenario counts (defaults ``cfg.dayahead.scenarios``). ``n_ev=0`` gives one EV
        scenario without sessions (no EV model needed).
    models_dir : path
        Folder of the fitted models (``ev-*.json``, ``load-<id>.json``, ``pv-analog.json``).
    rng : numpy Generator, int or None
        Randomness; None seeds with the day (same day, same scenarios).
    forecast_source : None, path or ForecastSource
        PV weather forecast: None = built-in analog ensemble (leave-one-day-out when the day
        is in its history), a path = a provider CSV (:class:`~evdispatch.controller.forecast.pv.CsvForecastSource`).
    history_dir : path, optional
        Data folder: when given, the load models are refitted from their history WITHOUT the
        target day (leave-one-out validation) instead of read from ``models_dir``.

    Returns
    -------
    ScenarioSet
    """
    sc = cfg.dayahead.scenarios
    n_ev = sc.ev if n_ev is None else int(n_ev)
    n_load = sc.load if n_load is None else int(n_load)
    n_pv = sc.pv if n_pv is None else int(n_pv)
    if n_ev < 0 or n_load < 1 or n_pv < 1:
        raise ValueError(f"scenario counts must be n_ev >= 0, n_load >= 1, n_pv >= 1; got "
                         f"{n_ev}x{n_load}x{n_pv}")
    rng = _make_rng(rng, day)
    tz = cfg.tz
    dt_s = float(cfg.dayahead.dt_s)
    times = local_day_times(day, tz, dt_s)
    T = len(times)
    bus_ids = bus_order(cfg)
    bidx = {b: i for i, b in enumerate(bus_ids)}

    # -- loads
    p_load, q_load, mean_load, band_load = {}, {}, {}, {}
    for ld in cfg.resources.loads:
        if history_dir is not None and ld.history:
            model = _load.train_load(ld, history_dir, exclude=[day])
        else:
            model = _load.load_load_model(models_dir, ld.id)
        f = _load.forecast_load(model, ld, day, times, tz, dt_s, n_load, rng)
        p_load[ld.id], q_load[ld.id] = f.p_kw, f.q_kvar
        mean_load[ld.id], band_load[ld.id] = f.mean_p_kw, f.band_p_kw
    w_load = np.full(n_load, 1.0 / n_load)

    # -- PV
    p_pv, band_pv = {}, {}
    levels, w_pv = _pv.scenario_levels(n_pv)
    if cfg.resources.pv:
        plants = [_pv.PvPlant.from_config(p) for p in cfg.resources.pv]
        source = _pv_source(forecast_source, models_dir)
        s = cfg.site
        fpv = _pv.forecast_pv(times, dt_s, plants, s.latitude, s.longitude, s.altitude_m,
                              source, n_pv)
        p_pv, band_pv, w_pv, levels = fpv.p_kw, fpv.band_kw, fpv.weights, fpv.levels

    # -- EV
    ev_list, w_ev, ev_by_station = _ev_scenarios(cfg, day, n_ev, models_dir, rng)
    n_ev_eff = len(ev_list)

    # -- per-bus load and PV scenario arrays
    nb = len(bus_ids)
    pl = np.zeros((n_load, T, nb))
    ql = np.zeros((n_load, T, nb))
    for ld in cfg.resources.loads:
        b = bidx[ld.bus]
        pl[:, :, b] += p_load[ld.id]
        ql[:, :, b] += q_load[ld.id]
    pg = np.zeros((n_pv, T, nb))
    for pvc in cfg.resources.pv:
        pg[:, :, bidx[pvc.bus]] += p_pv[pvc.id]

    # -- combination (C order: ev, load, pv)
    ie, il, ip = np.meshgrid(np.arange(n_ev_eff), np.arange(n_load), np.arange(n_pv),
                             indexing="ij")
    members = np.stack([ie.ravel(), il.ravel(), ip.ravel()], axis=1)
    p_kw = pl[members[:, 1]] - pg[members[:, 2]]
    q_kvar = ql[members[:, 1]].copy()
    weights = w_ev[members[:, 0]] * w_load[members[:, 1]] * w_pv[members[:, 2]]
    weights = weights / weights.sum()
    ev = [ev_list[i] for i in members[:, 0]]
    return ScenarioSet(
        times=times, dt_s=dt_s, bus_ids=bus_ids, p_kw=p_kw, q_kvar=q_kvar, weights=weights,
        ev=ev, members=members, p_load_kw=p_load, p_pv_kw=p_pv, day=day, q_load_kvar=q_load,
        w_ev=w_ev, w_load=w_load, w_pv=np.asarray(w_pv), pv_levels=np.asarray(levels),
        pv_band_kw=band_pv, load_mean_kw=mean_load, load_band_kw=band_load,
        ev_by_station=ev_by_station,
    )
