"""What the cycle hands a controller and what it gets back, and the fallback controller.

A controller (the MPC adapter, :mod:`~evdispatch.controller.realtime.mpc_adapter`, or the
:class:`FallbackController`) maps the cycle's :class:`CycleInputs` to a :class:`Decision`:
set-points before the safety envelope, with the solve's statistics as the contract's
:class:`~evdispatch.messages.SolverStats` (the cycle stamps them and publishes them as they
are).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from evdispatch.controller.realtime.snapshot import Snapshot
from evdispatch.messages import PlanMessage, SolverStats

if TYPE_CHECKING:
    from evdispatch.controller.realtime.types import GridEstimate, ShortTermForecast


@dataclass(frozen=True)
class CycleInputs:
    """What the controller sees in one cycle.

    Attributes
    ----------
    snapshot : Snapshot
    plan : PlanMessage or None
    slot : int or None
        Index of the current plan slot (None without a plan or outside it).
    p_ref_kw : float or None
        Reference GCP power of the current slot [kW] (the plan's, or the hold value
        without a plan).
    e_slot_kwh : float
        GCP energy already measured in the current slot [kWh].
    t_left_s : float
        Time left in the current slot [s].
    period_s : float
        Cycle period [s].
    last_bess_kw : dict of str to float
        Active power of the last BESS set-point sent per device [kW].
    grid : GridEstimate or None
        The cycle's state estimate (None when none could be made or it is not valid).
    forecast : ShortTermForecast or None
        The uncontrollable injections over the horizon (None without an estimate).
    """

    snapshot: Snapshot
    plan: PlanMessage | None
    slot: int | None
    p_ref_kw: float | None
    e_slot_kwh: float
    t_left_s: float
    period_s: float
    last_bess_kw: dict[str, float] = field(default_factory=dict)
    grid: GridEstimate | None = None
    forecast: ShortTermForecast | None = None


def stats(solver: str, status: str = "ok", solve_s: float = 0.0, **kw: Any) -> SolverStats:
    """Solver statistics of a decision (the cycle adds time, sequence and fallback)."""
    return SolverStats(component="mpc", solver=solver, status=status, solve_s=max(0.0, solve_s),
                       **kw)


@dataclass
class Decision:
    """A controller's proposal for one cycle (before the envelope).

    Attributes
    ----------
    bess_kw : dict of str to (float, float)
        ``(p_kw, q_kvar)`` per BESS.
    evcs_kw : dict of str to dict of str to float
        Plug limits [kW] per station; a station left out gets no new limits.
    status : str
        ``"ok"`` or the solver's failure status.
    stats : SolverStats
        The solve's statistics (solver, status, time, iterations, objective, size, detail).
    """

    bess_kw: dict[str, tuple[float, float]] = field(default_factory=dict)
    evcs_kw: dict[str, dict[str, float]] = field(default_factory=dict)
    status: str = "ok"
    stats: SolverStats = field(default_factory=lambda: stats("none", "not run"))


class Controller(Protocol):
    """What the cycle needs of an optimizer (the MPC adapter implements it)."""

    name: str

    def solve(self, inputs: CycleInputs) -> Decision:
        """Propose set-points for the cycle; raise or return a non-ok status on failure."""


class FallbackController:
    """The BESS follows the residual tracking error of the slot, proportionally.

    The power the GCP must average over the rest of the slot to meet the slot's energy is
    ``p_need = (p_ref dt - e_measured) / t_left``; the BESS adds ``gain * (p_need - p_gcp)``
    to its last set-point, shared among the fresh BESS by rating. ``t_left`` is floored at
    one cycle so the correction stays bounded at the end of a slot. EV chargers get nothing
    new (they keep their last valid limits until they lapse).

    Parameters
    ----------
    cfg : SiteConfig
    gain : float
        Proportional gain on the residual tracking error [-].
    """

    name = "fallback"

    def __init__(self, cfg, gain: float = 1.0):
        self.gain = float(gain)
        self._rating = {b.id: float(b.s_kva) for b in cfg.resources.bess}
        self.dt_s = float(cfg.dayahead.dt_s)

    def solve(self, inputs: CycleInputs) -> Decision:
        snap = inputs.snapshot
        fresh = [b for b in snap.bess if b in self._rating]
        if inputs.p_ref_kw is None or snap.p_gcp_kw is None or not fresh:
            # Nothing to track against: hold the BESS at what they do now.
            return Decision({b: (inputs.last_bess_kw.get(b, 0.0), 0.0) for b in fresh},
                            status="ok", stats=stats(self.name, detail="hold"))
        t_left = max(inputs.t_left_s, inputs.period_s)
        e_target = inputs.p_ref_kw * self.dt_s / 3600.0
        p_need = (e_target - inputs.e_slot_kwh) * 3600.0 / t_left
        err_kw = p_need - snap.p_gcp_kw
        total = sum(self._rating[b] for b in fresh)
        out = {}
        for b in fresh:
            base = inputs.last_bess_kw.get(b)
            if base is None:
                base = snap.bess[b].p_kw or 0.0
            out[b] = (base + self.gain * err_kw * self._rating[b] / total, 0.0)
        return Decision(out, status="ok", stats=stats(self.name, objective=float(err_kw),
                                                      detail=f"residual {err_kw:+.2f} kW"))
