"""The LOPF of the plan: where the controllable resources inject, the linearized grid model
(:class:`~evdispatch.controller.dayahead.lp.GridModel`) at an operating point, and the true
load flow of an LP solution with its mismatch to the linearization."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from evdispatch.controller.dayahead import lp
from evdispatch.controller.grid import sensitivity
from evdispatch.errors import ConvergenceError
from evdispatch.physics import loadflow
from evdispatch.physics.network import Network


@dataclass(frozen=True)
class Layout:
    """Where the controllable resources inject: ``ctrl`` bus indices (axis n_c)."""

    ctrl: np.ndarray  # (n_c,) network bus index of each controllable bus
    bess_c: list  # per BESS: index on the n_c axis
    evcs_c: list  # per EVCS: index on the n_c axis
    v_rows: np.ndarray  # buses whose voltage is limited (real, non-slack)


def layout(cfg, net: Network, control_ev: bool) -> Layout:
    buses = [net.resource_bus[b.id] for b in cfg.resources.bess]
    ev_buses = [net.resource_bus[e.id] for e in cfg.resources.evcs] if control_ev else []
    ctrl = sorted(set(buses) | set(ev_buses))
    pos = {b: i for i, b in enumerate(ctrl)}
    real = {b.id for b in cfg.grid.buses}
    v_rows = np.array([i for i in net.pq if net.bus_ids[i] in real], int)
    return Layout(np.array(ctrl, int), [pos[b] for b in buses], [pos[b] for b in ev_buses],
                   v_rows)


def grid_model(cfg, net: Network, lay: Layout, p_unc_kw, q_unc_kvar, p_op_kw, q_op_kvar,
               result=None, margins: dict | None = None) -> lp.GridModel:
    """LOPF coefficients at the operating point ``p_op/q_op`` (S, T, n_bus) as a GridModel.

    The constants are evaluated at zero controllable injection on top of the uncontrollable
    ``p_unc/q_unc``: ``X = X_c + dX_dp @ P_c + dX_dq @ Q_c`` (load convention).
    ``margins`` (LOPF errors ``v_pu``, ``i_a``, ``s_kva`` expected at the solution) tighten
    the voltage band, the ampacities and the GCP circle by that much, so that the TRUE load
    flow of the solution keeps the limits, not only the LOPF. ``result``: the load flow of
    exactly ``p_op/q_op`` if already solved. Only the controllable buses' columns of the
    sensitivities are computed (the operating point differs from ``p_unc/q_unc`` only there).
    """
    res = result if result is not None else _loadflow(net, p_op_kw, q_op_kvar, None,
                                                      "the operating point")
    cb = lay.ctrl
    sens = sensitivity.compute(net, res.v, columns=cb)
    # the constants are the load flow minus the controllable injections' linear part: the
    # operating point differs from the uncontrollable injections only at those buses
    dp = p_op_kw[..., cb] - p_unc_kw[..., cb]
    dq = q_op_kvar[..., cb] - q_unc_kvar[..., cb]
    dv_dp, dv_dq = sens.dv_dp[..., lay.v_rows, :], sens.dv_dq[..., lay.v_rows, :]
    di_dp, di_dq = sens.di_dp, sens.di_dq
    dp0_dp, dp0_dq = sens.dpgcp_dp, sens.dpgcp_dq
    dq0_dp, dq0_dq = sens.dqgcp_dp, sens.dqgcp_dq

    def const(x0, d_p, d_q):
        return _affine(x0, d_p, d_q, dp, dq, -1.0)

    lim = cfg.grid.limits
    nv = lay.v_rows.size
    mg = {"v_pu": 0.0, "i_a": 0.0, "s_kva": 0.0, **(margins or {})}
    return lp.GridModel(
        ctrl_bus=[net.bus_ids[i] for i in cb],
        p0_c=const(res.p_gcp_kw, dp0_dp, dp0_dq), q0_c=const(res.q_gcp_kvar, dq0_dp, dq0_dq),
        dp0_dp=dp0_dp, dp0_dq=dp0_dq, dq0_dp=dq0_dp, dq0_dq=dq0_dq,
        v_c=const(res.v_pu[..., lay.v_rows], dv_dp, dv_dq), dv_dp=dv_dp, dv_dq=dv_dq,
        v_min_pu=np.full(nv, lim.v_min_pu + mg["v_pu"]),
        v_max_pu=np.full(nv, lim.v_max_pu - mg["v_pu"]),
        i_c=const(res.i_a, di_dp, di_dq), di_dp=di_dp, di_dq=di_dq,
        i_max_a=np.maximum(np.asarray(net.ampacity_a, float) - mg["i_a"], 0.0),
        gcp_s_max_kva=max(float(lim.gcp_s_max_kva) - mg["s_kva"], 0.0),
        gcp_pf_min=float(lim.gcp_pf_min),
        p0_sign=np.sign(res.p_gcp_kw),
    )


def _loadflow(net: Network, p_kw, q_kvar, v0, where: str):
    """The load flow of per-bus injections; ConvergenceError naming ``where`` if any
    (scenario, slot) point does not converge."""
    lf = loadflow.solve(net, p_kw, q_kvar, v0=v0)
    if not lf.all_converged:
        raise ConvergenceError(
            f"load flow at {where} did not converge in {int((~lf.converged).sum())} of "
            f"{lf.converged.size} (scenario, slot) points")
    return lf


def _affine(x0, d_p, d_q, p, q, sign: float = 1.0):
    """``x0 + sign (d_p @ p) + sign (d_q @ q)`` over the controllable axis (the last of ``p``,
    ``q``): matrix coefficients (..., n, c) give (..., n), vector ones (..., c) give (...)."""
    sub = "...ij,...j->...i" if d_p.ndim > p.ndim else "...j,...j->..."
    return x0 + sign * np.einsum(sub, d_p, p) + sign * np.einsum(sub, d_q, q)


def _injections(sol: lp.LpSolution, S: int, T: int, n_c: int) -> np.ndarray:
    """Controllable injections (S, T, n_c, 2) [kW, kvar] of a solution (load convention)."""
    out = np.zeros((S, T, max(n_c, 1), 2))
    for s in range(S):
        blk = sol.blocks[s]
        np.add.at(out[s], (blk.inj_t, blk.inj_bus, blk.inj_kind),
                  sol.x[s][blk.inj_col] * blk.inj_sign)
    return out[:, :, :n_c]


def _operating_point(lay: Layout, inj: np.ndarray, p_unc_kw, q_unc_kvar):
    """The per-bus injections (S, T, n_bus): uncontrolled + the controlled ``inj``
    (:func:`_injections`)."""
    p_tot = p_unc_kw.copy()
    q_tot = q_unc_kvar.copy()
    for c, b in enumerate(lay.ctrl):
        p_tot[:, :, b] += inj[:, :, c, 0]
        q_tot[:, :, b] += inj[:, :, c, 1]
    return p_tot, q_tot


def check(net, lay, g, sol, p_unc_kw, q_unc_kvar, lf_prev, timings):
    """True load flow at an LP solution and its mismatch to the LOPF prediction.

    Returns (load flow, mismatches, (p, q) per-bus injections of the solution); the
    mismatches are the largest |true - LOPF| of the limited bus voltages ``v_pu``, of each
    branch current ``i_a`` [A] (per branch), of the GCP active power ``p_kw`` and apparent
    power ``s_kva`` (of the (p, q) error vector). Raises ConvergenceError when a load flow
    does not converge.
    """
    S, T, _ = p_unc_kw.shape
    inj = _injections(sol, S, T, lay.ctrl.size)
    p_tot, q_tot = _operating_point(lay, inj, p_unc_kw, q_unc_kvar)
    t0 = time.perf_counter()
    lf = _loadflow(net, p_tot, q_tot, lf_prev.v if lf_prev is not None else None,
                   "the LP solution (true load flow)")
    timings["loadflow"] += time.perf_counter() - t0
    return lf, mismatch(lay, g, inj, lf), (p_tot, q_tot)


def mismatch(lay: Layout, g: lp.GridModel, inj: np.ndarray, lf) -> dict:
    """The largest |true - LOPF| of the limited bus voltages ``v_pu``, of each branch current
    ``i_a`` [A] (per branch), of the GCP active power ``p_kw`` and apparent power ``s_kva``
    for the controllable injections ``inj`` (S, T, n_c, 2) of :func:`_injections`, the load
    flow ``lf`` at them and the model ``g`` (all of the same S scenarios)."""
    v, i_a = lf.v_pu, lf.i_a
    p0, q0 = lf.p_gcp_kw, lf.q_gcp_kvar
    P, Q = inj[..., 0], inj[..., 1]
    v_lopf = _affine(g.v_c, g.dv_dp, g.dv_dq, P, Q)
    p0_lopf = _affine(g.p0_c, g.dp0_dp, g.dp0_dq, P, Q)
    q0_lopf = _affine(g.q0_c, g.dq0_dp, g.dq0_dq, P, Q)
    i_lopf = _affine(g.i_c, g.di_dp, g.di_dq, P, Q)
    return {
        "v_pu": float(np.max(np.abs(v[..., lay.v_rows] - v_lopf))) if lay.v_rows.size
        else 0.0,
        "i_a": np.abs(i_a - i_lopf).reshape(-1, i_a.shape[-1]).max(0),  # per branch
        "p_kw": float(np.max(np.abs(p0 - p0_lopf))),
        "s_kva": float(np.max(np.hypot(p0 - p0_lopf, q0 - q0_lopf))),
    }
