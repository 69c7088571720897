"""Closed-loop hardware-in-the-loop runs of ``evdispatch hil`` (a composition root).

It wires the site twin (every simulator and the plant, :mod:`evdispatch.sim_devices.site`),
the drivers and the controller daemon together, which only a composition root may do: the
controller never imports drivers or simulators. Everything runs in one process and one
asyncio loop, but through the real interfaces: Modbus TCP, CAN over socketcand and
C37.118 on loopback sockets, and two zenoh peers (the drivers' and the controller's) on a
loopback endpoint.

One manual :class:`~evdispatch.clock.SimClock` drives every part (lock-step): the plant
steps ``step_s`` at a time; the drivers poll on the clock's grid; after each step the run
waits until the controller's cache holds every device's measurement of that instant; at a
cycle boundary the daemon's cycle runs, and the clock moves on only once its set-points
have reached the simulated devices. Results therefore do not depend on machine load.
A PMU or BESS reading taken after a step carries that step's state; a charger reading the
state of the step before: the chargers' frames of a step go out once every driver has read
the step, and the run waits until each charger driver has them (they pass through the CAN
threads), so no reading races a frame. The cases share nothing and run in parallel worker
processes (:func:`run_cases`).

Realizations the forecasts never saw: load and PV of day D from the data
(:func:`~evdispatch.sim_devices.site.day_profiles`); EV sessions replayed from a held-out
day of each station's history (:func:`replay_day`), with EV models refitted without that
day, and the plan of D made with them before the run (as the evening before).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import datetime as dt
import functools
import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from evdispatch import drivers
from evdispatch.bus import Bus, joining_config
from evdispatch.clock import SimClock
from evdispatch.controller.daemon import Daemon, plan_from_outputs
from evdispatch.controller.forecast.ev_data import day_type
from evdispatch.controller.forecast.ev_fit import fit_ev_model
from evdispatch.controller.forecast.ev_model import save_ev_models
from evdispatch.controller.forecast.ev_sources import history_label, read_history
from evdispatch.controller.realtime.loop import mpc_controller
from evdispatch.controller.store import Store
from evdispatch.errors import DataError, EvDispatchError
from evdispatch.messages import DeviceKind, PlanMessage
from evdispatch.sim_devices.evcs import SimSession
from evdispatch.sim_devices.site import SiteTwin, day_profiles

log = logging.getLogger(__name__)

CASES = ("no_control", "bess", "bess_evcs")

#: An EV counts as "stayed long enough" when its stay is at least 1.5x the time its energy
#: needs at its own maximum power, plus 5 min (plug-in preparation and actuation lag).
STAY_MARGIN, STAY_EXTRA_H = 1.5, 5.0 / 60.0

#: Longest wall-clock wait for one lock-step barrier before the run goes on regardless [s].
BARRIER_TIMEOUT_S = 5.0


# --------------------------------------------------------------------------- realizations


def replay_day(sessions: pd.DataFrame, day: dt.date) -> dt.date:
    """The held-out day of a station history replayed on ``day``.

    Among the history's days of ``day``'s day type (other than ``day`` itself), the one
    whose session count is closest to that day type's median (ties: the latest), so the
    replay is a typical day of its kind rather than an extreme one.
    """
    counts = sessions.groupby("day").size()
    kind = day_type(day)
    counts = counts[[day_type(d) == kind and d != day for d in counts.index]]
    if counts.empty:
        raise DataError(f"no {kind} day in the EV history to replay on {day}")
    med = float(np.median(counts.to_numpy()))
    best = min(counts.index, key=lambda d: (abs(counts[d] - med), -d.toordinal()))
    return best


def replay_sessions(sessions: pd.DataFrame, src: dt.date, day: dt.date, tz,
                    n_plugs: int | None = None) -> list[SimSession]:
    """The sessions of history day ``src`` placed on local ``day`` (same local clock time of
    arrival in the history's zone, same stay, energy, SoCs and power).

    With ``n_plugs``, a history of a larger site (a garage of many EVSEs) gives the sessions
    of its ``n_plugs`` busiest plugs that day: one station of that many plugs, at its busiest.
    """
    out = []
    midnight = pd.Timestamp(day).tz_localize(tz)
    rows = sessions[sessions["day"] == src]
    if n_plugs is not None:
        busiest = rows.groupby("plug").size().sort_values(ascending=False, kind="stable")
        rows = rows[rows["plug"].isin(list(busiest.index[:n_plugs]))]
    for r in rows.itertuples():
        at_s = round(float(r.arrival_h) * 3600.0)
        arrival = (midnight + pd.Timedelta(seconds=at_s)).to_pydatetime()
        out.append(SimSession(arrival=arrival.astimezone(dt.UTC),
                              departure=(arrival + dt.timedelta(hours=float(r.stay_h)))
                              .astimezone(dt.UTC),
                              e_kwh=float(r.e_kwh), soc_arrival=float(r.soc_arrival),
                              soc_target=float(r.soc_target), p_max_kw=float(r.p_max_kw)))
    return out


@dataclasses.dataclass
class Realization:
    """What day D brings: profiles, EV sessions per station, and where they came from."""

    profiles: object
    sessions: dict[str, list[SimSession]]
    replayed: dict[str, str]  # station -> "<history> <day>"
    models_dir: Path


def prepare(cfg, day: dt.date, out: Path, data_dir: Path, progress=print, *,
            refit: bool = True) -> Realization:
    """Realizations of ``day`` and EV models refitted without the replayed days.

    The EV models are refitted (seed 0, as ``evdispatch train``) on each history minus its
    replayed day, into ``out/models`` beside copies of the load and PV models, so the plan
    of ``day`` is made by models that never saw the sessions the chargers will meet.
    ``refit=False`` only picks and places the sessions.
    """
    profiles = day_profiles(cfg, day, data_dir=data_dir)
    if profiles is None:
        raise DataError(f"no load/PV data for {day} under {data_dir}")
    models_dir = out / "models"
    models_dir.mkdir(parents=True, exist_ok=True)
    for f in Path(cfg.models_dir).glob("*.json"):
        if not f.name.startswith("ev-"):
            shutil.copy2(f, models_dir / f.name)
    sessions, replayed, histories = {}, {}, {}
    marker = models_dir / "refitted.json"  # station -> replay the model was refitted for
    done = json.loads(marker.read_text()) if marker.exists() else {}
    for st in cfg.resources.evcs:
        if not st.history:
            continue
        label = history_label(st.history)
        key = (label, int(st.max_active_plugs))
        if key not in histories:
            histories[key] = read_history(st.history, data_dir, int(st.max_active_plugs),
                                          site_dir=cfg.resolve("."))
        hist = histories[key]
        src = replay_day(hist.sessions, day)
        # ACN is a garage of many EVSEs: the station is its busiest plugs of the day.
        garage = int(st.max_active_plugs) if "acn" in hist.source else None
        sessions[st.id] = replay_sessions(hist.sessions, src, day, cfg.tz, garage)
        replayed[st.id] = f"{label} {src}"
        progress(f"{st.id}: replaying {len(sessions[st.id])} sessions of {label} {src}")
        if not refit or (models_dir / f"ev-{st.id}.json").exists() and done.get(st.id) == replayed[st.id]:
            continue  # refitted before for this replay day
        progress(f"{st.id}: refitting its EV model without {src}")
        save_ev_models({st.id: fit_ev_model(hist.subset([d for d in hist.days if d != src]),
                                            st.id, seed=0)}, models_dir)
        done[st.id] = replayed[st.id]
        marker.write_text(json.dumps(done))
    return Realization(profiles, sessions, replayed, models_dir)


def make_plan(config_path: Path, cfg, day: dt.date, models_dir: Path, out: Path) -> PlanMessage:
    """``evdispatch plan`` of ``day`` with ``models_dir`` in a child process (reused when
    ``out/plan.csv`` exists)."""
    if not (out / "plan.csv").exists():
        proc = subprocess.run(
            [sys.executable, "-m", "evdispatch", "plan", "--config", str(config_path),
             "--date", day.isoformat(), "--models", str(models_dir), "--out", str(out),
             "--no-evaluate", "--no-figures", "--quiet"],
            capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            tail = " | ".join(proc.stderr.strip().splitlines()[-3:])
            raise EvDispatchError(f"planner exited {proc.returncode}: {tail}")
    return plan_from_outputs(out, cfg, day)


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

    def now(self) -> dt.datetime:
        return self.clock.now()

    async def sleep(self, seconds: float) -> None:
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((self.clock.elapsed_s() + max(0.0, seconds), fut))
        await fut

    def release(self) -> int:
        """Wake every sleeper whose instant has come; returns how many."""
        now = self.clock.elapsed_s() + 1e-9
        due = [w for w in self._waiters if w[0] <= now]
        self._waiters = [w for w in self._waiters if w[0] > now]
        for _, fut in due:
            if not fut.done():
                fut.set_result(None)
        return len(due)


# --------------------------------------------------------------------------- one case


@dataclasses.dataclass
class CaseTrace:
    """Everything recorded of one case (plant truth, EVs, solver)."""

    name: str
    t: list = dataclasses.field(default_factory=list)
    p_gcp_kw: list = dataclasses.field(default_factory=list)
    v_min_pu: list = dataclasses.field(default_factory=list)
    v_max_pu: list = dataclasses.field(default_factory=list)
    loading_pct: list = dataclasses.field(default_factory=list)
    soc: dict = dataclasses.field(default_factory=dict)  # BESS id -> list
    evs: list = dataclasses.field(default_factory=list)  # one dict per departed EV
    solve_ms: list = dataclasses.field(default_factory=list)
    fallbacks: int = 0
    cycles: int = 0
    barrier_timeouts: int = 0
    wall_s: float = 0.0
    #: Separate-process runs: child pids and exit codes, the daemon's events, plant extras.
    procs: dict = dataclasses.field(default_factory=dict)
    extra: dict = dataclasses.field(default_factory=dict)


def _record_departures(twin: SiteTwin, t_next: dt.datetime, trace: CaseTrace) -> None:
    for sid, sim in twin.evcs.items():
        for p in sim.plugs:
            s = p.session
            if s is not None and t_next >= s.departure:
                stay_h = (s.departure - p.connected_at).total_seconds() / 3600.0
                need_h = (s.soc_target - s.soc_arrival) * s.e_kwh / max(
                    min(s.p_max_kw, p.p_max_kw), 1e-6)
                trace.evs.append({
                    "station": sid, "plug": p.plug_id,
                    "arrival": p.connected_at.isoformat(), "departure": s.departure.isoformat(),
                    "soc_arrival": s.soc_arrival, "soc_target": s.soc_target,
                    "soc_departure": float(p.soc),
                    "miss_pp": 100.0 * max(0.0, s.soc_target - float(p.soc)),
                    "long_enough": bool(stay_h >= STAY_MARGIN * need_h + STAY_EXTRA_H),
                })


def _sample(twin: SiteTwin, trace: CaseTrace, ampacity_a: np.ndarray) -> None:
    st = twin.plant.state
    v = np.abs(st.v)
    trace.t.append(st.t)
    trace.p_gcp_kw.append(float(st.p_gcp_kw))
    trace.v_min_pu.append(float(v.min()))
    trace.v_max_pu.append(float(v.max()))
    trace.loading_pct.append(float(np.max(np.asarray(st.i_a) / ampacity_a) * 100.0))
    for bid, sim in twin.bess.items():
        trace.soc.setdefault(bid, []).append(float(sim.soc))


async def _until(cond, timeout_s: float = BARRIER_TIMEOUT_S) -> bool:
    """Yield to the loop until ``cond()``; False after ``timeout_s`` of wall time."""
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            return False
        await asyncio.sleep(0.001)
    # A driver that has just published has queued its next clock sleep, which registers its
    # deadline when it first runs: one more turn of the loop lets it run before the clock
    # moves (else that sleep would count from the next instant and miss a tick).
    await asyncio.sleep(0)
    return True


async def run_case(cfg, case: str, plan: PlanMessage | None, real: Realization,
                   t0: dt.datetime, t1: dt.datetime, db_path: Path, *, step_s: float = 5.0,
                   progress=None) -> CaseTrace:
    """Run one case from ``t0`` to ``t1`` in lock-step and return its trace.

    ``no_control``: the devices only (BESS idle, chargers at their plug rating);
    ``bess``: the daemon with the MPC, the charger drivers not started (the MPC sees the
    EVs only in the GCP power, and the chargers run at their default); ``bess_evcs``: the
    daemon controls both.
    """
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; expected one of {CASES}")
    cfg = loopback_config(cfg, step_s)
    period_s = float(cfg.realtime.period_s)
    if period_s % step_s:
        raise ValueError(f"step_s={step_s} must divide realtime.period_s={period_s}")
    clock = SimClock(speed=None, start=t0)
    twin = SiteTwin(cfg, clock, real.profiles, real.sessions)
    trace = CaseTrace(case)
    from evdispatch.controller.grid.network import build_network

    ampacity = np.asarray(build_network(cfg).ampacity_a, dtype=float)
    n_steps = int(round((t1 - t0).total_seconds() / step_s))
    wall0 = time.perf_counter()
    await twin.start()
    bus_ctl = bus_drv = None
    tasks: list[asyncio.Task] = []
    drvs = []
    daemon = None
    try:
        _sample(twin, trace, ampacity)
        if case != "no_control":
            bus_ctl = Bus.open(cfg.bus)
            bus_drv = Bus.open(joining_config(cfg.bus))
            devices = case_devices(cfg, case)
            for dev in devices:
                drv = drivers.create(dev, bus_drv, site_cfg=cfg, now=clock.now,
                                     sleep=clock.sleep)
                drvs.append(drv)
                tasks.append(asyncio.create_task(drv.run(), name=f"hil-{dev.id}"))
            if plan is not None:
                store = Store(db_path, cfg.realtime.retention_days, now=clock.now)
                store.put_plan(plan)
                store.close()
            gate = LockstepGate(clock)
            cycle_done = asyncio.Event()
            last: dict = {}

            async def on_cycle(res):
                last["res"] = res
                cycle_done.set()

            # the controller knows only the devices of its case: in ``bess`` no charger
            daemon_cfg = cfg.model_copy(update={"devices": devices})
            daemon_cfg._path = cfg.path
            daemon = Daemon(daemon_cfg, gate, db_path, compute_plans=False,
                            controller_factory=mpc_controller, solve_timeout_s=None,
                            on_cycle=on_cycle, bus=bus_ctl)
            tasks.append(asyncio.create_task(daemon.run(), name="hil-daemon"))
            want = {d.id for d in devices}

            # Charger driver -> its simulator: frames reach a CAN driver through threads, so
            # the run also waits until each has the station's last transmit (its alive
            # counter), else a read could take the frames of the step before.
            can_pairs = [(drv, twin.evcs[drv.device_id]) for drv in drvs
                         if drv.device_id in twin.evcs and hasattr(drv, "station_status")
                         and hasattr(twin.evcs[drv.device_id], "alive_counter")]

            def can_synced() -> bool:
                for drv, sim in can_pairs:
                    st = drv.station_status
                    if st is None or st.alive_counter != sim.alive_counter:
                        return False
                return True

            async def release_can_frames() -> None:
                """Let each charger send the state of now and wait until its driver has it."""
                marks = {id(sim): sim.alive_counter for _, sim in can_pairs}
                for _, sim in can_pairs:
                    sim.kick()
                if not await _until(lambda: can_synced() and all(
                        sim.alive_counter != marks[id(sim)] for _, sim in can_pairs)):
                    trace.barrier_timeouts += 1

            def fresh() -> bool:
                if daemon.cycle is None:
                    return False
                seen = daemon.cycle.cache.latest_ts()
                now = clock.now()
                return all(d in seen and seen[d] >= now for d in want) and can_synced()

            if not await _until(fresh, 30.0):  # first connections take longer
                trace.barrier_timeouts += 1
        for k in range(n_steps):
            _record_departures(twin, clock.now() + dt.timedelta(seconds=step_s), trace)
            twin.advance(step_s)
            _sample(twin, trace, ampacity)
            if progress is not None and k % int(3600 / step_s) == 0:
                progress(f"{case}: {clock.now().astimezone(cfg.tz):%H:%M}, "
                         f"{time.perf_counter() - wall0:.0f} s")
            if daemon is None:
                continue
            if not await _until(fresh):
                trace.barrier_timeouts += 1
                seen = daemon.cycle.cache.latest_ts()
                log.warning("%s: no fresh data at %s from %s", case, clock.now(),
                            ", ".join(f"{d.device_id} ({d.status}: {d.detail})" for d in drvs
                                      if seen.get(d.device_id, t0) < clock.now()))
            if can_pairs:  # the drivers read the step before the chargers' frames of it
                await release_can_frames()
            cycle_done.clear()
            bess_marks = {b: sim.setpoint_at for b, sim in twin.bess.items()}
            ev_marks = {d.device_id: _handled(d) for d in drvs if d.device_id in twin.evcs}
            if gate.release() == 0:  # not a cycle boundary: the daemon still sleeps
                continue
            if not await _until(cycle_done.is_set, 120.0):
                trace.barrier_timeouts += 1
                continue
            res = last["res"]
            trace.cycles += 1
            trace.fallbacks += res.fallback_reason is not None
            if res.fallback_reason is None:
                trace.solve_ms.append(1e3 * float(res.solve_s))
            await _delivered(res, twin, bess_marks, ev_marks, drvs, trace)
            if can_pairs:  # the chargers' status after the new limits, before the next step
                await release_can_frames()
    finally:
        if daemon is not None:
            daemon.stop_event.set()
            gate.release()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(tasks[-1]), 8.0)
        for drv in drvs:
            drv.stop()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for b in (bus_drv, bus_ctl):
            if b is not None:
                with contextlib.suppress(Exception):
                    b.close()
        await twin.stop()
    trace.wall_s = time.perf_counter() - wall0
    return trace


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
                 verbose: bool) -> CaseTrace:
    """:func:`run_case` in a worker process (module level: a spawned process imports it)."""
    progress = functools.partial(print, flush=True) if verbose else None
    return asyncio.run(run_case(cfg, case, plan, real, t0, t1, db_path, step_s=step_s,
                                progress=progress))


def run_cases(cfg, cases, plan: PlanMessage | None, real: Realization, t0: dt.datetime,
              t1: dt.datetime, out: Path, *, step_s: float = 5.0, workers: int | None = None,
              progress=print) -> dict:
    """Run ``cases`` in lock-step, each into ``out/<case>.db``; returns case -> trace.

    The cases share nothing (each has its own clock, twin, ports, bus and store), so with
    ``workers`` > 1 they run at once in that many worker processes, one fresh process per
    case (started by forkserver, never by a fork of a process whose zenoh threads run);
    lock-step makes each trace the same as in a sequential run. ``workers`` None: one per
    case, at most one per CPU; 1: one after another in this process.
    """
    cases = list(cases)
    if workers is None:
        workers = min(len(cases), os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    traces: dict[str, CaseTrace] = {}
    if workers == 1 or len(cases) == 1:
        for case in cases:
            traces[case] = asyncio.run(run_case(cfg, case, plan, real, t0, t1,
                                                out / f"{case}.db", step_s=step_s,
                                                progress=progress))
            progress(f"{case}: done in {traces[case].wall_s:.0f} s")
        return traces
    from evdispatch.controller.dayahead.lp.scenario import worker_context

    ctx = worker_context()  # forkserver where there is one, else spawn
    verbose = progress is print
    order = sorted(cases, key=lambda c: -_COST.get(c, 0))
    with concurrent.futures.ProcessPoolExecutor(min(workers, len(cases)), mp_context=ctx,
                                                max_tasks_per_child=1) as pool:
        futs = {pool.submit(_case_worker, cfg, case, plan, real, t0, t1, out / f"{case}.db",
                            step_s, verbose): case for case in order}
        for fut in concurrent.futures.as_completed(futs):
            case = futs[fut]
            traces[case] = fut.result()
            progress(f"{case}: done in {traces[case].wall_s:.0f} s")
    return {case: traces[case] for case in cases}


# --------------------------------------------------------------------------- metrics


def slot_means(trace: CaseTrace, plan: PlanMessage) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean GCP power of each plan slot fully covered by the trace and the plan's power
    there: (slot start times, measured [kW], plan [kW])."""
    t = pd.DatetimeIndex(trace.t)
    p = np.asarray(trace.p_gcp_kw)
    # Each sample ends a step: it holds over the step before it (the plant's own step).
    s = pd.Series(p[1:], index=t[1:])
    t0 = pd.Timestamp(plan.t0)
    slot = ((s.index - t0).total_seconds() - 1e-6) // plan.dt_s
    g = s.groupby(slot.astype(int))
    n_full = int(round(plan.dt_s / max((t[1] - t[0]).total_seconds(), 1e-9)))
    means = g.mean()[g.size() == n_full]
    idx = means.index.to_numpy()
    idx = idx[(idx >= 0) & (idx < len(plan.p_dp_kw))]
    starts = np.array([t0 + pd.Timedelta(seconds=float(k * plan.dt_s)) for k in idx])
    return starts, means.loc[idx].to_numpy(), np.asarray(plan.p_dp_kw)[idx]


def case_report(trace: CaseTrace, plan: PlanMessage) -> dict:
    """The ``report.json`` object of one case."""
    _, meas, ref = slot_means(trace, plan)
    err = meas - ref
    solve = np.asarray(trace.solve_ms, dtype=float)
    out = {
        "mae_kw": float(np.mean(np.abs(err))) if err.size else None,
        "rmse_kw": float(np.sqrt(np.mean(err ** 2))) if err.size else None,
        "max_abs_kw": float(np.max(np.abs(err))) if err.size else None,
        "energy_error_kwh": float(np.sum(np.abs(err)) * plan.dt_s / 3600.0),
        "ev_target_miss_pp": [round(e["miss_pp"], 3) for e in trace.evs],
        "v_min_pu": float(min(trace.v_min_pu)),
        "v_max_pu": float(max(trace.v_max_pu)),
        "max_loading_pct": float(max(trace.loading_pct)),
        "solve_ms_p50": float(np.percentile(solve, 50)) if solve.size else None,
        "solve_ms_p99": float(np.percentile(solve, 99)) if solve.size else None,
        "slots": int(err.size),
        "cycles": trace.cycles,
        "fallbacks": trace.fallbacks,
        "barrier_timeouts": trace.barrier_timeouts,
        "ev_long_enough_miss_pp": [round(e["miss_pp"], 3) for e in trace.evs
                                   if e["long_enough"]],
        "wall_s": round(trace.wall_s, 1),
    }
    counters = trace.extra.get("counters")
    if counters:  # separate processes: what the devices saw of the controller's timing
        for name in ("limits_expired", "failsafe_trips", "heartbeat_timeouts"):
            out[name] = int(sum(c.get(name, 0) for c in counters.values()))
    return out


# --------------------------------------------------------------------------- the command


def run_hil(config_path: Path, cfg, day: dt.date, out: Path, data_dir: Path, *,
            cases=CASES, start: dt.time = dt.time(0, 0), hours: float = 24.0,
            step_s: float = 5.0, speed: float | None = None, startup_s: float = 60.0,
            workers: int | None = None, progress=print) -> dict:
    """Prepare day ``day``, run ``cases`` over ``hours`` from local ``start`` and write
    ``report.json``, ``report.md``, ``traces.json`` and the PNG plots into ``out``.

    ``speed`` None: lock-step (:func:`run_case`), the cases in ``workers`` processes at once
    (:func:`run_cases`); a number: accelerated real time, every part its own process, one
    case after another (:func:`~evdispatch.controller.commands._hil_proc.run_case_procs`,
    ``startup_s``: longest wait [s, wall] for the children to be ready)."""
    out.mkdir(parents=True, exist_ok=True)
    real = prepare(cfg, day, out, data_dir, progress)
    progress(f"planning {day} with the refitted models (child process)")
    plan = make_plan(config_path, cfg, day, real.models_dir, out / "plan")
    t0 = dt.datetime.combine(day, start, tzinfo=cfg.tz).astimezone(dt.UTC)
    t1 = t0 + dt.timedelta(hours=hours)
    for case in cases:
        for f in out.glob(f"{case}.db*"):
            f.unlink()
    if speed is None:
        traces = run_cases(cfg, cases, plan, real, t0, t1, out, step_s=step_s,
                           workers=workers, progress=progress)
    else:
        from evdispatch.controller.commands._hil_proc import run_case_procs

        traces = {}
        for case in cases:
            traces[case] = run_case_procs(cfg, case, plan, real, t0, t1, out / case,
                                          speed=speed, step_s=step_s, startup_s=startup_s,
                                          progress=progress)
            progress(f"{case}: done in {traces[case].wall_s:.0f} s")
    meta = {"site": cfg.site.id, "day": day.isoformat(), "timezone": str(cfg.tz),
            "start_local": t0.astimezone(cfg.tz).isoformat(), "hours": hours,
            "step_s": step_s, "period_s": cfg.realtime.period_s,
            "speed": "max" if speed is None else speed,
            "ev_replay": real.replayed,
            "ev_sessions": {k: len(v) for k, v in real.sessions.items()}}
    return write_outputs(out, cfg, plan, traces, meta)


def write_outputs(out: Path, cfg, plan: PlanMessage, traces: dict, meta: dict) -> dict:
    """``report.json``, ``traces.json``, ``report.md`` and the plots of ``traces`` (case ->
    :class:`CaseTrace`) into ``out``; returns the report (case -> metrics)."""
    report = {case: case_report(tr, plan) for case, tr in traces.items()}
    (out / "report.json").write_text(json.dumps({**report, "meta": meta}, indent=1))
    (out / "traces.json").write_text(json.dumps(
        {c: {"t": [x.isoformat() for x in tr.t], "p_gcp_kw": tr.p_gcp_kw, "soc": tr.soc,
             "evs": tr.evs, "solve_ms": tr.solve_ms} for c, tr in traces.items()}))
    from evdispatch.controller.commands import _hil_report

    _hil_report.write(out, cfg, plan, traces, report, meta)
    return report
