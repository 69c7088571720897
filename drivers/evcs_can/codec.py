"""OCPP-like EV charging station over CAN: the frame codec (pure).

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
cantools does the scaling, the range checks (``strict``) and the value tables (plug status
names, ``n/a``); this module converts units (SoC fraction <-> percent, aware datetimes <->
UNIX seconds) and maps DBC signals to dataclass fields.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cantools
from cantools.database.namedsignalvalue import NamedSignalValue

from evdispatch.drivers.config import bundled_file
from evdispatch.errors import EvDispatchError

if TYPE_CHECKING:  # the codec needs cantools only; python-can is the transport's
    import can

#: The bundled DBC (package data of :mod:`evdispatch.sites`; a device's ``dbc`` overrides it).
DEFAULT_DBC = bundled_file("can/evcs.dbc")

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


@dataclasses.dataclass(frozen=True)
class LimitRejectFrame:
    """Negative acknowledgement of a ChargingLimit frame (charger -> controller).

    Attributes
    ----------
    request_id : int
        RequestId of the rejected frame (0 when the frame was too short to carry one).
    plug_idx : int
        PlugIdx of the rejected frame (255 when the frame was empty).
    reason : {"plug_index", "length", "above_rating", "bad_value"}
    limit_kw : float or None
        The requested limit [kW], None when it could not be decoded.
    """

    request_id: int
    plug_idx: int
    reason: str
    limit_kw: float | None


Frame = (
    StationStatusFrame
    | PlugStatusFrame
    | PlugSessionFrame
    | PlugDepartureFrame
    | PlugMeterFrame
    | ChargingLimitFrame
    | HeartbeatFrame
    | LimitRejectFrame
)

# frame class -> (DBC message, [(field, signal, kind)]); kind says how to convert:
# "int" integer, "num" physical number (None <-> n/a), "bool", "status" value-table name,
# "pct" fraction <-> percent, "time" aware datetime <-> unix seconds, "sid" session id
# (None <-> "none").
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
    LimitRejectFrame: (
        "LimitReject",
        [
            ("request_id", "RequestId", "int"),
            ("plug_idx", "PlugIdx", "int"),
            ("reason", "Reason", "status"),
            ("limit_kw", "LimitRequested", "num"),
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
        values = {}
        for field, sig_name, kind in _LAYOUT[cls][1]:
            sig = msg.get_signal_by_name(sig_name)
            values[sig_name] = _to_signal(sig, getattr(frame, field), kind, msg.name)
        try:  # cantools scales and, strict, checks every value against the signal's range
            data = msg.encode(values, scaling=True, strict=True)
        except (cantools.database.EncodeError, ValueError, KeyError) as exc:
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
            decoded = msg.decode(bytes(data), decode_choices=True, scaling=True)
        except (cantools.database.DecodeError, ValueError) as exc:
            raise CanFrameError(f"cannot decode {msg.name}: {exc}") from exc
        values = {}
        for field, sig_name, kind in _LAYOUT[cls][1]:
            sig = msg.get_signal_by_name(sig_name)
            values[field] = _from_signal(sig, decoded[sig_name], kind, msg.name)
        return cls(**values)

    @property
    def plug_statuses(self) -> tuple[str, ...]:
        """Plug status names of this codec's DBC, by raw value."""
        return _status_names(self.db)


def _na_name(sig) -> str | None:
    """The value-table name of a signal's "no value" (``n/a`` or ``none``), if it has one."""
    for name in (sig.choices or {}).values():
        if str(name) in _NA_NAMES:
            return str(name)
    return None


def _to_signal(sig, value: Any, kind: str, msg_name: str) -> Any:
    """A field in our units -> the signal's physical value (or value-table name) for
    cantools."""
    where = f"{msg_name}.{sig.name}"
    if value is None:
        na = _na_name(sig)
        if na is None:
            raise CanFrameError(f"{where} has no n/a value and cannot be None")
        return na
    if kind == "status":
        if value not in {str(n) for n in (sig.choices or {}).values()} or value in _NA_NAMES:
            raise CanFrameError(f"{where}: unknown plug status {value!r}")
        return value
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
    na = _na_name(sig)
    # A number that lands on the "no value" raw code would come back as None.
    if na is not None and sig.conversion.numeric_scaled_to_raw(value) == \
            sig.conversion.choice_to_number(na):
        raise CanFrameError(f"{where}: value {value!r} is the n/a code of the signal")
    return value


def _from_signal(sig, value: Any, kind: str, msg_name: str) -> Any:
    """The signal's decoded value (physical, or a value-table entry) -> a field in our
    units; a value outside the signal's range is a bad frame."""
    where = f"{msg_name}.{sig.name}"
    if isinstance(value, NamedSignalValue):
        if str(value) in _NA_NAMES:
            if kind in ("bool", "int", "status"):
                raise CanFrameError(f"{where}: raw {value.value} is not allowed")
            return None
        if kind == "status":
            return str(value)
        value = value.value
    half_step = abs(float(sig.conversion.scale)) / 2
    lo = -math.inf if sig.minimum is None else sig.minimum - half_step
    hi = math.inf if sig.maximum is None else sig.maximum + half_step
    if not lo < value < hi:
        raise CanFrameError(
            f"{where}: value {value} out of range [{sig.minimum}, {sig.maximum}]")
    if kind == "status":
        raise CanFrameError(f"{where}: raw {value} is not in the value table")
    if kind == "bool":
        return bool(value)
    if kind in ("int", "sid"):
        return int(value)
    if kind == "time":
        return dt.datetime.fromtimestamp(int(value), dt.UTC)
    # Round away the binary noise of raw * scale (42.300000000000004 -> 42.3).
    scale = abs(float(sig.conversion.scale)) or 1.0
    ndigits = max(0, -math.floor(math.log10(scale))) + 1
    if kind == "pct":
        return round(value / 100.0, ndigits + 2)
    return round(float(value), ndigits)


def _status_names(db) -> tuple[str, ...]:
    """Plug status names in the order of their raw values (the DBC's value table)."""
    sig = db.get_message_by_name("PlugStatus").get_signal_by_name("Status")
    return tuple(str(sig.choices[raw]) for raw in sorted(sig.choices))


#: Plug status names, by their raw value in ``PlugStatus.Status`` (the bundled DBC's table).
PLUG_STATUSES = _status_names(cantools.database.load_file(str(DEFAULT_DBC), strict=True))
