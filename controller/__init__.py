"""The controller: site model, grid mathematics, forecasting, planning, control, command line.

Sign convention: see :mod:`evdispatch` (load convention; GCP power > 0 is import).
"""
