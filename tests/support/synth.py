"""Synthetic ELL-like day-ahead inputs for tests (no grid package, no forecasts needed)."""

from __future__ import annotations

import numpy as np

from evdispatch.controller.dayahead.lp import (
    Alphas,
    BessParams,
    EvcsParams,
    EvWindow,
    GridModel,
    ProblemData,
)


def synthetic_data(S=6, T=288, seed=0, n_ev_scen=None, **kw) -> ProblemData:
    """A copper-plate ELL-like day: 2 BESS, 2 EVCS, load - PV scenarios, EV sessions."""
    rng = np.random.default_rng(seed)
    dt_s = 86400 / T
    t_h = np.arange(T) * dt_s / 3600
    base = 20 + 10 * np.exp(-((t_h - 12) ** 2) / 18)  # office load
    pv_shape = np.clip(np.sin((t_h - 6) / 14 * np.pi), 0, None)
    p = np.empty((S, T))
    for s in range(S):
        pv = 40 * rng.uniform(0.3, 1.0) * pv_shape
        p[s] = base * rng.uniform(0.8, 1.2) - pv + rng.normal(0, 1.5, T)
    q = 0.2 * np.abs(p)
    grid = GridModel.lossless(p, q, n_c=2)
    bess = [
        BessParams("BESS1", 0, 300.0, 150.0, 0.1, 0.9, 0.5),
        BessParams("BESS2", 1, 25.0, 25.0, 0.1, 0.9, 0.5),
    ]
    evcs = [EvcsParams("EVCS1", 0, 172.5, 2, 2), EvcsParams("EVCS2", 1, 44.0, 2, 2)]
    n_ev_scen = n_ev_scen or S
    ev_sc = []
    for _e in range(n_ev_scen):
        sess = []
        for st, (pmax, n_sess, stay_h) in enumerate(((150.0, 4, 0.6), (22.0, 3, 5.0))):
            for plug_i in range(2):
                k = int(rng.integers(0, T // 6))
                for _j in range(n_sess // 2 + 1):
                    k0 = k + int(rng.integers(6, 60))
                    k1 = min(k0 + max(2, int(stay_h * 12 * rng.uniform(0.5, 1.5))), T)
                    if k0 >= T - 2:
                        break
                    e = float(rng.uniform(40, 80))
                    soc0 = float(rng.uniform(0.1, 0.5))
                    sess.append(EvWindow(st, f"P{plug_i}", k0, k1, np.full(k1 - k0, pmax), e, soc0,
                                         min(soc0 + 0.4, 0.95)))
                    k = k1
        ev_sc.append(sess)
    ev = [ev_sc[s % n_ev_scen] for s in range(S)]
    opts = dict(dt_s=dt_s, weights=np.full(S, 1.0 / S), alphas=Alphas(), bess=bess, evcs=evcs,
                ev=ev, grid=grid)
    opts.update(kw)
    return ProblemData(**opts)
