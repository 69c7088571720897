"""The driver of an OCPP-like charging station on CAN (``driver: evcs_can``).

Frames of ``config/can/evcs.dbc`` (:mod:`.codec`) over a python-can bus chosen by the device
configuration (:mod:`.transport`: ``virtual`` in-process, ``socketcand`` over TCP,
``socketcan`` on a lab PC's ``can0``). The station reports, per plug, its status, session,
expected departure and meter values; the driver assembles them into one
:class:`~evdispatch.messages.EvcsMeasurement` and turns a set-point into ``ChargingLimit``
frames (OCPP SetChargingProfile) confirmed by the station.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import logging
import time

import can

from evdispatch.bus import Bus
from evdispatch.drivers.base import Driver
from evdispatch.drivers.config import SiteView, StationView, station_of
from evdispatch.drivers.evcs_can.codec import (  # noqa: F401 - re-exported by the package
    DEFAULT_DBC,
    N_NODES,
    PLUG_STATUSES,
    CanFrameError,
    ChargingLimitFrame,
    EvcsCodec,
    Frame,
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
from evdispatch.drivers.evcs_can.transport import (  # noqa: F401 - re-exported by the package
    in_thread,
    notify,
    open_can_bus,
    stop_notifier,
    wait_event,
)
from evdispatch.drivers.evcs_limits import clamp_plug_limits
from evdispatch.messages import EvcsMeasurement, EvcsSetpoint, PlugState

log = logging.getLogger(__name__)

#: A frame ordinal no frame reaches (no confirmation yet).
NEVER = 1 << 62


# --------------------------------------------------------------------------- driver


@dataclasses.dataclass
class _PlugView:
    """What the driver knows of one plug, assembled from the frames."""

    plug_id: str
    p_max_kw: float
    status: PlugStatusFrame | None = None
    session: PlugSessionFrame | None = None
    departure: PlugDepartureFrame | None = None
    meter: PlugMeterFrame | None = None
    status_at: float = -1e9
    #: Ordinal of the frame (count of frames received) that brought ``status``.
    status_seq: int = -1

    def on_status(self, frame: PlugStatusFrame, mono: float, seq: int = -1) -> None:
        if self.status is None or self.status.session_id != frame.session_id:
            # A new session (or none): data of the previous one no longer apply.
            self.session = self.departure = None
            self.meter = None
        self.status = frame
        self.status_at = mono
        self.status_seq = seq

    def tag(self) -> int:
        return session_tag(self.status.session_id if self.status else None)

    def state(self) -> PlugState:
        st = self.status
        sid = st.session_id
        ses = self.session if self.session and self.session.session_tag == self.tag() else None
        dep = (
            self.departure if self.departure and self.departure.session_tag == self.tag() else None
        )
        met = self.meter if self.meter and self.meter.session_tag == self.tag() else None
        return PlugState(
            plug=self.plug_id,
            status=st.status,
            session_id=None if sid is None else str(sid),
            e_ev_kwh=ses.e_ev_kwh if ses and sid is not None else None,
            soc=ses.soc if ses and sid is not None else None,
            soc_target=ses.soc_target if ses and sid is not None else None,
            departure=dep.departure if dep and sid is not None else None,
            p_ev_max_kw=ses.p_ev_max_kw if ses and sid is not None else None,
            p_kw=met.p_kw if met else None,
            e_delivered_kwh=met.e_delivered_kwh if met and sid is not None else None,
            limit_kw=st.limit_kw,
        )


class EvcsCanDriver(Driver):
    """Driver of an OCPP-like charging station on CAN (``driver: evcs_can``).

    Frames of the station (node ``node_id``) are received by python-can's notifier and assembled
    per plug; :meth:`read` returns the assembled :class:`EvcsMeasurement` (plugs in the
    order of the station's config, ids from the config). A set-point becomes one
    ``ChargingLimit`` frame per plug, valid for ``valid_until - now``, confirmed by the
    station echoing its request id. A controller heartbeat is sent every
    ``heartbeat_s``.

    Parameters
    ----------
    device_cfg : EvcsCanDevice
        ``interface``, ``channel``, ``host``/``port`` (socketcand), ``dbc``, ``node_id``,
        ``poll_s``, ``timeout_s``.
    bus : evdispatch.bus.Bus
    site_cfg : SiteView
        Gives the station (``resources.evcs`` of the same id: plugs and their ratings).
    station : StationView, optional
        The station resource, instead of looking it up in ``site_cfg``.
    stale_s : float, optional
        A read fails when no ``StationStatus`` frame came for this long [s]
        (default ``max(1, 3 poll_s)``).
    heartbeat_s : float
        Period of the controller heartbeat [s].
    **kwargs
        Passed to :class:`evdispatch.drivers.base.Driver` (``now``, backoff, health period).

    Notes
    -----
    Counters added to the base ones: ``frames`` (decoded), ``bad_frames`` (undecodable
    frames of the station: wrong length, value out of range; skipped), ``limits_sent``,
    ``limits_confirmed``, ``limits_rejected`` (LimitReject frames), ``heartbeats``.

    A lost socketcand server is seen as silence: python-can's client does not report the
    closed TCP connection, so the read fails after :meth:`stale_limit_s` (or at the next heartbeat
    send), the link is closed and re-opened with the base's backoff. ``ValidFor`` is
    counted on the station's clock from receipt: driver and station need not share a clock.

    Clocks: the limit's validity and the heartbeat (period and time field) follow the
    driver's ``now``/``sleep`` (the simulated clock in a simulation: the station counts its
    fail-safe on that clock); the silence of the link (``stale_s``) and the transport's
    time-outs stay on the monotonic wall clock, as the station's frame cadence is that of the
    wire, not of the simulated process; which status frames follow a confirmation is told by
    the order of the frames.
    """

    kind = "evcs_can"
    measurement_type = EvcsMeasurement
    setpoint_type = EvcsSetpoint

    def __init__(
        self,
        device_cfg: EvcsCanDevice,
        bus: Bus,
        *,
        site_cfg: SiteView | None = None,
        station: StationView | None = None,
        stale_s: float | None = None,
        heartbeat_s: float = 1.0,
        **kwargs,
    ):
        super().__init__(device_cfg, bus, site_cfg=site_cfg, **kwargs)
        if station is None:
            if site_cfg is None:
                raise CanFrameError(f"{self.device_id}: needs site_cfg or station")
            station = station_of(site_cfg, self.device_id)
        self.station = station
        self.interface = device_cfg.interface
        self.channel = device_cfg.channel
        self.host = device_cfg.host
        self.port = device_cfg.port
        self.codec = EvcsCodec(self.resolve(device_cfg.dbc), node_id=device_cfg.node_id)
        self.stale_s = float(stale_s) if stale_s else max(1.0, 3.0 * self.poll_s)
        self.heartbeat_s = float(heartbeat_s)
        self.plug_ids = [p.id for p in station.plugs]
        self._plug_max = {p.id: float(p.p_max_kw) for p in station.plugs}
        self.counters.update(
            frames=0, bad_frames=0, limits_sent=0, limits_confirmed=0, limits_rejected=0,
            heartbeats=0
        )
        self._can = None
        self._notifier: can.Notifier | None = None
        self._hb_task: asyncio.Task | None = None
        self._link_error: Exception | None = None
        self._station: StationStatusFrame | None = None
        self._station_at = -1e9
        self._plugs: list[_PlugView] = []
        self._request_id = 0
        self._hb_counter = 0
        self._ack: asyncio.Event | None = None
        # Ordinal of the last received frame when the station confirmed the limit: the
        # order of frames, not a clock, tells which statuses came after the confirmation.
        self._confirmed_seq = NEVER
        self._rx_seq = 0
        self._rejected: LimitRejectFrame | None = None
        self._station_gaps: collections.deque = collections.deque(maxlen=16)
        self._ready: asyncio.Event | None = None

    # ------------------------------------------------------------------ link

    def _filters(self) -> list[dict]:
        ids = [
            self.codec.frame_id(c)
            for c in (
                StationStatusFrame,
                PlugStatusFrame,
                PlugSessionFrame,
                PlugDepartureFrame,
                PlugMeterFrame,
                LimitRejectFrame,
            )
        ]
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    async def connect(self) -> None:
        self._reset_state()
        if self.interface == "socketcand":
            # python-can's client retries a refused connection in a tight loop for 10 s:
            # probe the server first so that a down server fails fast.
            _r, w = await asyncio.open_connection(self.host, int(self.port))
            w.close()
            with contextlib.suppress(Exception):
                await w.wait_closed()
        self._can = await in_thread(
            open_can_bus, self.interface, self.channel, self.host, self.port, self._filters()
        )
        self._notifier = notify(self._can, self._on_frame, self._on_link_error)
        if self.controller_alive is not False:
            self._send(HeartbeatFrame(self._hb_counter, self._hb_time()))
        self._hb_task = asyncio.create_task(
            self._heartbeat_loop(), name=f"{self.device_id}-heartbeat"
        )
        # Connected = the station talks: its status and every plug's (the base bounds the
        # wait by timeout_s).
        await self._ready.wait()

    async def close(self) -> None:
        task, self._hb_task = self._hb_task, None
        if task is not None:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        notifier, self._notifier = self._notifier, None
        stop_notifier(notifier)
        bus, self._can = self._can, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()

    def _reset_state(self) -> None:
        self._link_error = None
        self._station = None
        self._station_at = -1e9
        self._plugs = [_PlugView(p.id, float(p.p_max_kw)) for p in self.station.plugs]
        self._ack = asyncio.Event()
        # Ordinal of the last received frame when the station confirmed the limit: the
        # order of frames, not a clock, tells which statuses came after the confirmation.
        self._confirmed_seq = NEVER
        self._rx_seq = 0
        self._rejected: LimitRejectFrame | None = None
        self._station_gaps: collections.deque = collections.deque(maxlen=16)
        self._ready = asyncio.Event()

    def _on_link_error(self, exc: Exception) -> None:
        self._link_error = exc

    def _send(self, frame) -> None:
        if self._can is None:
            raise CanFrameError(f"{self.device_id}: CAN bus not open")
        arb_id, data = self.codec.encode(frame)
        self._can.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))

    def _hb_time(self) -> int:
        """The heartbeat's time field: UNIX seconds of the driver's clock (mod 2**32)."""
        return int(self.now().timestamp()) & 0xFFFFFFFF

    async def _heartbeat_loop(self) -> None:
        # The station's fail-safe counts the controller's silence on the simulated clock:
        # the heartbeat period must be on that clock too.
        sleep = self.sleep or asyncio.sleep
        while True:
            await sleep(self.heartbeat_s)
            if self.controller_alive is False:  # the station's fail-safe counts from here
                continue
            self._hb_counter = (self._hb_counter + 1) & 0xFF
            try:
                self._send(HeartbeatFrame(self._hb_counter, self._hb_time()))
            except Exception as exc:  # noticed by the next read
                self._link_error = exc
                return
            self.counters["heartbeats"] += 1

    # ------------------------------------------------------------------ receive

    def _on_frame(self, msg) -> None:
        try:
            frame = self.codec.decode_message(msg)
        except CanFrameError as exc:
            self.counters["bad_frames"] += 1
            log.warning("%s: bad CAN frame skipped: %s", self.device_id, exc)
            return
        if frame is None:
            return  # another node's traffic
        mono = time.monotonic()
        self._rx_seq += 1
        if isinstance(frame, LimitRejectFrame):
            self.counters["limits_rejected"] += 1
            if frame.request_id == self._request_id and self._ack is not None:
                self._rejected = frame
                self._ack.set()
            return
        if isinstance(frame, StationStatusFrame):
            if self._station is not None:
                self._station_gaps.append(mono - self._station_at)
            self._station, self._station_at = frame, mono
            if self._ack is not None and frame.last_request_id == self._request_id:
                self._ack.set()
        elif isinstance(frame, (ChargingLimitFrame, HeartbeatFrame)):
            return  # our own kind of frames from another controller
        else:
            if frame.plug_idx >= len(self._plugs):
                self.counters["bad_frames"] += 1
                log.warning(
                    "%s: frame for unknown plug index %d skipped", self.device_id, frame.plug_idx
                )
                return
            view = self._plugs[frame.plug_idx]
            if isinstance(frame, PlugStatusFrame):
                view.on_status(frame, mono, self._rx_seq)
            elif isinstance(frame, PlugSessionFrame):
                view.session = frame
            elif isinstance(frame, PlugDepartureFrame):
                view.departure = frame
            elif isinstance(frame, PlugMeterFrame):
                view.meter = frame
        self.counters["frames"] += 1
        if (
            not self._ready.is_set()
            and self._station is not None
            and all(v.status is not None for v in self._plugs)
        ):
            self._ready.set()

    # ------------------------------------------------------------------ Driver surface

    async def read(self) -> EvcsMeasurement:
        if self._link_error is not None:
            raise CanFrameError(f"CAN link failed: {self._link_error}")
        age = time.monotonic() - self._station_at
        if self._station is None or age > self.stale_limit_s():
            raise TimeoutError(f"no StationStatus frame for {min(age, 9e9):.3g} s")
        missing = [
            v.plug_id
            for v in self._plugs
            if v.status is None or time.monotonic() - v.status_at > self.stale_s
        ]
        if missing:
            raise TimeoutError(f"no recent PlugStatus frame for plug(s) {', '.join(missing)}")
        return EvcsMeasurement(
            device=self.device_id, valid=True, ts=self.now(), plugs=[v.state() for v in self._plugs]
        )

    @property
    def station_status(self) -> StationStatusFrame | None:
        """The station's last StationStatus frame (None before the first, or after a link
        loss): its alive counter tells which of the station's transmits has arrived."""
        return self._station

    def frames_mark(self) -> int | None:
        st = self._station
        return None if st is None else st.alive_counter

    def stale_limit_s(self) -> float:
        """Silence of the station after which a read fails [s]: ``stale_s``, or sooner,
        three times the longest of the last gaps between its StationStatus frames (at
        least 0.5 s), so that a dead station is seen within a few of its own cycles."""
        if len(self._station_gaps) < 4:
            return self.stale_s
        return min(self.stale_s, max(0.5, 3.0 * max(self._station_gaps)))

    def clamp(self, setpoint):
        """Keep the plugs of this station, each limit in [0, plug p_max_kw]; None if none."""
        return clamp_plug_limits(setpoint, self._plug_max, self.device_id)

    async def write(self, setpoint) -> None:
        valid_for_s = (setpoint.valid_until - self.now()).total_seconds()
        if valid_for_s <= 0:
            raise TimeoutError("set-point expired before it could be sent")
        valid_for_s = min(valid_for_s, 4294967.0)
        self._request_id = (self._request_id + 1) & 0xFF
        self._ack.clear()
        self._rejected = None
        for plug, limit in setpoint.limits_kw.items():
            idx = self.plug_ids.index(plug)
            self._send(
                ChargingLimitFrame(idx, round(limit, 1), round(valid_for_s, 3), self._request_id)
            )
            self.counters["limits_sent"] += 1
        if not await wait_event(self._ack, max(0.05, 0.8 * self.timeout_s)):
            raise TimeoutError(f"the station did not confirm request {self._request_id}")
        rej = self._rejected
        if rej is not None:
            raise CanFrameError(
                f"the station rejected request {rej.request_id} for plug index "
                f"{rej.plug_idx}: {rej.reason}"
            )
        self.counters["limits_confirmed"] += 1
        self._confirmed_seq = self._rx_seq

    def holds(self, meas, setpoint) -> bool | None:
        """Whether every plug of ``setpoint`` reports its controller limit in force.

        Only PlugStatus frames sent after the station confirmed the limit count (older ones
        may still show the previous limit); None until each plug has sent one.
        """
        for plug, limit in setpoint.limits_kw.items():
            view = self._plugs[self.plug_ids.index(plug)]
            st = view.status
            if st is None or view.status_seq <= self._confirmed_seq:
                return None
            if not st.limit_active or st.limit_kw is None or abs(st.limit_kw - limit) > 0.051:
                return False
        return True

    async def on_expired(self, setpoint) -> None:
        """Clear the expired limits (the station also expires them by itself); nothing once
        the controller is gone, whose silence the station's fail-safe counts."""
        if self.controller_alive is False:
            return
        self._request_id = (self._request_id + 1) & 0xFF
        for plug in setpoint.limits_kw:
            if plug in self.plug_ids:
                self._send(
                    ChargingLimitFrame(self.plug_ids.index(plug), None, None, self._request_id)
                )


DRIVER = EvcsCanDriver
