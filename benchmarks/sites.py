"""Validation: on every bundled site with charging stations, BESS + EVCS control against BESS
alone on the paper's Table IV metrics, and the EV service against no control.

For each site and day: the plan (BESS + EVCS) and its evaluation (no control, BESS only) as
``evdispatch plan`` computes them (:func:`evdispatch.controller.dayahead.evaluate.evaluate`).
A row passes when BESS + EVCS reduces each of |UEE-|, |UEE+|, MAE and MPP against no control
at least as much as BESS alone does (``Evaluation.reductions_pct``; 0.05 pp of slack for
rounding) and when its mean SoC shortfall at departure is within 1 pp of no control's.

Run: ``python -m benchmarks.sites [--sites ell,campus] [--days 2016-06-16,2016-06-26]
[--scenarios ell=5x5x3,campus=3x1x1] [--markdown docs/validation.md]`` (the table goes into
its own section of the file; each site runs in a fresh process).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import subprocess
import sys
import time
from pathlib import Path

#: The Table IV metrics, as ``Evaluation.reductions_pct`` names them, and their headings.
METRICS = {"uee_minus_kwh": "UEE-", "uee_plus_kwh": "UEE+", "mae_kw": "MAE", "mpp_kw": "MPP"}
#: Slack [pp] of the "at least as good" test (the reductions are printed to 0.1 pp).
SLACK_PP = 0.05
#: The largest rise of the mean EV shortfall against no control [pp].
SHORTFALL_PP = 1.0


def bundled_sites() -> list[str]:
    """The bundled site files with at least one charging station (their stems)."""
    from evdispatch.controller.config import load_config
    from evdispatch.paths import CONFIG_DIR

    return [p.stem for p in sorted(CONFIG_DIR.glob("*.yaml"))
            if load_config(p).resources.evcs]


#: The sections of a site file that make its plan and evaluation (same sections, same plan).
PLAN_SECTIONS = ("site", "grid", "resources", "dayahead")


def same_plan_as(sites: list[str]) -> dict[str, str]:
    """Site -> an earlier site of ``sites`` whose :data:`PLAN_SECTIONS` are equal (the
    simulated-device variants of a site: the same plan, so it is run once)."""
    from evdispatch.controller.config import load_config
    from evdispatch.paths import CONFIG_DIR

    keys, out = {}, {}
    for site in sorted(sites, key=lambda x: (len(x), x)):  # the base site before its variants
        cfg = load_config(CONFIG_DIR / f"{site}.yaml")
        key = json.dumps([getattr(cfg, k).model_dump(mode="json") for k in PLAN_SECTIONS],
                         sort_keys=True)
        if key in keys:
            out[site] = keys[key]
        else:
            keys[key] = site
    return out


def one_site(site: str, day: str, counts: str) -> dict:
    """Plan and evaluation of one site and day; the row's figures."""
    from evdispatch.controller.config import load_config
    from evdispatch.controller.dayahead.evaluate import evaluate
    from evdispatch.controller.dayahead.plan import make_plan
    from evdispatch.controller.forecast.scenarios import build_scenarios
    from evdispatch.paths import CONFIG_DIR

    cfg = load_config(CONFIG_DIR / f"{site}.yaml")
    n = [int(x) for x in counts.split("x")]
    t0 = time.perf_counter()
    scen = build_scenarios(cfg, dt.date.fromisoformat(day), *n)
    plan = make_plan(cfg, scen)
    ev = evaluate(cfg, scen, plan)
    tab = ev.table().set_index("case")
    return {"site": site, "day": day, "counts": counts, "scenarios": scen.n_scenarios,
            "bess": ev.reductions_pct("bess"), "bess_evcs": ev.reductions_pct("bess_evcs"),
            "shortfall_none_pp": float(tab.loc["no_control", "soc_shortfall_mean_pp"]),
            "shortfall_ctl_pp": float(tab.loc["bess_evcs", "soc_shortfall_mean_pp"]),
            "iterations": len(plan.iterations),
            "iterations_bess": len(ev.cases["bess"].plan.iterations),
            "v_mismatch_pu": float(plan.iterations[-1]["v_mismatch_pu"]),
            "violations": plan.meta.get("true_loadflow_violations", {}),
            # the BESS-only case's limits that uncontrolled charging broke (evaluate's fallback)
            "bess_limits_widened": ev.cases["bess"].plan.meta.get("limits_widened", []),
            "total_s": time.perf_counter() - t0}


def verdict(r: dict) -> tuple[list[bool], bool]:
    """(per metric: BESS + EVCS at least as good as BESS alone within :data:`SLACK_PP`, EV
    shortfall within 1 pp)."""
    per = [r["bess_evcs"][k] >= r["bess"][k] - SLACK_PP for k in METRICS]
    ev = r["shortfall_ctl_pp"] <= r["shortfall_none_pp"] + SHORTFALL_PP
    return per, ev


def row(r: dict) -> list[str]:
    per, ev = verdict(r)
    cells = [f"{r['site']}", r["day"], f"{r['counts']} = {r['scenarios']}",
             f"{r['iterations']} / {r['iterations_bess']}"]
    for ok, k in zip(per, METRICS, strict=True):
        strict = r["bess_evcs"][k] >= r["bess"][k]
        mark = "ok" if strict else (f"{r['bess_evcs'][k] - r['bess'][k]:+.2f} pp" if ok
                                    else "WORSE")
        cells.append(f"{r['bess'][k]:.2f} / {r['bess_evcs'][k]:.2f} {mark}")
    cells.append(f"{r['shortfall_none_pp']:.2f} / {r['shortfall_ctl_pp']:.2f} "
                 f"{'ok' if ev else 'WORSE'}")
    cells.append(f"{sum(r['violations'].values()) if r['violations'] else 0}")
    widened = r.get("bess_limits_widened")
    cells.append("n/a" if widened is None else ("; ".join(widened) or "none"))
    cells.append(f"{r['total_s']:.0f}")
    return cells


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sites", default=None, help="comma-separated site stems (default: every "
                    "bundled site with charging stations)")
    ap.add_argument("--days", default="2016-06-16,2016-06-26")
    ap.add_argument("--scenarios", default="ell=5x5x3,campus=3x1x1",
                    help="per site-name prefix the scenario counts (the longest prefix wins)")
    ap.add_argument("--markdown", default=None, metavar="FILE",
                    help="write the table (this run's rows and those of earlier runs kept in "
                         "--rows) into its section of FILE")
    ap.add_argument("--rows", default="docs/benchmarks/sites.json", metavar="JSON",
                    help="where the rows behind the table are kept")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        site, day, counts = args.one.split(",")
        print(json.dumps(one_site(site, day, counts)))
        return 0
    sites = args.sites.split(",") if args.sites else bundled_sites()
    alias = same_plan_as(bundled_sites())
    for site in [x for x in sites if x in alias]:
        print(f"{site}: the same plan as {alias[site]} (its {', '.join(PLAN_SECTIONS)} are "
              "equal); not run", flush=True)
    sites = [x for x in sites if x not in alias]
    counts = dict(kv.split("=") for kv in args.scenarios.split(","))
    rows, failed = [], 0
    for site in sites:
        prefix = max((p for p in counts if site.startswith(p)), key=len, default=None)
        if prefix is None:
            print(f"{site}: no scenario counts for it (--scenarios)", file=sys.stderr)
            return 2
        for day in args.days.split(","):
            res = subprocess.run([sys.executable, "-m", "benchmarks.sites", "--one",
                                  f"{site},{day},{counts[prefix]}"],
                                 capture_output=True, text=True, check=False)
            if res.returncode != 0:
                print(f"{site} {day}: failed\n{res.stderr[-2000:]}", file=sys.stderr)
                failed += 1
                continue
            r = json.loads(res.stdout.strip().splitlines()[-1])
            rows.append(r)
            print(" | ".join(row(r)), flush=True)
    if args.markdown:
        from benchmarks._markdown import write_table

        # the rows of earlier runs (other sites or days) stay in the table: kept beside it
        store = Path(args.rows)
        old = json.loads(store.read_text()) if store.exists() else []
        keep = {(r["site"], r["day"]) for r in rows}
        rows = [r for r in old if (r["site"], r["day"]) not in keep] + rows
        store.parent.mkdir(parents=True, exist_ok=True)
        store.write_text(json.dumps(rows, indent=1) + "\n")

        head = ["site", "day", "scenarios", "LOPF iterations (plan / BESS only)",
                *(f"{v} reduction %, BESS / BESS+EVCS" for v in METRICS.values()),
                "EV shortfall mean pp, no control / BESS+EVCS", "true-load-flow violations",
                "BESS-only limits widened", "s"]
        command = ("python -m benchmarks.sites [--sites ...] [--days ...] --scenarios "
                   f"{args.scenarios} --markdown {args.markdown} (one run per site and day, "
                   "merged)")
        write_table(args.markdown, "Every bundled site: BESS + EVCS against BESS alone", command,
                    head, [row(r) for r in rows], section="sites", notes=[
                        "reductions against no control on the plan's own scenarios "
                        "(`Evaluation.reductions_pct`); `ok`: BESS + EVCS at least as good as "
                        "BESS alone; `-0.03 pp`: lower than BESS alone by less than the "
                        f"{SLACK_PP} pp slack (counted as passing); `WORSE`: beyond it; the EV "
                        f"column: its mean shortfall within {SHORTFALL_PP:g} pp of no control's",
                        "BESS-only limits widened: the limits that uncontrolled charging "
                        "breaks, widened for the BESS-only case "
                        "(`evaluate.limits_of_uncontrolled`; n/a: not recorded in that run)",
                        "violations: bus-slots and branch-slots outside the limits in the true "
                        "load flow of the plan",
                        *(f"{a}: the same plan as {b} (its {', '.join(PLAN_SECTIONS)} sections "
                          "are equal), not run" for a, b in alias.items())])
    bad = [r for r in rows if not (all(verdict(r)[0]) and verdict(r)[1])]
    print(f"{len(rows) - len(bad)} of {len(rows)} site-days pass; {failed} failed to run")
    return 1 if bad or failed else 0


if __name__ == "__main__":
    sys.exit(main())
