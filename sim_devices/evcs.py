"""An EV charging station as a CAN node speaking ``config/can/evcs.dbc``.

EVs arrive and leave from a session list (``EvSession``-like: arrival, departure, e_kwh,
soc_arrival, soc_target, p_max_kw, optionally plug_id; dataclasses or plain dicts). Each
plug charges its EV with a taper near full (CC-CV-like,
``p <= p_ev_max * min(1, (1 - soc) / taper_band)``), never past the EV's target SoC, within
the plug rating and the limit in force; the station power is shared between plugs by
water-filling (the session physics of :mod:`evdispatch.sim_devices.ev_session`, shared with
the OCPP simulator). Limits come from ``ChargingLimit`` frames and hold for their validity from
receipt (simulated clock), after which the plug reverts to its default limit. A frame for a
plug index out of range, of the wrong length or above the plug rating is answered with a
``LimitReject`` frame and changes nothing. Fail-safe: once a controller has spoken, its
silence (no heartbeat, no accepted limit) for the resource's ``failsafe_timeout_s``
(simulated seconds, as every duration of the station's process) drops every controller
limit and holds each plug at ``failsafe_limit_kw`` until the controller returns.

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
import datetime as dt
import logging
from pathlib import Path

import can

from evdispatch.clock import SimClock
from evdispatch.drivers.config import StationView, resolve_file
from evdispatch.drivers.evcs_can.codec import (
    CanFrameError,
    ChargingLimitFrame,
    EvcsCodec,
    HeartbeatFrame,
    LimitRejectFrame,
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
from evdispatch.sim_devices.ev_session import (  # noqa: F401 (re-exported)
    PlugSim,
    SimSession,
    StationPhysics,
    share_power,
    taper_kw,
)
from evdispatch.sim_devices.socketcand import SocketcandServer

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- simulator


class EvcsSimulator(StationPhysics):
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
    changes_only : bool
        Lock-step runs (a manual clock, many plant steps per wall second): a step's frames
        go out at the next :meth:`kick` (the run's, once the drivers have read the step),
        and then only those whose content changed since they were last sent; every
        ``tx_period_s`` the last frames are repeated unchanged, and after an accepted limit
        or a fault the full set goes out. StationStatus goes last in each transmit, so its
        alive counter at a receiver says every frame before it arrived.
    default_limit_kw : float, optional
        Per-plug limit when no controller limit is in force (default: the plug rating).
    preparing_s : float
        Time from plug-in to charging [s, simulated].
    taper_band : float
        SoC band of the taper below full [-].
    heartbeat_timeout_s : float
        The controller heartbeat counts as fresh this long [s, simulated].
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
                 heartbeat_timeout_s: float = 3.0, autostep_s: float | None = None,
                 changes_only: bool = False):
        super().__init__(station, clock, sessions, preparing_s=preparing_s,
                         taper_band=taper_band)
        self.device = device
        self.interface = device.interface
        self.channel = device.channel
        self.host = device.host or "127.0.0.1"
        self.port = device.port
        if dbc_path is None:
            rel = Path(device.dbc)
            in_site = config_dir is not None and not rel.is_absolute()
            dbc_path = Path(config_dir) / rel if in_site else resolve_file(rel)
        self.codec = EvcsCodec(dbc_path, node_id=device.node_id)
        self._limit_id = self.codec.frame_id(ChargingLimitFrame)
        self.tx_period_s = float(tx_period_s)
        self.changes_only = bool(changes_only)
        self._sent: dict[tuple, object] = {}  # (frame type, plug index) -> last frame sent
        self._full_next = True  # the next transmit sends every frame
        self._defer_kick = False
        self.default_limit_kw = default_limit_kw
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.failsafe_limit_kw = float(getattr(station, "failsafe_limit_kw", 0.0))
        self.failsafe_timeout_s = float(getattr(station, "failsafe_timeout_s", 30.0))
        #: Last heartbeat or accepted limit of the controller (``clock.elapsed_s()``) [s];
        #: None until a controller has spoken (a station without one charges at its
        #: default).
        self.controller_seen_s: float | None = None
        self._in_failsafe = False
        self.autostep_s = autostep_s
        self.q_kvar = 0.0
        self.counters.update(dict.fromkeys(
            ("frames_tx", "frames_rx", "bad_frames", "limits_received", "limits_expired",
             "limits_cleared", "heartbeats", "tx_errors", "limits_rejected",
             "failsafe_trips"), 0))
        #: Callbacks ``f(plug_id, limit_kw)`` run in the loop when a limit frame is accepted.
        self.on_limit: list = []
        self.last_request_id = 0
        self.last_heartbeat_mono: float | None = None
        self._alive = 0
        self._server = server
        self._own_server: SocketcandServer | None = None
        self._bus = None
        self._notifier: can.Notifier | None = None
        self._tasks: list[asyncio.Task] = []
        self._wake: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._last_step_elapsed: float | None = None

    # ------------------------------------------------------------------ properties

    buffers_frames = True

    @property
    def alive_counter(self) -> int:
        """Alive counter of the last StationStatus frame sent (one per transmit)."""
        return self._alive

    @property
    def frames_mark(self) -> int:
        return self._alive

    @property
    def heartbeat_ok(self) -> bool:
        hb = self.last_heartbeat_mono
        return hb is not None and self.clock.elapsed_s() - hb <= self.heartbeat_timeout_s

    def default_limit(self, plug: PlugSim) -> float:
        d = self.default_limit_kw
        return plug.p_max_kw if d is None else min(float(d), plug.p_max_kw)

    def _controller_clock_s(self) -> float:
        # The fail-safe counts simulated time, like the validity of a limit: at any speed a
        # dead controller leaves the plugs at their fail-safe after failsafe_timeout_s of
        # the simulated process (the driver's heartbeat follows the same clock).
        return self.clock.elapsed_s()

    @property
    def failsafe(self) -> bool:
        """Whether the controller has been silent for more than ``failsafe_timeout_s``."""
        seen = self.controller_seen_s
        if seen is None:
            return False
        return self._controller_clock_s() - seen > self.failsafe_timeout_s

    def limit_in_force(self, plug: PlugSim) -> float:
        """The power limit of a plug now: the fail-safe limit while the controller is
        silent, else the controller limit unless expired, else the default."""
        if self.failsafe:
            if not self._in_failsafe:
                # Limits of a dead controller must not outlive it: drop them all.
                self._in_failsafe = True
                self.counters["failsafe_trips"] += 1
                log.warning("%s: no controller for %g s: fail-safe limit %g kW", self.id,
                            self.failsafe_timeout_s, self.failsafe_limit_kw)
                for p in self.plugs:
                    p.limit_kw = p.limit_until = None
            return min(self.failsafe_limit_kw, plug.p_max_kw)
        self._in_failsafe = False
        self._expire(plug)
        return self.default_limit(plug) if plug.limit_kw is None else plug.limit_kw

    # ------------------------------------------------------------------ lifecycle

    @classmethod
    def for_device(cls, device: EvcsCanDevice, ctx) -> EvcsSimulator:
        """The station of a device entry; stations on one socketcand host:port share its
        server (``ctx.shared``); on a manual clock the station sends its full status every
        ``ctx.lockstep_tx_period_s`` and after a step only what changed."""
        server = None
        if device.endpoint is not None:
            from evdispatch.sim_devices.socketcand import SocketcandServer

            server = ctx.shared.get(device.endpoint)
            if server is None:
                server = ctx.shared[device.endpoint] = SocketcandServer(*device.endpoint)
        tx = ({"tx_period_s": float(ctx.lockstep_tx_period_s), "changes_only": True}
              if ctx.clock.manual else {})
        return cls(ctx.resource(device.id), device, ctx.clock, ctx.visits(device.id),
                   server=server, config_dir=ctx.config_dir, **tx)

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

    async def power_off(self, reboot: bool = True) -> None:
        """Fault injection: leave the CAN bus until :meth:`power_on`; with ``reboot`` the
        station also stops charging and forgets its limits and its controller."""
        await self.stop()
        if reboot:
            self.powered = False
            for p in self.plugs:
                p.limit_kw = p.limit_until = None
            self.controller_seen_s = None
            self._in_failsafe = False

    async def power_on(self) -> None:
        """Back on the bus (and charging) after :meth:`power_off`, sending every frame."""
        self.powered = True
        self._full_next = True
        self._sent.clear()
        await self.start()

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

    def set_fault(self, plug_id: str, fault: bool = True) -> None:
        """Inject (or clear) a fault on a plug; it reports ``faulted`` and stops charging."""
        self.plug(plug_id).fault = bool(fault)
        self._refresh_status(self.clock.now())
        self._full_next = True
        self.kick()

    def kick(self) -> None:
        """Transmit the status frames now (thread-safe)."""
        if self._defer_kick:
            return
        if self._loop is not None and self._wake is not None:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._wake.set)

    # ------------------------------------------------------------------ limits

    def _expire(self, plug: PlugSim) -> None:
        if plug.limit_kw is not None and plug.limit_until is not None \
                and self.clock.now() >= plug.limit_until:
            plug.limit_kw = plug.limit_until = None
            self.counters["limits_expired"] += 1

    def apply_limit(self, frame: ChargingLimitFrame) -> None:
        """Take a ChargingLimit frame (validity counted from now on the simulated clock)."""
        if not 0 <= frame.plug_idx < len(self.plugs):
            self.reject(frame.request_id, frame.plug_idx, "plug_index", frame.limit_kw)
            return
        p = self.plugs[frame.plug_idx]
        if frame.limit_kw is not None and frame.limit_kw > p.p_max_kw + 1e-9:
            self.reject(frame.request_id, frame.plug_idx, "above_rating", frame.limit_kw)
            return
        self.last_request_id = frame.request_id
        self.controller_seen_s = self._controller_clock_s()
        if frame.limit_kw is None:
            p.limit_kw = p.limit_until = None
            self.counters["limits_cleared"] += 1
        else:
            p.limit_kw = float(frame.limit_kw)
            p.limit_until = (None if frame.valid_for_s is None
                             else self.clock.now() + dt.timedelta(seconds=frame.valid_for_s))
            self.counters["limits_received"] += 1
        for cb in list(self.on_limit):
            cb(p.plug_id, p.limit_kw)

    # ------------------------------------------------------------------ CAN

    def reject(self, request_id: int, plug_idx: int, reason: str, limit_kw=None) -> None:
        """Answer a ChargingLimit frame with a LimitReject frame (nothing else changes)."""
        self.counters["limits_rejected"] += 1
        log.info("%s: limit request %d for plug index %d rejected: %s", self.id, request_id,
                 plug_idx, reason)
        if limit_kw is not None and not 0.0 <= limit_kw <= 6553.4:
            limit_kw = None
        bus = self._bus
        if bus is None:
            return
        try:
            arb_id, data = self.codec.encode(
                LimitRejectFrame(request_id & 0xFF, plug_idx & 0xFF, reason, limit_kw))
            bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
        except Exception as exc:  # a full queue or a closed bus: count, go on
            self.counters["tx_errors"] += 1
            log.warning("%s: cannot send LimitReject: %s", self.id, exc)
            return
        self.counters["frames_tx"] += 1

    def _on_frame(self, msg) -> None:
        try:
            frame = self.codec.decode_message(msg)
        except CanFrameError as exc:
            self.counters["bad_frames"] += 1
            log.warning("%s: bad CAN frame skipped: %s", self.id, exc)
            if msg.arbitration_id == self._limit_id and not msg.is_extended_id:
                data = bytes(msg.data)
                reason = "length" if len(data) != 8 else "bad_value"
                self.reject(data[7] if len(data) > 7 else 0, data[0] if data else 255, reason)
            return
        if frame is None:
            return  # another node's traffic
        self.counters["frames_rx"] += 1
        if isinstance(frame, ChargingLimitFrame):
            self.apply_limit(frame)
            self._full_next = True
            self.kick()
        elif isinstance(frame, HeartbeatFrame):
            self.last_heartbeat_mono = self.clock.elapsed_s()
            self.controller_seen_s = self._controller_clock_s()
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

    def transmit(self, changes_only: bool = False) -> None:
        """Send one cycle of frames (``changes_only``: those that differ from the last sent
        of their kind and plug)."""
        bus = self._bus
        if bus is None:
            return
        self._alive = (self._alive + 1) & 0xFF
        self._refresh_status(self.clock.now())
        frames = self.frames()
        if self.changes_only:
            # StationStatus (its alive counter) last: a receiver that has it has every frame
            # of this transmit, which lets a lock-step run wait for them.
            frames = frames[1:] + frames[:1]
        for frame in frames:
            key = (type(frame), getattr(frame, "plug_idx", -1))
            if changes_only and self._sent.get(key) == frame:
                continue
            if self._send(bus, frame, warn=True):
                self._sent[key] = frame

    def repeat(self) -> None:
        """Send again the last frame of each kind and plug, unchanged (lock-step: between two
        kicks the wire stays alive without carrying a state the run has not released)."""
        bus = self._bus
        if bus is None:
            return
        for frame in list(self._sent.values()):
            self._send(bus, frame, warn=False)

    def _send(self, bus, frame, warn: bool) -> bool:
        """Encode and send one frame; a value out of range, a full queue or a closed bus is
        counted (and logged with ``warn``; a repeat is not: the next cycle sends it again)."""
        try:
            arb_id, data = self.codec.encode(frame)
            bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
        except Exception as exc:
            self.counters["tx_errors"] += 1
            if warn:
                log.warning("%s: cannot send %s: %s", self.id, type(frame).__name__, exc)
            return False
        self.counters["frames_tx"] += 1
        return True

    def step(self, dt_s: float) -> None:
        """Advance the station by ``dt_s``; with ``changes_only`` (lock-step) its frames go out
        at the next :meth:`kick`, which the run calls once the drivers have read the step."""
        self._defer_kick = self.changes_only
        try:
            super().step(dt_s)
        finally:
            self._defer_kick = False

    async def _tx_loop(self) -> None:
        self.transmit()
        while True:
            self._wake.clear()
            woke = await wait_event(self._wake, self.tx_period_s)
            if not self.changes_only:
                self.transmit()
                continue
            full, self._full_next = self._full_next, False
            if woke:
                self.transmit(changes_only=not full)
            else:
                self.repeat()

    async def _step_loop(self) -> None:
        last = self.clock.elapsed_s()
        while True:
            await self.clock.sleep(self.autostep_s)
            now = self.clock.elapsed_s()
            self.step(now - last)
            last = now
