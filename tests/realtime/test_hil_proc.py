"""``evdispatch hil --speed 60``: the twin, eight drivers and the daemon as separate processes
on one shared clock, over 20 simulated minutes (12:50-13:10 of 2016-06-16, an EV charging at EVCS1),
on the ELL with its stations over CAN and with EVCS2 over OCPP 1.6J.

The reference is a scripted plan (no planner run): 30 kW then 10 kW of import, which the
batteries can follow. The window holds an EV that must charge (26 kWh in 18 min at the DC
station); at the AC station the replayed EVs need little over hours, and an EV whose fair
share is below half its plug's IEC 61851 minimum is left off for later. The checks are physical and of the contract between the processes, not of tracking
quality (that depends on machine load at 60x): the plant's GCP power is the sum of its
injections and losses; each battery's SoC integrates its power and stays in its window; no
EV draws more than its limit in force; every limit reached the charger with the validity the
daemon gave it on the shared clock, never a lapse before its time; every child exited on
SIGTERM and none is left.
"""

from __future__ import annotations

import datetime as dt
import json
import os

import numpy as np
import pytest

from evdispatch.controller.config import load_config
from evdispatch.messages import PlanMessage
from evdispatch.paths import CONFIG_DIR

DAY = dt.date(2016, 6, 16)
T0 = dt.datetime(2016, 6, 16, 12, 50, tzinfo=dt.timezone(dt.timedelta(hours=2)))
MINUTES = 20
SPEED = 60.0


@pytest.fixture(scope="module", params=["ell-sim.yaml", "ell-sim-ocpp.yaml"])
def run(request, tmp_path_factory, data_dir):
    """The window on the ELL with both stations over CAN, and with EVCS2 over OCPP 1.6J."""
    from evdispatch.controller.hil.processes import run_case_procs
    from evdispatch.controller.hil.realization import prepare
    from evdispatch.controller.hil.report import write_outputs

    cfg = load_config(CONFIG_DIR / request.param)
    out = tmp_path_factory.mktemp("hilproc")
    real = prepare(cfg, DAY, out, data_dir, lambda *_: None, refit=False)
    t0 = T0.astimezone(dt.UTC)
    t1 = t0 + dt.timedelta(minutes=MINUTES)
    n = MINUTES // 5
    plan = PlanMessage(site=cfg.site.id, day=DAY, t0=t0, dt_s=300.0,
                       p_dp_kw=[30.0] * (n // 2) + [10.0] * (n - n // 2))
    trace = run_case_procs(cfg, "bess_evcs", plan, real, t0, t1, out / "bess_evcs",
                           speed=SPEED, startup_s=120.0)
    meta = {"site": cfg.site.id, "day": DAY.isoformat(), "timezone": str(cfg.tz),
            "start_local": T0.isoformat(), "hours": MINUTES / 60, "step_s": 5.0,
            "period_s": cfg.realtime.period_s, "speed": SPEED, "ev_replay": real.replayed,
            "ev_sessions": {k: len(v) for k, v in real.sessions.items()}}
    report = write_outputs(out, cfg, plan, {"bess_evcs": trace}, meta)
    return cfg, trace, report["bess_evcs"], out


@pytest.mark.slow
def test_children_stopped_and_gone(run):
    _, trace, _, _ = run
    pids = trace.procs["pids"]
    assert set(pids) == {"twin", "daemon", *(f"driver-{d}" for d in (
        "BESS1", "BESS2", "EVCS1", "EVCS2", "PMU-B01", "PMU-B02", "PMU-B03", "PMU-B04"))}
    assert trace.procs["exit_codes"] == dict.fromkeys(pids, 0)  # clean stops on SIGTERM
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)  # nothing left of its process group (its own children)


@pytest.mark.slow
def test_report_files_and_cycles(run):
    _, trace, rep, out = run
    assert {"report.json", "report.md", "traces.json", "gcp_vs_plan.png"} <= {
        p.name for p in out.iterdir()}
    saved = json.loads((out / "report.json").read_text())
    assert saved["bess_evcs"]["cycles"] == rep["cycles"] and saved["meta"]["speed"] == SPEED
    assert "speed 60x, every part its own process" in (out / "report.md").read_text()
    assert rep["slots"] == MINUTES // 5
    # One cycle per 30 simulated s once the clock runs (the first at t0 + 30 s); a late
    # one on a loaded machine is skipped, not run twice.
    assert 0.5 * MINUTES * 2 <= rep["cycles"] <= MINUTES * 2
    assert len(trace.t) == MINUTES * 12 + 1  # every 5-s step of the plant, none skipped


@pytest.mark.slow
def test_plant_power_balance_and_soc_integration(run):
    cfg, trace, rep, _ = run
    parts = trace.extra["p_parts_kw"]
    p_sum = np.array([sum(p.values()) for p in parts])
    losses = np.asarray(trace.extra["losses_kw"])
    assert np.allclose(trace.p_gcp_kw, p_sum + losses, atol=1e-3)  # GCP = injections + losses
    assert (losses >= 0).all()
    for b in cfg.resources.bess:
        soc = np.asarray(trace.soc[b.id])
        p = np.array([q[b.id] for q in parts])
        eta = 0.95  # BessSim's one-way efficiency
        de_kwh = np.where(p[1:] > 0, eta * p[1:], p[1:] / eta) * 5.0 / 3600.0
        assert np.allclose(np.diff(soc) * b.e_kwh, de_kwh, atol=1e-6)
        assert soc.min() >= b.soc_min - 1e-9 and soc.max() <= b.soc_max + 1e-9
        assert np.abs(p).max() <= b.s_kva + 1e-6
    # The batteries were used (the MPC's set-points reached them across the processes).
    assert max(np.abs([q[b.id] for q in parts]).max() for b in cfg.resources.bess) > 1.0
    assert rep["v_min_pu"] >= cfg.grid.limits.v_min_pu and rep["v_max_pu"] <= \
        cfg.grid.limits.v_max_pu
    assert rep["max_loading_pct"] <= 100.0


@pytest.mark.slow
def test_ev_limits_respected_and_never_lapsed_early(run):
    cfg, trace, rep, _ = run
    rating = {f"{s.id}/{p.id}": p.p_max_kw for s in cfg.resources.evcs for p in s.plugs}
    charging = 0
    for sample in trace.extra["ev_plugs"]:
        for plug, (p_kw, limit_kw) in sample.items():
            assert p_kw <= min(limit_kw, rating[plug]) + 1e-6, (plug, p_kw, limit_kw)
            charging += p_kw > 1.0
    assert charging > 0, "no EV charged in the window: the limit check would be vacuous"
    limits = np.asarray(trace.extra["limits"])
    assert len(limits) >= rep["cycles"]  # the daemon re-sends them every cycle
    # Each limit is valid ~2 cycles on the charger's (simulated) clock, as the daemon sent
    # it: a driver counting on the wall clock would give 1/60 of it.
    period_s = cfg.realtime.period_s
    assert limits[:, 1].min() >= period_s and limits[:, 1].max() <= 2.0 * period_s + 1e-6
    assert rep["failsafe_trips"] == 0


def test_children_killed_when_they_ignore_sigterm(tmp_path):
    """A child that ignores SIGTERM is killed after the wait; one that obeys exits 0."""
    import sys
    import time

    from evdispatch.controller.hil.processes import Children

    kids = Children(tmp_path, dict(os.environ), stop_wait_s=0.5)
    stubborn = ("import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                "print('up', flush=True); time.sleep(60)")
    kids.start("stubborn", [sys.executable, "-c", stubborn])
    kids.start("polite", [sys.executable, "-c", "import time; print('up', flush=True); "
                          "time.sleep(60)"])
    deadline = time.monotonic() + 30
    while not all("up" in kids.log_text(n) for n in ("stubborn", "polite")):
        assert time.monotonic() < deadline and kids.failed() is None
        time.sleep(0.02)
    pids = {n: p.pid for n, p in kids.procs.items()}
    codes = kids.stop()
    assert codes == {"stubborn": -9, "polite": -15}
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)


def test_lockstep_steps_longer_than_the_watchdog(tmp_path, data_dir):
    """Lock-step with 10-s plant steps: the drivers write the heartbeat once per step, so
    the converters' 5-s watchdog (simulated time) must allow two steps, or it trips at
    every step and the batteries never follow the controller."""
    import asyncio

    from evdispatch.controller.hil.lockstep import run_case
    from evdispatch.controller.hil.realization import prepare

    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    real = prepare(cfg, DAY, tmp_path, data_dir, lambda *_: None, refit=False)
    t0 = T0.astimezone(dt.UTC)
    plan = PlanMessage(site=cfg.site.id, day=DAY, t0=t0, dt_s=300.0, p_dp_kw=[-20.0, -20.0])
    trace = asyncio.run(run_case(cfg, "bess", plan, real, t0, t0 + dt.timedelta(minutes=10),
                                 tmp_path / "b.db", step_s=10.0))
    # every cycle ran (a barrier that outlasts its budget on a host loaded far beyond its
    # cores lets one step go on, which is not what this test is about)
    assert trace.cycles >= 18
    # The batteries moved the GCP toward -20 kW: enabled, not held at 0 by the watchdog.
    socs = [np.asarray(s) for s in trace.soc.values()]
    assert any(abs(s[-1] - s[0]) > 1e-4 for s in socs)


def test_accelerated_site_gives_every_watchdog_the_wall_time_a_loaded_machine_needs(tmp_path):
    """At 60x a charger's 30-s fail-safe is half a wall second: the site the children read
    stretches it, the converters' heartbeat time-outs and the staleness alike."""
    from evdispatch.controller.hil.processes import STALE_WALL_S, speed_config, write_site

    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    site = load_config(write_site(speed_config(cfg, 5.0, SPEED), tmp_path / "site.yaml"))
    wall_s = SPEED * STALE_WALL_S
    assert wall_s >= 60.0  # at least a wall second at 60x
    assert [st.failsafe_timeout_s for st in site.resources.evcs] == [wall_s] * 2
    assert {d.heartbeat_timeout_s for d in site.devices if d.driver == "bess_modbus"} == {wall_s}
    assert site.realtime.stale_after_s == wall_s
    # the real site keeps its own times
    assert [st.failsafe_timeout_s for st in cfg.resources.evcs] == [30.0] * 2


@pytest.mark.slow
def test_controller_kill_is_a_sigkill_and_systemd_style_restart(tmp_path, data_dir):
    """``controller_kill`` at ``--speed 10`` on the ELL with EVCS2 over OCPP: the daemon's
    process group gets SIGKILL (no shutdown path); the drivers, separate processes, see its
    liveliness token go and stop speaking for it, so every converter reaches its watchdog
    state and every station (CAN and OCPP) its fail-safe; after
    ``duration_s`` the supervisor starts the same command on the same store, which takes the
    plan of the day from the store and sends READY=1 on the supervisor's $NOTIFY_SOCKET
    within 30 wall seconds; no row of the store is corrupt, no process is left."""
    from evdispatch.controller.hil.faults import parse_faults
    from evdispatch.controller.hil.processes import run_case_procs
    from evdispatch.controller.hil.realization import prepare

    cfg = load_config(CONFIG_DIR / "ell-sim-ocpp.yaml")
    real = prepare(cfg, DAY, tmp_path, data_dir, lambda *_: None, refit=False)
    t0 = T0.astimezone(dt.UTC)
    t1 = t0 + dt.timedelta(minutes=10)
    plan = PlanMessage(site=cfg.site.id, day=DAY, t0=t0, dt_s=300.0, p_dp_kw=[20.0, 20.0])
    faults = parse_faults({"faults": [{"kind": "controller_kill", "at": "12:52",
                                       "duration_s": 120}]}, cfg)
    trace = run_case_procs(cfg, "bess_evcs", plan, real, t0, t1, tmp_path / "bess_evcs",
                           speed=10.0, startup_s=120.0, faults=faults)
    (killed,) = trace.procs["killed"]
    assert killed["exit_code"] == -9  # SIGKILL, not a stop
    with pytest.raises(ProcessLookupError):
        os.killpg(killed["pid"], 0)  # its solver process went with it
    (f,) = trace.extra["faults"]
    assert set(f["watchdog_after_s"]) == {"BESS1", "BESS2"}
    assert set(f["failsafe_after_s"]) == {"EVCS1", "EVCS2"}
    # when, at 10x, depends on how fast a loaded machine lets the drivers see the token go
    # (wall time, stretched by the speed); the lock-step fault tests check the timing itself
    assert f["every_converter_at_watchdog"]
    assert f["ready_wall_s"] is not None and f["ready_wall_s"] < 30.0
    assert any("plan of 2016-06-16 in force" in e["reason"] for e in f["restart_events"])
    assert not any("stopping" in e["reason"] for e in f["restart_events"]
                   if e["t"] < f["recovered_at"])  # the killed daemon said nothing
    assert f["corrupt_rows"] == 0 and f["store_gap_ok"]
    assert trace.procs["exit_codes"]["daemon"] == 0  # the restarted one, stopped by SIGTERM
    for pid in trace.procs["pids"].values():
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)
