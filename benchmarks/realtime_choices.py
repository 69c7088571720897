"""The real-time choices measured closed loop: the short-term forecast (persistence of the
measured uncontrollable injection, or its residual blended toward the plan's day-ahead
baseline) and the IEC 61851 rounding of AC limits (the nearer of 0 and the minimum, or
energy-aware), on whole lock-step HIL days of the ELL (``config/ell-sim.yaml``).

Per day the realization, the refitted EV models and the plan are made once; the
``no_control`` case gives the uncontrolled MAE; then the ``bess_evcs`` case runs once per
variant, same code otherwise. Printed per day and variant: MAE (and its ratio to
uncontrolled), RMSE, max error, EV target misses over 5 pp among the EVs that stayed long
enough, the median delay from plug-in to first charging, each BESS's SoC range. Run:
``python -m benchmarks.realtime_choices [--days 2016-06-16,2016-06-26] [--hours 24]
[--workers 2] [--markdown docs/benchmarks/realtime-choices.md]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import sys
import time
from pathlib import Path

#: (label, realtime settings) in the order of the table; the first is the code before.
VARIANTS = (("persistence, nearest", {"forecast": "persistence", "iec_rounding": "nearest"}),
            ("blend, nearest", {"forecast": "blend", "iec_rounding": "nearest"}),
            ("blend, energy-aware", {"forecast": "blend", "iec_rounding": "energy"}))


def _quiet(*_args) -> None:
    """No progress lines from the worker processes (module level: it is pickled)."""


def _with(cfg, **rt):
    new = cfg.model_copy(update={"realtime": cfg.realtime.model_copy(update=rt)})
    new._path = cfg.path
    return new


def _row(day, label, rep, unc_mae, trace) -> list[str]:
    import numpy as np

    long_misses = [m for m in rep["ev_long_enough_miss_pp"]]
    delays = [d for d in rep["ev_start_delay_min"] if d is not None]
    soc = "; ".join(f"{b} {min(v):.2f}..{max(v):.2f}" for b, v in sorted(trace.soc.items()))
    return [day, label, f"{rep['mae_kw']:.2f}", f"{100 * rep['mae_kw'] / unc_mae:.1f}",
            f"{rep['rmse_kw']:.2f}", f"{rep['max_abs_kw']:.1f}",
            f"{sum(m > 5.0 for m in long_misses)} of {len(long_misses)}",
            f"{float(np.mean(rep['ev_target_miss_pp'])) if rep['ev_target_miss_pp'] else 0:.2f}",
            f"{statistics.median(delays):.1f}" if delays else "n/a", soc]


HEADER = ["day", "variant", "MAE kW", "% of uncontrolled", "RMSE kW", "max kW",
          "long-stay EVs > 5 pp short", "mean EV miss pp", "median start delay min",
          "BESS SoC range"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--days", default="2016-06-16,2016-06-26")
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="out/realtime-choices")
    ap.add_argument("--markdown", help="write the table to this markdown file")
    args = ap.parse_args(argv)

    from evdispatch.controller.config import load_config
    from evdispatch.controller.hil.day import plan_of_day
    from evdispatch.controller.hil.lockstep import run_cases
    from evdispatch.controller.hil.metrics import case_report
    from evdispatch.controller.hil.realization import prepare
    from evdispatch.paths import CONFIG_DIR, data_dir

    path = CONFIG_DIR / "ell-sim.yaml"
    base = load_config(path)
    rows, wall0 = [], time.perf_counter()
    for day_s in args.days.split(","):
        day = dt.date.fromisoformat(day_s)
        out = Path(args.out) / day_s
        real = prepare(base, day, out, data_dir(), progress=lambda *_: None)
        plan = plan_of_day(path, base, day, real.models_dir, out / "plan")
        t0 = dt.datetime.combine(day, dt.time(0, 0), tzinfo=base.tz).astimezone(dt.UTC)
        t1 = t0 + dt.timedelta(hours=args.hours)
        jobs = [("no_control", base)] + [(label, _with(base, **rt)) for label, rt in VARIANTS]
        traces = {}
        # the cases share nothing: two at a time, one worker process each
        for i in range(0, len(jobs), args.workers):
            batch = jobs[i:i + args.workers]
            for label, _ in batch:
                sub = out / label.replace(", ", "-").replace(" ", "_")
                sub.mkdir(parents=True, exist_ok=True)
                for f in sub.glob("*.db*"):
                    f.unlink()
            import concurrent.futures

            from evdispatch.controller.dayahead.lp.scenario import worker_context

            with concurrent.futures.ProcessPoolExecutor(
                    len(batch), mp_context=worker_context(), max_tasks_per_child=1) as pool:
                futs = {pool.submit(run_cases, cfg, ["no_control" if label == "no_control"
                                                     else "bess_evcs"], plan, real, t0, t1,
                                    out / label.replace(", ", "-").replace(" ", "_"),
                                    workers=1, progress=_quiet): label
                        for label, cfg in batch}
                for fut in concurrent.futures.as_completed(futs):
                    traces[futs[fut]] = next(iter(fut.result().values()))
                    print(f"{day_s} {futs[fut]}: done ({time.perf_counter() - wall0:.0f} s)",
                          flush=True)
        unc = case_report(traces["no_control"], plan)["mae_kw"]
        for label, _ in VARIANTS:
            rows.append(_row(day_s, label, case_report(traces[label], plan), unc,
                             traces[label]))
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    print("\n".join(lines))
    if args.markdown:
        load = os.getloadavg()[0]
        Path(args.markdown).write_text(
            "## Real-time choices, closed loop (lock-step HIL days of the ELL)\n\n"
            f"Written by `python -m benchmarks.realtime_choices {' '.join(argv or sys.argv[1:])}`"
            f" on {dt.date.today()} ({os.cpu_count()} cores, load average {load:.1f} at the "
            f"end, {time.perf_counter() - wall0:.0f} s).\n\n" + "\n".join(lines) + "\n\n"
            "- The `bess_evcs` case of `evdispatch hil`, same realization, refitted models and "
            "plan for every variant; only `realtime.forecast` and `realtime.iec_rounding` "
            "differ. The first row of each day is the code before these settings existed.\n"
            "- Long-stay EVs: those whose stay is at least 1.5 times the time their energy "
            "needs at their power, plus 5 min.\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
