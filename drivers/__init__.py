"""Device drivers, looked up by the ``driver`` name of a device entry and imported lazily.

>>> cls = driver_class("bess_modbus")          # doctest: +SKIP
>>> drv = create(cfg.device("BESS1"), bus, site_cfg=cfg)   # doctest: +SKIP

A driver module defines one :class:`evdispatch.drivers.base.Driver` subclass whose ``kind`` is its
registry name (or exposes it as the module attribute ``DRIVER``).
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from evdispatch.errors import EvDispatchError

#: Registry name -> module implementing it.
DRIVER_MODULES = {
    "bess_modbus": "evdispatch.drivers.bess_modbus",
    "evcs_can": "evdispatch.drivers.evcs_can",
    "evcs_ocpp16": "evdispatch.drivers.evcs_ocpp16",
    "pmu_c37118": "evdispatch.drivers.pmu_c37118",
}


class DriverError(EvDispatchError):
    """A driver cannot be found or built from its configuration."""


def driver_class(name: str) -> type:
    """The driver class registered under ``name`` (imports its module on first use)."""
    from evdispatch.drivers.base import Driver

    if name not in DRIVER_MODULES:
        raise DriverError(f"unknown driver {name!r} (known: {', '.join(DRIVER_MODULES)})")
    module = importlib.import_module(DRIVER_MODULES[name])
    cls = getattr(module, "DRIVER", None)
    if cls is None:
        found = [
            c
            for _, c in inspect.getmembers(module, inspect.isclass)
            if issubclass(c, Driver)
            and c.__module__ == module.__name__
            and not inspect.isabstract(c)
            and getattr(c, "kind", "") in ("", name)
        ]
        named = [c for c in found if getattr(c, "kind", "") == name]
        found = named or found
        if len(found) != 1:
            raise DriverError(f"module {module.__name__} defines no single driver for {name!r}")
        cls = found[0]
    return cls


def create(device_cfg: Any, bus: Any, *, site_cfg: Any = None, **kwargs):
    """Build the driver of one device entry: ``driver_class(device_cfg.driver)(...)``."""
    return driver_class(device_cfg.driver)(device_cfg, bus, site_cfg=site_cfg, **kwargs)
