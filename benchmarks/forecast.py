"""Benchmark of the forecasting stage: `train` on the full data and one day's scenarios.

Targets: train < 120 s on 2 cores, one day's scenarios < 5 s. Peers measured in the same run:
pvlib's ModelChain for the PV chain (same plants, same day), scikit-learn's LedoitWolf for
the load covariance fit (same day-type data), scikit-learn's GaussianMixture for the EM of
the EV mixtures (same data, same settings, same seed: the parameters agree to rounding) and,
for the whole train, the same train in one process (``workers=1``).

    python -m benchmarks.forecast [--config config/ell.yaml] [--runs 5] [--train-runs 1]
        [--no-ev] [--no-serial] [--markdown docs/benchmarks/forecast.md]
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
from evdispatch.paths import data_dir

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


def _train_once(cfg, data, workers) -> tuple[float, list[dict]]:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rows = train_all(cfg, data, Path(tmp), progress=False, workers=workers)
        return time.perf_counter() - t0, rows


def _em_peer(data, runs: int) -> list:
    """Our EM against scikit-learn's GaussianMixture on the DESL sessions (model space)."""
    import warnings

    from sklearn.mixture import GaussianMixture
    from threadpoolctl import threadpool_limits

    from evdispatch.controller.forecast.ev_data import FEATURES, read_desl_level3
    from evdispatch.controller.forecast.ev_gmm import _em_full
    from evdispatch.controller.forecast.ev_variants import to_model_space

    hist = read_desl_level3(data / "desl-level3-ev-sessions")
    z = to_model_space(hist.sessions[list(FEATURES)].to_numpy(float))
    z = (z - z.mean(axis=0)) / z.std(axis=0)
    order = 6

    def sk():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return GaussianMixture(order, covariance_type="full", reg_covar=1e-4, tol=1e-3,
                                   max_iter=100, n_init=1, init_params="k-means++",
                                   random_state=0).fit(z)

    with threadpool_limits(limits=1):
        t_ours = _median_time(lambda: _em_full(z, order, 0), runs)
        t_sk = _median_time(sk, runs)
        w, m, _ = _em_full(z, order, 0)
        gm = sk()
    dmax = float(max(np.abs(w - gm.weights_).max(), np.abs(m - gm.means_).max()))
    what = f"EV mixture EM ({z.shape[0]} x {z.shape[1]}, order {order})"
    print(f"{what}: ours {t_ours * 1e3:.0f} ms; sklearn GaussianMixture {t_sk * 1e3:.0f} ms; "
          f"ratio {t_ours / t_sk:.2f}; largest parameter difference {dmax:.1e}")
    return [what, f"{t_ours * 1e3:.0f} ms", f"sklearn GaussianMixture {t_sk * 1e3:.0f} ms",
            f"{t_ours / t_sk:.2f}", f"same parameters (max diff {dmax:.0e})"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "ell.yaml"))
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--train-runs", type=int, default=1, help="runs of train (median)")
    ap.add_argument("--no-ev", action="store_true", help="train without the EV models")
    ap.add_argument("--no-serial", action="store_true",
                    help="skip the peer run of train in one process")
    ap.add_argument("--markdown", metavar="FILE",
                    help="also write the table as markdown (e.g. docs/benchmarks/forecast.md)")
    args = ap.parse_args(argv)
    table: list[list] = []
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
    table.append(["one day's scenarios (5x5x3)", f"{t_sc:.2f} s",
                  f"without EV sampling {t_sc_noev:.2f} s", "", "< 5 s"])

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
    table.append(["PV chain, 3 plants x 3 paths (+ band)", f"{t_pv * 1e3:.0f} ms",
                  f"pvlib ModelChain (no band) {t_mc * 1e3:.0f} ms", f"{t_pv / t_mc:.2f}", ""])

    # -- load fit vs Ledoit-Wolf
    if (data / L.SIMBENCH_FILE).exists():
        from sklearn.covariance import LedoitWolf

        days, _ = L.read_simbench_profile(data / L.SIMBENCH_FILE, "G1-A")
        x = days[[L.day_type(d) == "mon-thu" for d in days.index]].to_numpy()
        t_ours = _median_time(lambda: L.fit_gaussian(x), args.runs)
        t_lw = _median_time(lambda: LedoitWolf().fit(x), args.runs)
        print(f"load: low-rank+AR(1) fit {t_ours * 1e3:.1f} ms; sklearn LedoitWolf "
              f"{t_lw * 1e3:.1f} ms on {x.shape[0]} x {x.shape[1]}; ratio {t_ours / t_lw:.2f}")
        table.append([f"load fit ({x.shape[0]} x {x.shape[1]})", f"{t_ours * 1e3:.1f} ms",
                      f"sklearn LedoitWolf {t_lw * 1e3:.1f} ms", f"{t_ours / t_lw:.2f}", ""])
    if not args.no_ev and (data / "desl-level3-ev-sessions").is_dir():
        table.append(_em_peer(data, args.runs))

    # -- train on the full data (into a temporary folder)
    if not data.is_dir():
        print(f"train: skipped, data folder not found at {data}")
        return 0
    tcfg = cfg
    if args.no_ev:
        tcfg = cfg.model_copy(update={"resources": cfg.resources.model_copy(update={"evcs": []})})
    label = "evdispatch train" + (" (no EV)" if args.no_ev else "")
    # the peer runs interleaved with ours, so that both see the same machine load
    runs, serial, rows = [], [], []
    for _ in range(max(1, args.train_runs)):
        t, rows = _train_once(tcfg, data, None)
        runs.append(t)
        if not args.no_serial:
            serial.append(_train_once(tcfg, data, 1)[0])
    t_tr = statistics.median(runs)
    print(format_summary(rows))
    parts = {}
    for r in rows:
        parts[(r["kind"], r["id"])] = r["seconds"]
    by_kind = {k: sum(v for (kk, _), v in parts.items() if kk == k) for k in ("load", "pv", "ev")}
    print(f"{label}: median {t_tr:.1f} s over {len(runs)} run(s) (target < 120 s) "
          f"{'OK' if t_tr < 120 else 'MISSED'}; task seconds: loads {by_kind['load']:.1f}, "
          f"PV {by_kind['pv']:.1f}, EV {by_kind['ev']:.1f}")
    peer, ratio = "", ""
    if serial:
        t_serial = statistics.median(serial)
        peer, ratio = f"same train in one process {t_serial:.1f} s", f"{t_tr / t_serial:.2f}"
        print(f"{label} in one process (workers=1): median {t_serial:.1f} s; ratio {ratio}")
    table.append([f"{label}, {os.cpu_count()} cores", f"{t_tr:.1f} s", peer, ratio, "< 120 s"])
    if args.markdown:
        from benchmarks._markdown import write_table

        cmd = "python -m benchmarks.forecast " + " ".join(argv if argv is not None else sys.argv[1:])
        write_table(args.markdown, "Forecasting: train and one day's scenarios", cmd.strip(),
                    ["what", "ours", "peer (same run)", "ratio", "target"], table,
                    [f"train: median of {len(runs)} run(s), each followed by a run of the peer; "
                     "the loads, the PV ensemble and each "
                     "EV station are fitted as parallel tasks; task seconds: loads "
                     f"{by_kind['load']:.1f}, PV {by_kind['pv']:.1f}, EV {by_kind['ev']:.1f}.",
                     "Other rows: median of --runs repeats."])
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
