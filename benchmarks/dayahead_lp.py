"""Wall time of the day-ahead scenario LP: monolithic HiGHS simplex vs IPM + exact certificate.

Synthetic ELL-like copper-plate instances (``tests/support/synth.py``, T = 288 slots) with
the objective weights of ``config/ell.yaml``.
Run: ``python -m benchmarks.dayahead_lp [S ...]`` (default 25 75 125 250); the monolithic
solve is only run where it is affordable (S <= 25). ``--warm-start``: dual simplex iterations
of a scenario LP started from the basis of a scenario of the same structure against a cold
start (``ScenarioSolver.start_from``). ``--pool``: the cost of the worker pool's start
method (forkserver) against fork. ``--certificate [S]``: the certificate of one interior
point with its lower bound from the point's own dual bound (the default) against the priced
scenario LPs (the previous method, ``use_dual_bound=False``), alternated.
"""

from __future__ import annotations

import sys
import time

from evdispatch.controller.config import load_config
from evdispatch.controller.dayahead.lp import Alphas, solve
from evdispatch.paths import CONFIG_DIR
from tests.support.synth import synthetic_data

MONOLITHIC_MAX_S = 25


def run(S: int, method: str) -> dict:
    alphas = Alphas.of(load_config(CONFIG_DIR / "ell.yaml").dayahead.weights)  # the shipped
    data = synthetic_data(S=S, T=288, seed=0, alphas=alphas)
    t0 = time.perf_counter()
    sol = solve(data, method=method)
    wall = time.perf_counter() - t0
    st = sol.stats
    return dict(S=S, method=st.method, wall_s=wall, build_s=st.build_s, solve_s=st.solve_s,
                iterations=st.iterations, gap=st.gap_rel, objective=sol.objective)


def main(sizes):
    head = (f"{'S':>4} {'method':<30} {'build s':>8} {'solve s':>8} {'wall s':>8} {'iter':>6} "
            f"{'gap':>9} {'objective':>14} {'mono/dec':>8}")
    print(head)
    for S in sizes:
        rows = [run(S, "interior")]
        if S <= MONOLITHIC_MAX_S:
            rows.append(run(S, "monolithic"))
        for r in rows:
            ratio = ""
            if len(rows) == 2 and r is rows[1]:
                ratio = f"{rows[1]['wall_s'] / rows[0]['wall_s']:.1f}"
            print(f"{r['S']:>4} {r['method']:<30} {r['build_s']:>8.2f} {r['solve_s']:>8.2f} "
                  f"{r['wall_s']:>8.2f} {r['iterations']:>6} {r['gap']:>9.1e} "
                  f"{r['objective']:>14.6f} {ratio:>8}", flush=True)


def warm_start(S: int = 8, T: int = 288) -> None:
    """Simplex iterations of the first solve of scenarios 1..S-1 (one EV scenario, so one
    structure), cold and from scenario 0's optimal basis, at the middle of the plan's box."""
    import numpy as np

    from evdispatch.controller.dayahead.lp import ScenarioSolver, p_disp_bounds

    data = synthetic_data(S=S, T=T, seed=2, n_ev_scen=1)
    p = 0.5 * np.add(*p_disp_bounds(data))
    first = ScenarioSolver(data, 0)
    first.solve(p)
    cold, warm = [], []
    for s in range(1, S):
        c, w = ScenarioSolver(data, s), ScenarioSolver(data, s)
        w.start_from(first.first_basis)
        c.solve(p)
        w.solve(p)
        cold.append(c.h.getInfo().simplex_iteration_count)
        warm.append(w.h.getInfo().simplex_iteration_count)
    print(f"first solve of a scenario LP (T = {T}), median of {S - 1}: cold "
          f"{np.median(cold):.0f} dual simplex iterations, warm from a same-structure basis "
          f"{np.median(warm):.0f}: ratio {np.median(cold) / max(np.median(warm), 1):.1f}x")


def pool_start(S: int = 15, T: int = 288, repeat: int = 5) -> None:
    """Wall time to start two scenario-LP workers and get their first certificate back, with
    the pool's start method (forkserver) against fork, alternated, median of ``repeat`` each;
    the forkserver's own start (once per process) is timed apart."""
    import multiprocessing as mp

    import numpy as np

    from evdispatch.controller.dayahead.lp import scenario
    from evdispatch.controller.dayahead.lp.block import build_block

    data = synthetic_data(S=S, T=T, seed=0)
    blocks = [build_block(data, s) for s in range(S)]
    p = np.zeros(T)
    mu = np.zeros((S, T))
    methods = {"forkserver": scenario._context, "fork": lambda: mp.get_context("fork")}

    def once(ctx) -> float:
        saved = scenario._context
        scenario._context = ctx
        try:
            t0 = time.perf_counter()
            with scenario.ScenarioPool(data, 2, None, blocks) as pool:
                pool.certify(p, mu, p, p)
            return time.perf_counter() - t0
        finally:
            scenario._context = saved

    first = once(methods["forkserver"])
    walls = {k: [] for k in methods}
    for _ in range(repeat):
        for name, ctx in methods.items():
            walls[name].append(once(ctx))
    med = {k: float(np.median(v)) for k, v in walls.items()}
    print(f"pool of 2 workers, {S} scenarios, start + one certificate, median of {repeat}: "
          f"forkserver {med['forkserver']:.2f} s, fork {med['fork']:.2f} s, ratio "
          f"{med['forkserver'] / med['fork']:.2f}; the first forkserver pool of a process "
          f"(server start included) {first:.2f} s", flush=True)


def certificate(S: int = 75, T: int = 288, repeat: int = 3) -> None:
    """Wall time of ``certify`` of one interior point (tolerance 1e-4, as the plan's certified
    iteration) with the dual bound and with the priced scenario LPs, alternated, median of
    ``repeat`` each (the worker pool's start included in both)."""
    from dataclasses import replace

    import numpy as np

    from evdispatch.controller.dayahead.lp import certify

    alphas = Alphas.of(load_config(CONFIG_DIR / "ell.yaml").dayahead.weights)
    data = synthetic_data(S=S, T=T, seed=0, alphas=alphas)
    point = solve(data, method="interior", certify=False, ipm_tol=1e-4)
    walls = {True: [], False: []}
    out = {}
    for k in range(repeat):
        for dual in ((True, False) if k % 2 == 0 else (False, True)):
            t0 = time.perf_counter()
            # a fresh copy of the point's stats: certify reads, never writes them
            sol = certify(data, replace(point, stats=replace(point.stats)),
                          use_dual_bound=dual)
            walls[dual].append(time.perf_counter() - t0)
            out[dual] = sol
    med = {k: float(np.median(v)) for k, v in walls.items()}
    same = (out[True].objective == out[False].objective
            and np.array_equal(out[True].p_disp_kw, out[False].p_disp_kw))
    print(f"certificate of one interior point, S = {S}, T = {T}, median of {repeat}: dual "
          f"bound {med[True]:.2f} s ({out[True].stats.n_subsolves} scenario solves, gap "
          f"{out[True].stats.gap_rel:.1e}) vs priced scenario LPs {med[False]:.2f} s "
          f"({out[False].stats.n_subsolves} solves, gap {out[False].stats.gap_rel:.1e}): "
          f"ratio {med[False] / med[True]:.2f}x; plan and objective "
          f"{'identical' if same else 'DIFFER'}", flush=True)


if __name__ == "__main__":
    if "--certificate" in sys.argv[1:]:
        rest = [int(a) for a in sys.argv[1:] if a.isdigit()]
        certificate(*rest[:1])
    elif "--pool" in sys.argv[1:]:
        pool_start()
    elif "--warm-start" in sys.argv[1:]:
        warm_start()
    else:
        main([int(a) for a in sys.argv[1:]] or [25, 75, 125, 250])
