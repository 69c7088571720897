"""Tables of the closed loop over consecutive days and over many EV days, from the folders of
``evdispatch hil --days N`` and ``evdispatch hil --ev-days N``.

The tables are made from what the runs left on disk (each finished day's ``day.json``, each
finished EV day's ``report.json``), so a run that is still going or was stopped gives the
table of its finished part, with the count of days it covers. Run:
``python -m benchmarks.hil_days --week out/week [--ev-days out/ev-days-2016-06-16 ...]
[--markdown FILE] [--readme FILE]``: the week's tables go into the ``hil-week`` section of
``--markdown`` (docs/validation.md), the many-EV-days table into the ``hil-ev-days`` section
of ``--readme``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def week_records(folder: Path) -> dict[str, list[dict]]:
    """Variant -> its finished days' records, in day order."""
    out = {}
    for var in sorted(p for p in folder.iterdir() if p.is_dir() and p.name != "days"):
        recs = [json.loads(f.read_text()) for f in sorted(var.glob("*/day.json"))]
        if recs:
            out[var.name] = recs
    return out


def ev_day_reports(folder: Path) -> list[dict]:
    """The finished runs' ``report.json`` (case -> metrics, with ``meta``), each with
    ``plan_wall_s``: its planner child's wall time (``plan/run.json``)."""
    out = []
    for f in sorted(folder.glob("*/report.json")):
        rep = json.loads(f.read_text())
        try:
            rep["plan_wall_s"] = json.loads((f.parent / "plan" / "run.json").read_text()
                                            )["wall_s"]["total"]
        except (OSError, ValueError, KeyError):
            rep["plan_wall_s"] = 0.0
        out.append(rep)
    return out


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def week_tables(cfg, chains: dict[str, list[dict]]) -> tuple[list, list, list]:
    """(per-day rows, per-variant rows, the week summaries) of the week tables."""
    from evdispatch.controller.hil.week import summarize

    days, weeks, sums = [], [], {}
    for name, recs in chains.items():
        for r in recs:
            soc = ", ".join(f"{b} {s:.2f}" for b, s in r["soc_start"].items())
            edge = ", ".join(f"{b} {e}" for b, e in r["start_edge"].items()) or "-"
            days.append([name, r["day"], f"{r['mae_kw']:.2f} ({r['mae_no_control_kw']:.1f})",
                         _pct(r["mae_ratio"]), f"{r['ev_misses']} of {r['ev_long_enough']}",
                         soc, edge])
        w = sums[name] = summarize(cfg, recs)
        soc = "; ".join(f"{b} " + " ".join(f"{s:.2f}" for s in vals)
                        for b, vals in w["soc_midnight"].items())
        weeks.append([name, w["days"], _pct(w["mae_ratio_median"]), _pct(w["mae_ratio_worst"]),
                      _pct(w["mae_ratio_week"]),
                      f"{w['ev_misses']} of {w['ev_long_enough']} ({w['ev_misses_no_control']})",
                      soc, f"{w['days_started_empty']} / {w['days_started_full']}"])
    return days, weeks, sums


def ev_days_row(cfg, day: str, reports: list[dict]) -> list:
    """One row of the many-EV-days table: the distribution over ``reports``."""
    from evdispatch.controller.hil.many import distribution

    d = distribution(cfg, [{c: r[c] for c in ("no_control", "bess_evcs")} for r in reports])
    # the cases run at once: a run's time is its plan's plus its slowest case's
    wall_s = [r["plan_wall_s"] + max(r[c]["wall_s"] for c in ("no_control", "bess_evcs"))
              for r in reports]
    return [day, d["runs"], _pct(d["mae_ratio_median"]), _pct(d["mae_ratio_p90"]),
            _pct(d["mae_ratio_worst"]),
            f"{d['ev_misses']} of {d['ev_long_enough']} ({d['ev_miss_worst_pp']:.1f})",
            f"{d['v_min_pu']:.3f}..{d['v_max_pu']:.3f}", f"{d['max_loading_pct']:.1f}",
            "yes" if d["limits_violated"] else "no",
            f"{sum(wall_s) / 60:.0f} ({max(wall_s) / 60:.0f})"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="site YAML (default config/ell-sim.yaml)")
    ap.add_argument("--week", type=Path, help="folder of an `evdispatch hil --days` run")
    ap.add_argument("--ev-days", type=Path, nargs="*", default=[],
                    help="folders of `evdispatch hil --ev-days` runs")
    ap.add_argument("--markdown", help="file whose hil-week section gets the week's tables")
    ap.add_argument("--readme", help="file whose hil-ev-days section gets the EV-days table")
    args = ap.parse_args(argv)

    from benchmarks._markdown import write_table
    from evdispatch.controller.config import load_config
    from evdispatch.paths import CONFIG_DIR

    cfg = load_config(args.config or CONFIG_DIR / "ell-sim.yaml")
    cmd = "python -m benchmarks.hil_days " + " ".join(argv if argv is not None else sys.argv[1:])
    if args.week is not None:
        days, weeks, _ = week_tables(cfg, week_records(args.week))
        head_d = ["variant", "day", "MAE kW (uncontrolled)", "MAE ratio",
                  "EV misses > 5 pp (long stays)", "SoC at the start of the day",
                  "started empty / full"]
        head_w = ["variant", "days", "median daily MAE ratio", "worst day", "week MAE ratio",
                  "EV misses (uncontrolled)", "SoC at every midnight", "days started empty / full"]
        for row in weeks:
            print(" | ".join(str(c) for c in row))
        if args.markdown:
            note = ["MAE ratio: the day's BESS + EVCS tracking MAE over the MAE of the same "
                    "day uncontrolled, both against that variant's plan; week MAE ratio: the "
                    "sums of the days' MAE.",
                    "A day started empty / full: some battery within 1 pp of its SoC window's "
                    "edge at midnight."]
            write_table(args.markdown, "The closed-loop week, per variant", cmd, head_w, weeks,
                        note, section="hil-week", level=3)
            write_table(args.markdown, "The closed-loop week, per day", cmd, head_d, days,
                        section="hil-week-days", level=3)
    if args.ev_days:
        rows = []
        for folder in args.ev_days:
            reps = ev_day_reports(folder)
            if reps:
                rows.append(ev_days_row(cfg, reps[0]["meta"]["day"], reps))
        head = ["day", "EV days", "MAE ratio median", "p90", "worst",
                "EV misses > 5 pp of long stays (worst pp)", "V min..max pu", "max loading %",
                "limit violated", "run time min, all (longest EV day)"]
        for row in rows:
            print(" | ".join(str(c) for c in row))
        if args.readme and rows:
            write_table(args.readme, "Closed loop over many EV days", cmd, head, rows,
                        section="hil-ev-days", level=3)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
