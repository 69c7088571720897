"""evdispatch controller: the site model, grid mathematics, forecasting, planning and control.

Sign convention (load convention, used everywhere): positive active power ``p`` is power
drawn from the grid by a resource (a load consuming, a battery or an EV charging); PV
production is negative. At the grid connection point (GCP), ``p0 > 0`` means import.
"""

__version__ = "0.1.0"
