"""A cycle that raises never ends the daemon: logged, recorded, replaced by the fallback;
the watchdog stops only after ``realtime.max_failed_cycles`` failures in a row. The daemon
runs in-process against the simulated devices (Modbus TCP, C37.118) on an accelerated
clock, over a real zenoh bus."""

from __future__ import annotations

import asyncio
import datetime as dt
import socket
import sqlite3

from evdispatch import drivers
from evdispatch.clock import SimClock
from evdispatch.controller.config import parse_config
from evdispatch.controller.daemon import Daemon
from evdispatch.controller.realtime.control import Decision, stats
from evdispatch.controller.store import Store
from evdispatch.messages import PlanMessage
from evdispatch.sim_devices.site import SiteTwin
from tests.support.devices import until
from tests.support.sites import site_dict


class FlakyController:
    """A pluggable controller that returns malformed decisions (no statistics) for its
    first ``n_bad`` solves: the cycle raises after the solve, outside the solver's guard."""

    name = "flaky"

    def __init__(self, n_bad: int):
        self.n_bad = n_bad
        self.calls = 0

    def solve(self, inputs) -> Decision:
        self.calls += 1
        if self.calls <= self.n_bad:
            return Decision(stats=None)  # type: ignore[arg-type]
        return Decision({"BESS1": (5.0, 0.0)}, status="ok", stats=stats(self.name))


def _drain(sock: socket.socket) -> list[str]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


def test_raising_cycles_take_the_fallback_and_stop_the_watchdog_only_in_a_row(
        tmp_path, free_port, arun):
    d = site_dict(bess_port=free_port(), pmu_port=free_port(), bus_port=free_port(),
                  period_s=10.0, max_failed_cycles=2)
    d["bus"]["prefix"] = "tflaky"
    d["realtime"]["solve_in"] = "thread"  # the test counts the calls of its own controller
    cfg = parse_config(d)
    start = dt.datetime(2016, 6, 16, 10, 0, 1, tzinfo=dt.UTC)
    clock = SimClock(speed=10.0, start=start)
    day = start.astimezone(cfg.tz).date()
    t0 = dt.datetime(day.year, day.month, day.day, tzinfo=cfg.tz).astimezone(dt.UTC)
    db = tmp_path / "store.db"
    with Store(db) as st:
        st.put_plan(PlanMessage(site="t", day=day, t0=t0, dt_s=300, p_dp_kw=[5.0] * 288))
        assert st.flush()
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.setblocking(False)
    flaky = FlakyController(n_bad=3)
    results = []

    async def on_cycle(res):
        results.append(res)

    daemon = Daemon(cfg, clock, db, compute_plans=False,
                    controller_factory=lambda c: flaky, on_cycle=on_cycle,
                    notify_socket=str(tmp_path / "notify"), driver_factory=drivers.create)

    async def main():
        twin = SiteTwin(cfg, clock)
        await twin.start()
        task = asyncio.create_task(daemon._main())
        try:
            await until(lambda: flaky.calls >= 5 or task.done(), 120, "five solves")
            assert not task.done(), task.exception() if task.done() else ""
        finally:
            daemon.stop_event.set()
            await asyncio.wait_for(task, 15)
            await twin.stop()

    try:
        arun(main(), timeout=150)
        messages = _drain(notify)
    finally:
        notify.close()
    failed = [r for r in results if (r.fallback_reason or "").startswith("cycle failed")]
    assert len(failed) == 3
    assert all("AttributeError" in r.fallback_reason for r in failed)
    assert all(r.controller == "fallback" for r in failed)
    # the fallback of a failed cycle still drives the BESS (a set-point went out)
    assert all(any(sp.device == "BESS1" for sp in r.setpoints) for r in failed)
    ok = [r for r in results if r.fallback_reason is None]
    assert ok and ok[-1].decision.bess_kw == {"BESS1": (5.0, 0.0)}
    # WATCHDOG=1 before each STATUS= while fewer than 2 cycles failed in a row
    kicked = [m for m, prev in zip(messages[1:], messages, strict=False)
              if m.startswith("STATUS=") and prev == "WATCHDOG=1"]
    unkicked = [m for m, prev in zip(messages[1:], messages, strict=False)
                if m.startswith("STATUS=") and prev != "WATCHDOG=1"]
    assert any(m.startswith("STATUS=1 cycle(s) failed") for m in kicked)
    assert [m.split(";")[0] for m in unkicked if "failed" in m] == [
        "STATUS=2 cycle(s) failed in a row", "STATUS=3 cycle(s) failed in a row"]
    assert any(m.startswith("STATUS=cycle") for m in kicked)  # kicked again after recovery
    con = sqlite3.connect(db)
    try:
        errors = con.execute("SELECT reason FROM events WHERE kind = 'error'").fetchall()
    finally:
        con.close()
    assert len(errors) == 3 and all("AttributeError" in e[0] for e in errors)
