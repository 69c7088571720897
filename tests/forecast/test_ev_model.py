"""EV-session model without the data folder: order selection, fitting on a synthetic history,
scenario feasibility (property tests), persistence and bad data."""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from threadpoolctl import threadpool_limits

from evdispatch.controller.forecast import ev
from evdispatch.controller.forecast.ev_data import (
    FEATURES,
    EvHistory,
    day_type,
    read_acn_caltech,
    read_desl_level3,
)
from evdispatch.errors import DataError

TZ = "Europe/Zurich"


@dataclass
class PlugCfg:
    id: str
    p_max_kw: float


@dataclass
class StationCfg:
    id: str
    max_active_plugs: int
    p_max_kw: float
    plugs: list


STATION = StationCfg("EVX", 2, 172.5, [PlugCfg("CCS1", 150.0), PlugCfg("CCS2", 150.0)])


# ---------------------------------------------------------------------------------------
# synthetic history with known structure
# ---------------------------------------------------------------------------------------


def synthetic_history(n_days=120, seed=0, types=None) -> EvHistory:
    """Sessions of a made-up fast-charging station: two arrival peaks, energy tied to stay."""
    rng = np.random.default_rng(seed)
    rows, counts = [], []
    day0 = dt.date(2024, 1, 1)
    for i in range(n_days):
        day = day0 + dt.timedelta(days=i)
        if types is not None and day_type(day) not in types:
            continue
        n = int(rng.integers(3, 10))
        counts.append((day, day_type(day), n))
        for _ in range(n):
            arr = rng.normal(9.0, 1.0) if rng.random() < 0.5 else rng.normal(17.0, 1.5)
            arr = float(np.clip(arr, 0.5, 23.0))
            stay = float(np.exp(rng.normal(np.log(0.5), 0.3)))
            soc_a = float(np.clip(rng.normal(0.3, 0.1), 0.02, 0.7))
            e_kwh = float(np.exp(rng.normal(np.log(70.0), 0.2)))
            p_max = float(np.exp(rng.normal(np.log(90.0), 0.3)))
            # target tied to the stay (longer stays charge more), censored at a full battery
            dsoc = float(np.exp(np.log(0.45) + 0.8 * np.log(stay / 0.5) + rng.normal(0, 0.2)))
            soc_t = float(min(1.0, soc_a + dsoc))
            start = pd.Timestamp(dt.datetime.combine(day, dt.time(0)), tz=TZ).tz_convert("UTC")
            a = start + pd.Timedelta(hours=arr)
            rows.append(
                dict(day=day, day_type=day_type(day), arrival=a, departure=a + pd.Timedelta(hours=stay),
                     plug="P1", arrival_h=arr, stay_h=stay, soc_arrival=soc_a, soc_target=soc_t,
                     e_kwh=e_kwh, p_max_kw=p_max)
            )
    sessions = pd.DataFrame(rows)
    day_counts = pd.DataFrame(counts, columns=["day", "day_type", "n_sessions"])
    return EvHistory("synthetic", TZ, sessions, day_counts, {})


@pytest.fixture(scope="module")
def model() -> ev.EvModel:
    return ev.fit_ev_model(synthetic_history(), "EVX", orders=range(1, 5), min_sessions=100)


# ---------------------------------------------------------------------------------------
# order selection
# ---------------------------------------------------------------------------------------


def test_cv_recovers_order_of_known_2d_mixture():
    centers = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.0]])
    hits = 0
    with threadpool_limits(1):
        for seed in range(5):
            rng = np.random.default_rng(seed)
            x = centers[rng.integers(0, 4, 1000)] + 0.8 * rng.standard_normal((1000, 2))
            order, table = ev.select_order(x, orders=range(1, 9), folds=5, seed=seed)
            assert 4 <= order <= 5, table  # never under-fits, at most one too many
            hits += order == 4
    assert hits >= 4  # measured: 4 of 5 seeds exact (seed 1 gives 5)


def test_cv_recovers_order_of_known_1d_mixture():
    hits = 0
    with threadpool_limits(1):
        for seed in range(4):
            rng = np.random.default_rng(seed)
            x = np.concatenate(
                [rng.normal(0, 1, 300), rng.normal(6, 1, 300), rng.normal(12, 1.5, 300)]
            )[:, None]
            order, _ = ev.select_order(x, orders=range(1, 9), folds=5, seed=seed)
            assert order >= 3  # never under-fits a clearly trimodal sample
            hits += order == 3
    assert hits >= 3  # measured: 3 of 4 seeds exact


@pytest.mark.parametrize("d, order", [(1, 3), (3, 5), (6, 8)])
def test_em_equals_scikit_learn_gaussian_mixture(d, order):
    """The batched EM is scikit-learn's GaussianMixture (same settings and seed) to rounding."""
    import warnings

    from sklearn.mixture import GaussianMixture

    from evdispatch.controller.forecast.ev_gmm import _em_full

    rng = np.random.default_rng(d)
    a = rng.standard_normal((d, d))
    x = np.vstack([rng.normal(2.0 * i, 1.0 + 0.4 * i, (600, d)) @ (np.eye(d) + 0.3 * a)
                   for i in range(3)])
    z = (x - x.mean(axis=0)) / x.std(axis=0)
    with threadpool_limits(1), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm = GaussianMixture(order, covariance_type="full", reg_covar=1e-4, tol=1e-3,
                             max_iter=100, n_init=1, init_params="k-means++",
                             random_state=11).fit(z)
        w, m, c = _em_full(z, order, 11)
    np.testing.assert_allclose(w, gm.weights_, rtol=0, atol=1e-9)
    np.testing.assert_allclose(m, gm.means_, rtol=0, atol=1e-9)
    np.testing.assert_allclose(c, gm.covariances_, rtol=0, atol=1e-9)
    block = ev.fit_gmm(x, order, seed=11)
    np.testing.assert_allclose(block.means, gm.means_ * x.std(axis=0) + x.mean(axis=0),
                               rtol=1e-9, atol=1e-9)


def test_plotting_position_quantiles_equal_numpy_quantile():
    from evdispatch.controller.forecast.ev_gmm import _quantiles_at

    rng = np.random.default_rng(2)
    for shape, n in (((2001,), 137), ((999, 7), 400), ((5, 3), 9)):
        s = rng.standard_normal(shape)
        want = np.quantile(s, (np.arange(n) + 0.5) / n, axis=0)
        assert np.array_equal(_quantiles_at(s, n), want)


def test_cv_mae_is_larger_for_a_too_small_order():
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.normal(-4, 1, 400), rng.normal(4, 1, 400)])[:, None]
    with threadpool_limits(1):
        m1, _ = ev.cv_mae(x, 1)
        m2, _ = ev.cv_mae(x, 2)
    assert m1 > 1.5 * m2


# ---------------------------------------------------------------------------------------
# fitted model on the synthetic history
# ---------------------------------------------------------------------------------------


def test_fit_summary_and_dominant_variant(model):
    s = model.summary()
    assert set(s["variant"]) == {"multivariate", "univariate", "mixed"}
    assert list(s.columns[:8]) == ["station", "day_type", "variant", "order", "A", "B", "R", "E"]
    assert (s.groupby("day_type")["chosen"].sum() == 1).all()
    assert np.isfinite(s[["A", "B", "R", "E"]].to_numpy(float)).all()
    # E = A + B + R (unit weights)
    assert np.allclose(s["E"], s["A"] + s["B"] + s["R"])
    # the variant chosen on inner folds serves every group; the synthetic energy is tied to
    # the stay, which the univariate variant cannot reproduce
    assert set(s[s["chosen"].astype(bool)]["variant"]) == {model.meta["choice"]["variant"]}
    assert model.meta["choice"]["variant"] != "univariate"
    # every fine day type has a group
    assert set(model.day_type_group) == {"mon-thu", "fri", "sat", "sun"}


def test_sampled_sessions_respect_physical_bounds(model):
    x = model.sample_sessions(dt.date(2024, 6, 3), 5000, rng=1)
    i = {f: k for k, f in enumerate(FEATURES)}
    assert np.all((x[:, i["arrival_h"]] >= 0) & (x[:, i["arrival_h"]] < 24))
    assert np.all(x[:, i["stay_h"]] > 0)
    assert np.all((x[:, i["soc_arrival"]] >= 0) & (x[:, i["soc_target"]] <= 1))
    assert np.all(x[:, i["soc_target"]] >= x[:, i["soc_arrival"]])
    assert np.all(x[:, i["e_kwh"]] > 0) and np.all(x[:, i["p_max_kw"]] > 0)


def test_model_reproduces_synthetic_marginals(model):
    """A fresh sample of the same process is not rejected (p > 0.001: the fitted model has
    its own estimation error, so p-values of a correct model are smaller than uniform;
    measured p = 0.005 for arrival and 0.94 for energy), while the same marginals without
    the dependence (univariate variant) are rejected for the energy (the energy is tied to
    the stay through the target SoC)."""
    hist = synthetic_history(seed=7)
    ks = ev.holdout_ks(model, hist, per_session=5, rng=3)
    assert ks["arrival_h"] > 1e-3
    assert ks["e_need_kwh"] > 1e-3
    indep = ev.EvModel.from_dict(model.to_dict())
    for g in indep.groups.values():
        v = g.variant
        g.variant = ev.VariantModel("univariate", v.marginals, [], dict(v.fixed))
    ks_indep = ev.holdout_ks(indep, hist, per_session=5, rng=3)
    assert ks_indep["e_need_kwh"] < 1e-3


def test_json_roundtrip_is_exact(model, tmp_path):
    d = model.to_dict()
    text = json.dumps(d, allow_nan=False)
    back = ev.EvModel.from_dict(json.loads(text))
    assert back.to_dict() == d
    a = model.sample_scenarios(dt.date(2024, 6, 3), 3, STATION, TZ, rng=11)
    b = back.sample_scenarios(dt.date(2024, 6, 3), 3, STATION, TZ, rng=11)
    assert a == b
    paths = ev.save_ev_models({"EVX": model}, tmp_path)
    assert [p.name for p in paths] == ["ev-EVX.json"]
    loaded = ev.load_ev_models(tmp_path)
    assert list(loaded) == ["EVX"] and loaded["EVX"].to_dict() == d


def test_from_dict_rejects_bad_models(model, tmp_path):
    d = model.to_dict()
    with pytest.raises(DataError):
        ev.EvModel.from_dict({**d, "kind": "pv"})
    bad = json.loads(json.dumps(d))
    g = next(iter(bad["groups"].values()))
    g["count_probs"] = [0.5] * len(g["count_probs"]) + [0.7]
    with pytest.raises(DataError):
        ev.EvModel.from_dict(bad)
    bad = json.loads(json.dumps(d))
    bad["day_type_group"].pop("sun")
    with pytest.raises(DataError):
        ev.EvModel.from_dict(bad)
    (tmp_path / "ev-BROKEN.json").write_text("{not json")
    with pytest.raises(DataError, match="ev-BROKEN.json"):
        ev.load_ev_models(tmp_path)


def test_scenarios_weights_and_count(model):
    sc = model.sample_scenarios(dt.date(2024, 6, 7), 5, STATION, TZ, rng=0)
    assert len(sc) == 5
    assert sum(s.weight for s in sc) == pytest.approx(1.0)
    assert all(s.weight > 0 for s in sc)
    assert all(isinstance(x, ev.EvSession) for s in sc for x in s.sessions)
    # reproducible with the same seed
    assert sc == model.sample_scenarios(dt.date(2024, 6, 7), 5, STATION, TZ, rng=0)


def test_scenario_day_is_the_local_day_on_dst_change(model):
    for day, hours in ((dt.date(2024, 3, 31), 23), (dt.date(2024, 10, 27), 25)):
        start, end = ev.day_bounds(day, TZ)
        assert (end - start) == pd.Timedelta(hours=hours)
        for s in model.sample_scenarios(day, 4, STATION, TZ, rng=2):
            for x in s.sessions:
                assert start <= x.arrival < x.departure <= end


# ---------------------------------------------------------------------------------------
# plug and station constraints (property tests)
# ---------------------------------------------------------------------------------------


def check_feasible(sessions, station, start, end):
    plug_ids = [p.id for p in station.plugs]
    plug_p = {p.id: p.p_max_kw for p in station.plugs}
    for s in sessions:
        assert s.station_id == station.id
        assert s.plug_id in plug_ids
        assert s.arrival.tz is not None and str(s.arrival.tz) == "UTC"
        assert start <= s.arrival < s.departure <= end
        assert 0.0 <= s.soc_arrival <= s.soc_target <= 1.0
        assert s.e_kwh > 0
        assert 0 < s.p_max_kw <= min(plug_p[s.plug_id], station.p_max_kw) + 1e-9
    for pid in plug_ids:
        mine = sorted((s for s in sessions if s.plug_id == pid), key=lambda s: s.arrival)
        for a, b in zip(mine, mine[1:], strict=False):
            assert a.departure <= b.arrival, "overlap on a plug"
    # at any instant at most max_active EVs: check at every arrival (max of a step function)
    for s in sessions:
        active = sum(1 for o in sessions if o.arrival <= s.arrival < o.departure)
        assert active <= station.max_active_plugs


@settings(max_examples=200, deadline=None)
@given(
    data=st.lists(
        st.tuples(st.floats(0, 86000), st.floats(1, 20000)), min_size=0, max_size=40
    ),
    n_plugs=st.integers(1, 5),
    max_active=st.integers(1, 5),
)
def test_assign_plugs_never_violates_constraints(data, n_plugs, max_active):
    arr = np.array(sorted(a for a, _ in data))
    dep = arr + np.array([d for _, d in data])[: arr.size] if data else np.empty(0)
    plugs = ev.assign_plugs(arr, dep, n_plugs, max_active)
    ok = np.flatnonzero(plugs >= 0)
    for p in range(n_plugs):
        idx = ok[plugs[ok] == p]
        for i, j in zip(idx, idx[1:], strict=False):
            assert dep[i] <= arr[j]
    for i in ok:
        assert np.sum((arr[ok] <= arr[i]) & (dep[ok] > arr[i])) <= max_active
    # greedy is not wasteful: a dropped session had no free plug or the station was full
    for i in np.flatnonzero(plugs < 0):
        before = ok[ok < i]
        active = np.sum(dep[before] > arr[i])
        busy = {int(plugs[j]) for j in before if dep[j] > arr[i]}
        assert active >= max_active or len(busy) >= n_plugs


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    n_plugs=st.integers(1, 4),
    max_active=st.integers(1, 4),
    plug_kw=st.floats(3.0, 400.0),
    station_kw=st.floats(3.0, 400.0),
    day=st.dates(dt.date(2024, 1, 1), dt.date(2026, 12, 31)),
    n=st.integers(1, 6),
    seed=st.integers(0, 2**31),
)
@pytest.mark.slow
def test_scenarios_never_violate_plug_or_station_constraints(
    model, n_plugs, max_active, plug_kw, station_kw, day, n, seed
):
    station = StationCfg(
        "S", max_active, station_kw, [PlugCfg(f"P{i}", plug_kw * (1 + i)) for i in range(n_plugs)]
    )
    start, end = ev.day_bounds(day, TZ)
    sc = model.sample_scenarios(day, n, station, TZ, rng=seed, n_days=200)
    assert 1 <= len(sc) <= n
    assert sum(s.weight for s in sc) == pytest.approx(1.0)
    for s in sc:
        check_feasible(s.sessions, station, start, end)


def test_dense_station_drops_sessions_that_do_not_fit(model):
    one = StationCfg("S1", 1, 50.0, [PlugCfg("A", 50.0), PlugCfg("B", 50.0)])
    days = model.sample_days(dt.date(2024, 6, 4), 300, one, TZ, rng=4)
    start, end = ev.day_bounds(dt.date(2024, 6, 4), TZ)
    for d in days:
        check_feasible(d, one, start, end)
    # with one active EV at a time, plug B is never needed
    assert all(s.plug_id == "A" for d in days for s in d)


# ---------------------------------------------------------------------------------------
# day-type grouping and bad data
# ---------------------------------------------------------------------------------------


def test_empty_day_type_is_merged_not_a_crash():
    hist = synthetic_history(n_days=140, types={"mon-thu", "fri", "sat"})  # no Sundays at all
    m = ev.fit_ev_model(hist, "EVX", orders=range(1, 3), min_sessions=100)
    assert m.day_type_group["sun"] in m.groups
    assert m.day_type_group["sun"] != "sun"
    sc = m.sample_scenarios(dt.date(2024, 6, 2), 2, STATION, TZ, rng=0)  # a Sunday
    assert sum(s.weight for s in sc) == pytest.approx(1.0)


def test_too_little_data_is_a_clear_error():
    hist = synthetic_history(n_days=3)
    with pytest.raises(DataError, match="too few data"):
        ev.fit_ev_model(hist, "EVX", orders=range(1, 3))


DESL_HEADER = (
    "Session,CCS,Arrival,Departure,Stay (min),Energy (Wh),Pmax (W),Preq_max (W),"
    '"Controlled session (0=False, 1=True)",TotalCapacity,BulkCapacity,SOC arrival,'
    "SOC departure,Energy capacity (Wh)\n"
)


def test_desl_reader_drops_and_counts_bad_rows(tmp_path):
    rows = [
        "1,CCS1,2022-04-12 19:27:00,2022-04-12 19:38:00,12,5159.65,80238,96600,0,1,1,83.0,89.0,1",
        "2,CCS2,2022-04-12 19:45:00,2022-04-12 19:40:00,17,12971.3,68916,75300,0,1,1,71.0,88.0,1",
        "3,CCS1,2022-04-12 20:00:00,2022-04-12 20:30:00,30,,68916,75300,0,1,1,20.0,80.0,1",
        "4,CCS1,2022-04-13 08:00:00,2022-04-13 08:30:00,30,30000,90000,95000,0,1,1,30.0,80.0,1",
        "5,CCS2,not a date,2022-04-13 08:30:00,30,30000,90000,95000,0,1,1,30.0,80.0,1",
        "6,CCS2,2022-04-13 09:00:00,2022-04-13 09:30:00,30,30000,90000,95000,0,1,1,80.0,30.0,1",
    ]
    p = tmp_path / "sessions.csv"
    p.write_text(DESL_HEADER + "\n".join(rows) + "\n")
    h = read_desl_level3(p)
    assert len(h.sessions) == 2
    assert h.dropped == {
        "missing value": 1,
        "departure <= arrival": 1,
        "unparsable or non-existent time": 1,
        "SoC at departure <= SoC at arrival": 1,
    }
    # the lossless-equivalent capacity gives back the measured AC energy
    s = h.sessions.iloc[1]
    assert (s.soc_target - s.soc_arrival) * s.e_kwh == pytest.approx(30.0)
    assert s.arrival == pd.Timestamp("2022-04-13 06:00:00", tz="UTC")  # CEST = UTC+2
    assert list(h.day_counts["n_sessions"]) == [1, 1]


def test_desl_reader_missing_column_or_file(tmp_path):
    p = tmp_path / "sessions.csv"
    p.write_text("Session,CCS,Arrival\n1,CCS1,2022-04-12 19:27:00\n")
    with pytest.raises(DataError, match="missing column"):
        read_desl_level3(p)
    with pytest.raises(DataError, match="not found"):
        read_desl_level3(tmp_path / "nope.csv")
    p.write_text(DESL_HEADER)
    with pytest.raises(DataError, match="no valid session"):
        read_desl_level3(p)


def test_acn_reader_derives_consistent_features(tmp_path):
    head = "arrival,departure,requested_energy (kWh),delivered_energy (kWh),station_id,session_id,estimated_departure,claimed\n"
    rows = [
        "2019-05-01 08:00:00-07:00,2019-05-01 16:00:00-07:00,20,15.0,CA-1,a,,True",
        "2019-05-01 09:00:00-07:00,2019-05-01 12:00:00-07:00,10,8.0,CA-2,b,,True",
        "2019-05-01 10:00:00-07:00,2019-05-01 09:00:00-07:00,10,8.0,CA-3,c,,True",
        "2019-05-02 10:00:00-07:00,2019-05-02 11:00:00-07:00,10,,CA-3,d,,False",
        "2019-05-02 10:00:00-07:00,2019-05-02 11:00:00-07:00,10,0.0,CA-4,e,,False",
    ]
    f = tmp_path / "2019-05-01_2019-08-31.csv.gz"
    import gzip

    with gzip.open(f, "wt") as fh:
        fh.write(head + "\n".join(rows) + "\n")
    h = read_acn_caltech(tmp_path, plugs_per_station=2)
    assert len(h.sessions) == 2
    assert h.dropped == {"missing value": 1, "non-positive delivered energy": 1, "departure <= arrival": 1}
    s = h.sessions
    assert np.allclose((s.soc_target - s.soc_arrival) * s.e_kwh, [15.0, 8.0])
    assert (s.soc_arrival >= 0.1 - 1e-9).all() and (s.soc_target <= 1).all()
    assert (s.p_max_kw >= s[["stay_h"]].to_numpy()[:, 0] * 0 + 1).all()
    # 4 EVSEs seen, 2 per station -> 2 station-days per observed day; 2 sessions on May 1
    c = h.day_counts
    assert c.groupby("day")["n_sessions"].sum().to_dict() == {dt.date(2019, 5, 1): 2}
    assert len(c) == 2
    with gzip.open(f, "wt") as fh:
        fh.write("arrival,departure\n")
    with pytest.raises(DataError, match="missing column"):
        read_acn_caltech(tmp_path)
    with pytest.raises(DataError):
        read_acn_caltech(tmp_path / "empty-folder")
