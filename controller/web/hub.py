"""The live side of the page: the daemon's view, the per-tab stream queues, the overrides.

:class:`LiveHub` listens on the site bus for itself (``meas/**``, ``health/**``, the
liveliness tokens), so the page shows even a device that the cycle excluded, with the age of
its data. Every second (wall clock) and after every cycle it builds one state document and
offers it to every stream client with ``put_nowait`` on the client's bounded queue: a tab
that does not keep up overflows its queue and is dropped (its browser reconnects and gets a
fresh snapshot); the cycle never waits for a client.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
from typing import Any

from evdispatch.bus import keys
from evdispatch.controller.web.overrides import OverrideBook
from evdispatch.controller.web.state import View, build_state, cycle_doc
from evdispatch.messages import BessMeasurement, EvcsMeasurement, Health, PmuMeasurement

log = logging.getLogger(__name__)

#: The end of a stream (put in a client's queue to close it).
CLOSE = None


class Client:
    """One stream subscriber (a browser tab): a bounded queue of encoded events."""

    def __init__(self, maxsize: int):
        self.queue: asyncio.Queue = asyncio.Queue(maxsize)
        self.dropped = False

    def offer(self, item: bytes | None) -> bool:
        """Queue ``item`` without waiting; False (and the client closed) on overflow."""
        if self.dropped:
            return False
        try:
            self.queue.put_nowait(item)
            return True
        except asyncio.QueueFull:
            self.close()
            return False

    def close(self) -> None:
        self.dropped = True
        while not self.queue.empty():  # make room for the end marker
            self.queue.get_nowait()
        self.queue.put_nowait(CLOSE)


def sse(event: str, data: dict, event_id: int | None = None) -> bytes:
    """One server-sent event."""
    head = f"id: {event_id}\n" if event_id is not None else ""
    return (f"{head}event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"
            ).encode()


class LiveHub:
    """The daemon's live view for the web app (see the module docstring).

    Parameters
    ----------
    daemon : Daemon
        Its ``cfg``, ``clock``, ``bus``, ``cycle``, ``store``.
    client_queue : int
        Events queued per client before it is dropped.
    tick_s : float
        Period of the live state events [s, wall clock].
    """

    source = "daemon"

    def __init__(self, daemon, client_queue: int = 64, tick_s: float = 1.0):
        self.daemon = daemon
        self.client_queue = int(client_queue)
        self.tick_s = float(tick_s)
        self._lock = threading.Lock()
        self.latest: dict[str, tuple[Any, Any]] = {}
        self.health: dict[str, Health] = {}
        self.alive: dict[str, bool] = {}
        self.clients: set[Client] = set()
        self.counters = {"clients": 0, "dropped": 0, "events": 0}
        self.seq = 0
        self.cycle: dict | None = None
        self.last_result = None
        self.overrides = OverrideBook(daemon.cfg, daemon.clock.now, self._record_event)
        self._subs: list = []
        self._ticker: asyncio.Task | None = None
        self.metrics = None
        self.closed = False

    @property
    def cfg(self):
        return self.daemon.cfg

    @property
    def store(self):
        return self.daemon.store

    def now(self):
        return self.daemon.clock.now()

    # -- bus ---------------------------------------------------------------------------------

    def start(self) -> None:
        bus = self.daemon.bus
        p = bus.prefix
        self._subs.append(bus.subscribe(keys.all(p, "meas"), self._on_meas,
                                        expected=(BessMeasurement, EvcsMeasurement,
                                                  PmuMeasurement)))
        self._subs.append(bus.subscribe(keys.all(p, "health"), self._on_health,
                                        expected=Health))
        with contextlib.suppress(Exception):  # an older bus without liveliness: unknown
            self._subs.append(bus.subscribe_alive(keys.all(p, "alive"), self._on_alive))
        self._ticker = asyncio.create_task(self._tick(), name="web-ticker")
        cycle = self.daemon.cycle
        if cycle is not None:  # the overrides go out with the cycle's own set-points
            cycle.adjust = lambda inputs, decision: self.overrides.adjust(cycle, inputs,
                                                                          decision)

    async def stop(self) -> None:
        self.closed = True  # a tab that reconnects now gets an ended stream at once
        if self._ticker is not None:
            self._ticker.cancel()
            await asyncio.gather(self._ticker, return_exceptions=True)
        for c in list(self.clients):
            c.close()
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.close()
        self._subs.clear()

    def _on_meas(self, key: str, msg) -> None:  # zenoh thread
        received = self.now()
        with self._lock:
            old = self.latest.get(msg.device)
            if old is None or msg.ts >= old[0].ts:
                self.latest[msg.device] = (msg, received)

    def _on_health(self, key: str, msg: Health) -> None:  # zenoh thread
        with self._lock:
            self.health[msg.component] = msg

    def _on_alive(self, key: str, alive: bool) -> None:  # zenoh thread
        with self._lock:
            self.alive[key.rsplit("/", 1)[-1]] = alive

    # -- state -------------------------------------------------------------------------------

    def view(self) -> View:
        d = self.daemon
        cycle = d.cycle
        now = self.now()
        e_slot = None
        plan = cycle.plan if cycle is not None else None
        if cycle is not None:
            meter = cycle.cache.meter
            e_slot = meter.energy_at(now)[0]
        with self._lock:
            latest, health, alive = dict(self.latest), dict(self.health), dict(self.alive)
        return View(now=now, latest=latest, health=health, alive=alive, plan=plan,
                    e_slot_kwh=e_slot, cycle=self.cycle,
                    setpoints=dict(cycle.envelope.last) if cycle is not None else {},
                    overrides=self.overrides.docs(), source="daemon")

    def state(self) -> dict:
        self.seq += 1
        return build_state(self.cfg, self.view(), self.seq)

    def last_cycle_age_s(self) -> float | None:
        if self.last_result is None:
            return None
        return (self.now() - self.last_result.t).total_seconds()

    # -- stream ------------------------------------------------------------------------------

    def subscribe(self) -> Client:
        c = Client(self.client_queue)
        if self.closed:
            c.close()
            return c
        self.clients.add(c)
        self.counters["clients"] += 1
        c.offer(self._encode_state())  # the fresh snapshot of a (re)connect
        return c

    def unsubscribe(self, c: Client) -> None:
        self.clients.discard(c)

    def _encode_state(self) -> bytes:
        doc = self.state()
        return sse("state", doc, doc["seq"])

    def broadcast(self, item: bytes) -> None:
        """Offer one event to every client; drop those whose queue is full."""
        for c in list(self.clients):
            if not c.offer(item):
                self.clients.discard(c)
                self.counters["dropped"] += 1
                log.info("web: a stream client did not keep up and was dropped")

    async def _tick(self) -> None:
        while True:
            await asyncio.sleep(self.tick_s)
            try:
                self.overrides.expire()
                if self.clients:
                    self.broadcast(self._encode_state())
            except Exception:  # the page must never take the daemon down
                log.exception("web: live tick failed")

    # -- the daemon's hook --------------------------------------------------------------------

    def after_cycle(self, res) -> None:
        """Called by the daemon after every cycle: overrides, the cycle's document, clients."""
        try:
            d = self.daemon
            self.cycle = cycle_doc(res, d.cycle.counters, res.stats)
            self.last_result = res
            if self.metrics is not None:
                self.metrics.observe_cycle(res)
            if self.clients:
                self.broadcast(self._encode_state())
        except Exception:
            log.exception("web: after-cycle hook failed")

    def apply_now(self) -> None:
        """Send the overrides at once (a POST), on a fresh snapshot of the cycle's cache."""
        cycle = self.daemon.cycle
        if cycle is None:
            return
        sent = self.overrides.apply(cycle)
        if sent is not None:
            self._record_sent(sent)

    def _record_sent(self, sent) -> None:
        st = self.store
        for sp in sent.setpoints:
            st.put_setpoint(sp)
        now = self.now()
        for c in sent.clamps:
            st.put_event(now, "clamp", c.device,
                         f"override: {c.reason}: {c.proposed:.3f} -> {c.applied:.3f}")

    def _record_event(self, kind: str, component: str, reason: str) -> None:
        log.info("%s %s: %s", kind, component, reason)
        self.store.put_event(self.now(), kind, component, reason)
