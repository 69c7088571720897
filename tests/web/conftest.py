"""Fixtures of the web tests: a real daemon (``evdispatch run``) against ``evdispatch sim``
with its page on an ephemeral loopback port, a store file with a day of data served by
``evdispatch web``, and helpers to read the API (``httpx`` over real sockets)."""

from __future__ import annotations

import datetime as dt
import math
import os
import subprocess
import time
import uuid
from pathlib import Path
from zoneinfo import ZoneInfo

import httpx
import pytest
import yaml

from evdispatch.clock import CLOCK_ENV, SimClock
from evdispatch.controller.store import Store
from evdispatch.messages import (
    BessMeasurement,
    EvcsMeasurement,
    Phasor,
    PlanMessage,
    PlugState,
    PmuMeasurement,
)
from tests.support.net import free_port as _free_port
from tests.support.procs import start, stop  # noqa: F401 - stop: used by the tests of this folder
from tests.support.sites import site_dict

TZ = ZoneInfo("Europe/Zurich")
TOKEN = "op-token-0123456789abcdef"


def serve_store(db, folder) -> tuple[subprocess.Popen, str]:
    """``evdispatch web --db`` on a free port, for the small site with a virtual-CAN
    station (its file written into ``folder``); the process and its URL."""
    cfg = folder / "site.yaml"
    d = site_dict()
    d["devices"].append({"id": "EVCS1", "driver": "evcs_can", "interface": "virtual",
                         "channel": "t-evcs1"})
    cfg.write_text(yaml.safe_dump(d))
    port = _free_port()
    proc = start(["web", "--db", str(db), "--config", str(cfg), "--listen",
                  f"127.0.0.1:{port}"])
    return proc, f"http://127.0.0.1:{port}"


def wait_for(pred, timeout_s: float = 30.0, what: str = "condition"):
    """Poll ``pred`` until it returns a truthy value (no wall-clock assert on the result)."""
    deadline = time.monotonic() + timeout_s
    last_exc = None
    while time.monotonic() < deadline:
        try:
            v = pred()
            if v:
                return v
        except (httpx.HTTPError, KeyError, IndexError, TypeError) as exc:
            last_exc = exc
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}" + (f" ({last_exc})" if last_exc
                                                            else ""))


def plan_of(day: dt.date, p_kw=5.0, site="t") -> PlanMessage:
    t0 = dt.datetime(day.year, day.month, day.day, tzinfo=TZ).astimezone(dt.UTC)
    t1 = (dt.datetime(day.year, day.month, day.day, tzinfo=TZ) + dt.timedelta(days=1))
    n = int(round((t1.astimezone(dt.UTC) - t0).total_seconds() / 300))
    p = [p_kw + math.sin(k / 12) for k in range(n)]
    return PlanMessage(site=site, day=day, t0=t0, dt_s=300, p_dp_kw=p,
                       p_bess_kw={"BESS1": [0.0] * n}, p_lo_kw=[x - 3.0 for x in p],
                       p_hi_kw=[x + 4.0 for x in p])


class Site:
    """A running daemon and simulator of the small test site, with its page."""

    def __init__(self, root: Path, speed: float | None = None, attach: bool = False):
        self.root = root
        self.attach = attach
        self.env = dict(os.environ)
        if speed is not None:  # one simulated clock for the simulators, drivers and daemon
            start_t = dt.datetime.now(dt.UTC).replace(microsecond=0)
            clock = SimClock(speed=speed, start=start_t, epoch=time.time())
            self.env[CLOCK_ENV] = clock.spec()
            self.clock = clock
        else:
            self.clock = None
        self.drivers: dict[str, subprocess.Popen] = {}
        self.port = _free_port()
        d = site_dict(bess_port=_free_port(), pmu_port=_free_port(), bus_port=_free_port(),
                      period_s=1.0)
        d["bus"]["prefix"] = f"w{uuid.uuid4().hex[:8]}"
        self.tokens = root / "tokens"
        self.tokens.write_text(f"# name:token\noperator:{TOKEN}\n")
        os.chmod(self.tokens, 0o600)
        d["web"] = {"listen": f"127.0.0.1:{self.port}", "token_file": str(self.tokens)}
        self.cfg = d
        self.cfg_path = root / "site.yaml"
        self.cfg_path.write_text(yaml.safe_dump(d))
        self.db = root / "store.db"
        self.url = f"http://127.0.0.1:{self.port}"
        self.sim = self.daemon = None

    def today(self) -> dt.date:
        now = self.clock.now() if self.clock is not None else dt.datetime.now(dt.UTC)
        return now.astimezone(TZ).date()

    def start_sim(self) -> None:
        self.sim = start(["sim", "--config", str(self.cfg_path), "--no-data"], env=self.env)
        line = self.sim.stdout.readline()
        assert "ready" in line, line

    def start_daemon(self) -> None:
        with Store(self.db, retention_days=1e6) as st:
            st.put_plan(plan_of(self.today()))
            assert st.flush()
        log = self.root / "daemon.log"
        log.write_text("")
        self.daemon = start(["run", "--config", str(self.cfg_path), "--db", str(self.db),
                             "--no-planner", "--no-mpc"] + (["--attach"] if self.attach else []),
                            env=self.env, log=log)
        wait_for(lambda: httpx.get(self.url + "/healthz", timeout=2).status_code == 200,
                 60.0, "the daemon's first cycle")
        if self.attach:
            for dev in ("BESS1", "PMU-B01"):
                if dev not in self.drivers or self.drivers[dev].poll() is not None:
                    self.start_driver(dev)

    def start_driver(self, dev: str) -> None:
        """``evdispatch driver DEV`` as its own process (``attach`` sites)."""
        self.drivers[dev] = start(["driver", dev, "--config", str(self.cfg_path)],
                                  env=self.env, log=self.root / f"driver-{dev}.log")

    def stop_driver(self, dev: str) -> None:
        stop(self.drivers.pop(dev))

    def restart_daemon(self) -> None:
        """SIGTERM the daemon and start it again on the same port and store."""
        rc, out = stop(self.daemon)
        assert rc == 0, out[-2000:]
        self.daemon = None
        self.start_daemon()

    def close(self) -> tuple[int | None, str]:
        rc, out = (None, "")
        for dev in list(self.drivers):
            self.stop_driver(dev)
        if self.daemon is not None:
            rc, out = stop(self.daemon)
        if self.sim is not None:
            stop(self.sim)
        return rc, out


@pytest.fixture(scope="module")
def live_site(tmp_path_factory):
    """The daemon with its page, against the simulators (real time, 1-s cycles)."""
    site = Site(tmp_path_factory.mktemp("web-live"))
    try:
        site.start_sim()
        site.start_daemon()
        yield site
    finally:
        site.close()


# --------------------------------------------------------------------------- a store file


def fill_store(db: Path, day: dt.date, seconds: int, t_start: dt.datetime | None = None,
               extra_plans=()) -> None:
    """``seconds`` of 1-s PMU, BESS and EVCS rows from the local midnight of ``day``, the
    plan of ``day`` (and of ``extra_plans``), one EV session and a few events."""
    plan = plan_of(day, 10.0)
    t0 = t_start or plan.t0
    rows = []
    with Store(db, retention_days=1e6) as st:
        st.put_plan(plan)
        for d in extra_plans:
            st.put_plan(plan_of(d, 10.0))
        for i in range(seconds):
            t = t0 + dt.timedelta(seconds=i)
            p_kw = 10.0 + 5.0 * math.sin(i / 1200.0)
            i_a = p_kw * 1000.0 / 3.0 / 11547.0
            rows.append(PmuMeasurement(
                device="PMU-B01", valid=True, bus="B01", ts=t, measured_at=t, f_hz=50.0,
                v_pu=1.0, phasors=[Phasor(name="VA", mag=11547.0, angle_rad=0.0),
                                   Phasor(name="IA", mag=i_a, angle_rad=0.0)]))
            rows.append(BessMeasurement(device="BESS1", valid=True, ts=t, p_kw=2.0,
                                        soc=0.5 + i * 1e-6, p_charge_max_kw=50.0,
                                        p_discharge_max_kw=50.0))
            on = 100 <= i < 1900
            rows.append(EvcsMeasurement(device="EVCS1", valid=True, ts=t, plugs=[
                PlugState(plug="P1", status="charging" if on else "available",
                          session_id="S1" if on else None, p_kw=7.0 if on else 0.0,
                          soc=0.3 + (i - 100) * 1e-4 if on else None, soc_target=0.8 if on
                          else None, e_delivered_kwh=(i - 100) * 7.0 / 3600 if on else None),
                PlugState(plug="P2", status="available", p_kw=0.0)]))
        for m in rows:
            st.put_measurement(m)
        for k in range(5):
            st.put_event(t0 + dt.timedelta(seconds=60 * k), "excluded" if k % 2 else "plan",
                         "BESS1" if k % 2 else "planner", f"event {k}")
        assert st.flush(60.0)
