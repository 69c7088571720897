"""One HIL day over many real EV days (``evdispatch hil --ev-days N``): the distribution.

Day D's load and PV are replayed ``N`` times, each time with other held-out EV days of D's
day type at every station (:func:`~.realization.draw_replay_days`: drawn by a seed across
the session counts, so quiet and busy days are among them), each with the EV models
refitted without its replayed day and its own plan (:func:`~.day.run_hil`). The report is
the distribution over the runs: median, 90th percentile and worst MAE ratio of BESS + EVCS
to no control, the EV misses, the voltage and loading extremes.
"""

from __future__ import annotations

import datetime as dt
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from evdispatch.controller.forecast.ev_sources import read_history
from evdispatch.controller.hil.realization import draw_replay_days

#: A long-enough EV more than this short of its target is a miss [pp].
MISS_PP = 5.0


def draws(cfg, day: dt.date, n: int, seed: int, data_dir: Path) -> list[dict[str, dt.date]]:
    """``n`` replays of ``day``: station id -> history day, the k-th draw of each station's
    history (a station's draws are its own, so two stations of one history differ)."""
    per_station = {}
    for k, st in enumerate(cfg.resources.evcs):
        if not st.history:
            continue
        hist = read_history(st.history, data_dir, int(st.max_active_plugs),
                            site_dir=cfg.resolve("."))
        # a seed per station, so that adding a station does not change the others' draws
        per_station[st.id] = draw_replay_days(hist.sessions, day, n, seed + 1000 * k)
        del hist
    return [{sid: days[i] for sid, days in per_station.items()} for i in range(n)]


def run_label(replay: dict[str, dt.date]) -> str:
    """A run's folder name: its replayed days."""
    return "_".join(f"{sid}-{d.isoformat()}" for sid, d in sorted(replay.items())) or "no-ev"


def distribution(cfg, runs: Sequence[dict]) -> dict:
    """The figures over runs (each ``report.json``'s case -> metrics, with ``no_control``
    and ``bess_evcs``): MAE ratio median / p90 / worst, EV misses, limit extremes."""
    lim = cfg.grid.limits
    ratios = np.array([r["bess_evcs"]["mae_kw"] / r["no_control"]["mae_kw"] for r in runs])
    misses = [sum(m > MISS_PP for m in r["bess_evcs"]["ev_long_enough_miss_pp"]) for r in runs]
    worst_miss = [max(r["bess_evcs"]["ev_long_enough_miss_pp"], default=0.0) for r in runs]
    v_min = min(r["bess_evcs"]["v_min_pu"] for r in runs)
    v_max = max(r["bess_evcs"]["v_max_pu"] for r in runs)
    loading = max(r["bess_evcs"]["max_loading_pct"] for r in runs)
    return {
        "runs": len(runs),
        "mae_ratio_median": float(np.median(ratios)),
        "mae_ratio_p90": float(np.percentile(ratios, 90)),
        "mae_ratio_worst": float(ratios.max()),
        "mae_ratios": [float(x) for x in ratios],
        "ev_misses": int(sum(misses)),
        "ev_long_enough": int(sum(len(r["bess_evcs"]["ev_long_enough_miss_pp"]) for r in runs)),
        "runs_with_a_miss": int(sum(m > 0 for m in misses)),
        "ev_miss_worst_pp": float(max(worst_miss, default=0.0)),
        "v_min_pu": float(v_min), "v_max_pu": float(v_max), "max_loading_pct": float(loading),
        "limits_violated": bool(v_min < lim.v_min_pu or v_max > lim.v_max_pu or loading > 100.0),
    }


def run_ev_days(config_path: Path, cfg, day: dt.date, n: int, seed: int, out: Path,
                data_dir: Path, *, run_fn: Callable | None = None, progress=print,
                **hil_kw) -> dict:
    """Run ``day`` once per drawn replay into ``out/<replayed days>/`` (a finished run is
    read back) and write ``ev-days.json`` and ``ev-days.md``; returns the former's object.

    ``hil_kw`` go to :func:`~.day.run_hil` (cases, start, hours, step_s, workers); the cases
    must include ``no_control`` and ``bess_evcs``. ``run_fn`` stands in for it (tests)."""
    if run_fn is None:
        from evdispatch.controller.hil.day import run_hil as run_fn
    wall0 = time.perf_counter()
    replays = draws(cfg, day, n, seed, data_dir)
    runs, rows = [], []
    for k, replay in enumerate(replays):
        folder = out / run_label(replay)
        done = folder / "report.json"
        if done.exists():  # a run of an interrupted command before: read back
            report = {c: r for c, r in json.loads(done.read_text()).items() if c != "meta"}
        else:
            progress(f"EV day {k + 1} of {n}: " + ", ".join(f"{s} {d}" for s, d in
                                                           replay.items()))
            report = run_fn(config_path, cfg, day, folder, data_dir, replay=replay,
                            progress=progress, **hil_kw)
        runs.append(report)
        ratio = report["bess_evcs"]["mae_kw"] / report["no_control"]["mae_kw"]
        rows.append({"replay": {s: d.isoformat() for s, d in replay.items()},
                     "ev_sessions": _sessions(folder), "mae_ratio": ratio,
                     "mae_kw": report["bess_evcs"]["mae_kw"],
                     "mae_no_control_kw": report["no_control"]["mae_kw"],
                     "ev_misses": sum(m > MISS_PP for m in
                                      report["bess_evcs"]["ev_long_enough_miss_pp"]),
                     "ev_long_enough": len(report["bess_evcs"]["ev_long_enough_miss_pp"]),
                     "v_min_pu": report["bess_evcs"]["v_min_pu"],
                     "v_max_pu": report["bess_evcs"]["v_max_pu"],
                     "max_loading_pct": report["bess_evcs"]["max_loading_pct"]})
    result = {"site": cfg.site.id, "day": day.isoformat(), "n": n, "seed": seed,
              "runs": rows, "distribution": distribution(cfg, runs),
              "wall_s": round(time.perf_counter() - wall0, 1)}
    (out / "ev-days.json").write_text(json.dumps(result, indent=1))
    (out / "ev-days.md").write_text(ev_days_markdown(result) + "\n")
    return result


def _sessions(folder: Path) -> dict:
    try:
        return json.loads((folder / "report.json").read_text())["meta"]["ev_sessions"]
    except (OSError, ValueError, KeyError):
        return {}


def ev_days_markdown(result: dict) -> str:
    """Per run, then the distribution."""
    lines = [f"EV days replayed on {result['day']} (seed {result['seed']}):", "",
             "| replayed EV days (sessions) | MAE kW (uncontrolled) | MAE ratio | EV misses "
             "> 5 pp (long stays) | V min..max pu | max loading % |", "|---|---|---|---|---|---|"]
    for r in result["runs"]:
        src = ", ".join(f"{s} {d} ({r['ev_sessions'].get(s, '?')})"
                        for s, d in r["replay"].items())
        lines.append(f"| {src} | {r['mae_kw']:.2f} ({r['mae_no_control_kw']:.1f}) | "
                     f"{100 * r['mae_ratio']:.1f} % | {r['ev_misses']} of "
                     f"{r['ev_long_enough']} | {r['v_min_pu']:.3f}..{r['v_max_pu']:.3f} | "
                     f"{r['max_loading_pct']:.1f} |")
    d = result["distribution"]
    lines += ["", f"MAE ratio to uncontrolled over {d['runs']} runs: median "
              f"{100 * d['mae_ratio_median']:.1f} %, 90th percentile {100 * d['mae_ratio_p90']:.1f}"
              f" %, worst {100 * d['mae_ratio_worst']:.1f} %; EV misses {d['ev_misses']} of "
              f"{d['ev_long_enough']} long stays ({d['runs_with_a_miss']} runs with one, worst "
              f"{d['ev_miss_worst_pp']:.1f} pp); V {d['v_min_pu']:.3f}..{d['v_max_pu']:.3f} pu, "
              f"loading at most {d['max_loading_pct']:.1f} %"
              f" ({'a limit violated' if d['limits_violated'] else 'no limit violated'}); "
              f"{result['wall_s']:.0f} s."]
    return "\n".join(lines)
