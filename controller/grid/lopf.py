r"""Linearized OPF blocks: ``y ~= A x + b`` at an operating point, and their error bound.

Decision vector
---------------
``x = [p_kw[pq]; q_kvar[pq]]`` (length 2m): active then reactive LOAD-convention power of
the non-slack buses, in ``net.pq`` order. Injections at the slack bus (if any) are held at
their operating-point values (they enter ``b_pgcp``/``b_qgcp``).

For each quantity ``y`` in {|E| [pu] (n_bus), |I_b| [A] (n_branch), P_gcp [kW], Q_gcp [kvar]}
the block is ``A = dy/dx`` from :mod:`evdispatch.controller.grid.sensitivity` and ``b = y0 - A x0``,
batched over the leading axes of the operating points.

Second-order error (derived here, tested in ``tests/grid/test_lopf.py``)
------------------------------------------------------------------------
In rectangular coordinates the PQ-bus injections are EXACTLY quadratic in the voltages:
``S(E0 + d) = S(E0) + L(d) + Q(d)`` with ``L(d) = diag(d) conj(I0) + diag(E0) conj(Y_pp d)``,
``Q(d) = diag(d) conj(Y_pp d)``, ``I0 = (Y E0)_pq`` (``d_slack = 0``). Work in the current
variables ``w = Y_pp d`` (so ``d = Z w``, ``Z = inv(Y_pp)``, the PQ impedance matrix): the
injection change ``ds = -(dp + j dq)/base`` [pu] gives

    N(w) + (Z w) * conj(w) = ds,      N(w) = diag(conj I0) Z w + diag(E0) conj(w).

The LOPF is the linear part: ``w1 = N^{-1} ds``, ``d1 = Z w1`` (identical to the
sensitivity-coefficient prediction). Hence ``w - w1 = -N^{-1}[(Z w) * conj(w)]``. With the
max-modulus norm ``||w|| = max_i |w_i|``:

- ``||(Z w) * conj(w)|| <= gamma ||w||^2``, ``gamma = max_i sum_j |Z_ij|``;
- ``|(N^{-1} u)_i| <= rho_i ||u||`` where, for the real 2m x 2m inverse ``M`` of N,
  ``rho_i = sqrt(alpha_i^2 + beta_i^2)``, ``alpha_i = sum_j |(M_{i,j}, M_{i,m+j})|``,
  ``beta_i = sum_j |(M_{m+i,j}, M_{m+i,m+j})|``; ``rho = max_i rho_i``.

So ``t = ||w||`` obeys ``t <= t1 + rho gamma t^2`` (``t1 = ||w1||``). If
``h = 4 rho gamma t1 < 1``, the solution branch continuing the operating point has
``t <= t* = 2 t1 / (1 + sqrt(1 - h))`` and

    |w_i - w1_i| <= eps_w,i = rho_i gamma t*^2.

This norm bound is then tightened componentwise: with ``R_ij`` the complex-modulus majorant
of ``N^{-1}`` (``|(N^{-1}u)_i| <= sum_j R_ij |u_j|``) and ``|w| <= |w1| + |w - w1|``,
``|w - w1| <= F(|w - w1|)`` with the monotone ``F(U) = R [(|Z| (|w1| + U)) o (|w1| + U)]``,
so ``U <- min(U, F(U))`` started from ``eps_w`` stays a valid bound at every step (a few
iterations; typically 10-50x tighter than the norm bound). Then
``|d_i - d1_i| <= eps_i = sum_j |Z_ij| eps_w,j``.

With ``rem(z, u)`` the bound of ``|z + u| - |z| - Re(conj(z) u)/|z|`` (which lies in
``[0, min(|u| - Re(conj(z)u)/|z|, Im(conj(z)u/|z|)^2 / (2(|z| - |u|)))]``, the latter only
if ``|u| < |z|``) the LOPF errors are bounded by

- ``| |E_i| - |E_i|_lopf | <= eps_i + rem(E0_i, d1_i)`` [pu];
- ``| |I_b| - |I_b|_lopf | <= i_base (|yf_to| sum_j |Z_fj - Z_tj| eps_w,j + |yf_from + yf_to|
  eps_f + rem(I0_b, dI1_b))`` [A];
- ``|P_gcp - P_gcp,lopf|, |Q_gcp - Q_gcp,lopf| <= base |E0| sum_j |(Y_sp Z)_j| eps_w,j``.

All are ``O(||ds||^2)`` (:func:`error_bound`; rigorous, hence conservative). The leading
term itself, :func:`second_order_estimate`: ``w2 = -N^{-1}[(Z w1) * conj(w1)]``,
``d2 = Z w2``, ``|E|_lf - |E|_lopf ~= Re(conj(e) d2) + Im(conj(e) d1)^2 / (2 |E0|)``
(``e = E0/|E0|``), accurate up to third-order terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evdispatch.controller.grid import sensitivity
from evdispatch.errors import ConvergenceError
from evdispatch.physics.loadflow import (
    LoadFlowResult,
    branch_currents_pu,
    single_thread_blas,
    solve,
)
from evdispatch.physics.network import Network

__all__ = [
    "LopfModel",
    "LopfPrediction",
    "LopfErrorBound",
    "linearize",
    "error_bound",
    "second_order_estimate",
    "stack_x",
]


@dataclass(frozen=True)
class LopfPrediction:
    """LOPF prediction (leading dims of the operating points)."""

    v_pu: np.ndarray  # (..., n_bus) [pu]
    i_a: np.ndarray  # (..., n_branch) [A]
    p_gcp_kw: np.ndarray  # (...) [kW]
    q_gcp_kvar: np.ndarray  # (...) [kvar]


@dataclass(frozen=True)
class LopfErrorBound:
    """Bounds on |load flow - LOPF| for one change of injections (see module docstring).

    ``valid`` is False where the sufficient condition ``4 rho gamma t1 < 1`` fails (then
    the bounds are ``inf``). ``h`` is that contraction number.
    """

    v_pu: np.ndarray
    i_a: np.ndarray
    p_gcp_kw: np.ndarray
    q_gcp_kvar: np.ndarray
    valid: np.ndarray
    h: np.ndarray


@dataclass(frozen=True)
class LopfModel:
    """LOPF blocks at operating points (leading dims ``...``); ``y ~= A @ x + b``.

    Attributes
    ----------
    pq : ndarray of int
        Bus indices of the entries of x (twice: P then Q).
    x0 : ndarray, (..., 2m)
        Operating point [kW, kvar].
    p0_kw, q0_kvar : ndarray, (..., n_bus)
        Operating-point injections of all buses (load convention).
    e0 : ndarray of complex, (..., n_bus)
        Load-flow voltages at the operating point [pu].
    v0_pu, i0_a, p_gcp0_kw, q_gcp0_kvar : ndarray
        Load-flow values at the operating point.
    a_v, b_v : (..., n_bus, 2m) [pu/kW], (..., n_bus) [pu]
    a_i, b_i : (..., n_branch, 2m) [A/kW], (..., n_branch) [A]
    a_pgcp, b_pgcp : (..., 2m) [kW/kW], (...) [kW]
    a_qgcp, b_qgcp : (..., 2m) [kvar/kW], (...) [kvar]
    iterations : ndarray of int
        Newton iterations of the operating-point load flow.
    """

    pq: np.ndarray
    x0: np.ndarray
    p0_kw: np.ndarray
    q0_kvar: np.ndarray
    e0: np.ndarray
    v0_pu: np.ndarray
    i0_a: np.ndarray
    p_gcp0_kw: np.ndarray
    q_gcp0_kvar: np.ndarray
    a_v: np.ndarray
    b_v: np.ndarray
    a_i: np.ndarray
    b_i: np.ndarray
    a_pgcp: np.ndarray
    b_pgcp: np.ndarray
    a_qgcp: np.ndarray
    b_qgcp: np.ndarray
    iterations: np.ndarray

    def x(self, p_kw, q_kvar) -> np.ndarray:
        """Decision vector ``[p_kw[pq]; q_kvar[pq]]`` of full per-bus injections."""
        return stack_x(self.pq, p_kw, q_kvar)

    def predict(self, p_kw, q_kvar) -> LopfPrediction:
        """LOPF values for per-bus injections ``p_kw``, ``q_kvar`` (..., n_bus).

        Slack-bus entries are ignored (held at the operating point).
        """
        x = self.x(p_kw, q_kvar)
        return LopfPrediction(
            v_pu=np.einsum("...ij,...j->...i", self.a_v, x) + self.b_v,
            i_a=np.einsum("...ij,...j->...i", self.a_i, x) + self.b_i,
            p_gcp_kw=np.einsum("...j,...j->...", self.a_pgcp, x) + self.b_pgcp,
            q_gcp_kvar=np.einsum("...j,...j->...", self.a_qgcp, x) + self.b_qgcp,
        )


def stack_x(pq, p_kw, q_kvar) -> np.ndarray:
    """``[p_kw[..., pq], q_kvar[..., pq]]`` concatenated on the last axis."""
    p_kw, q_kvar = np.broadcast_arrays(np.asarray(p_kw, float), np.asarray(q_kvar, float))
    return np.concatenate([p_kw[..., pq], q_kvar[..., pq]], axis=-1)


def linearize(
    net: Network,
    p_kw,
    q_kvar,
    v0=None,
    tol: float = 1e-10,
    max_iter: int = 30,
    result: LoadFlowResult | None = None,
) -> LopfModel:
    """LOPF blocks at the load-flow solution of injections ``p_kw``, ``q_kvar``.

    Parameters
    ----------
    net : Network
    p_kw, q_kvar : array_like, (..., n_bus)
        Operating-point injections, load convention [kW], [kvar].
    v0 : array_like of complex, optional
        Warm start of the load flow [pu].
    tol, max_iter
        Load-flow settings (see :func:`evdispatch.physics.loadflow.solve`).
    result : LoadFlowResult, optional
        An already solved load flow of exactly these injections (skips the solve).

    Returns
    -------
    LopfModel

    Raises
    ------
    ConvergenceError
        If the load flow of any operating point did not converge.
    """
    p_kw, q_kvar = np.broadcast_arrays(np.asarray(p_kw, float), np.asarray(q_kvar, float))
    res = result if result is not None else solve(net, p_kw, q_kvar, v0, tol, max_iter)
    if not np.all(res.converged):
        bad = int(np.size(res.converged) - np.count_nonzero(res.converged))
        raise ConvergenceError(
            f"load flow did not converge at {bad} of {np.size(res.converged)} operating points"
        )
    s = sensitivity.compute(net, res.v)
    pq = net.pq
    x0 = stack_x(pq, p_kw, q_kvar)

    def cat(d_p, d_q):
        return np.concatenate([d_p[..., pq], d_q[..., pq]], axis=-1)

    a_v = cat(s.dv_dp, s.dv_dq)
    a_i = cat(s.di_dp, s.di_dq)
    a_p = cat(s.dpgcp_dp, s.dpgcp_dq)
    a_q = cat(s.dqgcp_dp, s.dqgcp_dq)
    v0_pu = res.v_pu
    return LopfModel(
        pq=pq,
        x0=x0,
        p0_kw=np.array(p_kw),
        q0_kvar=np.array(q_kvar),
        e0=res.v,
        v0_pu=v0_pu,
        i0_a=res.i_a,
        p_gcp0_kw=res.p_gcp_kw,
        q_gcp0_kvar=res.q_gcp_kvar,
        a_v=a_v,
        b_v=v0_pu - np.einsum("...ij,...j->...i", a_v, x0),
        a_i=a_i,
        b_i=res.i_a - np.einsum("...ij,...j->...i", a_i, x0),
        a_pgcp=a_p,
        b_pgcp=res.p_gcp_kw - np.einsum("...j,...j->...", a_p, x0),
        a_qgcp=a_q,
        b_qgcp=res.q_gcp_kvar - np.einsum("...j,...j->...", a_q, x0),
        iterations=res.iterations,
    )


def _impedance_pq(net: Network) -> np.ndarray:
    """Z = inv(Y_pp) [pu] (m, m): PQ-bus voltage change per PQ-bus current injection."""
    z = net._index.get("__z_pq__")
    if z is None:
        y = net.ybus_dense()
        z = np.linalg.inv(y[np.ix_(net.pq, net.pq)])
        net._index["__z_pq__"] = z
    return z


def _current_operator_inverse(net: Network, e0: np.ndarray) -> np.ndarray:
    """Real inverse (K, 2m, 2m) of w -> N(w) = diag(conj I0) Z w + diag(E0) conj(w).

    N is the linearized injection map in the current variables ``w = Y_pp d``.
    """
    pq = net.pq
    m = len(pq)
    z = _impedance_pq(net)
    i0 = e0 @ net.ybus_dense()[pq, :].T  # (K, m)
    a = np.conj(i0)[:, :, None] * z[None]  # complex-linear part (K, m, m)
    b = e0[:, pq]  # diagonal anti-linear part (K, m)
    k = e0.shape[0]
    nmat = np.empty((k, 2 * m, 2 * m))
    nmat[:, :m, :m] = a.real
    nmat[:, :m, m:] = -a.imag
    nmat[:, m:, :m] = a.imag
    nmat[:, m:, m:] = a.real
    d = np.arange(m)
    nmat[:, d, d] += b.real
    nmat[:, d, d + m] += b.imag
    nmat[:, d + m, d] += b.imag
    nmat[:, d + m, d + m] += -b.real
    with single_thread_blas(nmat.size):
        return np.linalg.inv(nmat)


def _apply(minv: np.ndarray, w: np.ndarray) -> np.ndarray:
    m = w.shape[-1]
    z = np.einsum("kij,kj->ki", minv, np.concatenate([w.real, w.imag], axis=-1))
    return z[:, :m] + 1j * z[:, m:]


def _abs_remainder(z: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Upper bound of |z + u| - |z| - Re(conj(z) u)/|z| (>= 0), elementwise."""
    az, au = np.abs(z), np.abs(u)
    with np.errstate(invalid="ignore", divide="ignore"):
        zhat = np.where(az > 0, np.conj(z) / np.where(az > 0, az, 1.0), 0.0)
        along = (zhat * u).real
        across = (zhat * u).imag
        quad = np.where(au < az, across**2 / (2 * np.where(au < az, az - au, 1.0)), np.inf)
    return np.minimum(au - along, quad)


def _delta(model: LopfModel, net: Network, p_kw, q_kvar):
    """Operating voltages (K, n), injection change ds (K, m) [pu], N^-1 and w1 = N^-1 ds."""
    flat_e0 = model.e0.reshape(-1, net.n_bus)
    k = flat_e0.shape[0]
    p_kw, q_kvar = np.broadcast_arrays(np.asarray(p_kw, float), np.asarray(q_kvar, float))
    dp = (p_kw - model.p0_kw).reshape(k, -1)[:, net.pq]
    dq = (q_kvar - model.q0_kvar).reshape(k, -1)[:, net.pq]
    ds = -(dp + 1j * dq) / net.base_kva
    ninv = _current_operator_inverse(net, flat_e0)
    return flat_e0, ds, ninv, _apply(ninv, ds)


def _refine(upper, w1_abs, z_abs, ninv, valid, n_iter: int = 30):
    """Componentwise tightening of a valid bound ``upper >= |w - w1|`` (K, m).

    ``|w - w1| <= R (|Z| |w| o |w|)`` with ``|w| <= |w1| + |w - w1|`` and ``R_ij`` the
    complex-modulus majorant of ``N^{-1}``; the right side is monotone, so
    ``U <- min(U, R (|Z| (|w1| + U) o (|w1| + U)))`` keeps a valid bound at every step.
    """
    m = w1_abs.shape[1]
    r = np.hypot(ninv[:, :m, :m], ninv[:, :m, m:]) + np.hypot(ninv[:, m:, :m], ninv[:, m:, m:])
    u = np.where(valid[:, None], upper, 0.0)
    for _ in range(n_iter):
        w = w1_abs + u
        new = np.minimum(u, np.einsum("kij,kj->ki", r, (w @ z_abs.T) * w))
        done = np.all(new >= (1 - 1e-6) * u)
        u = new
        if done:
            break
    return np.where(valid[:, None], u, np.inf)


def error_bound(net: Network, model: LopfModel, p_kw, q_kvar) -> LopfErrorBound:
    """Rigorous bound on |load flow - LOPF| for injections ``p_kw``, ``q_kvar``.

    Parameters
    ----------
    net : Network
    model : LopfModel
        Blocks from :func:`linearize` (same leading dims as the injections).
    p_kw, q_kvar : array_like, (..., n_bus)
        New injections, load convention [kW], [kvar].

    Returns
    -------
    LopfErrorBound
        Bounds in pu (voltages), A (currents), kW/kvar (GCP); see the module docstring.
    """
    lead = model.e0.shape[:-1]
    e0, ds, ninv, w1 = _delta(model, net, p_kw, q_kvar)
    pq = net.pq
    m = len(pq)
    n = net.n_bus
    z = _impedance_pq(net)
    z_abs = np.abs(z)
    gamma = z_abs.sum(axis=1).max()
    nr = np.sqrt(ninv[:, :, :m] ** 2 + ninv[:, :, m:] ** 2).sum(axis=2)  # (K, 2m)
    rho_i = np.sqrt(nr[:, :m] ** 2 + nr[:, m:] ** 2)  # (K, m)
    rho = rho_i.max(axis=1, initial=0.0)
    t1 = np.abs(w1).max(axis=1, initial=0.0)
    h = 4 * rho * gamma * t1
    valid = h < 1
    safe = np.where(valid, 1 - h, 1.0)
    tstar = np.where(valid, 2 * t1 / (1 + np.sqrt(safe)), np.inf)
    with np.errstate(invalid="ignore"):
        eps_w = np.where(valid[:, None], rho_i * gamma * (tstar**2)[:, None], np.inf)  # (K, m)
    eps_w = _refine(eps_w, np.abs(w1), z_abs, ninv, valid)

    # voltage change d = Z w (slack rows 0)
    z_full = np.zeros((n, m), dtype=complex)
    z_full[pq] = z
    eps = eps_w @ np.abs(z_full).T  # (K, n): bound on |d - d1|
    d1 = w1 @ z_full.T
    bound_v = eps + _abs_remainder(e0, d1)
    bound_v[:, net.slack] = 0.0

    # branch current I_b = -yf_to (E_f - E_t) + (yf_from + yf_to) E_f
    zd = np.abs(z_full[net.branch_from] - z_full[net.branch_to])  # (nb, m)
    eps_delta = eps_w @ zd.T  # (K, nb)
    eps_i = (
        np.abs(net.yf_to) * eps_delta + np.abs(net.yf_from + net.yf_to) * eps[:, net.branch_from]
    )
    i0 = branch_currents_pu(net, e0)
    di1 = branch_currents_pu(net, d1)
    bound_i = (eps_i + _abs_remainder(i0, di1)) * net.i_base_a

    # GCP: dI_slack = Y_sp d = (Y_sp Z) w, S_0 = E_0 conj(I_slack)
    y_sp = np.asarray(net.ybus[net.slack, :].todense()).ravel()[pq]
    g = np.abs(y_sp @ z)  # (m,)
    bound_s = np.abs(e0[:, net.slack]) * (eps_w @ g) * net.base_kva

    return LopfErrorBound(
        v_pu=bound_v.reshape(lead + (n,)),
        i_a=bound_i.reshape(lead + (net.n_branch,)),
        p_gcp_kw=bound_s.reshape(lead),
        q_gcp_kvar=bound_s.reshape(lead),
        valid=valid.reshape(lead),
        h=h.reshape(lead),
    )


def second_order_estimate(net: Network, model: LopfModel, p_kw, q_kvar) -> np.ndarray:
    """Leading (second-order) Taylor term of the LOPF voltage-magnitude error [pu].

    ``|E|_lf - |E|_lopf ~= Re(conj(e) d2) + Im(conj(e) d1)^2 / (2 |E0|)`` with
    ``d1 = L^{-1} ds`` and ``d2 = -L^{-1} Q(d1)``; shape (..., n_bus).
    """
    lead = model.e0.shape[:-1]
    e0, ds, ninv, w1 = _delta(model, net, p_kw, q_kvar)
    pq = net.pq
    z = _impedance_pq(net)
    d1 = w1 @ z.T
    quad = (z @ w1.T).T * np.conj(w1)  # Q(d1) = d1 * conj(Y_pp d1) = (Z w1) * conj(w1)
    w2 = -_apply(ninv, quad)
    d2 = w2 @ z.T
    ep = e0[:, pq]
    ehat = np.conj(ep / np.abs(ep))
    est = np.zeros(e0.shape)
    est[:, pq] = (ehat * d2).real + (ehat * d1).imag ** 2 / (2 * np.abs(ep))
    return est.reshape(lead + (net.n_bus,))
