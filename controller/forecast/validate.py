"""Held-out validation of the forecast models (``evdispatch validate-forecast``).

Every check fits on a random share of the history days and tests on the others, for several
split seeds, and reports the two-sample Kolmogorov-Smirnov p-value per seed (the paper's
criterion: a feature passes at 5 %).

- EV, per station and feature (:data:`EV_CHECKED`): arrival time of day, departure (arrival
  plus stay, hours since the local midnight of the arrival day), stay, energy demand and
  sessions per day. The generated sample has the size and the day-type mix of the test set
  (a larger generated sample would make the test stricter than the data can support). Beside
  each, the KS p-value of the raw training sessions against the raw test sessions: the floor
  of what any model can reach on that split (sessions of a day are not independent, so
  single-split p-values of the data themselves scatter).
- Load, per load: KS of the daily energy of generated against held-out days, and the share of
  held-out 15-min points inside the model's 5-95 % band (nominal 90 %).
- PV: the share of daylight 5-min points of held-out days inside the 5-95 % band of the
  analog ensemble fitted on the other days.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from evdispatch.controller.forecast import metrics
from evdispatch.controller.forecast.ev_data import FEATURE_INDEX, FEATURES, EvHistory
from evdispatch.errors import DataError

#: Checked EV features (session features in hours and kWh, and the daily session count).
EV_CHECKED: tuple[str, ...] = ("arrival_h", "departure_h", "stay_h", "e_need_kwh",
                               "sessions_per_day")
#: Significance level of the KS test.
ALPHA = 0.05


def split_days(days: Sequence, holdout: float, seed: int) -> tuple[list, list]:
    """Random split of ``days`` into (train, test), ``round(holdout * n)`` test days.

    Raises
    ------
    DataError
        ``holdout`` outside (0, 1) or a split with an empty side.
    """
    if not 0.0 < holdout < 1.0:
        raise DataError(f"holdout must be in (0, 1), got {holdout}")
    days = list(days)
    n_test = int(round(holdout * len(days)))
    if n_test < 1 or n_test >= len(days):
        raise DataError(f"holdout {holdout} of {len(days)} days leaves an empty split")
    perm = np.random.default_rng(seed).permutation(len(days))
    test = [days[i] for i in sorted(perm[:n_test])]
    train = [days[i] for i in sorted(perm[n_test:])]
    return train, test


def session_columns(x: np.ndarray) -> dict[str, np.ndarray]:
    """Checked per-session quantities of feature rows (n, len(FEATURES))."""
    ix = FEATURE_INDEX
    a, s = x[:, ix["arrival_h"]], x[:, ix["stay_h"]]
    e = (x[:, ix["soc_target"]] - x[:, ix["soc_arrival"]]) * x[:, ix["e_kwh"]]
    return {"arrival_h": a, "departure_h": a + s, "stay_h": s, "e_need_kwh": e}


def _ks_p(a: np.ndarray, b: np.ndarray) -> float:
    return float(metrics.ks_test(np.asarray(a, float), np.asarray(b, float))[1])


def ev_generated(model, test: EvHistory, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Generated sessions and daily counts with the size and day-type mix of ``test``.

    Returns
    -------
    (ndarray, ndarray)
        Session feature rows (as many as ``test`` has sessions) and one session count per
        test station-day.
    """
    gen = []
    for t, n in test.sessions.groupby("day_type").size().items():
        gen.append(model.groups[model.day_type_group[t]].variant.sample(int(n), rng))
    counts = []
    for t, n in test.day_counts.groupby("day_type").size().items():
        vals, probs = model.count_distribution(t)
        counts.append(rng.choice(vals, size=int(n), p=probs))
    x = np.vstack(gen) if gen else np.empty((0, len(FEATURES)))
    return x, np.concatenate(counts) if counts else np.empty(0)


def ev_split_pvalues(model, train: EvHistory, test: EvHistory, rng: np.random.Generator
                     ) -> tuple[dict[str, float], dict[str, float]]:
    """KS p-values of one split: (model against test, raw train against raw test)."""
    if test.sessions.empty:
        raise DataError(f"{test.source}: no held-out session")
    obs = session_columns(test.sessions[list(FEATURES)].to_numpy(float))
    raw = session_columns(train.sessions[list(FEATURES)].to_numpy(float))
    x_gen, c_gen = ev_generated(model, test, rng)
    gen = session_columns(x_gen)
    p_model = {f: _ks_p(obs[f], gen[f]) for f in obs}
    p_floor = {f: _ks_p(obs[f], raw[f]) for f in obs}
    c_obs = test.day_counts["n_sessions"].to_numpy(float)
    p_model["sessions_per_day"] = _ks_p(c_obs, c_gen)
    p_floor["sessions_per_day"] = _ks_p(c_obs, train.day_counts["n_sessions"].to_numpy(float))
    return p_model, p_floor


def _ev_split(hist: EvHistory, fit: Callable[[EvHistory], object], holdout: float, seed: int
              ) -> tuple[dict[str, float], dict[str, float]]:
    """Model and data-floor p-values of one split seed (one task of :func:`ev_holdout`)."""
    from threadpoolctl import threadpool_limits

    train_days, test_days = split_days(hist.days, holdout, seed)
    train, test = hist.subset(train_days), hist.subset(test_days)
    with threadpool_limits(limits=1):
        model = fit(train)
    return ev_split_pvalues(model, train, test, np.random.default_rng(seed))


def ev_holdout(hist: EvHistory, fit: Callable[[EvHistory], object], holdout: float = 0.2,
               seeds: Sequence[int] = (0, 1, 2, 3, 4), workers: int = 1) -> dict[str, dict]:
    """Held-out KS of an EV model fitted by ``fit(train_history)``, per checked feature.

    Parameters
    ----------
    workers : int, default 1
        Worker processes for the split seeds (``forkserver``; ``fit`` must then be picklable,
        e.g. a ``functools.partial`` of a module-level function). The result does not depend
        on it: each split has its own seeded random stream.

    Returns
    -------
    dict
        Feature of :data:`EV_CHECKED` -> ``{"p": [per seed], "passed": n,
        "data_floor_p": [per seed]}``.
    """
    seeds = list(seeds)
    workers = max(1, min(int(workers), len(seeds)))
    if workers == 1:
        splits = [_ev_split(hist, fit, holdout, seed) for seed in seeds]
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("forkserver")) as ex:
            splits = list(ex.map(_ev_split, [hist] * len(seeds), [fit] * len(seeds),
                                 [holdout] * len(seeds), seeds))
    out = {f: {"p": [], "passed": 0, "data_floor_p": []} for f in EV_CHECKED}
    for p_model, p_floor in splits:
        for f in EV_CHECKED:
            out[f]["p"].append(p_model[f])
            out[f]["data_floor_p"].append(p_floor[f])
    for f in EV_CHECKED:
        out[f]["passed"] = int(sum(p >= ALPHA for p in out[f]["p"]))
    return out


def load_holdout(load_cfg, data_dir, holdout: float = 0.2, seeds: Sequence[int] = (0, 1, 2, 3, 4),
                 n_gen: int = 1000) -> dict[str, dict]:
    """Held-out check of one load model: daily energy KS and 5-95 % band coverage.

    Returns
    -------
    dict
        ``daily_energy`` -> ``{"p": [per seed], "passed": n, "data_floor_p": [per seed]}``
        (test-sized generated days of the test days' types) and ``band_coverage`` ->
        ``{"coverage": [per seed], "nominal": 0.9}`` (share of held-out 15-min P values
        inside the 5-95 % band of ``n_gen`` generated days of the same type).
    """
    from pathlib import Path

    from evdispatch.controller.forecast import load as _load

    days, dropped = _load.read_simbench_profile(Path(data_dir) / _load.SIMBENCH_FILE,
                                                _load.parse_history(load_cfg.history))
    energy = {"p": [], "passed": 0, "data_floor_p": []}
    cover = {"coverage": [], "nominal": 0.9}
    steps = _load.STEPS
    for seed in seeds:
        rng = np.random.default_rng(seed)
        train, test = split_days(list(days.index), holdout, seed)
        model = _load.fit_load_model(load_cfg.id, load_cfg.history, days, dropped, exclude=test)
        p_scale, _ = _load.scales(load_cfg, model)
        x_test = days.loc[test].to_numpy(float)[:, :steps] * p_scale
        x_train = days.loc[train].to_numpy(float)[:, :steps] * p_scale
        types = np.array([_load.day_type(d) for d in test])
        gen_e, inside, total = [], 0, 0
        for t in sorted(set(types)):
            sel = types == t
            gen = model.types[t].sample(n_gen, rng)[:, :steps] * p_scale
            gen_e.append(gen[: int(sel.sum())].sum(axis=1) * 0.25)
            lo, hi = np.quantile(gen, [0.05, 0.95], axis=0)
            obs = x_test[sel]
            inside += int(((obs >= lo) & (obs <= hi)).sum())
            total += obs.size
        e_test = x_test.sum(axis=1) * 0.25
        energy["p"].append(_ks_p(e_test, np.concatenate(gen_e)))
        energy["data_floor_p"].append(_ks_p(e_test, x_train.sum(axis=1) * 0.25))
        cover["coverage"].append(inside / total)
    energy["passed"] = int(sum(p >= ALPHA for p in energy["p"]))
    return {"daily_energy": energy, "band_coverage": cover}


def pv_holdout(cfg, data_dir, holdout: float = 0.2, seeds: Sequence[int] = (0, 1, 2, 3, 4)
               ) -> dict[str, dict]:
    """Held-out 5-95 % band coverage of the PV analog ensemble (first plant of the site).

    Returns
    -------
    dict
        ``band_coverage`` -> ``{"coverage": [per seed], "nominal": 0.9, "n_points": [..]}``.
    """
    import pandas as pd

    from evdispatch.controller.forecast import pv as _pv

    weather = _pv.read_payerne(data_dir)
    plant = _pv.PvPlant.from_config(cfg.resources.pv[0])
    s = cfg.site
    loc = (_pv.PAYERNE["latitude"], _pv.PAYERNE["longitude"], _pv.PAYERNE["altitude_m"])
    all_days = sorted(set(weather.index.date))
    out = {"coverage": [], "nominal": 0.9, "n_points": []}
    for seed in seeds:
        train, test = split_days(all_days, holdout, seed)
        w_train = weather[np.isin(weather.index.date, train)]
        model = _pv.fit_analog_model(w_train, *loc, name=_pv.PAYERNE["name"])
        src = _pv.AnalogEnsembleSource(model)
        inside = total = 0
        for day in test:
            times = pd.date_range(pd.Timestamp(day).tz_localize("UTC"), periods=288, freq="5min")
            real = _pv.realized_pv_kw(weather, times, 300.0, [plant], s.latitude, s.longitude,
                                      s.altitude_m)
            if real is None:
                continue
            f = _pv.forecast_pv(times, 300.0, [plant], s.latitude, s.longitude, s.altitude_m,
                                src, 1)
            lo, hi = f.band_kw[plant.id]
            r = real[plant.id]
            light = (r > 1e-3 * plant.kwp) | (hi > 1e-3 * plant.kwp)
            ok = (r >= lo - 1e-9) & (r <= hi + 1e-9)
            inside += int(ok[light].sum())
            total += int(light.sum())
        out["coverage"].append(inside / total if total else None)
        out["n_points"].append(total)
    return {"band_coverage": out}


def validate_site(cfg, data_dir, station: str | None = None, holdout: float = 0.2,
                  seeds: Sequence[int] = (0, 1, 2, 3, 4), loads: bool = True,
                  pv: bool = True, workers: int = 1) -> dict:
    """Every held-out check of a site: ``{"ev": {station: {feature: ...}}, "load": {...},
    "pv": {...}}`` (see :func:`ev_holdout`, :func:`load_holdout`, :func:`pv_holdout`);
    ``workers`` processes share the EV split seeds."""
    from functools import partial

    from evdispatch.controller.forecast.ev import fit_ev_model
    from evdispatch.controller.forecast.ev_sources import read_history

    report: dict = {"holdout": holdout, "seeds": list(seeds), "alpha": ALPHA,
                    "ev": {}, "load": {}, "pv": {}}
    for st in cfg.resources.evcs:
        if not st.history or (station is not None and st.id != station):
            continue
        hist = read_history(st.history, data_dir, int(st.max_active_plugs),
                            site_dir=cfg.resolve("."))
        report["ev"][st.id] = ev_holdout(
            hist, partial(fit_ev_model, station_id=st.id, seed=0), holdout, seeds, workers)
    if loads and station is None:
        for ld in cfg.resources.loads:
            if ld.history:
                report["load"][ld.id] = load_holdout(ld, data_dir, holdout, seeds)
    if pv and station is None and cfg.resources.pv:
        report["pv"] = pv_holdout(cfg, data_dir, holdout, seeds)
    return report


def _fmt_p(values) -> str:
    return " ".join("-" if v is None else f"{v:.3f}" for v in values)


def format_report(report: dict, markdown: bool = False) -> str:
    """The report as plain text (or markdown tables)."""
    n = len(report["seeds"])
    lines = []
    bar = "|" if markdown else " "
    lines.append(f"held-out validation: {report['holdout']:.0%} of days, seeds "
                 f"{','.join(map(str, report['seeds']))}, KS at {report['alpha']:.0%}")
    for sid, feats in report["ev"].items():
        lines += ["", f"EV {sid}"]
        if markdown:
            lines += ["", "| feature | passed | KS p per seed | data floor p per seed |",
                      "|---|---|---|---|"]
        for f, v in feats.items():
            row = [f, f"{v['passed']}/{n}", _fmt_p(v["p"]), _fmt_p(v["data_floor_p"])]
            lines.append(f"| {' | '.join(row)} |" if markdown else
                         f"  {row[0]:17s} {row[1]:>4s}  p: {row[2]}  data floor: {row[3]}")
    for lid, res in report["load"].items():
        e, c = res["daily_energy"], res["band_coverage"]
        lines += ["", f"load {lid}"]
        lines.append(f"{bar} daily energy KS {e['passed']}/{n}: p {_fmt_p(e['p'])}, data floor "
                     f"{_fmt_p(e['data_floor_p'])}")
        lines.append(f"{bar} 5-95 % band coverage (nominal 90 %): {_fmt_p(c['coverage'])}")
    if report["pv"]:
        c = report["pv"]["band_coverage"]
        lines += ["", "PV analog ensemble",
                  f"{bar} 5-95 % band coverage (nominal 90 %): {_fmt_p(c['coverage'])}"]
    return "\n".join(lines)
