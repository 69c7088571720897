"""The stacked LP: every scenario block around the shared plan columns.

Column order: the T plan columns, then each scenario's own columns (block ``s`` from
``offs[s]`` to ``offs[s + 1]``). Rows: each block's base rows, then any lazy rows added.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from evdispatch.controller.dayahead.lp.block import Block
from evdispatch.controller.dayahead.lp.data import LAZY_FAMILIES, ProblemData
from evdispatch.controller.dayahead.lp.lazy import RowBatch, count_families, lazy_rows


def to_stacked(a: sp.spmatrix, T: int, off: int, n: int) -> sp.csr_matrix:
    """Rows in a block's local columns -> the stacked LP's columns (the first T are shared,
    the block's own columns start at ``off``; ``n`` columns in all)."""
    m = a.tocoo()
    col = np.where(m.col < T, m.col, m.col - T + off)
    return sp.csr_matrix((m.data, (m.row, col)), shape=(m.shape[0], n))


@dataclass
class StackedLp:
    """``min c x`` s.t. ``row_lo <= a x <= row_hi``, ``col_lo <= x <= col_hi``.

    ``row_scenario`` (n_rows,) is the scenario of each row; ``offs`` (S + 1,) the first
    column of each scenario's own columns (and the total column count last).
    """

    T: int
    blocks: list[Block]
    a: sp.csr_matrix
    row_lo: np.ndarray
    row_hi: np.ndarray
    c: np.ndarray
    col_lo: np.ndarray
    col_hi: np.ndarray
    offs: list[int]
    row_scenario: np.ndarray

    @classmethod
    def of(cls, blocks: list[Block], T: int, extra: list[RowBatch | None] | None = None
           ) -> StackedLp:
        """Stack ``blocks`` (and each one's ``extra`` rows) around the shared first T columns."""
        offs = [T]
        for b in blocks:
            offs.append(offs[-1] + b.c.size - T)
        n = offs[-1]
        mats, lo, hi, scen = [], [], [], []
        c = np.zeros(n)
        clo = np.zeros(n)
        chi = np.zeros(n)
        clo[:T] = blocks[0].col_lo[:T]
        chi[:T] = blocks[0].col_hi[:T]
        for s, b in enumerate(blocks):
            mats.append(to_stacked(b.a, T, offs[s], n))
            lo.append(b.row_lo)
            hi.append(b.row_hi)
            scen.append(np.full(b.a.shape[0], s))
            c[offs[s] : offs[s + 1]] = b.c[T:]
            clo[offs[s] : offs[s + 1]] = b.col_lo[T:]
            chi[offs[s] : offs[s + 1]] = b.col_hi[T:]
            if extra is not None and extra[s] is not None:
                mats.append(to_stacked(extra[s].a, T, offs[s], n))
                lo.append(extra[s].lo)
                hi.append(extra[s].hi)
                scen.append(np.full(extra[s].n, s))
        return cls(T, blocks, sp.vstack(mats).tocsr(), np.concatenate(lo), np.concatenate(hi),
                   c, clo, chi, offs, np.concatenate(scen))

    @property
    def n_cols(self) -> int:
        return int(self.c.size)

    def split(self, x: np.ndarray) -> list[np.ndarray]:
        """The stacked solution ``x`` as each scenario's local column vector."""
        T, o = self.T, self.offs
        return [np.concatenate([x[:T], x[o[s] : o[s + 1]]]) for s in range(len(self.blocks))]

    def lazy_rows(self, data: ProblemData, xs: list[np.ndarray], counts: dict,
                  margin: float = 0.02, only_if_violated: bool = False,
                  families=LAZY_FAMILIES) -> list[tuple[int, sp.csr_matrix, np.ndarray, np.ndarray]]:
        """The lazy rows of every scenario at its columns ``xs`` (violated or within
        ``margin`` of binding), in the stacked LP's columns: [(scenario, matrix, lo, hi)];
        ``counts`` per family are increased. ``only_if_violated``: a scenario contributes
        only when a row is violated. ``families``: the lazy families considered."""
        out = []
        for s, blk in enumerate(self.blocks):
            if only_if_violated and lazy_rows(data, s, blk, xs[s], 0.0, families) is None:
                continue
            rb = lazy_rows(data, s, blk, xs[s], margin, families)
            if rb is None:
                continue
            out.append((s, to_stacked(rb.a, self.T, self.offs[s], self.n_cols), rb.lo, rb.hi))
            count_families(counts, rb)
        return out

    def add_rows(self, new) -> None:
        """Append the rows of :meth:`lazy_rows`."""
        if not new:
            return
        self.a = sp.vstack([self.a, *(m for _, m, _, _ in new)]).tocsr()
        self.row_lo = np.concatenate([self.row_lo, *(r for _, _, r, _ in new)])
        self.row_hi = np.concatenate([self.row_hi, *(r for _, _, _, r in new)])
        self.row_scenario = np.concatenate([self.row_scenario,
                                            *(np.full(m.shape[0], s) for s, m, _, _ in new)])
