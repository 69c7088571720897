r"""Grid state estimation: linear weighted least squares on rectangular phasors.

State: the bus voltage phasors ``E`` [pu] as ``x = [Re E; Im E]`` (2n). Every measurement
is a complex linear function ``z = h E`` split into its real and imaginary rows:

- PMU voltage phasor at bus k: ``h = e_k`` (``v_pu``, ``v_angle_rad`` of the message);
- PMU current phasor: at the slack bus the current drawn from the upstream grid,
  ``h = Y[slack, :]``; elsewhere the current entering a branch at its from end,
  ``h = yf_from e_from + yf_to e_to`` (in A, divided by the branch's current base);
- zero-injection buses (no resource, not the slack): ``Y[k, :] E = 0``, exact virtual rows;
- pseudo-measurements of a bus's net power ``S`` (device meters + forecast) as a current
  injection ``Y[k, :] E = conj(-S / (base E_k))``, linear once ``E_k`` is fixed: the
  estimate is repeated a few times with ``E_k`` from the previous pass.

Weights are ``1 / sigma^2`` per real row. Bad data: after each solve the normalized
residuals ``|r_i| / sqrt(Omega_ii)``, ``Omega = R - H G^{-1} H^T``, of the PMU rows are
computed; if the largest exceeds :attr:`EstimatorOptions.lnr_threshold`, the whole phasor
channel it belongs to is removed and the state re-estimated (one gross error identified and
removed, not averaged in), up to ``max_removals`` times. The state is observable when the
weighted measurement matrix has full column rank 2n; otherwise the estimate is not valid.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from evdispatch.controller.realtime.types import GridEstimate, PseudoInjection
from evdispatch.physics.loadflow import branch_currents_pu
from evdispatch.physics.network import Network, build_network

__all__ = ["GridEstimator", "EstimatorOptions", "GridEstimate", "PseudoInjection",
           "pseudo_injections", "zero_injection_buses", "exact_estimate"]


@dataclass(frozen=True)
class _Fit:
    """One weighted least-squares fit: the voltages, the weighted rows (real form), their
    weighted residuals and the gain ``G^-1 H'`` that the residual test needs."""

    v: np.ndarray
    hw: np.ndarray
    r_w: np.ndarray
    gain: np.ndarray


def _largest_normalized_residual(fit: _Fit, keep: np.ndarray, cand: np.ndarray,
                                 threshold: float) -> int | None:
    """The kept PMU measurement (index into the fixed rows) whose normalized residual is the
    largest above ``threshold``, or None (rows come in re/im pairs)."""
    omega = 1.0 - np.einsum("ij,ji->i", fit.hw, fit.gain)
    best, best_lnr = None, threshold
    for j, c in enumerate(np.flatnonzero(keep)):
        if not cand[c]:
            continue
        for row in (2 * j, 2 * j + 1):
            if omega[row] > 1e-8:
                lnr = abs(fit.r_w[row]) / np.sqrt(omega[row])
                if lnr > best_lnr:
                    best, best_lnr = c, lnr
    return best


@dataclass(frozen=True)
class EstimatorOptions:
    """Noise model and bad-data settings.

    Attributes
    ----------
    sigma_v_pu : float
        Standard deviation of each rectangular component of a PMU voltage phasor [pu].
    sigma_i_frac : float
        Standard deviation of a PMU current component, relative to its magnitude [-].
    sigma_i_floor_pu : float
        Lower bound of that deviation [pu of the current base].
    sigma_zero_pu : float
        Deviation of the zero-injection virtual rows [pu] (small: they are exact).
    lnr_threshold : float
        Largest normalized residual above which a channel is declared bad [-].
    max_removals : int
        Most channels removed in one estimate.
    pseudo_passes : int
        Passes that re-linearize the pseudo current injections at the new estimate.
    """

    sigma_v_pu: float = 2e-4
    sigma_i_frac: float = 5e-3
    sigma_i_floor_pu: float = 1e-4
    sigma_zero_pu: float = 1e-6
    lnr_threshold: float = 4.0
    max_removals: int = 3
    pseudo_passes: int = 4


def exact_estimate(net: Network, p_kw, q_kvar, t: dt.datetime) -> GridEstimate:
    """The estimate a perfect estimator would give: the load flow of these injections.

    Parameters
    ----------
    net : Network
    p_kw, q_kvar : array_like (n_bus,)
        Per-bus injections, load convention [kW], [kvar].
    t : datetime
        Time tag (aware UTC).
    """
    from evdispatch.physics import loadflow

    res = loadflow.solve(net, p_kw, q_kvar)
    s = res.v * np.conj(net.ybus @ res.v)
    return GridEstimate(t=t, bus_ids=list(net.bus_ids), v=res.v, p_kw=-s.real * net.base_kva,
                        q_kvar=-s.imag * net.base_kva, p_gcp_kw=float(res.p_gcp_kw),
                        q_gcp_kvar=float(res.q_gcp_kvar), i_a=res.i_a, residual=0.0, dof=0,
                        valid=bool(res.converged), observable=True)


def zero_injection_buses(net: Network) -> list[int]:
    """Indices of the buses without any resource other than the slack (exact zero rows)."""
    used = set(net.resource_bus.values())
    return [k for k in range(net.n_bus) if k != net.slack and k not in used]


def pseudo_injections(cfg, net: Network, device_kw: Mapping[str, tuple[float, float] | None],
                      p_unc_kw=None, q_unc_kvar=None, pmu_buses=(),
                      sigma_device_kva: float = 1.0,
                      sigma_forecast_frac: float = 0.3) -> dict[str, PseudoInjection]:
    """Pseudo-measurements of the net power of every resource bus without a PMU.

    Parameters
    ----------
    cfg : SiteConfig
    net : Network
    device_kw : mapping of str to (float, float) or None
        Measured ``(p_kw, q_kvar)`` of each BESS / EVCS id (load convention); None when
        stale (then the device counts 0 with its rating as deviation).
    p_unc_kw, q_unc_kvar : array_like (n_bus,), optional
        Forecast uncontrollable net injection per bus now (load - PV) [kW], [kvar];
        None = 0 with the resources' ratings as deviation.
    pmu_buses : iterable of str
        Buses that have a PMU (skipped).
    sigma_device_kva : float
        Deviation of a device meter [kVA].
    sigma_forecast_frac : float
        Deviation of the forecast, as a fraction of the uncontrollable ratings at the bus.

    Returns
    -------
    dict of str to PseudoInjection
        Per bus id.
    """
    skip = set(pmu_buses)
    n = net.n_bus
    p = np.zeros(n)
    q = np.zeros(n)
    var = np.zeros(n)
    has = np.zeros(n, bool)
    res = cfg.resources
    rating_unc = np.zeros(n)
    for ld in res.loads:
        rating_unc[net.resource_bus[ld.id]] += ld.p_peak_kw
        has[net.resource_bus[ld.id]] = True
    for pv in res.pv:
        rating_unc[net.resource_bus[pv.id]] += pv.kwp
        has[net.resource_bus[pv.id]] = True
    if p_unc_kw is not None:
        p += np.asarray(p_unc_kw, float)
        q += np.zeros(n) if q_unc_kvar is None else np.asarray(q_unc_kvar, float)
        var += (sigma_forecast_frac * rating_unc) ** 2
    else:
        var += rating_unc**2
    for r in [*res.bess, *res.evcs]:
        k = net.resource_bus[r.id]
        has[k] = True
        meas = device_kw.get(r.id)
        if meas is None:
            var[k] += float(getattr(r, "s_kva", None) or r.p_max_kw) ** 2
        else:
            p[k] += meas[0]
            q[k] += meas[1]
            var[k] += sigma_device_kva**2
    out = {}
    for k in range(n):
        if has[k] and k != net.slack and net.bus_ids[k] not in skip:
            out[net.bus_ids[k]] = PseudoInjection(float(p[k]), float(q[k]),
                                                  float(np.sqrt(max(var[k], 1e-6))))
    return out


@dataclass
class _Rows:
    """Complex measurement rows: ``z ~= H E`` with deviation ``sigma`` per real row."""

    h: list
    z: list
    sigma: list
    name: list
    bad_data_candidate: list


class GridEstimator:
    """State estimator of one site, built once (network, measurement layout).

    Parameters
    ----------
    cfg : SiteConfig
    net : Network, optional
        Default ``build_network(cfg)``.
    options : EstimatorOptions, optional
    current_branches : mapping of str to str, optional
        ``"<bus>:<channel>"`` -> branch id (or ``"GCP"``) that a PMU current channel
        measures. Default: at the slack bus the GCP current, elsewhere the first branch
        starting at the bus (the plant simulator's convention).
    """

    def __init__(self, cfg, net: Network | None = None, options: EstimatorOptions | None = None,
                 current_branches: Mapping[str, str] | None = None):
        self.cfg = cfg
        self.net = net if net is not None else build_network(cfg)
        self.options = options or EstimatorOptions()
        self.current_branches = dict(current_branches or {})
        self._y = self.net.ybus_dense()
        self._zero = zero_injection_buses(self.net)
        self._last_v: np.ndarray | None = None

    # ------------------------------------------------------------------ rows

    def _branch_row(self, b: int) -> np.ndarray:
        h = np.zeros(self.net.n_bus, complex)
        h[self.net.branch_from[b]] += self.net.yf_from[b]
        h[self.net.branch_to[b]] += self.net.yf_to[b]
        return h

    def _current_row(self, bus_id: str, channel: str) -> tuple[np.ndarray, float] | None:
        """Row and current base [A] of a current channel, or None if it maps nowhere."""
        net = self.net
        k = net.bus_index(bus_id)
        target = self.current_branches.get(f"{bus_id}:{channel}")
        if target is None:
            if k == net.slack:
                target = "GCP"
            else:
                hits = np.flatnonzero(net.branch_from == k)
                if len(hits) == 0:
                    return None
                target = net.branch_ids[int(hits[0])]
        if target == "GCP":
            i_base = net.base_kva / (np.sqrt(3.0) * net.bus_kv[net.slack])
            return self._y[net.slack].astype(complex), float(i_base)
        b = net.branch_index(target)
        return self._branch_row(b), float(net.i_base_a[b])

    def _pmu_rows(self, pmu: Mapping) -> tuple[_Rows, float | None]:
        o = self.options
        rows = _Rows([], [], [], [], [])
        f = []
        for bus_id, msg in pmu.items():
            if msg is None or not getattr(msg, "valid", False):
                continue
            dev = getattr(msg, "device", bus_id)
            k = self.net.bus_index(bus_id)
            if msg.v_pu is not None and msg.v_angle_rad is not None:
                h = np.zeros(self.net.n_bus, complex)
                h[k] = 1.0
                rows.h.append(h)
                rows.z.append(msg.v_pu * np.exp(1j * msg.v_angle_rad))
                rows.sigma.append(o.sigma_v_pu)
                rows.name.append(f"{dev}:V")
                rows.bad_data_candidate.append(True)
            if msg.f_hz is not None:
                f.append(msg.f_hz)
            for ph in msg.phasors:
                if not ph.name.upper().startswith("I"):
                    continue
                got = self._current_row(bus_id, ph.name)
                if got is None:
                    continue
                h, i_base = got
                z = ph.mag / i_base * np.exp(1j * ph.angle_rad)
                rows.h.append(h)
                rows.z.append(z)
                rows.sigma.append(max(o.sigma_i_frac * abs(z), o.sigma_i_floor_pu))
                rows.name.append(f"{dev}:{ph.name}")
                rows.bad_data_candidate.append(True)
        return rows, (float(np.median(f)) if f else None)

    # ------------------------------------------------------------------ solve

    def estimate(self, pmu: Mapping, pseudo: Mapping[str, PseudoInjection] | None = None,
                 t: dt.datetime | None = None) -> GridEstimate:
        """Estimate the grid state from one snapshot.

        Parameters
        ----------
        pmu : mapping of str to PmuMeasurement
            Bus id -> the latest valid PMU measurement of that bus.
        pseudo : mapping of str to PseudoInjection, optional
            Bus id -> pseudo-measurement of its net power (:func:`pseudo_injections`).
        t : datetime, optional
            Time tag of the estimate (default: the newest PMU ``measured_at`` or ``ts``).

        Returns
        -------
        GridEstimate
            ``valid=False`` with ``observable=False`` if the kept measurements do not
            determine every voltage.
        """
        net, o = self.net, self.options
        n = net.n_bus
        rows, f_hz = self._pmu_rows(pmu)
        if t is None:
            stamps = [getattr(m, "measured_at", None) or getattr(m, "ts", None)
                      for m in pmu.values() if m is not None]
            stamps = [s for s in stamps if s is not None]
            t = max(stamps) if stamps else dt.datetime.now(dt.UTC)
        fixed_h = rows.h + [self._y[k].astype(complex) for k in self._zero]
        fixed_z = rows.z + [0.0] * len(self._zero)
        fixed_s = rows.sigma + [o.sigma_zero_pu] * len(self._zero)
        fixed_n = rows.name + [f"{net.bus_ids[k]}:zero" for k in self._zero]
        cand = rows.bad_data_candidate + [False] * len(self._zero)
        pseudo = dict(pseudo or {})
        pk = [net.bus_index(b) for b in pseudo]
        s_pu = np.array([-(ps.p_kw + 1j * ps.q_kvar) / net.base_kva for ps in pseudo.values()])
        sig_s = np.array([ps.sigma_kva / net.base_kva for ps in pseudo.values()])
        keep = np.ones(len(fixed_h), bool)
        removed: list[str] = []
        v_guess = self._initial_guess(rows)

        while True:
            res = self._solve(fixed_h, fixed_z, fixed_s, keep, pk, s_pu, sig_s, v_guess)
            if res is None:
                return self._invalid(t, removed, "not observable: measurement matrix rank "
                                     "below 2 x buses", f_hz)
            v = res.v
            if len(removed) >= o.max_removals:
                break
            best = _largest_normalized_residual(res, keep, cand, o.lnr_threshold)
            if best is None:
                break
            keep[best] = False
            removed.append(fixed_n[best])
            v_guess = v
        self._last_v = v
        s_inj = v * np.conj(self._y @ v)
        p_kw = -s_inj.real * net.base_kva
        q_kvar = -s_inj.imag * net.base_kva
        m_rows = res.hw.shape[0]
        return GridEstimate(
            t=t, bus_ids=list(net.bus_ids), v=v, p_kw=p_kw, q_kvar=q_kvar,
            p_gcp_kw=float(s_inj[net.slack].real * net.base_kva),
            q_gcp_kvar=float(s_inj[net.slack].imag * net.base_kva),
            i_a=np.abs(branch_currents_pu(net, v)) * net.i_base_a,
            residual=float(res.r_w @ res.r_w), dof=int(m_rows - 2 * n), removed=tuple(removed),
            observable=True, valid=True, n_meas=int(m_rows), f_hz=f_hz,
        )

    def _initial_guess(self, rows: _Rows) -> np.ndarray:
        n = self.net.n_bus
        if self._last_v is not None:
            return self._last_v.copy()
        volts = [z for z, nm in zip(rows.z, rows.name, strict=True) if nm.endswith(":V")]
        v0 = complex(np.mean(volts)) if volts else complex(self.net.v_slack_pu)
        return np.full(n, v0 if abs(v0) > 0.5 else 1.0, complex)

    def _solve(self, fixed_h, fixed_z, fixed_s, keep, pk, s_pu, sig_s,
               v_guess) -> _Fit | None:
        """WLS with the pseudo rows linearized at ``v_guess``; None if not observable."""
        n = self.net.n_bus
        kept = np.flatnonzero(keep)
        h_fix = np.array([fixed_h[i] for i in kept]).reshape(len(kept), n)
        z_fix = np.array([fixed_z[i] for i in kept], complex)
        s_fix = np.array([fixed_s[i] for i in kept], float)
        v = v_guess.copy()
        for k in range(max(1, self.options.pseudo_passes if pk else 1)):
            if pk:
                vk = np.where(np.abs(v[pk]) > 0.5, v[pk], 1.0)
                h_ps = self._y[pk].astype(complex)
                z_ps = np.conj(s_pu / vk)
                s_ps = sig_s / np.abs(vk)
                h_all = np.vstack([h_fix, h_ps])
                z_all = np.concatenate([z_fix, z_ps])
                s_all = np.concatenate([s_fix, s_ps])
            else:
                h_all, z_all, s_all = h_fix, z_fix, s_fix
            hr = _real_rows(h_all)
            zr = np.column_stack([z_all.real, z_all.imag]).ravel()
            sr = np.repeat(s_all, 2)
            hw = hr / sr[:, None]
            zw = zr / sr
            # the passes only re-weight rows (by a nonzero factor): the rank is the first's
            if k == 0 and (hw.shape[0] < 2 * n or np.linalg.matrix_rank(
                    hw, tol=1e-9 * np.abs(hw).max()) < 2 * n):
                return None
            x, *_ = np.linalg.lstsq(hw, zw, rcond=None)
            v = x[:n] + 1j * x[n:]
        g_inv = np.linalg.inv(hw.T @ hw)
        return _Fit(v, hw, zw - hw @ x, g_inv @ hw.T)

    def _invalid(self, t, removed, why, f_hz) -> GridEstimate:
        n, nb = self.net.n_bus, self.net.n_branch
        nan = np.full(n, np.nan)
        return GridEstimate(t=t, bus_ids=list(self.net.bus_ids), v=np.full(n, np.nan, complex),
                            p_kw=nan, q_kvar=nan.copy(), p_gcp_kw=float("nan"),
                            q_gcp_kvar=float("nan"), i_a=np.full(nb, np.nan),
                            residual=float("nan"), dof=0, removed=tuple(removed),
                            observable=False, valid=False, detail=why, f_hz=f_hz)


def _real_rows(h: np.ndarray) -> np.ndarray:
    """Real rows ``[Re z; Im z]`` interleaved per measurement, over ``[Re E, Im E]``."""
    m, n = h.shape
    out = np.empty((2 * m, 2 * n))
    out[0::2, :n] = h.real
    out[0::2, n:] = -h.imag
    out[1::2, :n] = h.imag
    out[1::2, n:] = h.real
    return out
