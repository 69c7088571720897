"""Real-time MPC: tracks the dispatch plan's 5-min energy with the BESS and EV chargers.

Interface (the implementation follows in this module):

``Mpc(cfg, net=None, options=MpcOptions())`` is built once per configuration (network,
sensitivities layout, OSQP problem); ``Mpc.step(MpcInputs) -> MpcDecision`` updates the
problem data and re-solves warm-started. ``step`` never raises on a solver failure: a
failed, infeasible or timed-out solve comes back as ``MpcDecision.status != "ok"`` so the
loop can take its fallback.
"""

from __future__ import annotations

from dataclasses import dataclass

from evdispatch.controller.realtime.types import MpcDecision, MpcInputs

__all__ = ["Mpc", "MpcOptions"]


@dataclass(frozen=True)
class MpcOptions:
    """Settings of the MPC (defaults from the config's ``realtime`` block where given).

    Attributes
    ----------
    period_s : float
        MPC period = length of the fine steps [s] (``realtime.period_s``).
    horizon_s : float
        Prediction horizon [s] (``realtime.horizon_s``).
    ev_lag_s : float
        Actuation lag of a charger: time before an EV follows a new limit [s] (IEC 61851
        PWM update at most every 5 s plus the EV's own response).
    default_dwell_s : float
        Assumed stay of an EV whose departure is unknown, from its arrival [s].
    time_limit_s : float
        OSQP time limit; a solve that hits it is reported as ``timeout`` [s].
    """

    period_s: float = 30.0
    horizon_s: float = 3600.0
    ev_lag_s: float = 10.0
    default_dwell_s: float = 4 * 3600.0
    time_limit_s: float = 0.5


class Mpc:
    """The real-time MPC of one site, built once and re-solved every cycle."""

    def __init__(self, cfg, net=None, options: MpcOptions | None = None):
        self.cfg = cfg
        self.options = options or MpcOptions(period_s=cfg.realtime.period_s,
                                             horizon_s=cfg.realtime.horizon_s)

    def step(self, inputs: MpcInputs) -> MpcDecision:
        """Solve one MPC step; see the module docstring."""
        raise NotImplementedError
