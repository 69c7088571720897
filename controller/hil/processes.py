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
#: The fault kinds a ``--speed N`` run injects: a real SIGKILL of the daemon's process group,
#: restarted by :class:`DaemonSupervisor`. The others go through the simulators' own
#: interfaces, which only the lock-step run (one process) reaches.
SPEED_FAULT_KINDS = ("controller_kill",)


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

    from evdispatch.controller.hil.faults import station_at_failsafe

    extra["at_failsafe"] = []  # per step: the stations on their fail-safe, converters disabled

    def take(k: int) -> None:
        sample(twin, trace, ampacity)
        extra["at_failsafe"].append(
            [sid for sid, sim in twin.evcs.items() if station_at_failsafe(sim)]
            + [bid for bid, sim in twin.bess.items() if not sim.enabled])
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

    def start(self, name: str, argv: list[str], env: dict | None = None) -> subprocess.Popen:
        """Start ``name`` (a restart of the same name appends to its log)."""
        log_f = open(self.folder / f"{name}.log", "ab")  # noqa: SIM115 - closed in stop()
        self._logs.append(log_f)
        proc = subprocess.Popen(argv, stdout=log_f, stderr=subprocess.STDOUT,
                                env=env or self.env, start_new_session=True)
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


class NotifySocket:
    """systemd's ``$NOTIFY_SOCKET`` for the daemon: a datagram socket in the run's folder,
    each message kept with its arrival on the shared clock (``READY=1``, ``WATCHDOG=1``,
    ``STATUS=...``)."""

    def __init__(self, path: Path, clock: SimClock):
        path.unlink(missing_ok=True)
        self.path = path
        self.clock = clock
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setblocking(False)
        self.messages: list[tuple[dt.datetime, str]] = []

    def drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return
            self.messages.append((self.clock.now(), data.decode(errors="replace")))

    def first(self, line: str, after: dt.datetime) -> dt.datetime | None:
        """When a message holding ``line`` (``READY=1``) first came at or after ``after``."""
        return next((t for t, m in self.messages if t >= after and line in m.split("\n")),
                    None)

    def close(self) -> None:
        self.sock.close()
        self.path.unlink(missing_ok=True)


class DaemonSupervisor:
    """The scheduled ``controller_kill`` faults of a ``--speed N`` run, as a systemd unit with
    ``Restart=on-failure``, ``RestartSec=`` the fault's duration and the default
    ``KillMode=control-group`` would see them: SIGKILL of the daemon's process group (the
    daemon and its solver process, no shutdown path), the exit seen, and the same command
    started again after ``duration_s`` simulated seconds on the same store. The daemon
    speaks to the supervisor's :class:`NotifySocket`, so READY is its datagram.

    :meth:`poll` runs in the runner's wait loop; :meth:`results` measures each kill from the
    twin's trace (each station's fail-safe, each converter's watchdog state) and the store,
    as :class:`~evdispatch.controller.hil.faults.FaultRunner` does in lock-step."""

    def __init__(self, schedule, cfg, day: dt.date, kids: Children, argv: list[str],
                 clock: SimClock, notify: NotifySocket, devices: set[str], speed: float):
        from evdispatch.controller.hil.faults import fault_start

        self.kids, self.argv, self.clock, self.notify = kids, argv, clock, notify
        self.cfg, self.devices, self.speed = cfg, devices, float(speed)
        self.env = {**kids.env, "NOTIFY_SOCKET": str(notify.path)}
        self.kills = sorted(({"start": fault_start(f, day, cfg.tz), "duration_s":
                              float(f.duration_s), "state": "pending"}
                             for f in schedule.faults if f.kind == "controller_kill"),
                            key=lambda k: k["start"])
        #: per kill: the killed daemon's pid and exit code
        self.killed: list[dict] = []

    def start(self) -> subprocess.Popen:
        return self.kids.start("daemon", self.argv, env=self.env)

    @property
    def down(self) -> bool:
        """Whether the daemon is dead and its restart pending (its exit is no failure)."""
        return any(k["state"] == "dead" for k in self.kills)

    def poll(self) -> None:
        self.notify.drain()
        now = self.clock.now()
        for k in self.kills:
            if k["state"] == "pending" and now >= k["start"]:
                proc = self.kids.procs.pop("daemon")
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                code = proc.wait()
                k.update(state="dead", killed_at=now, wall_killed=time.monotonic())
                self.killed.append({"pid": proc.pid, "exit_code": code})
                log.warning("fault: controller_kill, daemon pid %d killed at %s", proc.pid, now)
            elif k["state"] == "dead" and (now - k["start"]).total_seconds() >= k["duration_s"]:
                self.start()
                k.update(state="restarted", restarted_at=self.clock.now(),
                         wall_restarted=time.monotonic(),
                         wall_down_s=time.monotonic() - k["wall_killed"])

    def results(self, twin_trace: dict, db: Path) -> list[dict]:
        from evdispatch.controller.hil.faults import _FALLBACK, corrupt_rows, store_gap_s

        t = [dt.datetime.fromisoformat(x) for x in twin_trace["t"]]
        at_failsafe = twin_trace["at_failsafe"]
        stations = [st.id for st in self.cfg.resources.evcs if st.id in self.devices]
        converters = [b.id for b in self.cfg.resources.bess if b.id in self.devices]
        events = _store_events(db)
        out = []
        for k in self.kills:
            start = k["start"]
            end = start + dt.timedelta(seconds=k["duration_s"])
            restart = k.get("restarted_at")
            seen: dict[str, float] = {}
            for ti, ids in zip(t, at_failsafe, strict=True):
                if start <= ti <= (restart or t[-1]):
                    for dev in ids:
                        seen.setdefault(dev, (ti - start).total_seconds())
            ready = self.notify.first("READY=1", restart) if restart else None
            first = min(seen.values(), default=None)
            timeouts = {st.id: float(st.failsafe_timeout_s) for st in self.cfg.resources.evcs
                        if st.id in stations}
            r = {"kind": "controller_kill", "target": None, "start": start.isoformat(),
                 "end": end.isoformat() if restart else None, "duration_s": k["duration_s"],
                 "detected_s": first, "detected_by": "devices at their fail-safe"
                 if first is not None else "",
                 "recovered_s": None if ready is None else
                 round((ready - end).total_seconds(), 1),
                 "recovered_at": None if ready is None else ready.isoformat(),
                 "recovered_by": "new daemon READY=1 on $NOTIFY_SOCKET" if ready else "",
                 "fallback": [_FALLBACK["controller_kill"]],
                 "failsafe_after_s": {s_: seen[s_] for s_ in stations if s_ in seen},
                 "watchdog_after_s": {b: seen[b] for b in converters if b in seen},
                 "failsafe_timeout_s": timeouts,
                 # slack: the plant step that sees it, and the wall time the drivers take to
                 # see the token go (zenoh), which the clock's speed stretches
                 "every_charger_at_failsafe_in_time": all(
                     s_ in seen and seen[s_] <= timeouts[s_] + 2 * _step_s(t)
                     + self.speed * STALE_WALL_S for s_ in stations),
                 "every_converter_at_watchdog": all(b in seen for b in converters),
                 "ready_s": None if ready is None or restart is None else
                 round((ready - restart).total_seconds(), 1),
                 # the new process's start-up, imports included, in wall seconds (the READY
                 # of a daemon restarted by systemd at real time)
                 "ready_wall_s": None if ready is None or restart is None else
                 round((ready - restart).total_seconds() / self.speed, 2),
                 "wall_down_s": round(k.get("wall_down_s", float("nan")), 2),
                 "restart_events": [{"t": e[0].isoformat(), "kind": e[1], "reason": e[3]}
                                    for e in events if restart is not None and e[0] >= restart
                                    and e[1] in ("daemon", "plan")][:10]}
            gap = store_gap_s(db, start - dt.timedelta(seconds=60),
                              (ready or end) + dt.timedelta(seconds=60))
            r["store_gap_s"] = gap
            # the new process's start-up (imports, bus, first reads) runs at the clock's
            # speed and is part of the gap, as are the rows the kill took before their
            # commit (at most the store's commit period, in wall seconds)
            r["store_gap_ok"] = gap is not None and ready is not None and \
                gap <= k["duration_s"] + (ready - end).total_seconds() + _step_s(t) \
                + self.speed * (Store.COMMIT_S + 1.0)
            r["corrupt_rows"] = corrupt_rows(db)
            out.append(r)
        return out


def _step_s(t: list[dt.datetime]) -> float:
    return (t[1] - t[0]).total_seconds() if len(t) > 1 else 0.0


def _store_events(db: Path) -> list[tuple[dt.datetime, str, str, str]]:
    with Store(db, retention_days=1e6) as store:  # a reader: never prune a run's rows
        rows = store.events(since=0.0, until=1e12, limit=10**6)
    return sorted((dt.datetime.fromtimestamp(e["t_s"], dt.UTC), e["kind"], e["component"],
                   e["reason"]) for e in rows)


def run_case_procs(cfg, case: str, plan: PlanMessage | None, real: Realization,
                   t0: dt.datetime, t1: dt.datetime, folder: Path, *, speed: float,
                   step_s: float = 5.0, startup_s: float = 60.0, progress=None,
                   faults=None) -> CaseTrace:
    """Run one case from ``t0`` to ``t1`` at ``speed`` with every part its own process.

    ``no_control``: the twin only; ``bess``: the daemon and every driver but the chargers';
    ``bess_evcs``: everything. Raises :class:`~evdispatch.errors.EvDispatchError` when a
    child fails or is not ready within ``startup_s`` wall seconds. ``trace.procs`` holds the
    children's pids and exit codes and the daemon's events; ``trace.extra`` the plant's
    injections, losses, EV plugs, device counters and the limits the chargers received.

    ``faults``: a schedule of ``controller_kill`` faults only (:data:`SPEED_FAULT_KINDS`),
    applied by a :class:`DaemonSupervisor` in a controlled case; measured in
    ``trace.extra["faults"]``.
    """
    if faults is not None:
        other = sorted({f.kind for f in faults.faults} - set(SPEED_FAULT_KINDS))
        if other:
            raise ValueError(f"at --speed N only {', '.join(SPEED_FAULT_KINDS)} is injected; "
                             f"{', '.join(other)} run in lock-step (--speed max)")
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; expected one of {CASES}")
    period_s = float(cfg.realtime.period_s)
    if period_s % step_s:
        raise ValueError(f"step_s={step_s} must divide realtime.period_s={period_s}")
    folder.mkdir(parents=True, exist_ok=True)
    for f in [*folder.glob("store.db*"), *folder.glob("*.log")]:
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
    kills = notify = None
    try:
        kids.start("twin", [*py, "evdispatch.controller.hil.processes", "--config",
                            str(site), "--case", case, "--day", t0.astimezone(cfg.tz).date().isoformat(),
                            "--sessions", str(folder / "sessions.json"), "--step-s",
                            str(step_s), "--steps", str(n_steps), "--trace", str(trace_path)])
        if case != "no_control":
            # the controller knows only the devices of its case: in ``bess`` no charger
            daemon_site = write_site(lcfg.model_copy(update={"devices": devices}),
                                     folder / "daemon.yaml")
            argv = [*py, "evdispatch", "run", "--config", str(daemon_site), "--db", str(db),
                    "--attach", "--no-planner"]
            if faults is not None:
                notify = NotifySocket(folder / "notify.sock", clock)
                kills = DaemonSupervisor(faults, lcfg, t0.astimezone(cfg.tz).date(), kids,
                                         argv, clock, notify, {d.id for d in devices}, speed)
                kills.start()
            else:
                kids.start("daemon", argv)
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
            if kills is not None:
                kills.poll()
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
        if notify is not None:
            notify.drain()
            notify.close()
    trace.procs = {"pids": pids, "exit_codes": codes, "ready_s": ready_s}
    data = json.loads(trace_path.read_text())
    trace.take_json(data)
    trace.extra = {k: data[k] for k in ("p_parts_kw", "losses_kw", "ev_plugs", "counters",
                                        "limits")}
    if kills is not None:
        trace.procs["killed"] = kills.killed
        trace.extra["faults"] = kills.results(data, db)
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
