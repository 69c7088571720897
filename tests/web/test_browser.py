"""The live and history pages in a real headless Chromium (Debian's ``chromium``, driven by
Playwright for Python), against a daemon whose drivers run as their own processes on the
simulated site with a shared clock: the live GCP value moves, the plan chart has one point
per slot (also on daylight-saving days), a device whose driver is stopped turns stale, an
override is refused without a token and with one shows on the page, reaches the device and
lapses, the stream comes back after the server restarts, and no console error appears.
The tests of the live page run in this order on one site; the last one stops it.

Outside CI the tests are skipped when chromium or Playwright is missing; in CI
(``CI=true``) they fail instead. Screenshots go to the test's temporary folder.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil

import httpx
import pytest

from tests.web.conftest import (
    TOKEN,
    Site,
    fill_store,
    serve_store,
    stop,
    wait_for,
)

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
#: The shared clock runs at this many simulated seconds per second.
SPEED = 1.0


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in {"1", "true", "yes"}


@pytest.fixture(scope="module")
def browser():
    missing = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing = "playwright is not installed"
    if missing is None and not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
        missing = f"no chromium at {CHROMIUM} (apt-get install chromium)"
    if missing:
        if _in_ci():
            pytest.fail(missing)
        pytest.skip(missing)
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield b
        finally:
            b.close()


class Page:
    """A tab that records every console error and page error."""

    def __init__(self, browser, url: str):
        self.ctx = browser.new_context(viewport={"width": 1400, "height": 1100})
        self.page = self.ctx.new_page()
        self.errors: list[str] = []
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        # A console 'Failed to load resource' line does not name the request; this does.
        self.page.on("response", lambda r: r.status >= 400 and self.errors.append(
            f"HTTP {r.status} {r.request.method} {r.url}"))
        self.page.goto(url)

    def close(self):
        self.ctx.close()


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    s = Site(tmp_path_factory.mktemp("web-browser"), speed=SPEED, attach=True)
    try:
        s.start_sim()
        s.start_daemon()
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def live(browser, site):
    wait_for(lambda: all(not d["stale"] for d in httpx.get(
        site.url + "/api/v1/state", timeout=5).json()["devices"]), 60.0, "fresh devices")
    tab = Page(browser, site.url + "/")
    try:
        yield tab
    finally:
        tab.close()


def _text(page, sel) -> str:
    return page.locator(sel).inner_text()


def test_live_gcp_value_moves_and_the_plan_has_one_point_per_slot(live, site, tmp_path):
    page = live.page
    page.wait_for_function("document.getElementById('gcp-p-kw').dataset.ts", timeout=15000)
    first = page.get_attribute("#gcp-p-kw", "data-ts")
    # A new 1-s GCP sample on the page within 3 s (the stream ticks every second).
    page.wait_for_function(f"document.getElementById('gcp-p-kw').dataset.ts !== '{first}'",
                           timeout=3000)
    assert float(_text(page, "#gcp-p-kw")) == pytest.approx(
        httpx.get(site.url + "/api/v1/state", timeout=5).json()["gcp"]["p_kw"], abs=2.0)
    slots = httpx.get(site.url + "/api/v1/state", timeout=5).json()["plan"]["slots"]
    page.wait_for_selector("#chart-gcp path.plan", timeout=10000)
    assert page.get_attribute("#chart-gcp path.plan", "data-points") == str(slots)
    assert slots in (276, 288, 300)
    page.wait_for_selector("#chart-gcp path.gcp", timeout=10000)
    page.wait_for_selector("#events tr", timeout=15000)
    page.screenshot(path=str(tmp_path / "live.png"), full_page=True)
    assert live.errors == []


def test_override_refused_without_token_then_shown_applied_and_lapsed(live, site, tmp_path):
    body = {"kind": "bess", "device": "BESS1", "p_kw": -12.5, "ttl_s": 6}
    r = httpx.post(site.url + "/api/v1/overrides", json=body, timeout=10)
    assert r.status_code == 401
    page = live.page
    page.fill("#token", TOKEN)
    page.click("#login-form button")
    page.wait_for_function("document.getElementById('login-state').textContent"
                           ".includes('operator')", timeout=10000)
    page.select_option("#ov-kind", "bess")
    page.dispatch_event("#ov-form", "focusin")
    page.select_option("#ov-target", "BESS1")
    page.fill("#ov-value", "-12.5")
    page.fill("#ov-ttl", "6")
    page.click("#ov-form button")
    page.wait_for_selector("#overrides tr[data-override]", timeout=5000)
    st = httpx.get(site.url + "/api/v1/state", timeout=5).json()
    assert [(o["device"], o["p_kw"], o["by"]) for o in st["overrides"]] == [
        ("BESS1", -12.5, "operator")]
    # Through the envelope to the converter: the simulator's measurement follows.
    wait_for(lambda: abs(httpx.get(site.url + "/api/v1/state", timeout=5).json()
                         ["bess"][0]["p_kw"] + 12.5) < 0.5, 15.0, "the BESS at -12.5 kW")
    page.screenshot(path=str(tmp_path / "override.png"), full_page=True)
    page.wait_for_selector("#overrides tr[data-override]", state="detached", timeout=20000)
    assert httpx.get(site.url + "/api/v1/state", timeout=5).json()["overrides"] == []
    assert live.errors == []


def test_a_stopped_driver_turns_its_device_stale_on_the_page(live, site, tmp_path):
    page = live.page
    row = "#devices tr[data-device='BESS1']"
    page.wait_for_selector(row + "[data-stale='0']", timeout=10000)
    stale_after_s = site.cfg["realtime"]["stale_after_s"]
    site.stop_driver("BESS1")
    page.wait_for_selector(row + "[data-stale='1']",
                           timeout=1000 * (stale_after_s + 2.0) / SPEED)
    page.screenshot(path=str(tmp_path / "stale.png"), full_page=True)
    pmu = "#devices tr[data-device='PMU-B01']"
    assert page.get_attribute(pmu, "data-stale") == "0"  # the others stay fresh
    assert live.errors == []


def test_the_stream_reconnects_after_the_server_restarts(live, site):
    page = live.page
    page.wait_for_function("document.getElementById('conn').textContent === 'live'",
                           timeout=10000)
    site.restart_daemon()
    ts = httpx.get(site.url + "/api/v1/state", timeout=5).json()["ts"]
    # Only the new server can send a state this recent: the page has reconnected by itself.
    page.wait_for_function(
        f"(() => {{ const s = window.live.state; return s && Date.parse(s.ts) >= "
        f"Date.parse('{ts}'); }})()", timeout=20000)
    page.wait_for_function("document.getElementById('conn').textContent === 'live'",
                           timeout=20000)
    # The one expected console line of a restart is the refused reconnect, if any.
    left = [e for e in live.errors if "ERR_CONNECTION_REFUSED" not in e]
    # The processes this test started (the new daemon) end with it (the leak check).
    rc, out = site.close()
    site.daemon = site.sim = None
    assert rc == 0, out[-2000:]
    assert left == []


def test_history_page_plan_points_on_normal_and_dst_days(browser, tmp_path):
    db = tmp_path / "run.db"
    day, spring, autumn = dt.date(2026, 6, 16), dt.date(2026, 3, 29), dt.date(2026, 10, 25)
    fill_store(db, day, 1800, extra_plans=(spring, autumn))
    proc, url = serve_store(db, tmp_path)
    try:
        assert "serving" in proc.stdout.readline()
        tab = Page(browser, f"{url}/history?day={day}")
        try:
            page = tab.page
            for when, slots in ((day, 288), (spring, 276), (autumn, 300)):
                page.goto(f"{url}/history?day={when}")
                page.wait_for_function(
                    f"document.getElementById('chart-plan').dataset.planPoints === '{slots}'",
                    timeout=10000)
                assert page.get_attribute("#chart-plan path.plan", "data-points") == str(slots)
            page.goto(f"{url}/history?day={day}")
            page.wait_for_selector("#sessions tr", timeout=10000)
            assert "S1" in _text(page, "#sessions")
            href = page.get_attribute("#csv-sessions", "href")
            csv = httpx.get(f"{url}{href}", timeout=10).text
            assert csv.splitlines()[0].startswith("station,plug,session_id")
            page.screenshot(path=str(tmp_path / "history.png"), full_page=True)
            page.goto(f"{url}/")
            page.wait_for_selector("#devices tr", timeout=10000)
            page.screenshot(path=str(tmp_path / "live-store.png"), full_page=True)
            assert tab.errors == []
        finally:
            tab.close()
    finally:
        stop(proc)
