"""Lock-step HIL cases (``evdispatch hil``, ``--speed max``): one process, one clock.

It wires the site twin (every simulator and the plant, :mod:`evdispatch.sim_devices.site`),
the drivers and the controller daemon together, which only a composition root may do: the
rest of the controller never imports drivers or simulators. Everything runs in one process
and one asyncio loop, but through the real interfaces: Modbus TCP, CAN over socketcand,
OCPP-J and C37.118 on loopback sockets, and two zenoh peers (the drivers' and the
controller's) on a loopback endpoint.

One manual :class:`~evdispatch.clock.SimClock` drives every part: the plant steps ``step_s``
at a time; the drivers poll on the clock's grid; after each step the run waits until the
controller's cache holds every device's measurement of that instant; at a cycle boundary
the daemon's cycle runs, and the clock moves on only once its set-points have reached the
simulated devices. Results therefore do not depend on machine load. A PMU or BESS reading
taken after a step carries that step's state; a charger reading the state of the step
before: the chargers' frames of a step go out once every driver has read the step, and the
run waits until each charger driver has them (a simulator that buffers its frames says so
with ``kick``), so no reading races a frame. The cases share nothing and run in parallel
worker processes (:func:`run_cases`).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import datetime as dt
import errno
import functools
import logging
import os
import socket
import time
from pathlib import Path

import numpy as np

from evdispatch import drivers
from evdispatch.bus import Bus, joining_config
from evdispatch.clock import SimClock
from evdispatch.controller.daemon import Daemon
from evdispatch.controller.hil.realization import Realization
from evdispatch.controller.hil.trace import CaseTrace, record_departures, sample
from evdispatch.controller.realtime.mpc_adapter import mpc_controller
from evdispatch.controller.store import Store
from evdispatch.messages import DeviceKind, PlanMessage
from evdispatch.physics.network import build_network
from evdispatch.sim_devices.site import SiteTwin

log = logging.getLogger(__name__)

CASES = ("no_control", "bess", "bess_evcs")

#: Set-ups of a case's simulators on fresh loopback ports before a taken port is an error.
PORT_ATTEMPTS = 3
#: Longest wait for one lock-step barrier before the run goes on regardless [s of wall time
#: on an unloaded machine, see :func:`_until`].
BARRIER_TIMEOUT_S = 5.0


# --------------------------------------------------------------------------- wiring


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def case_devices(cfg, case: str) -> list:
    """The devices whose drivers run in a case: all with ``bess_evcs``; without the charging
    stations (whatever their protocol) with ``bess``, so that every charger is uncontrolled;
    none with ``no_control``."""
    if case == "no_control":
        return []
    return [d for d in cfg.devices if case == "bess_evcs" or d.kind != DeviceKind.EVCS]


def loopback_config(cfg, step_s: float = 5.0):
    """``cfg`` with every device and the bus on free loopback ports (a HIL run must not
    collide with a simulator or controller already running on this host), and data counted
    stale, and a converter's heartbeat watchdog (simulated time) tripped, only after two
    plant steps: a reading taken right after a step may carry the frame of the step before,
    so two readings (and two heartbeat writes) can be up to two steps apart."""
    ports: dict[tuple, int] = {}  # devices sharing an endpoint keep sharing it
    devs = []
    for d in cfg.devices:
        if d.loopback_key is not None:
            d = d.on_loopback(ports.setdefault(d.loopback_key, _free_port()))
        if "heartbeat_timeout_s" in type(d).model_fields:
            d = d.model_copy(update={"heartbeat_timeout_s": max(d.heartbeat_timeout_s,
                                                                2.0 * step_s + 1.0)})
        devs.append(d)
    # A station's fail-safe must not trip between two cycles of a run that is on time: a
    # charger's limit is renewed once a cycle, its reading may be a step late.
    floor_s = cfg.realtime.period_s + 2.0 * step_s + 1.0
    stations = [st.model_copy(update={"failsafe_timeout_s": max(st.failsafe_timeout_s, floor_s)})
                for st in cfg.resources.evcs]
    z = cfg.bus.zenoh.model_copy(update={"listen": [f"tcp/127.0.0.1:{_free_port()}"],
                                         "multicast": False})
    rt = cfg.realtime.model_copy(update={"drivers": "attach", "stale_after_s": max(
        cfg.realtime.stale_after_s, 2.0 * step_s + 1.0)})
    # No page either: the cases run at once, and the page on web.listen is the operator's
    # (`evdispatch web --db` shows a finished run's store).
    new = cfg.model_copy(update={"devices": devs, "bus": cfg.bus.model_copy(
        update={"zenoh": z}), "realtime": rt, "web": None,
        "resources": cfg.resources.model_copy(update={"evcs": stations})})
    new._path = cfg.path
    return new


class LockstepGate:
    """The daemon's view of the one clock: ``now()`` is the clock's; ``sleep`` returns only
    when the run releases the instant (its measurements are in), not when the clock passes
    it, so a cycle never runs on data of the previous step."""

    def __init__(self, clock: SimClock):
        self.clock = clock
        self._waiters: list[tuple[float, asyncio.Future]] = []
        #: The daemon's clock minus the run's [s] (a ``clock_step`` fault moves it).
        self.offset_s = 0.0

    def now(self) -> dt.datetime:
        return self.clock.now() + dt.timedelta(seconds=self.offset_s)

    async def sleep(self, seconds: float) -> None:
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((self.clock.elapsed_s() + max(0.0, seconds), fut))
        await fut

    def release(self) -> int:
        """Wake every sleeper whose instant has come; returns how many (a sleeper that was
        cancelled meanwhile, as a killed daemon's, does not count)."""
        now = self.clock.elapsed_s() + 1e-9
        due = [w for w in self._waiters if w[0] <= now]
        self._waiters = [w for w in self._waiters if w[0] > now]
        woken = 0
        for _, fut in due:
            if not fut.done():
                fut.set_result(None)
                woken += 1
        return woken


# --------------------------------------------------------------------------- one case


def _cpu_share() -> float:
    """The share of a core a runnable process gets now: 1 on a machine with no more runnable
    processes than cores, cores / load above that (the 1-min load average)."""
    try:
        load = os.getloadavg()[0]
    except OSError:  # no load average on this platform
        return 1.0
    return min(1.0, (os.cpu_count() or 1) / max(load, 1e-9))


async def _until(cond, timeout_s: float = BARRIER_TIMEOUT_S) -> bool:
    """Yield to the loop until ``cond()``; False after ``timeout_s`` of wall time counted at
    the machine's CPU share (on a machine loaded to twice its cores the wait is twice as
    long), so that other jobs on the host slow a lock-step run but do not change it."""
    left_s = timeout_s
    t = time.monotonic()
    share, share_at = _cpu_share(), t
    while not cond():
        if left_s <= 0.0:
            return False
        await asyncio.sleep(0.001)
        now = time.monotonic()
        if now - share_at > 0.5:
            share, share_at = _cpu_share(), now
        left_s -= (now - t) * share
        t = now
    # A driver that has just published has queued its next clock sleep, which registers its
    # deadline when it first runs: one more turn of the loop lets it run before the clock
    # moves (else that sleep would count from the next instant and miss a tick).
    await asyncio.sleep(0)
    return True


async def run_case(cfg, case: str, plan: PlanMessage | None, real: Realization,
                   t0: dt.datetime, t1: dt.datetime, db_path: Path, *, step_s: float = 5.0,
                   progress=None, faults=None, plant_net=None) -> CaseTrace:
    """Run one case from ``t0`` to ``t1`` in lock-step and return its trace.

    ``no_control``: the devices only (BESS idle, chargers at their plug rating);
    ``bess``: the daemon with the MPC, the charger drivers not started (the MPC sees the
    EVs only in the GCP power, and the chargers run at their default); ``bess_evcs``: the
    daemon controls both.

    ``faults``: a :class:`~evdispatch.controller.hil.faults.FaultSchedule` injected into the
    case (its measurements in ``trace.extra["faults"]``); ``plant_net``: the plant's own
    network (a plant that is not the controller's model).
    """
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; expected one of {CASES}")
    n_steps = int(round((t1 - t0).total_seconds() / step_s))
    for attempt in range(PORT_ATTEMPTS):
        run = _Lockstep(cfg, case, real, t0, db_path, step_s, faults, plant_net)
        try:
            await run.twin.start()
            break
        except OSError as exc:
            await run.twin.stop()
            # a port found free was taken (another run on the host) before the twin bound it
            if exc.errno != errno.EADDRINUSE or attempt == PORT_ATTEMPTS - 1:
                raise
            log.warning("%s: %s; again on other ports", case, exc)
    try:
        sample(run.twin, run.trace, run.ampacity)
        if case != "no_control":
            await run.start_controller(plan)
        for k in range(n_steps):
            run.advance()
            if progress is not None and k % int(3600 / step_s) == 0:
                progress(f"{case}: {run.clock.now().astimezone(run.cfg.tz):%H:%M}, "
                         f"{time.perf_counter() - run.wall0:.0f} s")
            await run.step()
    finally:
        await run.close()
    return run.finish()


class _Lockstep:
    """One case's lock-step run: the twin on a manual clock, the case's drivers and daemon
    on their own buses, and the barriers that keep every cycle on the data of its own
    step (see the module docstring)."""

    def __init__(self, cfg, case: str, real: Realization, t0: dt.datetime, db_path: Path,
                 step_s: float, faults, plant_net):
        from evdispatch.controller.hil.faults import FaultRunner

        cfg = loopback_config(cfg, step_s)
        if float(cfg.realtime.period_s) % step_s:
            raise ValueError(f"step_s={step_s} must divide realtime.period_s="
                             f"{float(cfg.realtime.period_s)}")
        self.cfg, self.case, self.t0, self.db_path, self.step_s = cfg, case, t0, db_path, step_s
        self.clock = SimClock(speed=None, start=t0)
        self.twin = SiteTwin(cfg, self.clock, real.profiles, real.sessions, net=plant_net)
        self.trace = CaseTrace(case)
        self.ampacity = np.asarray(build_network(cfg).ampacity_a, dtype=float)
        self.wall0 = time.perf_counter()
        self.bus_ctl = self.bus_drv = None
        self.tasks: list[asyncio.Task] = []
        self.drvs: list = []
        self.ctl: _DaemonSlot | None = None
        self.gate: LockstepGate | None = None
        self.cycle_done = asyncio.Event()
        self.last: dict = {}
        self.want: set[str] = set()
        self.by_id: dict = {}  # device id -> its driver
        self.can_pairs: list = []
        self.runner = None if faults is None else FaultRunner(
            faults, cfg, t0.astimezone(cfg.tz).date(), self.twin,
            controlled=case != "no_control", devices={d.id for d in case_devices(cfg, case)})

    # ------------------------------------------------------------------ set-up

    async def start_controller(self, plan: PlanMessage | None) -> None:
        """The case's drivers on their bus, the plan in the store, the daemon on the gate."""
        from evdispatch.controller.hil.faults import SeverableBus

        cfg, clock, runner = self.cfg, self.clock, self.runner
        self.bus_ctl = Bus.open(cfg.bus)
        self.bus_drv = Bus.open(joining_config(cfg.bus))
        devices = case_devices(cfg, self.case)
        for dev in devices:
            drv = drivers.create(dev, self.bus_drv, site_cfg=cfg, now=clock.now,
                                 sleep=clock.sleep)
            self.drvs.append(drv)
            self.tasks.append(asyncio.create_task(drv.run(), name=f"hil-{dev.id}"))
        if plan is not None:
            store = Store(self.db_path, cfg.realtime.retention_days, now=clock.now)
            store.put_plan(plan)
            store.close()
        self.gate = LockstepGate(clock)

        async def on_cycle(res):
            self.last["res"] = res
            self.cycle_done.set()

        # the controller knows only the devices of its case: in ``bess`` no charger
        daemon_cfg = cfg.model_copy(update={"devices": devices})
        daemon_cfg._path = cfg.path
        self.ctl = _DaemonSlot(lambda bus: Daemon(
            daemon_cfg, self.gate, self.db_path, compute_plans=runner is not None and
            runner.needs_planner_hook(), controller_factory=mpc_controller,
            solve_timeout_s=None, on_cycle=on_cycle, bus=bus,
            planner=None if runner is None else runner.planner), self.bus_ctl,
            None if runner is None else SeverableBus, self.tasks)
        self.ctl.start()
        self.ctl.gate = self.gate
        self.want = {d.id for d in devices}
        self.by_id = {d.device_id: d for d in self.drvs}
        # Charger driver -> its simulator, where the simulator buffers its frames and they
        # reach the driver through threads (CAN): the run also waits until each driver has
        # the station's last transmit, else a read could take the frames of the step before.
        self.can_pairs = [(drv, self.twin.evcs[drv.device_id]) for drv in self.drvs
                          if drv.device_id in self.twin.evcs
                          and self.twin.evcs[drv.device_id].buffers_frames]
        self.ctl.fresh = self.fresh_one
        if runner is not None:
            runner.attach(self.ctl, self.drvs)
        if not await _until(self.fresh, 30.0):  # first connections take longer
            self.trace.barrier_timeouts += 1

    # ------------------------------------------------------------------ barriers

    def _gone(self):
        return self.runner.absent() if self.runner is not None else ()

    def can_synced(self) -> bool:
        gone = self._gone()
        return all(drv.frames_mark() == sim.frames_mark for drv, sim in self.can_pairs
                   if drv.device_id not in gone)

    async def release_can_frames(self) -> None:
        """Let each charger send the state of now and wait until its driver has it."""
        gone = self._gone()
        pairs = [(d, sim) for d, sim in self.can_pairs if d.device_id not in gone]
        marks = {id(sim): sim.frames_mark for _, sim in pairs}
        for _, sim in pairs:
            sim.kick()
        if not await _until(lambda: self.can_synced() and all(
                sim.frames_mark != marks[id(sim)] for _, sim in pairs)):
            self.trace.barrier_timeouts += 1

    def fresh(self) -> bool:
        """The daemon has data of now from every device of the case that is not down."""
        if self.ctl.daemon is None or self.ctl.daemon.cycle is None:
            return False
        seen = self.ctl.daemon.cycle.cache.latest_ts()
        now = self.clock.now()
        gone = self._gone()
        return all(d in seen and seen[d] >= now for d in self.want if d not in gone) \
            and self.can_synced()

    def fresh_one(self, dev: str) -> bool:
        """A device's driver reads it again and the daemon has data of now."""
        drv = self.by_id.get(dev)
        if drv is None:  # no driver in this case: nothing to come back
            return True
        d = self.ctl.daemon
        if d is None or d.cycle is None or drv.status != "ok":
            return False
        return d.cycle.cache.latest_ts().get(dev, self.t0) >= self.clock.now()

    # ------------------------------------------------------------------ one step

    def advance(self) -> None:
        """The plant one step on, and its state sampled."""
        record_departures(self.twin, self.clock.now() + dt.timedelta(seconds=self.step_s),
                          self.trace)
        self.twin.advance(self.step_s)
        sample(self.twin, self.trace, self.ampacity)

    async def step(self) -> None:
        """After the plant's step: faults, the data barrier, and at a cycle boundary the
        daemon's cycle and the delivery of its set-points."""
        runner, ctl, trace = self.runner, self.ctl, self.trace
        if runner is not None:
            await runner.tick()
        if ctl is None or ctl.daemon is None:  # no controller, or killed: devices run alone
            if runner is not None:
                runner.observe()
            return
        daemon = ctl.daemon
        if ctl.starting:  # restarted at this step: its data come with the next one
            ctl.starting = False
        elif not await _until(self.fresh):
            trace.barrier_timeouts += 1
            seen = daemon.cycle.cache.latest_ts() if daemon.cycle else {}
            log.warning("%s: no fresh data at %s from %s", self.case, self.clock.now(),
                        ", ".join(f"{d.device_id} ({d.status}: {d.detail})" for d in self.drvs
                                  if seen.get(d.device_id, self.t0) < self.clock.now()))
        if runner is not None:
            runner.observe()
        if self.can_pairs:  # the drivers read the step before the chargers' frames of it
            await self.release_can_frames()
        self.cycle_done.clear()
        bess_marks = {b: sim.setpoint_at for b, sim in self.twin.bess.items()}
        ev_marks = {d.device_id: _handled(d) for d in self.drvs if d.device_id in self.twin.evcs}
        if self.gate.release() == 0:  # not a cycle boundary: the daemon still sleeps
            return
        if not await _until(self.cycle_done.is_set, 120.0):
            trace.barrier_timeouts += 1
            return
        res = self.last["res"]
        if runner is not None:
            runner.on_cycle(res, daemon)
        trace.cycles += 1
        trace.fallbacks += res.fallback_reason is not None
        if res.fallback_reason is None:
            trace.solve_ms.append(1e3 * float(res.solve_s))
        await _delivered(res, self.twin, bess_marks, ev_marks, self.drvs, trace)
        if self.can_pairs:  # the chargers' status after the new limits, before the next step
            await self.release_can_frames()

    # ------------------------------------------------------------------ the end

    async def close(self) -> None:
        """The daemon stopped (its shutdown reaches the devices), drivers, buses, twin."""
        ctl = self.ctl
        if ctl is not None and ctl.daemon is not None:
            ctl.daemon.stop_event.set()
            self.gate.release()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(ctl.task), 8.0)
        for drv in self.drvs:
            drv.stop()
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        for b in (self.bus_drv, self.bus_ctl):
            if b is not None:
                with contextlib.suppress(Exception):
                    b.close()
        await self.twin.stop()

    def finish(self) -> CaseTrace:
        """The trace, with the faults' measurements read back from the store."""
        trace, runner = self.trace, self.runner
        trace.wall_s = time.perf_counter() - self.wall0
        if runner is not None:
            stored = self.case != "no_control" and self.db_path.exists()
            if stored:
                runner.read_events(self.db_path)
            trace.extra["faults"] = runner.results()
            if stored:
                runner.store_checks(self.db_path, trace.extra["faults"], self.step_s)
        return trace


class _DaemonSlot:
    """The run's daemon, which a ``controller_kill`` fault ends without its shutdown and
    starts again (a supervisor's restart)."""

    def __init__(self, make, bus, wrap, tasks: list):
        self._make, self._bus, self._wrap, self._tasks = make, bus, wrap, tasks
        self.daemon: Daemon | None = None
        self.task: asyncio.Task | None = None
        self._cut = None
        self.gate = None
        self.fresh = None
        self.starting = False

    def start(self) -> Daemon:
        self._cut = self._wrap(self._bus) if self._wrap is not None else None
        self.daemon = self._make(self._cut or self._bus)
        self.task = asyncio.create_task(self.daemon.run(), name="hil-daemon")
        self._tasks.append(self.task)
        return self.daemon

    async def kill(self) -> None:
        """Like SIGKILL: its bus is cut first, so its shutdown reaches no device."""
        if self._cut is not None:
            self._cut.severed = True
        task, daemon, self.daemon = self.task, self.daemon, None
        if daemon.store is not None:  # nor does anything of it reach the store
            daemon.store.put_event = daemon.store.put_setpoint = lambda *a, **k: None
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    async def restart(self) -> None:
        self.start()
        self.starting = True
        await _until(lambda: self.daemon.cycle is not None, 30.0)  # subscribed


def _handled(drv) -> int:
    """Set-points a driver is done with (written and confirmed by the device, or dropped)."""
    c = drv.counters
    return sum(c[k] for k in ("setpoints_applied", "setpoints_rejected", "setpoints_expired",
                              "setpoints_stale", "write_errors"))


async def _delivered(res, twin: SiteTwin, bess_marks, ev_marks, drvs,
                     trace: CaseTrace) -> None:
    """Wait until the cycle's set-points have reached the simulated devices: a converter's
    register holds it, a station's driver is done with it (the station confirmed the limit,
    whatever its protocol)."""
    from evdispatch.messages import BessSetpoint, EvcsSetpoint

    by_id = {d.device_id: d for d in drvs}

    def done() -> bool:
        for sp in res.setpoints:
            if isinstance(sp, BessSetpoint) and sp.device in twin.bess:
                if twin.bess[sp.device].setpoint_at == bess_marks[sp.device]:
                    return False
            elif isinstance(sp, EvcsSetpoint) and sp.device in ev_marks:
                if _handled(by_id[sp.device]) == ev_marks[sp.device]:
                    return False
        return True

    if not await _until(done):
        trace.barrier_timeouts += 1


#: The cases' relative cost in lock-step (the daemon's work): the costliest start first, so
#: that two workers finish the three cases about together.
_COST = {"bess_evcs": 2, "bess": 1, "no_control": 0}


def _case_worker(cfg, case: str, plan: PlanMessage | None, real: Realization,
                 t0: dt.datetime, t1: dt.datetime, db_path: Path, step_s: float,
                 verbose: bool, extra: dict) -> CaseTrace:
    """:func:`run_case` in a worker process (module level: a spawned process imports it)."""
    progress = functools.partial(print, flush=True) if verbose else None
    return asyncio.run(run_case(cfg, case, plan, real, t0, t1, db_path, step_s=step_s,
                                progress=progress, **extra))


def run_cases(cfg, cases, plan: PlanMessage | None, real: Realization, t0: dt.datetime,
              t1: dt.datetime, out: Path, *, step_s: float = 5.0, workers: int | None = None,
              progress=print, faults=None, plant_net=None) -> dict:
    """Run ``cases`` in lock-step, each into ``out/<case>.db``; returns case -> trace.

    The cases share nothing (each has its own clock, twin, ports, bus and store), so with
    ``workers`` > 1 they run at once in that many worker processes, one fresh process per
    case (started by forkserver, never by a fork of a process whose zenoh threads run);
    lock-step makes each trace the same as in a sequential run. ``workers`` None: one per
    case, at most one per CPU; 1: one after another in this process.
    """
    cases = list(cases)
    extra = {"faults": faults, "plant_net": plant_net}
    if workers is None:
        workers = min(len(cases), os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    traces: dict[str, CaseTrace] = {}
    if workers == 1 or len(cases) == 1:
        for case in cases:
            traces[case] = asyncio.run(run_case(cfg, case, plan, real, t0, t1,
                                                out / f"{case}.db", step_s=step_s,
                                                progress=progress, **extra))
            progress(f"{case}: done in {traces[case].wall_s:.0f} s")
        return traces
    from evdispatch.controller.dayahead.lp.scenario import worker_context

    ctx = worker_context()  # forkserver where there is one, else spawn
    verbose = progress is print
    order = sorted(cases, key=lambda c: -_COST.get(c, 0))
    with concurrent.futures.ProcessPoolExecutor(min(workers, len(cases)), mp_context=ctx,
                                                max_tasks_per_child=1) as pool:
        futs = {pool.submit(_case_worker, cfg, case, plan, real, t0, t1, out / f"{case}.db",
                            step_s, verbose, extra): case for case in order}
        for fut in concurrent.futures.as_completed(futs):
            case = futs[fut]
            traces[case] = fut.result()
            progress(f"{case}: done in {traces[case].wall_s:.0f} s")
    return {case: traces[case] for case in cases}


