"""Hypothesis property tests of the load flow on random radial networks."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from evdispatch.physics.loadflow import solve
from evdispatch.physics.network import build_network
from tests.support.grid import make_cfg


@st.composite
def radial_networks(draw):
    """A random tree at 0.4 kV or 10 kV with random cables, shunts and loads (load convention)."""
    n = draw(st.integers(min_value=2, max_value=25))
    kv = draw(st.sampled_from([0.4, 10.0]))
    slack = draw(st.integers(min_value=0, max_value=n - 1))
    order = draw(st.permutations(list(range(n))))  # random bus numbering
    rng = np.random.default_rng(draw(st.integers(min_value=0, max_value=2**32 - 1)))
    names = [f"N{i}" for i in range(n)]
    buses = [(names[i], kv, i == slack, 1.0) for i in range(n)]
    # tree: node order[k] hangs on a random earlier node order[j], j < k
    lines = []
    for k in range(1, n):
        j = int(rng.integers(0, k))
        a, b = order[j], order[k]
        if rng.random() < 0.5:
            a, b = b, a
        lines.append(
            dict(
                id=f"L{k}",
                from_bus=names[a],
                to_bus=names[b],
                r_ohm_per_km=float(rng.uniform(0.05, 0.6)),
                x_ohm_per_km=float(rng.uniform(0.02, 0.4)),
                b_us_per_km=float(rng.choice([0.0, rng.uniform(0, 300)])),
                length_km=float(rng.uniform(0.01, 0.1) if kv < 1 else rng.uniform(0.2, 3.0)),
                ampacity_a=300.0,
            )
        )
    cfg = make_cfg(buses, lines, (), base_kva=float(draw(st.sampled_from([100.0, 1000.0]))))
    # loads scaled to the voltage level; mixed signs (PV), some reactive
    scale = 20.0 if kv < 1 else 600.0
    p = rng.uniform(-0.5, 1.0, n) * scale
    q = rng.uniform(-0.3, 0.5, n) * scale
    return cfg, p, q


def _independent_ybus(cfg):
    """Y [S-based, per unit] built here from the config, independently of network.py."""
    grid = cfg.grid
    idx = {b.id: i for i, b in enumerate(grid.buses)}
    n = len(idx)
    y = np.zeros((n, n), dtype=complex)
    branches = []
    for ln in grid.lines:
        kv = grid.buses[idx[ln.from_bus]].kv
        zb = kv**2 / (grid.base_kva / 1000)
        z = complex(ln.r_ohm_per_km, ln.x_ohm_per_km) * ln.length_km / zb
        bsh = ln.b_us_per_km * 1e-6 * ln.length_km * zb
        f, t = idx[ln.from_bus], idx[ln.to_bus]
        for i, j in ((f, t), (t, f)):
            y[i, i] += 1 / z + 0.5j * bsh
            y[i, j] -= 1 / z
        branches.append((f, t, z, bsh))
    return y, branches


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(radial_networks())
def test_radial_power_balance_losses_and_equations(case):
    cfg, p, q = case
    net = build_network(cfg)
    res = solve(net, p, q)
    assume(bool(res.converged))  # (rare) heavy random cases beyond the feeder's capacity
    base = cfg.grid.base_kva
    v = res.v
    y, branches = _independent_ybus(cfg)

    # 1. the solution satisfies the power-flow equations at every non-slack bus
    s_inj = v * np.conj(y @ v) * base
    spec = -(p + 1j * q)
    mis = np.abs(s_inj - spec)
    mis[net.slack] = 0.0
    assert mis.max() < 1e-6 * base

    # 2. losses from the branch flows (series I^2 R) are >= 0 ...
    loss_p = 0.0
    loss_q_series = 0.0
    for f, t, z, _bsh in branches:
        i_series = (v[f] - v[t]) / z
        loss_p += abs(i_series) ** 2 * z.real * base
        loss_q_series += abs(i_series) ** 2 * z.imag * base
    assert loss_p >= 0.0
    assert res.losses_kw >= -1e-9
    assert abs(res.losses_kw - loss_p) < 1e-6 + 1e-9 * abs(p).sum()

    # 3. ... and the GCP power is the sum of injections plus the losses
    assert abs(res.p_gcp_kw - (p.sum() + loss_p)) < 1e-6 + 1e-9 * abs(p).sum()
    shunt_q = sum(
        -0.5 * bsh * (abs(v[f]) ** 2 + abs(v[t]) ** 2) * base for f, t, _z, bsh in branches
    )
    assert abs(res.q_gcp_kvar - (q.sum() + loss_q_series + shunt_q)) < 1e-6 + 1e-9 * abs(q).sum()

    # 4. the slack keeps its voltage; dense and sparse paths agree
    assert abs(v[net.slack] - 1.0) < 1e-15
    other = solve(net, p, q, method="sparse" if net.n_bus <= 40 else "dense")
    np.testing.assert_allclose(other.v, v, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(radial_networks())
def test_no_load_gives_flat_voltage_without_shunts(case):
    cfg, p, q = case
    for ln in cfg.grid.lines:
        ln.b_us_per_km = 0.0
    net = build_network(cfg)
    res = solve(net, 0 * p, 0 * q)
    assert res.converged and res.iterations == 0
    np.testing.assert_allclose(res.v_pu, 1.0, atol=1e-12)
    assert abs(res.p_gcp_kw) < 1e-9 and abs(res.losses_kw) < 1e-9
