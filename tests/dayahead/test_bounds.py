"""The interior point's dual bound (weak duality, no solve) and the certificate that uses it."""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import replace

import numpy as np
import pytest

from evdispatch.controller.dayahead.lp import certify, solve, solve_monolithic
from evdispatch.controller.dayahead.lp.interior import dual_bound, ipm, stacked_problem
from tests.support.synth import synthetic_data

T = 48


@pytest.fixture(scope="module")
def instance():
    data = synthetic_data(S=5, T=T, seed=1)
    return data, solve_monolithic(data)


def test_dual_bound_is_a_lower_bound_for_any_duals(instance):
    data, ref = instance
    lp, _, _ = stacked_problem(data)
    status, _x, y, _n = ipm(lp, 1e-6)
    assert status == "Solved"
    near = dual_bound(lp, y)
    # the interior point's duals: a valid bound of the FULL LP (the stacked LP lacks the lazy
    # rows), and close to its optimum (1e-6: HiGHS' own feasibility tolerance in ``ref``)
    assert near <= ref.objective * (1 + 1e-6)
    assert near >= ref.objective - 1e-4 * abs(ref.objective)
    # weak duality holds for any duals, however far from optimal
    rng = np.random.default_rng(0)
    for scale in (1e-3, 1e-1, 10.0):
        far = dual_bound(lp, y + scale * rng.standard_normal(y.size))
        assert far <= ref.objective * (1 + 1e-6)
        assert far < near


def test_certificate_from_the_dual_bound_is_the_exact_one(instance):
    data, ref = instance
    point = solve(data, method="interior", certify=False, ipm_tol=1e-6)
    assert np.isfinite(point.stats.lower_bound)
    fast = certify(data, point)
    # the same point without its bound: the certificate solves every priced scenario LP
    slow = certify(data, replace(point, stats=replace(point.stats, lower_bound=np.nan)))
    assert fast.objective == slow.objective
    assert np.array_equal(fast.p_disp_kw, slow.p_disp_kw)
    assert fast.objective == pytest.approx(ref.objective, rel=1e-5)
    for sol in (fast, slow):
        assert sol.stats.status == "Optimal"
        assert sol.stats.lower_bound <= ref.objective * (1 + 1e-6)
        assert sol.stats.gap_rel <= 1e-4
    # the bound closed the gap: each scenario LP solved once (plus its lazy-row rounds)
    assert fast.stats.lower_bound == point.stats.lower_bound
    assert fast.stats.n_subsolves < slow.stats.n_subsolves
    assert not mp.active_children()
