"""The edge controller daemon (``evdispatch run``): drivers, plan, the real-time cycle, systemd.

:class:`Daemon` is an asyncio program:

- opens the site bus, subscribes to every measurement (``meas/**``) into the cycle's
  :class:`~evdispatch.controller.realtime.loop.MeasurementCache`, and starts the configured
  drivers as tasks of its own loop (``realtime.drivers: in_process``) or relies on drivers
  running as their own processes, on this host or others (``attach``);
- loads today's plan from the store, or computes it in a separate process (``evdispatch
  plan``), never blocking the cycle; computes tomorrow's plan at ``dayahead.run_at`` (local)
  the same way; publishes each plan on ``plan/<date>``; without a plan for today it says so
  and holds the GCP with the BESS only (the fallback);
- runs the cycle every ``realtime.period_s`` on period boundaries of its clock;
- speaks systemd's notify protocol by hand (one datagram to ``$NOTIFY_SOCKET`` per message):
  ``READY=1`` once every device has answered (or ``realtime.ready_timeout_s`` passed) and the
  plan is settled, ``WATCHDOG=1`` every cycle, ``STATUS=`` a one-line summary,
  ``STOPPING=1`` on the way out;
- a cycle that raises is logged with its traceback, recorded as an event, replaced by the
  fallback, and the next cycle runs; ``WATCHDOG=1`` stops only after
  ``realtime.max_failed_cycles`` failed cycles in a row (systemd then restarts the daemon);
- SIGTERM/SIGINT: safe set-points from the configuration alone (every BESS 0 kW, every plug
  at its station's ``failsafe_limit_kw``), then exit, within 5 s;
  SIGHUP: re-read the config file; an invalid one is refused with its errors and the old one
  kept; the ``realtime`` and ``dayahead`` sections apply at once, other changes need a
  restart (logged).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import os
import signal
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from evdispatch.bus import component_auth, keys, open_site_bus
from evdispatch.clock import sleep_or_stop
from evdispatch.controller.config import load_config
from evdispatch.controller.dayahead.process import run_planner
from evdispatch.controller.realtime.loop import Cycle, CycleResult, default_observer
from evdispatch.controller.realtime.snapshot import MeasurementCache
from evdispatch.controller.realtime.solver_process import SolverProcess
from evdispatch.controller.store import Store
from evdispatch.errors import ConfigError
from evdispatch.messages import (
    BessMeasurement,
    EvcsMeasurement,
    PlanMessage,
    PmuMeasurement,
)

log = logging.getLogger(__name__)

#: Longest shutdown after SIGTERM before the process exits regardless [s].
STOP_DEADLINE_S = 5.0


# --------------------------------------------------------------------------- sd_notify


_notify_full_logged = False


def sd_notify(message: str, sock_path: str | None = None) -> bool:
    """Send one notify datagram to systemd (``$NOTIFY_SOCKET``); False when there is none or
    it could not take the message.

    A path starting with ``@`` is in the abstract namespace. The send never blocks: a
    supervisor that does not read its socket fills its queue, and a
    blocking send would then freeze the control loop. Errors are logged, never raised: a
    missing supervisor must not stop the controller.
    """
    global _notify_full_logged
    path = sock_path if sock_path is not None else os.environ.get("NOTIFY_SOCKET")
    if not path:
        return False
    addr = "\0" + path[1:] if path.startswith("@") else path
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC
                           | socket.SOCK_NONBLOCK) as s:
            s.connect(addr)
            s.send(message.encode("utf-8"))
    except BlockingIOError:
        if not _notify_full_logged:  # once: the supervisor is not reading, not our failure
            _notify_full_logged = True
            log.warning("sd_notify: the notify socket's queue is full (the supervisor is not "
                        "reading it); messages are dropped until it reads")
        return False
    except OSError as exc:
        log.warning("sd_notify %r failed: %s", message.split("\n")[0], exc)
        return False
    return True


# --------------------------------------------------------------------------- daemon


class Daemon:
    """The controller process (see the module docstring).

    Parameters
    ----------
    cfg : SiteConfig
        As loaded from ``config_path`` (SIGHUP re-reads that file).
    clock : object
        ``now()`` (aware UTC) and ``async sleep(s)``: a real-time ``SimClock`` in operation,
        the simulation's clock in HIL runs.
    db_path : Path
        The store.
    compute_plans : bool
        Compute a missing plan of today and tomorrow's at ``dayahead.run_at``.
    controller_factory : callable, optional
        ``factory(cfg) -> Controller`` (the MPC); None: the fallback only.
    solve_timeout_s : float or None
        Override of ``realtime.solve_timeout_s`` (None in lock-step: wait for the solve).
    on_cycle : callable, optional
        Awaited after every cycle with its result (lock-step runs).
    notify_socket : str, optional
        Override of ``$NOTIFY_SOCKET``.
    driver_factory : callable, optional
        ``factory(device, bus, site_cfg=, now=, [sleep=]) -> Driver``: the drivers' registry
        (:func:`evdispatch.drivers.create`), handed over by the ``run`` command; needed with
        ``realtime.drivers: in_process``. The daemon never imports a driver itself.
    planner : async callable, optional
        ``planner(config_path, cfg, day) -> PlanMessage``; default
        :func:`~evdispatch.controller.dayahead.process.run_planner`.
    """

    def __init__(self, cfg, clock, db_path: Path, *, compute_plans: bool = True,
                 controller_factory: Callable[[Any], Any] | None = None,
                 solve_timeout_s: float | None | str = "config",
                 on_cycle=None, notify_socket: str | None = None, bus=None,
                 driver_factory: Callable[..., Any] | None = None, planner=None):
        self.cfg = cfg
        #: ``planner(config_path, cfg, day) -> PlanMessage`` (the HIL's fault runner injects
        #: a crashing one); default the planner process.
        self.planner = planner or run_planner
        self.driver_factory = driver_factory
        self.clock = clock
        self.db_path = Path(db_path)
        self.compute_plans = compute_plans
        self.controller_factory = controller_factory
        self._solve_timeout = solve_timeout_s
        self.on_cycle = on_cycle
        self.notify_socket = notify_socket
        self._bus_given = bus
        self.stop_event = asyncio.Event()
        self.ready = False
        self.plan_state = "none"  # none | computing | loaded | failed
        self.plan_note = ""
        self.tasks: list[asyncio.Task] = []
        self.drivers: list[Any] = []
        self.cycle: Cycle | None = None
        self.store: Store | None = None
        self.bus = None
        self._planner: asyncio.Task | None = None
        self._tomorrow_done: dt.date | None = None
        self._day: dt.date | None = None
        #: Cycles in a row that raised.
        self.failed_cycles = 0
        self.web = None  # controller/web's DaemonWeb while the page is served
        self._token = None  # the controller's liveliness token while the cycle runs

    # -- helpers ------------------------------------------------------------------------------

    def notify(self, message: str) -> None:
        sd_notify(message, self.notify_socket)

    def local_day(self, t: dt.datetime | None = None) -> dt.date:
        return (t or self.clock.now()).astimezone(self.cfg.tz).date()

    def _timeout(self):
        return self.cfg.realtime.solve_timeout_s if self._solve_timeout == "config" \
            else self._solve_timeout

    # -- plan ----------------------------------------------------------------------------------

    def set_plan(self, plan: PlanMessage, store: bool = True) -> None:
        """Use ``plan`` when it is today's, keep it, publish it on ``plan/<day>``."""
        if store and self.store is not None:
            self.store.put_plan(plan)
        with contextlib.suppress(Exception):
            self.bus.publish(keys.plan(self.bus.prefix, plan.day), plan)
        if plan.day == self.local_day() and self.cycle is not None:
            self.cycle.plan = plan
            self.plan_state, self.plan_note = "loaded", f"plan {plan.day}"
            self._event("plan", "planner", f"plan of {plan.day} in force "
                        f"({len(plan.p_dp_kw)} slots)")

    def _load_today(self) -> None:
        day = self.local_day()
        self._day = day
        plan = self.store.plan(day)
        if plan is not None:
            self.set_plan(plan, store=False)
            return
        self.cycle.plan = None
        msg = f"no dispatch plan for {day}: holding the GCP with the BESS only"
        log.warning(msg)
        self._event("plan", "planner", msg)
        self.plan_state, self.plan_note = "none", f"no plan for {day}"
        if self.compute_plans:
            self._start_planner(day)

    def _start_planner(self, day: dt.date) -> None:
        if self._planner is not None and not self._planner.done():
            return
        if self.cfg.path is None:
            return
        if day == self.local_day():
            self.plan_state = "computing"
        self._planner = asyncio.create_task(self._plan_job(day), name=f"planner-{day}")

    async def _plan_job(self, day: dt.date) -> None:
        log.info("computing the plan of %s in a separate process", day)
        try:
            plan = await self.planner(self.cfg.path, self.cfg, day)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.error("no plan for %s: %s", day, exc)
            self._event("plan", "planner", f"planning {day} failed: {exc}")
            if day == self.local_day():
                self.plan_state, self.plan_note = "failed", f"no plan for {day} ({exc})"
            return
        self.set_plan(plan)

    def _plan_schedule(self) -> None:
        """Day change and tomorrow's plan at ``dayahead.run_at`` (called every cycle)."""
        now = self.clock.now()
        if self.local_day(now) != self._day:
            self._load_today()
        if not self.compute_plans:
            return
        local = now.astimezone(self.cfg.tz)
        tomorrow = local.date() + dt.timedelta(days=1)
        if local.time() >= self.cfg.dayahead.run_at_time and self._tomorrow_done != tomorrow:
            self._tomorrow_done = tomorrow
            if self.store.plan(tomorrow) is None:
                self._start_planner(tomorrow)

    def _event(self, kind: str, component: str, reason: str) -> None:
        if self.store is not None:
            self.store.put_event(self.clock.now(), kind, component, reason)

    # -- record ----------------------------------------------------------------------------------

    def _record(self, res: CycleResult) -> None:
        st = self.store
        for sp in res.setpoints:
            st.put_setpoint(sp)
        st.put_stats(res.stats)
        for ev in res.events:
            st.put_event(ev.ts, ev.kind, ev.component, ev.reason)

    def status_line(self, res: CycleResult | None) -> str:
        if self.failed_cycles:
            return (f"{self.failed_cycles} cycle(s) failed in a row; "
                    f"{self.plan_note or 'plan pending'}")
        if res is None:
            return f"starting; {self.plan_note or 'plan pending'}"
        mode = "mpc" if res.fallback_reason is None else f"fallback ({res.fallback_reason})"
        gcp = res.snapshot.p_gcp_kw
        ref = res.inputs.p_ref_kw
        text = (f"cycle {self.cycle.counters['cycles']}: {mode}; "
                f"GCP {'n/a' if gcp is None else f'{gcp:.1f}'} kW, ref "
                f"{'n/a' if ref is None else f'{ref:.1f}'} kW; {self.plan_note}")
        if res.snapshot.excluded:
            text += f"; excluded {', '.join(sorted(res.snapshot.excluded))}"
        return text

    # -- signals ---------------------------------------------------------------------------------

    def reload(self) -> bool:
        """SIGHUP: re-read the config file; refuse an invalid one (keep the old)."""
        path = self.cfg.path
        if path is None:
            log.error("reload: the configuration was not read from a file")
            return False
        try:
            new = load_config(path)
        except ConfigError as exc:
            log.error("reload refused, keeping the running configuration: %s", exc)
            self._event("config", "daemon", f"reload refused: {exc}")
            self.notify(f"STATUS=reload refused: {len(exc.problems)} problem(s) in {path}")
            return False
        changed = [k for k in ("site", "grid", "resources", "devices", "bus")
                   if getattr(new, k) != getattr(self.cfg, k)]
        if changed:
            log.warning("reload: %s changed; those take effect after a restart",
                        ", ".join(changed))
        self.cfg = new
        self.cycle.reconfigure(new)
        self._event("config", "daemon", "configuration reloaded"
                    + (f" ({', '.join(changed)} need a restart)" if changed else ""))
        log.info("configuration reloaded from %s", path)
        self.notify(f"STATUS=configuration reloaded from {path}")
        return True

    # -- run -------------------------------------------------------------------------------------

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.stop_event.set)
        loop.add_signal_handler(signal.SIGHUP, self.reload)
        try:
            await self._main()
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                loop.remove_signal_handler(sig)
        return 0

    async def _main(self) -> None:
        cfg = self.cfg
        # With bus.auth on, the daemon logs in as the site's controller: the one user the
        # access-control list lets put on cmd/** besides the named tools.
        auth = None if self._bus_given else component_auth(cfg, cfg.bus.auth.controller)
        self.store = Store(self.db_path, cfg.realtime.retention_days, now=self.clock.now)
        self.bus = self._bus_given or open_site_bus(cfg.bus, auth=auth)
        try:
            cache = MeasurementCache(cfg, self.clock.now, float(cfg.dayahead.dt_s),
                                     on_measurement=self.store.put_measurement)
            # subscribed first: devices that publish meanwhile are not missed
            sub = self.bus.subscribe(keys.all(self.bus.prefix, "meas"), cache.put,
                                     expected=(BessMeasurement, EvcsMeasurement,
                                               PmuMeasurement))
            try:
                # in a thread: a solver process takes a while to start, and the loop may
                # already serve others (the HIL's simulators share it)
                controller = await asyncio.to_thread(self._controller, cfg)
                self.cycle = Cycle(cfg, self.bus, cache, self.clock.now, controller,
                                   observer=default_observer(cfg),
                                   solve_timeout_s=self._timeout(), record=self._record)
                # the drivers follow it: when it goes (this process killed, or stopped),
                # their heartbeats stop and each device falls to its own fail-safe
                self._token = self.bus.declare_token(keys.controller_alive(self.bus.prefix))
                from evdispatch.controller.web.server import start_web

                self.web = await start_web(self)
                self._start_drivers()
                self._load_today()
                await self._loop(cache)
            finally:
                await self._shutdown(sub)
        finally:
            token, self._token = self._token, None
            if token is not None:  # a shared bus outlives this daemon: say it is gone
                with contextlib.suppress(Exception):
                    token.undeclare()
            if self._bus_given is None:
                self.bus.close()
            self.store.close()

    def _controller(self, cfg):
        """The cycle's controller: the factory's, in a solver process unless
        ``realtime.solve_in: thread``."""
        if self.controller_factory is None:
            return None
        if cfg.realtime.solve_in == "process":
            return SolverProcess(self.controller_factory, cfg)
        return self.controller_factory(cfg)

    def _start_drivers(self) -> None:
        if self.cfg.realtime.drivers != "in_process":
            log.info("attaching to drivers running as their own processes")
            return
        if self.driver_factory is None:
            raise ConfigError(["realtime.drivers: in_process needs the drivers' registry; "
                               "run the daemon with `evdispatch run`, or set `attach`"])
        # An accelerated clock: the drivers poll and heartbeat on it too.
        sim = {} if getattr(self.clock, "speed", 1.0) == 1.0 else {"sleep": self.clock.sleep}
        for dev in self.cfg.devices:
            drv = self.driver_factory(dev, self.bus, site_cfg=self.cfg, now=self.clock.now, **sim)
            self.drivers.append(drv)
            self.tasks.append(asyncio.create_task(drv.run(), name=f"driver-{dev.id}"))

    async def _loop(self, cache: MeasurementCache) -> None:
        t_start = self.clock.now()
        self.notify(f"STATUS={self.status_line(None)}")
        while not self.stop_event.is_set():
            period = self.cfg.realtime.period_s
            now = self.clock.now()
            wait = period - (now.timestamp() % period)
            if await self._sleep_or_stop(wait):
                break
            res = await self._cycle_or_fallback()
            if res is not None and self.web is not None:
                self.web.after_cycle(res)
            if res is not None:
                self._maybe_ready(res, t_start)
            if self.failed_cycles < self.cfg.realtime.max_failed_cycles:
                self.notify("WATCHDOG=1")
            self.notify(f"STATUS={self.status_line(res)}")
            if self.on_cycle is not None and res is not None:
                await self.on_cycle(res)

    async def _cycle_or_fallback(self) -> CycleResult | None:
        """One cycle; a cycle that raises never ends the daemon: it is logged with its
        traceback and recorded, and the fallback runs in its place (None if that fails
        too: the devices then keep their last set-points until these lapse)."""
        try:
            self._plan_schedule()
            res = await self.cycle.run_once()
        except Exception as exc:
            self.failed_cycles += 1
            why = f"cycle failed: {type(exc).__name__}: {exc}"
            log.exception("%s (%d in a row)", why, self.failed_cycles)
            with contextlib.suppress(Exception):
                self._event("error", "controller", why)
            try:
                return await self.cycle.run_fallback(why)
            except Exception:
                log.exception("the fallback failed too")
                return None
        self.failed_cycles = 0
        return res

    def _maybe_ready(self, res: CycleResult, t_start: dt.datetime) -> None:
        if self.ready:
            return
        missing = [d for d in res.snapshot.excluded]
        plan_settled = self.plan_state in ("loaded", "failed") or (
            self.plan_state == "none" and not (self._planner and not self._planner.done()))
        waited = (self.clock.now() - t_start).total_seconds()
        if (not missing and plan_settled) or waited >= self.cfg.realtime.ready_timeout_s:
            self.ready = True
            if missing:
                log.warning("ready without %s after %.0f s", ", ".join(missing), waited)
            self.notify("READY=1")
            self._event("daemon", "daemon", "ready" + (
                f" (devices not answering: {', '.join(missing)})" if missing else ""))

    async def _sleep_or_stop(self, seconds: float) -> bool:
        """Sleep on the daemon's clock; True when a stop was asked meanwhile."""
        return await sleep_or_stop(self.clock.sleep, seconds, self.stop_event)

    async def _shutdown(self, sub) -> None:
        """Safe set-points, then stop drivers, planner and subscriptions (hard limit 5 s)."""
        self.notify("STOPPING=1")
        killer = threading.Timer(STOP_DEADLINE_S, _hard_exit)
        killer.daemon = True
        killer.start()
        try:
            if self.web is not None:  # first, so that no override follows the safe state
                await self.web.stop()
            if self.cycle is not None:
                sent = self.cycle.envelope.safe_state()
                for sp in sent.setpoints:
                    with contextlib.suppress(Exception):
                        self.store.put_setpoint(sp)
                self._event("daemon", "daemon", f"stopping: safe set-points sent to "
                            f"{', '.join(sp.device for sp in sent.setpoints) or 'no device'}")
                if self.drivers:  # let the in-process drivers write them before they stop
                    await asyncio.sleep(0.3)
            for drv in self.drivers:
                drv.stop()
            if self._planner is not None:
                self._planner.cancel()
            pending = self.tasks + ([self._planner] if self._planner else [])
            if pending:
                await asyncio.wait(pending, timeout=STOP_DEADLINE_S - 1.5)
                for t in pending:
                    t.cancel()
                await asyncio.gather(*pending, return_exceptions=True)
            sub.close()
            if self.cycle is not None:
                self.cycle.close()
        finally:
            killer.cancel()


def _hard_exit() -> None:
    log.error("shutdown took longer than %.0f s: exiting now", STOP_DEADLINE_S)
    logging.shutdown()
    os._exit(1)
