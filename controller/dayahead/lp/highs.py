"""HiGHS, silent: model construction, loading a sparse LP, adding rows, solving."""

from __future__ import annotations

import ctypes
import os
import sys

import highspy
import numpy as np
import scipy.sparse as sp

from evdispatch.errors import SolverError

_banner_shown = False


def _first_highs() -> highspy.Highs:
    """The first Highs object of a process, built with the C++ stdout muted: HiGHS prints its
    banner on construction, before ``output_flag`` can be set, once per process (so once in
    every worker), into the middle of the command's progress output."""
    global _banner_shown
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        h = highspy.Highs()
        try:
            ctypes.CDLL(None).fflush(None)  # C stdio buffer, while it still goes to null
        except (OSError, AttributeError):
            pass
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)
    _banner_shown = True
    return h


def new_highs(options: dict | None = None) -> highspy.Highs:
    """A silent Highs object with ``options`` set."""
    h = highspy.Highs() if _banner_shown else _first_highs()
    h.setOptionValue("output_flag", False)
    for k, v in (options or {}).items():
        h.setOptionValue(k, v)
    return h


def pass_lp(h, a: sp.csr_matrix, row_lo, row_hi, c, col_lo, col_hi) -> None:
    """Load the LP ``row_lo <= a x <= row_hi``, ``col_lo <= x <= col_hi``, min ``c x``."""
    lp = highspy.HighsLp()
    a = a.tocsc()
    lp.num_col_ = a.shape[1]
    lp.num_row_ = a.shape[0]
    lp.col_cost_ = np.asarray(c, float)
    lp.col_lower_ = np.asarray(col_lo, float)
    lp.col_upper_ = np.asarray(col_hi, float)
    lp.row_lower_ = np.asarray(row_lo, float)
    lp.row_upper_ = np.asarray(row_hi, float)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_ = a.indptr.astype(np.int32)
    lp.a_matrix_.index_ = a.indices.astype(np.int32)
    lp.a_matrix_.value_ = a.data.astype(float)
    lp.a_matrix_.num_col_ = a.shape[1]
    lp.a_matrix_.num_row_ = a.shape[0]
    status = h.passModel(lp)
    if status == highspy.HighsStatus.kError:
        raise SolverError("HiGHS rejected the LP (passModel failed)", status="model_error")


def add_rows(h, a: sp.csr_matrix, lo, hi) -> None:
    """Append the rows ``lo <= a x <= hi`` (CSR, the model's columns) to a Highs model."""
    h.addRows(a.shape[0], lo, hi, a.nnz, a.indptr[:-1].astype(np.int32),
              a.indices.astype(np.int32), a.data)


def run(h) -> str:
    """Solve and return the model status as text ("Optimal", "Infeasible", ...)."""
    h.run()
    st = h.getModelStatus()
    return h.modelStatusToString(st)


def optimal(status: str) -> bool:
    return status == "Optimal"
