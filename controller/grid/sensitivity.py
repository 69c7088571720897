"""Power-flow sensitivity coefficients (Christakou et al., IEEE Trans. Smart Grid 2013).

Derivation
----------
For every PQ bus i, ``conj(S_i) = conj(E_i) sum_j Y_ij E_j`` with the injection
``S_i = -(P_i + j Q_i)`` (load convention at the API). Differentiating with respect to the
load ``X_l`` (``X = P`` or ``Q`` of PQ bus l) and writing ``E_j = |E_j| exp(j theta_j)``
(so ``dE_j = E_j (j dtheta_j + d|E_j| / |E_j|)``) gives one real linear system per
right-hand side::

    J(E) [dtheta/dX_l; d|E|/dX_l] = -e_l / base      (P: first m rows, Q: last m rows)

``J`` is the 2m x 2m polar load-flow Jacobian (m = number of PQ buses), the same matrix for
every l: it is factorized ONCE per operating point and solved for all 2m right-hand sides
(here: one batched LU of the stacked (K, 2m, 2m) Jacobians with the identity as
right-hand side, i.e. one batched inverse, or a batched solve for the right-hand sides of
the ``columns`` asked for; chunks bound the memory and run on up to ``_MAX_WORKERS``
threads; above ``DENSE_MAX_BUS`` buses one sparse LU per point instead).
This is the real 2N x 2N system of Christakou et al. written in polar instead of
(E, conj E) coordinates; the two differ by the invertible change of variables
``dE = E (j dtheta + d|E|/|E|)``. The slack voltage is
fixed, so its derivatives are 0.

From the complex voltage derivatives:

- branch current at the from end ``I_b = a_b E_f + c_b E_t`` (linear in E):
  ``d|I_b|/dX = Re(conj(I_b) dI_b/dX) / |I_b|`` times the current base [A]
  (0 where ``|I_b| = 0``, where the magnitude is not differentiable);
- GCP power ``S_0 = E_0 conj(sum_j Y_0j E_j)`` (E_0 fixed): ``dS_0/dX = E_0 conj(sum_j Y_0j
  dE_j/dX)``, times ``base_kva``. A load connected AT the slack bus enters the GCP power
  one to one, so ``dpgcp_dp[slack] = dqgcp_dq[slack] = 1``.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from evdispatch.physics.loadflow import (
    DENSE_MAX_BUS,
    _dense_jacobian,
    _jacobian_values,
    _template,
    branch_currents_pu,
    single_thread_blas,
)
from evdispatch.physics.network import Network

__all__ = ["Sensitivities", "compute", "complex_voltage_sensitivities"]

#: Upper bound on floats of one chunk of stacked Jacobians (bounds the memory to ~100 MB).
_CHUNK_FLOATS = 12_000_000

#: Batches of at least this many points are split over up to ``_MAX_WORKERS`` threads.
_PARALLEL_MIN_POINTS = 2000
_MAX_WORKERS = 2


@dataclass(frozen=True)
class Sensitivities:
    """Sensitivity coefficients at one or many operating points (leading dims ``...``).

    Derivatives are taken with respect to the LOAD-convention power of bus l (column axis
    over all ``n_bus`` buses, or over the ``columns`` of :func:`compute`; the slack column is
    0 except for the GCP power). Below, ``n_col`` stands for that axis.

    Attributes
    ----------
    dv_dp, dv_dq : ndarray, (..., n_bus, n_col)
        d|E_i|/dP_l [pu/kW], d|E_i|/dQ_l [pu/kvar].
    di_dp, di_dq : ndarray, (..., n_branch, n_col)
        d|I_b|/dP_l [A/kW], d|I_b|/dQ_l [A/kvar] (from-end current).
    dpgcp_dp, dpgcp_dq, dqgcp_dp, dqgcp_dq : ndarray, (..., n_col)
        dP_gcp/dP_l [kW/kW], dP_gcp/dQ_l [kW/kvar], dQ_gcp/dP_l, dQ_gcp/dQ_l.
    """

    dv_dp: np.ndarray
    dv_dq: np.ndarray
    di_dp: np.ndarray
    di_dq: np.ndarray
    dpgcp_dp: np.ndarray
    dpgcp_dq: np.ndarray
    dqgcp_dp: np.ndarray
    dqgcp_dq: np.ndarray


def _chunks(net: Network, k_pts: int) -> list[slice]:
    """Point slices: bounded memory per chunk, and at least one chunk per worker."""
    m = len(net.pq)
    dense = net.n_bus <= DENSE_MAX_BUS
    chunk = max(1, _CHUNK_FLOATS // (4 * m * m * (6 if dense else 1)))
    if k_pts >= _PARALLEL_MIN_POINTS:
        chunk = min(chunk, -(-k_pts // _workers()))
    return [slice(s, min(s + chunk, k_pts)) for s in range(0, k_pts, chunk)]


def _workers() -> int:
    return max(1, min(_MAX_WORKERS, os.cpu_count() or 1))


def _polar_chunk(net: Network, vk: np.ndarray, rhs: np.ndarray | None = None):
    """``dx = d[theta; |E|]/d[P; Q]`` (c, 2m, r) [pu/kW] and the PQ voltages of a chunk.

    ``rhs``: the derivatives wanted, as indices into [P; Q] of the PQ buses (None: all 2m,
    r = 2m). Small networks: one batched dense inverse of the stacked Jacobians (all
    columns) or one batched solve (some). Large networks (> ``DENSE_MAX_BUS`` buses): one
    sparse LU per point, solved for the r right-hand sides.
    """
    y = net.ybus_dense()
    pq = net.pq
    m = len(pq)
    vp = vk[:, pq]
    i_pq = vk @ y[pq, :].T
    unit = -np.eye(2 * m) / net.base_kva
    if rhs is not None:
        unit = np.ascontiguousarray(unit[:, rhs])
    if net.n_bus <= DENSE_MAX_BUS:
        jac = _dense_jacobian(y[np.ix_(pq, pq)], vp, i_pq)
        if rhs is None:
            dx = np.linalg.inv(jac)
            dx *= -1.0 / net.base_kva
        else:
            dx = np.linalg.solve(jac, np.broadcast_to(unit, (vk.shape[0],) + unit.shape))
        return dx, vp
    tpl = _template(net)
    vals = _jacobian_values(tpl, vp, i_pq)
    dx = np.empty((vk.shape[0], 2 * m, unit.shape[1]))
    for k in range(vk.shape[0]):
        jac = sp.csc_matrix((vals[k], (tpl.rows, tpl.cols)), shape=(2 * m, 2 * m))
        dx[k] = spla.splu(jac).solve(unit)
    return dx, vp


def _run_chunks(work, slices: list[slice]) -> None:
    """Run ``work(slice)`` over the chunks, on up to ``_workers()`` threads (numpy releases
    the GIL in the batched linear algebra); single-threaded BLAS inside."""
    with single_thread_blas():
        if len(slices) > 1 and _workers() > 1:
            with ThreadPoolExecutor(_workers(), thread_name_prefix="ThreadPoolExecutor-grid") as ex:
                for _ in ex.map(work, slices):
                    pass
        else:
            for sl in slices:
                work(sl)


def complex_voltage_sensitivities(net: Network, v) -> tuple[np.ndarray, np.ndarray]:
    """dE/dP and dE/dQ of the PQ buses w.r.t. the PQ-bus loads at voltages ``v``.

    Parameters
    ----------
    net : Network
    v : array_like of complex, (K, n_bus)
        Solved bus voltages [pu].

    Returns
    -------
    de_dp, de_dq : ndarray of complex, (K, m, m)
        [pu/kW], [pu/kvar]; rows and columns over ``net.pq``.
    """
    v = np.asarray(v, dtype=complex).reshape(-1, net.n_bus)
    m = len(net.pq)
    de = np.empty((v.shape[0], m, 2 * m), dtype=complex)

    def work(sl):
        dx, vp = _polar_chunk(net, v[sl])
        # dE = E (j dtheta + d|E|/|E|)
        de[sl] = vp[:, :, None] * (1j * dx[:, :m, :] + dx[:, m:, :] / np.abs(vp)[:, :, None])

    _run_chunks(work, _chunks(net, v.shape[0]))
    return de[:, :, :m], de[:, :, m:]


def compute(net: Network, v, columns=None) -> Sensitivities:
    """Sensitivity coefficients of |E|, |I_branch| and GCP P/Q at solved voltages ``v``.

    Parameters
    ----------
    net : Network
    v : array_like of complex, (..., n_bus)
        Converged load-flow voltages [pu] (e.g. ``LoadFlowResult.v``).
    columns : array_like of int, optional
        Bus indices whose injections the derivatives are taken with respect to; the column
        axis of the result is over these buses, in this order (default: all ``n_bus``).
        A few columns cost a batched solve for their right-hand sides instead of the whole
        inverse of every Jacobian.

    Returns
    -------
    Sensitivities
        Batched over the leading dims of ``v``.
    """
    v = np.asarray(v, dtype=complex)
    lead = v.shape[:-1]
    n, nb = net.n_bus, net.n_branch
    flat = v.reshape(-1, n)
    k_pts = flat.shape[0]
    pq = net.pq
    cols = None if columns is None else np.asarray(columns, dtype=int).ravel()
    if cols is not None and cols.size and (cols.min() < 0 or cols.max() >= n):
        raise ValueError(f"columns must be bus indices in [0, {n}), got {cols.tolist()}")
    nc = n if cols is None else cols.size

    # Branch-bus current incidence on the PQ columns: dI_b = C[b, pq] @ dE_pq.
    c_inc = np.zeros((nb, n), dtype=complex)
    c_inc[np.arange(nb), net.branch_from] += net.yf_from
    c_inc[np.arange(nb), net.branch_to] += net.yf_to
    c_pq = c_inc[:, pq]
    y_slack_pq = np.asarray(net.ybus[net.slack, :].todense()).ravel()[pq]

    out = {
        "dv_dp": np.zeros((k_pts, n, nc)),
        "dv_dq": np.zeros((k_pts, n, nc)),
        "di_dp": np.zeros((k_pts, nb, nc)),
        "di_dq": np.zeros((k_pts, nb, nc)),
    }
    ds0 = np.zeros((k_pts, 2, nc), dtype=complex)
    i_b = branch_currents_pu(net, flat)  # (K, nb)
    i_abs = np.abs(i_b)
    with np.errstate(invalid="ignore", divide="ignore"):
        ihat = np.where(i_abs > 0, np.conj(i_b) / i_abs, 0.0) * net.i_base_a
    _fill(net, flat, out, ds0, ihat, c_pq, y_slack_pq, cols)
    ds0 *= net.base_kva
    # a load at the slack bus is drawn one to one at the GCP
    at_slack = [net.slack] if cols is None else np.flatnonzero(cols == net.slack)
    ds0[:, 0, at_slack] += 1.0
    ds0[:, 1, at_slack] += 1j

    def rs(a, *tail):
        return np.ascontiguousarray(a).reshape(lead + tail)

    return Sensitivities(
        dv_dp=rs(out["dv_dp"], n, nc),
        dv_dq=rs(out["dv_dq"], n, nc),
        di_dp=rs(out["di_dp"], nb, nc),
        di_dq=rs(out["di_dq"], nb, nc),
        dpgcp_dp=rs(ds0[:, 0].real, nc),
        dpgcp_dq=rs(ds0[:, 1].real, nc),
        dqgcp_dp=rs(ds0[:, 0].imag, nc),
        dqgcp_dq=rs(ds0[:, 1].imag, nc),
    )


def _fill(net, flat, out, ds0, ihat, c_pq, y_slack_pq, cols=None):
    """Fill the output arrays chunk by chunk (PQ rows; the columns of the PQ buses among
    ``cols``, all if None; slack rows and columns stay 0)."""
    pq = net.pq
    m = len(pq)
    rhs = None
    if cols is not None:  # the PQ buses among the columns: their output and PQ positions
        pos = np.full(net.n_bus, -1)
        pos[pq] = np.arange(m)
        tgt = np.flatnonzero(pos[cols] >= 0)
        lpq = pos[cols[tgt]]
        rhs = np.concatenate([lpq, m + lpq])
        rows, cols_out, cols_only = pq[:, None], tgt[None, :], tgt
    elif m and np.array_equal(pq, np.arange(pq[0], pq[0] + m)):  # slack first/last: slices
        rows = cols_out = slice(int(pq[0]), int(pq[0]) + m)
        cols_only = rows
    else:
        rows, cols_out = pq[:, None], pq[None, :]
        cols_only = pq
    r = m if rhs is None else rhs.size // 2

    def work(sl):
        dx, vp = _polar_chunk(net, flat[sl], rhs)
        out["dv_dp"][sl][:, rows, cols_out] = dx[:, m:, :r]
        out["dv_dq"][sl][:, rows, cols_out] = dx[:, m:, r:]
        de = vp[:, :, None] * (1j * dx[:, :m, :] + dx[:, m:, :] / np.abs(vp)[:, :, None])
        # one large GEMM instead of many small ones: (c, m, 2r) x (nb, m) -> (c, 2r, nb)
        d_i = np.tensordot(de, c_pq, axes=([1], [1]))
        d_i *= ihat[sl][:, None, :]
        out["di_dp"][sl][:, :, cols_only] = d_i[:, :r, :].real.transpose(0, 2, 1)
        out["di_dq"][sl][:, :, cols_only] = d_i[:, r:, :].real.transpose(0, 2, 1)
        e0 = flat[sl, net.slack][:, None]
        d_s = e0 * np.conj(np.tensordot(de, y_slack_pq, axes=([1], [0])))  # (c, 2r)
        ds0[sl, 0, cols_only] = d_s[:, :r]
        ds0[sl, 1, cols_only] = d_s[:, r:]

    _run_chunks(work, _chunks(net, flat.shape[0]))
