"""OCPP 1.6J charging stations (``driver: evcs_ocpp16``): the configuration (:mod:`.config`,
pydantic only), the payload codec shared with the charge-point simulator (:mod:`.codec`) and
the central-system driver (:mod:`.driver`, ocpp and websockets), imported on first use of
one of its names."""

from evdispatch.drivers import lazy_exports
from evdispatch.drivers.evcs_ocpp16.config import EvcsOcpp16Device

__all__ = ["EvcsOcpp16Device"]
__getattr__ = lazy_exports(__name__, "driver", submodules=("config", "codec"))
