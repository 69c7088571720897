"""evdispatch: grid-aware dispatch of distribution networks with EV chargers and batteries.

One import root. This package itself is the bus contract that every component shares and
that imports nothing else of the project: :mod:`evdispatch.errors` (typed errors),
:mod:`evdispatch.messages` (versioned message types), :mod:`evdispatch.bus` (zenoh session,
key space, liveliness). Its subpackages are the repository's top-level folders:

- :mod:`evdispatch.controller` (``controller/``): site model, grid math, forecasting,
  planning, real-time control and the command line;
- :mod:`evdispatch.drivers` (``drivers/``): device drivers and protocol codecs;
- :mod:`evdispatch.sim_devices` (``sim_devices/``): simulators of the site's devices;
- :mod:`evdispatch.sites` (``config/``): the bundled site files (YAML, register maps, DBC,
  fitted models), read as package data.

Sign convention (load convention, used everywhere): positive active power ``p`` is power
drawn from the grid by a resource (a load consuming, a battery or an EV charging); PV
production is negative. At the grid connection point (GCP), ``p0 > 0`` means import.
"""

__version__ = "0.2.0"
