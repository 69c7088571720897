"""Web benchmark: what the page costs the cycle, and how fast the history answers.

1. **Cycle with the web server off and on**, in the same run: the daemon (in this process,
   the fallback controller so that the cycle is loop time only) against ``evdispatch sim`` of
   a small site, its store holding a day of 1-s rows; ``--cycles`` cycles of ``--period-s``
   with ``web: null``, then as many with the page served and, in another process, 20 stream
   clients and one client asking ``timeseries`` of the whole day back to back. Per cycle:
   its time from the start of ``run_once`` to the end of the after-cycle hook, and how late
   it started after its period boundary (the event loop's delay). Target: p99 added < 5 ms.
2. **timeseries of a day of 1-s data** (86 400 rows of the GCP PMU): the server's SQL
   downsampling (``History.timeseries``), end to end over HTTP, against the peer of reading
   the same rows into Python and averaging there. Target: < 100 ms.
3. **First render of the live page** with that day in the store, in headless Chromium: from
   navigation until the state is shown and the GCP chart holds the day (target < 1 s).

Run: ``python -m benchmarks.web [--cycles 120] [--period-s 0.5] [--markdown FILE]``.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from benchmarks._latency import free_port
from evdispatch import drivers
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.controller.store import Store
from evdispatch.messages import BessMeasurement, Phasor, PlanMessage, PmuMeasurement
from evdispatch.paths import CONFIG_DIR

TARGET_ADDED_P99_MS = 5.0
TARGET_TIMESERIES_MS = 100.0
TARGET_RENDER_S = 1.0
CHROMIUM = "/usr/bin/chromium"


def site(root: Path, period_s: float) -> Path:
    """A two-bus site (GCP PMU, one BESS) on free ports."""
    d = {
        "site": {"id": "bench", "timezone": "Europe/Zurich", "latitude": 46.5,
                 "longitude": 6.6},
        "grid": {"limits": {"gcp_s_max_kva": 400},
                 "buses": [{"id": "B01", "kv": 20.0, "slack": True}, {"id": "B02", "kv": 0.4}],
                 "transformers": [{"id": "T1", "hv": "B01", "lv": "B02", "s_kva": 400,
                                   "vk_pct": 6.0, "vkr_pct": 1.1}]},
        "resources": {"loads": [{"id": "L1", "bus": "B02", "p_peak_kw": 20}],
                      "bess": [{"id": "BESS1", "bus": "B02", "e_kwh": 100, "s_kva": 50,
                                "soc_min": 0.1, "soc_max": 0.9, "soc_init": 0.5}]},
        "devices": [
            {"id": "BESS1", "driver": "bess_modbus", "host": "127.0.0.1", "port": free_port(),
             "registers": str(CONFIG_DIR / "registers" / "bess.yaml"), "poll_s": 0.2},
            {"id": "PMU-B01", "driver": "pmu_c37118", "host": "127.0.0.1", "port": free_port(),
             "idcode": 1, "bus": "B01"}],
        "bus": {"prefix": f"bench{os.getpid()}",
                "zenoh": {"mode": "peer", "listen": [f"tcp/127.0.0.1:{free_port()}"]}},
        "realtime": {"period_s": period_s, "stale_after_s": 5.0},
        "web": None,
    }
    path = root / "site.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def fill_day(db: Path, end: dt.datetime, tz) -> None:
    """A day of 1-s GCP and BESS rows ending at ``end`` and the plans of its local days."""
    t0 = end - dt.timedelta(days=1)
    with Store(db, retention_days=1e6) as st:
        for day in {t0.astimezone(tz).date(), end.astimezone(tz).date()}:
            start = dt.datetime(day.year, day.month, day.day, tzinfo=tz).astimezone(dt.UTC)
            n = int(round(((dt.datetime(day.year, day.month, day.day, tzinfo=tz)
                            + dt.timedelta(days=1)).astimezone(dt.UTC) - start)
                          .total_seconds() / 300))
            st.put_plan(PlanMessage(site="bench", day=day, t0=start, dt_s=300,
                                    p_dp_kw=[10 + 3 * math.sin(k / 20) for k in range(n)]))
        for i in range(86400):
            t = t0 + dt.timedelta(seconds=i)
            p_kw = 10.0 + 5.0 * math.sin(i / 3000.0)
            st.put_measurement(PmuMeasurement(
                device="PMU-B01", valid=True, bus="B01", ts=t, measured_at=t, f_hz=50.0,
                v_pu=1.0, phasors=[Phasor(name="VA", mag=11547.0, angle_rad=0.0),
                                   Phasor(name="IA", mag=p_kw * 1e3 / 3 / 11547.0,
                                          angle_rad=-0.05)]))
            st.put_measurement(BessMeasurement(device="BESS1", valid=True, ts=t, p_kw=1.0,
                                               soc=0.5, p_charge_max_kw=50,
                                               p_discharge_max_kw=50))
        assert st.flush(120.0)


CLIENTS = r"""
import asyncio, sys, httpx
url, n = sys.argv[1], int(sys.argv[2])
counts = {"events": 0, "timeseries": 0}
async def stream(c):
    while True:
        try:
            async with c.stream("GET", url + "/api/v1/stream") as r:
                async for line in r.aiter_lines():
                    if line.startswith("data: "):
                        counts["events"] += 1
        except httpx.HTTPError:
            await asyncio.sleep(0.2)
async def hammer(c):
    while True:
        try:
            r = await c.get(url + "/api/v1/timeseries?series=gcp_p_kw")
            counts["timeseries"] += r.status_code == 200
        except httpx.HTTPError:
            await asyncio.sleep(0.2)
async def main():
    limits = httpx.Limits(max_connections=n + 5)
    async with httpx.AsyncClient(timeout=None, limits=limits) as c:
        tasks = [asyncio.create_task(stream(c)) for _ in range(n)]
        tasks.append(asyncio.create_task(hammer(c)))
        try:
            await asyncio.sleep(float(sys.argv[3]))
        finally:
            print(counts, flush=True)
            for t in tasks:
                t.cancel()
try:
    asyncio.run(main())
except KeyboardInterrupt:
    pass
"""


async def run_daemon(cfg, db: Path, cycles: int, web_port: int | None, clients: int):
    """Cycle times and start delays [ms] of ``cycles`` cycles (with the page when a port is
    given, and ``clients`` stream clients plus one timeseries client in another process)."""
    from evdispatch.controller.config import Web
    from evdispatch.controller.daemon import Daemon

    cfg = cfg.model_copy(update={"web": None if web_port is None
                                 else Web(listen=f"127.0.0.1:{web_port}")})
    period = cfg.realtime.period_s
    times, delays = [], []
    started: dict = {}
    proc = None

    async def on_cycle(res):
        if "t" in started:
            times.append(1e3 * (time.perf_counter() - started.pop("t")))
        if len(times) >= cycles:
            daemon.stop_event.set()

    daemon = Daemon(cfg, SimClock(), db, compute_plans=False, controller_factory=None,
                    on_cycle=on_cycle, driver_factory=drivers.create)
    task = asyncio.create_task(daemon.run())
    while daemon.cycle is None:
        await asyncio.sleep(0.01)
    orig = daemon.cycle.run_once

    async def timed():
        started["t"] = time.perf_counter()
        delays.append(1e3 * (time.time() % period))
        return await orig()

    if web_port is not None:
        while daemon.web is None:
            await asyncio.sleep(0.01)
        proc = subprocess.Popen([sys.executable, "-c", CLIENTS, daemon.web.server.url,
                                 str(clients), str(cycles * period + 30)],
                                stdout=subprocess.PIPE, text=True)
        await asyncio.sleep(3.0)  # every client connected before the measured cycles
    times.clear()
    daemon.cycle.run_once = timed
    await task
    counts = None
    if proc is not None:
        proc.send_signal(signal.SIGINT)  # the clients print what they received
        try:
            out, _ = proc.communicate(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate(10)
        counts = (out or "").strip().splitlines()[-1:] or [""]
        counts = counts[0].replace("'", "").replace("{", "").replace("}", "")
    return times, delays, counts


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(math.ceil(q * len(xs))) - 1)]


def cycle_rows(root: Path, cycles: int, period_s: float, clients: int) -> tuple[list, list]:
    cfg_path = site(root, period_s)
    base = load_config(cfg_path)
    db = root / "daemon.db"
    fill_day(db, dt.datetime.now(dt.UTC), base.tz)
    sim = subprocess.Popen([sys.executable, "-m", "evdispatch", "sim", "--config",
                            str(cfg_path), "--no-data"], stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    try:
        assert "ready" in sim.stdout.readline()
        off = asyncio.run(run_daemon(base, db, cycles, None, clients))
        on = asyncio.run(run_daemon(base, db, cycles, free_port(), clients))
    finally:
        sim.terminate()
        sim.wait(20)
    rows = []
    for name, (times, delays, counts) in (("web off (peer)", off),
                                          (f"web on, {clients} streams + timeseries", on)):
        rows.append([name, len(times), f"{statistics.median(times):.2f}",
                     f"{pct(times, 0.99):.2f}", f"{pct(delays, 0.99):.2f}", counts or ""])
    added = pct(on[0], 0.99) - pct(off[0], 0.99)
    added_delay = pct(on[1], 0.99) - pct(off[1], 0.99)
    notes = [f"cycle p99 added by the page: {added:+.2f} ms (target < {TARGET_ADDED_P99_MS} ms);"
             f" start-delay p99 added: {added_delay:+.2f} ms",
             f"{cycles} cycles of {period_s} s each, fallback controller, small site "
             "(PMU + BESS) against `evdispatch sim`, the store holding a day of 1-s rows"]
    return rows, notes


def naive_timeseries(db: Path, t0: float, t1: float, step_s: float) -> int:
    """The peer: every row into Python, the GCP power and the bin means computed there."""
    st = Store(db, retention_days=1e6)
    try:
        rows = st.rows("measurements", "device = ? AND t >= ? AND t < ?", ("PMU-B01", t0, t1))
        bins: dict[int, list[float]] = {}
        for t, _, _, text in rows:
            m = json.loads(text)
            v, i = m["phasors"][0], m["phasors"][1]
            p = 3 * v["mag"] * i["mag"] * math.cos(v["angle_rad"] - i["angle_rad"]) / 1e3
            bins.setdefault(int(t // step_s), []).append(p)
        return len({k: sum(x) / len(x) for k, x in bins.items()})
    finally:
        st.close()


def timeseries_rows(db: Path, cfg_path: Path, repeat: int = 7) -> tuple[list, str]:
    import httpx

    from evdispatch.controller.web.history import History

    st = Store(db, retention_days=1e6)
    cfg = load_config(cfg_path)
    h = History(st, cfg)
    span = st.time_range()
    t1 = dt.datetime.fromtimestamp(span[1], dt.UTC)
    t0 = t1 - dt.timedelta(days=1)
    series = h.parse_series("gcp_p_kw")
    server, naive, http = [], [], []
    for _ in range(repeat):
        a = time.perf_counter()
        doc = h.timeseries(series, t0, t1, None)
        server.append(1e3 * (time.perf_counter() - a))
        a = time.perf_counter()
        naive_timeseries(db, t0.timestamp(), t1.timestamp(), doc["step_s"])
        naive.append(1e3 * (time.perf_counter() - a))
    st.close()
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "evdispatch", "web", "--db", str(db),
                             "--config", str(cfg_path), "--listen", f"127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        assert "serving" in proc.stdout.readline()
        q = (f"{url}/api/v1/timeseries?series=gcp_p_kw&from={t0.isoformat()}"
             f"&to={t1.isoformat()}").replace("+", "%2B")
        with httpx.Client(timeout=30) as c:
            c.get(q)
            for _ in range(repeat):
                a = time.perf_counter()
                r = c.get(q)
                http.append(1e3 * (time.perf_counter() - a))
                assert r.status_code == 200, r.text
        n_points = len(r.json()["series"][0]["t_s"])
        render = first_render(url)
    finally:
        proc.terminate()
        proc.wait(20)
    med = statistics.median
    rows = [["server: SQL downsampling (`History.timeseries`)", f"{med(server):.1f}",
             f"{max(server):.1f}"],
            ["HTTP end to end (`evdispatch web`)", f"{med(http):.1f}", f"{max(http):.1f}"],
            ["peer: rows into Python, means there", f"{med(naive):.1f}", f"{max(naive):.1f}"]]
    note = (f"a day of 1-s GCP rows (86 400) to {n_points} points; peer / server "
            f"{med(naive) / med(server):.1f}x; target < {TARGET_TIMESERIES_MS:g} ms")
    return rows, note, render


def first_render(url: str) -> str:
    """Seconds from navigation to the day's GCP chart on the live page (median of 3)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return "n/a (no playwright)"
    if not os.path.exists(CHROMIUM):
        return "n/a (no chromium)"
    args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run"]
    out = []
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=args)
        try:
            for _ in range(3):
                ctx = b.new_context()
                page = ctx.new_page()
                a = time.perf_counter()
                page.goto(url + "/")
                page.wait_for_function("(() => window.live && window.live.historyLoaded && "
                                       "document.querySelector('#chart-gcp path.gcp') && "
                                       "document.getElementById('gcp-p-kw').dataset.ts)()",
                                       timeout=30000)
                out.append(time.perf_counter() - a)
                ctx.close()
        finally:
            b.close()
    return f"{statistics.median(out):.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=120)
    ap.add_argument("--period-s", type=float, default=0.5)
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--markdown", default=None, metavar="FILE")
    args = ap.parse_args(argv)
    root = Path(tempfile.mkdtemp(prefix="bench-web-"))
    try:
        rows, notes = cycle_rows(root, args.cycles, args.period_s, args.clients)
        header = ["run", "cycles", "cycle median [ms]", "cycle p99 [ms]",
                  "start delay p99 [ms]", "client counts"]
        print(" | ".join(header))
        for r in rows:
            print(" | ".join(str(c) for c in r))
        for n in notes:
            print("-", n)
        ts_rows, ts_note, render = timeseries_rows(root / "daemon.db", root / "site.yaml")
        ts_header = ["timeseries of a day of 1-s data", "median [ms]", "max [ms]"]
        print(" | ".join(ts_header))
        for r in ts_rows:
            print(" | ".join(str(c) for c in r))
        print("-", ts_note)
        print(f"- first render of the live page with the day in the store: {render} s "
              f"(target < {TARGET_RENDER_S:g} s)")
        if args.markdown:
            from benchmarks._markdown import write_table

            cmd = "python -m benchmarks.web"
            write_table(args.markdown, "Web: the cycle with the page off and on", cmd, header,
                        rows, notes)
            write_table(args.markdown, "Web: timeseries and first render", cmd, ts_header,
                        ts_rows, [ts_note, f"first render of the live page (a day in the "
                                  f"store, headless chromium, median of 3): {render} s "
                                  f"(target < {TARGET_RENDER_S:g} s)"], append=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
