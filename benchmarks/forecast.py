"""Benchmark of the forecasting stage: `train` on the full data and one day's scenarios.

Targets (issue 3): train < 120 s, one day's scenarios < 5 s. Peers measured in the same run:
pvlib's ModelChain for the PV chain (same plants, same day) and scikit-learn's LedoitWolf for
the load covariance fit (same day-type data).

    python -m benchmarks.forecast [--config config/ell.yaml] [--runs 5] [--no-ev]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pvlib

from evdispatch.controller.config import load_config
from evdispatch.controller.forecast import load as L
from evdispatch.controller.forecast import pv
from evdispatch.controller.forecast.scenarios import build_scenarios
from evdispatch.controller.forecast.train import format_summary, train_all
from evdispatch.controller.paths import data_dir

ROOT = Path(__file__).resolve().parents[1]


def _median_time(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _modelchain(cfg, times, ghi_temp):
    s = cfg.site
    loc = pvlib.location.Location(s.latitude, s.longitude, "UTC", s.altitude_m)
    out = []
    for p in cfg.resources.pv:
        system = pvlib.pvsystem.PVSystem(
            surface_tilt=p.tilt_deg, surface_azimuth=p.azimuth_deg,
            module_parameters={"pdc0": p.kwp * 1000, "gamma_pdc": pv.GAMMA_PDC},
            inverter_parameters={"pdc0": p.kwp * 1000 / pv.ETA_INV_NOM},
            temperature_model_parameters=pvlib.temperature.TEMPERATURE_MODEL_PARAMETERS[
                "sapm"]["open_rack_glass_polymer"])
        mc = pvlib.modelchain.ModelChain(
            system, loc, dc_model="pvwatts", ac_model="pvwatts", aoi_model="physical",
            spectral_model="no_loss", losses_model="pvwatts", transposition_model="haydavies")
        for ghi in ghi_temp:
            # ModelChain needs two irradiance components: decompose like a user would (Erbs)
            sp = loc.get_solarposition(times)
            d = pvlib.irradiance.erbs(ghi, sp["zenith"], times)
            w = pd.DataFrame({"ghi": ghi, "dni": d["dni"], "dhi": d["dhi"], "temp_air": 20.0,
                              "wind_speed": 1.0}, index=times)
            mc.run_model(w)
            out.append(mc.results.ac)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "ell.yaml"))
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--no-ev", action="store_true", help="train without the EV models")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    data = data_dir()
    print(f"evdispatch forecast benchmark ({os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f})")

    # -- one day's scenarios (shipped models)
    day = dt.date(2016, 6, 16)
    build_scenarios(cfg, day)  # warm-up (imports, caches)
    t_sc = _median_time(lambda: build_scenarios(cfg, day), args.runs)
    t_sc_noev = _median_time(lambda: build_scenarios(cfg, day, n_ev=0), args.runs)
    print(f"one day's scenarios (5x5x3): median {t_sc:.2f} s over {args.runs} runs "
          f"(target < 5 s) {'OK' if t_sc < 5 else 'MISSED'}; without EV sampling "
          f"{t_sc_noev:.2f} s")

    # -- PV chain vs pvlib ModelChain (same 3 plants x 3 GHI paths of one day)
    times = L.local_day_times(day, cfg.tz, 300)
    src = pv.AnalogEnsembleSource(pv.load_analog_model(ROOT / "config" / "models"))
    plants = [pv.PvPlant.from_config(p) for p in cfg.resources.pv]
    s = cfg.site
    t_pv = _median_time(lambda: pv.forecast_pv(times, 300, plants, s.latitude, s.longitude,
                                               s.altitude_m, src, 3), args.runs)
    wq = src.quantiles(times, s.latitude, s.longitude, s.altitude_m).interpolate(times)
    ghi = wq.at_levels([0.05, 0.5, 0.95])[0]
    t_mc = _median_time(lambda: _modelchain(cfg, times, ghi), args.runs)
    print(f"PV: our forecast_pv (3 plants x 3 paths + 19-level band) {t_pv * 1e3:.0f} ms; "
          f"pvlib ModelChain (3 plants x 3 paths, no band) {t_mc * 1e3:.0f} ms; "
          f"ratio ours/ModelChain {t_pv / t_mc:.2f}")

    # -- load fit vs Ledoit-Wolf
    if (data / L.SIMBENCH_FILE).exists():
        from sklearn.covariance import LedoitWolf

        days, _ = L.read_simbench_profile(data / L.SIMBENCH_FILE, "G1-A")
        x = days[[L.day_type(d) == "mon-thu" for d in days.index]].to_numpy()
        t_ours = _median_time(lambda: L.fit_gaussian(x), args.runs)
        t_lw = _median_time(lambda: LedoitWolf().fit(x), args.runs)
        print(f"load: low-rank+AR(1) fit {t_ours * 1e3:.1f} ms; sklearn LedoitWolf "
              f"{t_lw * 1e3:.1f} ms on {x.shape[0]} x {x.shape[1]}; ratio {t_ours / t_lw:.2f}")

    # -- train on the full data (into a temporary folder)
    if not data.is_dir():
        print(f"train: skipped, data folder not found at {data}")
        return 0
    tcfg = cfg
    if args.no_ev:
        tcfg = cfg.model_copy(update={"resources": cfg.resources.model_copy(update={"evcs": []})})
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rows = train_all(tcfg, data, Path(tmp), progress=False)
        t_tr = time.perf_counter() - t0
    per = {}
    for r in rows:
        per[r["kind"]] = per.get(r["kind"], 0.0) + (r["seconds"] if r["kind"] == "load" else 0)
        if r["kind"] != "load":
            per[r["kind"]] = r["seconds"]
    loads = sum({r["id"]: r["seconds"] for r in rows if r["kind"] == "load"}.values())
    print(format_summary(rows))
    print(f"train{' (no EV)' if args.no_ev else ''}: {t_tr:.1f} s (target < 120 s) "
          f"{'OK' if t_tr < 120 else 'MISSED'}; loads {loads:.1f} s, PV "
          f"{per.get('pv', float('nan')):.1f} s, EV {per.get('ev', float('nan')):.1f} s")
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
