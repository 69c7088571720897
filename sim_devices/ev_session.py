"""EV sessions on a charging station's plugs: the physics shared by the station simulators.

EVs arrive and leave from a session list (``EvSession``-like: arrival, departure, e_kwh,
soc_arrival, soc_target, p_max_kw, optionally plug_id; dataclasses or plain dicts). Each
plug charges its EV with a taper near full (CC-CV-like,
``p <= p_ev_max * min(1, (1 - soc) / taper_band)``), never past the EV's target SoC, within
the plug rating and the limit in force; the station power is shared between plugs by
water-filling.

:class:`StationPhysics` is the one model of both transports: the CAN station
(:mod:`evdispatch.sim_devices.evcs`) and the OCPP 1.6J charge point
(:mod:`evdispatch.sim_devices.ocpp_cp`) subclass it and say only how the limit in force of a
plug is found (:meth:`StationPhysics.limit_in_force`) and what to do after a step
(:meth:`StationPhysics.kick`).

Sign: load convention, ``p_kw >= 0`` is charging power drawn from the grid.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
from types import SimpleNamespace
from typing import Any

import numpy as np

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
        """From an ``EvSession``-like object or a dict (such as :meth:`to_dict`'s)."""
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

    def to_dict(self) -> dict:
        """The session's JSON form (aware ISO times): the one a day cache, a twin child's
        arguments and a report write; :meth:`from_any` reads it back exactly."""
        d = dataclasses.asdict(self)
        d["arrival"], d["departure"] = self.arrival.isoformat(), self.departure.isoformat()
        return d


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


# --------------------------------------------------------------------------- station


#: Counters of the session physics (a subclass adds its transport's).
SESSION_COUNTERS = ("sessions_started", "sessions_ended", "sessions_rejected")


class StationPhysics:
    """The plugs of one charging station and the EVs on them (no transport).

    Parameters
    ----------
    station : StationView
        The resource config (``id``, ``p_max_kw``, ``max_active_plugs``, ``plugs``).
    clock : evdispatch.clock.SimClock
    sessions : iterable, optional
        EV visits (``EvSession``-like or dicts), any order.
    preparing_s : float
        Time from plug-in to charging [s, simulated].
    taper_band : float
        SoC band of the taper below full [-].

    Attributes
    ----------
    plugs : list of PlugSim
    pending : list of SimSession
        Visits not arrived yet, by arrival.
    counters : dict of str to int
        ``sessions_started``, ``sessions_ended``, ``sessions_rejected``.
    """

    def __init__(self, station, clock, sessions=(), *, preparing_s: float = 2.0,
                 taper_band: float = 0.2):
        self.station = station
        self.clock = clock
        self.id = station.id
        self.p_station_max_kw = float(station.p_max_kw)
        self.max_active_plugs = int(station.max_active_plugs)
        self.plugs = [PlugSim(p.id, float(p.p_max_kw)) for p in station.plugs]
        self.preparing_s = float(preparing_s)
        self.taper_band = float(taper_band)
        self.pending = sorted((SimSession.from_any(s) for s in sessions),
                              key=lambda s: s.arrival)
        self.counters: dict[str, int] = dict.fromkeys(SESSION_COUNTERS, 0)
        self._next_session_id = 1
        #: False while the station is powered off (a reboot): no plug draws power.
        self.powered = True

    @property
    def p_kw(self) -> float:
        """Station power drawn now [kW] (load convention)."""
        return float(sum(p.p_kw for p in self.plugs))

    #: Buffers its frames until :meth:`kick` (a CAN station on a manual clock): a lock-step
    #: run releases them once the drivers have read the step and waits until each driver's
    #: ``frames_mark()`` equals :attr:`frames_mark`.
    buffers_frames = False

    @property
    def frames_mark(self) -> int | None:
        """The latest transmit (None: the station does not count them)."""
        return None

    def plug(self, plug_id: str) -> PlugSim:
        for p in self.plugs:
            if p.plug_id == plug_id:
                return p
        raise KeyError(f"{self.id}: no plug {plug_id!r}")

    def add_session(self, session: Any) -> None:
        """Add an EV visit (``EvSession``-like or dict)."""
        self.pending.append(SimSession.from_any(session))
        self.pending.sort(key=lambda s: s.arrival)

    def limit_in_force(self, plug: PlugSim) -> float:
        """The power limit of a plug now [kW] (the transport's limits; default: its rating)."""
        return plug.p_max_kw

    def kick(self) -> None:
        """Called after every step (a transport sends its status at once; default: nothing)."""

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
        if s is None or p.fault or not self.powered or now - p.connected_at < dt.timedelta(seconds=self.preparing_s):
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
