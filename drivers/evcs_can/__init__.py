"""OCPP-like charging station over CAN: its configuration (:mod:`.config`, pydantic only),
codec (:mod:`.codec`, cantools), transport (:mod:`.transport`, python-can) and driver
(:mod:`.driver`); the last three are imported on first use of one of their names."""

from evdispatch.drivers import lazy_exports
from evdispatch.drivers.evcs_can.config import EvcsCanDevice

__all__ = ["EvcsCanDevice"]
__getattr__ = lazy_exports(__name__, "driver", submodules=("config", "codec", "transport"))
