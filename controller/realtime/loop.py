"""The real-time cycle: snapshot, solve, safety envelope, publish (every ``realtime.period_s``).

One cycle at time ``t``:

1. **Snapshot.** :class:`MeasurementCache` keeps the newest bus measurement of every device
   with the time it arrived (controller clock: the hosts of remote drivers need not share
   the controller's clock). :meth:`MeasurementCache.snapshot` freezes the fresh ones into a
   :class:`Snapshot`; a device whose newest data is invalid or older than
   ``realtime.stale_after_s`` is *excluded* (with its reason) and comes back by itself once
   it is fresh again. The GCP power comes from the PMU at the slack bus (voltage and current
   phasor), and the energy that has flowed in the current plan slot is integrated from
   every GCP sample (:class:`GcpMeter`).
2. **Solve.** The controller (the MPC) gets the cycle's :class:`CycleInputs` and returns a
   :class:`Decision`; it runs in a worker thread with a deadline. A solve that raises, is
   late, or returns a status other than ``ok`` is replaced by the fallback.
3. **Fallback** (:class:`FallbackController`): each BESS follows the residual tracking
   error of the slot proportionally within its limits; EV chargers get no new limits, so
   they keep their last valid ones until they lapse. Without a plan for the day the
   reference is the mean GCP power of the last completed slot (BESS-only hold).
4. **Envelope** (:class:`~evdispatch.controller.realtime.envelope.SafetyEnvelope`): the
   set-points are clamped to the live limits and published on ``cmd/<device>`` with a
   validity of ``2 * period_s``.
5. **Record.** Solver statistics on ``mpc/solve``; every decision that departs from the
   controller's (fallback, clamp, excluded device) is an :class:`Event` with its reason.

Sign convention: load convention; the GCP power is positive on import.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import datetime as dt
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from evdispatch.bus import keys
from evdispatch.controller.realtime.envelope import SafetyEnvelope
from evdispatch.messages import (
    BessMeasurement,
    EvcsMeasurement,
    Health,
    PlanMessage,
    PmuMeasurement,
    SolverStats,
)

log = logging.getLogger(__name__)

_SQRT3 = math.sqrt(3.0)


# --------------------------------------------------------------------------- snapshot


@dataclass(frozen=True)
class Snapshot:
    """The frozen inputs of one cycle (only fresh, valid measurements).

    Attributes
    ----------
    t : datetime
        Controller time of the cycle (aware UTC).
    bess, evcs, pmu : dict of str to measurement
        Fresh measurements by device id.
    excluded : dict of str to str
        Every configured device left out, with the reason.
    p_gcp_kw, q_gcp_kvar : float or None
        GCP power from the slack-bus PMU (import > 0) [kW], [kvar].
    """

    t: dt.datetime
    bess: dict[str, BessMeasurement]
    evcs: dict[str, EvcsMeasurement]
    pmu: dict[str, PmuMeasurement]
    excluded: dict[str, str]
    p_gcp_kw: float | None = None
    q_gcp_kvar: float | None = None


def gcp_power_kw(meas: PmuMeasurement) -> tuple[float, float] | None:
    """GCP power from the slack PMU's first voltage and current phasors [kW], [kvar].

    ``S = 3 V_ln conj(I)`` with ``V`` phase-to-neutral [V] and ``I`` the phase current drawn
    from the upstream grid [A] (so import > 0). None without both phasors.
    """
    if not meas.valid or len(meas.phasors) < 2:
        return None
    v, i = meas.phasors[0], meas.phasors[1]
    ang = v.angle_rad - i.angle_rad
    s_va = 3.0 * v.mag * i.mag
    return s_va * math.cos(ang) / 1e3, s_va * math.sin(ang) / 1e3


class GcpMeter:
    """Energy at the GCP per plan slot, integrated from every GCP sample (hold-last).

    Thread-safe: :meth:`add` runs on the bus thread, the cycle reads.

    Parameters
    ----------
    dt_s : float
        Slot length [s].
    max_gap_s : float
        A gap between samples longer than this is not integrated (no data, no energy).
    """

    def __init__(self, dt_s: float = 300.0, max_gap_s: float = 5.0):
        self.dt_s = float(dt_s)
        self.max_gap_s = float(max_gap_s)
        self._lock = threading.Lock()
        self._last: tuple[float, float] | None = None  # (epoch s, p_kw)
        self._e_kwh: dict[int, float] = {}
        self._covered_s: dict[int, float] = {}

    def slot_of(self, t: dt.datetime) -> int:
        """Index of the slot holding ``t`` (slots of ``dt_s`` since the epoch)."""
        return int(t.timestamp() // self.dt_s)

    def add(self, t: dt.datetime, p_kw: float) -> None:
        """A GCP power sample at ``t`` [kW]; integrates from the previous sample."""
        ts = t.timestamp()
        with self._lock:
            if self._last is not None:
                t0, p0 = self._last
                if 0.0 < ts - t0 <= self.max_gap_s:
                    self._integrate(t0, ts, p0)
                if ts <= t0:
                    return
            self._last = (ts, float(p_kw))
            # Keep the tables small: one day of slots.
            if len(self._e_kwh) > 400:
                for k in sorted(self._e_kwh)[:-300]:
                    self._e_kwh.pop(k, None)
                    self._covered_s.pop(k, None)

    def _integrate(self, t0: float, t1: float, p_kw: float) -> None:
        while t0 < t1:
            k = int(t0 // self.dt_s)
            end = min(t1, (k + 1) * self.dt_s)
            self._e_kwh[k] = self._e_kwh.get(k, 0.0) + p_kw * (end - t0) / 3600.0
            self._covered_s[k] = self._covered_s.get(k, 0.0) + (end - t0)
            t0 = end

    def energy_kwh(self, slot: int) -> tuple[float, float]:
        """Measured energy [kWh] and the seconds covered by samples [s] in ``slot``."""
        with self._lock:
            return self._e_kwh.get(slot, 0.0), self._covered_s.get(slot, 0.0)


class MeasurementCache:
    """Newest measurement per device and the GCP meter, fed from bus callbacks.

    Parameters
    ----------
    cfg : SiteConfig
    now : callable
        Controller clock (aware UTC): receipt times and ages use it.
    dt_s : float
        Plan slot length for the GCP meter [s].
    on_measurement : callable, optional
        Called with every accepted measurement (the store's 1-s log).
    """

    def __init__(self, cfg, now: Callable[[], dt.datetime], dt_s: float = 300.0,
                 on_measurement: Callable[[Any], None] | None = None):
        self.cfg = cfg
        self.now = now
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[Any, dt.datetime]] = {}
        #: Each configured device and the measurement type its family publishes.
        self._types = {d.id: d.measurement_type for d in cfg.devices}
        gcp = cfg.gcp_pmu
        self.gcp_pmu = None if gcp is None else gcp.id
        self.meter = GcpMeter(dt_s, max_gap_s=max(5.0, cfg.realtime.stale_after_s))
        self.on_measurement = on_measurement
        self._gcp_last: tuple[float, float] | None = None

    def put(self, key: str, msg: Any) -> None:
        """Bus callback: keep ``msg`` if it is the newest of its device."""
        dev = getattr(msg, "device", None)
        if not isinstance(msg, self._types.get(dev, ())):
            return  # not a configured device, or not the measurement its family sends
        received = self.now()
        with self._lock:
            old = self._latest.get(dev)
            if old is not None and msg.ts < old[0].ts:
                return  # reordered: an older message after a newer one
            self._latest[dev] = (msg, received)
        if dev == self.gcp_pmu and isinstance(msg, PmuMeasurement):
            pq = gcp_power_kw(msg)
            if pq is not None:
                self._gcp_last = pq
                self.meter.add(msg.measured_at or msg.ts, pq[0])
        if self.on_measurement is not None:
            self.on_measurement(msg)

    def latest_ts(self) -> dict[str, dt.datetime]:
        """The ``ts`` of each device's newest measurement (a lock-step run waits on it)."""
        with self._lock:
            return {dev: item[0].ts for dev, item in self._latest.items()}

    def snapshot(self, stale_after_s: float) -> Snapshot:
        """Freeze the fresh, valid measurements of every configured device."""
        now = self.now()
        with self._lock:
            latest = dict(self._latest)
        bess, evcs, pmu, excluded = {}, {}, {}, {}
        section = {BessMeasurement: bess, EvcsMeasurement: evcs, PmuMeasurement: pmu}
        for dev in self._types:
            item = latest.get(dev)
            if item is None:
                excluded[dev] = "no measurement yet"
                continue
            msg, received = item
            age_s = (now - received).total_seconds()
            if age_s > stale_after_s:
                excluded[dev] = f"stale ({age_s:.1f} s > {stale_after_s:g} s)"
                continue
            if not msg.valid:
                excluded[dev] = "invalid measurement (device unreachable or read failed)"
                continue
            section[type(msg)][dev] = msg
        p = q = None
        if self.gcp_pmu in pmu:
            pq = gcp_power_kw(pmu[self.gcp_pmu])
            if pq is not None:
                p, q = pq
        return Snapshot(now, bess, evcs, pmu, excluded, p, q)


# --------------------------------------------------------------------------- plan tracking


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
    """

    snapshot: Snapshot
    plan: PlanMessage | None
    slot: int | None
    p_ref_kw: float | None
    e_slot_kwh: float
    t_left_s: float
    period_s: float
    last_bess_kw: dict[str, float] = field(default_factory=dict)


def plan_slot(plan: PlanMessage, t: dt.datetime) -> int | None:
    """Index of the slot of ``plan`` holding ``t``, or None outside the plan."""
    k = int((t - plan.t0).total_seconds() // plan.dt_s)
    return k if 0 <= k < len(plan.p_dp_kw) else None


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
    stats : dict
        Solver statistics (``solver``, ``iterations``, ``objective``, ``n_var``, ``n_con``).
    """

    bess_kw: dict[str, tuple[float, float]] = field(default_factory=dict)
    evcs_kw: dict[str, dict[str, float]] = field(default_factory=dict)
    status: str = "ok"
    stats: dict = field(default_factory=dict)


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
                            status="ok", stats={"solver": self.name, "detail": "hold"})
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
        return Decision(out, status="ok",
                        stats={"solver": self.name, "objective": err_kw,
                               "detail": f"residual {err_kw:+.2f} kW"})


# --------------------------------------------------------------------------- the cycle


@dataclass(frozen=True)
class Event:
    """A decision departing from the controller's, with its reason."""

    ts: dt.datetime
    kind: str  # "fallback", "clamp", "excluded", "reinstated", "plan", ...
    component: str
    reason: str


@dataclass
class CycleResult:
    """What one cycle did (for the store, the daemon's status line and tests)."""

    t: dt.datetime
    snapshot: Snapshot
    inputs: CycleInputs
    controller: str
    fallback_reason: str | None
    decision: Decision
    setpoints: list
    events: list[Event]
    solve_s: float
    #: wall time of the whole cycle, snapshot to set-points published [s]
    cycle_s: float = 0.0


class Cycle:
    """One control cycle's logic, run by the daemon every ``period_s``.

    Parameters
    ----------
    cfg : SiteConfig
    bus : Bus
        For ``cmd/``, ``mpc/solve`` and ``health/controller``.
    cache : MeasurementCache
    now : callable
        Controller clock (aware UTC).
    controller : Controller, optional
        The optimizer (None: every cycle takes the fallback, and says so).
    solve_timeout_s : float or None
        Deadline of a solve [s, wall clock]; None waits (lock-step runs).
    record : callable, optional
        ``record(result)`` after each cycle (the store).
    """

    def __init__(self, cfg, bus, cache: MeasurementCache, now: Callable[[], dt.datetime],
                 controller: Controller | None = None, solve_timeout_s: float | None = 10.0,
                 record: Callable[[CycleResult], None] | None = None):
        self.cfg = cfg
        self.bus = bus
        self.cache = cache
        self.now = now
        self.controller = controller
        self.solve_timeout_s = solve_timeout_s
        self.record = record
        self.plan: PlanMessage | None = None
        self.fallback = FallbackController(cfg, gain=cfg.realtime.fallback_gain)
        self.envelope = SafetyEnvelope(cfg, bus.publish, now, 2.0 * cfg.realtime.period_s,
                                       bus.prefix)
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mpc-solve")
        self._busy: concurrent.futures.Future | None = None
        self._excluded: dict[str, str] = {}
        self._seq = 0
        self.counters = {"cycles": 0, "fallbacks": 0, "clamps": 0}
        self.last: CycleResult | None = None
        self._last_reason: str | None = None

    def reconfigure(self, cfg) -> None:
        """Take a reloaded configuration (period, staleness, gain, validity)."""
        self.cfg = cfg
        self.fallback = FallbackController(cfg, gain=cfg.realtime.fallback_gain)
        self.envelope.cfg = cfg
        self.envelope.validity_s = 2.0 * cfg.realtime.period_s

    def close(self) -> None:
        """Stop the solver thread (a running solve finishes in the background)."""
        self._pool.shutdown(wait=False, cancel_futures=True)

    # -- inputs ------------------------------------------------------------------------------

    def inputs(self, snap: Snapshot) -> CycleInputs:
        rt = self.cfg.realtime
        dt_s = float(self.cfg.dayahead.dt_s)
        last_bess = {d: sp.p_kw for d, sp in self.envelope.last.items() if hasattr(sp, "p_kw")}
        plan = self.plan
        slot = plan_slot(plan, snap.t) if plan is not None else None
        if slot is not None:
            start = plan.t0 + dt.timedelta(seconds=slot * plan.dt_s)
            p_ref = float(plan.p_dp_kw[slot])
            dt_s = plan.dt_s
        else:
            start = dt.datetime.fromtimestamp(self.cache.meter.slot_of(snap.t) * dt_s, dt.UTC)
            # No plan: hold the mean GCP power of the last completed slot (BESS-only).
            e_prev, cov = self.cache.meter.energy_kwh(self.cache.meter.slot_of(snap.t) - 1)
            p_ref = e_prev * 3600.0 / cov if cov > 0.5 * dt_s else snap.p_gcp_kw
        t_left = max(0.0, (start + dt.timedelta(seconds=dt_s) - snap.t).total_seconds())
        e_slot, _ = self.cache.meter.energy_kwh(self.cache.meter.slot_of(snap.t))
        return CycleInputs(snap, plan, slot, p_ref, e_slot, t_left, rt.period_s, last_bess)

    # -- the cycle ---------------------------------------------------------------------------

    async def run_once(self) -> CycleResult:
        """Snapshot, solve (or fall back), clamp, publish, record."""
        return await self._run(None)

    async def run_fallback(self, reason: str) -> CycleResult:
        """The cycle with the fallback in the controller's place (after a cycle raised)."""
        return await self._run(reason)

    async def _run(self, forced_reason: str | None) -> CycleResult:
        wall0 = time.perf_counter()
        snap = self.cache.snapshot(self.cfg.realtime.stale_after_s)
        inputs = self.inputs(snap)
        events: list[Event] = []
        for dev, why in snap.excluded.items():
            if self._excluded.get(dev) is None:
                events.append(Event(snap.t, "excluded", dev, why))
        for dev in self._excluded:
            if dev not in snap.excluded:
                events.append(Event(snap.t, "reinstated", dev, "fresh data again"))
        self._excluded = dict(snap.excluded)

        if forced_reason is None:
            decision, reason, solve_s = await self._solve(inputs)
        else:
            decision, reason, solve_s = Decision(), forced_reason, 0.0
        name = self.controller.name if self.controller is not None else "none"
        if reason is not None:
            self.counters["fallbacks"] += 1
            events.append(Event(snap.t, "fallback", name, reason))
            decision = self.fallback.solve(inputs)
            name = self.fallback.name
        sent = self.envelope.send(decision.bess_kw, decision.evcs_kw, snap)
        for c in sent.clamps:
            self.counters["clamps"] += 1
            events.append(Event(snap.t, "clamp", c.device,
                                f"{c.reason}: {c.proposed:.3f} -> {c.applied:.3f}"))
        self.counters["cycles"] += 1
        self._publish_stats(snap.t, name, decision, solve_s, reason)
        for ev in events:
            # The log says when the fallback starts or its reason changes (the store has all).
            if ev.kind == "fallback" and ev.reason != self._last_reason:
                log.warning("%s %s: %s", ev.kind, ev.component, ev.reason)
            elif ev.kind != "fallback":
                log.info("%s %s: %s", ev.kind, ev.component, ev.reason)
        if reason is None and self._last_reason is not None:
            log.warning("MPC back in control")
        self._last_reason = reason
        result = CycleResult(snap.t, snap, inputs, name, reason, decision, sent.setpoints,
                             events, solve_s, time.perf_counter() - wall0)
        self.last = result
        if self.record is not None:
            self.record(result)
        return result

    async def _solve(self, inputs: CycleInputs) -> tuple[Decision, str | None, float]:
        """The controller's decision, or the reason to fall back."""
        if self.plan is None:
            return Decision(), "no dispatch plan for today: BESS-only hold of the GCP", 0.0
        if inputs.slot is None:
            return Decision(), "outside the plan's slots", 0.0
        if self.controller is None:
            return Decision(), "no MPC configured", 0.0
        if inputs.snapshot.p_gcp_kw is None:
            return Decision(), "no fresh GCP measurement", 0.0
        if self._busy is not None and not self._busy.done():
            return Decision(), "solver still busy with an earlier cycle", 0.0
        t0 = time.perf_counter()
        fut = self._pool.submit(self.controller.solve, inputs)
        self._busy = fut
        try:
            decision = await asyncio.wait_for(asyncio.wrap_future(fut), self.solve_timeout_s)
        except TimeoutError:
            return (Decision(), f"solve late (> {self.solve_timeout_s:g} s)",
                    time.perf_counter() - t0)
        except Exception as exc:  # the solver's failure, whatever it is, takes the fallback
            return (Decision(), f"solve failed: {type(exc).__name__}: {exc}",
                    time.perf_counter() - t0)
        solve_s = float(decision.stats.get("solve_s", time.perf_counter() - t0))
        if decision.status != "ok":
            return decision, f"solver status {decision.status}", solve_s
        return decision, None, solve_s

    def _publish_stats(self, t, name: str, decision: Decision, solve_s: float,
                       reason: str | None) -> None:
        st = decision.stats
        self._seq += 1
        msg = SolverStats(
            component="mpc", solver=str(st.get("solver", name)),
            status="fallback" if reason else decision.status, solve_s=max(0.0, solve_s),
            iterations=st.get("iterations"), objective=_num(st.get("objective")),
            n_var=st.get("n_var"), n_con=st.get("n_con"), fallback=reason is not None,
            detail=reason or str(st.get("detail", "")), ts=t, seq=self._seq)
        self.bus.publish(keys.mpc_solve(self.bus.prefix), msg)
        self.bus.publish(keys.health(self.bus.prefix, "controller"), Health(
            component="controller", status="degraded" if reason else "ok",
            detail=reason or "", counters=dict(self.counters), ts=t, seq=self._seq))
        self.last_stats = msg


def _num(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# --------------------------------------------------------------------------- the MPC adapter


_CONNECTED = ("preparing", "charging", "suspended")


class MpcController:
    """The cycle's :class:`Controller` around :class:`~evdispatch.controller.realtime.mpc.Mpc`.

    Builds :class:`~evdispatch.controller.realtime.types.MpcInputs` from the cycle's
    snapshot (stale devices as None), the grid estimate of the PMUs when the estimator can
    make one, and turns the :class:`MpcDecision` into a :class:`Decision`.

    Parameters
    ----------
    cfg : SiteConfig
    mpc : Mpc, optional
        Built from ``cfg`` when not given.
    estimator : GridEstimator or None, optional
        Built from ``cfg`` when not given; an estimate that fails leaves ``grid`` None.
    publish_state : callable, optional
        ``publish_state(GridState)`` for every estimate (``state/grid``).
    """

    name = "mpc"

    def __init__(self, cfg, mpc=None, estimator: Any = "default", publish_state=None):
        from evdispatch.controller.realtime.mpc import Mpc
        from evdispatch.controller.realtime.shortterm import ShortTermForecaster
        from evdispatch.physics.network import build_network

        self.cfg = cfg
        self.net = build_network(cfg)
        self.mpc = mpc if mpc is not None else Mpc(cfg, net=self.net)
        if estimator == "default":
            from evdispatch.controller.realtime.estimator import GridEstimator

            estimator = GridEstimator(cfg, net=self.net)
        self.estimator = estimator
        self.forecaster = ShortTermForecaster(None, horizon_s=cfg.realtime.horizon_s)
        self.publish_state = publish_state
        self._bus_of_pmu = {d.id: d.bus for d in cfg.devices_of("pmu")}
        self._seq = 0

    def _grid(self, snap: Snapshot):
        """State estimate and short-term forecast of the snapshot (None, None if none)."""
        from evdispatch.controller.realtime.estimator import pseudo_injections
        from evdispatch.controller.realtime.shortterm import uncontrollable_now

        if self.estimator is None or not snap.pmu:
            return None, None
        device_kw = {d: (m.p_kw or 0.0, m.q_kvar or 0.0) for d, m in snap.bess.items()}
        for d, m in snap.evcs.items():
            device_kw[d] = (sum(max(0.0, p.p_kw or 0.0) for p in m.plugs), 0.0)
        pmu = {self._bus_of_pmu[d]: m for d, m in snap.pmu.items() if d in self._bus_of_pmu}
        try:
            pseudo = pseudo_injections(self.cfg, self.net, device_kw, pmu_buses=pmu)
            est = self.estimator.estimate(pmu, pseudo, t=snap.t)
        except Exception as exc:  # no estimate: the MPC linearizes without it
            log.warning("state estimate failed: %s: %s", type(exc).__name__, exc)
            return None, None
        self._seq += 1
        if self.publish_state is not None:
            self.publish_state(est.to_message(seq=self._seq, ts=snap.t))
        if not est.valid:
            return None, None
        fresh = {d: v for d, v in device_kw.items() if d in self.net.resource_bus}
        return est, self.forecaster.forecast(snap.t, *uncontrollable_now(est, self.net, fresh))

    def mpc_inputs(self, inputs: CycleInputs):
        """The :class:`MpcInputs` of one cycle."""
        from evdispatch.controller.realtime.types import (
            BessInput,
            MpcInputs,
            PlanView,
            PlugInput,
            plug_key,
        )

        snap = inputs.snapshot
        bess = {}
        for b in self.cfg.resources.bess:
            m = snap.bess.get(b.id)
            bess[b.id] = None if m is None or m.soc is None else BessInput(
                soc=m.soc, p_kw=m.p_kw or 0.0, q_kvar=m.q_kvar or 0.0,
                p_charge_max_kw=m.p_charge_max_kw, p_discharge_max_kw=m.p_discharge_max_kw,
                s_max_kva=m.s_max_kva)
        plugs = {}
        for st in self.cfg.resources.evcs:
            m = snap.evcs.get(st.id)
            states = {} if m is None else {p.plug: p for p in m.plugs}
            for p in st.plugs:
                key = plug_key(st.id, p.id)
                s = states.get(p.id)
                if m is None:
                    plugs[key] = None
                elif s is None:
                    plugs[key] = PlugInput(connected=False)
                else:
                    plugs[key] = PlugInput(
                        connected=s.status in _CONNECTED, p_kw=max(0.0, s.p_kw or 0.0),
                        limit_kw=s.limit_kw, departure=s.departure, e_ev_kwh=s.e_ev_kwh,
                        soc=s.soc, soc_target=s.soc_target, p_ev_max_kw=s.p_ev_max_kw)
        grid, forecast = self._grid(snap)
        return MpcInputs(t=snap.t, plan=PlanView.from_message(inputs.plan),
                         e_slot_kwh=inputs.e_slot_kwh, bess=bess, plugs=plugs, grid=grid,
                         forecast=forecast)

    def solve(self, inputs: CycleInputs) -> Decision:
        dec = self.mpc.step(self.mpc_inputs(inputs))
        s = dec.stats
        stats = {"solver": s.solver, "iterations": s.iterations, "objective": s.objective,
                 "n_var": s.n_var, "n_con": s.n_con, "solve_s": s.solve_ms / 1000.0,
                 "detail": dec.detail + (f"; softened: {','.join(s.softened)}"
                                         if s.softened else "")}
        if not dec.ok:
            return Decision(status=f"{dec.status}:{s.status} {dec.detail}".strip(),
                            stats=stats)
        bess = {b: (float(p), float(q)) for b, (p, q) in dec.bess.items()}
        evcs = {st: {p: float(v) for p, v in lim.items()} for st, lim in dec.limits_kw.items()}
        return Decision(bess, evcs, "ok", stats)


def mpc_controller(cfg, bus=None) -> MpcController:
    """Factory of the daemon's controller: the MPC with the state estimator, publishing each
    estimate on ``state/grid`` when a bus is given."""
    publish = None
    if bus is not None:
        key = keys.grid_state(bus.prefix)

        def publish(msg):
            bus.publish(key, msg)

    return MpcController(cfg, publish_state=publish)
