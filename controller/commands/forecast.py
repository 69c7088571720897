"""``evdispatch forecast --config FILE --date D --out DIR``: day-ahead scenarios as CSV + PNG.

Files written to ``DIR``:

- ``weights.csv``: scenario, i_ev, i_load, i_pv, weight
- ``bus_p_kw.csv``, ``bus_q_kvar.csv``: one row per (scenario, slot), one column per bus
  (uncontrollable injections, load convention)
- ``load_scenarios.csv``: time, load, s0..s{N-1}, mean, q05, q95 [kW] (+ realized)
- ``pv_scenarios.csv``: time, plant, one column per quantile level, band_q05, band_q95 [kW]
  (+ realized when the data folder has the day's weather)
- ``ev_sessions.csv``: ev_scenario, weight, station, plug, arrival, departure (UTC), e_kwh,
  soc_arrival, soc_target, p_max_kw
- ``ev.png`` (occupancy and energy per 6 h), ``pv.png`` (quantile band, scenarios,
  realization), ``load.png`` (load scenarios, mean, band, realization)
"""

from __future__ import annotations

import argparse
import datetime as _dt
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from evdispatch.controller.commands._options import date, scenario_counts, take_dash_values
from evdispatch.errors import DataError

if TYPE_CHECKING:  # the numerical stack is imported when the command runs
    import pandas as pd

log = logging.getLogger(__name__)


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "forecast",
        help="write the day-ahead scenarios of a local day (CSV and PNG)",
        description="Build the combined EV x load x PV scenario set of a local day of the site "
        "from the fitted models and write it as CSV files with PNG plots.",
    )
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument("--date", required=True, type=date, help="local day YYYY-MM-DD")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--scenarios", default=None,
                        help="N_EVxN_LOADxN_PV, e.g. 5x5x3 (default: the config's dayahead)")
    parser.add_argument("--models", default=None, metavar="DIR",
                        help="fitted models folder (default: models/ beside the site YAML)")
    parser.add_argument("--data", default=None,
                        help="data folder for realizations (default: $EVDISPATCH_DATA or "
                        "../shared/data; skipped when absent)")
    parser.add_argument("--pv-csv", default=None,
                        help="provider PV forecast CSV (ghi_qXX, temp_air_qXX) instead of the "
                        "built-in analog ensemble")
    parser.add_argument("--loo", action="store_true",
                        help="refit the load models without the target day (validation; "
                        "needs the data folder)")
    parser.add_argument("--seed", type=int, default=None, help="seed (default: from the date)")
    take_dash_values(parser)
    parser.set_defaults(func=run)
    return parser


# --------------------------------------------------------------------------- realizations


def realized_load_kw(cfg, day: _dt.date, times: pd.DatetimeIndex, data_dir: Path) -> dict:
    """SimBench P of each load on ``day`` at the slots [kW]; {} when not in the history."""

    from evdispatch.controller.forecast import load as _load

    out = {}
    for ld in cfg.resources.loads:
        if not ld.history:
            continue
        try:
            days, _ = _load.read_simbench_profile(data_dir / _load.SIMBENCH_FILE,
                                                  _load.parse_history(ld.history))
        except DataError as exc:
            log.info("no load realization for %s: %s", ld.id, exc)
            continue
        if day not in days.index:
            continue
        x = days.loc[day].to_numpy()[: _load.STEPS]
        out[ld.id] = _load.to_slots(x, times, cfg.tz, float(cfg.dayahead.dt_s)) * ld.p_peak_kw
    return out


def realized_pv(cfg, times: pd.DatetimeIndex, data_dir: Path) -> dict:
    """PV per plant from the Payerne measurements through our chain; {} when not covered."""

    from evdispatch.controller.forecast import pv as _pv

    try:
        weather = _pv.read_payerne(data_dir)
    except DataError:
        return {}
    plants = [_pv.PvPlant.from_config(p) for p in cfg.resources.pv]
    s = cfg.site
    r = _pv.realized_pv_kw(weather, times, float(cfg.dayahead.dt_s), plants, s.latitude,
                           s.longitude, s.altitude_m)
    return r or {}


# --------------------------------------------------------------------------- writers


def write_csvs(sset, out: Path, real_load: dict, real_pv: dict) -> list[Path]:
    import numpy as np
    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    t = sset.times.strftime("%Y-%m-%dT%H:%M:%SZ")
    paths = []
    w = pd.DataFrame({"scenario": np.arange(sset.n_scenarios), "i_ev": sset.members[:, 0],
                      "i_load": sset.members[:, 1], "i_pv": sset.members[:, 2],
                      "weight": sset.weights})
    paths.append(out / "weights.csv")
    w.to_csv(paths[-1], index=False)
    S, T, _ = sset.p_kw.shape
    for name, arr in (("bus_p_kw.csv", sset.p_kw), ("bus_q_kvar.csv", sset.q_kvar)):
        df = pd.DataFrame(arr.reshape(S * T, -1), columns=sset.bus_ids).round(4)
        df.insert(0, "time", np.tile(t, S))
        df.insert(0, "scenario", np.repeat(np.arange(S), T))
        paths.append(out / name)
        df.to_csv(paths[-1], index=False)
    frames = []
    for lid, p in sset.p_load_kw.items():
        df = pd.DataFrame(p.T, columns=[f"s{i}" for i in range(p.shape[0])])
        df["mean"] = sset.load_mean_kw[lid]
        df["q05"], df["q95"] = sset.load_band_kw[lid]
        if lid in real_load:
            df["realized"] = real_load[lid]
        df.insert(0, "load", lid)
        df.insert(0, "time", t)
        frames.append(df)
    if frames:
        paths.append(out / "load_scenarios.csv")
        pd.concat(frames).round(4).to_csv(paths[-1], index=False)
    frames = []
    for pid, p in sset.p_pv_kw.items():
        df = pd.DataFrame(p.T, columns=[f"q{100 * lv:g}" for lv in sset.pv_levels])
        df["band_q05"], df["band_q95"] = sset.pv_band_kw[pid]
        if pid in real_pv:
            df["realized"] = real_pv[pid]
        df.insert(0, "plant", pid)
        df.insert(0, "time", t)
        frames.append(df)
    if frames:
        paths.append(out / "pv_scenarios.csv")
        pd.concat(frames).round(4).to_csv(paths[-1], index=False)
    rows = []
    seen = set()
    for s, (i_ev, _, _) in enumerate(sset.members):
        if i_ev in seen:
            continue
        seen.add(i_ev)
        for sid, sessions in sset.ev[s].items():
            for ses in sessions:
                rows.append({"ev_scenario": int(i_ev), "weight": float(sset.w_ev[i_ev]),
                             "station": sid, "plug": ses.plug_id,
                             "arrival": ses.arrival.isoformat(),
                             "departure": ses.departure.isoformat(), "e_kwh": ses.e_kwh,
                             "soc_arrival": ses.soc_arrival, "soc_target": ses.soc_target,
                             "p_max_kw": ses.p_max_kw})
    paths.append(out / "ev_sessions.csv")
    pd.DataFrame(rows, columns=["ev_scenario", "weight", "station", "plug", "arrival",
                                "departure", "e_kwh", "soc_arrival", "soc_target",
                                "p_max_kw"]).to_csv(paths[-1], index=False)
    return paths


def ev_per_6h(sset, tz) -> dict:
    """Per station and EV scenario: mean plugged EVs and energy need [kWh] per 6-h period."""
    import numpy as np
    import pandas as pd

    start = sset.times[0]
    edges = [start + pd.Timedelta(hours=6 * k) for k in range(4)] + [
        sset.times[-1] + pd.Timedelta(seconds=sset.dt_s)]
    out = {}
    n_ev = int(sset.members[:, 0].max()) + 1
    first = {int(i): s for s, i in reversed(list(enumerate(sset.members[:, 0])))}
    for i in range(n_ev):
        for sid, sessions in sset.ev[first[i]].items():
            occ = np.zeros(4)
            e = np.zeros(4)
            for ses in sessions:
                for k in range(4):
                    a, b = max(ses.arrival, edges[k]), min(ses.departure, edges[k + 1])
                    if b > a:
                        occ[k] += (b - a) / (edges[k + 1] - edges[k])
                    if edges[k] <= ses.arrival < edges[k + 1]:
                        e[k] += ses.e_need_kwh
            out.setdefault(sid, []).append((occ, e))
    return out


def write_plots(sset, out: Path, real_load: dict, real_pv: dict, tz) -> list[Path]:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    x = sset.times.tz_convert(tz).tz_localize(None)
    title = f"{sset.day}"
    # PV
    fig, ax = plt.subplots(figsize=(9, 4))
    if sset.p_pv_kw:
        tot = sum(sset.p_pv_kw.values())
        lo = sum(b[0] for b in sset.pv_band_kw.values())
        hi = sum(b[1] for b in sset.pv_band_kw.values())
        ax.fill_between(x, lo, hi, color="0.8", label="5-95 % band")
        for lv, row in zip(sset.pv_levels, tot, strict=True):
            ax.plot(x, row, color="0.4", lw=1, label=f"q{100 * lv:g}")
        if real_pv:
            ax.plot(x, sum(real_pv.values()), color="red", lw=1.2, label="realization")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_ylabel("PV (all plants) [kW]")
    ax.set_title(f"PV forecast {title}")
    fig.autofmt_xdate()
    paths.append(out / "pv.png")
    fig.savefig(paths[-1], dpi=100, bbox_inches="tight")
    plt.close(fig)
    # Load
    n = max(len(sset.p_load_kw), 1)
    fig, axes = plt.subplots(n, 1, figsize=(9, 3 * n), squeeze=False)
    for ax, (lid, p) in zip(axes[:, 0], sset.p_load_kw.items(), strict=False):
        ax.fill_between(x, *sset.load_band_kw[lid], color="0.85", label="5-95 %")
        for row in p:
            ax.plot(x, row, color="0.5", lw=0.8)
        ax.plot(x, sset.load_mean_kw[lid], color="k", lw=1.2, label="day-type mean")
        if lid in real_load:
            ax.plot(x, real_load[lid], color="red", lw=1.2, label="realization")
        ax.set_ylabel(f"{lid} [kW]")
        ax.legend(loc="upper right", fontsize=8)
    axes[0, 0].set_title(f"Load scenarios {title}")
    fig.autofmt_xdate()
    paths.append(out / "load.png")
    fig.savefig(paths[-1], dpi=100, bbox_inches="tight")
    plt.close(fig)
    # EV
    per = ev_per_6h(sset, tz)
    n = max(len(per), 1)
    fig, axes = plt.subplots(2, n, figsize=(5 * n, 6), squeeze=False)
    labels = ["00-06", "06-12", "12-18", "18-24"]
    for j, (sid, rows) in enumerate(per.items()):
        k = len(rows)
        width = 0.8 / k
        for i, (occ, e) in enumerate(rows):
            off = np.arange(4) + (i - (k - 1) / 2) * width
            axes[0, j].bar(off, occ, width, label=f"sc{i} w={sset.w_ev[i]:.2f}")
            axes[1, j].bar(off, e, width)
        axes[0, j].set_title(f"{sid}: mean EVs plugged per 6 h")
        axes[1, j].set_title(f"{sid}: energy need by arrival period [kWh]")
        for r in range(2):
            axes[r, j].set_xticks(range(4), labels)
        axes[0, j].legend(fontsize=7)
    paths.append(out / "ev.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths


def run(args) -> int:

    from evdispatch.controller.config import load_config
    from evdispatch.controller.forecast.scenarios import build_scenarios
    from evdispatch.paths import data_dir as _default_data_dir

    counts = scenario_counts(args.scenarios) if args.scenarios is not None else None
    cfg = load_config(args.config)
    n_ev, n_load, n_pv = counts or (None, None, None)
    data = Path(args.data) if args.data else _default_data_dir()
    have_data = data.is_dir()
    if args.loo and not have_data:
        raise DataError(f"--loo needs the data folder, not found: {data}")
    sset = build_scenarios(cfg, args.date, n_ev, n_load, n_pv, models_dir=Path(args.models) if args.models else cfg.models_dir,
                           rng=args.seed, forecast_source=args.pv_csv,
                           history_dir=data if args.loo else None)
    real_load = realized_load_kw(cfg, args.date, sset.times, data) if have_data else {}
    real_pv = realized_pv(cfg, sset.times, data) if have_data else {}
    out = Path(args.out)
    paths = write_csvs(sset, out, real_load, real_pv)
    paths += write_plots(sset, out, real_load, real_pv, cfg.tz)
    ne, nl, npv = sset.shape
    print(f"{args.date}: {sset.n_scenarios} scenarios ({ne} EV x {nl} load x {npv} PV), "
          f"{len(sset.times)} slots of {sset.dt_s:g} s")
    for p in paths:
        print(f"  {p}")
    return 0
