"""Configuration of a charging station of OCPP 1.6J charge points (a ``driver: evcs_ocpp16``
device entry).

Imports only pydantic, so the site schema validates it without ocpp or websockets. The
cross-checks against the station (every connector a plug of the station, passwords for
security profiles 1-2, a certificate for profile 2) are in the site schema's semantic pass.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from evdispatch.drivers.config import Ident, PolledDeviceModel, Port, PositiveFloat

NonNegFloat = Annotated[float, Field(ge=0)]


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
    #: TxDefaultProfile limit per plug sent at boot (fail-safe) [kW]; null = the plug rating
    failsafe_kw: NonNegFloat | None = None
    #: longest validity of a TxProfile on a charger; re-sent before it lapses [s]
    profile_s: Annotated[float, Field(ge=10)] = 300.0
    #: departure assumed for a session (OCPP 1.6 has none): start + dwell; null = unknown [s]
    dwell_assumed_s: PositiveFloat | None = None
