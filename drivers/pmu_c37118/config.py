"""Configuration of a PMU streaming IEEE C37.118.2 over TCP (a ``driver: pmu_c37118`` entry).

Imports only pydantic, so the site schema validates it without the driver.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from evdispatch.drivers.config import (
    DeviceKind,
    DeviceModel,
    Ident,
    Port,
    PositiveFloat,
    raw_entries,
)


class PmuDevice(DeviceModel):
    """A PMU: its stream's address and IDCODE, the bus it measures, the publication rate."""

    kind = DeviceKind.PMU
    simulator = "evdispatch.sim_devices.pmu:PmuSimulator"

    driver: Literal["pmu_c37118"]
    host: str
    port: Port = 4712
    idcode: Annotated[int, Field(ge=1, le=65534)]
    bus: Ident
    publish_hz: PositiveFloat = 10.0  # rate of PmuMeasurement on the bus (the PMU streams faster)

    @property
    def poll_s(self) -> float:
        """Publication period [s]: a PMU is read at ``publish_hz``, there is no other poll."""
        return 1.0 / self.publish_hz

    @classmethod
    def site_problems(cls, path: str, raw_device: dict, raw_site: dict) -> list[str]:
        """The measured bus is a bus of the grid."""
        bus = raw_device.get("bus")
        ids = [b.get("id") for _, b in raw_entries(raw_site, "grid", "buses")]
        if isinstance(bus, str) and bus not in ids:
            known = ", ".join(str(i) for i in ids[:12]) + (", ..." if len(ids) > 12 else "")
            return [f"{path}.bus: unknown bus {bus!r} (expected one of {known})"]
        return []

#: The device model of this family (the registry reads it).
DEVICE = PmuDevice
