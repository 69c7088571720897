"""OCPP-like EV charging station over CAN: the frame codec and the driver.

The wire format is ``config/can/evcs.dbc`` (classic CAN, 8-byte frames, 11-bit ids, Intel
byte order), encoded and decoded with cantools; the transport is python-can, chosen by the
device configuration (``virtual`` in-process, ``socketcand`` over TCP, ``socketcan`` on a
lab PC's ``can0``).

Charger -> controller, cyclic and on change, per plug (``PlugIdx`` in byte 0 = index of the
plug in the station's configured plug list):

- ``StationStatus``: number of plugs, alive counter, station power and its maximum, the last
  accepted request id, controller heartbeat state;
- ``PlugStatus``: status (available, preparing, charging, suspended, faulted), session id,
  the limit in force and whether it is a controller limit (OCPP StatusNotification);
- ``PlugSession``: EV battery capacity, SoC, target SoC, EV maximum power;
- ``PlugDeparture``: expected departure (UTC seconds);
- ``PlugMeter``: active power and energy delivered in the session (OCPP MeterValues).

Controller -> charger: ``ChargingLimit`` (a plug's power limit valid for a duration from its
receipt, OCPP SetChargingProfile; "n/a" clears it) and ``ControllerHeartbeat``.

A station configured with ``node_id`` N uses the DBC ids + N. Raw all-ones (or 0 for the
departure and session id) values marked ``n/a`` in the DBC value tables decode to ``None``.
The codec (:class:`EvcsCodec`, the ``*Frame`` dataclasses) is pure and shared with the
simulator (:mod:`evdispatch.sim_devices.evcs`), so both ends of the wire use one definition.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import datetime as dt
import logging
import math
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Any

import can
import cantools

from evdispatch.drivers.base import Driver
from evdispatch.errors import EvDispatchError
from evdispatch.messages import EvcsMeasurement, EvcsSetpoint, PlugState

log = logging.getLogger(__name__)

#: The DBC shipped with the project (a device config's ``dbc`` overrides it).
#: The bundled DBC (package data of :mod:`evdispatch.sites`).
DEFAULT_DBC = Path(str(resources.files("evdispatch.sites") / "can" / "evcs.dbc"))

#: Plug status names, by their raw value in ``PlugStatus.Status``.
PLUG_STATUSES = ("available", "preparing", "charging", "suspended", "faulted")

#: Value-table names that stand for "no value".
_NA_NAMES = frozenset({"n/a", "none"})

#: Number of ids reserved per message for the station node ids (0..15).
N_NODES = 16


class CanFrameError(EvDispatchError):
    """A CAN frame is unknown, has the wrong length, or carries an out-of-range value."""


# --------------------------------------------------------------------------- frames


@dataclasses.dataclass(frozen=True)
class StationStatusFrame:
    """Station summary (charger -> controller).

    Attributes
    ----------
    n_plugs : int
    alive_counter : int
        Rolling counter 0..255, incremented by the charger at every cycle.
    p_station_max_kw : float or None
        Station power limit [kW].
    p_station_kw : float or None
        Total power drawn by the EVs [kW], load convention.
    last_request_id : int
        ``request_id`` of the last accepted :class:`ChargingLimitFrame`.
    heartbeat_ok : bool
        The controller heartbeat is fresh.
    """

    n_plugs: int
    alive_counter: int
    p_station_max_kw: float | None
    p_station_kw: float | None
    last_request_id: int = 0
    heartbeat_ok: bool = False


@dataclasses.dataclass(frozen=True)
class PlugStatusFrame:
    """Plug status and limit in force (charger -> controller).

    Attributes
    ----------
    plug_idx : int
        Index of the plug in the station's configured plug list.
    status : {"available", "preparing", "charging", "suspended", "faulted"}
    session_id : int or None
        Session id 1..2**32-2, None when no EV is connected.
    limit_kw : float or None
        Power limit in force on the plug (controller limit or default) [kW].
    limit_active : bool
        True while a controller limit (not the default) is in force.
    """

    plug_idx: int
    status: str
    session_id: int | None
    limit_kw: float | None
    limit_active: bool = False


@dataclasses.dataclass(frozen=True)
class PlugSessionFrame:
    """Session data reported by the EV (charger -> controller).

    Attributes
    ----------
    plug_idx : int
    session_tag : int
        Low 8 bits of the session id.
    e_ev_kwh : float or None
        EV battery capacity [kWh].
    soc, soc_target : float or None
        State of charge now and requested at departure [0..1] (percent on the wire).
    p_ev_max_kw : float or None
        Maximum charging power the EV accepts [kW].
    """

    plug_idx: int
    session_tag: int
    e_ev_kwh: float | None
    soc: float | None
    soc_target: float | None
    p_ev_max_kw: float | None


@dataclasses.dataclass(frozen=True)
class PlugDepartureFrame:
    """Expected departure of the EV (charger -> controller).

    Attributes
    ----------
    plug_idx : int
    session_tag : int
    departure : datetime or None
        Aware UTC, whole seconds on the wire.
    """

    plug_idx: int
    session_tag: int
    departure: dt.datetime | None


@dataclasses.dataclass(frozen=True)
class PlugMeterFrame:
    """Meter values of a plug (charger -> controller).

    Attributes
    ----------
    plug_idx : int
    session_tag : int
    p_kw : float or None
        Active power [kW], load convention (charging > 0), 10 W resolution.
    e_delivered_kwh : float or None
        Energy delivered in the session [kWh], 1 Wh resolution.
    """

    plug_idx: int
    session_tag: int
    p_kw: float | None
    e_delivered_kwh: float | None


@dataclasses.dataclass(frozen=True)
class ChargingLimitFrame:
    """Charging limit of one plug (controller -> charger), OCPP SetChargingProfile.

    Attributes
    ----------
    plug_idx : int
    limit_kw : float or None
        Maximum charging power [kW], 100 W resolution; None clears the limit (the charger
        reverts to its default at once).
    valid_for_s : float or None
        Validity from the receipt on the charger [s], ms resolution; None = no expiry.
    request_id : int
        Rolling id 0..255, echoed in ``StationStatus.last_request_id``.
    """

    plug_idx: int
    limit_kw: float | None
    valid_for_s: float | None
    request_id: int = 0


@dataclasses.dataclass(frozen=True)
class HeartbeatFrame:
    """Controller heartbeat (controller -> charger).

    Attributes
    ----------
    counter : int
        Rolling counter 0..255.
    unix_time_s : int
        Controller clock, whole seconds since 1970 (informational).
    """

    counter: int
    unix_time_s: int


Frame = (
    StationStatusFrame
    | PlugStatusFrame
    | PlugSessionFrame
    | PlugDepartureFrame
    | PlugMeterFrame
    | ChargingLimitFrame
    | HeartbeatFrame
)

# frame class -> (DBC message, [(field, signal, kind)]); kind says how to convert:
# "int" raw integer, "num" scaled number (None <-> n/a), "bool", "status", "pct" fraction
# <-> percent, "time" aware datetime <-> unix seconds, "sid" session id (None <-> 0).
_LAYOUT: dict[type, tuple[str, list[tuple[str, str, str]]]] = {
    StationStatusFrame: (
        "StationStatus",
        [
            ("n_plugs", "NumPlugs", "int"),
            ("alive_counter", "AliveCounter", "int"),
            ("p_station_max_kw", "StationPowerMax", "num"),
            ("p_station_kw", "StationPower", "num"),
            ("last_request_id", "LastRequestId", "int"),
            ("heartbeat_ok", "HeartbeatOk", "bool"),
        ],
    ),
    PlugStatusFrame: (
        "PlugStatus",
        [
            ("plug_idx", "PlugIdx", "int"),
            ("status", "Status", "status"),
            ("session_id", "SessionId", "sid"),
            ("limit_kw", "LimitApplied", "num"),
            ("limit_active", "LimitActive", "bool"),
        ],
    ),
    PlugSessionFrame: (
        "PlugSession",
        [
            ("plug_idx", "PlugIdx", "int"),
            ("session_tag", "SessionTag", "int"),
            ("e_ev_kwh", "EvEnergyCapacity", "num"),
            ("soc", "Soc", "pct"),
            ("soc_target", "SocTarget", "pct"),
            ("p_ev_max_kw", "EvMaxPower", "num"),
        ],
    ),
    PlugDepartureFrame: (
        "PlugDeparture",
        [
            ("plug_idx", "PlugIdx", "int"),
            ("session_tag", "SessionTag", "int"),
            ("departure", "DepartureTime", "time"),
        ],
    ),
    PlugMeterFrame: (
        "PlugMeter",
        [
            ("plug_idx", "PlugIdx", "int"),
            ("session_tag", "SessionTag", "int"),
            ("p_kw", "PowerActive", "num"),
            ("e_delivered_kwh", "EnergyDelivered", "num"),
        ],
    ),
    ChargingLimitFrame: (
        "ChargingLimit",
        [
            ("plug_idx", "PlugIdx", "int"),
            ("limit_kw", "LimitPower", "num"),
            ("valid_for_s", "ValidFor", "num"),
            ("request_id", "RequestId", "int"),
        ],
    ),
    HeartbeatFrame: (
        "ControllerHeartbeat",
        [
            ("counter", "Counter", "int"),
            ("unix_time_s", "UnixTime", "int"),
        ],
    ),
}


def session_tag(session_id: int | None) -> int:
    """Low 8 bits of a session id (0 for no session), as carried by the per-session frames."""
    return 0 if session_id is None else int(session_id) & 0xFF


class EvcsCodec:
    """Encode and decode the frames of ``evcs.dbc`` for one station node.

    Parameters
    ----------
    dbc_path : str or Path, optional
        The DBC file; the project's ``config/can/evcs.dbc`` by default.
    node_id : int
        Station node id 0..15, added to every DBC frame id.

    Notes
    -----
    Pure: no I/O besides reading the DBC once. :meth:`encode` raises
    :class:`CanFrameError` for a value out of the signal's range; :meth:`decode` raises it for
    an unknown id, a wrong length or a raw value out of range (a "bad frame").
    """

    def __init__(self, dbc_path: str | Path | None = None, node_id: int = 0):
        if not 0 <= int(node_id) < N_NODES:
            raise CanFrameError(f"node_id must be 0..{N_NODES - 1}, got {node_id}")
        path = Path(dbc_path) if dbc_path is not None else DEFAULT_DBC
        try:
            self.db = cantools.database.load_file(str(path), strict=True)
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise CanFrameError(f"cannot load CAN database {path}: {exc}") from exc
        self.node_id = int(node_id)
        self._by_class: dict[type, Any] = {}
        self._by_id: dict[int, tuple[type, Any]] = {}
        for cls, (name, fields) in _LAYOUT.items():
            try:
                msg = self.db.get_message_by_name(name)
            except KeyError:
                raise CanFrameError(f"{path}: message {name} missing") from None
            for _, sig, _ in fields:
                msg.get_signal_by_name(sig)  # KeyError on a DBC that does not match
            self._by_class[cls] = msg
            self._by_id[msg.frame_id + self.node_id] = (cls, msg)

    # ------------------------------------------------------------------ ids

    def frame_id(self, cls: type) -> int:
        """CAN id of frames of class ``cls`` for this node."""
        return self._by_class[cls].frame_id + self.node_id

    def knows(self, arbitration_id: int) -> bool:
        """True when ``arbitration_id`` is one of this node's frames."""
        return arbitration_id in self._by_id

    # ------------------------------------------------------------------ encode

    def encode(self, frame: Frame) -> tuple[int, bytes]:
        """Encode a frame.

        Parameters
        ----------
        frame : one of the ``*Frame`` dataclasses

        Returns
        -------
        (int, bytes)
            Arbitration id (11-bit) and the 8 data bytes.
        """
        cls = type(frame)
        msg = self._by_class.get(cls)
        if msg is None:
            raise CanFrameError(f"not an EVCS frame: {cls.__name__}")
        raw = {}
        for field, sig_name, kind in _LAYOUT[cls][1]:
            sig = msg.get_signal_by_name(sig_name)
            raw[sig_name] = _to_raw(sig, getattr(frame, field), kind, msg.name)
        try:
            data = msg.encode(raw, scaling=False, strict=True)
        except (cantools.database.EncodeError, ValueError) as exc:
            raise CanFrameError(f"cannot encode {msg.name}: {exc}") from exc
        return msg.frame_id + self.node_id, bytes(data)

    # ------------------------------------------------------------------ decode

    def decode_message(self, msg: can.Message) -> Frame | None:
        """Decode a received CAN message if it is one of this node's frames, else None.

        Error and remote frames, extended ids and ids of other nodes are not this node's
        frames (None). Raises :class:`CanFrameError` for a frame of this node whose data does
        not decode.
        """
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return None
        if not self.knows(msg.arbitration_id):
            return None
        return self.decode(msg.arbitration_id, msg.data)

    def decode(self, arbitration_id: int, data: bytes | bytearray) -> Frame:
        """Decode a frame of this node.

        Parameters
        ----------
        arbitration_id : int
        data : bytes

        Returns
        -------
        one of the ``*Frame`` dataclasses

        Raises
        ------
        CanFrameError
            Unknown id, length other than the DBC's, raw value out of the signal's range.
        """
        entry = self._by_id.get(arbitration_id)
        if entry is None:
            raise CanFrameError(f"unknown CAN id 0x{arbitration_id:03X} for node {self.node_id}")
        cls, msg = entry
        if len(data) != msg.length:
            raise CanFrameError(
                f"{msg.name} (0x{arbitration_id:03X}) has {len(data)} bytes, expected {msg.length}"
            )
        try:
            raw = msg.decode(bytes(data), decode_choices=False, scaling=False)
        except (cantools.database.DecodeError, ValueError) as exc:
            raise CanFrameError(f"cannot decode {msg.name}: {exc}") from exc
        values = {}
        for field, sig_name, kind in _LAYOUT[cls][1]:
            sig = msg.get_signal_by_name(sig_name)
            values[field] = _from_raw(sig, raw[sig_name], kind, msg.name)
        return cls(**values)


def _na_raw(sig) -> int | None:
    for raw, name in (sig.conversion.choices or {}).items():
        if str(name) in _NA_NAMES:
            return int(raw)
    return None


def _to_raw(sig, value: Any, kind: str, msg_name: str) -> int:
    where = f"{msg_name}.{sig.name}"
    if value is None:
        na = _na_raw(sig)
        if na is None:
            raise CanFrameError(f"{where} has no n/a value and cannot be None")
        return na
    if kind == "status":
        try:
            return PLUG_STATUSES.index(value)
        except ValueError:
            raise CanFrameError(f"{where}: unknown plug status {value!r}") from None
    if kind == "bool":
        return 1 if value else 0
    if kind == "time":
        if not isinstance(value, dt.datetime) or value.tzinfo is None:
            raise CanFrameError(f"{where}: expected an aware datetime, got {value!r}")
        value = round(value.timestamp())
    elif kind == "pct":
        value = float(value) * 100.0
    elif kind == "sid":
        value = int(value)
    if isinstance(value, float) and not math.isfinite(value):
        raise CanFrameError(f"{where}: value {value!r} is not finite")
    raw = int(round(sig.conversion.numeric_scaled_to_raw(value)))
    lo, hi = _raw_range(sig)
    if not lo <= raw <= hi or raw == _na_raw(sig):
        raise CanFrameError(
            f"{where}: value {value!r} out of range [{sig.minimum}, {sig.maximum}] {sig.unit or ''}"
        )
    return raw


def _raw_range(sig) -> tuple[int, int]:
    conv = sig.conversion
    a = conv.numeric_scaled_to_raw(sig.minimum) if sig.minimum is not None else None
    b = conv.numeric_scaled_to_raw(sig.maximum) if sig.maximum is not None else None
    full_lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    full_hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    lo = full_lo if a is None else max(full_lo, math.ceil(min(a, b) - 1e-6))
    hi = full_hi if b is None else min(full_hi, math.floor(max(a, b) + 1e-6))
    return lo, hi


def _from_raw(sig, raw: int, kind: str, msg_name: str) -> Any:
    raw = int(raw)
    if raw == _na_raw(sig):
        if kind in ("bool", "int", "status"):
            raise CanFrameError(f"{msg_name}.{sig.name}: raw {raw} is not allowed")
        return None
    lo, hi = _raw_range(sig)
    if not lo <= raw <= hi:
        raise CanFrameError(f"{msg_name}.{sig.name}: raw value {raw} out of range [{lo}, {hi}]")
    if kind == "status":
        return PLUG_STATUSES[raw]
    if kind == "bool":
        return bool(raw)
    if kind in ("int", "sid"):
        return raw
    if kind == "time":
        return dt.datetime.fromtimestamp(int(raw), dt.UTC)
    value = float(sig.conversion.raw_to_scaled(raw, decode_choices=False))
    # Round away the binary noise of raw * scale (42.300000000000004 -> 42.3).
    scale = abs(float(sig.conversion.scale)) or 1.0
    ndigits = max(0, -math.floor(math.log10(scale))) + 1
    if kind == "pct":
        return round(value / 100.0, ndigits + 2)
    return round(value, ndigits)


# --------------------------------------------------------------------------- transport


def _field(cfg: Any, name: str, default: Any = None) -> Any:
    """A config field of a pydantic model, an object or a mapping."""
    if isinstance(cfg, dict):
        return cfg.get(name, default)
    return getattr(cfg, name, default)


def open_can_bus(
    interface: str, channel: str, host: str | None = None, port: int | None = None, can_filters=None
):
    """Open a python-can bus of the configured interface (blocking; see :class:`CanReader`).

    Parameters
    ----------
    interface : {"virtual", "socketcand", "socketcan"}
    channel : str
        Virtual channel name, socketcand's remote interface, or the local CAN interface.
    host, port : str, int
        socketcand server (``socketcand`` only).
    can_filters : list of dict, optional
        python-can acceptance filters.
    """
    if interface == "virtual":
        return can.Bus(
            interface="virtual",
            channel=channel,
            receive_own_messages=False,
            can_filters=can_filters,
        )
    if interface == "socketcand":
        if host is None or port is None:
            raise CanFrameError("interface socketcand needs host and port")
        return can.Bus(
            interface="socketcand",
            channel=channel,
            host=host,
            port=int(port),
            tcp_tune=True,
            can_filters=can_filters,
        )
    if interface == "socketcan":
        return can.Bus(interface="socketcan", channel=channel, can_filters=can_filters)
    raise CanFrameError(f"unknown CAN interface {interface!r} (virtual, socketcand, socketcan)")


async def wait_event(event: asyncio.Event, timeout_s: float) -> bool:
    """Wait for ``event`` at most ``timeout_s`` [s]; True if it was set.

    Unlike ``asyncio.wait_for`` on Python 3.11 this never swallows a cancellation that
    coincides with the event being set.
    """
    if event.is_set():
        return True
    waiter = asyncio.ensure_future(event.wait())
    try:
        done, _ = await asyncio.wait({waiter}, timeout=timeout_s)
    finally:
        if not waiter.done():
            waiter.cancel()
    return bool(done)


class CanReader:
    """Receive frames of a python-can bus into an asyncio loop, on one small thread.

    ``on_frame(msg)`` runs in the loop for every frame; ``on_error(exc)`` runs in the loop
    once if the bus fails, and the thread ends (unlike ``can.Notifier``, which keeps
    spinning on a dead link).

    Parameters
    ----------
    bus : can.BusABC
    on_frame : callable
    on_error : callable, optional
    name : str
        Thread name.
    """

    def __init__(self, bus, on_frame, on_error=None, name: str = "can-rx"):
        self.bus = bus
        self.on_frame = on_frame
        self.on_error = on_error
        self.name = name
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        loop = self._loop
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except Exception as exc:  # the link is gone: report once and end
                if not self._stop.is_set() and self.on_error is not None:
                    with contextlib.suppress(RuntimeError):
                        loop.call_soon_threadsafe(self.on_error, exc)
                return
            if msg is not None and not self._stop.is_set():
                try:
                    loop.call_soon_threadsafe(self.on_frame, msg)
                except RuntimeError:  # loop closed
                    return

    async def stop(self) -> None:
        """Stop the thread and wait for it (the bus stays open)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread.is_alive():
            await asyncio.to_thread(thread.join, 2.0)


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

    def on_status(self, frame: PlugStatusFrame, mono: float) -> None:
        if self.status is None or self.status.session_id != frame.session_id:
            # A new session (or none): data of the previous one no longer apply.
            self.session = self.departure = None
            self.meter = None
        self.status = frame
        self.status_at = mono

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

    Frames of the station (node ``node_id``) are received on a reader thread and assembled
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
    site_cfg : SiteConfig
        Gives the station (``resources.evcs`` of the same id: plugs and their ratings).
    station : Evcs, optional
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
    ``limits_confirmed``, ``heartbeats``.

    A lost socketcand server is seen as silence: python-can's client does not report the
    closed TCP connection, so the read fails after ``stale_s`` (or at the next heartbeat
    send), the link is closed and re-opened with the base's backoff. ``ValidFor`` is
    counted on the station's clock from receipt: driver and station need not share a clock.
    """

    kind = "evcs_can"
    measurement_type = EvcsMeasurement
    setpoint_type = EvcsSetpoint

    def __init__(
        self,
        device_cfg,
        bus,
        *,
        site_cfg=None,
        station=None,
        stale_s: float | None = None,
        heartbeat_s: float = 1.0,
        **kwargs,
    ):
        super().__init__(device_cfg, bus, site_cfg=site_cfg, **kwargs)
        if station is None:
            if site_cfg is None:
                raise CanFrameError(f"{self.device_id}: needs site_cfg or station")
            station = site_cfg.resource(self.device_id)
        self.station = station
        self.interface = _field(device_cfg, "interface")
        self.channel = _field(device_cfg, "channel")
        self.host = _field(device_cfg, "host")
        self.port = _field(device_cfg, "port")
        self.codec = EvcsCodec(
            self.resolve(_field(device_cfg, "dbc", "can/evcs.dbc")),
            node_id=_field(device_cfg, "node_id", 0) or 0,
        )
        self.stale_s = float(stale_s) if stale_s else max(1.0, 3.0 * self.poll_s)
        self.heartbeat_s = float(heartbeat_s)
        self.plug_ids = [p.id for p in station.plugs]
        self._plug_max = {p.id: float(p.p_max_kw) for p in station.plugs}
        self.counters.update(
            frames=0, bad_frames=0, limits_sent=0, limits_confirmed=0, heartbeats=0
        )
        self._can = None
        self._reader: CanReader | None = None
        self._hb_task: asyncio.Task | None = None
        self._link_error: Exception | None = None
        self._station: StationStatusFrame | None = None
        self._station_at = -1e9
        self._plugs: list[_PlugView] = []
        self._request_id = 0
        self._hb_counter = 0
        self._ack: asyncio.Event | None = None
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
        self._can = await _in_thread(
            open_can_bus, self.interface, self.channel, self.host, self.port, self._filters()
        )
        self._reader = CanReader(
            self._can, self._on_frame, self._on_link_error, name=f"evcs-can-rx {self.device_id}"
        )
        self._reader.start()
        self._send(HeartbeatFrame(self._hb_counter, int(time.time()) & 0xFFFFFFFF))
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
        reader, self._reader = self._reader, None
        if reader is not None:
            await reader.stop()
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
        self._ready = asyncio.Event()

    def _on_link_error(self, exc: Exception) -> None:
        self._link_error = exc

    def _send(self, frame) -> None:
        if self._can is None:
            raise CanFrameError(f"{self.device_id}: CAN bus not open")
        arb_id, data = self.codec.encode(frame)
        self._can.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))

    async def _heartbeat_loop(self) -> None:
        while True:
            await asyncio.sleep(self.heartbeat_s)
            self._hb_counter = (self._hb_counter + 1) & 0xFF
            try:
                self._send(HeartbeatFrame(self._hb_counter, int(time.time()) & 0xFFFFFFFF))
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
        if isinstance(frame, StationStatusFrame):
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
                view.on_status(frame, mono)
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
        if self._station is None or age > self.stale_s:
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

    def clamp(self, setpoint):
        """Keep the plugs of this station, each limit in [0, plug p_max_kw]; None if none."""
        limits = {}
        for plug, value in setpoint.limits_kw.items():
            if plug not in self._plug_max:
                log.warning("%s: set-point for unknown plug %r ignored", self.device_id, plug)
                continue
            limits[plug] = min(max(float(value), 0.0), self._plug_max[plug])
        if not limits:
            return None
        if limits == dict(setpoint.limits_kw):
            return setpoint
        return setpoint.model_copy(update={"limits_kw": limits})

    async def write(self, setpoint) -> None:
        valid_for_s = (setpoint.valid_until - self.now()).total_seconds()
        if valid_for_s <= 0:
            raise TimeoutError("set-point expired before it could be sent")
        valid_for_s = min(valid_for_s, 4294967.0)
        self._request_id = (self._request_id + 1) & 0xFF
        self._ack.clear()
        for plug, limit in setpoint.limits_kw.items():
            idx = self.plug_ids.index(plug)
            self._send(
                ChargingLimitFrame(idx, round(limit, 1), round(valid_for_s, 3), self._request_id)
            )
            self.counters["limits_sent"] += 1
        if not await wait_event(self._ack, max(0.05, 0.8 * self.timeout_s)):
            raise TimeoutError(f"the station did not confirm request {self._request_id}")
        self.counters["limits_confirmed"] += 1

    async def on_expired(self, setpoint) -> None:
        """Clear the expired limits (the station also expires them by itself)."""
        self._request_id = (self._request_id + 1) & 0xFF
        for plug in setpoint.limits_kw:
            if plug in self.plug_ids:
                self._send(
                    ChargingLimitFrame(self.plug_ids.index(plug), None, None, self._request_id)
                )


DRIVER = EvcsCanDriver


async def _in_thread(func, *args):
    """Run a blocking call in a worker thread; if the caller is cancelled (timeout), the
    bus it eventually returns is shut down instead of leaking."""
    loop = asyncio.get_running_loop()
    fut = loop.run_in_executor(None, func, *args)
    try:
        return await asyncio.shield(fut)
    except asyncio.CancelledError:

        def _discard(f):
            if not f.cancelled() and f.exception() is None:
                with contextlib.suppress(Exception):
                    f.result().shutdown()

        fut.add_done_callback(_discard)
        raise
