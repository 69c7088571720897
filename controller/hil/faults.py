"""Scheduled faults of a HIL run (``evdispatch hil --faults FILE``): the schedule, its
injection through the simulators' own interfaces and what each fault did to the loop.

A schedule is a YAML file checked like the site file (every problem with its YAML path)::

    faults:
      - {kind: device_reboot, target: BESS1, at: "11:00", duration_s: 120}
      - {kind: pmu_gross_error, target: PMU-B02, at: "13:00", duration_s: 300,
         channel: v, error_pct: 5}

``at`` is a local time of the run's day. The kinds:

- ``device_reboot``: a converter or charging station powers off (its connections drop and
  new ones are refused), forgets its set-points, and comes back after ``duration_s``;
- ``link_down``: the device's connection drops and is refused for ``duration_s``, its
  state kept (Modbus server, the station's socketcand server, the OCPP charge points, the
  C37.118 server);
- ``pmu_gross_error``: one channel (``v`` or ``i``) of a PMU off by ``error_pct`` %;
- ``pmu_silent``: a PMU stops streaming (its connection stays open);
- ``bad_frames``: ``count`` malformed frames on a PMU's stream;
- ``controller_kill``: the daemon dies without its shutdown path and a supervisor (like
  systemd's ``Restart=on-failure``) starts a new one after ``duration_s``;
- ``planner_crash``: the planner of tomorrow's plan fails (the daemon plans at
  ``dayahead.run_at``; the next day then runs on the BESS-only hold);
- ``clock_step``: the daemon's clock jumps by ``step_s`` (as after an NTP correction).

In lock-step (``--speed max``) the daemon is a task of the run's process: a
``controller_kill`` cuts its bus first (so nothing of its shutdown reaches a device, as
after SIGKILL) and then cancels it; the store is closed as a task's cleanup closes it,
which a real SIGKILL would not do (its last second of rows may be lost).

:class:`FaultRunner` applies a schedule to one case and measures each fault
(:meth:`FaultRunner.results`): seconds to detection (from the fault's start: an event of
the daemon, a driver's health, the estimator's bad-data removal, a device's fail-safe),
seconds to recovery (from the fault's end: the device's data valid again and its set-point
re-asserted, or the new daemon READY), the fallback taken, and the tracking error and
plant limit violations while it lasted (:func:`fault_metrics`).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import time
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from evdispatch.errors import ConfigError
from evdispatch.messages import DeviceKind

log = logging.getLogger(__name__)

KINDS = ("device_reboot", "link_down", "pmu_gross_error", "pmu_silent", "bad_frames",
         "controller_kill", "planner_crash", "clock_step")
#: Kinds with a device target, and which device families each accepts.
DEVICE_KINDS = {"device_reboot": (DeviceKind.BESS, DeviceKind.EVCS),
                "link_down": (DeviceKind.BESS, DeviceKind.EVCS, DeviceKind.PMU),
                "pmu_gross_error": (DeviceKind.PMU,), "pmu_silent": (DeviceKind.PMU,),
                "bad_frames": (DeviceKind.PMU,)}
#: Kinds that last ``duration_s``.
TIMED = ("device_reboot", "link_down", "pmu_gross_error", "pmu_silent", "controller_kill")
#: Kinds that need the daemon (not injected in the ``no_control`` case).
CONTROLLER_KINDS = ("controller_kill", "planner_crash", "clock_step")


class Fault(BaseModel):
    """One scheduled fault (see the module docstring)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal[KINDS]  # type: ignore[valid-type]
    at: dt.time
    target: str | None = None
    duration_s: float | None = Field(default=None, gt=0)
    channel: Literal["v", "i"] = "v"
    error_pct: float | None = None
    count: int | None = Field(default=None, gt=0)
    step_s: float | None = None


class FaultSchedule(BaseModel):
    """The ``faults`` list of a schedule file."""

    model_config = ConfigDict(extra="forbid")

    faults: list[Fault] = Field(default_factory=list)


def parse_faults(raw, cfg, source: str | None = None) -> FaultSchedule:
    """Validate a parsed schedule against the site ``cfg``; raises :class:`ConfigError` with
    every problem and its YAML path."""
    from evdispatch.controller.config import _format_pydantic

    if not isinstance(raw, dict):
        raise ConfigError(["<root>: expected a mapping with key faults"], source)
    problems: list[str] = []
    sched = None
    try:
        sched = FaultSchedule.model_validate(raw)
    except ValidationError as exc:
        problems.extend(_format_pydantic(exc))
    kinds = {d.id: d.kind for d in cfg.devices}
    for i, f in enumerate(raw.get("faults") or []):
        if not isinstance(f, dict):
            continue
        kind, path = f.get("kind"), f"faults[{i}]"
        if kind in DEVICE_KINDS:
            target = f.get("target")
            if target is None:
                problems.append(f"{path}.target: missing required key for {kind}")
            elif target not in kinds:
                problems.append(f"{path}.target: no device {target!r} in the site (known: "
                                f"{', '.join(sorted(kinds))})")
            elif kinds[target] not in DEVICE_KINDS[kind]:
                problems.append(f"{path}.target: {kind} needs a "
                                f"{' or '.join(k.value for k in DEVICE_KINDS[kind])} device, "
                                f"{target!r} is a {kinds[target].value}")
        elif kind in KINDS and f.get("target") is not None:
            problems.append(f"{path}.target: {kind} takes no target")
        if kind in TIMED and f.get("duration_s") is None:
            problems.append(f"{path}.duration_s: missing required key for {kind}")
        if kind == "pmu_gross_error" and f.get("error_pct") is None:
            problems.append(f"{path}.error_pct: missing required key for {kind}")
        if kind == "pmu_gross_error" and f.get("error_pct") == 0:
            problems.append(f"{path}.error_pct: must not be 0")
        if kind == "bad_frames" and f.get("count") is None:
            problems.append(f"{path}.count: missing required key for {kind}")
        if kind == "clock_step" and not f.get("step_s"):
            problems.append(f"{path}.step_s: a jump of the clock != 0 [s] is required")
    if problems:
        raise ConfigError(list(dict.fromkeys(problems)), source)
    assert sched is not None
    return sched


def load_faults(path, cfg) -> FaultSchedule:
    """Read and check a schedule file (exit 2 on any problem, like the site file)."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError([f"<root>: cannot read {path}: {exc}"], str(path)) from None
    return parse_faults(raw, cfg, str(path))


# --------------------------------------------------------------------------- the kill


def station_at_failsafe(sim) -> bool:
    """Whether a station simulator runs on its own fail-safe (a CAN station's flag; an OCPP
    charge point's limit in force no higher than its TxDefaultProfile, or the plug rating)."""
    at_failsafe = getattr(sim, "failsafe", None)
    if at_failsafe is not None:
        return bool(at_failsafe)
    return all(sim.limit_in_force(p) <= min(
        float(sim.failsafe_kw if sim.failsafe_kw is not None else p.p_max_kw),
        p.p_max_kw) + 1e-9 for p in sim.plugs)


def fault_start(f: Fault, day: dt.date, tz) -> dt.datetime:
    """A fault's ``at`` on the run's local day, in UTC."""
    return dt.datetime.combine(day, f.at, tzinfo=tz).astimezone(dt.UTC)


class SeverableBus:
    """The daemon's bus that a ``controller_kill`` can cut: afterwards it neither sends nor
    receives, as the bus of a killed process (the shared session itself stays open)."""

    def __init__(self, bus):
        self._bus = bus
        self.severed = False

    def publish(self, key, msg) -> None:
        if not self.severed:
            self._bus.publish(key, msg)

    def subscribe(self, key_expr, callback, expected=None):
        def cb(key, msg):
            if not self.severed:
                callback(key, msg)

        return self._bus.subscribe(key_expr, cb, expected=expected)

    def __getattr__(self, name):
        return getattr(self._bus, name)


# --------------------------------------------------------------------------- the runner


class _Active:
    """One fault of a run: its times and what was seen of it."""

    def __init__(self, spec: Fault, start: dt.datetime):
        self.spec = spec
        self.start = start
        self.end = start + dt.timedelta(seconds=spec.duration_s or 0.0)
        self.started = self.ended = False
        self.detected: dt.datetime | None = None
        self.detected_by = ""
        self.recovered: dt.datetime | None = None
        self.recovered_by = ""
        self.fallbacks: set[str] = set()
        self.marks: dict = {}
        self.extra: dict = {}

    @property
    def device(self) -> str | None:
        return self.spec.target


class FaultRunner:
    """Inject ``schedule`` into one lock-step case and measure each fault.

    Parameters
    ----------
    schedule : FaultSchedule
    cfg : SiteConfig
        The run's (loopback) configuration.
    day : date
        The local day the faults' ``at`` times belong to.
    twin : SiteTwin
    controlled : bool
        Whether the case runs the daemon (else only device faults are injected).
    devices : set of str
        The devices whose drivers run in the case.
    """

    def __init__(self, schedule: FaultSchedule, cfg, day: dt.date, twin, *,
                 controlled: bool, devices: set[str]):
        self.cfg = cfg
        self.twin = twin
        self.controlled = controlled
        self.devices = set(devices)
        self.faults = []
        for f in schedule.faults:
            if f.kind in CONTROLLER_KINDS and not controlled:
                continue
            self.faults.append(_Active(f, fault_start(f, day, cfg.tz)))
        self.faults.sort(key=lambda a: a.start)
        #: Set by :meth:`attach`: the lock-step run's hooks.
        self.ctl = None
        self.drivers: dict = {}
        self.status_lines: list[tuple[dt.datetime, str]] = []
        self._removed: list[str] = []
        #: (run's time, daemon's time) of every cycle.
        self.cycle_times: list[tuple[dt.datetime, dt.datetime]] = []

    # -- wiring ----------------------------------------------------------------------------

    def attach(self, ctl, drivers) -> None:
        """The run's daemon holder (``kill()``, ``restart()``, ``daemon``, ``gate``,
        ``fresh(dev)``) and its drivers by device id."""
        self.ctl = ctl
        self.drivers = {d.device_id: d for d in drivers}

    async def planner(self, config_path, cfg, day: dt.date):
        """The daemon's planner in a run with a ``planner_crash``: it fails (from the
        fault's time on; no plan is computed in a HIL run before it either)."""
        t = self.planner_fails_from()
        now = self._clock()
        if t is not None and now >= t:
            raise RuntimeError(f"planner process crashed (fault injected at {t:%H:%M} UTC)")
        raise RuntimeError("no planner in a HIL run")

    def needs_planner_hook(self) -> bool:
        return any(a.spec.kind == "planner_crash" for a in self.faults)

    def planner_fails_from(self) -> dt.datetime | None:
        """From when on the planner fails (the earliest ``planner_crash``)."""
        crashes = [a.start for a in self.faults if a.spec.kind == "planner_crash"]
        return min(crashes) if crashes else None

    def absent(self) -> set[str]:
        """Devices the lock-step barrier must not wait for: under a fault, or not yet back."""
        out = set()
        for a in self.faults:
            if a.device is None or not a.started:
                continue
            if a.spec.kind in ("device_reboot", "link_down", "pmu_silent", "bad_frames") \
                    and a.recovered is None:
                out.add(a.device)
                if a.spec.kind == "link_down" and "shared" in a.marks:
                    out.update(a.marks["shared"])
        return out

    def _clock(self) -> dt.datetime:
        return self.twin.clock.now()

    # -- injection ---------------------------------------------------------------------------

    async def tick(self) -> None:
        """After a plant step: start and end the faults whose time has come (then, once
        the step's data are in, :meth:`observe`)."""
        now = self._clock()
        for a in self.faults:
            if not a.started and now >= a.start:
                a.started = True
                log.warning("fault: %s %s at %s", a.spec.kind, a.device or "", now)
                await self._begin(a)
            if a.started and not a.ended and now >= a.end and self._burst_done(a):
                a.ended = True
                a.end = now if a.spec.kind == "bad_frames" else a.end
                await self._finish(a)

    def _burst_done(self, a: _Active) -> bool:
        if a.spec.kind != "bad_frames":
            return True
        return not self.twin.pmus[a.device]._faults

    def _sim(self, dev: str):
        t = self.twin
        return t.bess.get(dev) or t.evcs.get(dev) or t.pmus.get(dev)

    def _shared_server(self, dev: str):
        """The socketcand server of a CAN station and the other stations on it."""
        sim = self.twin.evcs.get(dev)
        server = getattr(sim, "server", None)
        if server is None:
            return None, []
        others = [sid for sid, s in self.twin.evcs.items()
                  if sid != dev and getattr(s, "server", None) is server]
        return server, others

    async def _begin(self, a: _Active) -> None:
        k, dev = a.spec.kind, a.device
        sim = self._sim(dev) if dev else None
        drv = self.drivers.get(dev)
        if drv is not None:
            a.marks["applied"] = drv.counters.get("setpoints_applied", 0)
            a.marks["bad_frames"] = drv.counters.get("bad_frames", 0)
        if k == "device_reboot":
            await sim.power_off(reboot=True)
        elif k == "link_down":
            server, others = self._shared_server(dev)
            if server is not None:  # a CAN station: its socketcand server goes down
                a.marks["shared"] = others
                a.extra["also_down"] = others
                await server.stop()
            else:
                await sim.power_off(reboot=False)
        elif k == "pmu_gross_error":
            sim.gross_error_pct = {a.spec.channel: float(a.spec.error_pct)}
        elif k == "pmu_silent":
            sim.silent = True
        elif k == "bad_frames":
            sim.inject("garbage", int(a.spec.count))
        elif k == "controller_kill":
            a.marks["killed_at_mono"] = time.monotonic()
            await self.ctl.kill()
        elif k == "clock_step":
            self.ctl.gate.offset_s += float(a.spec.step_s)
            a.detected = self._clock()
            a.detected_by = "injected (the daemon does not detect a step of its clock)"

    async def _finish(self, a: _Active) -> None:
        k, dev = a.spec.kind, a.device
        sim = self._sim(dev) if dev else None
        a.marks["end_mono"] = time.monotonic()
        drv = self.drivers.get(dev)
        if drv is not None:
            a.marks["applied_end"] = drv.counters.get("setpoints_applied", 0)
        if k == "device_reboot":
            if hasattr(sim, "power_on"):
                await sim.power_on()
            else:
                await sim.start()
        elif k == "link_down":
            server, _ = self._shared_server(dev)
            if server is not None:
                await server.start()
            elif hasattr(sim, "power_on"):
                await sim.power_on()
            else:
                await sim.start()
        elif k == "pmu_gross_error":
            sim.gross_error_pct = {}
        elif k == "pmu_silent":
            sim.silent = False
        elif k == "controller_kill":
            a.extra.update(self._kill_states(a))
            await self.ctl.restart()
            a.marks["restart"] = self._clock()

    # -- detection and recovery ----------------------------------------------------------------

    def observe(self) -> None:
        """Look for each fault's detection and recovery in the step's data."""
        now = self._clock()
        for a in self.faults:
            if not a.started or a.recovered is not None:
                continue
            k, dev = a.spec.kind, a.device
            drv = self.drivers.get(dev)
            if a.detected is None and drv is not None and drv.status != "ok" and \
                    k in ("device_reboot", "link_down", "pmu_silent"):
                a.detected, a.detected_by = now, f"driver health {drv.status}"
            if k == "bad_frames" and a.detected is None and drv is not None and \
                    drv.counters.get("bad_frames", 0) > a.marks.get("bad_frames", 0):
                a.detected, a.detected_by = now, "driver counted bad frames"
            if k == "controller_kill" and not a.ended:
                self._kill_watch(a, now)
            if not a.ended:
                continue
            if k == "controller_kill":
                d = self.ctl.daemon
                if d is not None and d.ready and a.recovered is None:
                    a.recovered, a.recovered_by = now, "new daemon READY"
                continue
            if k in ("device_reboot", "link_down", "pmu_silent", "bad_frames"):
                back = self.ctl is None or self.ctl.fresh(dev)
                for other in a.marks.get("shared", []):
                    back = back and (self.ctl is None or self.ctl.fresh(other))
                if back and self._reasserted(a, dev):
                    a.recovered = now
                    a.recovered_by = "valid data again" + (
                        ", set-point re-asserted" if self._controllable(dev) else "")
            elif k == "clock_step":
                a.recovered, a.recovered_by = a.start, "cycles on the stepped clock's grid"

    def _cycles_per_slot(self, a: _Active) -> dict:
        """Cycles the daemon ran in each plan slot (of true time) around a clock step: a
        backward step may run two cycles in one period, a forward one skip one; the slot's
        energy is integrated on the PMUs' time tags, so neither counts twice."""
        slot_s = float(self.cfg.dayahead.dt_s)
        out: dict[str, int] = {}
        for t_true, _ in self.cycle_times:
            if abs((t_true - a.start).total_seconds()) <= 2 * slot_s:
                k = dt.datetime.fromtimestamp(t_true.timestamp() // slot_s * slot_s, dt.UTC)
                out[k.isoformat()] = out.get(k.isoformat(), 0) + 1
        return out

    def _controllable(self, dev: str | None) -> bool:
        return dev is not None and (dev in self.twin.bess or dev in self.twin.evcs) \
            and dev in self.devices and self.controlled

    def _reasserted(self, a: _Active, dev: str) -> bool:
        """A controlled device's set-point is back (written and confirmed) since the end."""
        if not self._controllable(dev):
            return True
        if dev in self.twin.bess:
            sim = self.twin.bess[dev]
            return sim.enabled and sim.setpoint_at is not None and \
                sim.setpoint_at > a.marks["end_mono"]
        drv = self.drivers.get(dev)
        return drv is not None and drv.counters.get("setpoints_applied", 0) > \
            a.marks.get("applied_end", 0)

    def _kill_watch(self, a: _Active, now: dt.datetime) -> None:
        """While the daemon is dead: when each station reaches its fail-safe and each
        converter its watchdog state."""
        seen = a.extra.setdefault("failsafe_after_s", {})
        for sid, sim in self.twin.evcs.items():
            if sid in seen or sid not in self.devices:
                continue
            if station_at_failsafe(sim):
                seen[sid] = (now - a.start).total_seconds()
        wd = a.extra.setdefault("watchdog_after_s", {})
        for bid, sim in self.twin.bess.items():
            if bid not in wd and bid in self.devices and not sim.enabled:
                wd[bid] = (now - a.start).total_seconds()
        if a.detected is None and (seen or wd):
            a.detected, a.detected_by = now, "devices at their fail-safe"

    def _kill_states(self, a: _Active) -> dict:
        fs = {st.id: float(st.failsafe_timeout_s) for st in self.cfg.resources.evcs}
        seen = a.extra.get("failsafe_after_s", {})
        return {"failsafe_timeout_s": fs,
                # two plant steps of slack: the fail-safe is seen at the step after it trips
                "every_charger_at_failsafe_in_time": all(
                    sid in seen and seen[sid] <= fs[sid] + 2 * 5.0
                    for sid in self.twin.evcs if sid in self.devices),
                "every_converter_at_watchdog": all(
                    bid in a.extra.get("watchdog_after_s", {})
                    for bid in self.twin.bess if bid in self.devices)}

    def on_cycle(self, res, daemon) -> None:
        """After each cycle: the daemon's events detect faults; its status line is kept."""
        now = self._clock()
        # the channels the cycle's state estimate removed as bad data
        self._removed = [str(r) for r in (res.state.removed if res.state is not None else [])]
        self.cycle_times.append((now, res.t))
        line = daemon.status_line(res)
        self.status_lines.append((now, line))
        for a in self.faults:
            if not a.started or (a.ended and a.recovered is not None):
                continue
            if res.fallback_reason is not None:
                a.fallbacks.add(f"cycle fallback: {res.fallback_reason}")
            for ev in res.events:
                if ev.kind == "excluded" and (ev.component == a.device or
                                              ev.component in a.marks.get("shared", [])):
                    a.fallbacks.add(f"{ev.component} excluded from the MPC ({ev.reason})")
                    if a.detected is None:
                        a.detected, a.detected_by = now, f"event excluded {ev.component}"
            if a.spec.kind == "planner_crash" and "no plan for" in line:
                a.extra.setdefault("status", line)
            if a.spec.kind == "pmu_gross_error":
                removed = self._removed
                bus = next((d.bus for d in self.cfg.devices if d.id == a.device), None)
                hit = [r for r in removed if bus and bus in str(r)]
                if hit and not a.ended:
                    a.fallbacks.add(f"estimator removed {', '.join(map(str, hit))}")
                    if a.detected is None:
                        a.detected, a.detected_by = now, "estimator bad-data removal"
                if a.ended and a.recovered is None and not hit:
                    a.recovered, a.recovered_by = now, "estimate without removal"

    def read_events(self, db_path: Path) -> None:
        """Feed the events the daemons stored (planner, ready) to :meth:`on_event`."""
        import sqlite3

        with contextlib.closing(sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)) as con:
            rows = con.execute("SELECT ts, kind, component, reason FROM events "
                               "ORDER BY t, rowid").fetchall()
        for ts, kind, component, reason in rows:
            self.on_event(dt.datetime.fromisoformat(ts), kind, component, reason)

    def store_checks(self, db_path: Path, results: list[dict], step_s: float) -> None:
        """Per ``controller_kill``: the longest gap of the store's measurements around it
        (at most the kill plus one plant step in lock-step, whose drivers read once a step)
        and the rows that do not parse."""
        for r in results:
            if r["kind"] != "controller_kill" or r["end"] is None:
                continue
            t0 = dt.datetime.fromisoformat(r["start"]) - dt.timedelta(seconds=60)
            t1 = dt.datetime.fromisoformat(r["end"]) + dt.timedelta(seconds=60)
            gap = store_gap_s(db_path, t0, t1)
            r["store_gap_s"] = gap
            r["store_gap_ok"] = gap is not None and gap <= r["duration_s"] + step_s + 1.0
            r["corrupt_rows"] = corrupt_rows(db_path)

    def on_event(self, t: dt.datetime, kind: str, component: str, reason: str) -> None:
        """Events the daemon records itself (planner, ready) as they are stored."""
        for a in self.faults:
            if a.spec.kind == "planner_crash" and a.started and kind == "plan":
                if "failed" in reason and a.detected is None:
                    a.detected, a.detected_by = t, f"event: {reason}"
                    a.fallbacks.add("BESS-only hold on the next day (no plan)")
                elif "no dispatch plan" in reason and a.detected is not None:
                    a.extra["next_day_fallback_event"] = reason
                    a.extra["next_day_fallback_at"] = t.isoformat()
                    a.recovered = a.recovered or t
                    a.recovered_by = "next day on the BESS-only hold (event)"
            if a.spec.kind == "controller_kill" and a.ended and \
                    a.start <= t < a.marks["restart"]:
                a.extra.setdefault("events_while_dead", []).append(reason)
            if a.spec.kind == "controller_kill" and a.ended and kind in ("daemon", "plan") \
                    and t >= a.marks["restart"]:
                a.extra.setdefault("restart_events", []).append(
                    {"t": t.isoformat(), "kind": kind, "reason": reason})
                if kind == "daemon" and reason.startswith("ready") and "ready_s" not in a.extra:
                    a.extra["ready_s"] = (t - a.marks["restart"]).total_seconds()

    # -- results -------------------------------------------------------------------------------

    def results(self) -> list[dict]:
        """One dict per fault (times in seconds; None where not seen)."""
        out = []
        for a in self.faults:
            end = a.end if a.ended else None
            if a.spec.kind == "clock_step" and a.started:
                a.extra["cycles_per_slot"] = self._cycles_per_slot(a)
            out.append({
                "kind": a.spec.kind, "target": a.device,
                "start": a.start.isoformat(), "end": end.isoformat() if end else None,
                "duration_s": a.spec.duration_s,
                "detected_s": None if a.detected is None else
                round((a.detected - a.start).total_seconds(), 1),
                "detected_by": a.detected_by,
                "recovered_s": None if a.recovered is None or end is None else
                round((a.recovered - end).total_seconds(), 1),
                "recovered_at": None if a.recovered is None else a.recovered.isoformat(),
                "recovered_by": a.recovered_by,
                "fallback": sorted(a.fallbacks) or [_FALLBACK.get(a.spec.kind, "none")],
                **a.extra,
            })
        return out


#: What the loop does when a fault shows no event of its own.
_FALLBACK = {
    "device_reboot": "device left out of the MPC while its data are invalid",
    "link_down": "device left out of the MPC while its data are invalid",
    "pmu_silent": "estimate from the other PMUs",
    "pmu_gross_error": "none seen (the error stayed within the estimator's threshold)",
    "bad_frames": "driver drops the frames, stream resynchronizes",
    "controller_kill": "devices at their own fail-safe until the new daemon's set-points",
    "planner_crash": "BESS-only hold on the next day (no plan)",
    "clock_step": "none",
}


def store_gap_s(db_path: Path, t0: dt.datetime, t1: dt.datetime) -> float | None:
    """Longest gap between consecutive measurement rows of the store in [t0, t1] [s]."""
    import sqlite3

    with contextlib.closing(sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)) as con:
        rows = [r[0] for r in con.execute(
            "SELECT DISTINCT t FROM measurements WHERE t >= ? AND t <= ? ORDER BY t",
            (t0.timestamp(), t1.timestamp()))]
    if len(rows) < 2:
        return None
    return max(b - a for a, b in zip(rows, rows[1:], strict=False))


def corrupt_rows(db_path: Path) -> int:
    """Rows whose JSON message does not parse (0 for a store without torn writes)."""
    import json
    import sqlite3

    bad = 0
    with contextlib.closing(sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)) as con:
        for table in ("measurements", "setpoints"):
            for (msg,) in con.execute(f"SELECT message FROM {table}"):  # noqa: S608
                try:
                    json.loads(msg)
                except ValueError:
                    bad += 1
    return bad


def fault_metrics(fault: dict, trace, plan, limits) -> dict:
    """The tracking MAE over the plan slots a fault touched (start to recovery, or to its
    end) and the plant steps outside the voltage and loading limits meanwhile."""
    import numpy as np

    from evdispatch.controller.hil.metrics import slot_means

    t0 = dt.datetime.fromisoformat(fault["start"])
    t_end = fault.get("recovered_at") or fault.get("end") or fault["start"]
    t1 = max(dt.datetime.fromisoformat(t_end), t0 + dt.timedelta(seconds=1))
    starts, meas, ref = slot_means(trace, plan)
    dt_slot = dt.timedelta(seconds=plan.dt_s)
    sel = np.array([s + dt_slot > t0 and s < t1 for s in starts], dtype=bool)
    err = np.abs(meas[sel] - ref[sel]) if sel.size else np.array([])
    tt = trace.t
    idx = [i for i, t in enumerate(tt) if t0 <= t <= t1]
    viol = sum(1 for i in idx if trace.v_min_pu[i] < limits.v_min_pu - 1e-9
               or trace.v_max_pu[i] > limits.v_max_pu + 1e-9 or trace.loading_pct[i] > 100.0)
    return {"mae_during_kw": round(float(err.mean()), 3) if err.size else None,
            "slots_during": int(err.size), "limit_violations": int(viol)}
