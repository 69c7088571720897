"""Benchmark: the day-ahead plan on ELL with its evaluation, against cvxpy + HiGHS.

Each size runs in a fresh subprocess (so that its peak memory is its own) and reports the
wall time split into forecast, sensitivity coefficients, LP build, LP solve (PIQP interior
point + HiGHS certificate), the true load-flow check and the evaluation (the no-control load
flow and the BESS-only plan, as ``evdispatch plan`` runs them: the BESS-only plan is solved in
a worker process beside the plan, and the evaluation's time is what remains of it after the
plan; ``--serial`` solves it after the plan instead), with the number of LOPF
iterations and the peak resident memory of the process and of its largest LP worker.

The peer: the LP of the last LOPF iteration (without its trust region) built and solved
through cvxpy (the same model written independently in ``tests/support/dayahead_cvxpy.py``,
every row, HiGHS as solver), against our build + solve of that same LP, in the same run. The cvxpy solve gets a time limit
(``--peer-limit-s``); when it is hit the ratio is reported as a lower bound (">").

``--variants current,before``: every size is run with each named variant of the method, in
rotating order (so that none always runs on the warmer machine); the ratio of each one's
median total to the first's and the relative objective difference are printed. Variants:
``current`` (the defaults), ``before`` (the previous method: the certificate's lower bound
always from the priced scenario LPs, ``dual_bound=False``), ``prestart`` (the certificate's
workers started beside the interior point), ``no-ipm-limit`` (the interior points with
PIQP's own iteration limit, 250, instead of 60), ``same-priority`` (the BESS-only case beside
the plan at the plan's own priority instead of 10 nicer).

``--gcp-cap-kva KVA`` and ``--weight-evcs W`` change the bundled site's GCP limit and EV
weight (the validation's GCP-cap runs, where PIQP can crawl).

A size can name another bundled site: ``campus:5x5x3`` is the 75-scenario plan of
``config/campus.yaml`` (the GCP and EV-weight options then change that site).

Run: ``python -m benchmarks.dayahead [--sizes 5x5x3,5x5x5,10x5x5,campus:5x5x3] [--peer-sizes 5x5x3]
[--repeat 3] [--no-evaluate] [--serial] [--variants current,before] [--markdown FILE]`` (wall times on a shared 2-core machine vary
a lot between runs: ``--repeat`` gives the median; ``--markdown`` writes the table of medians
for the docs).
Targets: 75 scenarios under 45 s and 125 under 30 s (with the evaluation), under 4 GB;
the campus's 75 under 3 minutes and 8 GB;
>= 3x faster than cvxpy.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import resource
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np

#: The method variants of ``--variants``: the keyword options of ``make_plan`` and of the
#: BESS-only case.
VARIANTS = {
    "current": {},
    "before": {"dual_bound": False},
    "prestart": {"prestart_pool": True},
    "no-ipm-limit": {"ipm_max_iter": 250},
    "same-priority": {"bess_only_nice": 0},
}


def one_size(spec: str, day: str, peer: bool, peer_limit_s: float, evaluate_: bool = True,
             beside_: bool = True, variant: str = "current", gcp_cap_kva: float | None = None,
             weight_evcs: float | None = None) -> dict:
    from evdispatch.controller.config import load_config
    from evdispatch.controller.dayahead import lp
    from evdispatch.controller.dayahead.evaluate import BessOnlyCase, evaluate
    from evdispatch.controller.dayahead.lp.scenario import start_worker_server
    from evdispatch.controller.dayahead.plan import make_plan, plan_meta
    from evdispatch.controller.forecast.scenarios import build_scenarios
    from evdispatch.paths import CONFIG_DIR

    site, counts = split_spec(spec)
    n_ev, n_load, n_pv = (int(x) for x in counts.split("x"))
    options = dict(VARIANTS[variant])
    # the BESS-only case's priority beside the plan (BessOnlyCase's `nice`), not a plan option
    case_nice = {"nice": options.pop("bess_only_nice")} if "bess_only_nice" in options else {}
    cfg = site_variant(load_config(CONFIG_DIR / f"{site}.yaml"), gcp_cap_kva, weight_evcs)
    t0 = time.perf_counter()
    start_worker_server()  # as `evdispatch plan` does: the server starts during the forecast
    scen = build_scenarios(cfg, dt.date.fromisoformat(day), n_ev, n_load, n_pv)
    t_fc = time.perf_counter() - t0
    t_ev = 0.0
    with contextlib.ExitStack() as stack:
        # as `evdispatch plan` does: the BESS-only case is solved beside the plan (its wait
        # is the evaluation's time)
        beside = stack.enter_context(BessOnlyCase(cfg, scen, plan_meta(cfg, scen),
                                                  **case_nice, **options)) if (
            evaluate_ and beside_) else None
        t1 = time.perf_counter()
        plan = make_plan(cfg, scen, **options)
        t_plan = time.perf_counter() - t1
        if evaluate_:
            t2 = time.perf_counter()
            ev = evaluate(cfg, scen, plan, bess_only=beside)
            t_ev = time.perf_counter() - t2
    out = {"spec": spec, "method": variant,
           "objective": plan.stats.get("objective"),
           "bess_objective": ev.cases["bess"].plan.stats.get("objective") if evaluate_ else None,
           "scenarios": scen.n_scenarios, "slots": len(scen.times),
           "forecast_s": t_fc, **{f"{k}_s": v for k, v in plan.timings_s.items()},
           "plan_s": t_plan,
           # the plan's time outside its stages (scenario windows, the result's assembly)
           "other_s": t_plan - sum(plan.timings_s.values()), "evaluation_s": t_ev, "total_s": t_fc + t_plan + t_ev,
           "lopf_iterations": len(plan.iterations),
           "n_subsolves": plan.stats.get("n_subsolves"),
           "lp_method": plan.stats.get("method"), "lp_gap": plan.stats.get("gap_rel"),
           # where the LP time goes: the last LP's size and lazy rows, and per LOPF iteration
           # its interior-point iterations, seconds, mismatch and radius
           "lp_cols": plan.stats.get("n_cols"), "lp_rows": plan.stats.get("n_rows"),
           "lp_nnz": plan.stats.get("nnz"), "lazy_rows": plan.stats.get("lazy_rows"),
           "per_iteration": [{k: r[k] for k in ("lp_ipm_iterations", "lp_s", "v_mismatch_pu",
                                                "trust_frac", "objective", "lp_status")}
                             for r in plan.iterations],
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           # the largest scenario-LP worker of the last certified LP (NaN: no workers)
           "peak_rss_worker_mb": plan.stats.get("worker_peak_rss_mb", float("nan"))}
    if peer:
        from tests.support.dayahead_cvxpy import solve_cvxpy

        # the last LOPF iteration's LP without its trust region (the peer's formulation has
        # none): both sides solve exactly the same LP
        data = replace(plan.problem, trust=None)
        t2 = time.perf_counter()
        ours = lp.solve(data)
        out["ours_lp_s"] = time.perf_counter() - t2
        out["ours_objective"] = ours.objective
        res = solve_cvxpy(data, solver_options={"time_limit": peer_limit_s})
        out["cvxpy_s"] = res["build_s"] + res["solve_s"]
        out["cvxpy_build_s"] = res["build_s"]
        out["cvxpy_objective"] = res["objective"]
        out["cvxpy_status"] = res.get("status", "")
    return out


def split_spec(spec: str) -> tuple[str, str]:
    """(site, ``NxNxN``) of a size spec: ``5x5x3`` is the ELL's, ``campus:5x5x3`` the
    bundled site ``config/campus.yaml``'s."""
    site, _, counts = spec.rpartition(":")
    return site or "ell", counts


def site_variant(cfg, gcp_cap_kva: float | None, weight_evcs: float | None):
    """The site ``cfg`` with its GCP limit [kVA] and EV weight replaced (None: kept)."""
    if gcp_cap_kva is not None:
        limits = cfg.grid.limits.model_copy(update={"gcp_s_max_kva": float(gcp_cap_kva)})
        cfg = cfg.model_copy(update={"grid": cfg.grid.model_copy(update={"limits": limits})})
    if weight_evcs is not None:
        weights = cfg.dayahead.weights.model_copy(update={"evcs": float(weight_evcs)})
        cfg = cfg.model_copy(update={"dayahead": cfg.dayahead.model_copy(
            update={"weights": weights})})
    return cfg


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5x5x1,5x5x3,5x5x5,10x5x5")
    ap.add_argument("--peer-sizes", default="5x5x1")
    ap.add_argument("--peer-limit-s", type=float, default=600.0)
    ap.add_argument("--day", default="2016-06-16")
    ap.add_argument("--repeat", type=int, default=1,
                    help="fresh runs per size (the peer in the first only); the target is "
                         "judged on the median total")
    ap.add_argument("--no-evaluate", action="store_true", help="time the plan alone")
    ap.add_argument("--serial", action="store_true",
                    help="solve the evaluation's BESS-only case after the plan, not beside it")
    ap.add_argument("--variants", default="current",
                    help="comma-separated method variants to run each size with, in rotating "
                         f"order ({', '.join(VARIANTS)}); ratios against the first")
    ap.add_argument("--gcp-cap-kva", type=float, default=None, metavar="KVA",
                    help="the site's GCP limit (default: the bundled site's, 630 kVA)")
    ap.add_argument("--weight-evcs", type=float, default=None, metavar="W",
                    help="the EV weight of the plan's objective (default: the site's, 1.0)")
    ap.add_argument("--markdown", default=None, metavar="FILE",
                    help="write the table of medians as Markdown to FILE")
    ap.add_argument("--section", default=None, metavar="KEY",
                    help="with --markdown: replace (or append) only the section KEY of FILE, "
                         "keeping the rest of the document")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat must be at least 1, got {args.repeat}")
    if args.gcp_cap_kva is not None and not args.gcp_cap_kva > 0:
        ap.error(f"--gcp-cap-kva must be > 0 kVA, got {args.gcp_cap_kva:g}")
    if args.weight_evcs is not None and not args.weight_evcs >= 0:
        ap.error(f"--weight-evcs must be >= 0, got {args.weight_evcs:g}")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        ap.error(f"--variants: unknown {', '.join(unknown) or '(none given)'} (expected some "
                 f"of {', '.join(VARIANTS)})")
    if args.one:
        print(json.dumps(one_size(args.one, args.day, args.peer, args.peer_limit_s,
                                  not args.no_evaluate, not args.serial, variants[0],
                                  args.gcp_cap_kva, args.weight_evcs)))
        return 0
    peers = set(filter(None, args.peer_sizes.split(",")))
    rows = []  # per size: the runs of the first variant
    others = {}  # (spec, variant) -> the runs of the other variants
    for spec, k in ((sp, k) for sp in args.sizes.split(",") for k in range(args.repeat)):
        # rotating order, so that no variant always runs on the warmer machine
        order = variants[k % len(variants):] + variants[:k % len(variants)]
        for variant in order:
            first = variant == variants[0]
            r = _run_one(args, spec, variant, peer=spec in peers and k == 0 and first)
            if r is None:
                return 1
            if first:
                if k == 0:
                    rows.append([])
                rows[-1].append(r)
            else:
                others.setdefault((spec, variant), []).append(r)
            _print_run(r, args)
        if k == args.repeat - 1:
            tot = [x["total_s"] for x in rows[-1]]
            if k > 0:
                print(f"{spec:>8} median of {len(tot)} runs: total {np.median(tot):.1f} s (min "
                      f"{min(tot):.1f}, max {max(tot):.1f})", flush=True)
            for variant in variants[1:]:
                runs = others[(spec, variant)]
                old = [x["total_s"] for x in runs]
                d_obj = max(abs(x["objective"] - y["objective"]) / abs(y["objective"])
                            for x, y in zip(rows[-1], runs, strict=True))
                print(f"{spec:>8} {variants[0]} vs {variant}: median {np.median(tot):.1f} s vs "
                      f"{np.median(old):.1f} s: ratio {np.median(old) / np.median(tot):.2f}x "
                      f"faster; objective difference {d_obj:.1e} rel", flush=True)
    if args.markdown:
        write_markdown(args.markdown, rows, args, others, variants)
    targets = {("ell", 75): 45.0, ("ell", 125): 30.0, ("campus", 75): 180.0}
    for runs in rows:
        n = runs[0]["scenarios"]
        where = split_spec(runs[0]["spec"])[0]
        if (where, n) in targets:
            total = float(np.median([x["total_s"] for x in runs]))
            # an upper bound: the process plus its LP workers, the largest of the runs
            mem = max(x["peak_rss_mb"] + N_WORKERS * x["peak_rss_worker_mb"] for x in runs)
            limit_mb = 4096 if where == "ell" else 8192
            ok = total < targets[(where, n)] and mem < limit_mb
            print(f"target {where} {n} scenarios < {targets[(where, n)]:.0f} s and "
                  f"< {limit_mb // 1024} GB: "
                  f"{'met' if ok else 'NOT met'} ({'median ' if len(runs) > 1 else ''}"
                  f"{total:.1f} s, at most {mem:.0f} MB)")
    return 0


#: Worker processes of the certificate (as :data:`evdispatch.controller.dayahead.lp.N_WORKERS`,
#: kept here so that the parent process need not import the solver stack).
N_WORKERS = 2


def _run_one(args, spec: str, variant: str, peer: bool) -> dict | None:
    """One size in a fresh process; None (and the error printed) if it failed."""
    cmd = [sys.executable, "-m", "benchmarks.dayahead", "--one", spec, "--day", args.day,
           "--peer-limit-s", str(args.peer_limit_s), "--variants", variant]
    cmd += ["--no-evaluate"] if args.no_evaluate else []
    cmd += ["--serial"] if args.serial else []
    cmd += ["--peer"] if peer else []
    for opt, v in (("--gcp-cap-kva", args.gcp_cap_kva), ("--weight-evcs", args.weight_evcs)):
        cmd += [opt, str(v)] if v is not None else []
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        print(f"{spec}: failed\n{res.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def _print_run(r: dict, args) -> None:
    spec = r["spec"]
    print(f"{spec:>8} ({r['scenarios']:3d} scen x {r['slots']} slots, {r['method']}): total "
          f"{r['total_s']:6.1f} s = forecast {r['forecast_s']:.1f} + coefficients "
          f"{r['coefficients_s']:.1f} + LP build {r['lp_build_s']:.1f} + LP solve "
          f"{r['lp_solve_s']:.1f} + load flow {r['loadflow_s']:.1f} + other {r['other_s']:.1f} "
          f"+ evaluation "
          f"{r['evaluation_s']:.1f}; LOPF iterations "
          f"{r['lopf_iterations']}; LP {r['lp_method']}, {r['n_subsolves']} scenario solves in "
          f"its certificate; objective {r['objective']:.6f}; "
          f"peak RSS {r['peak_rss_mb']:.0f} MB (+ {N_WORKERS} workers of at most "
          f"{r['peak_rss_worker_mb']:.0f} MB)", flush=True)
    if r.get("per_iteration"):
        print(f"{'':>8} last LP {r['lp_cols']} columns, {r['lp_rows']} rows, {r['lp_nnz']} "
              f"nonzeros, lazy rows {r['lazy_rows']}; per LOPF iteration (PIQP iterations, "
              "s, mismatch pu, radius): " + "; ".join(
                  f"{x['lp_ipm_iterations']}, {x['lp_s']:.1f}, {x['v_mismatch_pu']:.1e}, "
                  f"{x['trust_frac'] if x['trust_frac'] is None else round(x['trust_frac'], 3)}"
                  for x in r["per_iteration"]), flush=True)
    if "cvxpy_s" in r:
        print(f"{'':>8} {peer_line(r, args)}", flush=True)


def peer_line(r: dict, args) -> str:
    """The peer's figure of a run (``r`` with ``cvxpy_s``): one LP, ours against cvxpy +
    HiGHS, and the ratio (">" when the peer stopped at its time limit or without an
    optimum)."""
    limited = r["cvxpy_s"] >= 0.98 * args.peer_limit_s or r.get("cvxpy_status") not in (
        "optimal", "")
    ratio = r["cvxpy_s"] / r["ours_lp_s"]
    return (f"one LP: ours {r['ours_lp_s']:.1f} s (objective {r['ours_objective']:.6f}) vs "
            f"cvxpy+HiGHS {r['cvxpy_s']:.1f} s (build {r['cvxpy_build_s']:.1f} s, status "
            f"{r.get('cvxpy_status')}, objective {r['cvxpy_objective']:.6f}): ratio "
            f"{'>' if limited else ''}{ratio:.1f}x")


def write_markdown(path: str, rows: list, args, others: dict | None = None,
                   variants: list | None = None) -> None:
    """The medians of every size as a Markdown table (for docs/benchmarks/dayahead.md): one
    row per size and variant (``others``: (spec, variant) -> runs of the variants after the
    first of ``variants``)."""
    from benchmarks._markdown import write_table

    variants = variants or ["current"]
    keys = ("forecast_s", "coefficients_s", "lp_build_s", "lp_solve_s", "loadflow_s",
            "other_s", "evaluation_s", "total_s")
    head = ["site, scenarios", "method", "forecast s", "coefficients s", "LP build s", "LP solve s",
            "load flow s", "other s", "evaluation s", "total s", "LOPF iterations",
            "objective"]
    body = []
    for runs in rows:
        spec = runs[0]["spec"]
        for variant in variants:
            these = runs if variant == variants[0] else (others or {})[(spec, variant)]
            med = {k: float(np.median([x[k] for x in these])) for k in keys}
            it = int(np.median([x["lopf_iterations"] for x in these]))
            site, counts = split_spec(spec)
            body.append([f"{site} {counts} = {these[0]['scenarios']}", variant,
                         *(f"{med[k]:.1f}" for k in keys), str(it),
                         f"{these[0]['objective']:.4f}"])
    # the peer's figure (the last LOPF iteration's LP without its trust region), where it ran
    peers = [f"{runs[0]['spec']}, the peer on the same LP as ours: " + peer_line(runs[0], args)
             for runs in rows if "cvxpy_s" in runs[0]]
    command = ("python -m benchmarks.dayahead --sizes " + args.sizes + f" --day {args.day}"
               f" --repeat {args.repeat} --variants {args.variants}"
               + (" --no-evaluate" if args.no_evaluate else "")
               + (" --serial" if args.serial else "")
               + (f" --gcp-cap-kva {args.gcp_cap_kva:g}" if args.gcp_cap_kva is not None else "")
               + (f" --weight-evcs {args.weight_evcs:g}" if args.weight_evcs is not None else "")
               + (f" --peer-sizes {args.peer_sizes} --peer-limit-s {args.peer_limit_s:g}"
                  if peers else "")
               + (f" --markdown {path} --section {args.section}" if args.section else ""))
    site = (f", GCP cap {args.gcp_cap_kva:g} kVA" if args.gcp_cap_kva is not None else "") + (
        f", EV weight {args.weight_evcs:g}" if args.weight_evcs is not None else "")
    names = {split_spec(r[0]["spec"])[0] for r in rows}
    sites = sorted("ELL" if n == "ell" else n for n in names)
    write_table(path, f"The day-ahead plan on {' and '.join(sites)}{site}, {args.day} "
                f"({'plan only' if args.no_evaluate else 'plan and evaluation'})", command,
                head, body, section=args.section,
                notes=[f"median of {args.repeat} fresh process(es) per size and method, run in "
                       "rotating order; the stages add up to the total wall time", *peers])


if __name__ == "__main__":
    sys.exit(main())
