"""OCPP 1.6J payloads of smart charging and metering, as pure functions.

Shared by the central-system driver (:mod:`evdispatch.drivers.evcs_ocpp16.driver`) and the
charge-point simulator (:mod:`evdispatch.sim_devices.ocpp_cp`), so that both ends build and
read profiles and meter values with one definition. Payloads are the camelCase JSON objects
of the OCPP 1.6 schemas (``SetChargingProfile.csChargingProfiles``, ``MeterValues.meterValue``).

Units: a profile's limit is in W or in A per phase (``chargingRateUnit``); a limit in A
with ``numberPhases`` n draws ``n * limit * voltage_v`` [W]. A charger cannot charge below
:data:`MIN_CURRENT_A` per phase (IEC 61851): a lower limit suspends charging.
"""

from __future__ import annotations

import datetime as dt
import decimal
import math
from typing import Any

from evdispatch.drivers.evcs_limits import MIN_CURRENT_A

#: Measurands the driver asks for (``MeterValuesSampledData``).
MEASURANDS = ("Power.Active.Import", "Energy.Active.Import.Register", "Current.Import", "SoC")

#: OCPP connector status -> plug status of the bus messages.
STATUS = {
    "Available": "available",
    "Preparing": "preparing",
    "Charging": "charging",
    "SuspendedEV": "suspended",
    "SuspendedEVSE": "suspended",
    "Finishing": "available",
    "Reserved": "available",
    "Unavailable": "faulted",
    "Faulted": "faulted",
}


def iso(t: dt.datetime) -> str:
    """OCPP date-time: UTC, millisecond precision, ``Z`` suffix."""
    return t.astimezone(dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def parse_time(text: str) -> dt.datetime:
    """An OCPP date-time as an aware UTC datetime (a value without offset is taken as UTC)."""
    t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    return (t if t.tzinfo else t.replace(tzinfo=dt.UTC)).astimezone(dt.UTC)


def allowed_units(value: str | None) -> tuple[str, ...]:
    """The rate units of ``ChargingScheduleAllowedChargingRateUnit`` ("Current,Power")."""
    names = {"current": "A", "power": "W", "a": "A", "w": "W"}
    out = [names.get(x.strip().lower()) for x in (value or "").split(",")]
    return tuple(u for u in ("W", "A") if u in out)


def kw_to_limit(p_kw: float, unit: str, phases: int = 3, voltage_v: float = 230.0) -> float:
    """A power [kW] as a schedule limit in ``unit`` (W, or A per phase), down to 0.1.

    Rounded down so that the charger never exceeds the requested power.
    """
    if unit == "W":
        value = p_kw * 1000.0
    elif unit == "A":
        value = p_kw * 1000.0 / (phases * voltage_v)
    else:
        raise ValueError(f"unknown chargingRateUnit {unit!r} (expected W or A)")
    return math.floor(max(value, 0.0) * 10.0 + 1e-6) / 10.0


def limit_to_kw(limit: float, unit: str, phases: int = 3, voltage_v: float = 230.0) -> float:
    """A schedule limit in ``unit`` as power [kW], with the 6 A minimum of a charger.

    Parameters
    ----------
    limit : float
        The period's limit [W] or [A per phase].
    unit : {"W", "A"}
    phases : int
        Phases the charger uses (``numberPhases`` of the period, at most its own).
    voltage_v : float
        Phase voltage [V].

    Returns
    -------
    float
        Power the charger may draw [kW]; 0 when the limit is below 6 A per phase.
    """
    i_a = limit if unit == "A" else limit / (phases * voltage_v)
    if unit not in ("A", "W"):
        raise ValueError(f"unknown chargingRateUnit {unit!r} (expected W or A)")
    if i_a < MIN_CURRENT_A - 1e-9:
        return 0.0
    return i_a * phases * voltage_v / 1000.0


def charging_profile(profile_id: int, purpose: str, stack_level: int, limit: float, unit: str,
                     start: dt.datetime, *, valid_to: dt.datetime | None = None,
                     transaction_id: int | None = None, phases: int | None = None) -> dict:
    """A one-period ``csChargingProfiles`` object (Absolute, from ``start``).

    With ``valid_to`` the profile carries it as ``validTo`` and its schedule lasts until then
    (``duration``, whole seconds rounded up), so a charger with a drifting clock still drops
    it in time.
    """
    period: dict[str, Any] = {"startPeriod": 0, "limit": round(float(limit), 1)}
    if unit == "A" and phases is not None:
        period["numberPhases"] = int(phases)
    schedule: dict[str, Any] = {"startSchedule": iso(start), "chargingRateUnit": unit,
                                "chargingSchedulePeriod": [period]}
    profile: dict[str, Any] = {"chargingProfileId": int(profile_id), "stackLevel": int(stack_level),
                               "chargingProfilePurpose": purpose,
                               "chargingProfileKind": "Absolute",
                               "chargingSchedule": schedule}
    if transaction_id is not None:
        profile["transactionId"] = int(transaction_id)
    if valid_to is not None:
        profile["validTo"] = iso(valid_to)
        schedule["duration"] = max(1, math.ceil((valid_to - start).total_seconds()))
    return profile


def schedule_limit(profile: dict, t: dt.datetime, tx_start: dt.datetime | None = None,
                   received: dt.datetime | None = None) -> tuple[float, str, int | None] | None:
    """The limit a charging profile sets at ``t``, or None where it does not apply.

    Parameters
    ----------
    profile : dict
        A ``csChargingProfiles`` object.
    t : datetime
        The instant (aware).
    tx_start : datetime, optional
        Start of the transaction (origin of a Relative profile).
    received : datetime, optional
        When the charger got the profile (origin of an Absolute one without startSchedule).

    Returns
    -------
    (limit, unit, number_phases) or None
        None outside ``validFrom``/``validTo``, before the schedule starts or after its
        ``duration``.
    """
    if "validFrom" in profile and t < parse_time(profile["validFrom"]):
        return None
    if "validTo" in profile and t >= parse_time(profile["validTo"]):
        return None
    sched = profile["chargingSchedule"]
    kind = profile.get("chargingProfileKind", "Absolute")
    if kind == "Relative":
        origin = tx_start
    elif "startSchedule" in sched:
        origin = parse_time(sched["startSchedule"])
    else:
        origin = received
    if origin is None:
        return None
    offset_s = (t - origin).total_seconds()
    if kind == "Recurring":
        period_s = 7 * 86400.0 if profile.get("recurrencyKind") == "Weekly" else 86400.0
        offset_s %= period_s
    if offset_s < 0 or ("duration" in sched and offset_s >= float(sched["duration"])):
        return None
    current = None
    for period in sorted(sched["chargingSchedulePeriod"], key=lambda p: p["startPeriod"]):
        if period["startPeriod"] <= offset_s:
            current = period
    if current is None:
        return None
    return float(current["limit"]), sched["chargingRateUnit"], current.get("numberPhases")


def _number(text: Any) -> float | None:
    try:
        value = float(text)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


_SCALE = {"W": 1e-3, "kW": 1.0, "Wh": 1e-3, "kWh": 1.0, "A": 1.0, "Percent": 1.0}


def read_meter_values(meter_value: list[dict], voltage_v: float = 230.0,
                      phases: int = 3) -> dict[str, float]:
    """The measurands of a ``meterValue`` list, latest sample first wins.

    Returns
    -------
    dict
        Any of ``p_kw`` (Power.Active.Import, or the currents times ``voltage_v`` when the
        charger sends no power; a current without phase counts for ``phases``) [kW], ``e_register_kwh`` (Energy.Active.Import.Register)
        [kWh], ``i_a`` (Current.Import, highest phase) [A], ``soc`` [0..1].
    """
    out: dict[str, float] = {}
    currents: dict[str, float] = {}
    samples = sorted(meter_value, key=lambda m: m.get("timestamp", ""), reverse=True)
    for sample in samples:
        for sv in sample.get("sampledValue", []):
            if sv.get("format") == "SignedData":
                continue
            measurand = sv.get("measurand", "Energy.Active.Import.Register")
            value = _number(sv.get("value"))
            if value is None:
                continue
            default = {"SoC": "Percent", "Current.Import": "A",
                       "Power.Active.Import": "W"}.get(measurand, "Wh")
            value *= _SCALE.get(sv.get("unit", default), 1.0)
            if measurand == "Power.Active.Import" and not sv.get("phase"):
                out.setdefault("p_kw", value)
            elif measurand == "Energy.Active.Import.Register" and not sv.get("phase"):
                out.setdefault("e_register_kwh", value)
            elif measurand == "SoC":
                out.setdefault("soc", min(max(value / 100.0, 0.0), 1.0))
            elif measurand == "Current.Import":
                currents.setdefault(sv.get("phase", ""), value)
    if currents:
        out["i_a"] = max(currents.values())
        if "p_kw" not in out:
            n_phase = {"": phases}
            out["p_kw"] = sum(i * n_phase.get(ph, 1) for ph, i in currents.items()) * voltage_v / 1e3
    return out


def wire_keys(obj: Any) -> Any:
    """A payload as the ``ocpp`` library hands it to a handler (snake_case keys, profile
    numbers as Decimal) back in the wire's form: camelCase keys, int or float numbers."""
    if isinstance(obj, decimal.Decimal):
        return int(obj) if obj == obj.to_integral_value() else float(obj)
    if isinstance(obj, list):
        return [wire_keys(x) for x in obj]
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            head, *rest = key.split("_")
            out[head + "".join(w.title() for w in rest)] = wire_keys(value)
        return out
    return obj
