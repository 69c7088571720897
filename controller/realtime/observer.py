"""The cycle's estimate and forecast stages: grid state from the PMUs, and the
uncontrollable injections over the horizon.

Every cycle, plan or no plan, :meth:`Observer.observe` makes a state estimate from the
snapshot's PMUs and device meters (:class:`~evdispatch.controller.realtime.estimator.GridEstimator`)
and, from the estimate, the short-term forecast of the uncontrollable injections
(:class:`~evdispatch.controller.realtime.shortterm.ShortTermForecaster`). With
``realtime.forecast: blend`` the forecaster decays the measured residual toward the
day-ahead baseline that the running plan carries (``PlanMessage.p_base_kw``); with
``persistence`` (the default: it tracked as well or better on the validation days), or
without a baseline, it holds what is measured now.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from evdispatch.controller.realtime.estimator import GridEstimator, pseudo_injections
from evdispatch.controller.realtime.shortterm import (
    Baseline,
    ShortTermForecaster,
    uncontrollable_now,
)
from evdispatch.controller.realtime.snapshot import Snapshot
from evdispatch.controller.realtime.types import GridEstimate, ShortTermForecast
from evdispatch.messages import GridState, PlanMessage
from evdispatch.physics.network import Network, build_network

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Observation:
    """What the estimate and forecast stages made of one snapshot.

    Attributes
    ----------
    state : GridState or None
        The ``state/grid`` message of the estimate (valid or not; None when no estimate
        was attempted: no PMU data, or the estimator raised).
    grid : GridEstimate or None
        The estimate, when valid.
    forecast : ShortTermForecast or None
        The uncontrollable injections over the horizon, when the estimate is valid.
    """

    state: GridState | None = None
    grid: GridEstimate | None = None
    forecast: ShortTermForecast | None = None


def baseline_of(plan: PlanMessage | None, net: Network) -> Baseline | None:
    """The forecast's day-ahead baseline carried by ``plan`` in ``net``'s bus order (None
    when the plan carries none)."""
    if plan is None or not plan.p_base_kw:
        return None
    n = len(plan.p_dp_kw)
    p = np.zeros((n, net.n_bus))
    q = np.zeros((n, net.n_bus))
    index = {b: k for k, b in enumerate(net.bus_ids)}
    for bus, values in plan.p_base_kw.items():
        if bus in index:
            p[:, index[bus]] = values
            q[:, index[bus]] = plan.q_base_kvar.get(bus, [0.0] * n)
    return Baseline(plan.t0, float(plan.dt_s), p, q)


class Observer:
    """The estimate and forecast stages of one site (network and estimator built once).

    Parameters
    ----------
    cfg : SiteConfig
    net : Network, optional
    estimator : GridEstimator, optional
    """

    def __init__(self, cfg, net: Network | None = None, estimator: GridEstimator | None = None):
        self.cfg = cfg
        self.net = net if net is not None else build_network(cfg)
        self.estimator = estimator if estimator is not None else GridEstimator(cfg, net=self.net)
        self._bus_of_pmu = {d.id: d.bus for d in cfg.devices_of("pmu")}
        self.forecaster = ShortTermForecaster(None, horizon_s=cfg.realtime.horizon_s)
        self._plan_key: tuple | None = None
        self._seq = 0

    def use_plan(self, plan: PlanMessage | None) -> None:
        """Take the baseline of the plan that runs (once per plan)."""
        key = None if plan is None else (plan.day, plan.t0, len(plan.p_base_kw))
        if key == self._plan_key:
            return
        self._plan_key = key
        blend = self.cfg.realtime.forecast == "blend"
        self.forecaster.baseline = baseline_of(plan, self.net) if blend else None

    def observe(self, snap: Snapshot, plan: PlanMessage | None = None) -> Observation:
        """Estimate the grid from ``snap`` and forecast from the estimate."""
        self.use_plan(plan)
        if not snap.pmu:
            return Observation()
        device_kw = {d: (m.p_kw or 0.0, m.q_kvar or 0.0) for d, m in snap.bess.items()}
        for d, m in snap.evcs.items():
            device_kw[d] = (sum(max(0.0, p.p_kw or 0.0) for p in m.plugs), 0.0)
        pmu = {self._bus_of_pmu[d]: m for d, m in snap.pmu.items() if d in self._bus_of_pmu}
        try:
            pseudo = pseudo_injections(self.cfg, self.net, device_kw, pmu_buses=pmu)
            est = self.estimator.estimate(pmu, pseudo, t=snap.t)
        except Exception as exc:  # no estimate: the MPC linearizes without it
            log.warning("state estimate failed: %s: %s", type(exc).__name__, exc)
            return Observation()
        self._seq += 1
        state = est.to_message(seq=self._seq, ts=snap.t)
        if not est.valid:
            return Observation(state)
        fresh = {d: v for d, v in device_kw.items() if d in self.net.resource_bus}
        forecast = self.forecaster.forecast(snap.t, *uncontrollable_now(est, self.net, fresh))
        return Observation(state, est, forecast)
