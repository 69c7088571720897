"""Configuration of a PMU streaming IEEE C37.118.2 over TCP (a ``driver: pmu_c37118`` entry).

Imports only pydantic, so the site schema validates it without the driver.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from evdispatch.drivers.config import DeviceModel, Ident, Port, PositiveFloat


class PmuDevice(DeviceModel):
    """A PMU: its stream's address and IDCODE, the bus it measures, the publication rate."""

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
