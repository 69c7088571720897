"""Sensitivity coefficients against central finite differences of our own load flow."""

from __future__ import annotations

import numpy as np
import pytest

from evdispatch.controller.grid import sensitivity
from evdispatch.physics.loadflow import solve
from evdispatch.physics.network import build_network, nominal_injections
from tests.support.grid import case33bw_cfg, kerber_dorfnetz_cfg, meshed_cfg

REL_TOL = 1e-4


def _fd_columns(net, p, q, h_kw):
    """Central finite differences of |V|, |I|, P_gcp, Q_gcp w.r.t. P and Q of every bus."""
    out = {}
    for which in ("p", "q"):
        cols_v, cols_i, cols_p, cols_q = [], [], [], []
        for bus in range(net.n_bus):
            dp = np.zeros(net.n_bus)
            dp[bus] = h_kw
            if which == "p":
                a, b = solve(net, p + dp, q), solve(net, p - dp, q)
            else:
                a, b = solve(net, p, q + dp), solve(net, p, q - dp)
            assert a.converged and b.converged
            cols_v.append((a.v_pu - b.v_pu) / (2 * h_kw))
            cols_i.append((a.i_a - b.i_a) / (2 * h_kw))
            cols_p.append((a.p_gcp_kw - b.p_gcp_kw) / (2 * h_kw))
            cols_q.append((a.q_gcp_kvar - b.q_gcp_kvar) / (2 * h_kw))
        out[which] = (
            np.array(cols_v).T,
            np.array(cols_i).T,
            np.array(cols_p),
            np.array(cols_q),
        )
    return out


def _assert_rel(analytic, fd, what):
    scale = np.abs(fd).max()
    assert scale > 0, f"{what}: finite differences are all zero"
    err = np.abs(analytic - fd).max()
    assert err <= REL_TOL * scale, f"{what}: max error {err:.3e} > {REL_TOL} x {scale:.3e}"


def _check(net, p, q, h_kw):
    res = solve(net, p, q)
    assert res.converged
    s = sensitivity.compute(net, res.v)
    fd = _fd_columns(net, p, q, h_kw)
    fv, fi, fp, fq = fd["p"]
    _assert_rel(s.dv_dp, fv, "dv_dp")
    _assert_rel(s.di_dp, fi, "di_dp")
    _assert_rel(s.dpgcp_dp, fp, "dpgcp_dp")
    _assert_rel(s.dqgcp_dp, fq, "dqgcp_dp")
    fv, fi, fp, fq = fd["q"]
    _assert_rel(s.dv_dq, fv, "dv_dq")
    _assert_rel(s.di_dq, fi, "di_dq")
    _assert_rel(s.dpgcp_dq, fp, "dpgcp_dq")
    _assert_rel(s.dqgcp_dq, fq, "dqgcp_dq")
    return s


def test_ell_sensitivities_equal_finite_differences(ell_cfg, ell_net):
    p, q = nominal_injections(ell_cfg, ell_net)
    q = q + 0.2 * np.abs(p)  # some reactive load too
    s = _check(ell_net, p, q, h_kw=1e-2)
    # slack: voltage fixed, its columns are 0; a load at the slack is drawn 1:1 at the GCP
    assert np.all(s.dv_dp[:, ell_net.slack] == 0) and np.all(s.dv_dp[ell_net.slack] == 0)
    assert s.dpgcp_dp[ell_net.slack] == 1.0
    # physics: more load lowers voltages; one kW more load is about one kW more import
    pq = ell_net.pq
    assert np.all(np.diag(s.dv_dp)[pq] < 0)
    assert np.all(np.abs(s.dpgcp_dp[pq] - 1.0) < 0.1)


def test_meshed_sensitivities_equal_finite_differences():
    net = build_network(meshed_cfg())
    rng = np.random.default_rng(7)
    p = rng.uniform(200, 900, net.n_bus)
    q = rng.uniform(-100, 300, net.n_bus)
    p[net.slack] = q[net.slack] = 0.0
    _check(net, p, q, h_kw=1e-1)


def test_case33bw_sensitivities_equal_finite_differences():
    cfg, p, q = case33bw_cfg()
    _check(build_network(cfg), p, q, h_kw=1e-2)


def test_batched_equals_one_point(ell_cfg, ell_net):
    p0, q0 = nominal_injections(ell_cfg, ell_net)
    rng = np.random.default_rng(8)
    p = p0 * rng.uniform(0.2, 1.2, (4, 3, ell_net.n_bus))
    q = rng.uniform(-20, 20, (4, 3, ell_net.n_bus))
    res = solve(ell_net, p, q)
    batch = sensitivity.compute(ell_net, res.v)
    assert batch.dv_dp.shape == (4, 3, ell_net.n_bus, ell_net.n_bus)
    assert batch.di_dq.shape == (4, 3, ell_net.n_branch, ell_net.n_bus)
    assert batch.dpgcp_dp.shape == (4, 3, ell_net.n_bus)
    for idx in [(0, 0), (3, 2), (1, 1)]:
        one = sensitivity.compute(ell_net, res.v[idx])
        for name in ("dv_dp", "dv_dq", "di_dp", "di_dq", "dpgcp_dp", "dpgcp_dq", "dqgcp_dp"):
            np.testing.assert_allclose(
                getattr(batch, name)[idx], getattr(one, name), rtol=1e-10, atol=1e-14
            )


def test_chunked_and_threaded_equal_one_chunk(ell_net, monkeypatch):
    rng = np.random.default_rng(9)
    k = 2 * sensitivity._PARALLEL_MIN_POINTS  # split over worker threads
    p = rng.uniform(-50, 150, (k, ell_net.n_bus))
    v = solve(ell_net, p, 0 * p).v
    threaded = sensitivity.compute(ell_net, v)
    monkeypatch.setattr(sensitivity, "_MAX_WORKERS", 1)
    monkeypatch.setattr(sensitivity, "_CHUNK_FLOATS", 10**12)  # one chunk, one thread
    whole = sensitivity.compute(ell_net, v)
    monkeypatch.setattr(sensitivity, "_CHUNK_FLOATS", 1)  # one point per chunk
    parts = sensitivity.compute(ell_net, v[:50])
    for name in ("dv_dp", "dv_dq", "di_dp", "di_dq", "dpgcp_dp", "dqgcp_dq"):
        a, b, c = getattr(threaded, name), getattr(whole, name), getattr(parts, name)
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(c, b[:50], rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("which", ["p", "q"])
def test_complex_voltage_sensitivity_matches_magnitude(ell_net, which):
    rng = np.random.default_rng(10)
    p = rng.uniform(-50, 150, ell_net.n_bus)
    v = solve(ell_net, p, 0 * p).v
    de_dp, de_dq = sensitivity.complex_voltage_sensitivities(ell_net, v[None])
    s = sensitivity.compute(ell_net, v)
    pq = ell_net.pq
    de = de_dp if which == "p" else de_dq
    dv = (np.conj(v[pq] / np.abs(v[pq]))[:, None] * de[0]).real
    ref = (s.dv_dp if which == "p" else s.dv_dq)[np.ix_(pq, pq)]
    np.testing.assert_allclose(dv, ref, atol=1e-14)


@pytest.mark.slow
def test_large_network_sparse_path_equals_fd_and_dense(monkeypatch):
    cfg, p, q = kerber_dorfnetz_cfg()
    net = build_network(cfg)
    assert net.n_bus > sensitivity.DENSE_MAX_BUS  # sparse LU path
    q = q + 0.3 * p
    s = _check(net, p, q, h_kw=1e-2)
    v = solve(net, p, q).v
    monkeypatch.setattr(sensitivity, "DENSE_MAX_BUS", 10_000)
    dense = sensitivity.compute(net, v)
    np.testing.assert_allclose(dense.dv_dp, s.dv_dp, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(dense.di_dq, s.di_dq, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(dense.dpgcp_dp, s.dpgcp_dp, rtol=1e-9)


def test_slack_not_first_bus():
    cfg = meshed_cfg()
    buses = cfg.grid.buses
    buses.insert(5, buses.pop(0))  # slack in the middle of the bus order
    net = build_network(cfg)
    assert net.slack == 5
    rng = np.random.default_rng(12)
    p = rng.uniform(200, 900, net.n_bus)
    q = rng.uniform(-100, 300, net.n_bus)
    s = _check(net, p, q, h_kw=1e-1)
    assert np.all(s.dv_dp[:, net.slack] == 0) and np.all(s.di_dp[:, net.slack] == 0)


_FIELDS = ("dv_dp", "dv_dq", "di_dp", "di_dq", "dpgcp_dp", "dpgcp_dq", "dqgcp_dp", "dqgcp_dq")


@pytest.mark.parametrize("path", ["dense", "sparse"])
def test_selected_columns_equal_those_of_the_whole_matrix(ell_net, path, monkeypatch):
    """``columns=``: the same numbers as the full columns, in the order asked, the slack's
    column included (only its GCP entries are non-zero)."""
    if path == "sparse":
        monkeypatch.setattr(sensitivity, "DENSE_MAX_BUS", 0)
    rng = np.random.default_rng(13)
    p = rng.uniform(-50, 150, (2, 5, ell_net.n_bus))
    q = rng.uniform(-20, 20, (2, 5, ell_net.n_bus))
    v = solve(ell_net, p, q).v
    cols = [7, ell_net.slack, 3, 10]
    whole = sensitivity.compute(ell_net, v)
    some = sensitivity.compute(ell_net, v, columns=cols)
    for name in _FIELDS:
        a, b = getattr(whole, name)[..., cols], getattr(some, name)
        assert b.shape == a.shape, name
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-15, err_msg=name)
    assert np.all(some.dv_dp[..., 1] == 0) and np.all(some.dpgcp_dp[..., 1] == 1.0)
    with pytest.raises(ValueError, match="bus indices"):
        sensitivity.compute(ell_net, v, columns=[ell_net.n_bus])
