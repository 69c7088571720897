"""Device drivers, looked up by the ``driver`` name of a device entry and imported lazily.

>>> cls = driver_class("bess_modbus")          # doctest: +SKIP
>>> drv = create(cfg.device("BESS1"), bus, site_cfg=cfg)   # doctest: +SKIP

A device family is a package ``evdispatch.drivers.<name>``: its ``config`` module (pydantic
only: the site schema imports it) and its ``driver`` module, which defines one
:class:`evdispatch.drivers.base.Driver` subclass whose ``kind`` is its registry name (or
exposes it as the module attribute ``DRIVER``). The package takes the driver's names lazily
(:func:`lazy_exports`), so importing a family's configuration imports no protocol library.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Collection
from typing import TYPE_CHECKING, Any

from evdispatch.errors import EvDispatchError

if TYPE_CHECKING:
    from evdispatch.bus import Bus
    from evdispatch.drivers.base import Driver
    from evdispatch.drivers.config import DriverConfig, SiteView

#: The device families: each is the package ``evdispatch.drivers.<name>``, whose ``config``
#: module holds its device model (the module attribute ``DEVICE``) and whose ``driver``
#: module its driver. A new family is one line here and its own folder.
FAMILIES = ("bess_modbus", "evcs_can", "evcs_ocpp16", "pmu_c37118")

#: Registry name -> module implementing it.
DRIVER_MODULES = {name: f"evdispatch.drivers.{name}.driver" for name in FAMILIES}


def device_models() -> tuple[type, ...]:
    """The device configuration model of every family (pydantic only: no protocol library
    is imported), in :data:`FAMILIES` order; the site schema's ``devices`` union."""
    return tuple(importlib.import_module(f"evdispatch.drivers.{name}.config").DEVICE
                 for name in FAMILIES)


def simulator_class(device_cfg) -> type:
    """The simulator class of a device's family (its model's ``simulator``)."""
    target = getattr(device_cfg, "simulator", None)
    if not target:
        raise DriverError(f"{device_cfg.id}: the {device_cfg.driver} family has no simulator")
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def lazy_exports(package: str, module: str, submodules: Collection[str] = ()) -> Callable:
    """A module ``__getattr__`` for ``package`` that takes unknown names from
    ``package.module``, importing it on first use.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    module : str
        Its submodule holding the names (e.g. ``"driver"``).
    submodules : collection of str
        The package's other submodules: never resolved here, so ``from package import
        config`` imports that submodule and nothing heavy.
    """

    def __getattr__(name: str) -> Any:
        if name.startswith("__") or name in submodules or name == module:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        target = importlib.import_module(f"{package}.{module}")
        try:
            return getattr(target, name)
        except AttributeError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None

    return __getattr__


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


def create(device_cfg: DriverConfig, bus: Bus, *, site_cfg: SiteView | None = None,
           **kwargs) -> Driver:
    """Build the driver of one device entry: ``driver_class(device_cfg.driver)(...)``.

    ``site_cfg`` (a :class:`~evdispatch.controller.config.SiteConfig`) gives the driver the
    ratings of its resource and the folder its files (register map, DBC) are relative to.
    """
    return driver_class(device_cfg.driver)(device_cfg, bus, site_cfg=site_cfg, **kwargs)
