"""``evdispatch plan --config FILE --date D [--out DIR] [--scenarios 5x5x3]``: the day-ahead plan.

Forecasts the scenarios of the local day from the fitted models (``config/models``), solves
the grid-aware scenario LP with LOPF iterations, evaluates the paper's three cases and writes
to ``DIR`` (default ``out/plan-<date>``):

- ``plan.csv``: slot, start_utc, start_local, p_disp_kw (the dispatch plan, > 0 = import)
- ``scenarios.csv``: per (scenario, slot) the weight, GCP p/q by the true load flow, each
  BESS p/q/SoC, each EVCS p, the extreme bus voltages and the largest branch loading
- ``evaluation.csv``: case, uee_plus_kwh, uee_minus_kwh, mae_kw, mpp_kw,
  soc_shortfall_mean_pp, soc_shortfall_max_pp (rows no_control, bess, bess_evcs)
- ``ev_service.csv``: SoC shortfall per case and 6-h departure period
- ``iterations.csv``: the LOPF iterations (objective, voltage and GCP-power mismatch)
- ``run.json``: inputs, scenario counts, solver statistics, stage timings
- ``gcp.png``, ``bess.png``, ``uee.png``, ``ev.png``: the paper's Figs. 6-9
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from evdispatch.controller.commands.forecast import _counts, _date


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "plan",
        help="compute the day-ahead dispatch plan of a local day (CSV, PNG, evaluation)",
        description="Forecast the scenarios of a local day, solve the grid-aware scenario LP "
        "(LOPF iterations with the true load flow), evaluate no control / BESS / BESS+EVCS "
        "as in the paper's Table IV, and write the plan, scenarios, evaluation and figures.",
    )
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument("--date", required=True, type=_date, help="local day YYYY-MM-DD")
    parser.add_argument("--out", default=None, help="output folder (default out/plan-<date>)")
    parser.add_argument("--scenarios", type=_counts, default=None,
                        help="N_EVxN_LOADxN_PV, e.g. 5x5x3 (default: the config's dayahead)")
    parser.add_argument("--models", default=None, metavar="DIR",
                        help="fitted models folder (default: models/ beside the site YAML)")
    parser.add_argument("--pv-csv", default=None,
                        help="provider PV forecast CSV instead of the built-in analog ensemble")
    parser.add_argument("--seed", type=int, default=None, help="seed (default: from the date)")
    parser.add_argument("--method", choices=("auto", "monolithic", "decomposed"), default="auto",
                        help="LP solution method (default auto: by size)")
    parser.add_argument("--no-evaluate", action="store_true",
                        help="skip the no-control and BESS-only cases (plan only)")
    parser.add_argument("--no-figures", action="store_true", help="do not write PNG figures")
    parser.add_argument("--quiet", action="store_true", help="no progress messages")
    parser.set_defaults(func=run)
    return parser


class _Progress:
    """Stage messages with elapsed time on stderr."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:7.1f} s] {msg}", file=sys.stderr, flush=True)


def run(args) -> int:
    from evdispatch.controller.config import load_config
    from evdispatch.controller.dayahead.evaluate import evaluate
    from evdispatch.controller.dayahead.plan import make_plan
    from evdispatch.controller.forecast.scenarios import build_scenarios
    from evdispatch.controller.grid.network import build_network
    from evdispatch.errors import SolverError

    say = _Progress(args.quiet)
    cfg = load_config(args.config)
    out = Path(args.out or f"out/plan-{args.date}")
    n_ev, n_load, n_pv = args.scenarios or (None, None, None)
    timings = {}
    t = time.perf_counter()
    say(f"forecast: scenarios of {args.date} ({cfg.site.id})")
    scen = build_scenarios(cfg, args.date, n_ev, n_load, n_pv, models_dir=Path(args.models) if args.models else cfg.models_dir,
                           rng=args.seed, forecast_source=args.pv_csv)
    timings["forecast"] = time.perf_counter() - t
    ne, nl, npv = scen.shape
    say(f"forecast: {scen.n_scenarios} scenarios ({ne} EV x {nl} load x {npv} PV), "
        f"{len(scen.times)} slots")
    net = build_network(cfg)
    try:
        plan = make_plan(cfg, scen, net=net, method=args.method, progress=say)
        ev = None if args.no_evaluate else evaluate(cfg, scen, plan, net=net, method=args.method,
                                                    progress=say)
    except SolverError as exc:
        fam = f" (constraint family: {exc.family})" if getattr(exc, "family", None) else ""
        print(f"evdispatch plan: no plan for {args.date}: {exc}{fam}", file=sys.stderr)
        return 1
    timings.update({k: round(v, 3) for k, v in plan.timings_s.items()})
    out.mkdir(parents=True, exist_ok=True)
    paths = write_outputs(out, cfg, scen, plan, ev, timings, args)
    if not args.no_figures:
        say("figures")
        from evdispatch.controller.dayahead import figures
        paths += figures.write_all(out, plan, ev, cfg.tz)
    _print_summary(plan, ev, paths)
    return 0


def write_outputs(out: Path, cfg, scen, plan, ev, timings, args) -> list[Path]:
    paths = []
    p = out / "plan.csv"
    plan.plan_frame().to_csv(p, index=False)
    paths.append(p)
    p = out / "scenarios.csv"
    plan.scenario_frame().to_csv(p, index=False)
    paths.append(p)
    p = out / "iterations.csv"
    pd.DataFrame(plan.iterations).to_csv(p, index=False)
    paths.append(p)
    if ev is not None:
        p = out / "evaluation.csv"
        ev.table().round(4).to_csv(p, index=False)
        paths.append(p)
        p = out / "ev_service.csv"
        ev.shortfall_by_period().round(4).to_csv(p, index=False)
        paths.append(p)
    run_info = {
        "site": cfg.site.id, "config": str(args.config), "date": str(args.date),
        "scenarios": {"ev": scen.shape[0], "load": scen.shape[1], "pv": scen.shape[2],
                      "total": scen.n_scenarios},
        "slots": len(scen.times), "dt_s": scen.dt_s, "models": str(args.models or cfg.models_dir),
        "pv_source": args.pv_csv or "analog-ensemble", "seed": args.seed,
        "method": args.method, "timings_s": timings, "lp": _jsonable(plan.stats),
        "lopf_iterations": plan.iterations, "true_loadflow": {
            "v_min_pu": float(plan.v_min_pu.min()), "v_max_pu": float(plan.v_max_pu.max()),
            "loading_max_pct": float(plan.loading_max_pct.max())},
    }
    if ev is not None:
        run_info["reductions_pct"] = {"bess_evcs": ev.reductions_pct("bess_evcs"),
                                      "bess": ev.reductions_pct("bess")}
    p = out / "run.json"
    p.write_text(json.dumps(_jsonable(run_info), indent=2))
    paths.append(p)
    return paths


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def _print_summary(plan, ev, paths) -> None:
    print(f"dispatch plan {plan.meta.get('day')}: {plan.n_slots} slots, {plan.n_scenarios} "
          f"scenarios, {len(plan.iterations)} LOPF iterations, LP objective "
          f"{plan.iterations[-1]['objective']:.4f}")
    print(f"  p_disp: min {plan.p_disp_kw.min():.1f} kW, max {plan.p_disp_kw.max():.1f} kW, "
          f"energy {plan.p_disp_kw.sum() * plan.dt_s / 3600:.1f} kWh; true load flow: v in "
          f"[{plan.v_min_pu.min():.4f}, {plan.v_max_pu.max():.4f}] pu, max loading "
          f"{plan.loading_max_pct.max():.1f} %")
    if ev is not None:
        tab = ev.table()
        print()
        print(f"{'case':<11} {'UEE+ kWh':>9} {'UEE- kWh':>9} {'MAE kW':>8} {'MPP kW':>8} "
              f"{'EV short mean pp':>17} {'max pp':>7}")
        for _, r in tab.iterrows():
            print(f"{r['case']:<11} {r.uee_plus_kwh:9.1f} {r.uee_minus_kwh:9.1f} {r.mae_kw:8.1f} "
                  f"{r.mpp_kw:8.1f} {r.soc_shortfall_mean_pp:17.2f} {r.soc_shortfall_max_pp:7.2f}")
        red = ev.reductions_pct()
        print("reduction vs no control (BESS+EVCS): UEE+ {:.0f} %, UEE- {:.0f} %, MAE {:.0f} %, "
              "MPP {:.0f} %".format(red["uee_plus_kwh"], red["uee_minus_kwh"], red["mae_kw"],
                                    red["mpp_kw"]))
    print()
    for p in paths:
        print(f"  {p}")
