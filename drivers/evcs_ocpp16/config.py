"""Configuration of a charging station of OCPP 1.6J charge points (a ``driver: evcs_ocpp16``
device entry).

Imports only pydantic, so the site schema validates it without ocpp or websockets. The
cross-checks against the station (every connector a plug of the station, passwords for
security profiles 1-2, a certificate for profile 2) are in the site schema's semantic pass.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from evdispatch.drivers.config import (
    DeviceKind,
    Ident,
    PolledDeviceModel,
    Port,
    PositiveFloat,
    raw_entries,
)

#: Keys that moved to the station resource: one fail-safe per station, whatever its protocol.
_MOVED = {"failsafe_kw": "failsafe_limit_kw", "profile_s": "failsafe_timeout_s"}


class OcppChargePoint(BaseModel):
    """One OCPP charge point of an ``evcs_ocpp16`` station: its connectors are plugs."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True, frozen=True)

    id: Annotated[str, Field(min_length=1, max_length=48, pattern=r"^[A-Za-z0-9_.\-]+$")]
    #: HTTP basic-auth password (OCPP AuthorizationKey), security profiles 1 and 2
    password: Annotated[str, Field(min_length=16, max_length=40)] | None = None
    #: OCPP connector id (1, 2, ...) -> plug id of the station
    connectors: Annotated[dict[Annotated[int, Field(ge=1)], Ident], Field(min_length=1)]
    #: phases used for current (A) limits; supply voltage per phase [V]
    phases: Annotated[int, Field(ge=1, le=3)] = 3
    voltage_v: PositiveFloat = 230.0


class EvcsOcpp16Device(PolledDeviceModel):
    """A charging station of OCPP 1.6J charge points that connect to this driver."""

    kind = DeviceKind.EVCS
    simulator = "evdispatch.sim_devices.ocpp_cp:OcppStationSim"

    driver: Literal["evcs_ocpp16"]
    host: str = "127.0.0.1"
    port: Port = 9000
    #: 0 none, 1 HTTP basic auth, 2 TLS + basic auth (OCPP 1.6 security whitepaper)
    security_profile: Literal[0, 1, 2] = 0
    tls_cert: str | None = None  # PEM server certificate (chain), relative to the site file
    tls_key: str | None = None
    charge_points: Annotated[list[OcppChargePoint], Field(min_length=1)]
    #: idTags accepted by Authorize and StartTransaction; null = every idTag
    id_tags: list[Annotated[str, Field(min_length=1, max_length=20)]] | None = None
    heartbeat_s: Annotated[int, Field(ge=1)] = 60
    meter_interval_s: Annotated[int, Field(ge=1)] = 10
    #: Moved to the station (``resources.evcs[].failsafe_limit_kw`` is the TxDefaultProfile,
    #: ``failsafe_timeout_s`` the longest validity of a TxProfile); accepted only as null so
    #: that an old site file gets a message saying where they went.
    failsafe_kw: None = None
    profile_s: None = None
    #: departure assumed for a session (OCPP 1.6 has none): start + dwell; null = unknown [s]
    dwell_assumed_s: PositiveFloat | None = None

    @field_validator("failsafe_kw", "profile_s", mode="before")
    @classmethod
    def _moved_to_station(cls, value, info: ValidationInfo):
        if value is not None:
            raise ValueError(f"moved to the station: set resources.evcs[]."
                             f"{_MOVED[info.field_name]} (one fail-safe per station, whatever "
                             "its protocol)")
        return value

    @classmethod
    def site_problems(cls, path: str, raw_device: dict, raw_site: dict) -> list[str]:
        """Every connector is a plug of the station, each plug on one connector, passwords
        for security profiles 1-2 and a certificate for profile 2."""
        problems: list[str] = []
        dev = raw_device
        station = next((e for _, e in raw_entries(raw_site, "resources", "evcs")
                        if e.get("id") == dev.get("id")), None)
        plugs = [p.get("id") for _, p in raw_entries(station or {}, "plugs")]
        profile = dev.get("security_profile", 0)
        if profile == 2:
            for key in ("tls_cert", "tls_key"):
                if not dev.get(key):
                    problems.append(f"{path}.{key}: required for security_profile 2 (TLS)")
        seen: dict[str, str] = {}
        for cpath, cp in raw_entries(dev, "charge_points"):
            where = f"{path}.{cpath}"
            if profile in (1, 2) and not cp.get("password"):
                problems.append(f"{where}.password: required for security_profile {profile}")
            conns = cp.get("connectors")
            for conn, plug in (conns.items() if isinstance(conns, dict) else ()):
                if station is not None and plug not in plugs:
                    problems.append(f"{where}.connectors.{conn}: unknown plug {plug!r} "
                                    f"(expected one of {', '.join(map(str, plugs))})")
                elif plug in seen:
                    problems.append(f"{where}.connectors.{conn}: plug {plug!r} already on "
                                    f"{seen[plug]}")
                else:
                    seen[plug] = f"{where}.connectors.{conn}"
        return problems

#: The device model of this family (the registry reads it).
DEVICE = EvcsOcpp16Device
