"""Solve time of the real-time MPC per cycle against the site's size, PIQP and OSQP, against
HiGHS on the same QP; then the end-to-end latency PMU frame -> set-point at the device
(``benchmarks/e2e.py``).

A closed sequence of MPC cycles (30 s apart) on four networks: the ELL, the ELL with 4x the
controllable resources (every BESS and EVCS replicated on other buses), the bundled campus
(64 buses, 52 plugs, 4 BESS) and the campus with 2x its resources: load and PV drift, EVs
come and go, the battery SoC integrates the production decisions. Each cycle is solved on
the SAME problem data by:

- ``PIQP update (production)``: :meth:`Mpc.step` as the daemon runs it (LOPF linearization
  at the estimate, values written into the fixed pattern, PIQP ``update`` and solve, a new
  set-up when an EV arrives or leaves);
- ``PIQP set-up each cycle``: the same with a fresh solver (ELL only);
- ``OSQP warm`` / ``OSQP cold``: the ADMM back end (``realtime.solver: osqp``), warm-started
  from the previous cycle's solution or from zero (cold: ELL only);
- ``HiGHS QP``: HiGHS's QP solver on the matrices the production solver exported in that
  cycle (``Mpc.last_problem``; model passed fresh), the named peer and the reference
  objective.

Times are wall times per cycle; ``step`` includes the linearization and the assembly,
``solver`` only the solver's own run time. The scaling table gives median, p99 and the
median per plug of every network and solver, and with ``--markdown`` a PNG beside the
tables. OSQP and HiGHS take seconds per cycle on the campus x2, hence its fewer cycles.
Progress goes to stderr. Run: ``python -m benchmarks.mpc [--cycles N] [--cycles-x4 N]
[--cycles-campus N] [--cycles-campus-x2 N] [--skip-e2e] [--markdown FILE]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time

import numpy as np

from evdispatch.controller.config import load_config
from evdispatch.controller.realtime.estimator import exact_estimate
from evdispatch.controller.realtime.mpc import Mpc, MpcOptions
from evdispatch.controller.realtime.types import (
    BessInput,
    GridEstimate,
    MpcInputs,
    PlanView,
    PlugInput,
)
from evdispatch.paths import CONFIG_DIR
from evdispatch.physics.network import build_network

T0 = dt.datetime(2016, 6, 16, 8, 0, tzinfo=dt.UTC)
#: Longest HiGHS QP solve of one cycle [s].
HIGHS_TIME_LIMIT_S = 30.0


def scaled_config(cfg, copies: int):
    """The site with every BESS and EVCS replicated ``copies`` times on other LV buses."""
    if copies == 1:
        return cfg
    res = cfg.resources
    lv = [b.id for b in cfg.grid.buses if not b.slack]
    bess, evcs = list(res.bess), list(res.evcs)
    for c in range(1, copies):
        for k, b in enumerate(res.bess):
            bess.append(b.model_copy(update={"id": f"{b.id}-{c}", "bus": lv[(3 * c + k) % len(lv)]}))
        for k, e in enumerate(res.evcs):
            evcs.append(e.model_copy(update={"id": f"{e.id}-{c}",
                                             "bus": lv[(5 * c + k + 1) % len(lv)]}))
    return cfg.model_copy(update={"resources": res.model_copy(update={"bess": bess,
                                                                      "evcs": evcs})})


def estimate_at(net, p_kw, q_kvar, t) -> GridEstimate:
    """The true load flow of these injections, as the estimator would report it."""
    return exact_estimate(net, p_kw, q_kvar, t)


def highs_solve(problem, n_box: int, time_limit_s: float | None = None
                ) -> tuple[float, float, str]:
    """Solve the exported QP with HiGHS: (wall s, objective, status); ``time_limit_s``
    default :data:`HIGHS_TIME_LIMIT_S`."""
    import highspy

    p_mat, q, a_mat, lo, hi = problem
    a = a_mat.tocsr()
    n = a.shape[1]
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    # HiGHS's QP solver crawls on some cycles of the larger sites: a cycle it cannot finish in
    # this time is reported with its status (and no objective gap), not waited for
    h.setOptionValue("time_limit", HIGHS_TIME_LIMIT_S if time_limit_s is None
                     else float(time_limit_s))
    lp = highspy.HighsLp()
    lp.num_col_ = n
    lp.num_row_ = a.shape[0] - n_box
    inf = highspy.kHighsInf
    lp.col_cost_ = np.asarray(q, float)
    lp.col_lower_ = np.where(lo[:n_box] <= -1e19, -inf, lo[:n_box])
    lp.col_upper_ = np.where(hi[:n_box] >= 1e19, inf, hi[:n_box])
    lp.row_lower_ = np.where(lo[n_box:] <= -1e19, -inf, lo[n_box:])
    lp.row_upper_ = np.where(hi[n_box:] >= 1e19, inf, hi[n_box:])
    rows = a[n_box:].tocsc()
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_ = rows.indptr
    lp.a_matrix_.index_ = rows.indices
    lp.a_matrix_.value_ = rows.data
    lower = p_mat.T.tocsc()  # OSQP's upper triangle, transposed = HiGHS's lower triangle
    lower.sort_indices()
    hess = highspy.HighsHessian()
    hess.dim_ = n
    hess.format_ = highspy.HessianFormat.kTriangular
    hess.start_ = lower.indptr
    hess.index_ = lower.indices
    hess.value_ = lower.data
    model = highspy.HighsModel()
    model.lp_ = lp
    model.hessian_ = hess
    t0 = time.perf_counter()
    h.passModel(model)
    h.run()
    wall = time.perf_counter() - t0
    status = h.modelStatusToString(h.getModelStatus())
    return wall, float(h.getInfo().objective_function_value), status


def scenario(cfg, net, n_cycles: int, rng):
    """Inputs of successive cycles, with the battery SoC following the decisions."""
    res = cfg.resources
    level = 0.8 * sum(ld.p_peak_kw for ld in res.loads) + 60.0  # 80 kW on the ELL
    plan = PlanView(t0=T0.replace(hour=0), dt_s=300.0,
                    p_dp_kw=level * (1.0 + 0.5 * np.sin(np.arange(288) / 288 * 2 * np.pi)))
    soc = {b.id: 0.5 for b in res.bess}
    plugs = [f"{e.id}/{p.id}" for e in res.evcs for p in e.plugs]
    sessions = {k: None for k in plugs}
    p_ev = {k: 0.0 for k in plugs}
    e_slot, slot = 0.0, None
    for c in range(n_cycles):
        t = T0 + dt.timedelta(seconds=30 * c)
        for k in plugs:  # EVs arrive and leave
            if sessions[k] is None and rng.uniform() < 0.03:
                sessions[k] = (t + dt.timedelta(seconds=float(rng.uniform(900, 3 * 3600))),
                               float(rng.uniform(5, 40)))
            elif sessions[k] is not None and t >= sessions[k][0]:
                sessions[k] = None
        p = np.zeros(net.n_bus)
        q = np.zeros(net.n_bus)
        h = c / 120.0
        for ld in res.loads:
            p[net.resource_bus[ld.id]] += ld.p_peak_kw * (0.6 + 0.2 * np.sin(h))
            q[net.resource_bus[ld.id]] += 0.1 * ld.p_peak_kw
        for pv in res.pv:
            p[net.resource_bus[pv.id]] -= pv.kwp * (0.5 + 0.3 * np.cos(3 * h))
        plug_in = {}
        for e in res.evcs:
            for pl in e.plugs:
                k = f"{e.id}/{pl.id}"
                s = sessions[k]
                plug_in[k] = None if s is None else PlugInput(
                    connected=True, p_kw=p_ev[k], limit_kw=p_ev[k], departure=s[0],
                    e_need_kwh=s[1])
                p[net.resource_bus[e.id]] += p_ev[k] if s is not None else 0.0
        bess_in = {b.id: BessInput(soc=soc[b.id]) for b in res.bess}
        cur = plan.slot_at(t)
        if cur != slot:
            slot, e_slot = cur, 0.0
        yield MpcInputs(t=t, plan=plan, e_slot_kwh=e_slot, bess=bess_in, plugs=plug_in,
                        grid=estimate_at(net, p, q, t))
        dec = yield
        if dec is not None and dec.ok:
            for b in res.bess:
                pb = dec.bess.get(b.id, (0.0, 0.0))[0]
                soc[b.id] = float(np.clip(soc[b.id] + pb * 30 / 3600 / b.e_kwh, 0, 1))
            for e in res.evcs:
                for pl, u in dec.limits_kw.get(e.id, {}).items():
                    p_ev[f"{e.id}/{pl}"] = u
                    if sessions[f"{e.id}/{pl}"] is not None:
                        dep, need = sessions[f"{e.id}/{pl}"]
                        sessions[f"{e.id}/{pl}"] = (dep, max(0.0, need - u * 30 / 3600))
            e_slot += float(dec.p_gcp_kw[0]) * 30 / 3600


#: (label, MpcOptions overrides, warm) of the solvers compared; the first is production
SOLVERS = (("PIQP update (production)", {"solver": "piqp"}, True),
           ("PIQP set-up each cycle", {"solver": "piqp"}, False),
           ("OSQP warm", {"solver": "osqp"}, True),
           ("OSQP cold", {"solver": "osqp"}, False))


def run(name: str, cfg, n_cycles: int, seed: int = 0, solvers=SOLVERS, highs_every: int = 1,
        progress=None) -> dict:
    """Every solver of ``solvers`` and HiGHS on the same ``n_cycles`` cycles.

    The sequence follows the first solver's decisions; HiGHS solves every ``highs_every``-th
    cycle's QP (exported by the first solver). ``progress(done, total)`` after each cycle.
    """
    net = build_network(cfg)
    mpcs = [Mpc(cfg, net, MpcOptions.from_config(cfg, time_limit_s=30.0, **over))
            for _, over, _ in solvers]
    rng = np.random.default_rng(seed)
    out = {label: {"step": [], "solver": [], "iter": [], "gap": []} for label, _, _ in solvers}
    out["HiGHS QP"] = {"step": [], "solver": [], "iter": [], "gap": []}
    status: dict[str, dict[str, int]] = {label: {} for label in out}
    gen = scenario(cfg, net, n_cycles, rng)
    inp = next(gen)
    c = 0
    while True:
        decisions = [m.step(inp, warm=w) for m, (_, _, w) in zip(mpcs, solvers, strict=True)]
        h_obj = None
        if c % highs_every == 0:
            hw, h_obj, hst = highs_solve(mpcs[0].last_problem, mpcs[0].n_var)
            out["HiGHS QP"]["step"].append(hw * 1000.0)
            out["HiGHS QP"]["solver"].append(hw * 1000.0)
            status["HiGHS QP"][hst] = status["HiGHS QP"].get(hst, 0) + 1
            if hst != "Optimal":
                h_obj = None
        for (label, _, _), d in zip(solvers, decisions, strict=True):
            r = out[label]
            r["step"].append(d.stats.solve_ms)
            r["solver"].append(d.stats.solver_ms if d.stats.solver_ms is not None else np.nan)
            r["iter"].append(d.stats.iterations or 0)
            if d.ok and h_obj is not None:
                r["gap"].append((d.stats.objective - h_obj) / max(1.0, abs(h_obj)))
            status[label][d.status] = status[label].get(d.status, 0) + 1
        c += 1
        if progress is not None:
            progress(c, n_cycles)
        next(gen)
        try:
            inp = gen.send(decisions[0])
        except StopIteration:
            break
    return {"name": name, "n_var": mpcs[0].n_var, "n_con": mpcs[0].n_con, "cycles": n_cycles,
            "status": status,
            "rows": {k: {f: np.asarray(v, float) for f, v in r.items()} for k, r in out.items()}}


def _rows(r: dict) -> list[list[str]]:
    """Table rows of one network: median/p99/max of step and solver time, iterations, the
    relative objective gap to HiGHS, the ratio of HiGHS's median to this solver's."""
    highs = np.median(r["rows"]["HiGHS QP"]["solver"])
    rows = []
    for label, x in r["rows"].items():
        step, sol = x["step"], x["solver"]
        gap = (f"{np.max(np.abs(x['gap'])):.1e}" if x["gap"].size else
               ("0 (reference)" if label == "HiGHS QP" else "-"))
        rows.append([r["name"], label, str(step.size), f"{np.median(step):.1f}",
                     f"{np.percentile(step, 99):.1f}", f"{np.max(step):.1f}",
                     f"{np.median(sol):.1f}",
                     f"{np.median(x['iter']):.0f}-{np.max(x['iter']):.0f}" if x["iter"].size
                     else "-", gap, f"{highs / np.median(step):.2f}"])
    return rows


HEADER = ["network", "solver", "cycles", "step median ms", "step p99 ms", "step max ms",
          "solver median ms", "iterations median-max", "max objective gap to HiGHS",
          "HiGHS / this (median)"]

def _progress(name: str):
    def show(done: int, total: int) -> None:
        if done == total or done % 10 == 0:
            print(f"  {name}: {done}/{total} cycles", file=sys.stderr, flush=True)
    return show


#: Targets of the scaling issue: production step p99 per network [ms], and the per-plug
#: median cost of the largest network at most this many times the ELL's.
TARGETS_P99_MS = {"ELL": 100.0, "ELL x4": 300.0, "campus": 1000.0}
PER_PLUG_RATIO_MAX = 3.0

SCALING_HEADER = ["network", "plugs", "BESS", "variables", "constraints", "solver", "cycles",
                  "median ms", "p99 ms", "median ms per plug", "per plug / ELL's"]


def networks(args) -> list[tuple[str, object, int, tuple]]:
    """(name, site, cycles, solvers) of the scaling runs: the ELL and the campus, each as it
    is and with its resources replicated."""
    ell = load_config(CONFIG_DIR / "ell.yaml")
    campus = load_config(CONFIG_DIR / "campus.yaml")
    big = (SOLVERS[0], SOLVERS[2])  # production and OSQP warm; HiGHS beside them
    return [("ELL", ell, args.cycles, SOLVERS),
            ("ELL x4", scaled_config(ell, 4), args.cycles_x4, big),
            ("campus", campus, args.cycles_campus, big),
            ("campus x2", scaled_config(campus, 2), args.cycles_campus_x2, big)]


def _n_plugs(cfg) -> int:
    return sum(len(st.plugs) for st in cfg.resources.evcs)


def scaling_rows(results, sites) -> list[list[str]]:
    """Per network and solver: median and p99 of the step, the median per plug, and that
    per-plug cost against the same solver's on the ELL."""
    base: dict[str, float] = {}
    rows = []
    for r, cfg in zip(results, sites, strict=True):
        n = _n_plugs(cfg)
        for label, x in r["rows"].items():
            step = x["step"]
            per = float(np.median(step)) / n
            base.setdefault(label, per)
            rows.append([r["name"], str(n), str(len(cfg.resources.bess)), str(r["n_var"]),
                         str(r["n_con"]), label, str(step.size), f"{np.median(step):.1f}",
                         f"{np.percentile(step, 99):.1f}", f"{per:.2f}",
                         f"{per / base[label]:.2f}"])
    return rows


def plot_scaling(results, sites, path) -> None:
    """Median and p99 step time against the number of plugs, per solver (log-log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    labels = sorted({lab for r in results for lab in r["rows"]},
                    key=lambda lab: list(results[0]["rows"]).index(lab)
                    if lab in results[0]["rows"] else 99)
    for k, label in enumerate(labels):
        pts = [(_n_plugs(cfg), np.median(r["rows"][label]["step"]),
                np.percentile(r["rows"][label]["step"], 99))
               for r, cfg in zip(results, sites, strict=True) if label in r["rows"]]
        if not pts:
            continue
        n, med, p99 = (np.array(v) for v in zip(*pts, strict=True))
        color = f"C{k}"
        ax.plot(n, med, "o-", color=color, label=f"{label}: median")
        ax.plot(n, p99, "^--", color=color, alpha=0.6, label=f"{label}: p99")
    for r, cfg in zip(results, sites, strict=True):
        ax.annotate(r["name"], (_n_plugs(cfg), np.median(r["rows"][SOLVERS[0][0]]["step"])),
                    textcoords="offset points", xytext=(4, -12), fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("charging plugs of the site")
    ax.set_ylabel("MPC step per 30-s cycle [ms]")
    ax.set_title("Real-time MPC cost against the site's size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=120, help="MPC cycles on ELL")
    ap.add_argument("--cycles-x4", type=int, default=30, help="MPC cycles on ELL x4")
    ap.add_argument("--cycles-campus", type=int, default=20, help="MPC cycles on the campus")
    ap.add_argument("--cycles-campus-x2", type=int, default=6,
                    help="MPC cycles on the campus x2")
    ap.add_argument("--skip-e2e", action="store_true", help="no end-to-end latency section")
    ap.add_argument("--e2e-cycles", type=int, default=60, help="end-to-end cycles")
    ap.add_argument("--markdown", metavar="FILE",
                    help="also write the tables as markdown (docs/benchmarks/mpc.md) and the "
                    "scaling plot beside it (mpc-scaling.png)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    runs = [n for n in networks(args) if n[2] > 0]
    results, sites = [], []
    for name, cfg, cycles, solvers in runs:
        results.append(run(name, cfg, cycles, solvers=solvers, progress=_progress(name)))
        sites.append(cfg)
    rows = [row for r in results for row in _rows(r)]
    for r in results:
        print(f"{r['name']}: {r['n_var']} variables, {r['n_con']} constraints, "
              f"{r['cycles']} cycles; status {r['status']}")
    _print(HEADER, rows)
    scaling = scaling_rows(results, sites)
    print()
    _print(SCALING_HEADER, scaling)
    ok = True
    prod = SOLVERS[0][0]
    for r in results:
        target = TARGETS_P99_MS.get(r["name"])
        if target is None:
            continue
        p99 = float(np.percentile(r["rows"][prod]["step"], 99))
        ok &= p99 < target
        print(f"{r['name']} production step p99 {p99:.1f} ms, target < {target:g} ms: "
              f"{'PASS' if p99 < target else 'FAIL'}")
    if len(results) > 1:
        per = [float(np.median(r["rows"][prod]["step"])) / _n_plugs(c)
               for r, c in zip(results, sites, strict=True)]
        ratio = per[-1] / per[0]
        ok &= ratio <= PER_PLUG_RATIO_MAX
        print(f"per-plug median cost, {results[-1]['name']} / {results[0]['name']}: "
              f"{ratio:.2f}, target <= {PER_PLUG_RATIO_MAX:g}: "
              f"{'PASS' if ratio <= PER_PLUG_RATIO_MAX else 'FAIL'} "
              f"({time.perf_counter() - t0:.0f} s)")
    e2e = None
    if not args.skip_e2e:
        from benchmarks import e2e as e2e_bench

        e2e = e2e_bench.run(args.e2e_cycles)
        e2e_bench.print_rows(e2e)
        ok = ok and e2e_bench.passed(e2e)
    if args.markdown:
        from pathlib import Path

        from benchmarks._markdown import write_table

        cmd = "python -m benchmarks.mpc" + "".join(
            f" --{k.replace('_', '-')} {v}" for k, v in vars(args).items()
            if k.startswith("cycles") and v != ap.get_default(k))
        png = Path(args.markdown).with_name("mpc-scaling.png")
        plot_scaling(results, sites, png)
        write_table(args.markdown, "MPC cost against the site's size", cmd, SCALING_HEADER,
                    scaling, [
                        f"![MPC step time against the number of plugs]({png.name})",
                        "per plug = the median step divided by the site's plugs; the ratio "
                        "compares it with the same solver's on the ELL.",
                        "x4 / x2: every BESS and charging station of the site replicated on "
                        "other LV buses (benchmarks.mpc.scaled_config)."])
        write_table(args.markdown, "MPC solve time per cycle", cmd, HEADER, rows, [
            "step = the whole Mpc.step (LOPF linearization at the estimate, assembly, solve, "
            "set-points); solver = the solver's own run time; HiGHS solves the QP the "
            "production solver exported in the same cycle (fresh model each cycle).",
            "objective gap = (objective - HiGHS objective) / max(1, |HiGHS objective|), "
            "largest magnitude over the cycles.",
            "the scenario: load and PV drift, EVs arrive and leave at random (seeded), the "
            "BESS SoC integrates the production decisions, 30 s apart."], append=True)
        if e2e is not None:
            e2e_bench.write_markdown(args.markdown, e2e, append=True)
    return 0 if ok else 1


def _print(header, rows) -> None:
    widths = [max(len(header[i]), *(len(row[i]) for row in rows)) for i in range(len(header))]
    for row in [header, *rows]:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())


if __name__ == "__main__":
    raise SystemExit(main())
