"""What every device configuration shares, and what a driver reads of the site.

This module imports only pydantic (and the standard library), as does each family's
``config`` module (:mod:`evdispatch.drivers.bess_modbus.config`,
:mod:`evdispatch.drivers.evcs_can.config`, :mod:`evdispatch.drivers.pmu_c37118.config`):
the site schema (:mod:`evdispatch.controller.config`) builds its ``devices`` union from them,
so ``evdispatch check-config`` runs on a host without pymodbus or python-can.

The ``*View`` protocols name the few site facts a driver or simulator reads (ratings of its
resource, the nominal voltage of a bus, files relative to the site file);
:class:`evdispatch.controller.config.SiteConfig` satisfies them without drivers importing it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, ClassVar, Protocol

from pydantic import BaseModel, ConfigDict, Field

from evdispatch.messages import MESSAGES, DeviceKind

__all__ = [
    "DeviceKind",
    "DeviceModel",
    "PolledDeviceModel",
    "DriverConfig",
    "SiteView",
    "bundled_file",
    "resolve_file",
]

PositiveFloat = Annotated[float, Field(gt=0)]
Ident = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-/]+$")]
Port = Annotated[int, Field(ge=1, le=65535)]


class DeviceModel(BaseModel):
    """Base of a device entry: unknown keys are errors, values are not coerced silently.

    A family's model declares what it is (:attr:`kind`) and which simulator speaks its
    protocol (:attr:`simulator`); everything else in the project asks these, never the
    ``driver`` name.
    """

    model_config = ConfigDict(extra="forbid", populate_by_name=True, frozen=True)

    #: What the device is (set by each family's model).
    kind: ClassVar[DeviceKind]
    #: ``"module:Class"`` of the family's simulator (``evdispatch sim`` and the HIL build it
    #: with ``Class.for_device(device, site, clock, context)``); None: no simulator.
    simulator: ClassVar[str | None] = None

    id: Ident
    timeout_s: PositiveFloat = 1.0

    @property
    def measurement_type(self) -> type:
        """The measurement message the device's driver publishes."""
        return MESSAGES[self.kind][0]

    @property
    def setpoint_type(self) -> type | None:
        """The set-point message the device's driver takes (None: not controllable)."""
        return MESSAGES[self.kind][1]

    @property
    def controllable(self) -> bool:
        """Whether the controller sends this device set-points."""
        return self.setpoint_type is not None

    @property
    def endpoint(self) -> tuple[str, int] | None:
        """``(host, port)`` the device is reached at over TCP (None: not over TCP). Devices
        sharing an endpoint share one server (several CAN stations on one socketcand)."""
        host, port = getattr(self, "host", None), getattr(self, "port", None)
        return None if port is None else (host or "127.0.0.1", int(port))

    @property
    def loopback_key(self) -> tuple | None:
        """Devices with the same key share one loopback endpoint in a simulation (None: the
        device has no endpoint to move)."""
        return self.endpoint

    def on_loopback(self, port: int) -> DeviceModel:
        """A copy reached at ``127.0.0.1:port`` (a simulation of the site on this host)."""
        return self.model_copy(update={"host": "127.0.0.1", "port": int(port)})

    def where(self) -> str:
        """Where the device is reached, for logs and ``evdispatch sim``."""
        ep = self.endpoint
        return "in-process" if ep is None else f"{ep[0]}:{ep[1]}"

    @classmethod
    def site_problems(cls, path: str, raw_device: dict, raw_site: dict) -> list[str]:
        """Problems of a device entry against the rest of the site file (raw YAML), each
        ``<yaml path>: <what is wrong>``; the schema's semantic pass calls it."""
        return []

    def file_problems(self, resolve: Callable[[str], Path]) -> list[tuple[str, str]]:
        """Problems of the files the device names (register map, CAN database), as
        ``(field, message)``, checked with the driver's own loaders (``check-config``)."""
        return []


class PolledDeviceModel(DeviceModel):
    """A device read every ``poll_s`` [s]."""

    poll_s: PositiveFloat = 1.0


class DriverConfig(Protocol):
    """The fields the driver lifecycle (:class:`evdispatch.drivers.base.Driver`) reads."""

    @property
    def id(self) -> str: ...

    @property
    def poll_s(self) -> float: ...

    @property
    def timeout_s(self) -> float: ...


# --------------------------------------------------------------------------- site facts


class PlugView(Protocol):
    @property
    def id(self) -> str: ...

    @property
    def p_max_kw(self) -> float: ...


class StationView(Protocol):
    """A charging station resource: its plugs and power ratings [kW]."""

    @property
    def id(self) -> str: ...

    @property
    def p_max_kw(self) -> float: ...

    @property
    def max_active_plugs(self) -> int: ...

    @property
    def plugs(self) -> Sequence[PlugView]: ...


class BessView(Protocol):
    """A battery resource: energy [kWh], apparent power [kVA], SoC window and start [0..1]."""

    @property
    def id(self) -> str: ...

    @property
    def e_kwh(self) -> float: ...

    @property
    def s_kva(self) -> float: ...

    @property
    def soc_min(self) -> float: ...

    @property
    def soc_max(self) -> float: ...

    @property
    def soc_init(self) -> float: ...


class BusView(Protocol):
    @property
    def id(self) -> str: ...

    @property
    def kv(self) -> float: ...


class GridView(Protocol):
    @property
    def buses(self) -> Sequence[BusView]: ...


class ResourcesView(Protocol):
    @property
    def bess(self) -> Sequence[BessView]: ...

    @property
    def evcs(self) -> Sequence[StationView]: ...


class SiteView(Protocol):
    """What a driver reads of the whole site configuration."""

    @property
    def grid(self) -> GridView: ...

    @property
    def resources(self) -> ResourcesView: ...

    def resolve(self, relpath: str | Path) -> Path: ...


# --------------------------------------------------------------------------- files


def bundled_file(relpath: str | Path) -> Path:
    """A file of the bundled site folder (package data of :mod:`evdispatch.sites`)."""
    return Path(str(resources.files("evdispatch.sites").joinpath(str(relpath))))


def resolve_file(relpath: str | Path, site: SiteView | None = None) -> Path:
    """A configured file (register map, DBC): absolute as given, else relative to the site
    file's folder, else (no site) to the bundled site folder."""
    p = Path(relpath).expanduser()
    if p.is_absolute():
        return p
    return site.resolve(p) if site is not None else bundled_file(p)


def station_of(site: SiteView, device_id: str) -> StationView:
    """The ``resources.evcs`` entry of a device; KeyError naming the known ids otherwise."""
    return _by_id(site.resources.evcs, device_id, "resources.evcs")


def bess_of(site: SiteView, device_id: str) -> BessView:
    """The ``resources.bess`` entry of a device; KeyError naming the known ids otherwise."""
    return _by_id(site.resources.bess, device_id, "resources.bess")


def bus_kv(site: SiteView, bus_id: str) -> float:
    """Nominal line-to-line voltage of a bus [kV]; KeyError for an unknown bus."""
    return _by_id(site.grid.buses, bus_id, "grid.buses").kv


def raw_entries(raw: Any, *keys: str) -> list[tuple[str, dict]]:
    """``(yaml path, entry)`` of the list at ``raw[keys...]`` (the dict entries only), for
    the semantic checks that run on the raw YAML."""
    node = raw
    for k in keys:
        node = node.get(k) if isinstance(node, dict) else None
    if not isinstance(node, list):
        return []
    base = ".".join(keys)
    return [(f"{base}[{i}]", e) for i, e in enumerate(node) if isinstance(e, dict)]


def _by_id(items, ident: str, where: str):
    for item in items:
        if item.id == ident:
            return item
    known = ", ".join(i.id for i in items) or "none"
    raise KeyError(f"no {where} entry {ident!r} (known: {known})")
