"""The store's queries of the web API: the samples table and the JSON fallback of a store
written before it agree; the EV session table; events newest first with filters."""

from __future__ import annotations

import datetime as dt
import sqlite3

import pytest

from evdispatch.controller.store import Store
from tests.web.conftest import fill_store

DAY = dt.date(2026, 6, 16)


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    path = tmp_path_factory.mktemp("store") / "s.db"
    fill_store(path, DAY, 1200)
    return path


@pytest.mark.parametrize(("quantity", "device"), [
    ("gcp_p_kw", "PMU-B01"), ("bess_p_kw", "BESS1"), ("bess_soc", "BESS1"),
    ("evcs_p_kw", "EVCS1"), ("plug_p_kw", "EVCS1/P1"), ("pmu_f_hz", "PMU-B01")])
def test_samples_and_the_json_fallback_agree(db, tmp_path, quantity, device):
    st = Store(db, retention_days=1e6)
    try:
        t0, t1 = st.time_range()
        fast = st.series(quantity, device, t0, t1 + 1, 60.0)  # minute sums
        # Ends inside a minute: the partial minutes come from the 1-s samples.
        a, b = t0 + 17.0, t1 - 5.0
        edges = st.series(quantity, device, a, b, 120.0)
        per_s = st.series(quantity, device, a, b, 1.0)
    finally:
        st.close()
    bins: dict[float, list[float]] = {}
    for t, v in per_s:
        bins.setdefault(t // 120.0 * 120.0, []).append(v)
    assert [t for t, _ in edges] == sorted(bins)
    assert [v for _, v in edges] == pytest.approx([sum(x) / len(x) for _, x in
                                                   sorted(bins.items())], rel=1e-9, abs=1e-9)
    old = tmp_path / "old.db"  # the same rows, as a store written before the samples table
    with sqlite3.connect(db) as src, sqlite3.connect(old) as dst:
        src.backup(dst)
        dst.execute("DELETE FROM samples")
    st = Store(old, retention_days=1e6)
    try:
        slow = st.series(quantity, device, t0, t1 + 1, 60.0)
    finally:
        st.close()
    assert len(fast) == len(slow) == 20
    assert [t for t, _ in fast] == [t for t, _ in slow]
    assert [v for _, v in fast] == pytest.approx([v for _, v in slow], rel=1e-9, abs=1e-9)


def test_gcp_power_sample_is_the_pmu_power(db):
    st = Store(db, retention_days=1e6)
    try:
        t0, _ = st.time_range()
        (first,) = st.series("gcp_p_kw", "PMU-B01", t0, t0 + 1, 1.0)
    finally:
        st.close()
    assert first[1] == pytest.approx(10.0)  # fill_store: 10 + 5 sin(0) kW at unity power factor


def test_sessions_and_events_queries(db):
    st = Store(db, retention_days=1e6)
    try:
        t0, t1 = st.time_range()
        (s,) = st.ev_sessions(["EVCS1"], t0, t1 + 1)
        assert (s["plug"], s["session_id"], s["soc_target"]) == ("P1", "S1", 0.8)
        assert s["e_delivered_kwh"] == pytest.approx(1099 * 7.0 / 3600)
        ev = st.events(limit=3)
        assert [e["reason"] for e in ev] == ["event 4", "event 3", "event 2"]
        assert [e["reason"] for e in st.events(kind="excluded")] == ["event 3", "event 1"]
        assert st.events(since=ev[0]["t_s"]) == []
    finally:
        st.close()
