"""The SQLite store: WAL mode, what it keeps, retention, and a SIGKILL in the middle."""

from __future__ import annotations

import datetime as dt
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap

import pytest

from evdispatch.controller.store import Store
from evdispatch.messages import BessMeasurement, BessSetpoint, PlanMessage, SolverStats

T0 = dt.datetime(2016, 6, 16, 10, 0, tzinfo=dt.UTC)


def test_plan_roundtrip_and_wal_mode(tmp_path):
    path = tmp_path / "s.db"
    plan = PlanMessage(site="t", day=dt.date(2016, 6, 16), t0=T0, dt_s=300,
                       p_dp_kw=[1.0, 2.5, -3.0], p_bess_kw={"BESS1": [0.0, 1.0, 2.0]})
    with Store(path) as st:
        assert st.plan(plan.day) is None
        st.put_plan(plan)
        st.put_plan(plan.model_copy(update={"p_dp_kw": [4.0, 5.0, 6.0]}))  # replaces
        assert st.flush()
        got = st.plan(plan.day)
    assert got.p_dp_kw == [4.0, 5.0, 6.0] and got.p_bess_kw == plan.p_bess_kw
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert con.execute("SELECT count(*) FROM plans").fetchone()[0] == 1
    con.close()


def test_measurements_once_per_second_and_everything_else_kept(tmp_path):
    with Store(tmp_path / "s.db", now=lambda: T0) as st:
        for k in range(30):  # 10 Hz for 3 s
            t = T0 + dt.timedelta(seconds=k / 10)
            st.put_measurement(BessMeasurement(device="BESS1", valid=True, soc=0.5, ts=t))
            st.put_measurement(BessMeasurement(device="BESS2", valid=False, ts=t))
        st.put_setpoint(BessSetpoint(device="BESS1", p_kw=3.0, valid_until=T0, ts=T0))
        st.put_stats(SolverStats(component="mpc", solver="osqp", status="ok", solve_s=0.01,
                                 ts=T0))
        st.put_event(T0, "fallback", "mpc", "solve late")
        assert st.flush()
        meas = st.rows("measurements")
        assert sorted((r[2], r[0] - T0.timestamp()) for r in meas) == [
            ("BESS1", 0.0), ("BESS1", 1.0), ("BESS1", 2.0),
            ("BESS2", 0.0), ("BESS2", 1.0), ("BESS2", 2.0)]
        assert len(st.rows("setpoints")) == 1
        assert st.rows("solver_stats")[0][3:6] == ("ok", 0.01, 0)
        assert st.rows("events")[0][2:] == ("fallback", "mpc", "solve late")
        with pytest.raises(ValueError):
            st.rows("sqlite_master")


def test_retention_prunes_old_rows_on_the_store_clock(tmp_path):
    now = T0 + dt.timedelta(days=10)
    path = tmp_path / "s.db"
    with Store(path, retention_days=7, now=lambda: T0) as st:  # nothing old yet
        for days in (0, 5, 9):
            st.put_event(T0 + dt.timedelta(days=days), "x", "c", str(days))
        assert st.flush()
    with Store(path, retention_days=7, now=lambda: now) as st:  # the writer prunes at start
        st.put_event(now, "x", "c", "10")
        assert st.flush()
        assert sorted(r[4] for r in st.rows("events")) == ["10", "5", "9"]


_WRITER = textwrap.dedent("""
    import datetime as dt, sys
    from evdispatch.controller.store import Store
    st = Store(sys.argv[1])
    t0 = dt.datetime.now(dt.UTC)
    i = 0
    while True:
        st.put_event(t0 + dt.timedelta(seconds=i), "n", "writer", str(i))
        if i == 500:
            st.flush()
            print("flushed", flush=True)
        i += 1
""")


def test_sigkill_leaves_a_consistent_database(tmp_path):
    path = tmp_path / "s.db"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "flushed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(30)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    values = sorted(int(r[0]) for r in con.execute("SELECT reason FROM events"))
    con.close()
    # Everything committed before the kill is there, as one unbroken prefix: a commit is
    # atomic, nothing half-written.
    assert len(values) >= 501
    assert values == list(range(len(values)))
    with Store(path) as st:  # the next start opens it and writes on
        st.put_event(dt.datetime.now(dt.UTC), "restart", "writer", "again")
        assert st.flush()
        assert len(st.rows("events")) == len(values) + 1


def test_default_store_is_where_a_daemon_keeps_state(tmp_path, monkeypatch, site):
    """systemd's StateDirectory, else the user's state folder; never the working folder."""
    from evdispatch.controller.store import default_db_path

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "unit"))
    assert default_db_path(site) == tmp_path / "unit" / "evdispatch.db"
    monkeypatch.delenv("STATE_DIRECTORY")
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    path = default_db_path(site)
    assert path == tmp_path / "xdg" / "evdispatch" / "evdispatch.db"
    assert path.parent.is_dir() and path.parent != tmp_path


def test_plan_outputs_give_the_scenario_band(tmp_path, site):
    """plan_from_outputs takes each slot's lowest and highest GCP power over the scenarios
    that can happen (weight > 0), in slot order."""
    import pandas as pd

    from evdispatch.controller.dayahead.result import plan_from_outputs

    t = pd.date_range("2016-06-15T22:00Z", periods=3, freq="300s")
    pd.DataFrame({"slot": [0, 1, 2], "start_utc": t.strftime("%Y-%m-%dT%H:%M:%SZ"),
                  "p_disp_kw": [10.0, 11.0, 12.0]}).to_csv(tmp_path / "plan.csv", index=False)
    rows = [(s, k, w, p) for s, w, ps in ((0, 0.5, (8, 9, 20)), (1, 0.5, (12, 14, 10)),
                                          (2, 0.0, (-99, 99, -99)))
            for k, p in enumerate(ps)]
    pd.DataFrame(rows, columns=["scenario", "slot", "weight", "p_gcp_kw"]).to_csv(
        tmp_path / "scenarios.csv", index=False)
    import datetime as dt

    plan = plan_from_outputs(tmp_path, site, dt.date(2016, 6, 16))
    assert plan.p_lo_kw == [8.0, 9.0, 10.0] and plan.p_hi_kw == [12.0, 14.0, 20.0]
    assert plan.p_base_kw == {}  # no baseline.csv: the forecast falls back to persistence


def test_the_plans_baseline_reaches_the_forecast(tmp_path, site):
    """baseline.csv -> PlanMessage.p_base_kw (per bus, in slot order) -> the observer's
    forecaster blends toward it in network bus order; ``realtime.forecast: persistence``
    and a plan without a baseline give plain persistence."""
    import datetime as dt

    import numpy as np
    import pandas as pd

    from evdispatch.controller.dayahead.result import plan_from_outputs
    from evdispatch.controller.realtime.observer import Observer, baseline_of

    t = pd.date_range("2016-06-15T22:00Z", periods=3, freq="300s")
    pd.DataFrame({"slot": [0, 1, 2], "start_utc": t.strftime("%Y-%m-%dT%H:%M:%SZ"),
                  "p_disp_kw": [10.0, 11.0, 12.0]}).to_csv(tmp_path / "plan.csv", index=False)
    pd.DataFrame({"slot": [2, 0, 1], "bus": ["B02"] * 3, "p_kw": [7.0, 5.0, 6.0],
                  "q_kvar": [1.0, 0.5, 0.7]}).to_csv(tmp_path / "baseline.csv", index=False)
    plan = plan_from_outputs(tmp_path, site, dt.date(2016, 6, 16))
    assert plan.p_base_kw == {"B02": [5.0, 6.0, 7.0]}
    assert plan.q_base_kvar == {"B02": [0.5, 0.7, 1.0]}
    obs = Observer(site.model_copy(update={"realtime": site.realtime.model_copy(
        update={"forecast": "blend"})}))
    base = baseline_of(plan, obs.net)
    j = obs.net.bus_ids.index("B02")
    assert np.allclose(base.p_kw[:, j], [5.0, 6.0, 7.0]) and not base.p_kw[:, 1 - j].any()
    obs.use_plan(plan)
    now = t[0].to_pydatetime()
    fc = obs.forecaster.forecast(now, np.array([0.0, 9.0]), np.zeros(2))
    assert fc.method.startswith("residual-blend")
    # the measured residual (9 - 5 kW, the baseline now) decays toward the baseline, which
    # holds its last slot's 7 kW past the plan's end: 7 + 4 exp(-1 h / tau) at the horizon
    from evdispatch.controller.realtime.shortterm import DEFAULT_TAU_S

    assert fc.p_kw[0, j] == pytest.approx(9.0)
    assert fc.p_kw[-1, j] == pytest.approx(7.0 + 4.0 * np.exp(-3600.0 / DEFAULT_TAU_S))
    persist = Observer(site.model_copy(update={"realtime": site.realtime.model_copy(
        update={"forecast": "persistence"})}))
    persist.use_plan(plan)
    assert persist.forecaster.forecast(now, np.array([0.0, 9.0]), np.zeros(2)).method \
        == "persistence"
