"""Bundled site files, shipped as package data and read with :mod:`importlib.resources`.

Each site is a YAML file (``ell.yaml``, ``ell-sim.yaml``) beside the files it names by
relative path: Modbus register maps (``registers/``), CAN databases (``can/``) and fitted
forecast models (``models/``). ``evdispatch init DIR`` copies them into an editable folder.
"""
