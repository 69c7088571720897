"""The combined scenario set (evdispatch.controller.forecast.scenarios) on the ELL site."""

from __future__ import annotations

import datetime as dt
import shutil

import numpy as np
import pandas as pd
import pytest

from evdispatch.controller.config import load_config
from evdispatch.controller.forecast.scenarios import ScenarioSet, build_scenarios
from evdispatch.errors import DataError
from evdispatch.paths import CONFIG_DIR, MODELS_DIR

DAY = dt.date(2016, 6, 16)


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG_DIR / "ell.yaml")


@pytest.fixture(scope="module")
def sset(cfg) -> ScenarioSet:
    return build_scenarios(cfg, DAY, rng=1)


def test_shapes_weights_and_bus_order(cfg, sset):
    from evdispatch.physics.network import build_network

    S = cfg.dayahead.scenarios.ev * cfg.dayahead.scenarios.load * cfg.dayahead.scenarios.pv
    assert sset.p_kw.shape == (S, 288, len(cfg.grid.buses)) == sset.q_kvar.shape
    assert sset.bus_ids == list(build_network(cfg).bus_ids)
    assert sset.weights.shape == (S,) and np.all(sset.weights > 0)
    assert sset.weights.sum() == pytest.approx(1.0)
    assert len(sset.ev) == S and sset.members.shape == (S, 3)
    assert sset.times[0] == pd.Timestamp("2016-06-15T22:00Z") and len(sset.times) == 288
    assert np.all(np.diff(sset.times) == pd.Timedelta(minutes=5))
    assert sset.shape == (5, 5, 3)


def test_members_compose_the_injections(cfg, sset):
    """p_kw[s] = loads of member i_load at their buses - PV of member i_pv at theirs."""
    b = {bid: i for i, bid in enumerate(sset.bus_ids)}
    for s in (0, 7, 31, len(sset.weights) - 1):
        i_ev, i_load, i_pv = sset.members[s]
        expect = np.zeros((len(sset.times), len(sset.bus_ids)))
        q = np.zeros_like(expect)
        for ld in cfg.resources.loads:
            expect[:, b[ld.bus]] += sset.p_load_kw[ld.id][i_load]
            q[:, b[ld.bus]] += sset.q_load_kvar[ld.id][i_load]
        for p in cfg.resources.pv:
            expect[:, b[p.bus]] -= sset.p_pv_kw[p.id][i_pv]
        np.testing.assert_allclose(sset.p_kw[s], expect)
        np.testing.assert_allclose(sset.q_kvar[s], q)
        w = sset.w_ev[i_ev] * sset.w_load[i_load] * sset.w_pv[i_pv]
        assert sset.weights[s] == pytest.approx(w)
        assert sset.ev[s] is sset.ev[np.flatnonzero(sset.members[:, 0] == i_ev)[0]]
    # EV power is not an uncontrollable injection: the EVCS buses carry nothing
    for st in cfg.resources.evcs:
        if all(ld.bus != st.bus for ld in cfg.resources.loads) and all(
                p.bus != st.bus for p in cfg.resources.pv):
            assert np.all(sset.p_kw[:, :, b[st.bus]] == 0.0)
    # PV at night is zero, loads positive
    assert np.all(sset.p_kw[:, :30].sum(axis=2) > 0)
    assert all(np.all(v >= 0) for v in sset.p_pv_kw.values())


def test_pv_scenarios_are_ordered_quantiles(sset):
    for pid, p in sset.p_pv_kw.items():
        assert p.shape[0] == 3
        assert np.all(p[0] <= p[1] + 1e-9) and np.all(p[1] <= p[2] + 1e-9)
        lo, hi = sset.pv_band_kw[pid]
        assert np.all(lo <= p[1] + 1e-9) and np.all(p[1] <= hi + 1e-9)
    np.testing.assert_allclose(sset.w_pv, [0.275, 0.45, 0.275])


@pytest.mark.parametrize("day", [dt.date(2016, 6, 16), dt.date(2016, 6, 26),
                                 dt.date(2026, 12, 12)])
def test_sessions_respect_plugs_and_station(cfg, day):
    """Property: no overlap on a plug, never more EVs than max_active_plugs, config plug ids."""
    s = build_scenarios(cfg, day, n_load=1, n_pv=1, rng=day.toordinal())
    stations = {st.id: st for st in cfg.resources.evcs}
    n_sessions = 0
    for entry in s.ev:
        assert set(entry) == set(stations)
        for sid, sessions in entry.items():
            st = stations[sid]
            plugs = {p.id: p for p in st.plugs}
            events = []
            for ses in sessions:
                n_sessions += 1
                assert ses.station_id == sid and ses.plug_id in plugs
                assert ses.departure > ses.arrival
                assert str(ses.arrival.tz) == "UTC"
                assert 0 <= ses.soc_arrival <= ses.soc_target <= 1
                assert 0 < ses.p_max_kw <= plugs[ses.plug_id].p_max_kw + 1e-9
                events += [(ses.arrival, 1), (ses.departure, -1)]
            for pid in plugs:
                on = sorted((x.arrival, x.departure) for x in sessions if x.plug_id == pid)
                assert all(a[1] <= b[0] for a, b in zip(on, on[1:], strict=False))
            active = np.cumsum([d for _, d in sorted(events, key=lambda e: (e[0], e[1]))])
            assert active.size == 0 or active.max() <= st.max_active_plugs
    assert n_sessions > 0


def test_dst_day_and_reproducibility(cfg):
    d = dt.date(2026, 3, 29)
    a = build_scenarios(cfg, d, n_ev=0, n_load=2, n_pv=2, rng=5)
    b = build_scenarios(cfg, d, n_ev=0, n_load=2, n_pv=2, rng=5)
    assert a.p_kw.shape == (4, 276, len(cfg.grid.buses))
    np.testing.assert_array_equal(a.p_kw, b.p_kw)
    c = build_scenarios(cfg, d, n_ev=0, n_load=2, n_pv=2, rng=6)
    assert not np.array_equal(a.p_kw, c.p_kw)
    assert all(v == [] for e in a.ev for v in e.values())


def test_missing_models_are_clear_errors(cfg, tmp_path):
    for f in ("load-L1-ELLA.json", "load-L2-ELLB.json", "pv-analog.json"):
        shutil.copy(MODELS_DIR / f, tmp_path / f)
    s = build_scenarios(cfg, DAY, n_ev=0, n_load=2, n_pv=1, models_dir=tmp_path)
    assert s.p_kw.shape[0] == 2
    with pytest.raises(DataError, match="no EV model for station"):
        build_scenarios(cfg, DAY, n_ev=2, n_load=1, n_pv=1, models_dir=tmp_path)
    (tmp_path / "pv-analog.json").unlink()
    with pytest.raises(DataError, match="no PV analog model"):
        build_scenarios(cfg, DAY, n_ev=0, n_load=1, n_pv=1, models_dir=tmp_path)
    with pytest.raises(ValueError, match="scenario counts"):
        build_scenarios(cfg, DAY, n_ev=0, n_load=0, n_pv=1)


def test_csv_forecast_source(cfg, tmp_path):
    t15 = pd.date_range("2016-06-15T21:00Z", periods=110, freq="15min")
    noon = np.clip(np.cos((t15.hour + t15.minute / 60 - 11.5) / 12 * 2 * np.pi), 0, None)
    df = pd.DataFrame({"time": t15.strftime("%Y-%m-%dT%H:%M:%SZ"),
                       "ghi_q05": 100 * noon, "ghi_q50": 500 * noon, "ghi_q95": 900 * noon,
                       "temp_air_q50": 20.0})
    df.to_csv(tmp_path / "soda.csv", index=False)
    s = build_scenarios(cfg, DAY, n_ev=0, n_load=1, n_pv=3, forecast_source=tmp_path / "soda.csv")
    p = s.p_pv_kw["PV1"]
    assert p[0].max() < 0.25 * p[2].max() and p[2].max() > 0.5 * 13.0


def test_leave_one_out_loads(cfg, data_dir):
    s = build_scenarios(cfg, DAY, n_ev=0, n_load=3, n_pv=1, history_dir=data_dir)
    ref = build_scenarios(cfg, DAY, n_ev=0, n_load=3, n_pv=1)
    # the LOO fit differs slightly from the shipped all-days fit
    assert not np.allclose(s.load_mean_kw["L1-ELLA"], ref.load_mean_kw["L1-ELLA"])
    np.testing.assert_allclose(s.load_mean_kw["L1-ELLA"], ref.load_mean_kw["L1-ELLA"], atol=0.5)
