"""Solve time of the real-time MPC per cycle: OSQP warm vs cold, against HiGHS on the same QP.

A closed sequence of MPC cycles (30 s apart) on the ELL site and on the same network with
4x the controllable resources (every BESS and EVCS replicated four times on other buses):
load and PV drift, EVs come and go, the battery SoC integrates the decisions. Each cycle
is solved by three solvers on the SAME problem data:

- ``osqp warm``: the production path, :meth:`Mpc.step` (LOPF linearization + update of the
  fixed-pattern QP + warm-started OSQP);
- ``osqp cold``: the same with the solver started from zero;
- ``highs``: HiGHS's QP solver on the exported matrices of that cycle (``Mpc.last_problem``;
  model passed fresh each cycle), as the named peer.

Times are wall times per cycle; ``step`` includes the linearization and the assembly,
``solver`` only the solver's own run time. Run: ``python -m benchmarks.mpc [--cycles N]
[--markdown]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import time

import numpy as np

from evdispatch.controller.config import load_config
from evdispatch.controller.grid.network import build_network
from evdispatch.controller.paths import CONFIG_DIR
from evdispatch.controller.realtime.estimator import exact_estimate
from evdispatch.controller.realtime.mpc import Mpc, MpcOptions
from evdispatch.controller.realtime.types import (
    BessInput,
    GridEstimate,
    MpcInputs,
    PlanView,
    PlugInput,
)

T0 = dt.datetime(2016, 6, 16, 8, 0, tzinfo=dt.UTC)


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


def highs_solve(problem, n_box: int) -> tuple[float, float, str]:
    """Solve the exported QP with HiGHS: (wall s, objective, status)."""
    import highspy

    p_mat, q, a_mat, lo, hi = problem
    a = a_mat.tocsr()
    n = a.shape[1]
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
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
    plan = PlanView(t0=T0.replace(hour=0), dt_s=300.0,
                    p_dp_kw=80.0 + 40.0 * np.sin(np.arange(288) / 288 * 2 * np.pi))
    res = cfg.resources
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


def run(name: str, cfg, n_cycles: int, seed: int = 0) -> dict:
    net = build_network(cfg)
    opts = MpcOptions.from_config(cfg, time_limit_s=30.0)
    warm, cold = Mpc(cfg, net, opts), Mpc(cfg, net, opts)
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("warm_step", "warm_solver", "warm_iter", "cold_step", "cold_solver",
                           "cold_iter", "highs", "obj_gap")}
    status = {"osqp": {}, "highs": {}}
    gen = scenario(cfg, net, n_cycles, rng)
    inp = next(gen)
    while True:
        d = warm.step(inp, warm=True)
        dc = cold.step(inp, warm=False)
        hw, hobj, hst = highs_solve(cold.last_problem, cold.n_var)
        out["warm_step"].append(d.stats.solve_ms)
        out["warm_iter"].append(d.stats.iterations or 0)
        out["cold_step"].append(dc.stats.solve_ms)
        out["cold_iter"].append(dc.stats.iterations or 0)
        out["warm_solver"].append(d.stats.solver_ms or np.nan)
        out["cold_solver"].append(dc.stats.solver_ms or np.nan)
        out["highs"].append(hw * 1000.0)
        if dc.ok and hst == "Optimal":
            out["obj_gap"].append(abs(dc.stats.objective - hobj) / max(1.0, abs(hobj)))
        status["osqp"][d.status] = status["osqp"].get(d.status, 0) + 1
        status["highs"][hst] = status["highs"].get(hst, 0) + 1
        next(gen)
        try:
            inp = gen.send(d)
        except StopIteration:
            break
    return {"name": name, "n_var": warm.n_var, "n_con": warm.n_con, "cycles": n_cycles,
            "status": status, **{k: np.asarray(v, float) for k, v in out.items()}}


def _fmt(r: dict) -> list[tuple[str, str, str, str, str]]:
    def q(a):
        return f"{np.median(a):.1f}", f"{np.percentile(a, 99):.1f}"

    rows = []
    for label, key, it in (("OSQP warm (step)", "warm_step", "warm_iter"),
                           ("OSQP warm (solver)", "warm_solver", "warm_iter"),
                           ("OSQP cold (step)", "cold_step", "cold_iter"),
                           ("OSQP cold (solver)", "cold_solver", "cold_iter"),
                           ("HiGHS QP (solver)", "highs", None)):
        med, p99 = q(r[key])
        iters = f"{np.median(r[it]):.0f}" if it else "-"
        rows.append((label, med, p99, iters, f"{np.median(r['highs']) / np.median(r[key]):.2f}"))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=120, help="MPC cycles per network")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table")
    args = ap.parse_args(argv)
    cfg = load_config(CONFIG_DIR / "ell.yaml")
    results = [run("ELL", cfg, args.cycles), run("ELL x4 resources", scaled_config(cfg, 4),
                                                 args.cycles)]
    for r in results:
        head = (f"{r['name']}: {r['n_var']} variables, {r['n_con']} constraints, "
                f"{r['cycles']} cycles; status {r['status']}; "
                f"OSQP-HiGHS objective gap median {np.median(r['obj_gap']):.1e}")
        if args.markdown:
            print(f"\n**{head}**\n")
            print("| solver | median ms | p99 ms | median iterations | HiGHS / this (median) |")
            print("|---|---:|---:|---:|---:|")
            for row in _fmt(r):
                print("| " + " | ".join(row) + " |")
        else:
            print(head)
            print(f"  {'solver':<20} {'median ms':>10} {'p99 ms':>10} {'iter':>6} {'HiGHS/x':>8}")
            for row in _fmt(r):
                print(f"  {row[0]:<20} {row[1]:>10} {row[2]:>10} {row[3]:>6} {row[4]:>8}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
