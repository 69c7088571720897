"""Bus message types and their versioned JSON codec.

Every message on the bus is one of the pydantic models below. The wire format is UTF-8
JSON of the model (readable with any zenoh tool) with an envelope shared by all kinds:

``v``
    schema version (currently 1); a reader rejects any other version.
``kind``
    the discriminator (``"bess.meas"``, ``"evcs.cmd"``, ...).
``ts``
    time the message was produced, ISO 8601 with offset, always UTC inside.
``seq``
    per-producer sequence number (int >= 0), to detect gaps and reordering.

Sign convention: LOAD convention throughout. Positive ``p_kw`` is power drawn by the device
(a battery charging, an EV charging); negative is injection into the grid.

A measurement that could not be read carries ``valid=False`` and ``None`` in its numeric
fields -- never 0 as a stand-in. A set-point is a request: the driver clamps it to the live
limits of the device and drops it after ``valid_until``.

This module imports nothing else of the project except :mod:`evdispatch.errors`.
"""

from __future__ import annotations

import datetime as dt
import json
from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from evdispatch.errors import EvDispatchError

#: Version of the message schema written by this module.
SCHEMA_VERSION = 1

#: Envelope fields that every payload must carry explicitly (no defaults on the wire).
ENVELOPE = ("v", "kind", "ts", "seq")


class MessageError(EvDispatchError):
    """A bus payload is not a valid message (bad JSON, unknown kind, wrong field, version)."""


def utcnow() -> dt.datetime:
    """Current time, aware UTC."""
    return dt.datetime.now(dt.UTC)


def _to_utc(value: dt.datetime) -> dt.datetime:
    return value.astimezone(dt.UTC)


UtcDatetime = Annotated[AwareDatetime, Field()]
Fraction = Annotated[float, Field(ge=0.0, le=1.0)]
NonNeg = Annotated[float, Field(ge=0.0)]
Ident = Annotated[str, Field(min_length=1, max_length=128)]


class _Message(BaseModel):
    """Common envelope: ``v``, ``ts`` (aware UTC), ``seq``; unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    v: Literal[1] = SCHEMA_VERSION
    ts: UtcDatetime = Field(default_factory=utcnow)
    seq: Annotated[int, Field(ge=0)] = 0

    @field_validator("ts", "valid_until", "measured_at", "departure", "t0", check_fields=False)
    @classmethod
    def _utc(cls, value):
        return _to_utc(value) if isinstance(value, dt.datetime) else value


# --------------------------------------------------------------------------- measurements

_BESS_VALUES = (
    "p_kw",
    "q_kvar",
    "soc",
    "p_charge_max_kw",
    "p_discharge_max_kw",
    "s_max_kva",
    "enabled",
    "status",
    "alarms",
)
_PMU_VALUES = ("f_hz", "rocof_hz_s", "v_pu", "v_angle_rad", "phasors")


def _check_invalid(msg, fields):
    """An invalid measurement carries no values (None, never 0 as a stand-in)."""
    if not msg.valid:
        bad = [f for f in fields if getattr(msg, f) not in (None, [])]
        if bad:
            raise ValueError(f"valid=false but values given for {', '.join(bad)}")
    return msg


class BessMeasurement(_Message):
    """State of a battery converter as read from the device.

    Attributes
    ----------
    p_kw, q_kvar : float or None
        Measured active [kW] and reactive [kvar] power, load convention (charging > 0).
    soc : float or None
        State of charge [0..1].
    p_charge_max_kw, p_discharge_max_kw : float or None
        Live limits [kW], both >= 0 (discharge limit as a magnitude).
    s_max_kva : float or None
        Converter apparent power rating available now [kVA].
    enabled : bool or None
        Converter enabled (follows set-points).
    status, alarms : int or None
        Raw status and alarm words of the device.
    """

    kind: Literal["bess.meas"] = "bess.meas"
    device: Ident
    valid: bool
    p_kw: float | None = None
    q_kvar: float | None = None
    soc: Fraction | None = None
    p_charge_max_kw: NonNeg | None = None
    p_discharge_max_kw: NonNeg | None = None
    s_max_kva: NonNeg | None = None
    enabled: bool | None = None
    status: int | None = None
    alarms: int | None = None

    @model_validator(mode="after")
    def _none_when_invalid(self):
        return _check_invalid(self, _BESS_VALUES)


#: ``unknown``: the charger has not told its driver (an OCPP connector that never sent its
#: StatusNotification); the controller treats such a plug as not connected.
PlugStatus = Literal["available", "preparing", "charging", "suspended", "faulted", "unknown"]


class PlugState(BaseModel):
    """One plug of a charging station (OCPP-like connector state and session data).

    Attributes
    ----------
    plug : str
        Plug id from the config.
    status : {"available", "preparing", "charging", "suspended", "faulted", "unknown"}
    session_id : str or None
        Current session, None when no EV is connected.
    e_ev_kwh : float or None
        EV battery capacity [kWh].
    soc, soc_target : float or None
        EV state of charge now and requested at departure [0..1].
    departure : datetime or None
        Expected departure (aware UTC).
    p_ev_max_kw : float or None
        Maximum power the EV accepts [kW].
    p_kw : float or None
        Metered charging power [kW] (load convention, >= 0 when charging).
    e_delivered_kwh : float or None
        Energy delivered in this session [kWh].
    limit_kw : float or None
        Charging limit in force on the plug [kW].
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    plug: Ident
    status: PlugStatus
    session_id: str | None = None
    e_ev_kwh: NonNeg | None = None
    soc: Fraction | None = None
    soc_target: Fraction | None = None
    departure: AwareDatetime | None = None
    p_ev_max_kw: NonNeg | None = None
    p_kw: float | None = None
    e_delivered_kwh: NonNeg | None = None
    limit_kw: NonNeg | None = None

    @field_validator("departure")
    @classmethod
    def _utc(cls, value):
        return _to_utc(value) if isinstance(value, dt.datetime) else value


class EvcsMeasurement(_Message):
    """State of a charging station: one :class:`PlugState` per plug (empty when invalid)."""

    kind: Literal["evcs.meas"] = "evcs.meas"
    device: Ident
    valid: bool
    plugs: list[PlugState] = []


class Phasor(BaseModel):
    """One phasor in engineering units.

    Attributes
    ----------
    name : str
        Channel name from the PMU configuration frame.
    mag : float
        Magnitude [V] or [A] (RMS).
    angle_rad : float
        Angle [rad].
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    name: str
    mag: float
    angle_rad: float


class PmuMeasurement(_Message):
    """A synchrophasor measurement of one PMU.

    Attributes
    ----------
    bus : str or None
        Grid bus id the PMU measures.
    idcode : int or None
        C37.118 IDCODE of the PMU.
    measured_at : datetime or None
        Time tag of the measurement (SOC/FRACSEC of the frame), aware UTC.
    f_hz, rocof_hz_s : float or None
        Frequency [Hz] and its rate of change [Hz/s].
    v_pu, v_angle_rad : float or None
        Positive-sequence (or first) voltage phasor in per unit of the bus base [pu], [rad].
    phasors : list of Phasor
        All phasors of the frame, engineering units.
    """

    kind: Literal["pmu.meas"] = "pmu.meas"
    device: Ident
    valid: bool
    bus: str | None = None
    idcode: int | None = None
    measured_at: AwareDatetime | None = None
    f_hz: float | None = None
    rocof_hz_s: float | None = None
    v_pu: float | None = None
    v_angle_rad: float | None = None
    phasors: list[Phasor] = []

    @model_validator(mode="after")
    def _none_when_invalid(self):
        return _check_invalid(self, _PMU_VALUES)


# --------------------------------------------------------------------------- set-points


class BessSetpoint(_Message):
    """Request to a battery converter (load convention: ``p_kw > 0`` charges).

    Attributes
    ----------
    p_kw, q_kvar : float
        Requested active [kW] and reactive [kvar] power.
    valid_until : datetime
        After this instant (aware UTC) the request must not be applied.
    """

    kind: Literal["bess.cmd"] = "bess.cmd"
    device: Ident
    p_kw: float
    q_kvar: float = 0.0
    valid_until: AwareDatetime


class EvcsSetpoint(_Message):
    """Charging limits per plug (as OCPP's SetChargingProfile), each >= 0 [kW]."""

    kind: Literal["evcs.cmd"] = "evcs.cmd"
    device: Ident
    limits_kw: dict[str, NonNeg]
    valid_until: AwareDatetime


# --------------------------------------------------------------------------- control


HealthStatus = Literal["ok", "degraded", "invalid", "down"]


class Health(_Message):
    """Health of a component (driver, estimator, MPC...).

    Attributes
    ----------
    component : str
        Component id (a device id for drivers).
    status : {"ok", "degraded", "invalid", "down"}
        ``invalid``: connected but the last read failed; ``down``: no connection.
    detail : str
        Human-readable reason.
    counters : dict of str to int
        Monotonic counters (reads, read errors, reconnects, set-points applied...).
    """

    kind: Literal["health"] = "health"
    component: Ident
    status: HealthStatus
    detail: str = ""
    counters: dict[str, Annotated[int, Field(ge=0)]] = {}


class GridState(_Message):
    """Estimated grid state, one entry per bus in ``bus_ids`` order.

    Attributes
    ----------
    valid : bool
    bus_ids : list of str
    v_pu, v_angle_rad : list of float or None
        Voltage magnitude [pu] and angle [rad] per bus (None where unknown).
    p_gcp_kw, q_gcp_kvar : float or None
        Power at the grid connection point, load convention (import > 0) [kW], [kvar].
    f_hz : float or None
        System frequency [Hz].
    measured_at : datetime or None
        Time of the measurements the estimate is built from (aware UTC).
    residual : float or None
        Weighted sum of squared residuals of the estimate [-].
    dof : int or None
        Its degrees of freedom (measurement rows minus states).
    observable : bool or None
        Whether the measurements kept determine every bus voltage.
    removed : list of str
        Channels removed as bad data (``"<device or bus>:<channel>"``).
    detail : str
        Why the estimate is not valid, or empty.
    """

    kind: Literal["grid.state"] = "grid.state"
    valid: bool
    bus_ids: list[str] = []
    v_pu: list[float | None] = []
    v_angle_rad: list[float | None] = []
    p_gcp_kw: float | None = None
    q_gcp_kvar: float | None = None
    f_hz: float | None = None
    measured_at: AwareDatetime | None = None
    residual: NonNeg | None = None
    dof: int | None = None
    observable: bool | None = None
    removed: list[str] = []
    detail: str = ""

    @model_validator(mode="after")
    def _lengths(self):
        n = len(self.bus_ids)
        for name in ("v_pu", "v_angle_rad"):
            if len(getattr(self, name)) not in (0, n):
                raise ValueError(f"{name} has {len(getattr(self, name))} entries, bus_ids {n}")
        return self


class PlanMessage(_Message):
    """A day-ahead dispatch plan (DP) for one local day.

    Attributes
    ----------
    site : str
    day : datetime.date
        The local day of the plan.
    t0 : datetime
        Start of the first slot (aware UTC).
    dt_s : float
        Slot length [s].
    p_dp_kw : list of float
        Dispatch plan: mean GCP power per slot, load convention (import > 0) [kW].
    p_bess_kw, p_evcs_kw : dict of str to list of float
        Optional expected schedule per resource id [kW].
    p_lo_kw, p_hi_kw : list of float
        Optional scenario band: the lowest and highest GCP power of the plan's scenarios per
        slot, by the true load flow at the plan (empty: not known) [kW].
    p_base_kw, q_base_kvar : dict of str to list of float
        Optional day-ahead baseline of the real-time forecast: per bus id, the scenarios'
        weighted median of the uncontrollable injection (load - PV, load convention) per
        slot [kW], [kvar]; buses without uncontrollable resources are left out.
    status : str
        Solver / LOPF status of the plan.
    """

    kind: Literal["plan"] = "plan"
    site: Ident
    day: dt.date
    t0: AwareDatetime
    dt_s: Annotated[float, Field(gt=0)]
    p_dp_kw: list[float]
    p_bess_kw: dict[str, list[float]] = {}
    p_evcs_kw: dict[str, list[float]] = {}
    p_lo_kw: list[float] = []
    p_hi_kw: list[float] = []
    p_base_kw: dict[str, list[float]] = {}
    q_base_kvar: dict[str, list[float]] = {}
    status: str = "ok"

    @model_validator(mode="after")
    def _lengths(self):
        n = len(self.p_dp_kw)
        for name in ("p_bess_kw", "p_evcs_kw", "p_base_kw", "q_base_kvar"):
            for rid, values in getattr(self, name).items():
                if len(values) != n:
                    raise ValueError(f"{name}[{rid}] has {len(values)} slots, p_dp_kw {n}")
        for name in ("p_lo_kw", "p_hi_kw"):
            values = getattr(self, name)
            if values and len(values) != n:
                raise ValueError(f"{name} has {len(values)} slots, p_dp_kw {n}")
        return self


class SolverStats(_Message):
    """Statistics of one optimization solve (MPC or day-ahead).

    Attributes
    ----------
    component : str
    solver : str
    status : str
    solve_s : float
        Wall time of the solve [s].
    iterations : int or None
    objective : float or None
    n_var, n_con : int or None
        Problem size.
    fallback : bool
        True when the safety fallback was used instead of the solution.
    detail : str
    """

    kind: Literal["solver.stats"] = "solver.stats"
    component: Ident
    solver: str
    status: str
    solve_s: NonNeg
    iterations: int | None = None
    objective: float | None = None
    n_var: int | None = None
    n_con: int | None = None
    fallback: bool = False
    detail: str = ""


class DeviceKind(StrEnum):
    """What a device is, whatever protocol reaches it: the site's resources of that kind
    (``resources.bess``, ``resources.evcs``) and the cycle's snapshot section."""

    BESS = "bess"
    EVCS = "evcs"
    PMU = "pmu"


#: The bus messages of each kind: measurement on ``meas/<id>``, set-point on ``cmd/<id>``
#: (None: the kind takes no set-points).
MESSAGES: dict[DeviceKind, tuple[type, type | None]] = {
    DeviceKind.BESS: (BessMeasurement, BessSetpoint),
    DeviceKind.EVCS: (EvcsMeasurement, EvcsSetpoint),
    DeviceKind.PMU: (PmuMeasurement, None),
}


Measurement = BessMeasurement | EvcsMeasurement | PmuMeasurement
Setpoint = BessSetpoint | EvcsSetpoint
Message = Annotated[
    BessMeasurement
    | EvcsMeasurement
    | PmuMeasurement
    | BessSetpoint
    | EvcsSetpoint
    | Health
    | GridState
    | PlanMessage
    | SolverStats,
    Field(discriminator="kind"),
]

#: Every message class by its ``kind``.
KINDS: dict[str, type[_Message]] = {
    cls.model_fields["kind"].default: cls
    for cls in (
        BessMeasurement,
        EvcsMeasurement,
        PmuMeasurement,
        BessSetpoint,
        EvcsSetpoint,
        Health,
        GridState,
        PlanMessage,
        SolverStats,
    )
}

_ADAPTER: TypeAdapter = TypeAdapter(Message)


# --------------------------------------------------------------------------- codec


def encode(msg: _Message) -> bytes:
    """Serialize a message to its JSON payload (UTF-8 bytes).

    Parameters
    ----------
    msg : message model
        Any of the message classes of this module.

    Returns
    -------
    bytes
    """
    if not isinstance(msg, _Message):
        raise MessageError(f"cannot encode {type(msg).__name__}: not a bus message")
    return msg.model_dump_json().encode("utf-8")


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(x) for x in err["loc"]) or "<root>"
        parts.append(f"{loc}: {err['msg']}")
    more = exc.error_count() - len(parts)
    if more > 0:
        parts.append(f"... and {more} more")
    return "; ".join(parts)


def decode(payload: bytes | bytearray | memoryview | str, expected=None):
    """Parse and validate a JSON payload into a message.

    Parameters
    ----------
    payload : bytes or str
        The raw payload from the bus.
    expected : type or tuple of types, optional
        Message class(es) the caller accepts; any other kind is an error.

    Returns
    -------
    message model

    Raises
    ------
    MessageError
        Not JSON, not an object, missing envelope field, unknown kind, unsupported schema
        version, a field of the wrong type or range, or not of the ``expected`` kind.
    """
    if isinstance(payload, (bytes, bytearray, memoryview)):
        try:
            text = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MessageError(f"payload is not UTF-8: {exc}") from None
    else:
        text = payload
    try:
        obj: Any = json.loads(text)
    except ValueError as exc:
        raise MessageError(f"payload is not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise MessageError(f"payload is a JSON {type(obj).__name__}, expected an object")
    missing = [k for k in ENVELOPE if k not in obj]
    if missing:
        raise MessageError(f"payload lacks envelope field(s) {', '.join(missing)}")
    if obj["v"] != SCHEMA_VERSION:
        raise MessageError(
            f"unsupported message schema version v={obj['v']!r} (this reader knows v=1)"
        )
    kind = obj["kind"]
    if not isinstance(kind, str) or kind not in KINDS:  # a list or dict is not hashable
        raise MessageError(f"unknown message kind {kind!r} (known: {', '.join(KINDS)})")
    try:
        msg = _ADAPTER.validate_python(obj)
    except ValidationError as exc:
        raise MessageError(f"invalid {kind} message: {_describe(exc)}") from None
    if expected is not None and not isinstance(msg, expected):
        names = (
            ", ".join(c.__name__ for c in expected)
            if isinstance(expected, tuple)
            else expected.__name__
        )
        raise MessageError(f"got a {kind} message, expected {names}")
    return msg
