"""Test helpers of the grid area: config-like networks in code and the pandapower oracle.

``to_pandapower(cfg, p_kw, q_kvar)`` builds a pandapower net from the SAME configuration
object that ``evdispatch.physics.network.build_network`` reads (real ``SiteConfig`` or the
``SimpleNamespace`` stand-ins made by :func:`make_cfg`), with our element models:
lines as pi-models (``c_nf_per_km`` from ``b_us_per_km``), transformers with
``pfe_kw = 0``, ``i0_percent = 0``, no shift, rated voltages = bus voltages.
"""

from __future__ import annotations

import math
import warnings
from types import SimpleNamespace

import numpy as np


def make_cfg(buses, lines=(), transformers=(), base_kva=1000.0, f_hz=50.0):
    """A SiteConfig-like object with only ``grid`` (what build_network reads).

    buses: list of (id, kv[, slack[, v_pu]]); lines: list of dicts with keys of the
    config schema (id, from_bus, to_bus, r_ohm_per_km, x_ohm_per_km, b_us_per_km,
    length_km, ampacity_a); transformers: dicts (id, hv, lv, s_kva, vk_pct, vkr_pct).
    """
    bus_objs = []
    for b in buses:
        bid, kv = b[0], b[1]
        slack = b[2] if len(b) > 2 else False
        v_pu = b[3] if len(b) > 3 else 1.0
        bus_objs.append(SimpleNamespace(id=bid, kv=kv, slack=slack, v_pu=v_pu))
    line_objs = [
        SimpleNamespace(**{"b_us_per_km": 0.0, "ampacity_a": 1000.0, **ln}) for ln in lines
    ]
    tr_objs = [SimpleNamespace(**tr) for tr in transformers]
    grid = SimpleNamespace(
        base_kva=base_kva,
        f_hz=f_hz,
        buses=bus_objs,
        lines=line_objs,
        transformers=tr_objs,
        limits=SimpleNamespace(v_min_pu=0.95, v_max_pu=1.05, gcp_s_max_kva=1e6, gcp_pf_min=0.0),
    )
    return SimpleNamespace(grid=grid)


def to_pandapower(cfg, p_kw=None, q_kvar=None):
    """pandapower net of ``cfg.grid`` with loads ``p_kw``, ``q_kvar`` per bus (load convention)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import pandapower as pp

    grid = cfg.grid
    net = pp.create_empty_network(sn_mva=grid.base_kva / 1000.0, f_hz=grid.f_hz)
    idx = {}
    for b in grid.buses:
        idx[b.id] = pp.create_bus(net, vn_kv=b.kv, name=b.id)
        if b.slack:
            pp.create_ext_grid(net, idx[b.id], vm_pu=b.v_pu or 1.0, va_degree=0.0)
    for ln in grid.lines:
        c_nf = (ln.b_us_per_km or 0.0) / (2 * math.pi * grid.f_hz) * 1e3
        pp.create_line_from_parameters(
            net,
            idx[ln.from_bus],
            idx[ln.to_bus],
            length_km=ln.length_km,
            r_ohm_per_km=ln.r_ohm_per_km,
            x_ohm_per_km=ln.x_ohm_per_km,
            c_nf_per_km=c_nf,
            max_i_ka=ln.ampacity_a / 1000.0,
            name=ln.id,
        )
    for tr in grid.transformers or []:
        kv = {b.id: b.kv for b in grid.buses}
        pp.create_transformer_from_parameters(
            net,
            idx[tr.hv],
            idx[tr.lv],
            sn_mva=tr.s_kva / 1000.0,
            vn_hv_kv=kv[tr.hv],
            vn_lv_kv=kv[tr.lv],
            vk_percent=tr.vk_pct,
            vkr_percent=tr.vkr_pct,
            pfe_kw=0.0,
            i0_percent=0.0,
            shift_degree=0.0,
            name=tr.id,
        )
    if p_kw is not None:
        q_kvar = np.zeros_like(p_kw) if q_kvar is None else q_kvar
        for i, b in enumerate(grid.buses):
            if p_kw[i] != 0 or q_kvar[i] != 0:
                pp.create_load(net, idx[b.id], p_mw=p_kw[i] / 1000.0, q_mvar=q_kvar[i] / 1000.0)
    return net


def run_pandapower(net):
    """runpp with a tight tolerance; returns (vm_pu, va_deg, p_gcp_kw, q_gcp_kvar)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import pandapower as pp

        pp.runpp(
            net, tolerance_mva=1e-11, trafo_model="pi", init="flat", max_iteration=50, numba=False
        )
    vm = net.res_bus.vm_pu.to_numpy()
    va = net.res_bus.va_degree.to_numpy()
    return vm, va, net.res_ext_grid.p_mw.sum() * 1e3, net.res_ext_grid.q_mvar.sum() * 1e3


def radial_feeder_cfg(n_bus=8, kv=0.4, r=0.2, x=0.08, length_km=0.05, seed=None):
    """A chain feeder behind one 20/0.4 kV transformer (slack = MV bus 'M0')."""
    buses = [("M0", 20.0, True, 1.0)] + [(f"N{i}", kv) for i in range(1, n_bus)]
    trafos = [dict(id="T1", hv="M0", lv="N1", s_kva=630, vk_pct=6.0, vkr_pct=1.0)]
    lines = [
        dict(
            id=f"L{i}",
            from_bus=f"N{i}",
            to_bus=f"N{i + 1}",
            r_ohm_per_km=r,
            x_ohm_per_km=x,
            length_km=length_km,
            ampacity_a=300.0,
        )
        for i in range(1, n_bus - 1)
    ]
    return make_cfg(buses, lines, trafos)


def meshed_cfg():
    """A 10 kV meshed network (two rings, a parallel path, cable charging) plus one LV trafo."""
    buses = [("S", 10.0, True, 1.02)] + [(f"K{i}", 10.0) for i in range(1, 9)] + [("LV", 0.4)]
    edges = [
        ("S", "K1", 1.2),
        ("K1", "K2", 0.8),
        ("K2", "K3", 1.0),
        ("K3", "S", 1.5),
        ("K2", "K4", 0.7),
        ("K4", "K5", 0.9),
        ("K5", "K6", 1.1),
        ("K6", "K3", 0.6),
        ("K5", "K7", 0.5),
        ("K7", "K8", 0.8),
        ("K8", "K6", 1.3),
    ]
    lines = [
        dict(
            id=f"C{a}-{b}",
            from_bus=a,
            to_bus=b,
            r_ohm_per_km=0.161,
            x_ohm_per_km=0.117,
            b_us_per_km=90.0,
            length_km=ln,
            ampacity_a=320.0,
        )
        for a, b, ln in edges
    ]
    trafos = [dict(id="TLV", hv="K8", lv="LV", s_kva=400, vk_pct=4.0, vkr_pct=1.2)]
    return make_cfg(buses, lines, trafos, base_kva=1000.0)


def cfg_from_pandapower(ref):
    """Our config (+ per-bus loads p_kw, q_kvar) of a pandapower net with PQ loads only.

    Lines keep r/x/c per km (``parallel`` folded in); transformers keep sn, vk, vkr (no
    magnetizing branch, no shift, no taps: our model). Returns (cfg, p_kw, q_kvar).
    """
    names = [f"b{i}" for i in ref.bus.index]
    pos = {i: k for k, i in enumerate(ref.bus.index)}
    slack_bus = int(ref.ext_grid.bus.iloc[0])
    vm_slack = float(ref.ext_grid.vm_pu.iloc[0])
    buses = [
        (names[k], float(ref.bus.vn_kv.loc[i]), i == slack_bus, vm_slack if i == slack_bus else 1.0)
        for k, i in enumerate(ref.bus.index)
    ]
    lines = []
    for li, row in ref.line.iterrows():
        if not row.in_service:
            continue
        par = float(row.get("parallel", 1) or 1)
        lines.append(
            dict(
                id=f"l{li}",
                from_bus=names[pos[row.from_bus]],
                to_bus=names[pos[row.to_bus]],
                r_ohm_per_km=float(row.r_ohm_per_km) / par,
                x_ohm_per_km=float(row.x_ohm_per_km) / par,
                b_us_per_km=float(row.c_nf_per_km) * par * 2 * math.pi * float(ref.f_hz) * 1e-3,
                length_km=float(row.length_km),
                ampacity_a=float(row.max_i_ka) * 1000.0 * par if np.isfinite(row.max_i_ka) else 1e4,
            )
        )
    trafos = [
        dict(
            id=f"t{ti}",
            hv=names[pos[row.hv_bus]],
            lv=names[pos[row.lv_bus]],
            s_kva=float(row.sn_mva) * 1000.0,
            vk_pct=float(row.vk_percent),
            vkr_pct=float(row.vkr_percent),
        )
        for ti, row in ref.trafo.iterrows()
        if row.in_service
    ]
    p = np.zeros(len(names))
    q = np.zeros(len(names))
    for _, row in ref.load.iterrows():
        if row.in_service:
            p[pos[row.bus]] += row.p_mw * 1e3 * row.scaling
            q[pos[row.bus]] += row.q_mvar * 1e3 * row.scaling
    cfg = make_cfg(buses, lines, trafos, base_kva=ref.sn_mva * 1000.0, f_hz=float(ref.f_hz))
    return cfg, p, q


def case33bw_cfg():
    """The Baran-Wu 33-bus feeder (pandapower.networks.case33bw) as a config + its loads."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import pandapower.networks as pn

        return cfg_from_pandapower(pn.case33bw())


def kerber_dorfnetz_cfg():
    """pandapower's Kerber 'Dorfnetz' LV network (116 buses, one 400 kVA trafo) + loads."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import pandapower.networks as pn

        return cfg_from_pandapower(pn.create_kerber_dorfnetz())
