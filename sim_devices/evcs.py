"""An EV charging station as a CAN node speaking ``config/can/evcs.dbc``.

EVs arrive and leave from a session list (``EvSession``-like: arrival, departure, e_kwh,
soc_arrival, soc_target, p_max_kw, optionally plug_id; dataclasses or plain dicts). Each
plug charges its EV with a taper near full (CC-CV-like,
``p <= p_ev_max * min(1, (1 - soc) / taper_band)``), never past the EV's target SoC, within
the plug rating and the limit in force; the station power is shared between plugs by
water-filling. Limits come from ``ChargingLimit`` frames and hold for their validity from
receipt (simulated clock), after which the plug reverts to its default limit.

The station transmits ``StationStatus`` and, per plug, ``PlugStatus``, ``PlugSession``,
``PlugDeparture``, ``PlugMeter`` every ``tx_period_s`` (wall clock) and at once after a
change (a step, an accepted limit). The CAN transport is a python-can ``virtual`` channel
(``device.channel``) for the ``virtual`` and ``socketcand`` interfaces -- with
``socketcand`` a :class:`evdispatch.sim_devices.socketcand.SocketcandServer` on ``device.host:port``
bridges that channel to TCP clients -- or the real ``socketcan`` interface.

Sign: load convention, ``p_kw >= 0`` is charging power drawn from the grid.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import datetime as dt
import logging
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import can
import numpy as np

from evdispatch.clock import SimClock
from evdispatch.drivers.config import StationView, resolve_file
from evdispatch.drivers.evcs_can.codec import (
    CanFrameError,
    ChargingLimitFrame,
    EvcsCodec,
    HeartbeatFrame,
    PlugDepartureFrame,
    PlugMeterFrame,
    PlugSessionFrame,
    PlugStatusFrame,
    StationStatusFrame,
    session_tag,
)
from evdispatch.drivers.evcs_can.config import EvcsCanDevice
from evdispatch.drivers.evcs_can.transport import (
    notify,
    open_can_bus,
    stop_notifier,
    wait_event,
)
from evdispatch.sim_devices.socketcand import SocketcandServer

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- physics


def taper_kw(soc, p_ev_max_kw, taper_band: float = 0.2):
    """Power an EV accepts at a state of charge (CC-CV-like taper near full).

    Parameters
    ----------
    soc : numeric
        State of charge [0..1].
    p_ev_max_kw : numeric
        Maximum power of the EV [kW].
    taper_band : float
        SoC band below full over which the power falls linearly to 0 [-].

    Returns
    -------
    numeric
        ``p_ev_max_kw * clip((1 - soc) / taper_band, 0, 1)`` [kW].
    """
    return np.asarray(p_ev_max_kw) * np.clip((1.0 - np.asarray(soc)) / taper_band, 0.0, 1.0)


def share_power(demand_kw, p_station_max_kw: float) -> np.ndarray:
    """Share a station's power limit between plugs by water-filling.

    Every plug gets ``min(demand, level)`` with the level such that the total is the
    station limit (or every demand is met when their sum fits).

    Parameters
    ----------
    demand_kw : array_like
        Power each plug could draw [kW], >= 0.
    p_station_max_kw : float
        Station limit [kW].

    Returns
    -------
    numpy.ndarray
        Allocated power per plug [kW], ``0 <= p <= demand``, ``sum(p) <= p_station_max_kw``.
    """
    d = np.maximum(np.asarray(demand_kw, dtype=float), 0.0)
    if d.sum() <= p_station_max_kw:
        return d
    order = np.sort(d)
    remaining, n = float(p_station_max_kw), len(d)
    level = 0.0
    for i, di in enumerate(order):
        share = remaining / (n - i)
        if di <= share:
            remaining -= di
        else:
            level = share
            break
    return np.minimum(d, level)


# --------------------------------------------------------------------------- state


def _aware(value: Any, what: str) -> dt.datetime:
    if hasattr(value, "to_pydatetime"):
        value = value.to_pydatetime()
    if isinstance(value, str):
        value = dt.datetime.fromisoformat(value)
    if not isinstance(value, dt.datetime) or value.tzinfo is None:
        raise ValueError(f"session {what} must be an aware datetime, got {value!r}")
    return value.astimezone(dt.UTC)


@dataclasses.dataclass
class SimSession:
    """An EV visit (normalized from an ``EvSession``-like object or dict)."""

    arrival: dt.datetime
    departure: dt.datetime
    e_kwh: float
    soc_arrival: float
    soc_target: float
    p_max_kw: float
    plug_id: str | None = None

    @classmethod
    def from_any(cls, obj: Any) -> SimSession:
        if isinstance(obj, dict):
            obj = SimpleNamespace(**{"plug_id": None, **obj})
        s = cls(
            arrival=_aware(obj.arrival, "arrival"),
            departure=_aware(obj.departure, "departure"),
            e_kwh=float(obj.e_kwh),
            soc_arrival=float(obj.soc_arrival),
            soc_target=float(obj.soc_target),
            p_max_kw=float(obj.p_max_kw),
            plug_id=getattr(obj, "plug_id", None),
        )
        if not s.departure > s.arrival:
            raise ValueError(f"session departure {s.departure} not after arrival {s.arrival}")
        if not (s.e_kwh > 0 and 0 <= s.soc_arrival <= 1 and 0 <= s.soc_target <= 1
                and s.p_max_kw >= 0):
            raise ValueError(f"session values out of range: {s}")
        return s


@dataclasses.dataclass
class PlugSim:
    """State of one simulated plug.

    Attributes
    ----------
    plug_id : str
    p_max_kw : float
        Plug rating [kW].
    status : str
    session : SimSession or None
        The EV on the plug.
    session_id : int or None
    connected_at : datetime or None
        When the EV was plugged in (simulated time).
    soc : float or None
        EV state of charge [0..1].
    e_delivered_kwh : float
        Energy delivered in the session [kWh].
    p_kw : float
        Charging power now [kW].
    limit_kw : float or None
        Controller limit in force (None: the default applies).
    limit_until : datetime or None
        Expiry of the controller limit (simulated time; None: no expiry).
    fault : bool
        Injected fault (the plug reports faulted and does not charge).
    """

    plug_id: str
    p_max_kw: float
    status: str = "available"
    session: SimSession | None = None
    session_id: int | None = None
    connected_at: dt.datetime | None = None
    soc: float | None = None
    e_delivered_kwh: float = 0.0
    p_kw: float = 0.0
    limit_kw: float | None = None
    limit_until: dt.datetime | None = None
    fault: bool = False


# --------------------------------------------------------------------------- simulator


class EvcsSimulator:
    """A charging station on CAN.

    Parameters
    ----------
    station : StationView
        The resource config (``id``, ``p_max_kw``, ``max_active_plugs``, ``plugs``).
    device : EvcsCanDevice
        The device config (``interface``, ``channel``, ``host``, ``port``, ``dbc``,
        ``node_id``).
    clock : evdispatch.clock.SimClock
    sessions : iterable, optional
        EV visits (``EvSession``-like or dicts), any order.
    server : SocketcandServer, optional
        A shared socketcand server (several stations on one port, different channels);
        started here if not running, stopped by its owner. Without one a ``socketcand``
        station starts and stops its own server on ``device.host:device.port``.
    dbc_path : str or Path, optional
        The DBC; default ``device.dbc`` relative to ``config_dir``.
    config_dir : str or Path, optional
        Folder of the site config (default: the bundled site folder).
    tx_period_s : float
        Cycle of the status frames [s, wall clock].
    default_limit_kw : float, optional
        Per-plug limit when no controller limit is in force (default: the plug rating).
    preparing_s : float
        Time from plug-in to charging [s, simulated].
    taper_band : float
        SoC band of the taper below full [-].
    heartbeat_timeout_s : float
        The controller heartbeat counts as fresh this long [s, wall clock].
    autostep_s : float, optional
        When set, :meth:`start` also runs the physics every ``autostep_s`` simulated
        seconds (for tests without a plant; the plant calls :meth:`step` otherwise).

    Attributes
    ----------
    plugs : list of PlugSim
    p_kw, q_kvar : float
        Station power now [kW], [kvar] (load convention; q is 0).
    counters : dict of str to int
        ``frames_tx``, ``frames_rx``, ``bad_frames``, ``limits_received``,
        ``limits_expired``, ``limits_cleared``, ``heartbeats``, ``sessions_started``,
        ``sessions_ended``, ``sessions_rejected``, ``tx_errors``.
    """

    def __init__(self, station: StationView, device: EvcsCanDevice, clock: SimClock,
                 sessions=(), *, server: SocketcandServer | None = None,
                 dbc_path: str | Path | None = None, config_dir: str | Path | None = None, tx_period_s: float = 0.1, default_limit_kw=None,
                 preparing_s: float = 2.0, taper_band: float = 0.2,
                 heartbeat_timeout_s: float = 3.0, autostep_s: float | None = None):
        self.station = station
        self.device = device
        self.clock = clock
        self.id = station.id
        self.p_station_max_kw = float(station.p_max_kw)
        self.max_active_plugs = int(station.max_active_plugs)
        self.plugs = [PlugSim(p.id, float(p.p_max_kw)) for p in station.plugs]
        self.interface = device.interface
        self.channel = device.channel
        self.host = device.host or "127.0.0.1"
        self.port = device.port
        if dbc_path is None:
            rel = Path(device.dbc)
            in_site = config_dir is not None and not rel.is_absolute()
            dbc_path = Path(config_dir) / rel if in_site else resolve_file(rel)
        self.codec = EvcsCodec(dbc_path, node_id=device.node_id)
        self.tx_period_s = float(tx_period_s)
        self.default_limit_kw = default_limit_kw
        self.preparing_s = float(preparing_s)
        self.taper_band = float(taper_band)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.autostep_s = autostep_s
        self.pending = sorted((SimSession.from_any(s) for s in sessions),
                              key=lambda s: s.arrival)
        self.q_kvar = 0.0
        self.counters = dict.fromkeys(
            ("frames_tx", "frames_rx", "bad_frames", "limits_received", "limits_expired",
             "limits_cleared", "heartbeats", "sessions_started", "sessions_ended",
             "sessions_rejected", "tx_errors"), 0)
        #: Callbacks ``f(plug_id, limit_kw)`` run in the loop when a limit frame is accepted.
        self.on_limit: list = []
        self.last_request_id = 0
        self.last_heartbeat_mono: float | None = None
        self._alive = 0
        self._next_session_id = 1
        self._server = server
        self._own_server: SocketcandServer | None = None
        self._bus = None
        self._notifier: can.Notifier | None = None
        self._tasks: list[asyncio.Task] = []
        self._wake: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._last_step_elapsed: float | None = None

    # ------------------------------------------------------------------ properties

    @property
    def p_kw(self) -> float:
        """Station power drawn now [kW] (load convention)."""
        return float(sum(p.p_kw for p in self.plugs))

    @property
    def heartbeat_ok(self) -> bool:
        hb = self.last_heartbeat_mono
        return hb is not None and time.monotonic() - hb <= self.heartbeat_timeout_s

    def plug(self, plug_id: str) -> PlugSim:
        for p in self.plugs:
            if p.plug_id == plug_id:
                return p
        raise KeyError(f"{self.id}: no plug {plug_id!r}")

    def default_limit(self, plug: PlugSim) -> float:
        d = self.default_limit_kw
        return plug.p_max_kw if d is None else min(float(d), plug.p_max_kw)

    def limit_in_force(self, plug: PlugSim) -> float:
        """The power limit of a plug now (controller limit unless expired, else default)."""
        self._expire(plug)
        return self.default_limit(plug) if plug.limit_kw is None else plug.limit_kw

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Join the CAN bus (and serve it over socketcand if so configured)."""
        if self._bus is not None:
            return
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        if self.interface == "socketcand":
            if self._server is None:
                self._own_server = SocketcandServer(self.host, int(self.port))
                self._server = self._own_server
            if not self._server.running:
                await self._server.start()
            self._bus = open_can_bus("virtual", self.channel)
        elif self.interface in ("virtual", "socketcan"):
            self._bus = open_can_bus(self.interface, self.channel)
        else:
            raise CanFrameError(f"{self.id}: unknown CAN interface {self.interface!r}")
        self._notifier = notify(self._bus, self._on_frame)
        self._tasks.append(asyncio.create_task(self._tx_loop(), name=f"{self.id}-sim-tx"))
        if self.autostep_s:
            self._tasks.append(asyncio.create_task(self._step_loop(), name=f"{self.id}-sim-step"))

    async def stop(self) -> None:
        """Leave the bus, stop the tasks and the own socketcand server."""
        tasks, self._tasks = self._tasks, []
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        notifier, self._notifier = self._notifier, None
        stop_notifier(notifier)
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()
        server, self._own_server = self._own_server, None
        if server is not None:
            await server.stop()
            self._server = None

    async def __aenter__(self):
        await self.start()
        return self

    async def __aexit__(self, *exc):
        await self.stop()

    @property
    def server(self) -> SocketcandServer | None:
        """The socketcand server the station is reached through (None for virtual)."""
        return self._server

    # ------------------------------------------------------------------ sessions, faults

    def add_session(self, session: Any) -> None:
        """Add an EV visit (``EvSession``-like or dict)."""
        self.pending.append(SimSession.from_any(session))
        self.pending.sort(key=lambda s: s.arrival)

    def set_fault(self, plug_id: str, fault: bool = True) -> None:
        """Inject (or clear) a fault on a plug; it reports ``faulted`` and stops charging."""
        self.plug(plug_id).fault = bool(fault)
        self._refresh_status(self.clock.now())
        self.kick()

    def kick(self) -> None:
        """Transmit the status frames now (thread-safe)."""
        if self._loop is not None and self._wake is not None:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._wake.set)

    # ------------------------------------------------------------------ physics

    def step(self, dt_s: float) -> None:
        """Advance the station by ``dt_s`` simulated seconds ending at ``clock.now()``.

        Order: departures, arrivals (at most ``max_active_plugs`` EVs, a free plug, the
        session's own plug when free), then charging at the power allocated for this step.
        """
        now = self.clock.now()
        self._departures(now)
        self._arrivals(now)
        self._charge(now, float(dt_s))
        self.kick()

    def _departures(self, now: dt.datetime) -> None:
        for p in self.plugs:
            if p.session is not None and now >= p.session.departure:
                p.session = p.session_id = p.connected_at = p.soc = None
                p.e_delivered_kwh = 0.0
                p.p_kw = 0.0
                self.counters["sessions_ended"] += 1

    def _arrivals(self, now: dt.datetime) -> None:
        while self.pending and self.pending[0].arrival <= now:
            s = self.pending.pop(0)
            if s.departure <= now:
                self.counters["sessions_rejected"] += 1
                continue
            busy = sum(p.session is not None for p in self.plugs)
            free = [p for p in self.plugs if p.session is None]
            own = [p for p in free if p.plug_id == s.plug_id]
            if busy >= self.max_active_plugs or not free:
                self.counters["sessions_rejected"] += 1
                log.info("%s: EV arriving at %s rejected (station full)", self.id, s.arrival)
                continue
            p = (own or free)[0]
            p.session, p.connected_at, p.soc = s, now, s.soc_arrival
            p.session_id = self._next_session_id
            self._next_session_id = self._next_session_id % 0xFFFFFFFE + 1
            p.e_delivered_kwh = 0.0
            self.counters["sessions_started"] += 1

    def _demand(self, p: PlugSim, now: dt.datetime, dt_s: float) -> float:
        s = p.session
        if s is None or p.fault or now - p.connected_at < dt.timedelta(seconds=self.preparing_s):
            return 0.0
        if p.soc >= s.soc_target:
            return 0.0
        d = min(float(taper_kw(p.soc, s.p_max_kw, self.taper_band)), p.p_max_kw,
                self.limit_in_force(p))
        if dt_s > 0:  # do not overshoot the target within the step
            d = min(d, (s.soc_target - p.soc) * s.e_kwh * 3600.0 / dt_s)
        return max(d, 0.0)

    def _charge(self, now: dt.datetime, dt_s: float) -> None:
        demand = [self._demand(p, now, dt_s) for p in self.plugs]
        alloc = share_power(demand, self.p_station_max_kw)
        for p, pk in zip(self.plugs, alloc, strict=True):
            p.p_kw = float(pk) if p.session is not None else 0.0
            if p.session is not None and dt_s > 0:
                e = p.p_kw * dt_s / 3600.0
                p.e_delivered_kwh += e
                p.soc = min(1.0, p.soc + e / p.session.e_kwh)
        self._refresh_status(now)

    def _refresh_status(self, now: dt.datetime) -> None:
        for p in self.plugs:
            if p.fault:
                p.status, p.p_kw = "faulted", 0.0
            elif p.session is None:
                p.status = "available"
            elif now - p.connected_at < dt.timedelta(seconds=self.preparing_s):
                p.status = "preparing"
            elif p.p_kw > 0:
                p.status = "charging"
            else:
                p.status = "suspended"

    # ------------------------------------------------------------------ limits

    def _expire(self, plug: PlugSim) -> None:
        if plug.limit_kw is not None and plug.limit_until is not None \
                and self.clock.now() >= plug.limit_until:
            plug.limit_kw = plug.limit_until = None
            self.counters["limits_expired"] += 1

    def apply_limit(self, frame: ChargingLimitFrame) -> None:
        """Take a ChargingLimit frame (validity counted from now on the simulated clock)."""
        if not 0 <= frame.plug_idx < len(self.plugs):
            self.counters["bad_frames"] += 1
            return
        p = self.plugs[frame.plug_idx]
        self.last_request_id = frame.request_id
        if frame.limit_kw is None:
            p.limit_kw = p.limit_until = None
            self.counters["limits_cleared"] += 1
        else:
            p.limit_kw = min(frame.limit_kw, p.p_max_kw)
            p.limit_until = (None if frame.valid_for_s is None
                             else self.clock.now() + dt.timedelta(seconds=frame.valid_for_s))
            self.counters["limits_received"] += 1
        for cb in list(self.on_limit):
            cb(p.plug_id, p.limit_kw)

    # ------------------------------------------------------------------ CAN

    def _on_frame(self, msg) -> None:
        try:
            frame = self.codec.decode_message(msg)
        except CanFrameError as exc:
            self.counters["bad_frames"] += 1
            log.warning("%s: bad CAN frame skipped: %s", self.id, exc)
            return
        if frame is None:
            return  # another node's traffic
        self.counters["frames_rx"] += 1
        if isinstance(frame, ChargingLimitFrame):
            self.apply_limit(frame)
            self.kick()
        elif isinstance(frame, HeartbeatFrame):
            self.last_heartbeat_mono = time.monotonic()
            self.counters["heartbeats"] += 1

    def frames(self) -> list:
        """The frames of one transmit cycle (station, then per plug)."""
        out = [StationStatusFrame(
            n_plugs=len(self.plugs),
            alive_counter=self._alive,
            p_station_max_kw=round(self.p_station_max_kw, 1),
            p_station_kw=round(self.p_kw, 2),
            last_request_id=self.last_request_id,
            heartbeat_ok=self.heartbeat_ok,
        )]
        for i, p in enumerate(self.plugs):
            limit = self.limit_in_force(p)
            tag = session_tag(p.session_id)
            s = p.session
            out.append(PlugStatusFrame(i, p.status, p.session_id, round(limit, 1),
                                       p.limit_kw is not None))
            out.append(PlugSessionFrame(
                i, tag,
                None if s is None else round(min(s.e_kwh, 6553.4), 1),
                None if s is None else round(p.soc, 3),
                None if s is None else s.soc_target,
                None if s is None else round(min(s.p_max_kw, 6553.4), 1),
            ))
            out.append(PlugDepartureFrame(i, tag, None if s is None else s.departure))
            out.append(PlugMeterFrame(i, tag, round(p.p_kw, 2),
                                      None if s is None else round(p.e_delivered_kwh, 3)))
        return out

    def transmit(self) -> None:
        """Send one cycle of frames."""
        bus = self._bus
        if bus is None:
            return
        self._alive = (self._alive + 1) & 0xFF
        self._refresh_status(self.clock.now())
        for frame in self.frames():
            try:
                arb_id, data = self.codec.encode(frame)
                bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
            except Exception as exc:  # a value out of range or a full queue: count, go on
                self.counters["tx_errors"] += 1
                log.warning("%s: cannot send %s: %s", self.id, type(frame).__name__, exc)
                continue
            self.counters["frames_tx"] += 1

    async def _tx_loop(self) -> None:
        while True:
            self.transmit()
            self._wake.clear()
            await wait_event(self._wake, self.tx_period_s)

    async def _step_loop(self) -> None:
        last = self.clock.elapsed_s()
        while True:
            await self.clock.sleep(self.autostep_s)
            now = self.clock.elapsed_s()
            self.step(now - last)
            last = now
