"""Newton-Raphson load flow (polar coordinates), batched over operating points.

Every non-slack bus is a PQ bus; the slack bus (the GCP) has a fixed voltage
``net.v_slack_pu`` at angle 0. At the API, injections follow the LOAD convention
(``p_kw > 0`` consumes); internally the complex injection is ``s = -(p + j q) / base_kva``.

Two numerical paths give the same answer:

- ``"dense"``: the Jacobians of all operating points are stacked in one array
  (K, 2m, 2m) and solved by numpy's batched LU. For small networks (ELL, ~15 buses) Python
  overhead dominates, so one vectorized step for all points is the fastest.
- ``"sparse"``: the Jacobians of all active points are assembled as ONE block-diagonal
  sparse matrix from a precomputed index template (the sparsity pattern of ``ybus``) and
  solved by SuperLU in a single call per iteration.

``method="auto"`` takes dense up to :data:`DENSE_MAX_BUS` buses.
"""

from __future__ import annotations

import contextlib
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from evdispatch.physics.network import Network

__all__ = [
    "LoadFlowResult",
    "solve",
    "branch_currents_pu",
    "bus_injections_pu",
    "mismatch_kva",
    "jacobian_polar",
    "single_thread_blas",
    "DENSE_MAX_BUS",
]

#: Largest network (buses) solved by the dense batched path under ``method="auto"``.
DENSE_MAX_BUS = 40

#: A Newton iterate with any |V| outside (0, this) [pu] is declared diverged.
_V_DIVERGED_PU = 10.0

#: Dense batches of at least this many points are split over up to ``_MAX_WORKERS`` threads.
_PARALLEL_MIN_POINTS = 2000
_MAX_WORKERS = 2

#: Batches with more Jacobian entries than this run with single-threaded BLAS (see below).
_SINGLE_THREAD_MIN_ENTRIES = 20_000

_blas_controller = None


def single_thread_blas(entries: int = 1 << 62):
    """Context manager limiting BLAS to one thread for batched small dense linear algebra.

    Stacked small LU/inverse/matmul calls gain nothing from BLAS threads and lose a lot when
    the cores are shared (spinning OpenBLAS threads: up to 10x slower measured on 2 busy
    cores). No-op below ``_SINGLE_THREAD_MIN_ENTRIES`` entries or without threadpoolctl.
    """
    global _blas_controller
    if entries < _SINGLE_THREAD_MIN_ENTRIES:
        return contextlib.nullcontext()
    if _blas_controller is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
            _blas_controller = False
        else:
            _blas_controller = ThreadpoolController()
    if _blas_controller is False:
        return contextlib.nullcontext()
    return _blas_controller.limit(limits=1, user_api="blas")


@dataclass(frozen=True)
class LoadFlowResult:
    """Result of :func:`solve` (leading dims ``...`` = those of the injections).

    Attributes
    ----------
    v : ndarray of complex, (..., n_bus)
        Bus voltages [pu]; meaningful only where ``converged``.
    converged : ndarray of bool, (...)
    iterations : ndarray of int, (...)
        Newton iterations done per point.
    p_gcp_kw, q_gcp_kvar : ndarray, (...)
        Power drawn at the GCP (slack) from the upstream grid [kW], [kvar]; > 0 = import.
        Includes any load connected at the slack bus itself.
    i_a : ndarray, (..., n_branch)
        Branch current magnitude at the from end [A].
    losses_kw : ndarray, (...)
        Active losses of the network [kW] (``p_gcp_kw - sum(p_kw)``).
    max_mismatch_kva : ndarray, (...)
        Largest power mismatch at the end [kVA].
    """

    v: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    p_gcp_kw: np.ndarray
    q_gcp_kvar: np.ndarray
    i_a: np.ndarray
    losses_kw: np.ndarray
    max_mismatch_kva: np.ndarray

    @property
    def v_pu(self) -> np.ndarray:
        """Voltage magnitudes [pu], (..., n_bus)."""
        return np.abs(self.v)

    @property
    def angle_deg(self) -> np.ndarray:
        """Voltage angles [deg], (..., n_bus)."""
        return np.degrees(np.angle(self.v))

    @property
    def all_converged(self) -> bool:
        return bool(np.all(self.converged))


def branch_currents_pu(net: Network, v: np.ndarray) -> np.ndarray:
    """Complex current entering each branch at its from end [pu], (..., n_branch)."""
    v = np.asarray(v)
    return net.yf_from * v[..., net.branch_from] + net.yf_to * v[..., net.branch_to]


def bus_injections_pu(net: Network, v: np.ndarray) -> np.ndarray:
    """Complex power injected INTO the network at each bus, ``E conj(Y E)`` [pu]."""
    v = np.asarray(v)
    flat = v.reshape(-1, net.n_bus)
    i = (net.ybus @ flat.T).T
    return (flat * np.conj(i)).reshape(v.shape)


def mismatch_kva(net: Network, v, p_kw, q_kvar) -> np.ndarray:
    """Power-flow mismatch at the PQ buses [kVA], complex, (..., n_pq).

    Zero when ``v`` solves the power-flow equations for the load-convention injections
    ``p_kw``, ``q_kvar`` [kW], [kvar].
    """
    s = bus_injections_pu(net, v) * net.base_kva
    spec = -(np.asarray(p_kw, float) + 1j * np.asarray(q_kvar, float))
    return (s - spec)[..., net.pq]


def solve(
    net: Network,
    p_kw,
    q_kvar,
    v0=None,
    tol: float = 1e-10,
    max_iter: int = 30,
    method: str = "auto",
) -> LoadFlowResult:
    """Newton-Raphson load flow of one or many operating points.

    Parameters
    ----------
    net : Network
    p_kw, q_kvar : array_like, (..., n_bus)
        Active and reactive power per bus in LOAD convention [kW], [kvar] (broadcast
        together). Values at the slack bus are added to the GCP power.
    v0 : array_like of complex, (..., n_bus) or (n_bus,), optional
        Warm start [pu]; flat start (``v_slack_pu`` at angle 0) if omitted. The slack
        entry is ignored (always ``v_slack_pu``).
    tol : float, default 1e-10
        Convergence tolerance on the largest real/imaginary power mismatch [pu].
    max_iter : int, default 30
        Iteration limit.
    method : {"auto", "dense", "sparse"}
        Linear-algebra path (see module docstring).

    Returns
    -------
    LoadFlowResult
        Never raises on non-convergence: ``converged`` says which points converged.
    """
    p_kw, q_kvar = np.broadcast_arrays(np.asarray(p_kw, float), np.asarray(q_kvar, float))
    n = net.n_bus
    if p_kw.shape[-1:] != (n,):
        raise ValueError(f"injections must have last axis n_bus={n}, got shape {p_kw.shape}")
    lead = p_kw.shape[:-1]
    p = p_kw.reshape(-1, n)
    q = q_kvar.reshape(-1, n)
    k_pts = p.shape[0]
    s_spec = -(p + 1j * q) / net.base_kva

    if v0 is None:
        v = np.full((k_pts, n), net.v_slack_pu, dtype=complex)
    else:
        v = np.array(np.broadcast_to(np.asarray(v0, dtype=complex), lead + (n,))).reshape(-1, n)
        v = v.astype(complex, copy=True)
    v[:, net.slack] = net.v_slack_pu

    if method == "auto":
        method = "dense" if n <= DENSE_MAX_BUS else "sparse"
    if method not in ("dense", "sparse"):
        raise ValueError(f"unknown method {method!r}")
    nr = _nr_dense if method == "dense" else _nr_sparse
    workers = max(1, min(_MAX_WORKERS, os.cpu_count() or 1))
    with single_thread_blas(k_pts * (2 * len(net.pq)) ** 2):
        if method == "dense" and k_pts >= _PARALLEL_MIN_POINTS and workers > 1:
            # numpy releases the GIL in the batched kernels: split the points over threads
            bounds = np.linspace(0, k_pts, workers + 1).astype(int)
            slices = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
            with ThreadPoolExecutor(workers, thread_name_prefix="ThreadPoolExecutor-lf") as ex:
                parts = list(ex.map(lambda sl: nr(net, v[sl], s_spec[sl], tol, max_iter), slices))
            v, conv, iters, mis = (np.concatenate(x) for x in zip(*parts, strict=True))
        else:
            v, conv, iters, mis = nr(net, v, s_spec, tol, max_iter)

    s_bus = bus_injections_pu(net, v)
    p_gcp = s_bus[:, net.slack].real * net.base_kva + p[:, net.slack]
    q_gcp = s_bus[:, net.slack].imag * net.base_kva + q[:, net.slack]
    losses = s_bus.real.sum(axis=1) * net.base_kva
    i_a = np.abs(branch_currents_pu(net, v)) * net.i_base_a
    nb = net.n_branch
    return LoadFlowResult(
        v=v.reshape(lead + (n,)),
        converged=conv.reshape(lead),
        iterations=iters.reshape(lead),
        p_gcp_kw=p_gcp.reshape(lead),
        q_gcp_kvar=q_gcp.reshape(lead),
        i_a=i_a.reshape(lead + (nb,)),
        losses_kw=losses.reshape(lead),
        max_mismatch_kva=(mis * net.base_kva).reshape(lead),
    )


def _max_mismatch(ds: np.ndarray) -> np.ndarray:
    return np.maximum(np.abs(ds.real), np.abs(ds.imag)).max(axis=1, initial=0.0)


def _nr_dense(net: Network, v, s_spec, tol, max_iter):
    """Batched dense Newton-Raphson (one batched LU of the dense Jacobians per iteration)."""
    y = net.ybus_dense()
    pq = net.pq
    y_pq = y[pq, :]  # (m, n)
    y_pp = y[np.ix_(pq, pq)]  # (m, m)

    def step(vp, i_pq, rhs):
        return _batched_solve(_dense_jacobian(y_pp, vp, i_pq), rhs)

    return _newton(pq, v, s_spec, tol, max_iter, lambda va: va @ y_pq.T, step)


def _newton(pq, v, s_spec, tol, max_iter, currents, step):
    """Newton-Raphson on the PQ buses of K points; all advance together, converged ones freeze.

    ``currents(va)`` gives the current injections at the PQ buses (K', m) of the voltages
    ``va`` (K', n); ``step(vp, i_pq, rhs)`` solves the Newton systems J dx = rhs for the PQ
    voltages ``vp`` (K', m) and returns ``(dx, ok)`` with dx = [dtheta; d|V|] (K', 2m).
    ``v`` (K, n) is updated in place; returns ``(v, converged, iterations, max_mismatch_pu)``.
    """
    m = len(pq)
    k_pts = v.shape[0]
    conv = np.zeros(k_pts, dtype=bool)
    failed = np.zeros(k_pts, dtype=bool)
    iters = np.zeros(k_pts, dtype=np.int64)
    mis = np.full(k_pts, np.inf)
    active = np.arange(k_pts)
    for it in range(max_iter + 1):
        va = v[active]
        i_pq = currents(va)
        vp = va[:, pq]
        ds = vp * np.conj(i_pq) - s_spec[active][:, pq]
        mm = _max_mismatch(ds)
        mis[active] = mm
        done = mm < tol
        conv[active[done]] = True
        keep = ~done & np.isfinite(mm)
        failed[active[~np.isfinite(mm)]] = True
        if it == max_iter:
            break
        active, vp, i_pq, ds = active[keep], vp[keep], i_pq[keep], ds[keep]
        if active.size == 0:
            break
        rhs = -np.concatenate([ds.real, ds.imag], axis=1)
        dx, ok = step(vp, i_pq, rhs)
        failed[active[~ok]] = True
        iters[active] += 1
        active, vp, dx = active[ok], vp[ok], dx[ok]
        va_new = np.angle(vp) + dx[:, :m]
        vm_new = np.abs(vp) + dx[:, m:]
        bad = ~np.all((vm_new > 0) & (vm_new < _V_DIVERGED_PU) & np.isfinite(va_new), axis=1)
        failed[active[bad]] = True
        active, va_new, vm_new = active[~bad], va_new[~bad], vm_new[~bad]
        v[np.ix_(active, pq)] = vm_new * np.exp(1j * va_new)
    conv &= ~failed
    return v, conv, iters, mis


def _dense_jacobian(y_pp: np.ndarray, vp: np.ndarray, i_pq: np.ndarray) -> np.ndarray:
    """Polar Jacobians d[P; Q]_inj / d[theta; |V|] of the PQ buses, (K, 2m, 2m) [pu].

    ``y_pp`` is the PQ-PQ block of ``ybus``, ``vp`` (K, m) the PQ voltages and ``i_pq``
    (K, m) the current injections ``(Y E)_pq``. From ``S = diag(E) conj(Y E)``:
    dS/dtheta = j diag(E) conj(diag(I) - Y diag(E)),
    dS/d|V| = diag(E) conj(Y diag(E/|E|)) + conj(diag(I)) diag(E/|E|).
    """
    k_pts, m = vp.shape
    vm = np.abs(vp)
    # Off-diagonal core A_ij = E_i conj(Y_ij) conj(E_j):
    # dS_i/dtheta_j = -j A_ij, dS_i/d|V_j| = A_ij / |V_j| (plus the diagonal terms).
    a = vp[:, :, None] * np.conj(y_pp)[None] * np.conj(vp)[:, None, :]
    ar, ai = a.real, a.imag
    jac = np.empty((k_pts, 2 * m, 2 * m))
    inv_vm = (1.0 / vm)[:, None, :]
    jac[:, :m, :m] = ai
    jac[:, m:, :m] = -ar
    np.multiply(ar, inv_vm, out=jac[:, :m, m:])
    np.multiply(ai, inv_vm, out=jac[:, m:, m:])
    d = np.arange(m)
    sd = vp * np.conj(i_pq)  # diagonal: dS/dtheta += j S_i, dS/d|V| += conj(I_i) E_i/|E_i|
    dm = sd / vm
    jac[:, d, d] += -sd.imag
    jac[:, d + m, d] += sd.real
    jac[:, d, d + m] += dm.real
    jac[:, d + m, d + m] += dm.imag
    return jac


def jacobian_polar(net: Network, v) -> np.ndarray:
    """Dense polar load-flow Jacobians at voltages ``v`` (..., n_bus), shape (..., 2m, 2m).

    Rows: [P_inj; Q_inj] of the PQ buses [pu]; columns: [theta; |V|] of the PQ buses.
    """
    v = np.asarray(v, dtype=complex)
    flat = v.reshape(-1, net.n_bus)
    y = net.ybus_dense()
    pq = net.pq
    i_pq = flat @ y[pq, :].T
    jac = _dense_jacobian(y[np.ix_(pq, pq)], flat[:, pq], i_pq)
    return jac.reshape(v.shape[:-1] + jac.shape[1:])


def _batched_solve(a: np.ndarray, b: np.ndarray):
    """Solve a[k] x[k] = b[k]; points with a singular matrix get ok=False."""
    try:
        return np.linalg.solve(a, b[..., None])[..., 0], np.ones(a.shape[0], dtype=bool)
    except np.linalg.LinAlgError:
        x = np.zeros_like(b)
        ok = np.ones(a.shape[0], dtype=bool)
        for k in range(a.shape[0]):
            try:
                x[k] = np.linalg.solve(a[k], b[k])
            except np.linalg.LinAlgError:
                ok[k] = False
        return x, ok


class _SparseTemplate:
    """Index template of the PQ-PQ Jacobian of one point, on the pattern of ``ybus``."""

    def __init__(self, net: Network):
        pq = net.pq
        m = len(pq)
        ypp = net.ybus[pq, :][:, pq].tocoo()
        self.r = ypp.row.astype(np.int64)
        self.c = ypp.col.astype(np.int64)
        self.y = ypp.data
        self.m = m
        nz = self.r.size
        d = np.arange(m)
        # Entry order per block: (pattern entries, diagonal entries); blocks: VaP, VmP, VaQ, VmQ.
        rr = np.concatenate([self.r, d])
        cc = np.concatenate([self.c, d])
        self.rows = np.concatenate([rr, rr, rr + m, rr + m])
        self.cols = np.concatenate([cc, cc + m, cc, cc + m])
        self.nz = nz
        self.y_pq = net.ybus[pq, :].tocsr()


def _template(net: Network) -> _SparseTemplate:
    tpl = net._index.get("__sparse_template__")
    if tpl is None:
        tpl = _SparseTemplate(net)
        net._index["__sparse_template__"] = tpl
    return tpl


def _jacobian_values(tpl: _SparseTemplate, vp: np.ndarray, i_pq: np.ndarray) -> np.ndarray:
    """Values (K, 4*(nnz+m)) of the polar Jacobians matching ``tpl.rows``/``tpl.cols``."""
    vr, vc = vp[:, tpl.r], vp[:, tpl.c]
    vm = np.abs(vp)
    vn = vp / vm
    off_va = 1j * vr * np.conj(-tpl.y * vc)
    off_vm = vr * np.conj(tpl.y * vn[:, tpl.c])
    dg_va = 1j * vp * np.conj(i_pq)
    dg_vm = np.conj(i_pq) * vn
    dva = np.concatenate([off_va, dg_va], axis=1)
    dvm = np.concatenate([off_vm, dg_vm], axis=1)
    return np.concatenate([dva.real, dvm.real, dva.imag, dvm.imag], axis=1)


def _block_diag_solve(tpl: _SparseTemplate, vals: np.ndarray, rhs: np.ndarray):
    k_pts, size = rhs.shape
    offs = (np.arange(k_pts, dtype=np.int64) * size)[:, None]
    rows = (tpl.rows[None, :] + offs).ravel()
    cols = (tpl.cols[None, :] + offs).ravel()
    a = sp.csc_matrix((vals.ravel(), (rows, cols)), shape=(k_pts * size,) * 2)
    try:
        x = spla.splu(a).solve(rhs.ravel())
    except RuntimeError:  # exactly singular: fall back point by point
        x = np.full(k_pts * size, np.nan)
        for k in range(k_pts):
            ak = a[k * size : (k + 1) * size, k * size : (k + 1) * size]
            try:
                x[k * size : (k + 1) * size] = spla.splu(ak.tocsc()).solve(rhs[k])
            except RuntimeError:
                pass
    x = x.reshape(k_pts, size)
    return x, np.all(np.isfinite(x), axis=1)


def _nr_sparse(net: Network, v, s_spec, tol, max_iter):
    """Sparse Newton-Raphson: one block-diagonal SuperLU solve per iteration for all points."""
    tpl = _template(net)

    def step(vp, i_pq, rhs):
        return _block_diag_solve(tpl, _jacobian_values(tpl, vp, i_pq), rhs)

    return _newton(net.pq, v, s_spec, tol, max_iter, lambda va: (tpl.y_pq @ va.T).T, step)
