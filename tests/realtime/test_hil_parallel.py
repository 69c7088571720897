"""Lock-step cases in parallel worker processes give the traces of a sequential run.

The three cases of a 10-min window of validation day 2016-06-16 (09:00 local, an EV
plugged in) run one after another in this process, then at once in two worker processes
(three cases on two workers: one waits for a free worker). Lock-step makes each case's
plant trace independent of how fast the machine runs it, so every number of the report
but the wall-clock ones (solve times, wall time) and the whole plant trace must be equal.
"""

from __future__ import annotations

import datetime as dt

import pytest

from evdispatch.controller.config import load_config
from evdispatch.messages import PlanMessage
from evdispatch.paths import CONFIG_DIR

DAY = dt.date(2016, 6, 16)
T0 = dt.datetime(2016, 6, 16, 9, 0, tzinfo=dt.timezone(dt.timedelta(hours=2)))
MINUTES = 10
CASES = ("no_control", "bess", "bess_evcs")
WALL_KEYS = ("solve_ms_p50", "solve_ms_p99", "wall_s")

pytestmark = pytest.mark.slow


def test_parallel_cases_equal_sequential(tmp_path, data_dir):
    from evdispatch.controller.hil.lockstep import run_cases
    from evdispatch.controller.hil.metrics import case_report
    from evdispatch.controller.hil.realization import prepare

    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    real = prepare(cfg, DAY, tmp_path, data_dir, lambda *_: None, refit=False)
    t0 = T0.astimezone(dt.UTC)
    t1 = t0 + dt.timedelta(minutes=MINUTES)
    # A reference away from the uncontrolled power, so the MPC has work in every slot.
    plan = PlanMessage(site=cfg.site.id, day=DAY, t0=t0, dt_s=300.0,
                       p_dp_kw=[20.0, -10.0, 20.0, -10.0])
    runs = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        out.mkdir()
        runs[workers] = run_cases(cfg, CASES, plan, real, t0, t1, out, workers=workers,
                                  progress=lambda *_: None)
    seq, par = runs[1], runs[2]
    assert list(par) == list(CASES)
    for case in CASES:
        a, b = seq[case], par[case]
        assert len(a.t) == MINUTES * 12 + 1, case
        assert a.t == b.t and a.p_gcp_kw == b.p_gcp_kw, case
        assert a.v_min_pu == b.v_min_pu and a.loading_pct == b.loading_pct, case
        assert a.soc == b.soc and a.evs == b.evs, case
        ra, rb = case_report(a, plan), case_report(b, plan)
        for k in WALL_KEYS:
            ra.pop(k), rb.pop(k)
        assert ra == rb, case
    assert seq["bess_evcs"].cycles == MINUTES * 2 and seq["bess_evcs"].fallbacks == 0
    # The controlled cases moved the batteries (else equality would be trivial).
    assert seq["bess"].soc != seq["no_control"].soc


def test_a_barrier_waits_longer_on_a_machine_loaded_beyond_its_cores(monkeypatch):
    """A barrier's budget is wall time at the CPU share the host gives: at a load of four
    times the cores a 0.2-s barrier lasts at least 0.8 s; a condition that holds returns at
    once with True."""
    import asyncio
    import os
    import time

    from evdispatch.controller.hil import lockstep

    monkeypatch.setattr(os, "getloadavg", lambda: (4.0 * (os.cpu_count() or 1), 0.0, 0.0))
    assert lockstep._cpu_share() == pytest.approx(0.25)
    t = time.monotonic()
    assert asyncio.run(lockstep._until(lambda: False, 0.2)) is False
    assert time.monotonic() - t >= 0.8
    assert asyncio.run(lockstep._until(lambda: True, 0.2)) is True
    monkeypatch.setattr(os, "getloadavg", lambda: (0.1, 0.0, 0.0))
    assert lockstep._cpu_share() == 1.0


def test_a_port_taken_before_the_twin_binds_it_gives_new_ports(monkeypatch, data_dir,
                                                               tmp_path):
    """Another run on the host may take a port between its choice and its bind: the case
    sets its simulators up again on fresh ports instead of failing the run."""
    import asyncio
    import socket

    from evdispatch.controller.hil import lockstep
    from evdispatch.controller.hil.realization import prepare

    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    real = prepare(cfg, DAY, tmp_path, data_dir, lambda *_: None, refit=False)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        free = lockstep._free_port
        calls = iter(range(10**6))
        # the first set-up's first port is the taken one, every other one free
        monkeypatch.setattr(lockstep, "_free_port",
                            lambda: port if next(calls) == 0 else free())
        t0 = T0.astimezone(dt.UTC)
        trace = asyncio.run(lockstep.run_case(cfg, "no_control", None, real, t0,
                                              t0 + dt.timedelta(minutes=1), tmp_path / "x.db"))
    assert len(trace.t) == 13  # the start and 12 steps of 5 s
