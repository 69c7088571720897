"""What day D brings in a simulation: the realizations the forecasts never saw.

- Loads and PV of day D from the data sets (:func:`day_profiles`): SimBench load profiles
  (scaled to the loads' ``p_peak_kw``) and PV from the Payerne irradiance through the pvlib
  chain of :mod:`evdispatch.controller.forecast.pv` when the date is covered (June 2016), else
  the SimBench PV profiles (scaled to ``kwp``); a day outside 2016 takes the 2016 day of the
  same date and weekday (:func:`profile_day`).
- EV sessions either sampled from the fitted EV models beside the site file
  (:func:`ev_sessions`, ``evdispatch sim``) or replayed from a held-out day of each
  station's history (:func:`replay_day`, :func:`prepare`, the HIL), with the EV models
  refitted without that day, so the plan of D is made by models that never saw them.

Both are kept in the day cache (:mod:`evdispatch.controller.hil.day_cache`), so a day
simulated before is read back in milliseconds, without pandas or pvlib. Without data or
models those resources stay at 0, and the log says so. The simulators receive the results
(:class:`~evdispatch.sim_devices.plant.Profiles`, :class:`SimSession` lists) and never read
the data sets or the controller's models themselves.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import logging
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from evdispatch.controller.forecast.ev_data import day_type
from evdispatch.controller.forecast.ev_fit import fit_ev_model
from evdispatch.controller.forecast.ev_model import save_ev_models
from evdispatch.controller.forecast.ev_sources import history_label, read_history
from evdispatch.controller.hil import day_cache
from evdispatch.errors import DataError
from evdispatch.sim_devices.ev_session import SimSession
from evdispatch.sim_devices.plant import Profiles

if TYPE_CHECKING:
    from evdispatch.controller.config import SiteConfig

log = logging.getLogger(__name__)

#: SimBench 2016 profiles: local wall-clock time with DST (92 rows on 27 March, 100 on 30 Oct).
_SIMBENCH_LOAD = Path("simbench-profiles") / "load_profiles_2016_15min.csv.gz"
_SIMBENCH_PV = Path("simbench-profiles") / "pv_profiles_2016_15min.csv.gz"


# --------------------------------------------------------------------------- load and PV


def _local_quarter_hours(day: dt.date, tz) -> pd.DatetimeIndex:
    start = pd.Timestamp(day).tz_localize(tz)
    end = pd.Timestamp(day + dt.timedelta(days=1)).tz_localize(tz)
    return pd.date_range(start, end, freq="15min", inclusive="left")


def _simbench_day(path: Path, columns: list[str], day: dt.date, tz) -> tuple[pd.DatetimeIndex,
                                                                             pd.DataFrame]:
    """Rows of SimBench columns for one local day, with their UTC instants."""
    if not path.exists():
        raise DataError(f"SimBench profiles not found: {path}")
    df = pd.read_csv(path, usecols=["time", *columns])
    stamp = pd.to_datetime(df["time"], format="%d.%m.%Y %H:%M")
    mask = (stamp.dt.date == day).to_numpy()
    if not mask.any():
        raise DataError(f"{path}: no rows on {day} (the profiles cover 2016)")
    local = pd.DatetimeIndex(stamp[mask])
    expected = len(_local_quarter_hours(day, tz))
    values = df.loc[mask, columns].to_numpy()
    if len(local) == expected:
        utc = local.tz_localize(tz, ambiguous="infer", nonexistent="shift_forward")
    else:  # not the site's DST rule: map by wall-clock quarter of the local day
        utc = _local_quarter_hours(day, tz)
        by_quarter = dict(zip(local.hour * 4 + local.minute // 15, range(len(local)),
                              strict=True))
        rows = [by_quarter.get(h * 4 + m // 15, 0) for h, m in zip(utc.hour, utc.minute,
                                                                   strict=True)]
        values = values[rows]
    return utc.tz_convert("UTC"), pd.DataFrame(values, columns=columns)


def load_profiles(cfg, day: dt.date, data_dir: str | Path | None = None,
                  pv_source: str = "auto") -> Profiles:
    """Realization profiles of the site's loads and PV plants for one local day.

    Parameters
    ----------
    cfg : SiteConfig
    day : datetime.date
        Local day of the site (SimBench covers 2016).
    data_dir : path, optional
        The data folder (default :func:`evdispatch.paths.data_dir`).
    pv_source : {"auto", "payerne", "simbench"}
        "payerne": measured Payerne GHI and temperature through the pvlib chain (June 2016
        only); "simbench": SimBench PV profiles (``history: simbench:PVk`` of the plant, else
        PV1, PV2, ... in config order) times ``kwp``; "auto": Payerne when it covers the day.

    Returns
    -------
    Profiles
        15-min samples of the local day (UTC index; 92 / 100 on DST days), loads
        ``p = p_pu * p_peak_kw``, ``q = q_pu * q_peak_kvar / max|q_pu|`` if ``q_peak_kvar``
        is given else ``q_pu * p_peak_kw``.
    """
    from evdispatch.paths import data_dir as _data_dir

    root = Path(data_dir) if data_dir is not None else _data_dir()
    tz = cfg.tz
    res = cfg.resources
    profiles = {}
    for ld in res.loads:
        hist = ld.history or ""
        if not hist.startswith("simbench:"):
            raise DataError(f"load {ld.id}: history {hist!r} is not 'simbench:<profile>'")
        profiles[ld.id] = hist.split(":", 1)[1]
    cols = sorted({f"{p}_{k}" for p in profiles.values() for k in ("pload", "qload")})
    times, table = _simbench_day(root / _SIMBENCH_LOAD, cols, day, tz) if cols else \
        (_local_quarter_hours(day, tz).tz_convert("UTC"), pd.DataFrame())
    p_load, q_load = {}, {}
    for ld in res.loads:
        name = profiles[ld.id]
        p_pu = table[f"{name}_pload"].to_numpy()
        q_pu = table[f"{name}_qload"].to_numpy()
        p_load[ld.id] = p_pu * float(ld.p_peak_kw)
        if ld.q_peak_kvar is not None:
            peak = float(np.max(np.abs(q_pu))) or 1.0
            q_load[ld.id] = q_pu / peak * float(ld.q_peak_kvar)
        else:
            q_load[ld.id] = q_pu * float(ld.p_peak_kw)
    p_pv = _pv_profiles(cfg, day, times, root, pv_source)
    return Profiles(times, p_load, q_load, p_pv)


def _pv_profiles(cfg, day, times, root: Path, source: str) -> dict[str, np.ndarray]:
    plants = list(cfg.resources.pv)
    if not plants:
        return {}
    if source not in ("auto", "payerne", "simbench"):
        raise ValueError(f"pv_source must be auto, payerne or simbench, got {source!r}")
    if source in ("auto", "payerne"):
        try:
            from evdispatch.controller.forecast import pv as pvmod

            weather = pvmod.read_payerne(root)
            site = cfg.site
            got = pvmod.realized_pv_kw(weather, times, 900.0,
                                       [pvmod.PvPlant.from_config(p) for p in plants],
                                       site.latitude, site.longitude, site.altitude_m)
        except (ImportError, DataError, AttributeError, TypeError, KeyError, ValueError) as exc:
            if source == "payerne":
                raise DataError(f"PV from Payerne unavailable: {exc}") from exc
            got = None
        if got is not None:
            return {k: np.asarray(v, dtype=float) for k, v in got.items()}
        if source == "payerne":
            raise DataError(f"the Payerne weather does not cover {day}")
    names = []
    for k, p in enumerate(plants):
        hist = getattr(p, "history", None) or ""
        names.append(hist.split(":", 1)[1] if hist.startswith("simbench:") else f"PV{k % 8 + 1}")
    _, table = _simbench_day(root / _SIMBENCH_PV, sorted(set(names)), day, cfg.tz)
    return {p.id: np.clip(table[n].to_numpy(), 0.0, None) * float(p.kwp)
            for p, n in zip(plants, names, strict=True)}






def profile_day(day: dt.date) -> dt.date:
    """The day of the 2016 data sets standing in for ``day``: same date, same weekday."""
    if day.year == 2016:
        return day
    cand = dt.date(2016, day.month, day.day)  # 2016 is a leap year: every date exists
    shift = (day.weekday() - cand.weekday() + 3) % 7 - 3  # in [-3, 3]
    out = cand + dt.timedelta(days=shift)
    if out.year != 2016:
        out += dt.timedelta(days=7 if out.year < 2016 else -7)
    return out


#: Source folder of the forecast code whose results are cached.
_FORECAST_DIR = Path(__file__).resolve().parents[1] / "forecast"

#: The data files a day's profiles are computed from (relative to the data folder): the
#: SimBench profiles and the Payerne weather read by the PV chain.
_PROFILE_SOURCES = (_SIMBENCH_LOAD, _SIMBENCH_PV,
                    Path("bsrn-payerne-2016-06") / "payerne_2016-06_1min.csv.gz")


def profiles_key(cfg: SiteConfig, day: dt.date, root: Path) -> str:
    """Day-cache key of the profiles of ``day`` from the data folder ``root``: the site's
    ``site``/loads/PV sections, the source files' stamps, the code and library versions."""
    from evdispatch.sim_devices import plant

    return day_cache.fingerprint({
        "what": "day_profiles", "day": day.isoformat(), "source_day": profile_day(day),
        "site": cfg.site.model_dump(mode="json"),
        "loads": [x.model_dump(mode="json") for x in cfg.resources.loads],
        "pv": [x.model_dump(mode="json") for x in cfg.resources.pv],
        "files": [day_cache.file_stamp(root / rel) for rel in _PROFILE_SOURCES],
        "code": day_cache.code_stamp([plant.__file__, __file__, _FORECAST_DIR / "pv.py"]),
        "versions": day_cache.versions("evdispatch", "numpy", "pandas", "pvlib"),
    })


def day_profiles(cfg: SiteConfig, day: dt.date, data_dir: Path | None = None, *,
                 cache: bool = True) -> Profiles | None:
    """Realization profiles of ``day`` (2016 stand-in shifted onto ``day``) or None.

    With ``cache`` the result is read from, or else stored in, the day cache
    (:mod:`evdispatch.controller.hil.day_cache`): the same arrays without reading the data sets
    or running pvlib again.
    """
    from evdispatch.paths import data_dir as _data_dir

    root = Path(data_dir) if data_dir is not None else _data_dir()
    key = profiles_key(cfg, day, root) if cache else None
    if key is not None:
        hit = day_cache.read_profiles(key)
        if hit is not None:
            log.info("load/PV profiles of %s from the cache", day)
            return hit
    src = profile_day(day)
    try:
        pr = load_profiles(cfg, src, data_dir=root)
    except (DataError, OSError) as exc:
        log.warning("no load/PV profiles for %s (%s): those resources run at 0 kW", day, exc)
        return None
    if src != day:
        pr = pr.shifted((day - src).days)
    if key is not None:
        day_cache.write_profiles(key, pr)
    return pr


def sessions_key(cfg: SiteConfig, day: dt.date, seed: int) -> str:
    """Day-cache key of the EV sessions of ``day`` and ``seed``: the stations, the fitted
    model files' stamps, the code and library versions."""
    return day_cache.fingerprint({
        "what": "ev_sessions", "day": day.isoformat(), "seed": int(seed),
        "timezone": cfg.site.timezone,
        "evcs": [x.model_dump(mode="json") for x in cfg.resources.evcs],
        "models": [day_cache.file_stamp(p) for p in sorted(cfg.models_dir.glob("ev-*.json"))],
        "code": day_cache.code_stamp([*_FORECAST_DIR.glob("ev*.py"), __file__]),
        "versions": day_cache.versions("evdispatch", "numpy", "pandas", "scikit-learn"),
    })


def ev_sessions(cfg: SiteConfig, day: dt.date, seed: int = 0, *,
                cache: bool = True) -> dict[str, list[dict]]:
    """One sampled day of EV sessions per station from the fitted models ({} if none).

    Each session is a dict of the values a charger simulator takes (``arrival``,
    ``departure`` as aware ISO times, ``e_kwh``, ``soc_arrival``, ``soc_target``,
    ``p_max_kw``, ``plug_id``). With ``cache`` a complete sample is read from, or else stored
    in, the day cache.
    """
    key = sessions_key(cfg, day, seed) if cache else None
    if key is not None:
        hit = day_cache.read_sessions(key)
        if hit is not None:
            log.info("EV sessions of %s (seed %d) from the cache", day, seed)
            return hit
    try:
        from evdispatch.controller.forecast.ev import load_ev_models

        models = load_ev_models(cfg.models_dir)
    except Exception as exc:  # models missing or unreadable: chargers stay idle
        log.warning("no EV models (%s): no EV arrivals", exc)
        return {}
    rng = np.random.default_rng(seed)
    out, complete = {}, True
    for st in cfg.resources.evcs:
        model = models.get(st.id)
        if model is None:
            log.warning("no EV model for %s: no EV arrivals", st.id)
            continue
        try:
            out[st.id] = [SimSession.from_any(s).to_dict() for s in model.sample_days(day, 1, st, cfg.tz,
                                                                      rng)[0]]
        except Exception as exc:
            complete = False
            log.warning("cannot sample EV sessions of %s: %s", st.id, exc)
    if key is not None and complete:
        day_cache.write_sessions(key, out)
    return out


def load_realizations(cfg: SiteConfig, day: dt.date, seed: int = 0,
                      data_dir: Path | None = None, *, cache: bool = True
                      ) -> tuple[Profiles | None, dict[str, list[dict]]]:
    """The day's load/PV profiles and EV sessions (:func:`day_profiles`, :func:`ev_sessions`).

    Blocking (reads files, may run pvlib): call it in a worker thread from a running loop.
    """
    return (day_profiles(cfg, day, data_dir=data_dir, cache=cache),
            ev_sessions(cfg, day, seed, cache=cache))




# --------------------------------------------------------------------------- the HIL's EV days




def replay_day(sessions: pd.DataFrame, day: dt.date) -> dt.date:
    """The held-out day of a station history replayed on ``day``.

    Among the history's days of ``day``'s day type (other than ``day`` itself), the one
    whose session count is closest to that day type's median (ties: the latest), so the
    replay is a typical day of its kind rather than an extreme one.
    """
    counts = sessions.groupby("day").size()
    kind = day_type(day)
    counts = counts[[day_type(d) == kind and d != day for d in counts.index]]
    if counts.empty:
        raise DataError(f"no {kind} day in the EV history to replay on {day}")
    med = float(np.median(counts.to_numpy()))
    best = min(counts.index, key=lambda d: (abs(counts[d] - med), -d.toordinal()))
    return best


def draw_replay_days(sessions: pd.DataFrame, day: dt.date, n: int, seed: int) -> list[dt.date]:
    """``n`` distinct held-out days of ``day``'s day type (never ``day``), drawn by ``seed``.

    The candidates, sorted by session count (ties by date), are cut into ``n`` runs of about
    equal length and one day is drawn from each, so the draw spans quiet to busy days rather
    than clustering at the typical count; the result is in that order (quietest first).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    counts = sessions.groupby("day").size()
    kind = day_type(day)
    cand = sorted((d for d in counts.index if day_type(d) == kind and d != day),
                  key=lambda d: (int(counts[d]), d))
    if len(cand) < n:
        raise DataError(f"only {len(cand)} {kind} days in the EV history besides {day}; "
                        f"cannot draw {n}")
    rng = np.random.default_rng(seed)
    edges = np.linspace(0, len(cand), n + 1).round().astype(int)
    return [cand[int(rng.integers(lo, hi))] for lo, hi in zip(edges[:-1], edges[1:],
                                                               strict=True)]


def replay_sessions(sessions: pd.DataFrame, src: dt.date, day: dt.date, tz,
                    n_plugs: int | None = None) -> list[SimSession]:
    """The sessions of history day ``src`` placed on local ``day`` (same local clock time of
    arrival in the history's zone, same stay, energy, SoCs and power).

    With ``n_plugs``, a history of a larger site (a garage of many EVSEs) gives the sessions
    of its ``n_plugs`` busiest plugs that day: one station of that many plugs, at its busiest.
    """
    out = []
    midnight = pd.Timestamp(day).tz_localize(tz)
    rows = sessions[sessions["day"] == src]
    if n_plugs is not None:
        busiest = rows.groupby("plug").size().sort_values(ascending=False, kind="stable")
        rows = rows[rows["plug"].isin(list(busiest.index[:n_plugs]))]
    for r in rows.itertuples():
        at_s = round(float(r.arrival_h) * 3600.0)
        arrival = (midnight + pd.Timedelta(seconds=at_s)).to_pydatetime()
        out.append(SimSession(arrival=arrival.astimezone(dt.UTC),
                              departure=(arrival + dt.timedelta(hours=float(r.stay_h)))
                              .astimezone(dt.UTC),
                              e_kwh=float(r.e_kwh), soc_arrival=float(r.soc_arrival),
                              soc_target=float(r.soc_target), p_max_kw=float(r.p_max_kw)))
    return out


@dataclasses.dataclass
class Realization:
    """What day D brings: profiles, EV sessions per station, and where they came from."""

    profiles: object
    sessions: dict[str, list[SimSession]]
    replayed: dict[str, str]  # station -> "<history> <day>"
    models_dir: Path


def prepare(cfg, day: dt.date, out: Path, data_dir: Path, progress=print, *,
            refit: bool = True, replay: dict[str, dt.date] | None = None) -> Realization:
    """Realizations of ``day`` and EV models refitted without the replayed days.

    The EV models are refitted (seed 0, as ``evdispatch train``) on each history minus its
    replayed day, into ``out/models`` beside copies of the load and PV models, so the plan
    of ``day`` is made by models that never saw the sessions the chargers will meet.
    ``refit=False`` only picks and places the sessions. ``replay`` (station id -> history
    day) replays those days instead of :func:`replay_day`'s typical one.
    """
    profiles = day_profiles(cfg, day, data_dir=data_dir)
    if profiles is None:
        raise DataError(f"no load/PV data for {day} under {data_dir}")
    models_dir = out / "models"
    models_dir.mkdir(parents=True, exist_ok=True)
    for f in Path(cfg.models_dir).glob("*.json"):
        if not f.name.startswith("ev-"):
            shutil.copy2(f, models_dir / f.name)
    sessions, replayed, histories = {}, {}, {}
    marker = models_dir / "refitted.json"  # station -> replay the model was refitted for
    done = json.loads(marker.read_text()) if marker.exists() else {}
    for st in cfg.resources.evcs:
        if not st.history:
            continue
        label = history_label(st.history)
        key = (label, int(st.max_active_plugs))
        if key not in histories:
            histories[key] = read_history(st.history, data_dir, int(st.max_active_plugs),
                                          site_dir=cfg.resolve("."))
        hist = histories[key]
        src = (replay or {}).get(st.id) or replay_day(hist.sessions, day)
        if src == day or src not in set(hist.days):
            raise DataError(f"{st.id}: cannot replay {src} on {day} (the day itself, or not "
                            f"in the history {label})")
        # ACN is a garage of many EVSEs: the station is its busiest plugs of the day.
        garage = int(st.max_active_plugs) if "acn" in hist.source else None
        sessions[st.id] = replay_sessions(hist.sessions, src, day, cfg.tz, garage)
        replayed[st.id] = f"{label} {src}"
        progress(f"{st.id}: replaying {len(sessions[st.id])} sessions of {label} {src}")
        if not refit or (models_dir / f"ev-{st.id}.json").exists() and done.get(st.id) == replayed[st.id]:
            continue  # refitted before for this replay day
        progress(f"{st.id}: refitting its EV model without {src}")
        save_ev_models({st.id: fit_ev_model(hist.subset([d for d in hist.days if d != src]),
                                            st.id, seed=0)}, models_dir)
        done[st.id] = replayed[st.id]
        marker.write_text(json.dumps(done))
    return Realization(profiles, sessions, replayed, models_dir)
