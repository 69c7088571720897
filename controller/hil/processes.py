"""Accelerated HIL runs (``evdispatch hil --speed N``): every part its own process.

A composition root, like :mod:`evdispatch.controller.hil.lockstep`: the site twin (every
device simulator and the plant, :func:`twin_main`, run as ``python -m`` of this module), one
``evdispatch driver ID`` process per device and the daemon (``evdispatch run --attach
--no-planner``) are started as child processes on loopback: Modbus TCP, CAN over socketcand
and C37.118 between twin and drivers, zenoh (multicast off, explicit endpoints) between
drivers and daemon. They share one clock, built in each process from ``$EVDISPATCH_CLOCK``
(:func:`evdispatch.clock.clock_from_env`): simulated time ``t0 + speed * (wall - epoch)``,
held at ``t0`` until the epoch, which the run writes into the clock's epoch file once every
child is ready (the twin serves, the daemon's bus listens, each driver has subscribed to its
command key).

The twin steps the plant on a grid of ``step_s`` simulated seconds and records the plant's
truth at each step (the trace of the report); the daemon records its cycles in its store
(SQLite), from which the run reads the solver statistics. Results depend on how fast the
machine keeps up: a cycle that is late or a device whose data is stale shows in the
fallbacks and events; ``--speed max`` (lock-step, in one process) does not.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

from evdispatch.bus import Bus, joining_config, keys
from evdispatch.clock import CLOCK_ENV, SimClock, clock_from_env, sleep_or_stop
from evdispatch.controller.hil.lockstep import CASES, case_devices, loopback_config
from evdispatch.controller.hil.realization import Realization, day_profiles
from evdispatch.controller.hil.trace import CaseTrace, record_departures, sample
from evdispatch.controller.store import Store
from evdispatch.errors import EvDispatchError
from evdispatch.messages import PlanMessage

log = logging.getLogger(__name__)

#: Wall seconds of delay a loaded machine may add to a message: at ``--speed N`` data count
#: stale, and a converter's or charger's heartbeat watchdog trips, only after ``N`` times
#: this many simulated seconds (or the configured time when longer).
STALE_WALL_S = 1.5
#: Wall seconds from the epoch's writing to the start of the clock, so that every child has
#: read it before simulated time moves.
EPOCH_LEAD_S = 0.2
#: Longest wait for a child to stop after SIGTERM before it is killed [s, wall clock].
STOP_WAIT_S = 8.0


# --------------------------------------------------------------------------- the twin child


async def _twin(args) -> int:
    import numpy as np

    from evdispatch.controller.config import load_config
    from evdispatch.paths import data_dir
    from evdispatch.physics.network import build_network
    from evdispatch.sim_devices.ev_session import SimSession
    from evdispatch.sim_devices.site import SiteTwin

    clock = clock_from_env()
    if clock is None:
        print(f"hil twin: ${CLOCK_ENV} is not set", file=sys.stderr)
        return 2
    cfg = load_config(args.config)
    day = dt.date.fromisoformat(args.day)
    profiles = day_profiles(cfg, day, data_dir=data_dir())
    sessions = {k: [SimSession.from_any(r) for r in v] for k, v in json.loads(Path(args.sessions).read_text())
                .items()}
    twin = SiteTwin(cfg, clock, profiles, sessions)
    ampacity = np.asarray(build_network(cfg).ampacity_a, dtype=float)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    trace = CaseTrace(args.case)
    extra = {"p_parts_kw": [], "losses_kw": [], "ev_plugs": []}
    step_s, n_steps = float(args.step_s), int(args.steps)
    extra["limits"] = []  # per accepted limit: [received, valid for] [s, simulated]
    for sim in twin.evcs.values():
        def on_limit(plug_id, limit_kw, sim=sim):
            until = sim.plug(plug_id).limit_until
            if limit_kw is not None and until is not None:
                extra["limits"].append([clock.elapsed_s(),
                                        (until - clock.now()).total_seconds()])
        sim.on_limit.append(on_limit)

    def take(k: int) -> None:
        sample(twin, trace, ampacity)
        st = twin.plant.state
        extra["p_parts_kw"].append({rid: float(p) for rid, p in st.parts_kw.items()})
        extra["losses_kw"].append(float(st.losses_kw))
        extra["ev_plugs"].append({f"{sid}/{p.plug_id}": [float(p.p_kw), float(
            sim.limit_in_force(p))] for sid, sim in twin.evcs.items() for p in sim.plugs})

    try:
        await twin.start(plant=False)  # this loop steps the plant, on the clock's grid
        twin.plant.step(0.0, step_devices=False)
        take(0)
        print("READY", flush=True)
        k = 0
        while k < n_steps and not stop.is_set():
            due = (k + 1) * step_s
            if await sleep_or_stop(clock.sleep, due - clock.elapsed_s(), stop):
                break
            # Late (a loaded machine): catch up step by step, so every step is step_s long.
            while k < n_steps and clock.elapsed_s() >= (k + 1) * step_s - 1e-9:
                t_next = clock.start + dt.timedelta(seconds=(k + 1) * step_s)
                record_departures(twin, t_next, trace)
                twin.plant.step(step_s, at=t_next)
                k += 1
                take(k)
        out = {**trace.to_json(),
               "counters": {rid: dict(sim.counters) for group in (twin.evcs, twin.bess)
                            for rid, sim in group.items()},
               "steps": k, **extra}
        tmp = Path(args.trace).with_suffix(".tmp")
        tmp.write_text(json.dumps(out))
        tmp.replace(args.trace)
        print("DONE", flush=True)
        await stop.wait()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await twin.stop()
    return 0


def twin_main(argv=None) -> int:
    """Entry point of the twin child (``python -m evdispatch.controller.hil.processes``)."""
    p = argparse.ArgumentParser(prog="hil-twin")
    p.add_argument("--config", required=True)
    p.add_argument("--case", required=True)
    p.add_argument("--day", required=True)
    p.add_argument("--sessions", required=True)
    p.add_argument("--step-s", required=True, type=float)
    p.add_argument("--steps", required=True, type=int)
    p.add_argument("--trace", required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="twin %(levelname)s %(name)s: %(message)s")
    return asyncio.run(_twin(args))


# --------------------------------------------------------------------------- the runner


def write_site(cfg, path: Path) -> Path:
    """``cfg`` as a self-contained YAML file at ``path`` (device files as absolute paths,
    ``models`` beside it linked to the site's), for the child processes."""
    raw = cfg.model_dump(mode="json", by_alias=True, exclude_none=True)
    if getattr(cfg, "web", None) is None:
        raw["web"] = None  # off (an absent section means the default page)
    for dev in raw["devices"]:
        for key in ("registers", "dbc"):
            if key in dev:
                dev[key] = str(cfg.resolve(dev[key]))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    link = path.parent / "models"
    if not link.exists():
        link.symlink_to(Path(cfg.models_dir).resolve(), target_is_directory=True)
    return path


def speed_config(cfg, step_s: float, speed: float):
    """:func:`loopback_config` for an accelerated run: data stale, and a converter's or
    charger's heartbeat watchdog tripped, only after ``speed * STALE_WALL_S`` simulated
    seconds (at least as :func:`loopback_config` sets them): at ``--speed 60`` the 5-s
    watchdog would be 83 ms of wall time, and a charger's 30-s fail-safe 0.5 s, less than a
    loaded machine may stall a process."""
    new = loopback_config(cfg, step_s)
    tolerance_s = speed * STALE_WALL_S
    stale = max(new.realtime.stale_after_s, tolerance_s)
    devices = [d.model_copy(update={"heartbeat_timeout_s": max(d.heartbeat_timeout_s,
                                                               tolerance_s)})
               if "heartbeat_timeout_s" in type(d).model_fields else d for d in new.devices]
    stations = [st.model_copy(update={"failsafe_timeout_s": max(st.failsafe_timeout_s,
                                                                tolerance_s)})
                for st in new.resources.evcs]
    out = new.model_copy(update={
        "devices": devices,
        "resources": new.resources.model_copy(update={"evcs": stations}),
        "realtime": new.realtime.model_copy(update={"stale_after_s": stale})})
    out._path = cfg.path
    return out


def _port_open(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


class Children:
    """Child processes of one case: started with a log file each (``folder/<name>.log``),
    stopped with SIGTERM then, after ``stop_wait_s`` [s, wall clock], SIGKILL; every one is
    waited for."""

    def __init__(self, folder: Path, env: dict, stop_wait_s: float = STOP_WAIT_S):
        self.folder = folder
        self.env = env
        self.stop_wait_s = float(stop_wait_s)
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log_f = open(self.folder / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop()
        self._logs.append(log_f)
        proc = subprocess.Popen(argv, stdout=log_f, stderr=subprocess.STDOUT, env=self.env,
                                start_new_session=True)
        self.procs[name] = proc
        return proc

    def failed(self) -> str | None:
        """The first child that has exited (name and code), else None."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                return f"{name} exited {p.returncode} (see {self.folder / (name + '.log')})"
        return None

    def log_text(self, name: str) -> str:
        with contextlib.suppress(OSError):
            return (self.folder / f"{name}.log").read_text(errors="replace")
        return ""

    def stop(self, order: list[str] | None = None) -> dict[str, int]:
        """SIGTERM every child (in ``order`` first), wait, SIGKILL the stragglers; returns
        the exit codes."""
        names = [n for n in (order or []) if n in self.procs]
        names += [n for n in self.procs if n not in names]
        for n in names:
            p = self.procs[n]
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        codes = {}
        deadline = time.monotonic() + self.stop_wait_s
        for n in names:
            p = self.procs[n]
            try:
                codes[n] = p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop after SIGTERM: killed", n)
                p.kill()
                codes[n] = p.wait()
        for f in self._logs:
            f.close()
        return codes


def run_case_procs(cfg, case: str, plan: PlanMessage | None, real: Realization,
                   t0: dt.datetime, t1: dt.datetime, folder: Path, *, speed: float,
                   step_s: float = 5.0, startup_s: float = 60.0, progress=None) -> CaseTrace:
    """Run one case from ``t0`` to ``t1`` at ``speed`` with every part its own process.

    ``no_control``: the twin only; ``bess``: the daemon and every driver but the chargers';
    ``bess_evcs``: everything. Raises :class:`~evdispatch.errors.EvDispatchError` when a
    child fails or is not ready within ``startup_s`` wall seconds. ``trace.procs`` holds the
    children's pids and exit codes and the daemon's events; ``trace.extra`` the plant's
    injections, losses, EV plugs, device counters and the limits the chargers received.
    """
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; expected one of {CASES}")
    period_s = float(cfg.realtime.period_s)
    if period_s % step_s:
        raise ValueError(f"step_s={step_s} must divide realtime.period_s={period_s}")
    folder.mkdir(parents=True, exist_ok=True)
    for f in folder.glob("store.db*"):
        f.unlink()
    trace_path = folder / "trace.json"
    trace_path.unlink(missing_ok=True)
    lcfg = speed_config(cfg, step_s, speed)
    site = write_site(lcfg, folder / "site.yaml")
    (folder / "sessions.json").write_text(json.dumps(
        {k: [x.to_dict() for x in v] for k, v in real.sessions.items()}))
    db = folder / "store.db"
    if plan is not None and case != "no_control":
        store = Store(db, lcfg.realtime.retention_days, now=lambda: t0)
        store.put_plan(plan)
        store.close()
    n_steps = int(round((t1 - t0).total_seconds() / step_s))
    epoch_file = folder / "epoch"
    epoch_file.unlink(missing_ok=True)
    clock = SimClock(speed=speed, start=t0, epoch_file=epoch_file)
    ready_by = time.monotonic() + startup_s
    env = {**os.environ, CLOCK_ENV: clock.spec(), "PYTHONUNBUFFERED": "1"}
    kids = Children(folder, env)
    py = [sys.executable, "-m"]
    endpoint = lcfg.bus.zenoh.listen[0]
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    devices = case_devices(lcfg, case)
    wall0 = time.perf_counter()
    trace = CaseTrace(case)
    ready_s = None
    try:
        kids.start("twin", [*py, "evdispatch.controller.hil.processes", "--config",
                            str(site), "--case", case, "--day", t0.astimezone(cfg.tz).date().isoformat(),
                            "--sessions", str(folder / "sessions.json"), "--step-s",
                            str(step_s), "--steps", str(n_steps), "--trace", str(trace_path)])
        if case != "no_control":
            # the controller knows only the devices of its case: in ``bess`` no charger
            daemon_site = write_site(lcfg.model_copy(update={"devices": devices}),
                                     folder / "daemon.yaml")
            kids.start("daemon", [*py, "evdispatch", "run", "--config", str(daemon_site),
                                  "--db", str(db), "--attach", "--no-planner"])
        _wait(lambda: "READY" in kids.log_text("twin"), kids, ready_by, "the twin")
        if case != "no_control":
            _wait(lambda: _port_open(host, int(port)), kids, ready_by, "the daemon's bus")
            for d in devices:
                kids.start(f"driver-{d.id}", [*py, "evdispatch", "driver", d.id, "--config",
                                              str(site), "--connect", endpoint])
            with Bus.open(joining_config(lcfg.bus, connect=[endpoint])) as probe:
                # A driver is up once its subscription to its command key reaches the mesh.
                cmd_keys = [keys.cmd(probe.prefix, d.id) for d in devices]
                _wait(lambda: all(probe.has_subscribers(k) for k in cmd_keys), kids, ready_by,
                      "the drivers")
        ready_s = round(startup_s - (ready_by - time.monotonic()), 2)
        clock.set_epoch(time.time() + EPOCH_LEAD_S)
        if progress is not None:
            progress(f"{case}: {len(kids.procs)} processes ready in {ready_s:.1f} s")
        t_end = clock.epoch + (t1 - t0).total_seconds() / speed
        next_report_s = 3600.0
        while not trace_path.exists():
            if progress is not None and clock.elapsed_s() >= next_report_s:
                progress(f"{case}: {clock.now().astimezone(cfg.tz):%H:%M}, "
                         f"{time.perf_counter() - wall0:.0f} s")
                next_report_s += 3600.0
            bad = kids.failed()
            if bad:
                raise EvDispatchError(f"HIL {case}: {bad}")
            if time.time() > t_end + 60.0:
                raise EvDispatchError(f"HIL {case}: the twin did not finish the window")
            time.sleep(0.1)
    finally:
        pids = {n: p.pid for n, p in kids.procs.items()}
        codes = kids.stop(order=[n for n in kids.procs if n.startswith("driver")]
                          + ["daemon", "twin"])
    trace.procs = {"pids": pids, "exit_codes": codes, "ready_s": ready_s}
    data = json.loads(trace_path.read_text())
    trace.take_json(data)
    trace.extra = {k: data[k] for k in ("p_parts_kw", "losses_kw", "ev_plugs", "counters",
                                        "limits")}
    if case != "no_control":
        _read_store(db, t0, t1, trace)
    trace.wall_s = time.perf_counter() - wall0
    return trace


def _wait(cond, kids: Children, ready_by: float, what: str) -> None:
    """Wait until ``cond()``; raise if a child dies or ``ready_by`` (monotonic) passes."""
    while not cond():
        bad = kids.failed()
        if bad:
            raise EvDispatchError(f"HIL: {bad} while waiting for {what}")
        if time.monotonic() > ready_by:
            raise EvDispatchError(f"HIL: {what} not ready within the start-up time; "
                                  "raise --startup-s")
        time.sleep(0.05)


def _read_store(db: Path, t0: dt.datetime, t1: dt.datetime, trace: CaseTrace) -> None:
    """Cycles, fallbacks and solve times of the daemon over ``(t0, t1]`` from its store."""
    eps = 1e-6  # the store's ranges are half-open the other way round
    with Store(db, retention_days=1e6) as store:  # a reader: never prune a run's rows
        rows = store.solver_stats(t0.timestamp() + eps, t1.timestamp() + eps, limit=10**7)
        events = store.events(since=t0.timestamp() - eps, until=t1.timestamp() + eps,
                              limit=10**6)
    trace.procs["events"] = [[e["ts"], e["kind"], e["component"], e["reason"]]
                             for e in reversed(events)]
    trace.cycles = len(rows)
    trace.fallbacks = sum(r["fallback"] for r in rows)
    trace.solve_ms = [1e3 * r["solve_s"] for r in rows if not r["fallback"]]


if __name__ == "__main__":
    sys.exit(twin_main())
