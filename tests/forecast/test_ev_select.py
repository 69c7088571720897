"""The EV model's choices made on inner folds of the training days only
(:mod:`evdispatch.controller.forecast.ev_select`)."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pandas as pd
import pytest

from evdispatch.controller.forecast import ev, ev_select, validate
from evdispatch.controller.forecast.ev_data import EvHistory, day_type

TZ = "Europe/Zurich"
FAST = {"orders": range(1, 4), "min_sessions": 60}


def workplace_history(n_days: int = 60, seed: int = 0, stay: str = "normal") -> EvHistory:
    """A made-up workplace station: arrivals at 8-9 h, stays of ~8 h (``normal``: symmetric
    in hours, as a working day) or of minutes to hours (``lognormal``), energy tied to the
    stay; more sessions on working days than at the weekend."""
    rng = np.random.default_rng(seed)
    rows, counts = [], []
    day0 = dt.date(2024, 1, 1)
    for i in range(n_days):
        day = day0 + dt.timedelta(days=i)
        n = int(rng.integers(6, 12)) if day.weekday() < 5 else int(rng.integers(0, 3))
        counts.append((day, day_type(day), n))
        start = pd.Timestamp(dt.datetime.combine(day, dt.time(0)), tz=TZ).tz_convert("UTC")
        for _ in range(n):
            arr = float(np.clip(rng.normal(8.5, 0.7), 5.0, 12.0))
            if stay == "normal":
                s = float(np.clip(rng.normal(8.0, 0.8), 4.0, 11.0))
            else:
                s = float(np.exp(rng.normal(np.log(1.5), 0.9)))
            e_kwh = float(np.exp(rng.normal(np.log(60.0), 0.2)))
            soc_a = float(np.clip(rng.normal(0.4, 0.1), 0.05, 0.8))
            soc_t = float(min(1.0, soc_a + 0.04 * s + rng.uniform(0.0, 0.05)))
            a = start + pd.Timedelta(hours=arr)
            rows.append(dict(day=day, day_type=day_type(day), arrival=a,
                             departure=a + pd.Timedelta(hours=s), plug="P1", arrival_h=arr,
                             stay_h=s, soc_arrival=soc_a, soc_target=soc_t, e_kwh=e_kwh,
                             p_max_kw=11.0 * float(rng.uniform(0.9, 1.1))))
    return EvHistory("synthetic", TZ, pd.DataFrame(rows),
                     pd.DataFrame(counts, columns=["day", "day_type", "n_sessions"]), {})


def _dump(model: ev.EvModel) -> str:
    d = model.to_dict()
    d["meta"].pop("train_s")
    return json.dumps(d, sort_keys=True)


def test_inner_folds_partition_the_days_and_are_seeded():
    days = list(range(31))
    folds = ev_select.inner_folds(days, 3, seed=5)
    tests = [t for _, t in folds]
    assert sorted(d for t in tests for d in t) == days
    assert all(tr | te == set(days) and not tr & te for tr, te in folds)
    assert folds == ev_select.inner_folds(days, 3, seed=5)
    assert folds != ev_select.inner_folds(days, 3, seed=6)


def test_ks_z_is_the_scaled_two_sample_ks_statistic():
    from scipy import stats

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=300), rng.normal(0.2, 1.0, size=700)
    d = stats.ks_2samp(a, b).statistic
    assert ev_select.ks_z(a, b) == pytest.approx(d * np.sqrt(300 * 700 / 1000), rel=1e-12)
    assert ev_select.ks_z(a, a) == 0.0 and ev_select.ks_z(a, []) == 0.0


def test_candidates_are_distinct_and_start_with_the_former_model():
    c = ev_select.candidates(("arrival_h", "stay_h", "e_need_kwh"))
    assert c[0] == ev_select.FitChoice("multivariate", (("arrival_h", "identity"),
                                                        ("stay_h", "log")), 1.0, 0.0)
    assert len(set(c)) == len(c) == 2 * 2 * 2 * 5
    assert {x.variant for x in c} == {"univariate", "multivariate", "mixed"}


@pytest.fixture(scope="module")
def split_fits():
    """The same training days inside two histories whose held-out days differ."""
    hist = workplace_history()
    train, test = validate.split_days(hist.days, 0.2, seed=1)
    other = hist.sessions.copy()
    held = other["day"].isin(test)
    other.loc[held, "stay_h"] = other.loc[held, "stay_h"] * 3.0  # held-out days changed
    other.loc[held, "arrival_h"] = (other.loc[held, "arrival_h"] + 6.0) % 24
    counts = hist.day_counts.copy()
    counts.loc[counts["day"].isin(test), "n_sessions"] += 5
    hist2 = EvHistory(hist.source, hist.tz, other, counts, {})
    m1 = ev.fit_ev_model(hist.subset(train), "X", **FAST)
    m2 = ev.fit_ev_model(hist2.subset(train), "X", **FAST)
    return hist, train, m1, m2


def test_held_out_days_do_not_change_the_chosen_model(split_fits):
    _, _, m1, m2 = split_fits
    assert m1.meta["choice"] == m2.meta["choice"]
    assert _dump(m1) == _dump(m2)


def test_the_choice_is_deterministic_and_depends_on_the_training_days(split_fits):
    hist, train, m1, _ = split_fits
    again = ev.fit_ev_model(hist.subset(train), "X", **FAST)
    assert _dump(again) == _dump(m1)
    # the criteria are computed on the training days: other training days, other criteria
    fewer = ev.fit_ev_model(hist.subset(train[:-6]), "X", **FAST)
    assert fewer.meta["choice_criteria"] != m1.meta["choice_criteria"]


def test_a_different_site_gets_a_different_choice():
    """Symmetric working-day stays are best fitted as they are, short skewed stays in log:
    the procedure finds that from each history alone."""
    work = ev.fit_ev_model(workplace_history(stay="normal"), "W", **FAST)
    quick = ev.fit_ev_model(workplace_history(stay="lognormal"), "Q", **FAST)
    assert work.meta["choice"]["transforms"]["stay_h"] == "identity"
    assert quick.meta["choice"]["transforms"]["stay_h"] == "log"
    for m in (work, quick):
        rows = [r for r in m.meta["choice_criteria"] if "variant" in r]
        assert sum(r["chosen"] for r in rows) == 1


def test_one_se_pick_keeps_the_first_candidate_unless_clearly_worse():
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 0.3, size=12)
    best = 1.0 + noise
    near = best + 0.02 + rng.normal(0.0, 0.1, size=12)   # within the noise of the cells
    far = best + 0.5 + rng.normal(0.0, 0.05, size=12)    # worse in every cell
    assert ev_select.one_se_pick(np.array([near, best, far])) == 0
    assert ev_select.one_se_pick(np.array([far, near, best])) == 1
    assert ev_select.one_se_pick(np.array([far, best])) == 1


def test_fixed_choice_skips_the_inner_folds_and_round_trips(tmp_path):
    hist = workplace_history(n_days=40)
    m = ev.fit_ev_model(hist, "X", fixed_choice=ev_select.FitChoice(
        "univariate", (("stay_h", "identity"),), 0.0, 0.0), fixed_counts="type", **FAST)
    assert m.meta["choice_criteria"] == []
    assert m.meta["choice"]["variant"] == "univariate" and m.meta["choice"]["counts"] == "type"
    assert all(g.variant.transforms["stay_h"] == "identity" for g in m.groups.values())
    assert set(m.count_by_type) == {"mon-thu", "fri", "sat", "sun"}
    ev.save_ev_models({"X": m}, tmp_path)
    back = ev.load_ev_models(tmp_path)["X"]
    assert _dump(back) == _dump(m)
    x = back.sample_sessions(dt.date(2024, 3, 4), 2000, rng=0)
    assert np.all(x[:, 1] > 0)
    days = back.sample_days(dt.date(2024, 3, 9), 200, _Station(), TZ, rng=0)  # a Saturday
    assert max(len(d) for d in days) <= 2  # Saturday counts of its own type: 0-2 sessions


class _Plug:
    def __init__(self, i):
        self.id, self.p_max_kw = f"P{i}", 22.0


class _Station:
    id, max_active_plugs, p_max_kw = "X", 20, 440.0
    plugs = [_Plug(i) for i in range(20)]


def test_choice_on_the_real_histories_differs_by_site(data_dir):
    """DESL (level 3, short stays) and Caltech 2021 (level 2) get different models; the
    choice is read from the fit's record (a few seconds each on 60 days)."""
    from evdispatch.controller.forecast.ev_sources import read_history

    desl = read_history("desl-level3", data_dir, 2)
    acn = read_history("acn-caltech", data_dir, 2)
    m_desl = ev.fit_ev_model(desl.subset(desl.days[:80]), "A", orders=range(1, 5))
    m_acn = ev.fit_ev_model(acn.subset(acn.days[:60]), "B", orders=range(1, 5))
    assert m_desl.meta["choice"] != m_acn.meta["choice"]
