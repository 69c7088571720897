"""Wall time of lock-step HIL cases (``evdispatch hil --speed max``), sequential against
parallel worker processes, on a window of validation day 2016-06-16.

The three cases (``no_control``, ``bess``, ``bess_evcs``) of the window run one after another
in this process (``--workers 1``, the peer), then in ``--workers`` worker processes at once,
``--repeat`` times each (median). The plan is scripted (the uncontrolled site's typical
power plus a square wave the batteries can follow), so the run does not need the planner.
Printed per mode: the wall time of the window, each case's wall time per controller cycle
(30 s simulated; ``no_control`` per 30 s of plant steps) and the day it extrapolates to
(wall time x 24 h / window). The reports of both modes must be equal (lock-step), which is
checked. Run: ``python -m benchmarks.hil [--hours 1] [--workers 2] [--repeat 1]
[--markdown FILE]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import statistics
import sys
import tempfile
import time
from pathlib import Path

CASES = ("no_control", "bess", "bess_evcs")
DAY = dt.date(2016, 6, 16)
WALL_KEYS = ("solve_ms_p50", "solve_ms_p99", "wall_s")


def run_window(cfg, real, plan, t0, t1, out: Path, workers: int) -> tuple[float, dict]:
    """Wall time [s] of the three cases over ``t0..t1`` and their traces."""
    from evdispatch.controller.hil.lockstep import run_cases

    out.mkdir(parents=True, exist_ok=True)
    for f in out.glob("*.db*"):
        f.unlink()
    w = time.perf_counter()
    traces = run_cases(cfg, CASES, plan, real, t0, t1, out, workers=workers,
                       progress=lambda *_: None)
    return time.perf_counter() - w, traces


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=1.0, help="window length [h] from 09:00")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each mode (median)")
    ap.add_argument("--markdown", help="write the table to this markdown file")
    args = ap.parse_args(argv)

    import numpy as np

    from evdispatch.controller.config import load_config
    from evdispatch.controller.hil.metrics import case_report
    from evdispatch.controller.hil.realization import prepare
    from evdispatch.messages import PlanMessage
    from evdispatch.paths import CONFIG_DIR, data_dir

    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    tmp = Path(tempfile.mkdtemp(prefix="bench-hil-"))
    real = prepare(cfg, DAY, tmp, data_dir(), lambda *_: None, refit=False)
    start = dt.datetime.combine(DAY, dt.time(9, 0), tzinfo=cfg.tz).astimezone(dt.UTC)
    t0, t1 = start, start + dt.timedelta(hours=args.hours)
    n = int(round(args.hours * 12))
    wave = 15.0 * np.where(np.arange(n) % 4 < 2, 1.0, -1.0)
    plan = PlanMessage(site=cfg.site.id, day=DAY, t0=t0, dt_s=300.0,
                       p_dp_kw=[float(x) for x in 10.0 + wave])
    modes = [("sequential (peer)", 1), (f"parallel, {args.workers} workers", args.workers)]
    walls: dict[int, list[float]] = {w: [] for _, w in modes}
    per_cycle: dict[int, dict[str, list[float]]] = {w: {c: [] for c in CASES} for _, w in modes}
    reports: dict[int, dict] = {}
    for rep in range(args.repeat):
        for label, workers in modes:
            print(f"[{rep + 1}/{args.repeat}] {label} ...", file=sys.stderr, flush=True)
            wall, traces = run_window(cfg, real, plan, t0, t1, tmp / f"w{workers}", workers)
            walls[workers].append(wall)
            for c, tr in traces.items():
                cycles = tr.cycles or int(round((t1 - t0).total_seconds()
                                                / cfg.realtime.period_s))
                per_cycle[workers][c].append(1e3 * tr.wall_s / cycles)
            r = {c: case_report(tr, plan) for c, tr in traces.items()}
            for v in r.values():
                for k in WALL_KEYS:
                    v.pop(k)
            if workers in reports and reports[workers] != r:
                print(f"WARNING: {label}: report differs between repeats", file=sys.stderr)
            reports[workers] = r
    same = reports[1] == reports[args.workers]
    header = ["mode", "window wall [s]", "vs sequential",
              *(f"{c} [ms/cycle]" for c in CASES), "day extrapolated [min]"]
    rows = []
    seq = statistics.median(walls[1])
    for label, workers in modes:
        med = statistics.median(walls[workers])
        rows.append([label, f"{med:.1f}", f"{seq / med:.2f}x",
                     *(f"{statistics.median(per_cycle[workers][c]):.0f}" for c in CASES),
                     f"{med * 24.0 / args.hours / 60.0:.1f}"])
    width = max(len(r[0]) for r in rows)
    print(f"HIL lock-step window 09:00 + {args.hours:g} h of {DAY}, "
          f"{n * 10} controller cycles per controlled case, median of {args.repeat}")
    print(f"{'mode':{width}s} " + " | ".join(header[1:]))
    for r in rows:
        print(f"{r[0]:{width}s} " + " | ".join(r[1:]))
    print(f"reports equal (all but solve and wall times): {same}")
    if args.markdown:
        from benchmarks._markdown import write_table

        cmd = "python -m benchmarks.hil " + " ".join(argv if argv is not None else sys.argv[1:])
        write_table(args.markdown, "HIL lock-step: sequential against parallel cases", cmd,
                    header, rows, notes=[
                        f"Window 09:00 + {args.hours:g} h of {DAY}, scripted plan, the three "
                        "cases; wall time of the window and per controller cycle (30 s "
                        f"simulated), median of {args.repeat}.",
                        "Parallel: one worker process per case (forkserver), the costliest "
                        "case first; ms/cycle is each case's own wall time, so with more "
                        "cases than cores it includes the time shared with the others.",
                        f"Reports of both modes equal (lock-step): {same}.",
                    ])
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
