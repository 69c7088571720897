"""Short-term forecast of the uncontrollable injections: residual blend vs plain persistence.

The ELL's uncontrollable net injection (loads - PV, summed over its buses) at 5 min, with
loads from the SimBench profiles of the site's loads and PV from the Payerne June 2016
irradiance through the pvlib chain. The day-ahead median is what the planner would have
had: the day-type mean of the load model fitted WITHOUT the held-out days, and the median
PV forecast of the analog ensemble built WITHOUT them. Every 5 min from 05:00 to 21:00
local, each method forecasts 5, 15, 30 and 60 min ahead:

- ``persistence``: the value measured now;
- ``day-ahead``: the median of the day-ahead scenarios;
- ``blend``: :func:`evdispatch.controller.realtime.shortterm.blend` (persistence of the
  residual against the day-ahead median, decaying with ``tau``).

``tau`` is chosen on the training days (1-15 June), the errors are reported on the held-out
days (16-30 June). Run: ``python -m benchmarks.shortterm [--markdown]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path

import numpy as np
import pandas as pd

from evdispatch.controller.config import load_config
from evdispatch.controller.forecast import load as loadmod
from evdispatch.controller.forecast import pv as pvmod
from evdispatch.controller.realtime.shortterm import blend
from evdispatch.paths import CONFIG_DIR, data_dir

TRAIN = [dt.date(2016, 6, d) for d in range(1, 16)]
HELD_OUT = [dt.date(2016, 6, d) for d in range(16, 31)]
LEADS_MIN = (5, 15, 30, 60)
TAUS_S = (900.0, 1800.0, 3600.0, 7200.0, 14400.0)
DT_S = 300.0


class DaySeries:
    """Truth and day-ahead median of the site's uncontrollable net injection [kW], 5 min."""

    def __init__(self, cfg, root: Path, exclude: list[dt.date]):
        self.cfg = cfg
        self.tz = cfg.tz
        self.plants = [pvmod.PvPlant.from_config(p) for p in cfg.resources.pv]
        self.weather = pvmod.read_payerne(root)
        full = pvmod.fit_payerne(root)
        keep = [d not in set(exclude) for d in full.days]
        self.pv_model = pvmod.AnalogModel(full.station, [d for d, k in zip(full.days, keep,
                                                                          strict=True) if k],
                                          full.k[keep], full.temp_air_c[keep],
                                          window_slots=full.window_slots)
        self.loads = []
        for ld in cfg.resources.loads:
            profile = loadmod.parse_history(ld.history)
            days, dropped = loadmod.read_simbench_profile(root / loadmod.SIMBENCH_FILE, profile)
            model = loadmod.fit_load_model(ld.id, ld.history, days, dropped, exclude=exclude)
            self.loads.append((ld, days, model))

    def day(self, day: dt.date) -> tuple[pd.DatetimeIndex, np.ndarray, np.ndarray]:
        """Slot starts, truth and day-ahead median of the net injection [kW]."""
        times = loadmod.local_day_times(day, self.tz, DT_S)
        truth = np.zeros(len(times))
        base = np.zeros(len(times))
        for ld, days, model in self.loads:
            p_scale, _ = loadmod.scales(ld, model)
            truth += loadmod.to_slots(days.loc[day].to_numpy()[:loadmod.STEPS], times, self.tz,
                                      DT_S) * p_scale
            base += loadmod.to_slots(model.type_model(day).mean[:loadmod.STEPS], times,
                                     self.tz, DT_S) * p_scale
        site = self.cfg.site
        real = pvmod.realized_pv_kw(self.weather, times, DT_S, self.plants, site.latitude,
                                    site.longitude, site.altitude_m)
        fc = pvmod.forecast_pv(times, DT_S, self.plants, site.latitude, site.longitude,
                               site.altitude_m, pvmod.AnalogEnsembleSource(self.pv_model), n=1)
        for pl in self.plants:
            truth -= real[pl.id]
            base -= fc.p_kw[pl.id][0]
        return times, truth, base


def errors(times, truth, base, tau_s: float, tz) -> dict[str, np.ndarray]:
    """Absolute errors per method and lead, issue times 05:00-21:00 local.

    Returns
    -------
    dict of str to ndarray (n_leads, n_issues) [kW]
    """
    local = pd.DatetimeIndex(times).tz_convert(tz)
    hours = local.hour + local.minute / 60.0
    steps = [int(m * 60 / DT_S) for m in LEADS_MIN]
    issue = np.flatnonzero((hours >= 5) & (hours < 21) & (np.arange(len(times)) + max(steps)
                                                          < len(times)))
    out = {"persistence": [], "day-ahead": [], "blend": []}
    for s in steps:
        fut = truth[issue + s]
        out["persistence"].append(np.abs(truth[issue] - fut))
        out["day-ahead"].append(np.abs(base[issue + s] - fut))
        b = blend(truth[issue], base[issue], base[issue + s][None, :], [s * DT_S], tau_s)[0]
        out["blend"].append(np.abs(b - fut))
    return {k: np.array(v) for k, v in out.items()}


def mae_table(series: DaySeries, days, tau_s: float) -> dict[str, np.ndarray]:
    """MAE [kW] per method and lead over ``days``."""
    acc: dict[str, list] = {}
    for day in days:
        times, truth, base = series.day(day)
        for k, v in errors(times, truth, base, tau_s, series.tz).items():
            acc.setdefault(k, []).append(v)
    return {k: np.concatenate(v, axis=1).mean(axis=1) for k, v in acc.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    cfg = load_config(CONFIG_DIR / "ell.yaml")
    series = DaySeries(cfg, data_dir(), exclude=HELD_OUT)
    train = {tau: mae_table(series, TRAIN, tau)["blend"].mean() for tau in TAUS_S}
    tau = min(train, key=train.get)
    test = mae_table(series, HELD_OUT, tau)
    heads = [f"{m} min" for m in LEADS_MIN]
    print(f"tau chosen on the training days 1-15 June: {tau:g} s "
          f"(train mean MAE by tau: {', '.join(f'{k:g}: {v:.2f}' for k, v in train.items())})")
    print("held-out days 16-30 June, MAE of the uncontrollable net injection [kW]:")
    if args.markdown:
        print("| method | " + " | ".join(heads) + " |")
        print("|---|" + "---:|" * len(heads))
        for k, v in test.items():
            print(f"| {k} | " + " | ".join(f"{x:.2f}" for x in v) + " |")
        print("| blend / persistence | " + " | ".join(
            f"{b / p:.2f}" for b, p in zip(test["blend"], test["persistence"], strict=True))
            + " |")
    else:
        print(f"  {'method':<22}" + "".join(f"{h:>9}" for h in heads))
        for k, v in test.items():
            print(f"  {k:<22}" + "".join(f"{x:>9.2f}" for x in v))
        print(f"  {'blend / persistence':<22}" + "".join(
            f"{b / p:>9.2f}" for b, p in zip(test["blend"], test["persistence"], strict=True)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
