"""``evdispatch web --db FILE``: the read-only API of a store file (a day of 1-s rows, plans of
normal and daylight-saving days), its schemas, CSV exports, downsampling, the EV session
table and the absence of write routes; plus the per-client stream queue that drops a tab
which does not keep up."""

from __future__ import annotations

import asyncio
import csv
import datetime as dt
import io

import httpx
import jsonschema
import numpy as np
import pytest

from evdispatch.controller.web.hub import Client, LiveHub
from evdispatch.controller.web.schemas import ERROR, SCHEMAS
from tests.web.conftest import fill_store, serve_store, stop, wait_for

DAY = dt.date(2026, 6, 16)
SPRING, AUTUMN = dt.date(2026, 3, 29), dt.date(2026, 10, 25)
HOURS = 2


@pytest.fixture(scope="module")
def store_site(tmp_path_factory):
    root = tmp_path_factory.mktemp("web-store")
    db = root / "run.db"
    fill_store(db, DAY, HOURS * 3600, extra_plans=(SPRING, AUTUMN))
    proc, url = serve_store(db, root)
    try:
        line = proc.stdout.readline()
        assert "serving" in line, line + (proc.stdout.read() if proc.poll() is not None else "")
        yield url
    finally:
        rc, out = stop(proc)
        assert "Traceback" not in out, out


def _json(url, path, route=None):
    r = httpx.get(url + path, timeout=20)
    assert r.status_code == 200, (path, r.text[:300])
    body = r.json()
    jsonschema.validate(body, SCHEMAS[route or path.split("?")[0]])
    return body


def test_state_of_a_store_is_its_last_row(store_site):
    st = _json(store_site, "/api/v1/state")
    assert st["source"] == "store" and st["site"] == "t" and st["timezone"] == "Europe/Zurich"
    assert st["plan"] == {"day": str(DAY), "slots": 288}
    assert st["slot"]["index"] == HOURS * 12 - 1
    assert st["gcp"]["p_kw"] == pytest.approx(10.0 + 5.0 * __import__("math").sin(
        (HOURS * 3600 - 1) / 1200.0), abs=1e-6)
    assert _json(store_site, "/healthz")["source"] == "store"
    _json(store_site, "/api/v1/devices")
    assert _json(store_site, "/api/v1/plan/days")["days"] == [str(SPRING), str(DAY),
                                                               str(AUTUMN)]


@pytest.mark.parametrize(("day", "slots"), [(DAY, 288), (SPRING, 276), (AUTUMN, 300)])
def test_plan_has_one_point_per_slot_also_on_dst_days(store_site, day, slots):
    plan = _json(store_site, f"/api/v1/plan?day={day}", "/api/v1/plan")
    assert plan["slots"] == len(plan["p_plan_kw"]) == slots
    # the scenario band, slot by slot around the plan
    lo, hi = np.asarray(plan["p_band_lo_kw"]), np.asarray(plan["p_band_hi_kw"])
    assert lo.size == hi.size == slots
    assert np.allclose(hi - np.asarray(plan["p_plan_kw"]), 4.0)
    assert np.allclose(np.asarray(plan["p_plan_kw"]) - lo, 3.0)


def test_timeseries_is_downsampled_in_the_server(store_site):
    doc = _json(store_site, "/api/v1/timeseries?series=gcp_p_kw,bess_soc:BESS1,"
                "plug_p_kw:EVCS1/P1,evcs_p_kw:EVCS1,plan_p_kw,tracking_error_kw",
                "/api/v1/timeseries")
    by = {s["name"]: s for s in doc["series"]}
    assert len(by["gcp_p_kw"]["t_s"]) <= 1500  # the default step keeps it small
    step = doc["step_s"]
    assert step >= HOURS * 3600 / 1500
    t_s = by["gcp_p_kw"]["t_s"]
    assert all(b - a == pytest.approx(step) for a, b in zip(t_s, t_s[1:], strict=False))
    assert len(by["plan_p_kw"]["t_s"]) == HOURS * 12
    assert len(by["tracking_error_kw"]["values"]) == HOURS * 12
    assert max(by["plug_p_kw:EVCS1/P1"]["values"]) == pytest.approx(7.0)
    t0 = dt.datetime(2026, 6, 15, 22, tzinfo=dt.UTC)
    one_s = _json(store_site, "/api/v1/timeseries?series=gcp_p_kw&step=1&from="
                  f"{t0.isoformat().replace('+', '%2B')}&to="
                  f"{(t0 + dt.timedelta(seconds=600)).isoformat().replace('+', '%2B')}",
                  "/api/v1/timeseries")
    assert len(one_s["series"][0]["t_s"]) == 600
    r = httpx.get(store_site + "/api/v1/timeseries?series=gcp_p_kw&step=1&from="
                  f"{t0.isoformat().replace('+', '%2B')}", timeout=20)
    assert r.status_code == 400 and r.json()["field"] == "step"  # a day at 1 s: too many


def test_csv_exports(store_site):
    r = httpx.get(store_site + "/api/v1/timeseries?series=gcp_p_kw&step=600&format=csv",
                  timeout=20)
    assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert len(rows) == HOURS * 6 and {rw["series"] for rw in rows} == {"gcp_p_kw"}
    r = httpx.get(store_site + "/api/v1/ev/sessions?format=csv", timeout=20)
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [(x["station"], x["plug"], x["session_id"]) for x in rows] == [("EVCS1", "P1", "S1")]
    assert float(rows[0]["e_delivered_kwh"]) == pytest.approx(1799 * 7.0 / 3600, rel=1e-6)


def test_sessions_and_events(store_site):
    s = _json(store_site, "/api/v1/ev/sessions")
    (one,) = s["sessions"]
    assert one["soc_first"] == pytest.approx(0.3) and one["soc_target"] == pytest.approx(0.8)
    ev = _json(store_site, "/api/v1/events")["events"]
    assert [e["reason"] for e in ev] == [f"event {k}" for k in (4, 3, 2, 1, 0)]
    only = _json(store_site, "/api/v1/events?kind=excluded&component=BESS1", "/api/v1/events")
    assert [e["reason"] for e in only["events"]] == ["event 3", "event 1"]


def test_a_store_has_no_write_routes(store_site):
    assert _json(store_site, "/api/v1/overrides")["writable"] is False
    r = httpx.post(store_site + "/api/v1/overrides", json={"kind": "mode", "mode": "safe",
                                                           "ttl_s": 60}, timeout=10)
    assert r.status_code == 405
    assert httpx.post(store_site + "/api/v1/login", json={"token": "x"},
                      timeout=10).status_code in (404, 405)


def test_range_past_the_store_is_a_400(store_site):
    r = httpx.get(store_site + "/api/v1/ev/sessions?from=2026-06-17T00:00:00Z&to=2026-06-16T"
                  "00:00:00Z", timeout=10)
    assert r.status_code == 400 and r.json()["field"] == "to"
    jsonschema.validate(r.json(), ERROR)
    r = httpx.get(store_site + "/api/v1/timeseries?series=gcp_p_kw&from=2030-01-01T00:00:00Z",
                  timeout=10)
    assert r.status_code == 400 and r.json()["field"] == "from"
    r = httpx.get(store_site + "/api/v1/plan?day=2020-01-01", timeout=10)
    assert r.status_code == 404 and r.json()["field"] == "day"


def test_a_client_that_does_not_keep_up_is_dropped_never_waited_for():
    async def main():
        fast, slow = Client(4), Client(4)

        class _Hub:  # only what broadcast needs
            clients = {fast, slow}
            counters = {"dropped": 0}

        for k in range(10):
            LiveHub.broadcast(_Hub, f"event {k}".encode())
            while not fast.queue.empty():  # the fast tab reads everything
                await fast.queue.get()
        assert slow.dropped and slow not in _Hub.clients and fast in _Hub.clients
        assert _Hub.counters["dropped"] == 1
        assert await slow.queue.get() is None  # its stream ends at once

    asyncio.run(main())


def test_stream_of_a_store_sends_one_snapshot(store_site):
    with httpx.stream("GET", store_site + "/api/v1/stream", timeout=20) as r:
        got = wait_for(lambda: next(line for line in r.iter_lines()
                                    if line.startswith("data: ")), 20.0, "a state event")
    assert '"source":"store"' in got
