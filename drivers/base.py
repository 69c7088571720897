"""The driver lifecycle shared by every device family.

A concrete driver implements four coroutines -- :meth:`Driver.connect`, :meth:`Driver.read`,
:meth:`Driver.write`, :meth:`Driver.close` -- and may override :meth:`Driver.clamp`,
:meth:`Driver.on_expired` and :meth:`Driver.invalid_measurement`. The base class does the
rest, once for all protocols:

- polls at ``poll_s`` (ticks aligned to a monotonic schedule; a slow read skips ticks rather
  than piling them up) and publishes each measurement on ``<prefix>/meas/<device>``;
- on a failed connect or read publishes an *invalid* measurement (``valid=False``, values
  ``None``) at every tick, closes the link and reconnects with capped exponential backoff;
- publishes :class:`~evdispatch.messages.Health` on ``<prefix>/health/<device>`` when the
  status or its detail changes and at least every ``health_period_s``;
- declares the liveliness token ``<prefix>/alive/<device>`` while running;
- subscribes to ``<prefix>/cmd/<device>`` and writes each set-point *on arrival* (not at the
  next poll): a set-point of the wrong device, older than the one in force, or already past
  ``valid_until`` is dropped and counted; a valid one is clamped to the live limits
  (:meth:`clamp`) and written. A set-point that arrives while the device is unreachable is
  kept and written after the first valid read on reconnection, if still valid. When the set-point in force expires,
  :meth:`on_expired` puts the device in its safe state;
- follows the controller's liveliness token (``<prefix>/alive/controller``, declared by the
  daemon while it runs): once it has seen the token, its going (the daemon killed, hung up
  on the bus, or stopped) sets :attr:`Driver.controller_alive` False, and the families'
  heartbeats to their devices stop (a converter's watchdog register, a CAN station's
  controller heartbeat), so that each device falls to its own fail-safe after its own
  timeout, as it would if the controller were wired to it; :meth:`on_controller_lost` is
  the family's hook for anything more (the OCPP driver clears its TxProfiles). A driver that
  never saw a controller (tests, commissioning) heartbeats as before;
- re-asserts the set-point in force after every reconnect (a device that restarted has
  forgotten it) and whenever a read shows the device no longer holds it (:meth:`holds`); the
  write verifies it by read-back, and a device found without it counts in ``restarts``.

Every failure is counted in ``counters`` (published in Health) and logged; nothing raises out
of :meth:`run` except cancellation.
"""

from __future__ import annotations

import abc
import asyncio
import datetime as dt
import logging
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import ClassVar

from evdispatch.bus import Bus, BusError, keys
from evdispatch.clock import sleep_or_stop
from evdispatch.drivers.config import DriverConfig, SiteView, resolve_file
from evdispatch.messages import Health, utcnow

log = logging.getLogger(__name__)

#: Counters every driver reports (plus any a subclass adds).
COUNTERS = (
    "reads",
    "read_errors",
    "connects",
    "connect_errors",
    "reconnects",
    "published",
    "invalid_published",
    "setpoints_received",
    "setpoints_applied",
    "setpoints_clamped",
    "setpoints_expired",
    "setpoints_stale",
    "setpoints_rejected",
    "setpoints_expired_active",
    "write_errors",
    "setpoints_reasserted",
    "restarts",
    "controller_lost",
)



async def cancel_and_wait(task: asyncio.Task, retry_s: float = 0.5) -> None:
    """Cancel ``task`` and wait until it has ended.

    The cancellation is repeated while the task runs on: ``asyncio.wait_for`` on Python 3.11
    swallows a cancellation that coincides with its inner future finishing (a set-point write
    completing just as the driver stops), which would leave the task waiting for the next
    command forever.
    """
    while not task.done():
        task.cancel()
        await asyncio.wait({task}, timeout=retry_s)
    if not task.cancelled() and task.exception() is not None:
        log.debug("task %s ended with %r", task.get_name(), task.exception())

class Driver(abc.ABC):
    """Base of every device driver (one asyncio task per device).

    Parameters
    ----------
    device_cfg : DriverConfig
        The device entry of the site config: the family's model (``id``, ``poll_s``,
        ``timeout_s`` and the protocol's own fields).
    bus : evdispatch.bus.Bus
        Open bus; its ``prefix`` is the site prefix.
    site_cfg : SiteView, optional
        The whole site config (resource ratings, ``resolve()`` for relative files).
    now : callable, optional
        Clock returning aware UTC datetimes (default: the system clock). Validity of
        set-points and message ``ts`` use it; a ``SimClock.now`` makes a driver follow an
        accelerated simulation.
    sleep : callable, optional
        ``await sleep(s)`` of the same clock (e.g. ``SimClock.sleep``): polls then follow
        its time grid, so a lock-step run (manual clock) reads once per clock advance.
        Default: poll on the event loop's monotonic time.
    backoff_initial_s, backoff_max_s : float, optional
        First reconnect delay (default ``poll_s``) and its cap (default 10 s) [s].
    health_period_s : float
        Longest interval between two Health messages [s].

    Attributes
    ----------
    last : Measurement or None
        Last valid measurement (the live limits for :meth:`clamp`).
    active : Setpoint or None
        The set-point in force on the device.
    counters : dict of str to int
    """

    #: Registry name (the ``driver`` field of the config), e.g. ``"bess_modbus"``.
    kind: ClassVar[str] = ""
    #: Measurement class this driver publishes.
    measurement_type: ClassVar[type]
    #: Set-point class this driver accepts on its cmd key.
    setpoint_type: ClassVar[type]

    def __init__(
        self,
        device_cfg: DriverConfig,
        bus: Bus,
        *,
        site_cfg: SiteView | None = None,
        now: Callable[[], dt.datetime] | None = None,
        backoff_initial_s: float | None = None,
        backoff_max_s: float = 10.0,
        health_period_s: float = 1.0,
        sleep: Callable[[float], Awaitable[None]] | None = None,
    ):
        self.device_cfg = device_cfg
        self.site_cfg = site_cfg
        self.device_id: str = device_cfg.id
        self.bus = bus
        self.prefix = bus.prefix
        self.poll_s = float(device_cfg.poll_s)
        self.timeout_s = float(device_cfg.timeout_s)
        self.now = now or utcnow
        self.backoff_initial_s = float(backoff_initial_s or self.poll_s)
        self.backoff_max_s = max(float(backoff_max_s), self.backoff_initial_s)
        self.health_period_s = float(health_period_s)
        self.sleep = sleep
        self.meas_key = keys.meas(self.prefix, self.device_id)
        self.cmd_key = keys.cmd(self.prefix, self.device_id)
        self.health_key = keys.health(self.prefix, self.device_id)
        self.alive_key = keys.alive(self.prefix, self.device_id)
        #: None until the controller's liveliness token is first seen, then whether it is
        #: present: a device heartbeat speaks for the controller only while it is
        self.controller_alive: bool | None = None
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.last = None
        self.active = None
        self.connected = False
        self.status = "down"
        self.detail = "not started"
        self._pending = None
        self._lost_task: asyncio.Task | None = None
        self._seq = 0
        self._health_seq = 0
        self._health_sent_at = -1e9
        self._health_sent_status = None
        self._backoff_s = self.backoff_initial_s
        self._next_attempt = 0.0
        self._ever_connected = False
        self._reassert = False
        self._io_lock = asyncio.Lock()
        self._stop = asyncio.Event()

    # ------------------------------------------------------------------ abstract surface

    @abc.abstractmethod
    async def connect(self) -> None:
        """Open the link to the device; raise on failure."""

    @abc.abstractmethod
    async def read(self):
        """Read the device and return a *valid* measurement; raise on any failure."""

    @abc.abstractmethod
    async def write(self, setpoint) -> None:
        """Write an already clamped set-point to the device; raise on failure."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Close the link (must not raise when already closed)."""

    # ------------------------------------------------------------------ hooks

    def clamp(self, setpoint):
        """Return the set-point limited to the live limits (``self.last``), or None to reject.

        The default accepts the set-point unchanged.
        """
        return setpoint

    def _controller_changed(self, alive: bool) -> None:
        was, self.controller_alive = self.controller_alive, bool(alive)
        if alive or not was:
            return
        self.counters["controller_lost"] += 1
        log.warning("%s: the controller is gone (its liveliness token went)", self.device_id)
        if self._lost_task is None or self._lost_task.done():
            self._lost_task = asyncio.create_task(self.on_controller_lost(),
                                                  name=f"{self.device_id}-controller-lost")

    async def on_controller_lost(self) -> None:
        """The controller's liveliness token went (default: nothing more than the stopped
        heartbeat)."""
        return None

    async def expire_now(self) -> None:
        """Take the set-point in force out of force at once (:meth:`on_expired`)."""
        active = self.active

        async def expire() -> None:
            if self.active is not active or active is None:
                return
            self.active = None
            await self.on_expired(active)

        await self._write_locked(expire, "safe state, controller gone")

    async def on_expired(self, setpoint) -> None:
        """Put the device in its safe state when the set-point in force expires (default:
        nothing; the device's own timeout applies)."""
        return None

    def holds(self, meas, setpoint) -> bool | None:
        """Whether the device, as just read (``meas``), still holds the set-point in force.

        Returns None when the reading cannot tell (the default). False re-asserts the
        set-point and counts a device restart.
        """
        return None

    def invalid_measurement(self):
        """The measurement published when the device cannot be read (values None)."""
        return self.measurement_type(device=self.device_id, valid=False, ts=self.now())

    def resolve(self, relpath: str | Path) -> Path:
        """A file of the config (e.g. a register map) relative to the site config's folder,
        or to the bundled site folder when there is no site config."""
        return resolve_file(relpath, self.site_cfg)

    # ------------------------------------------------------------------ lifecycle

    def frames_mark(self) -> int | None:
        """The latest device transmit this driver has received, for a lock-step run whose
        frames pass through threads (None: nothing to wait for; the CAN driver's is the
        station's alive counter)."""
        return None

    def stop(self) -> None:
        """Ask :meth:`run` to finish (also before it started; call from the loop's thread,
        e.g. a signal handler registered with ``loop.add_signal_handler``)."""
        self._stop.set()

    async def run(self) -> None:
        """Run until :meth:`stop` or cancellation; cleans up everything it declared.

        A driver object runs once: after :meth:`stop`, build a new one to run again.
        """
        token = self.bus.declare_token(self.alive_key)
        sub = self.bus.subscribe_queue(self.cmd_key, expected=self.setpoint_type)
        sp_task = asyncio.create_task(self._setpoint_loop(sub), name=f"{self.device_id}-cmd")
        loop = asyncio.get_running_loop()
        alive_sub = self.bus.subscribe_alive(
            keys.controller_alive(self.prefix),
            lambda _key, alive: loop.call_soon_threadsafe(self._controller_changed, alive))
        try:
            next_tick = loop.time()
            while not self._stop.is_set():
                await self._cycle()
                if self.sleep is not None:  # a simulation clock: poll on its time grid
                    delay_s = self.poll_s - self.now().timestamp() % self.poll_s
                    await sleep_or_stop(self.sleep, delay_s, self._stop)
                    continue
                next_tick += self.poll_s
                now = loop.time()
                if next_tick < now:  # the cycle overran: skip the missed ticks
                    next_tick = now + self.poll_s - (now - next_tick) % self.poll_s
                try:
                    await asyncio.wait_for(self._stop.wait(), timeout=next_tick - now)
                except TimeoutError:
                    pass
        finally:
            alive_sub.close()
            await cancel_and_wait(sp_task)
            if self._lost_task is not None:
                await cancel_and_wait(self._lost_task)
            sub.close()
            try:
                token.undeclare()
            except Exception:  # session already closed
                pass
            await self._disconnect()
            self.status, self.detail = "down", "stopped"
            self._publish_health(force=True)

    async def _cycle(self) -> None:
        mono = time.monotonic()
        if not self.connected:
            if mono >= self._next_attempt:
                await self._try_connect(mono)
            if not self.connected:
                self._publish_invalid("down")
                return
        await self._expire_active()
        try:
            async with self._io_lock:
                meas = await asyncio.wait_for(self.read(), self.timeout_s)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self.counters["read_errors"] += 1
            self.detail = f"read failed: {type(exc).__name__}: {exc}"
            log.warning("%s: %s", self.device_id, self.detail)
            self._publish_invalid("invalid")
            await self._disconnect()
            self._next_attempt = time.monotonic() + self._backoff_s
            return
        self.counters["reads"] += 1
        self.last = meas
        self.status, self.detail = "ok", ""
        self._publish(meas)
        self._publish_health()
        pending, self._pending = self._pending, None
        if pending is not None:  # arrived while the device was unreachable
            self._reassert = False
            await self._apply(pending)
            return
        await self._check_active(meas)

    async def _check_active(self, meas) -> None:
        """Re-assert the set-point in force after a reconnect or when the device lost it."""
        active, reconnected = self.active, self._reassert
        self._reassert = False
        if active is None:
            return
        held = self.holds(meas, active)
        if held is False:
            self.counters["restarts"] += 1
            self.detail = "device lost the set-point in force (restarted?): re-asserted"
            log.warning("%s: %s", self.device_id, self.detail)
        if reconnected or held is False:
            self.counters["setpoints_reasserted"] += 1
            await self._apply(active)
            self._publish_health(force=True)

    async def _try_connect(self, mono: float) -> None:
        try:
            await asyncio.wait_for(self.connect(), self.timeout_s)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self.counters["connect_errors"] += 1
            self.detail = (
                f"connect failed: {type(exc).__name__}: {exc}; retry in {self._backoff_s:.3g} s"
            )
            log.warning("%s: %s", self.device_id, self.detail)
            await self._disconnect()
            self._next_attempt = mono + self._backoff_s
            self._backoff_s = min(2.0 * self._backoff_s, self.backoff_max_s)
            return
        self.connected = True
        self.counters["connects"] += 1
        if self._ever_connected:
            self.counters["reconnects"] += 1
            log.info("%s: reconnected", self.device_id)
        self._ever_connected = True
        self._reassert = True  # the device may have restarted while the link was down
        self._backoff_s = self.backoff_initial_s

    async def _disconnect(self) -> None:
        self.connected = False
        try:
            await asyncio.wait_for(self.close(), self.timeout_s)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.debug("%s: close failed: %s", self.device_id, exc)

    # ------------------------------------------------------------------ publishing

    def _publish(self, meas) -> None:
        meas = meas.model_copy(update={"seq": self._seq})
        self._seq += 1
        try:
            self.bus.publish(self.meas_key, meas)
        except BusError as exc:
            log.warning("%s: cannot publish: %s", self.device_id, exc)
            return
        self.counters["published"] += 1

    def _publish_invalid(self, status: str) -> None:
        self.last = None
        self.status = status
        self._publish(self.invalid_measurement())
        self.counters["invalid_published"] += 1
        self._publish_health()

    def health(self) -> Health:
        """The current Health message of this driver."""
        return Health(
            component=self.device_id,
            status=self.status,
            detail=self.detail,
            counters=dict(self.counters),
            ts=self.now(),
            seq=self._health_seq,
        )

    def _publish_health(self, force: bool = False) -> None:
        mono = time.monotonic()
        if (
            not force
            and (self.status, self.detail) == self._health_sent_status
            and mono - self._health_sent_at < self.health_period_s
        ):
            return
        try:
            self.bus.publish(self.health_key, self.health())
        except BusError as exc:
            log.debug("%s: cannot publish health: %s", self.device_id, exc)
            return
        self._health_seq += 1
        self._health_sent_at = mono
        self._health_sent_status = (self.status, self.detail)

    # ------------------------------------------------------------------ set-points

    async def _setpoint_loop(self, sub) -> None:
        while True:
            _key, sp = await sub.get()
            try:
                await self.handle_setpoint(sp)
            except asyncio.CancelledError:
                raise
            except Exception:  # never let one bad set-point end the command task
                self.counters["setpoints_rejected"] += 1
                log.exception("%s: set-point handling failed", self.device_id)

    async def handle_setpoint(self, sp) -> None:
        """Validate, clamp and write one set-point (called for each message on cmd)."""
        self.counters["setpoints_received"] += 1
        if getattr(sp, "device", None) != self.device_id:
            self.counters["setpoints_rejected"] += 1
            log.warning("%s: set-point for device %r dropped", self.device_id, sp.device)
            return
        if sp.valid_until <= self.now():
            self.counters["setpoints_expired"] += 1
            log.info(
                "%s: expired set-point (valid_until %s) dropped",
                self.device_id,
                sp.valid_until.isoformat(),
            )
            return
        newest = self.active if self._pending is None else self._pending
        if newest is not None and sp.ts < newest.ts:
            self.counters["setpoints_stale"] += 1
            return
        if not self.connected or self.last is None:
            self._pending = sp  # written after the next valid read (live limits known)
            return
        await self._apply(sp)

    async def _apply(self, sp) -> None:
        if sp.valid_until <= self.now():
            self.counters["setpoints_expired"] += 1
            return
        clamped = self.clamp(sp)
        if clamped is None:
            self.counters["setpoints_rejected"] += 1
            log.warning("%s: set-point rejected (no live limits)", self.device_id)
            return
        if clamped != sp:
            self.counters["setpoints_clamped"] += 1
        if not await self._write_locked(lambda: self.write(clamped), "write"):
            self._pending = sp  # write again after reconnection if still valid
            return
        self.counters["setpoints_applied"] += 1
        self.active = clamped

    async def _expire_active(self) -> None:
        active = self.active
        if active is None or active.valid_until > self.now():
            return

        async def expire() -> None:
            # Decided under the I/O lock: a newer set-point written while this waited for the
            # lock is in force, and the safe state must not overwrite it.
            if self.active is not active:
                return
            self.active = None
            self.counters["setpoints_expired_active"] += 1
            await self.on_expired(active)

        await self._write_locked(expire, "safe state on expiry")

    async def _write_locked(self, write, what: str) -> bool:
        """Run ``write()`` (a coroutine function) under the I/O lock within ``timeout_s``.

        A failure counts in ``write_errors`` and is logged; returns whether it succeeded.
        """
        try:
            async with self._io_lock:
                await asyncio.wait_for(write(), self.timeout_s)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self.counters["write_errors"] += 1
            log.warning("%s: %s failed: %s: %s", self.device_id, what, type(exc).__name__, exc)
            return False
        return True
