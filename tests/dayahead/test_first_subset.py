"""The first LOPF iteration on a reduced scenario set (``first_subset``)."""

from __future__ import annotations

import numpy as np
import pytest

from evdispatch.controller.dayahead.plan import reduce_scenarios


def test_reduced_set_keeps_each_ev_scenario_and_its_probability():
    rng = np.random.default_rng(4)
    S, T = 24, 6
    ev = [[object()] for _ in range(3)]  # three EV scenarios, each one shared list
    windows = [ev[s % 3] for s in range(S)]
    w = rng.random(S)
    w /= w.sum()
    p = rng.random((S, T, 2))
    red = reduce_scenarios(w, windows, p, target=6)
    assert red.idx.size == 6 and red.rep.shape == (S,)
    for s in range(S):  # a representative has the same EV windows as what it stands for
        assert windows[red.idx[red.rep[s]]] is windows[s]
    for m, k in enumerate(red.idx):  # the most probable of the scenarios it stands for
        assert red.rep[k] == m and w[k] == w[red.rep == m].max()
        assert red.weights[m] == pytest.approx(w[red.rep == m].sum())
    assert red.weights.sum() == pytest.approx(1.0)
    # runs of similar uncontrolled energy: each representative's run is contiguous in it
    e = p.sum(axis=(1, 2))
    for g in range(3):
        members = np.arange(g, S, 3)
        ranked = members[np.argsort(e[members])]
        assert np.all(np.diff(red.rep[ranked]) >= 0)
    assert reduce_scenarios(w, windows, p, target=13) is None  # not twice as large
