"""The API of a running daemon (``evdispatch run`` against ``evdispatch sim``, its page on an
ephemeral loopback port): every response against its JSON Schema, the stream, ``/metrics``
through prometheus_client's own parser, bad inputs as 400 naming the field, overrides with a
token (bearer and cookie) that reach the device through the envelope and lapse, and the
daemon still owning SIGTERM with the web server running."""

from __future__ import annotations

import json
import math

import httpx
import jsonschema
import pytest
from prometheus_client.parser import text_string_to_metric_families

from evdispatch.controller.web.schemas import ERROR, OVERRIDE_POSTED, SCHEMAS, STATE
from tests.web.conftest import TOKEN, wait_for

pytestmark = pytest.mark.slow

AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _get(site, path, **kw) -> httpx.Response:
    return httpx.get(site.url + path, timeout=10, **kw)


def _check(site, path, route=None, **kw) -> dict:
    r = _get(site, path, **kw)
    assert r.status_code == 200, (path, r.status_code, r.text[:300])
    body = r.json()
    jsonschema.validate(body, SCHEMAS[route or path.split("?")[0]])
    return body


def test_state_devices_events_plan_healthz_match_their_schemas(live_site):
    a = _check(live_site, "/api/v1/state")
    b = wait_for(lambda: (s := _check(live_site, "/api/v1/state"))["seq"] > a["seq"] and s,
                 10.0, "a newer state")
    assert b["ts"] >= a["ts"] and b["source"] == "daemon"
    assert b["cycle"] is not None and b["cycle"]["fallback"]  # --no-mpc: the fallback
    assert {d["id"] for d in b["devices"]} == {"BESS1", "PMU-B01"}
    assert math.isfinite(b["gcp"]["p_kw"])
    assert b["slot"] is not None and b["plan"]["slots"] in (276, 288, 300)
    _check(live_site, "/api/v1/devices")
    ev = _check(live_site, "/api/v1/events?limit=50")
    assert ev["events"] and ev["events"][0]["t_s"] >= ev["events"][-1]["t_s"]  # newest first
    since = ev["events"][0]["ts"]
    newer = _check(live_site, "/api/v1/events?since=" + since.replace("+", "%2B"),
                   "/api/v1/events")
    assert all(e["ts"] > since for e in newer["events"])
    plan = _check(live_site, f"/api/v1/plan?day={live_site.today()}", "/api/v1/plan")
    assert plan["slots"] == len(plan["p_plan_kw"])
    _check(live_site, "/api/v1/plan/days")
    h = _check(live_site, "/healthz")
    assert h["status"] == "ok" and h["last_cycle_age_s"] <= 2 * h["period_s"]
    _check(live_site, "/api/v1/overrides")


def test_timeseries_json_and_csv(live_site):
    wait_for(lambda: _get(live_site, "/api/v1/timeseries?series=gcp_p_kw").status_code == 200,
             20.0, "committed measurements")
    wait_for(lambda: len(_check(live_site, "/api/v1/timeseries?series=gcp_p_kw&step=1",
                                "/api/v1/timeseries")["series"][0]["t_s"]) >= 3,
             20.0, "three seconds of GCP data")
    doc = _check(live_site, "/api/v1/timeseries?series=gcp_p_kw,bess_soc:BESS1,plan_p_kw,"
                 "bess_setpoint_p_kw:BESS1&step=1", "/api/v1/timeseries")
    names = [s["name"] for s in doc["series"]]
    assert names == ["gcp_p_kw", "bess_soc:BESS1", "plan_p_kw", "bess_setpoint_p_kw:BESS1"]
    assert all(0.0 <= v <= 1.0 for v in doc["series"][1]["values"])
    r = _get(live_site, "/api/v1/timeseries?series=gcp_p_kw&step=1&format=csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    lines = r.text.strip().splitlines()
    assert lines[0] == "series,time_utc,t_s,value" and len(lines) >= 4


def test_stream_sends_a_fresh_snapshot_then_a_state_every_second(live_site):
    states = []
    with httpx.stream("GET", live_site.url + "/api/v1/stream", timeout=15) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        event = None
        for line in r.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == "state":
                doc = json.loads(line[6:])
                jsonschema.validate(doc, STATE)
                states.append(doc)
                if len(states) == 3:
                    break
    assert [s["seq"] for s in states] == sorted({s["seq"] for s in states})


def test_metrics_parse_with_prometheus_clients_parser(live_site):
    r = _get(live_site, "/metrics")
    assert r.status_code == 200
    fams = {f.name: f for f in text_string_to_metric_families(r.text)}
    for name in ("evdispatch_gcp_p_kw", "evdispatch_plan_p_kw", "evdispatch_gcp_deviation_kw",
                 "evdispatch_slot_energy_error_kwh", "evdispatch_mpc_solve_seconds",
                 "evdispatch_mpc_fallbacks", "evdispatch_device_up",
                 "evdispatch_device_data_age_seconds", "evdispatch_bess_soc",
                 "evdispatch_overrides_active"):
        assert name in fams, name
    gcp = fams["evdispatch_gcp_p_kw"].samples[0].value
    assert math.isfinite(gcp)
    up = {s.labels["device"]: s.value for s in fams["evdispatch_device_up"].samples}
    assert up == {"BESS1": 1.0, "PMU-B01": 1.0}
    fallbacks = [s for s in fams["evdispatch_mpc_fallbacks"].samples
                 if s.name == "evdispatch_mpc_fallbacks_total"]
    assert fallbacks[0].value >= 1


BAD = [
    ("/api/v1/timeseries?series=nope_kw", "series"),
    ("/api/v1/timeseries?series=bess_soc", "series"),
    ("/api/v1/timeseries?series=bess_soc:NOPE", "series"),
    ("/api/v1/timeseries?series=gcp_p_kw&from=yesterday", "from"),
    ("/api/v1/timeseries?series=gcp_p_kw&from=2026-01-01T00:00:00", "from"),
    ("/api/v1/timeseries?series=gcp_p_kw&from=2099-01-01T00:00:00Z", "from"),
    ("/api/v1/timeseries?series=gcp_p_kw&to=2001-01-01T00:00:00Z", "to"),
    ("/api/v1/timeseries?series=gcp_p_kw&step=0", "step"),
    ("/api/v1/timeseries?series=gcp_p_kw&step=abc", "step"),
    ("/api/v1/timeseries?series=gcp_p_kw&format=xml", "format"),
    ("/api/v1/plan?day=tomorrow", "day"),
    ("/api/v1/events?since=noon", "since"),
    ("/api/v1/events?limit=-3", "limit"),
    ("/api/v1/ev/sessions?from=x&to=y", "from"),
]


@pytest.mark.parametrize(("path", "field"), BAD)
def test_bad_query_is_a_400_naming_the_field(live_site, path, field):
    r = _get(live_site, path)
    assert r.status_code == 400, (path, r.status_code, r.text[:200])
    jsonschema.validate(r.json(), ERROR)
    assert r.json()["field"] == field


BAD_OVERRIDES = [
    ({"kind": "bess", "device": "BESS1", "p_kw": 10, "ttl_s": 0}, "ttl_s"),
    ({"kind": "bess", "device": "BESS1", "p_kw": 10, "ttl_s": 7 * 86400}, "ttl_s"),
    ({"kind": "bess", "device": "BESS1", "p_kw": 500, "ttl_s": 60}, "p_kw"),
    ({"kind": "bess", "device": "BESS9", "p_kw": 5, "ttl_s": 60}, "device"),
    ({"kind": "bess", "device": "BESS1", "p_kw": "x", "ttl_s": 60}, "p_kw"),
    ({"kind": "mode", "mode": "turbo", "ttl_s": 60}, "mode"),
    ({"kind": "warp", "ttl_s": 60}, "kind"),
    ({"kind": "mode", "mode": "safe", "ttl_s": 60, "colour": 1}, "colour"),
    ([1, 2], "body"),
]


@pytest.mark.parametrize(("body", "field"), BAD_OVERRIDES)
def test_bad_override_is_a_400_naming_the_field(live_site, body, field):
    r = httpx.post(live_site.url + "/api/v1/overrides", json=body, headers=AUTH, timeout=10)
    assert r.status_code == 400, r.text
    assert r.json()["field"] == field


def test_override_needs_a_token_reaches_the_device_and_lapses(live_site):
    url = live_site.url + "/api/v1/overrides"
    body = {"kind": "bess", "device": "BESS1", "p_kw": 17.5, "ttl_s": 4, "reason": "test"}
    r = httpx.post(url, json=body, timeout=10)
    assert r.status_code == 401 and r.json()["field"] == "authorization"
    r = httpx.post(url, json=body, headers={"Authorization": "Bearer wrong-token-xxxxxxxx"},
                   timeout=10)
    assert r.status_code == 401
    r = httpx.post(url, json=body, headers=AUTH, timeout=10)
    assert r.status_code == 201, r.text
    jsonschema.validate(r.json(), OVERRIDE_POSTED)
    oid = r.json()["override"]["id"]
    st = _check(live_site, "/api/v1/state")
    assert [o["id"] for o in st["overrides"]] == [oid]
    # Through the envelope to the converter: the simulator's measured power follows.
    wait_for(lambda: abs(_check(live_site, "/api/v1/state")["bess"][0]["p_kw"] - 17.5) < 0.5,
             15.0, "the BESS at the override's set-point")
    wait_for(lambda: not _check(live_site, "/api/v1/state")["overrides"], 20.0, "the lapse")

    def reasons():
        ev = _check(live_site, "/api/v1/events?kind=override&limit=20", "/api/v1/events")
        return [e["reason"] for e in ev["events"] if e["component"] == "web:operator"]

    wait_for(lambda: any(f"#{oid}" in x and "lapsed" in x for x in reasons()), 10.0,
             "the lapse recorded as an event")
    reasons = reasons()
    assert any(f"#{oid}" in x and "(test)" in x for x in reasons), reasons


def test_cookie_exchange_origin_check_and_delete(live_site):
    base = live_site.url
    with httpx.Client(base_url=base, timeout=10) as c:
        assert c.post("/api/v1/login", json={"token": "nope-nope-nope-nope"}).status_code == 401
        r = c.post("/api/v1/login", json={"token": TOKEN})
        assert r.status_code == 200 and r.json()["name"] == "operator"
        cookie = r.headers["set-cookie"].lower()
        assert "httponly" in cookie and "samesite=strict" in cookie
        body = {"kind": "mode", "mode": "hold", "ttl_s": 60}
        r = c.post("/api/v1/overrides", json=body, headers={"Origin": "http://evil.example"})
        assert r.status_code == 403 and r.json()["field"] == "origin"
        r = c.post("/api/v1/overrides", json=body, headers={"Origin": base})
        assert r.status_code == 201, r.text
        oid = r.json()["override"]["id"]
        r = c.delete(f"/api/v1/overrides/{oid}", headers={"Origin": base})
        assert r.status_code == 200 and r.json()["ended"]["id"] == oid
        assert c.delete(f"/api/v1/overrides/{oid}", headers={"Origin": base}).status_code == 404
    assert _check(live_site, "/api/v1/state")["overrides"] == []


def test_unknown_route_is_json_and_sigterm_still_stops_the_daemon(live_site):
    r = _get(live_site, "/api/v1/nothing")
    assert r.status_code == 404 and "error" in r.json()
    rc, out = live_site.close()
    live_site.daemon = live_site.sim = None
    assert rc == 0, out[-2000:]
    assert "Traceback" not in out, out[-2000:]
