"""Scenario LPs in persistent HiGHS models, in this process or in worker processes.

The certificate needs every scenario's LP twice per round (the plan fixed, the plan priced);
the models persist between rounds so each re-solve starts from the last basis.
"""

from __future__ import annotations

import multiprocessing as mp

import highspy
import numpy as np

from evdispatch.controller.dayahead.lp import highs
from evdispatch.controller.dayahead.lp.block import Block, build_block
from evdispatch.controller.dayahead.lp.data import LAZY_FAMILIES, ProblemData
from evdispatch.controller.dayahead.lp.lazy import count_families, lazy_rows
from evdispatch.errors import SolverError


class ScenarioSolver:
    """Persistent HiGHS model of one scenario; its ``p_disp`` columns are fixed or priced.

    :meth:`solve` evaluates the recourse at a fixed plan (an upper-bound piece and a point
    feasible for every row of the full LP), :meth:`solve_priced` frees the plan columns and
    prices them with ``mu`` (the scenario's Lagrangian term: a lower-bound piece).

    ``structure`` identifies scenarios with the same columns and base rows (the same EV
    windows): the optimal basis of one's first solve (:attr:`first_basis`) is a warm start
    for the first solve of the next (:meth:`start_from`), as scenarios that differ only in
    load and PV have nearly the same optimal basis.
    """

    def __init__(self, data: ProblemData, s: int, options: dict | None = None,
                 block: Block | None = None):
        self.data = data
        self.s = s
        self.T = data.n_slots
        self.blk = block if block is not None else build_block(data, s)
        self.h = highs.new_highs({"solver": "simplex", "simplex_strategy": 1, "presolve": "off",
                                  **(options or {})})
        highs.pass_lp(self.h, self.blk.a, self.blk.row_lo, self.blk.row_hi, self.blk.c,
                      self.blk.col_lo, self.blk.col_hi)
        self.idx = np.arange(self.T, dtype=np.int32)
        self.lazy_count = {f: 0 for f in LAZY_FAMILIES}
        self.x = None
        self.n_solves = 0
        self.first_basis = None
        self.structure = (self.blk.a.shape, self.blk.layout.structure())

    def start_from(self, basis) -> bool:
        """Warm-start the first solve from another scenario's :attr:`first_basis` (same
        ``structure``); False (and a cold start) if HiGHS rejects it."""
        if self.n_solves or basis is None:
            return False
        return self.h.setBasis(basis) == highspy.HighsStatus.kOk

    def _lazy_loop(self, margin):
        for _ in range(30):
            status = highs.run(self.h)
            self.n_solves += 1
            if not highs.optimal(status):
                return status, np.inf, None
            if self.n_solves == 1:
                self.first_basis = self.h.getBasis()
            obj = float(self.h.getInfo().objective_function_value)
            x = np.asarray(self.h.getSolution().col_value)
            if lazy_rows(self.data, self.s, self.blk, x, margin=0.0) is None:
                return status, obj, x
            rb = lazy_rows(self.data, self.s, self.blk, x, margin=margin)
            highs.add_rows(self.h, rb.a.tocsr(), rb.lo, rb.hi)
            count_families(self.lazy_count, rb)
        raise SolverError("scenario LP: lazy rows did not settle in 30 rounds", status="lazy")

    def solve(self, p_disp: np.ndarray, margin: float = 0.02) -> tuple[str, float, np.ndarray]:
        """Return (status, objective, subgradient w.r.t. p_disp) at the plan ``p_disp``."""
        self.h.changeColsCost(self.T, self.idx, np.zeros(self.T))
        self.h.changeColsBounds(self.T, self.idx, p_disp, p_disp)
        status, obj, x = self._lazy_loop(margin)
        if x is None:
            return status, obj, np.zeros(self.T)
        self.x = x
        return status, obj, np.asarray(self.h.getSolution().col_dual)[: self.T].copy()

    def solve_priced(self, mu: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                     margin: float = 0.02) -> tuple[str, float]:
        """min (scenario cost + mu . p_disp) over p_disp in [lo, hi] (every row of the LP)."""
        self.h.changeColsCost(self.T, self.idx, mu)
        self.h.changeColsBounds(self.T, self.idx, lo, hi)
        status, obj, _x = self._lazy_loop(margin)
        return status, obj


def _certify_part(solvers, p_disp, mu, lo, hi):
    """Upper and Lagrangian lower pieces of the given scenario solvers (a first solve
    starts from the basis of the last scenario of the same structure)."""
    out = []
    for k, (s, st_u, ub) in enumerate(_upper_part(solvers, p_disp)):
        if not highs.optimal(st_u):
            out.append((s, st_u, np.inf, -np.inf))
            continue
        st_l, lb = solvers[k].solve_priced(mu[k], lo, hi)
        out.append((s, st_l, ub, lb))
    return out


def _upper_part(solvers, p_disp):
    """[(s, status, upper piece)] of the given scenario solvers at the plan ``p_disp``."""
    out = []
    bases = {}
    for sv in solvers:
        sv.start_from(bases.get(sv.structure))
        st_u, ub, _g = sv.solve(p_disp)
        if sv.first_basis is not None:
            bases[sv.structure] = sv.first_basis
        out.append((sv.s, st_u, ub if highs.optimal(st_u) else np.inf))
    return out


def _lower_part(solvers, mu, lo, hi):
    """[(s, status, lower piece)] of the given scenario solvers priced with ``mu`` (warm from
    their last solve)."""
    out = []
    for k, sv in enumerate(solvers):
        st_l, lb = sv.solve_priced(mu[k], lo, hi)
        out.append((sv.s, st_l, lb))
    return out


def _worker(conn, data, scen, options, blocks):
    try:
        solvers = [ScenarioSolver(data, s, options, None if blocks is None else blocks[k])
                   for k, s in enumerate(scen)]
        while True:
            msg = conn.recv()
            if msg is None:
                break
            cmd, arg = msg
            if cmd == "certify":
                conn.send(_certify_part(solvers, *arg))
            elif cmd == "upper":
                conn.send(_upper_part(solvers, *arg))
            elif cmd == "lower":
                conn.send(_lower_part(solvers, *arg))
            elif cmd == "x":
                conn.send([(sv.x, sv.lazy_count, sv.n_solves, _peak_rss_mb()) for sv in solvers])
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        conn.close()


def _peak_rss_mb() -> float:
    """This process's peak resident memory [MB] (Linux reports kB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _context():
    """Worker processes start from a fresh server process, never as a fork of this one:
    a fork copies only the calling thread, so locks held by other threads (zenoh's, in the
    daemon) stay locked in the child."""
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        # the server imports the solver once; each worker is then a cheap fork of it
        ctx.set_forkserver_preload([__name__])
        return ctx
    return mp.get_context("spawn")


def worker_context():
    """The start method of every solver worker process (:func:`_context`)."""
    return _context()


def start_worker_server() -> None:
    """Start the fork server of the solver workers now (it imports the solver once), so that
    its start overlaps the caller's next work (e.g. the forecast) instead of delaying the
    first worker. Without forkserver (spawn) there is nothing to start."""
    if _context().get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


class ScenarioPool:
    """Scenario solvers, in this process (n_workers=1) or split over worker processes.

    Always use as a context manager: the workers are joined (or terminated) on exit.
    ``blocks``: the scenario blocks of ``data`` if already built (each worker receives its
    own). As with any non-fork start method, a script that solves with workers must guard
    its top level with ``if __name__ == "__main__":`` (a worker imports the main module).
    """

    def __init__(self, data, n_workers, options, blocks=None):
        S = data.n_scenarios
        self.S = S
        self.n_workers = max(1, min(n_workers, S))
        self.procs, self.conns, self.local = [], [], None
        self.parts = np.array_split(np.arange(S), self.n_workers)
        if self.n_workers == 1:
            self.local = [ScenarioSolver(data, s, options, None if blocks is None else blocks[s])
                          for s in range(S)]
            return
        ctx = _context()
        try:
            for part in self.parts:
                a, b = ctx.Pipe()
                mine = None if blocks is None else [blocks[s] for s in part]
                p = ctx.Process(target=_worker, args=(b, data, list(part), options, mine),
                                daemon=True)
                p.start()
                b.close()
                self.conns.append(a)
                self.procs.append(p)
        except BaseException:
            self.close()
            raise

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def certify(self, p_disp, mu, lo, hi):
        """[(s, status, upper piece, lower piece)] of every scenario, in scenario order."""
        if self.local is not None:
            return _certify_part(self.local, p_disp, mu, lo, hi)
        for c, part in zip(self.conns, self.parts, strict=True):
            c.send(("certify", (p_disp, mu[part], lo, hi)))
        out = []
        for c in self.conns:
            out.extend(c.recv())
        return out

    def upper(self, p_disp):
        """[(s, status, upper piece)] of every scenario at the plan ``p_disp``, in scenario
        order (the scenario LPs with the plan fixed)."""
        if self.local is not None:
            return _upper_part(self.local, p_disp)
        return self._gather("upper", lambda part: (p_disp,))

    def lower(self, mu, lo, hi):
        """[(s, status, lower piece)] of every scenario with its plan copy priced by ``mu``
        (S, T) over [lo, hi], in scenario order."""
        if self.local is not None:
            return _lower_part(self.local, mu, lo, hi)
        return self._gather("lower", lambda part: (mu[part], lo, hi))

    def _gather(self, cmd, args_of):
        for c, part in zip(self.conns, self.parts, strict=True):
            c.send((cmd, args_of(part)))
        out = []
        for c in self.conns:
            out.extend(c.recv())
        return out

    def results(self):
        """[(columns, lazy-row counts, number of solves, peak memory of its process [MB])] of
        every scenario, in order."""
        if self.local is not None:
            return [(sv.x, sv.lazy_count, sv.n_solves, _peak_rss_mb()) for sv in self.local]
        for c in self.conns:
            c.send(("x", None))
        out = []
        for c in self.conns:
            out.extend(c.recv())
        return out

    def close(self):
        for c in self.conns:
            try:
                c.send(None)
            except (OSError, BrokenPipeError):
                pass
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join()
        for c in self.conns:
            c.close()
        self.procs, self.conns = [], []
