"""Wall time of the day-ahead scenario LP: monolithic HiGHS simplex vs IPM + exact certificate.

Synthetic ELL-like copper-plate instances (``tests/support/synth.py``, T = 288 slots) with
the objective weights of ``config/ell.yaml``.
Run: ``python -m benchmarks.dayahead_lp [S ...]`` (default 25 75 125 250); the monolithic
solve is only run where it is affordable (S <= 25).
"""

from __future__ import annotations

import sys
import time

from evdispatch.controller.config import load_config
from evdispatch.controller.dayahead.problem import Alphas, solve
from evdispatch.controller.paths import CONFIG_DIR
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
        rows = [run(S, "decomposed")]
        if S <= MONOLITHIC_MAX_S:
            rows.append(run(S, "monolithic"))
        for r in rows:
            ratio = ""
            if len(rows) == 2 and r is rows[1]:
                ratio = f"{rows[1]['wall_s'] / rows[0]['wall_s']:.1f}"
            print(f"{r['S']:>4} {r['method']:<30} {r['build_s']:>8.2f} {r['solve_s']:>8.2f} "
                  f"{r['wall_s']:>8.2f} {r['iterations']:>6} {r['gap']:>9.1e} "
                  f"{r['objective']:>14.6f} {ratio:>8}", flush=True)


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [25, 75, 125, 250])
