"""Load-flow and sensitivity benchmark: evdispatch's grid math against pandapower's runpp.

Prints, for the ELL network (config/ell.yaml) and pandapower's 116-bus Kerber "Dorfnetz"
(converted to our configuration model), the median wall time of ONE load flow of ours and
of ``pandapower.runpp`` measured in the same run, and their ratio; the dense vs sparse
batched paths; and the time to compute the sensitivity coefficients of 288 x 75 operating
points (one day of 5-min slots x 75 scenarios). Targets: ours >= 10x faster than runpp on
ELL; 288 x 75 sensitivity sets in < 2 s.

Run: ``python -m benchmarks.loadflow [--quick]`` (needs pandapower: the ``bench`` extra).
The pandapower network is built from the same configuration by the test helper
``tests/support/grid.py`` (same element models: pi lines, trafos without
magnetizing branch).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from evdispatch.controller.config import load_config
from evdispatch.controller.grid import sensitivity
from evdispatch.physics import loadflow
from evdispatch.physics.network import build_network, nominal_injections
from tests.support.grid import kerber_dorfnetz_cfg, to_pandapower

REPO = Path(__file__).resolve().parents[1]


def _median_s(fn, repeat: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _wall_cpu(fn):
    """((wall s, process cpu s), result) of one call; cpu < wall when the cores are shared."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return (time.perf_counter() - t0, time.process_time() - c0), out


#: Rows of the --markdown table: what, ours, peer, ratio.
TABLE: list[list[str]] = []


def _bench_network(name, cfg, p, q, repeat_ours, repeat_pp):
    import pandapower as pp

    net = build_network(cfg)
    ppnet = to_pandapower(cfg, p, q)

    def ours():
        res = loadflow.solve(net, p, q)
        assert res.converged

    def theirs():
        pp.runpp(ppnet, trafo_model="pi", init="flat", tolerance_mva=1e-8, numba=False)

    t_ours = _median_s(ours, repeat_ours)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t_pp = _median_s(theirs, repeat_pp)
    dv = np.abs(loadflow.solve(net, p, q).v_pu - ppnet.res_bus.vm_pu.to_numpy()).max()
    print(
        f"{name:<22} n_bus={net.n_bus:<4} one load flow: ours {t_ours * 1e3:8.3f} ms, "
        f"pandapower runpp {t_pp * 1e3:8.2f} ms, ratio {t_pp / t_ours:6.1f}x "
        f"(max |dV| {dv:.1e} pu)"
    )
    TABLE.append([f"{name}: one load flow ({net.n_bus} buses)", f"{t_ours * 1e3:.3f} ms",
                  f"pandapower runpp {t_pp * 1e3:.2f} ms", f"{t_pp / t_ours:.1f}x"])
    return net


def _bench_batch(name, net, p, q, k):
    rng = np.random.default_rng(0)
    pb = p * rng.uniform(0.5, 1.2, (k, net.n_bus))
    qb = q * rng.uniform(0.5, 1.2, (k, net.n_bus))
    out = []
    for method in ("dense", "sparse"):
        t = _median_s(lambda m=method: loadflow.solve(net, pb, qb, method=m), 3)
        out.append(f"{method} {t * 1e3:8.1f} ms ({t / k * 1e6:6.1f} us/point)")
    print(f"{name:<22} batch of {k} load flows: " + ", ".join(out))
    dense, sparse = (" ".join(o.split(" (")[0].split()) for o in out)
    TABLE.append([f"{name}: batch of {k} load flows", dense, sparse, ""])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--markdown", metavar="FILE", help="also write the table as markdown "
                    "(e.g. docs/benchmarks/loadflow.md)")
    args = ap.parse_args(argv)
    rep_ours, rep_pp = (50, 5) if args.quick else (300, 30)
    numba = importlib.util.find_spec("numba") is not None
    print(f"pandapower runpp with numba={'on' if numba else 'off (not installed)'}")

    ell_cfg = load_config(REPO / "config" / "ell.yaml")
    ell = build_network(ell_cfg)
    p_ell, q_ell = nominal_injections(ell_cfg, ell)
    q_ell = q_ell + 0.2 * np.abs(p_ell)
    _bench_network("ELL (config/ell.yaml)", ell_cfg, p_ell, q_ell, rep_ours, rep_pp)
    k_cfg, p_k, q_k = kerber_dorfnetz_cfg()
    kerber = _bench_network("Kerber Dorfnetz", k_cfg, p_k, q_k + 0.3 * p_k, rep_ours, rep_pp)

    _bench_batch("ELL", ell, p_ell, q_ell, 1000)
    _bench_batch("Kerber Dorfnetz", kerber, p_k, q_k + 0.3 * p_k, 200)

    rng = np.random.default_rng(1)
    shape = (288, 75, ell.n_bus)
    pb = p_ell * rng.uniform(0.0, 1.2, shape)
    qb = q_ell * rng.uniform(0.0, 1.2, shape)
    (t_lf, c_lf), res = _wall_cpu(lambda: loadflow.solve(ell, pb, qb))
    assert res.converged.all()
    runs = [_wall_cpu(lambda: sensitivity.compute(ell, res.v))[0] for _ in range(3)]
    t_sens, c_sens = sorted(runs)[1]
    print(
        f"ELL 288 x 75 = {288 * 75} operating points: load flows {t_lf:.2f} s "
        f"(cpu {c_lf:.2f} s), sensitivity coefficients {t_sens:.2f} s (cpu {c_sens:.2f} s; "
        "target < 2 s)"
    )
    vk = loadflow.solve(kerber, p_k * rng.uniform(0.0, 1.2, (288, kerber.n_bus)), q_k).v
    (t_k, c_k), _ = _wall_cpu(lambda: sensitivity.compute(kerber, vk))
    print(
        f"Kerber Dorfnetz 288 operating points: sensitivity coefficients {t_k:.2f} s "
        f"(cpu {c_k:.2f} s)"
    )
    print(f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    TABLE.append([f"ELL: sensitivities of {288 * 75} operating points", f"{t_sens:.2f} s",
                  "target < 2 s", ""])
    TABLE.append(["Kerber Dorfnetz: sensitivities of 288 operating points", f"{t_k:.2f} s",
                  "", ""])
    if args.markdown:
        from benchmarks._markdown import write_table

        write_table(args.markdown, "Load flow and sensitivities",
                    "python -m benchmarks.loadflow" + (" --quick" if args.quick else ""),
                    ["case", "evdispatch", "peer", "ratio"], TABLE,
                    [f"pandapower numba {'on' if numba else 'off'}; medians of "
                     f"{rep_ours} (ours) and {rep_pp} (pandapower) runs"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
