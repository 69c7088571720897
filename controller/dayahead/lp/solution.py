"""What a solve returns: the plan, each scenario's columns and the solver statistics."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from evdispatch.controller.dayahead.lp.block import Block
from evdispatch.controller.dayahead.lp.data import ProblemData

#: The fields of one ``SolveStats.history`` entry, in order.
HISTORY_FIELDS = ("round", "upper", "lower", "ipm_iterations", "ipm_s", "certificate_s")


@dataclass
class SolveStats:
    """Solver statistics of one LP solve (whatever the method).

    ``history``: one tuple per round, fields :data:`HISTORY_FIELDS` (round 0 is the
    certificate of a warm start; the bounds are NaN for an uncertified interior point).
    """

    method: str
    status: str = ""
    objective: float = np.nan
    lower_bound: float = np.nan
    gap_rel: float = np.nan
    n_cols: int = 0
    n_rows: int = 0
    nnz: int = 0
    lazy_rows: dict = field(default_factory=dict)
    iterations: int = 0
    n_subsolves: int = 0
    #: peak resident memory [MB] of the largest process that solved scenario LPs
    worker_peak_rss_mb: float = np.nan
    build_s: float = 0.0
    solve_s: float = 0.0
    history: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, np.floating) else v) for k, v in self.__dict__.items()}


@dataclass
class LpSolution:
    """Solution of the dispatch LP: the plan and each scenario's local column values."""

    p_disp_kw: np.ndarray
    x: list[np.ndarray]
    blocks: list[Block]
    objective: float
    stats: SolveStats
    #: multipliers (S, T) of the plan copies that certify the lower bound (interior point)
    duals: np.ndarray | None = None
    #: the ProblemData that ``blocks`` were built from (lets ``certify`` reuse them)
    source: ProblemData | None = field(default=None, repr=False, compare=False)

    def bess_p_kw(self, s: int, b: int) -> np.ndarray:
        """Scenario ``s``'s net active power of battery ``b`` (T,) [kW] (> 0 charges)."""
        bc = self.blocks[s].layout.bess[b]
        return self.x[s][bc.p_plus] - self.x[s][bc.p_minus]

    def bess_q_kvar(self, s: int, b: int) -> np.ndarray:
        """Scenario ``s``'s net reactive power of battery ``b`` (T,) [kvar]."""
        bc = self.blocks[s].layout.bess[b]
        return self.x[s][bc.q_plus] - self.x[s][bc.q_minus]

    def bess_soc(self, s: int, b: int) -> np.ndarray:
        """Scenario ``s``'s SoC of battery ``b`` at the end of each slot (T,)."""
        return self.x[s][self.blocks[s].layout.bess[b].soc]

    def ev_p_kw(self, s: int, j: int) -> np.ndarray:
        """Scenario ``s``'s plug power of EV window ``j`` over its connected slots [kW]."""
        return self.x[s][self.blocks[s].layout.ev[j].p]

    def ev_soc_shortfall(self, s: int, j: int) -> float:
        """Scenario ``s``'s SoC shortfall of EV window ``j`` at departure [fraction]."""
        return float(self.x[s][self.blocks[s].layout.ev[j].short][0])
