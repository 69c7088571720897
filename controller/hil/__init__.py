"""Hardware-in-the-loop runs (``evdispatch hil``): the site's simulators, its drivers and the
daemon closed around the plant, on one clock.

The modules, in the order a run uses them:

- :mod:`.realization`: what day D brings (load and PV from the data sets, EV sessions
  replayed from a held-out day with the EV models refitted without it);
- :mod:`.day`: a whole day (its plan made the evening before by the daemon's planner
  process, the cases, the report);
- :mod:`.lockstep`: a case in one process on a manual clock (``--speed max``);
- :mod:`.processes`: a case as separate processes on an accelerated clock (``--speed N``);
- :mod:`.trace`, :mod:`.metrics`, :mod:`.report`: what a case records, its figures against
  the plan, ``report.json`` / ``.md`` / ``.html`` and the plots.

The package is a composition root: it may import the drivers' registry and the simulators,
which the rest of the controller never does (``tests/test_layering.py``). Names are taken
from the modules (``from evdispatch.controller.hil.lockstep import run_case``), so that
importing one part does not import matplotlib or the planner.
"""
