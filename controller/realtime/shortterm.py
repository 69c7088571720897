r"""Short-term forecast of the uncontrollable injections (load - PV) over the MPC horizon.

Method: persistence of the measured residual, blended toward the day-ahead median.
With ``x(t)`` the uncontrollable net injection of a bus measured now (the state estimate
minus the device meters) and ``b(t)`` the day-ahead median scenario of the same quantity,

    x_hat(t + h) = b(t + h) + (x(t) - b(t)) exp(-h / tau)

so a short lead keeps what is measured now (persistence) and a long lead returns to the
day-ahead shape, which knows the daily pattern (the office load rising at 8:00, PV
following the sun) that persistence cannot. Without a baseline the forecast is plain
persistence. ``tau`` is chosen on training days (``benchmarks/shortterm.py`` prints the
comparison with persistence on held-out days).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from evdispatch.controller.realtime.types import GridEstimate, ShortTermForecast

__all__ = ["Baseline", "blend", "baseline_from_scenarios", "ShortTermForecaster",
           "uncontrollable_now", "DEFAULT_TAU_S"]

#: Default decay of the measured residual [s]: on the training days (1-15 June 2016) 2 h and
#: 4 h tie and both beat 1 h and shorter (``benchmarks/shortterm.py``).
DEFAULT_TAU_S = 7200.0


def blend(x_now, base_now, base_ahead, lead_s, tau_s: float = DEFAULT_TAU_S) -> np.ndarray:
    """Persistence of the residual ``x_now - base_now`` decaying toward ``base_ahead``.

    Parameters
    ----------
    x_now : array_like (..., n)
        Measured value now [kW].
    base_now : array_like (..., n)
        Baseline (day-ahead median) now [kW].
    base_ahead : array_like (K, ..., n)
        Baseline at the lead times [kW].
    lead_s : array_like (K,)
        Lead times [s] (>= 0).
    tau_s : float
        Decay time of the residual [s]; ``inf`` = persistence of the residual.

    Returns
    -------
    ndarray (K, ..., n)
    """
    lead = np.asarray(lead_s, float)
    base_ahead = np.asarray(base_ahead, float)
    w = np.exp(-lead / tau_s) if np.isfinite(tau_s) else np.ones_like(lead)
    w = w.reshape(w.shape + (1,) * (base_ahead.ndim - 1))
    return base_ahead + (np.asarray(x_now, float) - np.asarray(base_now, float)) * w


@dataclass(frozen=True)
class Baseline:
    """Day-ahead median of the uncontrollable injection per bus, per plan slot.

    Attributes
    ----------
    t0 : datetime
        Start of slot 0 (aware UTC).
    dt_s : float
        Slot length [s].
    p_kw, q_kvar : ndarray (T, n_bus)
        Slot means, load convention [kW], [kvar].
    """

    t0: dt.datetime
    dt_s: float
    p_kw: np.ndarray
    q_kvar: np.ndarray

    def at(self, t: dt.datetime, offsets_s) -> tuple[np.ndarray, np.ndarray]:
        """Values at ``t + offsets_s`` (linear between slot mid-points, edges held).

        Returns
        -------
        p_kw, q_kvar : ndarray (K, n_bus)
        """
        x = (t - self.t0).total_seconds() + np.asarray(offsets_s, float)
        mids = (np.arange(self.p_kw.shape[0]) + 0.5) * self.dt_s
        p = np.stack([np.interp(x, mids, self.p_kw[:, j]) for j in range(self.p_kw.shape[1])],
                     axis=-1)
        q = np.stack([np.interp(x, mids, self.q_kvar[:, j])
                      for j in range(self.q_kvar.shape[1])], axis=-1)
        return p, q


def _weighted_median(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted median over axis 0 of ``x`` (S, ...) with weights ``w`` (S,)."""
    order = np.argsort(x, axis=0)
    xs = np.take_along_axis(x, order, axis=0)
    ws = np.asarray(w, float)[order]
    cum = np.cumsum(ws, axis=0) / ws.sum(axis=0, keepdims=True)
    idx = np.argmax(cum >= 0.5 - 1e-12, axis=0)
    return np.take_along_axis(xs, idx[None], axis=0)[0]


def baseline_from_scenarios(scen) -> Baseline:
    """The per-bus weighted median over the day-ahead scenarios.

    Parameters
    ----------
    scen : ScenarioSet
        Day-ahead scenarios (``p_kw``, ``q_kvar`` (S, T, n_bus), ``weights``, ``times``).
    """
    t0 = scen.times[0].to_pydatetime()
    return Baseline(t0, float(scen.dt_s), _weighted_median(np.asarray(scen.p_kw), scen.weights),
                    _weighted_median(np.asarray(scen.q_kvar), scen.weights))


def uncontrollable_now(est: GridEstimate, net, device_kw: Mapping[str, tuple[float, float]]
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Measured uncontrollable injection per bus: the estimate minus the device meters.

    Parameters
    ----------
    est : GridEstimate
    net : Network
    device_kw : mapping of str to (float, float)
        Metered ``(p_kw, q_kvar)`` of every BESS / EVCS id with fresh data.

    Returns
    -------
    p_kw, q_kvar : ndarray (n_bus,)
        Zero at the slack bus.
    """
    p = np.array(est.p_kw, float)
    q = np.array(est.q_kvar, float)
    for rid, (pk, qk) in device_kw.items():
        k = net.resource_bus[rid]
        p[k] -= pk
        q[k] -= qk
    p[net.slack] = 0.0
    q[net.slack] = 0.0
    return p, q


class ShortTermForecaster:
    """Residual-persistence forecaster blended toward a day-ahead baseline.

    Parameters
    ----------
    baseline : Baseline or None
        Day-ahead median; None = plain persistence.
    horizon_s : float
        Longest lead [s].
    step_s : float
        Spacing of the forecast samples [s].
    tau_s : float
        Decay time of the residual [s].
    """

    def __init__(self, baseline: Baseline | None = None, horizon_s: float = 3600.0,
                 step_s: float = 300.0, tau_s: float = DEFAULT_TAU_S):
        self.baseline = baseline
        self.tau_s = float(tau_s)
        n = int(np.ceil(horizon_s / step_s)) + 1
        self.offsets_s = np.arange(n) * float(step_s)

    def forecast(self, t: dt.datetime, p_now_kw, q_now_kvar) -> ShortTermForecast:
        """Forecast from the uncontrollable injection measured at ``t``.

        Parameters
        ----------
        t : datetime
            Now (aware UTC).
        p_now_kw, q_now_kvar : array_like (n_bus,)
            Measured uncontrollable injection per bus [kW], [kvar]
            (:func:`uncontrollable_now`).
        """
        p_now = np.asarray(p_now_kw, float)
        q_now = np.asarray(q_now_kvar, float)
        k = self.offsets_s.size
        if self.baseline is None:
            return ShortTermForecast(t, self.offsets_s.copy(), np.tile(p_now, (k, 1)),
                                     np.tile(q_now, (k, 1)), method="persistence")
        bp, bq = self.baseline.at(t, self.offsets_s)
        return ShortTermForecast(
            t, self.offsets_s.copy(), blend(p_now, bp[0], bp, self.offsets_s, self.tau_s),
            blend(q_now, bq[0], bq, self.offsets_s, self.tau_s),
            method=f"residual-blend(tau={self.tau_s:g}s)")
