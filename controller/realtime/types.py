"""Data types shared by the real-time math (estimator, short-term forecast, MPC) and the cycle.

Everything here is plain data: no bus, no clock, no I/O. The cycle (``loop.py``) builds
:class:`MpcInputs` from its snapshot, calls :meth:`Mpc.step`, and turns :class:`MpcDecision`
into set-points after its safety envelope.

Conventions: LOAD convention (``p_kw > 0`` consumes or charges; the GCP power > 0 is an
import), times aware UTC, SoC as a fraction 0..1. A value the snapshot does not have (a
stale device, no session data) is ``None``, never 0.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field

import numpy as np

from evdispatch.controller.realtime.slots import SlotGrid
from evdispatch.messages import GridState, SolverStats

__all__ = [
    "PseudoInjection",
    "GridEstimate",
    "BessInput",
    "PlugInput",
    "PlanView",
    "ShortTermForecast",
    "MpcInputs",
    "MpcStats",
    "MpcDecision",
    "plug_key",
]


def plug_key(station_id: str, plug_id: str) -> str:
    """Key of a plug in :attr:`MpcInputs.plugs` and :attr:`MpcDecision.limits_kw`:
    ``"<station>/<plug>"`` (e.g. ``"EVCS1/CCS1"``)."""
    return f"{station_id}/{plug_id}"


# --------------------------------------------------------------------------- estimation


@dataclass(frozen=True)
class PseudoInjection:
    """A pseudo-measurement of the total injection of one bus (load convention).

    Built from device measurements (BESS, EVCS meters) plus the forecast of the
    uncontrollable load and PV at that bus; used where no PMU observes the bus.

    Attributes
    ----------
    p_kw, q_kvar : float
        Net power drawn at the bus [kW], [kvar].
    sigma_kva : float
        Standard deviation of the pseudo-measurement [kVA] (large: a forecast).
    """

    p_kw: float
    q_kvar: float
    sigma_kva: float


@dataclass(frozen=True)
class GridEstimate:
    """Result of one state estimation (one entry per bus in ``bus_ids`` order).

    Attributes
    ----------
    t : datetime
        Time tag of the measurements used (aware UTC).
    bus_ids : list of str
        Network bus order (``Network.bus_ids``).
    v : ndarray of complex, (n_bus,)
        Estimated bus voltage phasors [pu], angles relative to the PMUs' time reference.
    p_kw, q_kvar : ndarray, (n_bus,)
        Estimated net power drawn at each bus (load convention) [kW], [kvar]; the slack
        entry is what the network draws from the upstream grid, sign flipped.
    p_gcp_kw, q_gcp_kvar : float
        Estimated power imported at the GCP [kW], [kvar] (> 0 import).
    i_a : ndarray, (n_branch,)
        Estimated branch current magnitudes at the from end [A].
    residual : float
        Weighted sum of squared residuals J of the final estimate [-] (chi-square
        distributed with ``dof`` degrees of freedom when the errors are as assumed).
    dof : int
        Measurement rows minus state variables.
    removed : tuple of str
        Channels identified as bad data and removed (``"<device or bus>:<channel>"``).
    observable : bool
        True if the measurements kept determine every bus voltage.
    valid : bool
        True if the estimate may be used (observable and solved).
    n_meas : int
        Real measurement rows used.
    detail : str
        Why the estimate is not valid, or empty.
    f_hz : float or None
        System frequency from the PMUs [Hz].
    """

    t: dt.datetime
    bus_ids: list[str]
    v: np.ndarray
    p_kw: np.ndarray
    q_kvar: np.ndarray
    p_gcp_kw: float
    q_gcp_kvar: float
    i_a: np.ndarray
    residual: float
    dof: int
    removed: tuple[str, ...] = ()
    observable: bool = True
    valid: bool = True
    n_meas: int = 0
    detail: str = ""
    f_hz: float | None = None

    @property
    def v_pu(self) -> np.ndarray:
        """Voltage magnitudes [pu]."""
        return np.abs(self.v)

    def to_message(self, seq: int = 0, ts: dt.datetime | None = None) -> GridState:
        """The ``state/grid`` bus message of this estimate."""
        extra = {} if ts is None else {"ts": ts}
        if not self.valid:
            return GridState(valid=False, bus_ids=list(self.bus_ids), measured_at=self.t,
                             seq=seq, observable=self.observable, removed=list(self.removed),
                             detail=self.detail, **extra)
        return GridState(
            valid=True,
            bus_ids=list(self.bus_ids),
            v_pu=[float(x) for x in np.abs(self.v)],
            v_angle_rad=[float(x) for x in np.angle(self.v)],
            p_gcp_kw=float(self.p_gcp_kw),
            q_gcp_kvar=float(self.q_gcp_kvar),
            f_hz=self.f_hz,
            measured_at=self.t,
            residual=float(self.residual),
            dof=int(self.dof),
            observable=self.observable,
            removed=list(self.removed),
            seq=seq,
            **extra,
        )


# --------------------------------------------------------------------------- MPC inputs


@dataclass(frozen=True)
class BessInput:
    """Live state of one battery in the cycle's snapshot (None in the mapping if stale).

    Attributes
    ----------
    soc : float
        State of charge [0..1].
    p_kw, q_kvar : float
        Measured power, charging > 0 [kW], [kvar].
    p_charge_max_kw, p_discharge_max_kw : float or None
        Live limits, both magnitudes >= 0 [kW]; None = the configured rating.
    s_max_kva : float or None
        Live apparent power rating [kVA]; None = the configured ``s_kva``.
    """

    soc: float
    p_kw: float = 0.0
    q_kvar: float = 0.0
    p_charge_max_kw: float | None = None
    p_discharge_max_kw: float | None = None
    s_max_kva: float | None = None


@dataclass(frozen=True)
class PlugInput:
    """Live state of one charging plug and its EV session.

    Attributes
    ----------
    connected : bool
        An EV is plugged in and may charge (status preparing, charging or suspended).
    p_kw : float
        Metered charging power now [kW] (>= 0).
    limit_kw : float or None
        Charging limit in force now [kW] (what the EV is following).
    arrival : datetime or None
        Start of the session (aware UTC); None = unknown (treated as now).
    departure : datetime or None
        Expected departure (aware UTC); None = ``arrival`` (or now) + the MPC's default
        dwell (:attr:`MpcOptions.default_dwell_s`).
    e_ev_kwh : float or None
        EV battery capacity [kWh].
    soc, soc_target : float or None
        EV SoC now and requested at departure [0..1].
    e_need_kwh : float or None
        Energy still wanted by departure [kWh]; used when SoC data are missing (e.g. the
        session reports an energy request minus ``e_delivered_kwh``). If both are None the
        EV is served as much as the plan allows (need = what the plug can deliver by the
        default dwell).
    p_ev_max_kw : float or None
        Largest power the EV accepts [kW]; None = the plug rating.
    """

    connected: bool
    p_kw: float = 0.0
    limit_kw: float | None = None
    arrival: dt.datetime | None = None
    departure: dt.datetime | None = None
    e_ev_kwh: float | None = None
    soc: float | None = None
    soc_target: float | None = None
    e_need_kwh: float | None = None
    p_ev_max_kw: float | None = None

    def energy_needed_kwh(self) -> float | None:
        """Energy to deliver by departure [kWh] (>= 0), or None if the session does not say."""
        if self.e_ev_kwh is not None and self.soc is not None and self.soc_target is not None:
            return max(0.0, (self.soc_target - self.soc) * self.e_ev_kwh)
        if self.e_need_kwh is not None:
            return max(0.0, float(self.e_need_kwh))
        return None


@dataclass(frozen=True)
class PlanView:
    """The part of the dispatch plan the MPC reads.

    Attributes
    ----------
    t0 : datetime
        Start of slot 0 (aware UTC).
    dt_s : float
        Slot length [s] (300).
    p_dp_kw : ndarray, (T,)
        Dispatch plan: mean GCP power per slot, import > 0 [kW].
    p_bess_kw : dict of str to ndarray (T,)
        Expected BESS power per slot [kW] (optional; gives the SoC trajectory to track).
    soc_bess : dict of str to ndarray (T,)
        Expected BESS SoC at the END of each slot [0..1] (optional; preferred over
        ``p_bess_kw`` when given).
    """

    t0: dt.datetime
    dt_s: float
    p_dp_kw: np.ndarray
    p_bess_kw: dict = field(default_factory=dict)
    soc_bess: dict = field(default_factory=dict)

    @classmethod
    def from_message(cls, msg) -> PlanView:
        """From a :class:`evdispatch.messages.PlanMessage`."""
        return cls(t0=msg.t0, dt_s=float(msg.dt_s), p_dp_kw=np.asarray(msg.p_dp_kw, float),
                   p_bess_kw={k: np.asarray(v, float) for k, v in msg.p_bess_kw.items()})

    @property
    def n_slots(self) -> int:
        return int(np.size(self.p_dp_kw))

    @property
    def slots(self) -> SlotGrid:
        """The plan's slots (the one slot arithmetic, :mod:`.slots`)."""
        return SlotGrid.of_plan(self)

    def slot_at(self, t: dt.datetime) -> int:
        """Index of the slot containing ``t`` (may be < 0 or >= T outside the plan)."""
        return self.slots.index(t)

    def slot_start(self, k: int) -> dt.datetime:
        """Start of slot ``k`` (aware UTC)."""
        return self.slots.start(k)


@dataclass(frozen=True)
class ShortTermForecast:
    """Forecast of the uncontrollable net injection per bus (load - PV, load convention).

    Attributes
    ----------
    t : datetime
        Issue time (aware UTC).
    offsets_s : ndarray, (K,)
        Lead times of the samples, increasing, ``offsets_s[0] == 0`` [s].
    p_kw, q_kvar : ndarray, (K, n_bus)
        Uncontrollable net injection per bus (network bus order) [kW], [kvar]; the
        controllable devices (BESS, EVCS) are NOT included.
    method : str
        Name of the method that made it.
    """

    t: dt.datetime
    offsets_s: np.ndarray
    p_kw: np.ndarray
    q_kvar: np.ndarray
    method: str = ""

    def mean_over(self, a_s: float, b_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean p [kW] and q [kvar] per bus over lead times ``[a_s, b_s]`` (linear
        interpolation; the edge values hold outside the samples)."""
        if b_s <= a_s:
            return _interp_rows(self.offsets_s, self.p_kw, a_s), \
                _interp_rows(self.offsets_s, self.q_kvar, a_s)
        grid = np.linspace(a_s, b_s, 7)
        return (_interp_rows(self.offsets_s, self.p_kw, grid).mean(axis=0),
                _interp_rows(self.offsets_s, self.q_kvar, grid).mean(axis=0))


def _interp_rows(x: np.ndarray, y: np.ndarray, at):
    at = np.atleast_1d(np.asarray(at, float))
    out = np.stack([np.interp(at, x, y[:, j]) for j in range(y.shape[1])], axis=-1)
    return out[0] if out.shape[0] == 1 and np.ndim(at) == 1 and at.size == 1 else out


@dataclass(frozen=True)
class MpcInputs:
    """Everything one MPC step needs, frozen from the cycle's snapshot.

    Attributes
    ----------
    t : datetime
        Now (aware UTC): the start of the step the set-points will apply to.
    plan : PlanView
    e_slot_kwh : float
        GCP energy already imported since the start of the current plan slot [kWh].
    bess : dict of str to BessInput or None
        Per BESS id of the config; None = stale (excluded, held at 0 in the prediction).
    plugs : dict of str to PlugInput or None
        Per plug key ``"<station>/<plug>"`` (:func:`plug_key`); None = stale station.
    grid : GridEstimate or None
        Latest valid state estimate (the LOPF is linearized there); None = not available.
    forecast : ShortTermForecast or None
        Uncontrollable injections over the horizon; None = persistence of the estimate.
    """

    t: dt.datetime
    plan: PlanView
    e_slot_kwh: float
    bess: dict
    plugs: dict
    grid: GridEstimate | None = None
    forecast: ShortTermForecast | None = None


# --------------------------------------------------------------------------- MPC outputs


@dataclass(frozen=True)
class MpcStats:
    """Solver statistics of one MPC step (published on ``mpc/solve``).

    Attributes
    ----------
    solver : str
    status : str
        The solver's own status string.
    solve_ms : float
        Wall time of the whole step: linearization, update and solve [ms].
    solver_ms : float or None
        The solver's own run time [ms].
    iterations : int or None
    objective : float or None
    n_var, n_con : int
    warm : bool
        Warm-started from the previous step's solution.
    softened : tuple of str
        Soft constraints that were active (violated) in the solution, in the softening
        order ``tracking``, ``bess_terminal``, ``ev_service``; grid limits are never soft.
    """

    solver: str
    status: str
    solve_ms: float
    iterations: int | None = None
    solver_ms: float | None = None
    objective: float | None = None
    n_var: int = 0
    n_con: int = 0
    warm: bool = False
    softened: tuple[str, ...] = ()


@dataclass(frozen=True)
class MpcDecision:
    """Set-points proposed by one MPC step (the safety envelope still applies).

    Attributes
    ----------
    status : {"ok", "failed", "timeout", "no_plan", "no_state"}
        ``ok``: use the set-points; anything else: take the fallback (the set-points are
        then empty).
    t : datetime
        The step's time (aware UTC).
    bess : dict of str to (float, float)
        Per BESS id ``(p_kw, q_kvar)``, charging > 0 [kW], [kvar].
    limits_kw : dict of str to dict of str to float
        Per station id, per plug id, the charging limit [kW] (>= 0), ready for
        :class:`evdispatch.messages.EvcsSetpoint`.
    stats : MpcStats
    detail : str
        Why it failed, or a short summary.
    p_gcp_kw : ndarray
        Predicted mean GCP power per MPC step [kW] (diagnostics).
    step_s : ndarray
        Length of each MPC step [s] (diagnostics).
    e_slot_pred_kwh : float or None
        Predicted energy of the current slot at its end [kWh].
    e_slot_plan_kwh : float or None
        The plan's energy of the current slot [kWh].
    e_ev_pred_kwh : dict of str to float
        Per plug key, energy the EV is planned to receive over the horizon [kWh].
    """

    status: str
    t: dt.datetime
    bess: dict = field(default_factory=dict)
    limits_kw: dict = field(default_factory=dict)
    stats: MpcStats = field(default_factory=lambda: MpcStats("osqp", "not run", 0.0))
    detail: str = ""
    p_gcp_kw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    e_slot_pred_kwh: float | None = None
    e_slot_plan_kwh: float | None = None
    e_ev_pred_kwh: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_message(self, seq: int = 0, fallback: bool | None = None,
                   ts: dt.datetime | None = None) -> SolverStats:
        """The ``mpc/solve`` bus message (``fallback`` defaults to ``not ok``)."""
        s = self.stats
        extra = {} if ts is None else {"ts": ts}
        detail = self.detail
        if s.softened:
            detail = (detail + "; " if detail else "") + "softened: " + ",".join(s.softened)
        return SolverStats(
            component="mpc", solver=s.solver, status=f"{self.status}:{s.status}",
            solve_s=max(0.0, s.solve_ms / 1000.0), iterations=s.iterations,
            objective=s.objective if s.objective is None or np.isfinite(s.objective) else None,
            n_var=s.n_var, n_con=s.n_con,
            fallback=(not self.ok) if fallback is None else fallback, detail=detail,
            seq=seq, **extra,
        )
