"""Load flow against pandapower's runpp on the same networks, and its own contracts."""

from __future__ import annotations

import numpy as np
import pytest

from evdispatch.physics.loadflow import mismatch_kva, solve
from evdispatch.physics.network import build_network, nominal_injections
from tests.support.grid import (
    case33bw_cfg,
    kerber_dorfnetz_cfg,
    meshed_cfg,
    radial_feeder_cfg,
    run_pandapower,
    to_pandapower,
)

V_TOL_PU = 1e-6
P_TOL_KW = 1e-3


def _compare(cfg, p, q, method="auto"):
    net = build_network(cfg)
    res = solve(net, p, q, method=method)
    assert res.converged
    vm, va, p_gcp, q_gcp = run_pandapower(to_pandapower(cfg, p, q))
    np.testing.assert_allclose(res.v_pu, vm, rtol=0, atol=V_TOL_PU)
    np.testing.assert_allclose(res.angle_deg, va, rtol=0, atol=1e-4)
    assert abs(res.p_gcp_kw - p_gcp) < P_TOL_KW
    assert abs(res.q_gcp_kvar - q_gcp) < P_TOL_KW
    return net, res


@pytest.mark.parametrize("method", ["dense", "sparse"])
def test_ell_nominal_equals_pandapower(ell_cfg, method):
    net = build_network(ell_cfg)
    p, q = nominal_injections(ell_cfg, net)
    _, res = _compare(ell_cfg, p, q, method)
    # the nominal case actually loads the network (not a trivial flat profile)
    assert res.v_pu.min() < 0.995
    assert res.p_gcp_kw > 200.0


def test_ell_random_injections_equal_pandapower(ell_cfg):
    net = build_network(ell_cfg)
    rng = np.random.default_rng(1)
    for _ in range(3):
        p = rng.uniform(-60, 160, net.n_bus)
        q = rng.uniform(-40, 60, net.n_bus)
        _compare(ell_cfg, p, q)


@pytest.mark.parametrize("method", ["dense", "sparse"])
def test_case33bw_equals_pandapower(method):
    cfg, p, q = case33bw_cfg()
    assert len(cfg.grid.buses) == 33
    _, res = _compare(cfg, p, q, method)
    # the Baran-Wu feeder's well-known minimum voltage (bus 18): 0.9131 pu
    assert abs(res.v_pu.min() - 0.9131) < 5e-4


def test_meshed_equals_pandapower():
    cfg = meshed_cfg()
    net = build_network(cfg)
    rng = np.random.default_rng(2)
    p = rng.uniform(200, 900, net.n_bus)
    q = rng.uniform(-100, 300, net.n_bus)
    p[net.slack] = q[net.slack] = 0.0
    _compare(cfg, p, q)


def test_meshed_heavily_loaded_near_voltage_limits():
    cfg = meshed_cfg()
    net = build_network(cfg)
    rng = np.random.default_rng(3)
    base = rng.uniform(0.5, 1.0, net.n_bus)
    base[net.slack] = 0.0
    # scale up the load until the lowest voltage is near/below 0.90 pu
    for scale_kw in (4000, 6000, 8000):
        p = base * scale_kw
        q = 0.4 * p
        _, res = _compare(cfg, p, q)
        if res.v_pu.min() < 0.92:
            break
    assert res.v_pu.min() < 0.92


@pytest.mark.slow
def test_case33bw_heavy_load_equals_pandapower():
    cfg, p, q = case33bw_cfg()
    _, res = _compare(cfg, 1.8 * p, 1.8 * q)
    assert res.v_pu.min() < 0.85


def test_batched_equals_single_and_dense_equals_sparse(ell_net):
    rng = np.random.default_rng(4)
    p = rng.uniform(-50, 150, (3, 4, ell_net.n_bus))
    q = rng.uniform(-30, 30, (3, 4, ell_net.n_bus))
    dense = solve(ell_net, p, q, method="dense")
    sparse = solve(ell_net, p, q, method="sparse")
    assert dense.v.shape == (3, 4, ell_net.n_bus)
    assert dense.i_a.shape == (3, 4, ell_net.n_branch)
    assert dense.converged.shape == (3, 4) and dense.converged.all()
    np.testing.assert_allclose(dense.v, sparse.v, atol=1e-12)
    for idx in [(0, 0), (2, 3), (1, 2)]:
        one = solve(ell_net, p[idx], q[idx])
        np.testing.assert_allclose(dense.v[idx], one.v, atol=1e-12)
        np.testing.assert_allclose(dense.p_gcp_kw[idx], one.p_gcp_kw, atol=1e-9)
        np.testing.assert_allclose(dense.i_a[idx], one.i_a, atol=1e-9)


def test_warm_start_takes_fewer_iterations(ell_cfg, ell_net):
    p, q = nominal_injections(ell_cfg, ell_net)
    cold = solve(ell_net, p, q)
    warm = solve(ell_net, p * 1.01, q, v0=cold.v)
    assert warm.converged and warm.iterations < cold.iterations


def test_solution_satisfies_power_flow_and_balance(ell_cfg, ell_net):
    p, q = nominal_injections(ell_cfg, ell_net)
    res = solve(ell_net, p, q)
    assert np.abs(mismatch_kva(ell_net, res.v, p, q)).max() < 1e-6
    # GCP power = sum of loads + losses; losses positive
    assert res.losses_kw > 0
    assert abs(res.p_gcp_kw - (p.sum() + res.losses_kw)) < 1e-6


def test_non_convergence_is_reported_not_raised():
    cfg = radial_feeder_cfg(n_bus=6)
    net = build_network(cfg)
    p = np.full(net.n_bus, 5000.0)  # far beyond the feeder's transfer capacity
    p[net.slack] = 0.0
    ok = np.zeros(net.n_bus)
    batch = solve(net, np.stack([ok, p]), np.zeros((2, net.n_bus)), max_iter=20)
    assert batch.converged.tolist() == [True, False]
    for method in ("dense", "sparse"):
        res = solve(net, p, 0.0 * p, max_iter=20, method=method)
        assert not res.converged


def test_bad_shape_rejected(ell_net):
    with pytest.raises(ValueError, match="n_bus"):
        solve(ell_net, np.zeros(3), np.zeros(3))


@pytest.mark.slow
def test_sparse_path_on_large_network():
    cfg = radial_feeder_cfg(n_bus=120, length_km=0.01)
    net = build_network(cfg)
    rng = np.random.default_rng(5)
    p = rng.uniform(0, 4, (5, net.n_bus))
    p[:, net.slack] = 0
    a = solve(net, p, 0.3 * p, method="sparse")
    b = solve(net, p, 0.3 * p, method="dense")
    assert a.converged.all()
    np.testing.assert_allclose(a.v, b.v, atol=1e-12)
    vm, _, p_gcp, _ = run_pandapower(to_pandapower(cfg, p[0], 0.3 * p[0]))
    np.testing.assert_allclose(a.v_pu[0], vm, atol=V_TOL_PU)
    assert abs(a.p_gcp_kw[0] - p_gcp) < P_TOL_KW


@pytest.mark.slow
@pytest.mark.parametrize("load_scale", [1.0, 2.5])
def test_kerber_dorfnetz_116_buses_equals_pandapower(load_scale):
    cfg, p, q = kerber_dorfnetz_cfg()
    assert len(cfg.grid.buses) >= 100
    _, res = _compare(cfg, load_scale * p, load_scale * q + 0.3 * load_scale * p)
    assert res.v_pu.min() < (0.99 if load_scale == 1 else 0.95)


def test_threaded_batch_equals_single_thread(ell_cfg, ell_net, monkeypatch):
    from evdispatch.physics import loadflow

    p0, q0 = nominal_injections(ell_cfg, ell_net)
    rng = np.random.default_rng(6)
    k = 2 * loadflow._PARALLEL_MIN_POINTS
    p = p0 * rng.uniform(0.0, 1.2, (k, ell_net.n_bus))
    p[7] *= 40  # one point that does not converge must stay flagged in its chunk
    threaded = solve(ell_net, p, q0)
    monkeypatch.setattr(loadflow, "_MAX_WORKERS", 1)
    single = solve(ell_net, p, q0)
    np.testing.assert_array_equal(threaded.converged, single.converged)
    assert not threaded.converged[7] and threaded.converged.sum() == k - 1
    ok = single.converged
    np.testing.assert_allclose(threaded.v[ok], single.v[ok], atol=1e-12)
    np.testing.assert_array_equal(threaded.iterations, single.iterations)
