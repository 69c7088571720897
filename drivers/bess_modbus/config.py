"""Configuration of a BESS converter on Modbus TCP (a ``driver: bess_modbus`` device entry).

Imports only pydantic, so the site schema validates it without pymodbus.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field

from evdispatch.drivers.config import DeviceKind, PolledDeviceModel, Port, PositiveFloat

#: Registers the driver needs in the map (checked by ``check-config`` as well).
MEASURED = (
    "p_kw",
    "q_kvar",
    "soc",
    "p_charge_max_kw",
    "p_discharge_max_kw",
    "s_max_kva",
    "status",
    "alarms",
)
COMMANDS = ("p_set_kw", "q_set_kvar", "enable")
REQUIRED = MEASURED + COMMANDS + ("heartbeat",)


class BessModbusDevice(PolledDeviceModel):
    """A BESS converter reached over Modbus TCP.

    ``registers`` is the register map, relative to the site file (or to the bundled site
    folder); ``heartbeat_timeout_s`` [s] is how long the converter keeps a set-point without
    a heartbeat write.
    """

    kind = DeviceKind.BESS
    simulator = "evdispatch.sim_devices.bess:BessSim"

    driver: Literal["bess_modbus"]
    host: str
    port: Port = 502
    unit: Annotated[int, Field(ge=0, le=255)] = 1
    registers: str = "registers/bess.yaml"
    heartbeat_timeout_s: PositiveFloat = 5.0

    def file_problems(self, resolve: Callable[[str], Path]) -> list[tuple[str, str]]:
        """The register map loads and names every register the driver needs."""
        from evdispatch.drivers.modbus_map import RegisterMapError, load_map

        try:
            load_map(resolve(self.registers)).require(REQUIRED)
        except (RegisterMapError, OSError, KeyError, ValueError) as exc:
            return [("registers", str(exc))]
        return []

#: The device model of this family (the registry reads it).
DEVICE = BessModbusDevice
