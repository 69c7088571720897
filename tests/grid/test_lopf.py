"""LOPF blocks: exact at the operating point, and within the derived second-order error."""

from __future__ import annotations

import numpy as np
import pytest

from evdispatch.controller.grid import lopf
from evdispatch.errors import ConvergenceError
from evdispatch.physics.loadflow import solve
from evdispatch.physics.network import build_network, nominal_injections
from tests.support.grid import case33bw_cfg, meshed_cfg


def _cases(ell_cfg):
    net = build_network(ell_cfg)
    p, q = nominal_injections(ell_cfg, net)
    yield "ell", net, p, q + 0.2 * np.abs(p)
    cfg, p, q = case33bw_cfg()
    yield "33bw", build_network(cfg), p, q
    net = build_network(meshed_cfg())
    rng = np.random.default_rng(11)
    p = rng.uniform(200, 900, net.n_bus)
    p[net.slack] = 0.0
    yield "meshed", net, p, 0.3 * p


@pytest.fixture(scope="module")
def cases():
    from evdispatch.controller.config import load_config
    from evdispatch.paths import CONFIG_DIR

    return list(_cases(load_config(CONFIG_DIR / "ell.yaml")))


def _perturbed(net, p, q, k, seed):
    rng = np.random.default_rng(seed)
    p0 = np.broadcast_to(p, (k, net.n_bus))
    q0 = np.broadcast_to(q, (k, net.n_bus))
    return p0, q0, p0 * rng.uniform(0.8, 1.2, p0.shape), q0 * rng.uniform(0.8, 1.2, q0.shape)


def test_exact_at_operating_point(cases):
    for _name, net, p, q in cases:
        model = lopf.linearize(net, p, q)
        lf = solve(net, p, q)
        pred = model.predict(p, q)
        np.testing.assert_allclose(pred.v_pu, lf.v_pu, atol=1e-12)
        np.testing.assert_allclose(pred.i_a, lf.i_a, atol=1e-9)
        np.testing.assert_allclose(pred.p_gcp_kw, lf.p_gcp_kw, atol=1e-9)
        assert model.a_v.shape == (net.n_bus, 2 * len(net.pq))
        assert model.a_i.shape == (net.n_branch, 2 * len(net.pq))
        assert model.a_pgcp.shape == (2 * len(net.pq),)


@pytest.mark.parametrize("seed", [0, 1])
def test_random_20pct_changes_within_rigorous_bound(cases, seed):
    for name, net, p, q in cases:
        p0, q0, p1, q1 = _perturbed(net, p, q, 40, seed)
        model = lopf.linearize(net, p0, q0)
        lf = solve(net, p1, q1)
        assert lf.converged.all()
        pred = model.predict(p1, q1)
        bound = lopf.error_bound(net, model, p1, q1)
        assert bound.valid.all(), f"{name}: bound condition h<1 fails (h={bound.h.max():.2f})"
        err_v = np.abs(lf.v_pu - pred.v_pu)
        assert np.all(err_v <= bound.v_pu + 1e-12), name
        assert np.all(np.abs(lf.i_a - pred.i_a) <= bound.i_a + 1e-9), name
        assert np.all(np.abs(lf.p_gcp_kw - pred.p_gcp_kw) <= bound.p_gcp_kw + 1e-9), name
        assert np.all(np.abs(lf.q_gcp_kvar - pred.q_gcp_kvar) <= bound.q_gcp_kvar + 1e-9), name
        # the LOPF is much better than "no model": error << the first-order change itself,
        # and the bound is informative (a small fraction of that change, <= 20x the error)
        change = np.abs(lf.v_pu - model.v0_pu).max()
        assert err_v.max() < 0.05 * change, name
        assert bound.v_pu.max() < 0.1 * change, name
        assert bound.v_pu.max() < 20 * err_v.max(), name


@pytest.mark.parametrize("seed", [2, 3])
def test_error_is_the_second_order_taylor_term(cases, seed):
    """load flow - LOPF equals the derived second-order term up to third-order terms."""
    for name, net, p, q in cases:
        p0, q0, p1, q1 = _perturbed(net, p, q, 40, seed)
        model = lopf.linearize(net, p0, q0)
        lf = solve(net, p1, q1)
        err = lf.v_pu - model.predict(p1, q1).v_pu
        est = lopf.second_order_estimate(net, model, p1, q1)
        scale = np.abs(est).max(axis=-1, keepdims=True)
        assert np.all(scale > 0)
        assert np.all(np.abs(err - est) <= 0.1 * scale), name


def test_second_order_scaling(ell_cfg, ell_net):
    """Halving the change divides the LOPF error by ~4 (it is second order)."""
    p, q = nominal_injections(ell_cfg, ell_net)
    model = lopf.linearize(ell_net, p, q)
    rng = np.random.default_rng(5)
    dp = p * rng.uniform(-0.2, 0.2, p.shape)
    errs = []
    for f in (1.0, 0.5, 0.25):
        lf = solve(ell_net, p + f * dp, q)
        errs.append(np.abs(lf.v_pu - model.predict(p + f * dp, q).v_pu).max())
    assert 3.5 < errs[0] / errs[1] < 4.5
    assert 3.5 < errs[1] / errs[2] < 4.5


def test_blocks_match_sensitivities_and_b_offsets(ell_cfg, ell_net):
    p, q = nominal_injections(ell_cfg, ell_net)
    model = lopf.linearize(ell_net, np.stack([p, 0.5 * p]), np.stack([q, q]))
    x0 = model.x(model.p0_kw, model.q0_kvar)
    np.testing.assert_allclose(np.einsum("kij,kj->ki", model.a_v, x0) + model.b_v, model.v0_pu)
    assert model.b_pgcp.shape == (2,)


def test_unconverged_operating_point_raises():
    cfg, p, q = case33bw_cfg()
    net = build_network(cfg)
    with pytest.raises(ConvergenceError, match="did not converge"):
        lopf.linearize(net, 30 * p, 30 * q, max_iter=15)
