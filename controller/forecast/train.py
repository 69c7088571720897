"""Fit every forecast model of a site and write the small parameter files (``evdispatch train``).

- EV: :func:`evdispatch.controller.forecast.ev.fit_ev_model` per station -> ``ev-<station>.json``.
- Load: :func:`evdispatch.controller.forecast.load.train_load` per configured load -> ``load-<id>.json``.
- PV: the analog ensemble from the Payerne history -> ``pv-analog.json``.

Each fit is scored; :func:`train_all` returns one summary row per model part with the
columns of :data:`SUMMARY_COLUMNS`:

- EV rows: the chosen variant per day-type group as scored by the EV tool chain.
- Load rows (per day type): variant ``lowrank+ar1``, order = rank of the factor; A, B, R, E
  and the smallest KS p-value compare 1000 generated days with the historical days on three
  daily features (energy [kWh], peak P [kW], mean Q [kvar]), paired by quantile as for EV.
- PV row: variant ``analog-ensemble``, order = number of history days; A, B, R, E compare the
  leave-one-day-out median forecast with the realized 5-min PV (our chain on measured
  weather) of the first plant; ``note`` gives the 5-95 % band coverage (LOO).
"""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from evdispatch.controller.forecast import load as _load
from evdispatch.controller.forecast import metrics
from evdispatch.controller.forecast import pv as _pv
from evdispatch.errors import DataError
from evdispatch.paths import MODELS_DIR

log = logging.getLogger(__name__)

class _NullBar:
    """Stand-in for a tqdm bar when no progress is shown (tqdm starts a monitor thread even
    when disabled)."""

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, s: str = "") -> None:
        pass


SUMMARY_COLUMNS = ("kind", "id", "variant", "order", "A", "B", "R", "E", "KS p", "note")


def _quantile_pairs(obs: np.ndarray, gen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = obs.size
    pos = (np.arange(k) + 0.5) / k
    return np.sort(obs), np.quantile(gen, pos)


def _day_features(x: np.ndarray, p_scale: float, q_scale: float) -> np.ndarray:
    """Daily energy [kWh], peak P [kW], mean Q [kvar] of [P(96), Q(96)] rows in pu."""
    p = x[:, : _load.STEPS] * p_scale
    q = x[:, _load.STEPS:] * q_scale
    return np.column_stack([p.sum(axis=1) * 0.25, p.max(axis=1), q.mean(axis=1)])


def score_load_model(model: _load.LoadModel, days: pd.DataFrame, load_cfg,
                     rng: np.random.Generator, n_gen: int = 1000) -> list[dict]:
    """Summary rows (one per day type) of a fitted load model against its history."""
    p_scale, q_scale = _load.scales(load_cfg, model)
    rows = []
    for dtp, gm in model.types.items():
        obs = _day_features(days.loc[gm.dates].to_numpy(), p_scale, q_scale)
        gen = _day_features(gm.sample(n_gen, rng), p_scale, q_scale)
        xs, ys = zip(*(_quantile_pairs(obs[:, j], gen[:, j]) for j in range(obs.shape[1])),
                     strict=True)
        sc = metrics.error_e(list(xs), list(ys))
        ks = [metrics.ks_test(obs[:, j], gen[:, j])[1] for j in range(obs.shape[1])]
        rows.append({"kind": "load", "id": model.id, "variant": f"lowrank+ar1 {dtp}",
                     "order": gm.rank, **sc, "KS p": float(np.nanmin(ks)),
                     "note": f"{len(gm.dates)} days, rho P/Q {gm.rho[0]:.2f}/{gm.rho[1]:.2f}"})
    return rows


def pv_loo_evaluation(model: _pv.AnalogModel, weather: pd.DataFrame, plant: _pv.PvPlant,
                      latitude: float, longitude: float, altitude_m: float,
                      dt_s: float = 300.0) -> dict:
    """Leave-one-day-out evaluation of the analog ensemble on its history days.

    Each history day (a UTC day) is forecast without itself; the realized PV is our chain on
    the measured slot-mean GHI and temperature. Daylight points are those where the realized
    or the 95 % PV exceeds 0.1 % of the plant's kWp.

    Returns
    -------
    dict
        ``coverage`` (share of daylight 5-min points inside the 5-95 % band), ``n_points``,
        ``per_day`` (date -> coverage), ``realized``, ``median`` (concatenated daylight
        arrays [kW]).
    """
    src = _pv.AnalogEnsembleSource(model)
    inside = 0
    total = 0
    per_day = {}
    real_all, med_all = [], []
    for day in model.days:
        times = pd.date_range(pd.Timestamp(day).tz_localize("UTC"), periods=int(86400 / dt_s),
                              freq=pd.Timedelta(seconds=dt_s))
        real = _pv.realized_pv_kw(weather, times, dt_s, [plant], latitude, longitude, altitude_m)
        if real is None:
            continue
        f = _pv.forecast_pv(times, dt_s, [plant], latitude, longitude, altitude_m, src, 1)
        lo, hi = f.band_kw[plant.id]
        r = real[plant.id]
        light = (r > 1e-3 * plant.kwp) | (hi > 1e-3 * plant.kwp)
        ok = (r >= lo - 1e-9) & (r <= hi + 1e-9)
        inside += int(ok[light].sum())
        total += int(light.sum())
        per_day[day] = float(ok[light].mean()) if light.any() else float("nan")
        real_all.append(r[light])
        med_all.append(f.p_kw[plant.id][0][light])
    if total == 0:
        raise DataError("PV evaluation: no history day with measurements")
    return {"coverage": inside / total, "n_points": total, "per_day": per_day,
            "realized": np.concatenate(real_all), "median": np.concatenate(med_all)}


def _fit_loads(cfg, data_dir: Path, models_dir: Path, seed: int) -> list[dict]:
    """Fit, write and score every load model with a history (one task of :func:`train_all`)."""
    rng = np.random.default_rng(seed)
    rows = []
    for ld in cfg.resources.loads:
        if not ld.history:
            continue
        t0 = time.perf_counter()
        days, dropped = _load.read_simbench_profile(
            data_dir / _load.SIMBENCH_FILE, _load.parse_history(ld.history))
        model = _load.fit_load_model(ld.id, ld.history, days, dropped)
        _load.save_load_model(model, models_dir)
        dt = time.perf_counter() - t0
        rows += [r | {"seconds": dt} for r in score_load_model(model, days, ld, rng)]
        if dropped:
            log.warning("load %s: %d incomplete history day(s) dropped", ld.id, dropped)
    return rows


def _fit_pv(cfg, data_dir: Path, models_dir: Path, seed: int) -> list[dict]:
    """Fit, write and evaluate the PV analog ensemble (one task of :func:`train_all`)."""
    t0 = time.perf_counter()
    weather = _pv.read_payerne(data_dir)
    model = _pv.fit_analog_model(weather, _pv.PAYERNE["latitude"], _pv.PAYERNE["longitude"],
                                 _pv.PAYERNE["altitude_m"], name=_pv.PAYERNE["name"])
    _pv.save_analog_model(model, models_dir)
    plant = _pv.PvPlant.from_config(cfg.resources.pv[0])
    s = cfg.site
    ev_ = pv_loo_evaluation(model, weather, plant, s.latitude, s.longitude, s.altitude_m)
    sc = metrics.error_e([ev_["realized"]], [ev_["median"]])
    return [{"kind": "pv", "id": "analog", "variant": "analog-ensemble",
             "order": len(model.days), **sc, "KS p": float("nan"),
             "note": f"5-95% band covers {100 * ev_['coverage']:.1f}% of "
                     f"{ev_['n_points']} 5-min points ({plant.id}, LOO)",
             "seconds": time.perf_counter() - t0}]


def _fit_ev(cfg, data_dir: Path, models_dir: Path, seed: int, station_id: str) -> list[dict]:
    """Fit, write and summarize the EV model of one station (one task of :func:`train_all`)."""
    from evdispatch.controller.forecast.ev import fit_ev_model, save_ev_models
    from evdispatch.controller.forecast.ev_sources import read_history

    t0 = time.perf_counter()
    st = next(st for st in cfg.resources.evcs if st.id == station_id)
    hist = read_history(st.history, data_dir, int(st.max_active_plugs), site_dir=cfg.resolve("."))
    m = fit_ev_model(hist, st.id, seed=seed)
    save_ev_models({st.id: m}, models_dir)
    dt = time.perf_counter() - t0
    tab = m.summary()
    if "chosen" in tab.columns:
        tab = tab[tab["chosen"].astype(bool)]
    c = m.meta["choice"]
    chosen = (f"stay {c['transforms'].get('stay_h', 'log')}, arrival "
              f"{c['transforms'].get('arrival_h', 'identity')}, counts {c['counts']}")
    return [{"kind": "ev", "id": st.id, "variant": f"{r['variant']} {r['day_type']}",
             "order": r["order"], "A": r["A"], "B": r["B"], "R": r["R"], "E": r["E"],
             "KS p": r["ks_p"], "note": f"KS passed {r['ks_passed']}/{r['ks_of']}; {chosen}",
             "seconds": dt} for _, r in tab.iterrows()]


def _run_task(task: tuple) -> list[dict]:
    """Run one ``(function, *args)`` task of :func:`train_all` with single-threaded BLAS (the
    tasks already share the cores between them)."""
    from threadpoolctl import threadpool_limits

    fn, *args = task
    with threadpool_limits(limits=1):
        return fn(*args)


def train_all(cfg, data_dir=None, models_dir=MODELS_DIR, progress=True, seed: int = 0,
              workers: int | None = None) -> list[dict]:
    """Fit every model of the site from the data folder and write them to ``models_dir``.

    The loads, the PV ensemble and each EV station are independent tasks; with more than
    one worker they run in worker processes (``forkserver``, so that no thread state of the
    caller is forked). Every task has its own seeded random stream, so the written models
    and the rows do not depend on ``workers``.

    Parameters
    ----------
    cfg : SiteConfig
    data_dir : path, optional
        Data folder (default :func:`evdispatch.paths.data_dir`).
    models_dir : path
        Output folder of the JSON model files.
    progress : bool
        Show a tqdm progress bar (stderr).
    seed : int
        Seed of every random step.
    workers : int, optional
        Worker processes (default: the number of cores, at most 2; 1 = in this process).

    Returns
    -------
    list of dict
        Summary rows with the keys :data:`SUMMARY_COLUMNS` plus ``seconds`` (of the task:
        all loads together, PV, one EV station); loads first, then PV, then EV stations
        in the order of the site file.
    """
    import os

    from tqdm import tqdm

    from evdispatch.paths import data_dir as _default_data_dir

    data_dir = Path(data_dir) if data_dir is not None else _default_data_dir()
    if not data_dir.is_dir():
        raise DataError(f"data folder not found: {data_dir} (set EVDISPATCH_DATA or --data)")
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    common = (cfg, data_dir, models_dir, seed)
    tasks: dict[str, tuple] = {}
    if any(ld.history for ld in cfg.resources.loads):
        tasks["loads"] = (_fit_loads, *common)
    if cfg.resources.pv:
        tasks["pv"] = (_fit_pv, *common)
    for st in cfg.resources.evcs:
        if st.history:
            tasks[f"ev {st.id}"] = (_fit_ev, *common, st.id)
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    workers = max(1, min(int(workers), len(tasks)))
    results: dict[str, list[dict]] = {}
    bar_cm = (tqdm(total=len(tasks), desc="train", unit="model") if progress
              else contextlib.nullcontext(_NullBar()))
    with bar_cm as bar:
        if workers == 1:
            for name, task in tasks.items():
                bar.set_postfix_str(name)
                results[name] = _run_task(task)
                bar.update()
        else:
            import concurrent.futures as cf
            import multiprocessing as mp

            # the longest tasks first (PV evaluation, then the EV stations) for a short makespan
            order = sorted(tasks, key=lambda k: (k != "pv", not k.startswith("ev"), k))
            with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("forkserver")) as ex:
                futs = {ex.submit(_run_task, tasks[name]): name for name in order}
                bar.set_postfix_str(", ".join(order[:workers]))
                try:
                    for fut in cf.as_completed(futs):
                        results[futs[fut]] = fut.result()
                        bar.set_postfix_str(f"{futs[fut]} done")
                        bar.update()
                except BaseException:
                    ex.shutdown(wait=True, cancel_futures=True)
                    raise
    return [r for name in tasks for r in results[name]]


def format_summary(rows: list[dict]) -> str:
    """Plain-text table of :func:`train_all` rows."""
    if not rows:
        return "(no model fitted)"
    df = pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))

    def fmt(v):
        if isinstance(v, float | np.floating):
            return "-" if not np.isfinite(v) else f"{v:.3g}" if abs(v) < 0.01 else f"{v:.2f}"
        return str(v)

    return df.map(fmt).to_string(index=False)


def models_exist(cfg, models_dir=MODELS_DIR) -> bool:
    """True when every model file the site needs is in ``models_dir``."""
    d = Path(models_dir)
    need = [_load.model_path(d, ld.id) for ld in cfg.resources.loads]
    if cfg.resources.pv:
        need.append(d / "pv-analog.json")
    need += [d / f"ev-{st.id}.json" for st in cfg.resources.evcs if st.history]
    return all(p.exists() for p in need)


__all__ = ["train_all", "format_summary", "score_load_model", "pv_loo_evaluation",
           "models_exist", "SUMMARY_COLUMNS"]
