"""EV model on the real histories (needs the data folder) and the shipped ELL EV models."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from evdispatch.controller.forecast import ev
from evdispatch.controller.forecast.ev_data import read_acn_caltech, read_desl_level3
from evdispatch.paths import CONFIG_DIR, MODELS_DIR


@pytest.fixture(scope="module")
def desl(data_dir):
    return read_desl_level3(data_dir / "desl-level3-ev-sessions")


def test_desl_reader(desl):
    s = desl.sessions
    assert len(s) + sum(desl.dropped.values()) == 1878
    assert desl.dropped == {"implausible SoC, capacity or power": 11}  # capacities > 200 kWh
    assert (s["departure"] > s["arrival"]).all()
    assert str(s["arrival"].dt.tz) == "UTC"
    assert ((s["soc_arrival"] >= 0) & (s["soc_target"] <= 1)).all()
    assert (s["soc_target"] > s["soc_arrival"]).all()
    assert len(desl.day_counts) == 221 and (desl.day_counts["n_sessions"] >= 1).all()


@pytest.mark.slow
def test_desl_heldout_days_pass_ks_for_arrival_and_energy(desl):
    """Fit on 80 % of the days, KS at 5 % on the other 20 % (split seed 0).

    Measured (per_session=20): arrival p = 0.28, energy p = 0.61 for this split. Over split
    seeds 0-4: arrival p = 0.28, 0.17, 0.015, 0.28, 0.61 (4 of 5 pass) and energy p = 0.61,
    0.038, 0.12, 0.21, 0.15 (4 of 5 pass). The empirical train-vs-test KS of the raw data
    itself gives arrival p = 0.10-0.99 over split seeds 0-7 (0.10 for seed 2): the sessions of
    a day are not independent, so single-split p-values scatter widely.
    """
    days = np.array(desl.days)
    perm = np.random.default_rng(0).permutation(len(days))
    n_test = int(round(0.2 * len(days)))
    test, train = desl.subset(days[perm[:n_test]]), desl.subset(days[perm[n_test:]])
    model = ev.fit_ev_model(train, "EVCS1", seed=0)
    ks = ev.holdout_ks(model, test, per_session=20, rng=0)
    assert ks["arrival_h"] >= 0.05, ks
    assert ks["e_need_kwh"] >= 0.05, ks


def test_acn_reader(data_dir):
    h = read_acn_caltech(data_dir / "acn-caltech-sessions", plugs_per_station=2)
    s = h.sessions
    assert len(s) > 6000
    assert (s["departure"] > s["arrival"]).all()
    assert ((s["soc_arrival"] >= 0.1 - 1e-9) & (s["soc_target"] <= 1)).all()
    assert (s["stay_h"] <= 48).all()
    # a station of two EVSEs: about one session a working day
    wd = h.day_counts[h.day_counts["day_type"] == "mon-thu"]["n_sessions"]
    assert 0.8 < wd.mean() < 2.0


def test_shipped_ell_models_load_and_sample():
    from evdispatch.controller.config import load_config

    cfg = load_config(CONFIG_DIR / "ell.yaml")
    models = ev.load_ev_models(MODELS_DIR)
    for st in cfg.resources.evcs:
        m = models[st.id]
        assert m.history == st.history
        for day in (dt.date(2026, 6, 16), dt.date(2026, 6, 28), dt.date(2026, 3, 29)):
            # 200 sampled days (the planner samples 1000): the same code path, a fifth of the cost
            sc = m.sample_scenarios(day, cfg.dayahead.scenarios.ev, st, cfg.tz, rng=1, n_days=200)
            assert sum(s.weight for s in sc) == pytest.approx(1.0)
            start, end = ev.day_bounds(day, cfg.tz)
            plug_ids = {p.id for p in st.plugs}
            for s in sc:
                for x in s.sessions:
                    assert x.plug_id in plug_ids and start <= x.arrival < x.departure <= end
        assert set(m.summary()["variant"]) == {"multivariate", "univariate", "mixed"}
