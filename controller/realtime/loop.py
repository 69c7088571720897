"""The real-time cycle (every ``realtime.period_s``), stage by stage.

One cycle at time ``t``, each stage a method of :class:`Cycle` with typed inputs and outputs:

1. **snapshot** (:mod:`~evdispatch.controller.realtime.snapshot`): the fresh, valid
   measurement of every device; stale or invalid devices are excluded with their reason.
2. **estimate** and 3. **forecast** (:mod:`~evdispatch.controller.realtime.observer`): the
   grid state from the PMUs and meters, published on ``state/grid`` every cycle, plan or no
   plan; from it the uncontrollable injections over the horizon.
4. **inputs** (:class:`~evdispatch.controller.realtime.control.CycleInputs`): the plan's
   slot and reference, the energy already measured in the slot, the last set-points.
5. **solve or fallback**: the controller (the MPC, :mod:`~.mpc_adapter`) in a worker thread
   with a deadline; a solve that raises, is late or fails, and a cycle without a plan, takes
   the :class:`~evdispatch.controller.realtime.control.FallbackController` instead.
6. **envelope** (:class:`~evdispatch.controller.realtime.envelope.SafetyEnvelope`): the
   set-points clamped to the live limits and published on ``cmd/<device>`` with a validity
   of ``2 * period_s``.
7. **publish and record**: the solver statistics on ``mpc/solve`` and the controller's
   health; every decision that departs from the controller's (fallback, clamp, excluded
   device) is an :class:`Event`; the whole :class:`CycleResult` goes to ``record`` (the
   daemon's store).

Sign convention: load convention; the GCP power is positive on import.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import datetime as dt
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from evdispatch.bus import keys
from evdispatch.controller.realtime.control import (
    Controller,
    CycleInputs,
    Decision,
    FallbackController,
)
from evdispatch.controller.realtime.envelope import SafetyEnvelope, Sent
from evdispatch.controller.realtime.slots import SlotGrid
from evdispatch.controller.realtime.snapshot import MeasurementCache, Snapshot
from evdispatch.messages import GridState, Health, PlanMessage, SolverStats

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Event:
    """A decision departing from the controller's, with its reason."""

    ts: dt.datetime
    kind: str  # "fallback", "clamp", "excluded", "reinstated", "plan", ...
    component: str
    reason: str


@dataclass(frozen=True)
class Outcome:
    """The solve-or-fallback stage's result.

    Attributes
    ----------
    decision : Decision
        What goes to the envelope (the fallback's when ``reason`` is set).
    controller : str
        Who decided (``mpc``, ``fallback``).
    reason : str or None
        Why the controller's decision was not used (None: it was).
    solve_s : float
        Wall time of the controller's solve [s] (0 when it did not run).
    """

    decision: Decision
    controller: str
    reason: str | None
    solve_s: float


@dataclass
class CycleResult:
    """What one cycle did: everything the daemon records and publishes.

    ``stats`` is the ``mpc/solve`` message as published (the store keeps it), ``state`` the
    ``state/grid`` message (None when no estimate was attempted).
    """

    t: dt.datetime
    snapshot: Snapshot
    inputs: CycleInputs
    controller: str
    fallback_reason: str | None
    decision: Decision
    setpoints: list
    events: list[Event]
    solve_s: float
    stats: SolverStats
    state: GridState | None = None
    #: wall time of the whole cycle, snapshot to set-points published [s]
    cycle_s: float = 0.0
    counters: dict = field(default_factory=dict)


def default_observer(cfg):
    """The site's estimate and forecast stages, or None on an install without the
    numerical stack (the cycle then runs without estimates)."""
    try:
        from evdispatch.controller.realtime.observer import Observer
    except ImportError as exc:  # a base or [edge] install
        log.warning("no state estimation: %s", exc)
        return None
    return Observer(cfg)


class Cycle:
    """One control cycle's logic, run by the daemon every ``period_s``.

    Parameters
    ----------
    cfg : SiteConfig
    bus : Bus
        For ``cmd/``, ``mpc/solve``, ``state/grid`` and ``health/controller``.
    cache : MeasurementCache
    now : callable
        Controller clock (aware UTC).
    controller : Controller, optional
        The optimizer (None: every cycle takes the fallback, and says so).
    observer : Observer, optional
        The estimate and forecast stages (None: no estimate, no forecast).
    solve_timeout_s : float or None
        Deadline of a solve [s, wall clock]; None waits (lock-step runs).
    record : callable, optional
        ``record(result)`` after each cycle (the store).
    """

    def __init__(self, cfg, bus, cache: MeasurementCache, now: Callable[[], dt.datetime],
                 controller: Controller | None = None, *, observer=None,
                 solve_timeout_s: float | None = 10.0,
                 record: Callable[[CycleResult], None] | None = None):
        self.cfg = cfg
        self.bus = bus
        self.cache = cache
        self.now = now
        self.controller = controller
        self.observer = observer
        self.solve_timeout_s = solve_timeout_s
        self.record = record
        #: ``adjust(inputs, decision) -> decision`` between the decision and the envelope
        #: (the operator's overrides), so that every set-point passes the envelope once
        self.adjust: Callable[[CycleInputs, Decision], Decision] | None = None
        self.plan: PlanMessage | None = None
        self.fallback = FallbackController(cfg, gain=cfg.realtime.fallback_gain)
        self.envelope = SafetyEnvelope(cfg, bus.publish, now, 2.0 * cfg.realtime.period_s,
                                       bus.prefix)
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mpc-solve")
        self._observe_pool = concurrent.futures.ThreadPoolExecutor(
            1, thread_name_prefix="estimate")
        self._busy: concurrent.futures.Future | None = None
        self._excluded: dict[str, str] = {}
        self._seq = 0
        self.counters = {"cycles": 0, "fallbacks": 0, "clamps": 0}
        self.last: CycleResult | None = None
        self._last_reason: str | None = None

    def reconfigure(self, cfg) -> None:
        """Take a reloaded configuration (period, staleness, gain, validity, forecast)."""
        self.cfg = cfg
        self.fallback = FallbackController(cfg, gain=cfg.realtime.fallback_gain)
        self.envelope.cfg = cfg
        self.envelope.validity_s = 2.0 * cfg.realtime.period_s
        if self.observer is not None:
            self.observer.cfg = cfg
            self.observer.use_plan(None)  # the forecast setting may have changed
            self.observer.use_plan(self.plan)

    def close(self) -> None:
        """Stop the worker threads (a running solve finishes in the background) and the
        controller's own workers, if it has any."""
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._observe_pool.shutdown(wait=False, cancel_futures=True)
        close = getattr(self.controller, "close", None)
        if close is not None:
            close()

    # -- stages ------------------------------------------------------------------------------

    def snapshot(self) -> tuple[Snapshot, list[Event]]:
        """Stage 1: the snapshot, and an event for each device excluded or back."""
        snap = self.cache.snapshot(self.cfg.realtime.stale_after_s)
        events = [Event(snap.t, "excluded", dev, why) for dev, why in snap.excluded.items()
                  if self._excluded.get(dev) is None]
        events += [Event(snap.t, "reinstated", dev, "fresh data again")
                   for dev in self._excluded if dev not in snap.excluded]
        self._excluded = dict(snap.excluded)
        return snap, events

    async def observe(self, snap: Snapshot):
        """Stages 2 and 3: the estimate and the forecast (in a worker thread: the loop
        keeps serving the bus), or None without an observer."""
        if self.observer is None:
            return None
        return await asyncio.wrap_future(
            self._observe_pool.submit(self.observer.observe, snap, self.plan))

    def inputs(self, snap: Snapshot, observation=None) -> CycleInputs:
        """Stage 4: the plan's slot and reference, the slot's energy so far."""
        rt = self.cfg.realtime
        meter = self.cache.meter
        last_bess = {d: sp.p_kw for d, sp in self.envelope.last.items() if hasattr(sp, "p_kw")}
        plan = self.plan
        grid = SlotGrid.of_plan(plan) if plan is not None else meter.grid
        slot = grid.slot(snap.t) if plan is not None else None
        if slot is not None:
            p_ref = float(plan.p_dp_kw[slot])
        else:
            # No plan: hold the mean GCP power of the last completed slot (BESS-only).
            e_prev, cov = meter.energy_kwh(meter.grid.index(snap.t) - 1)
            p_ref = e_prev * 3600.0 / cov if cov > 0.5 * meter.dt_s else snap.p_gcp_kw
        e_slot, _ = meter.energy_at(snap.t)
        return CycleInputs(snap, plan, slot, p_ref, e_slot, grid.seconds_left(snap.t),
                           rt.period_s, last_bess,
                           grid=None if observation is None else observation.grid,
                           forecast=None if observation is None else observation.forecast)

    async def decide(self, inputs: CycleInputs, forced_reason: str | None = None) -> Outcome:
        """Stage 5: the controller's decision, or the fallback's with the reason."""
        if forced_reason is None:
            decision, reason, solve_s = await self._solve(inputs)
        else:
            decision, reason, solve_s = Decision(), forced_reason, 0.0
        if reason is None:
            return Outcome(decision, self.controller.name, None, solve_s)
        return Outcome(self.fallback.solve(inputs), self.fallback.name, reason, solve_s)

    def apply(self, decision: Decision, snap: Snapshot) -> tuple[Sent, list[Event]]:
        """Stage 6: the envelope's clamps and the published set-points."""
        sent = self.envelope.send(decision.bess_kw, decision.evcs_kw, snap)
        events = [Event(snap.t, "clamp", c.device,
                        f"{c.reason}: {c.proposed:.3f} -> {c.applied:.3f}") for c in sent.clamps]
        self.counters["clamps"] += len(events)
        return sent, events

    def publish(self, t: dt.datetime, out: Outcome, state: GridState | None) -> SolverStats:
        """Stage 7: ``mpc/solve``, ``state/grid`` and the controller's health."""
        self._seq += 1
        msg = out.decision.stats.model_copy(update={
            "status": "fallback" if out.reason else out.decision.stats.status,
            "solve_s": max(0.0, out.solve_s), "fallback": out.reason is not None,
            "detail": out.reason or out.decision.stats.detail, "ts": t, "seq": self._seq})
        self.bus.publish(keys.mpc_solve(self.bus.prefix), msg)
        if state is not None:
            self.bus.publish(keys.grid_state(self.bus.prefix), state)
        self.bus.publish(keys.health(self.bus.prefix, "controller"), Health(
            component="controller", status="degraded" if out.reason else "ok",
            detail=out.reason or "", counters=dict(self.counters), ts=t, seq=self._seq))
        return msg

    # -- the cycle ---------------------------------------------------------------------------

    async def run_once(self) -> CycleResult:
        """Every stage, in order."""
        return await self._run(None)

    async def run_fallback(self, reason: str) -> CycleResult:
        """The cycle with the fallback in the controller's place (after a cycle raised)."""
        return await self._run(reason)

    async def _run(self, forced_reason: str | None) -> CycleResult:
        wall0 = time.perf_counter()
        snap, events = self.snapshot()
        observation = await self.observe(snap) if forced_reason is None else None
        inputs = self.inputs(snap, observation)
        out = await self.decide(inputs, forced_reason)
        if out.reason is not None:
            self.counters["fallbacks"] += 1
            name = self.controller.name if self.controller is not None else "none"
            events.append(Event(snap.t, "fallback", name, out.reason))
        decision = self._adjusted(inputs, out.decision)
        sent, clamps = self.apply(decision, snap)
        events += clamps
        self.counters["cycles"] += 1
        stats = self.publish(snap.t, out, None if observation is None else observation.state)
        self._log(events, out.reason)
        result = CycleResult(snap.t, snap, inputs, out.controller, out.reason, decision,
                             sent.setpoints, events, out.solve_s, stats,
                             None if observation is None else observation.state,
                             time.perf_counter() - wall0, dict(self.counters))
        self.last = result
        if self.record is not None:
            self.record(result)
        return result

    def _adjusted(self, inputs: CycleInputs, decision: Decision) -> Decision:
        if self.adjust is None:
            return decision
        try:
            return self.adjust(inputs, decision)
        except Exception:  # an adjustment's bug must not cost the cycle its set-points
            log.exception("the cycle's adjustment failed: the decision goes out unadjusted")
            return decision

    def _log(self, events: list[Event], reason: str | None) -> None:
        for ev in events:
            # The log says when the fallback starts or its reason changes (the store has all).
            if ev.kind == "fallback" and ev.reason != self._last_reason:
                log.warning("%s %s: %s", ev.kind, ev.component, ev.reason)
            elif ev.kind != "fallback":
                log.info("%s %s: %s", ev.kind, ev.component, ev.reason)
        if reason is None and self._last_reason is not None:
            log.warning("MPC back in control")
        self._last_reason = reason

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
        solve_s = float(decision.stats.solve_s) or time.perf_counter() - t0
        if decision.status != "ok":
            return decision, f"solver status {decision.status}", solve_s
        return decision, None, solve_s
