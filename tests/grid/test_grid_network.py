"""Admittance matrix, per-unit conversion, resources and the converter loss resistance."""

from __future__ import annotations

import numpy as np
import pytest

from evdispatch.errors import ConfigError
from evdispatch.physics.loadflow import solve
from evdispatch.physics.network import build_network, nominal_injections, trafo_series_pu
from tests.support.grid import make_cfg


def test_ell_network_structure(ell_cfg, ell_net):
    assert ell_net.bus_ids == [b.id for b in ell_cfg.grid.buses]  # config order
    assert ell_net.bus_ids[ell_net.slack] == "B01"
    assert ell_net.slack not in ell_net.pq and len(ell_net.pq) == ell_net.n_bus - 1
    assert ell_net.branch_ids == [ln.id for ln in ell_cfg.grid.lines] + [
        t.id for t in ell_cfg.grid.transformers
    ]
    y = ell_net.ybus.toarray()
    np.testing.assert_allclose(y, y.T)  # no phase shifters: symmetric
    np.testing.assert_allclose(y.sum(axis=1), 0, atol=1e-9)  # no shunts in ELL
    # every resource sits at its configured bus (no loss resistances in ell.yaml)
    for r in ell_cfg.resources.bess:
        assert ell_net.resource_bus[r.id] == ell_net.bus_index(r.bus)
    # transformer "ampacity" is its rated HV current
    ta = ell_net.branch_index("TA")
    assert ell_net.ampacity_a[ta] == pytest.approx(400 / (np.sqrt(3) * 20.0))
    assert ell_net.i_base_a[ta] == pytest.approx(1000 / (np.sqrt(3) * 20.0))


def test_trafo_impedance_on_system_base():
    z = trafo_series_pu(400.0, 6.0, 1.2, 1000.0)
    assert z.real == pytest.approx(0.012 * 2.5)
    assert abs(z) == pytest.approx(0.06 * 2.5)


def test_line_per_unit():
    cfg = make_cfg(
        [("A", 0.4, True), ("B", 0.4)],
        [
            dict(
                id="L",
                from_bus="A",
                to_bus="B",
                r_ohm_per_km=0.2,
                x_ohm_per_km=0.1,
                b_us_per_km=100.0,
                length_km=0.5,
            )
        ],
        base_kva=100.0,
    )
    net = build_network(cfg)
    z_base = 0.4**2 / 0.1
    assert net.z_series_pu[0] == pytest.approx(complex(0.1, 0.05) / z_base)
    assert net.b_shunt_pu[0] == pytest.approx(50e-6 * z_base)


def test_unknown_bus_and_bad_slack_raise_config_error():
    cfg = make_cfg(
        [("A", 0.4, True), ("B", 0.4)],
        [dict(id="L", from_bus="A", to_bus="Z", r_ohm_per_km=0.2, x_ohm_per_km=0.1, length_km=0.5)],
    )
    with pytest.raises(ConfigError, match="unknown bus"):
        build_network(cfg)
    cfg = make_cfg([("A", 0.4), ("B", 0.4)])
    with pytest.raises(ConfigError, match="exactly one slack"):
        build_network(cfg)


def test_bess_loss_resistance_is_a_virtual_line(ell_cfg):
    bess = ell_cfg.resources.bess[0].model_copy(update={"r_loss_ohm": 0.02})
    resources = ell_cfg.resources.model_copy(update={"bess": [bess, *ell_cfg.resources.bess[1:]]})
    cfg = ell_cfg.model_copy(update={"resources": resources})
    net = build_network(cfg)
    base = build_network(ell_cfg)
    assert net.n_bus == base.n_bus + 1 and net.bus_ids[: base.n_bus] == base.bus_ids
    vb = net.resource_bus[bess.id]
    assert net.bus_ids[vb] == f"{bess.id}:conv"
    k = net.branch_index(f"{bess.id}:r_loss")
    assert net.bus_ids[net.branch_from[k]] == bess.bus
    # discharging 100 kW at the converter: extra losses = |I|^2 R on the virtual line
    p = np.zeros(net.n_bus)
    p[vb] = -100.0
    res = solve(net, p, 0 * p)
    p0 = np.zeros(base.n_bus)
    p0[base.bus_index(bess.bus)] = -100.0
    res0 = solve(base, p0, 0 * p0)
    i_a = res.i_a[k]
    extra_kw = 3 * i_a**2 * 0.02 / 1000
    assert extra_kw > 1.0
    assert res.losses_kw - res0.losses_kw == pytest.approx(extra_kw, rel=0.05)
    # nominal injections use the resource buses
    p_nom, _ = nominal_injections(cfg, net)
    assert p_nom[vb] == 0.0 and p_nom.sum() == pytest.approx(
        nominal_injections(ell_cfg, base)[0].sum()
    )
