"""PMU over IEEE C37.118.2 TCP: its configuration (:mod:`.config`, pydantic only) and its
driver (:mod:`.driver`; imported on first use of one of its names)."""

from evdispatch.drivers import lazy_exports
from evdispatch.drivers.pmu_c37118.config import PmuDevice

__all__ = ["PmuDevice"]
__getattr__ = lazy_exports(__name__, "driver", submodules=("config",))
