"""``evdispatch run`` as a process against ``evdispatch sim``: sd_notify on a test socket,
SIGHUP (valid and invalid), SIGTERM (safe set-points), SIGKILL then restart."""

from __future__ import annotations

import datetime as dt
import os
import signal
import socket
import sqlite3
import threading
import time
import uuid
from zoneinfo import ZoneInfo

import pytest
import yaml

from evdispatch.bus import Bus, keys
from evdispatch.controller.daemon import sd_notify
from evdispatch.controller.store import Store
from evdispatch.messages import BessSetpoint, PlanMessage
from tests.support.procs import start as _start
from tests.support.procs import stop
from tests.support.sites import site_dict


class Notify:
    """A datagram socket standing in for systemd's ``$NOTIFY_SOCKET``."""

    def __init__(self, path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[str] = []

    def wait(self, pred, timeout_s=60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                msg = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            self.messages.append(msg)
            if pred(msg):
                return msg
        raise AssertionError(f"no matching notify message; got {self.messages[-5:]}")

    def close(self):
        self.sock.close()


def _stop(proc, sig=signal.SIGTERM):
    return stop(proc, sig)[1]


@pytest.fixture
def site_files(tmp_path, free_port):
    """A config file, a running ``evdispatch sim`` for it, a notify socket, a db path."""
    d = site_dict(bess_port=free_port(), pmu_port=free_port(), bus_port=free_port(),
                  period_s=1.0)
    d["bus"]["prefix"] = f"t{uuid.uuid4().hex[:8]}"
    cfg_path = tmp_path / "site.yaml"
    cfg_path.write_text(yaml.safe_dump(d))
    sim = _start(["sim", "--config", str(cfg_path), "--no-data"])
    line = sim.stdout.readline()
    assert "ready" in line, line + (sim.stdout.read() if sim.poll() is not None else "")
    notify = Notify(tmp_path / "notify")
    try:
        yield d, cfg_path, notify, tmp_path / "store.db"
    finally:
        notify.close()
        _stop(sim)


def _today(d) -> dt.date:
    return dt.datetime.now(ZoneInfo(d["site"]["timezone"])).date()


def _put_plan(db, day, p_kw=5.0):
    tz = ZoneInfo("Europe/Zurich")
    t0 = dt.datetime(day.year, day.month, day.day, tzinfo=tz).astimezone(dt.UTC)
    with Store(db) as st:
        st.put_plan(PlanMessage(site="t", day=day, t0=t0, dt_s=300, p_dp_kw=[p_kw] * 288))
        assert st.flush()


def _env(notify):
    return {**os.environ, "NOTIFY_SOCKET": notify.path}


def _daemon(cfg_path, db, notify):
    return _start(["run", "--config", str(cfg_path), "--db", str(db), "--no-planner",
                   "--no-mpc"], env=_env(notify))


@pytest.mark.slow
def test_notify_reload_and_sigterm_with_safe_setpoints(site_files):
    d, cfg_path, notify, db = site_files
    _put_plan(db, _today(d))
    proc = _daemon(cfg_path, db, notify)
    port = d["bus"]["zenoh"]["listen"][0]
    got: list = []
    lock = threading.Lock()
    try:
        notify.wait(lambda m: m == "READY=1")
        notify.wait(lambda m: m == "WATCHDOG=1")
        status = notify.wait(lambda m: m.startswith("STATUS=cycle"))
        assert f"plan {_today(d)}" in status

        # An invalid config is refused with its errors and the old one kept.
        good = cfg_path.read_text()
        bad = yaml.safe_load(good)
        bad["realtime"]["period_s"] = -1
        bad["realtime"]["bogus"] = 1
        cfg_path.write_text(yaml.safe_dump(bad))
        proc.send_signal(signal.SIGHUP)
        msg = notify.wait(lambda m: m.startswith("STATUS=reload refused"))
        assert "2 problem(s)" in msg
        notify.wait(lambda m: m == "WATCHDOG=1")  # still cycling
        assert proc.poll() is None
        # A valid one is taken.
        new = yaml.safe_load(good)
        new["realtime"]["fallback_gain"] = 0.5
        cfg_path.write_text(yaml.safe_dump(new))
        proc.send_signal(signal.SIGHUP)
        notify.wait(lambda m: m.startswith("STATUS=configuration reloaded"))

        # SIGTERM: STOPPING=1, the BESS gets its safe set-point (0 kW), exit 0.
        with Bus.open({"prefix": d["bus"]["prefix"],
                       "zenoh": {"mode": "peer", "connect": [port]}}) as bus:
            def on(key, msg):
                with lock:
                    got.append(msg)

            sub = bus.subscribe(keys.cmd(bus.prefix, "BESS1"), on, expected=BessSetpoint)
            deadline = time.monotonic() + 30
            while not got:  # the peer has joined when the cycle's set-points arrive
                assert time.monotonic() < deadline, "no set-point seen on the bus"
                time.sleep(0.05)
            with lock:
                n_before = len(got)
            proc.send_signal(signal.SIGTERM)
            notify.wait(lambda m: m == "STOPPING=1")
            assert proc.wait(10) == 0
            with lock:
                after = got[n_before:]
            sub.close()
        assert after and after[-1].p_kw == 0.0 and after[-1].q_kvar == 0.0
    finally:
        out = _stop(proc)
    events = [r[2:] for r in sqlite3.connect(db).execute("SELECT * FROM events")]
    assert ("config", "daemon") in [e[:2] for e in events], out
    assert any(k == "config" and r.startswith("reload refused") for k, _, r in events)
    assert any(k == "daemon" and r.startswith("stopping: safe set-points sent to BESS1")
               for k, _, r in events)


@pytest.mark.slow
def test_no_plan_then_sigkill_and_restart(site_files):
    d, cfg_path, notify, db = site_files
    proc = _daemon(cfg_path, db, notify)
    try:
        notify.wait(lambda m: m == "READY=1")
        status = notify.wait(lambda m: m.startswith("STATUS=cycle"))
        assert "fallback (no dispatch plan for today" in status
        assert f"no plan for {_today(d)}" in status
        notify.wait(lambda m: m == "WATCHDOG=1")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        _stop(proc)
    assert proc.returncode == -signal.SIGKILL
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    n_events = con.execute("SELECT count(*) FROM events").fetchone()[0]
    con.close()
    assert n_events >= 1  # the "no plan" event was committed before the kill

    _put_plan(db, _today(d))  # e.g. the planner's result arrives meanwhile
    notify.messages.clear()
    proc = _daemon(cfg_path, db, notify)
    try:
        notify.wait(lambda m: m == "READY=1")
        status = notify.wait(lambda m: m.startswith("STATUS=cycle"))
        assert f"plan {_today(d)}" in status and "no plan" not in status
    finally:
        out = _stop(proc)
    assert proc.returncode == 0, out


def test_sd_notify_abstract_and_missing_socket(tmp_path):
    name = f"@evdispatch-test-{uuid.uuid4().hex[:8]}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name[1:])
    s.settimeout(5)
    try:
        assert sd_notify("READY=1\nSTATUS=x", name) is True
        assert s.recv(100) == b"READY=1\nSTATUS=x"
    finally:
        s.close()
    assert sd_notify("READY=1", "") is False
    assert sd_notify("READY=1", str(tmp_path / "absent")) is False


def test_sd_notify_never_blocks_on_a_supervisor_that_does_not_read(tmp_path):
    """A notify socket nobody reads fills up; the daemon's notify then drops the message
    instead of blocking its control loop (as it once did, freezing a daemon whose test
    supervisor stopped reading)."""
    path = str(tmp_path / "notify")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    results: list[bool] = []
    sender = threading.Thread(target=lambda: results.extend(
        sd_notify(f"WATCHDOG=1\nSTATUS=cycle {i}", path) for i in range(5000)), daemon=True)
    try:
        sender.start()
        sender.join(60)  # a functional deadline: a blocking send never returns
        assert not sender.is_alive(), "sd_notify blocked on a full notify socket"
        assert len(results) == 5000
        assert results[0] is True and results.count(False) > 0
        assert s.recv(100) == b"WATCHDOG=1\nSTATUS=cycle 0"  # what fitted was delivered
    finally:
        s.close()
