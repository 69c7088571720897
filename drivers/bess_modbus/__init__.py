"""BESS converter over Modbus TCP: its configuration (:mod:`.config`, pydantic only) and its
driver (:mod:`.driver`, pymodbus; imported on first use of one of its names)."""

from evdispatch.drivers import lazy_exports
from evdispatch.drivers.bess_modbus.config import BessModbusDevice

__all__ = ["BessModbusDevice"]
__getattr__ = lazy_exports(__name__, "driver", submodules=("config",))
