"""The day-ahead scenario dispatch LP (paper Sec. III-B) as sparse matrices.

Only the dispatch plan ``p_disp[t]`` couples the scenarios: for a fixed plan every scenario is
an independent LP (:func:`build_block`), so the problem is a two-stage stochastic LP with a
T-dimensional first stage. Two methods:

- ``monolithic`` (:func:`solve_monolithic`): every scenario block stacked around the shared
  plan columns, one HiGHS solve (small instances, tests, the reference optimum);
- ``interior`` (:func:`solve_interior_certified`): PIQP's interior point on the same stacked
  LP gives a near-optimal plan and the duals of every scenario's rows; an EXACT certificate
  follows from the scenario LPs alone (persistent HiGHS models, split over worker
  processes). :func:`solve_interior` stops at the interior point and :func:`certify` turns
  its plan and multipliers into the certified solution.

Modules: :mod:`.data` (inputs), :mod:`.block` (one scenario's columns and base rows),
:mod:`.lazy` (rows generated where a solution needs them), :mod:`.stacked` (the stacked LP),
:mod:`.highs`, :mod:`.monolithic`, :mod:`.scenario` (scenario LPs and their worker pool),
:mod:`.interior` (PIQP), :mod:`.certificate`, :mod:`.solve`.
"""

from evdispatch.controller.dayahead.lp.block import (
    BessColumns,
    Block,
    ColumnLayout,
    EvColumns,
    build_block,
    gcp_vertex_faces,
    q_max_in_polygon,
)
from evdispatch.controller.dayahead.lp.certificate import (
    DUAL_BOUND,
    N_WORKERS,
    solve_interior_certified,
)
from evdispatch.controller.dayahead.lp.data import (
    FEAS_TOL,
    GRID_FAMILIES,
    LAZY_FAMILIES,
    Alphas,
    BessParams,
    EvcsParams,
    EvWindow,
    GridModel,
    ProblemData,
    TrustRegion,
)
from evdispatch.controller.dayahead.lp.interior import p_disp_bounds
from evdispatch.controller.dayahead.lp.lazy import RowBatch, all_lazy_rows, lazy_rows, max_violation
from evdispatch.controller.dayahead.lp.monolithic import diagnose_infeasible, solve_monolithic
from evdispatch.controller.dayahead.lp.scenario import ScenarioPool, ScenarioSolver
from evdispatch.controller.dayahead.lp.solution import HISTORY_FIELDS, LpSolution, SolveStats
from evdispatch.controller.dayahead.lp.solve import (
    AUTO_INTERIOR_FROM,
    METHODS,
    certify,
    solve,
    solve_interior,
)
from evdispatch.controller.dayahead.lp.stacked import StackedLp

__all__ = [
    "AUTO_INTERIOR_FROM", "DUAL_BOUND", "FEAS_TOL", "GRID_FAMILIES", "HISTORY_FIELDS", "LAZY_FAMILIES",
    "METHODS", "N_WORKERS", "Alphas", "BessColumns", "BessParams", "Block", "ColumnLayout",
    "EvColumns", "EvWindow", "EvcsParams", "GridModel", "LpSolution", "ProblemData",
    "RowBatch", "ScenarioPool", "ScenarioSolver", "SolveStats", "StackedLp", "TrustRegion",
    "all_lazy_rows", "build_block", "certify", "diagnose_infeasible", "gcp_vertex_faces",
    "lazy_rows", "max_violation", "p_disp_bounds", "q_max_in_polygon", "solve",
    "solve_interior", "solve_interior_certified", "solve_monolithic",
]
