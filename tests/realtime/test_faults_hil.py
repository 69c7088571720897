"""Scheduled faults in lock-step HIL windows (issue 27): the schedule's checks, each fault
kind injected into a short window of the simulated ELL with its detection and recovery
asserted, and a plant whose network is not the controller's model.

The windows run the ``bess_evcs`` case against a flat plan (no planner run of their own);
the faults' times are those of the windows, so every fault starts, ends and is measured
inside one.
"""

from __future__ import annotations

import asyncio
import datetime as dt

import numpy as np
import pytest

from evdispatch.controller.config import load_config
from evdispatch.controller.hil.faults import load_faults, parse_faults
from evdispatch.errors import ConfigError
from evdispatch.messages import PlanMessage
from evdispatch.paths import CONFIG_DIR

DAY = dt.date(2016, 6, 16)


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG_DIR / "ell-sim.yaml")


# --------------------------------------------------------------------------- the schedule


def _problems(cfg, faults) -> list[str]:
    with pytest.raises(ConfigError) as exc:
        parse_faults({"faults": faults}, cfg)
    return exc.value.problems


def test_bundled_schedule_is_valid_and_has_one_of_each_kind(cfg):
    from evdispatch.controller.hil.faults import KINDS

    sched = load_faults(CONFIG_DIR / "faults-day.yaml", cfg)
    assert {f.kind for f in sched.faults} == set(KINDS)


@pytest.mark.parametrize("fault, expected", [
    ({"kind": "link_down", "target": "BESS1", "at": "10:00", "duration_s": -5},
     "faults[0].duration_s: input should be greater than 0"),
    ({"kind": "link_down", "target": "BESS9", "at": "10:00", "duration_s": 5},
     "faults[0].target: no device 'BESS9'"),
    ({"kind": "device_reboot", "at": "10:00", "duration_s": 5},
     "faults[0].target: missing required key for device_reboot"),
    ({"kind": "device_reboot", "target": "PMU-B01", "at": "10:00", "duration_s": 5},
     "faults[0].target: device_reboot needs a bess or evcs device"),
    ({"kind": "pmu_silent", "target": "PMU-B01", "at": "10:00"},
     "faults[0].duration_s: missing required key for pmu_silent"),
    ({"kind": "pmu_gross_error", "target": "PMU-B01", "at": "10:00", "duration_s": 5},
     "faults[0].error_pct: missing required key"),
    ({"kind": "bad_frames", "target": "PMU-B01", "at": "10:00", "count": 0},
     "faults[0].count: input should be greater than 0"),
    ({"kind": "clock_step", "at": "10:00", "step_s": 0}, "faults[0].step_s"),
    ({"kind": "controller_kill", "target": "BESS1", "at": "10:00", "duration_s": 5},
     "faults[0].target: controller_kill takes no target"),
    ({"kind": "meteor", "at": "10:00"}, "faults[0].kind: input should be"),
    ({"kind": "planner_crash", "at": "25:00"}, "faults[0].at:"),
    ({"kind": "planner_crash", "at": "22:00", "when": 1}, "faults[0].when: unknown key"),
])
def test_bad_fault_rejected_with_its_yaml_path(cfg, fault, expected):
    problems = _problems(cfg, [fault])
    assert any(p.startswith(expected) for p in problems), problems


def test_every_problem_reported_at_once(cfg):
    ok = {"kind": "planner_crash", "at": "22:00"}
    problems = _problems(cfg, [ok, ok, {"kind": "link_down", "target": "X", "at": "1:00",
                                        "duration_s": 0}, ok,
                               {"kind": "pmu_silent", "target": "PMU-B01", "at": "2:00"}])
    assert any(p.startswith("faults[2].duration_s: input should be greater than 0")
               for p in problems)
    assert any(p.startswith("faults[2].target: no device 'X'") for p in problems)
    assert any(p.startswith("faults[4].duration_s: missing") for p in problems)


def test_cli_exits_2_on_a_bad_schedule(tmp_path):
    from evdispatch.controller.cli import main

    bad = tmp_path / "f.yaml"
    bad.write_text("faults:\n  - {kind: link_down, target: BESS1, at: '10:00', duration_s: 0}\n")
    code = main(["hil", "--config", str(CONFIG_DIR / "ell-sim.yaml"), "--date", "2016-06-16",
                 "--faults", str(bad), "--out", str(tmp_path / "out")])
    assert code == 2


# --------------------------------------------------------------------------- plant mismatch


def test_perturbed_plant_network_is_seeded_bounded_and_the_model_untouched(cfg):
    from evdispatch.physics.network import build_network
    from evdispatch.sim_devices.plant import perturbed_network

    base = build_network(cfg)
    a, b = perturbed_network(cfg, 15.0, seed=3), perturbed_network(cfg, 15.0, seed=3)
    c = perturbed_network(cfg, 15.0, seed=4)
    assert np.allclose(a.net.z_series_pu, b.net.z_series_pu)
    assert not np.allclose(a.net.z_series_pu, c.net.z_series_pu)
    ratio = np.abs(a.net.z_series_pu) / np.abs(base.z_series_pu)
    assert not np.allclose(ratio, 1.0)
    assert np.all((ratio > 0.85 - 1e-9) & (ratio < 1.15 + 1e-9))
    for f in a.factors["lines"].values():
        assert 0.85 <= f["r"] <= 1.15 and 0.85 <= f["x"] <= 1.15
    assert all(0.85 <= q <= 1.15 for q in a.load_q_scale.values())
    assert np.allclose(build_network(cfg).z_series_pu, base.z_series_pu)  # cfg unchanged


# --------------------------------------------------------------------------- HIL windows


@pytest.fixture(scope="module")
def real(cfg, tmp_path_factory, data_dir):
    from evdispatch.controller.hil.realization import prepare

    return prepare(cfg, DAY, tmp_path_factory.mktemp("faults-real"), data_dir,
                   lambda *_: None, refit=False)


def _window(cfg, real, out, faults, start: str, minutes: int, day=DAY):
    """One ``bess_evcs`` window with ``faults``; returns (trace, the faults' report)."""
    from evdispatch.controller.hil.faults import fault_metrics
    from evdispatch.controller.hil.lockstep import run_case

    t_day = dt.datetime.combine(day, dt.time(0), tzinfo=cfg.tz).astimezone(dt.UTC)
    plan = PlanMessage(site=cfg.site.id, day=day, t0=t_day, dt_s=300.0,
                       p_dp_kw=[20.0] * 288)
    t0 = dt.datetime.combine(day, dt.time.fromisoformat(start),
                             tzinfo=cfg.tz).astimezone(dt.UTC)
    trace = asyncio.run(run_case(cfg, "bess_evcs", plan, real, t0,
                                 t0 + dt.timedelta(minutes=minutes), out / "bess_evcs.db",
                                 faults=parse_faults({"faults": faults}, cfg)))
    found = {(f["kind"], f["target"]): {**f, **fault_metrics(f, trace, plan, cfg.grid.limits)}
             for f in trace.extra["faults"]}
    return trace, found


DEVICE_FAULTS = [
    {"kind": "device_reboot", "target": "BESS1", "at": "12:05", "duration_s": 90},
    {"kind": "pmu_silent", "target": "PMU-B02", "at": "12:10", "duration_s": 120},
    {"kind": "link_down", "target": "EVCS1", "at": "12:14", "duration_s": 60},
    {"kind": "pmu_gross_error", "target": "PMU-B04", "at": "12:20", "duration_s": 120,
     "channel": "v", "error_pct": 3},
    {"kind": "bad_frames", "target": "PMU-B03", "at": "12:25", "count": 10},
    {"kind": "link_down", "target": "BESS2", "at": "12:27", "duration_s": 30},
    {"kind": "device_reboot", "target": "EVCS2", "at": "12:30", "duration_s": 60},
]


@pytest.fixture(scope="module")
def device_window(cfg, real, tmp_path_factory):
    return _window(cfg, real, tmp_path_factory.mktemp("faults-dev"), DEVICE_FAULTS,
                   "12:00", 40)


@pytest.mark.slow
@pytest.mark.parametrize("key", [(f["kind"], f["target"]) for f in DEVICE_FAULTS])
def test_device_fault_detected_and_recovered(device_window, key, cfg):
    trace, found = device_window
    f = found[key]
    assert f["detected_s"] is not None and 0 <= f["detected_s"] <= 60, f
    assert f["recovered_s"] is not None and f["recovered_s"] >= 0, f
    assert f["limit_violations"] == 0
    if key[0] in ("device_reboot", "link_down"):  # controllable: its set-point is back
        assert "set-point re-asserted" in f["recovered_by"], f
    if key[0] == "pmu_gross_error":
        assert f["detected_by"] == "estimator bad-data removal", f


@pytest.mark.slow
def test_shared_socketcand_link_takes_both_stations(device_window):
    _, found = device_window
    assert found[("link_down", "EVCS1")]["also_down"] == ["EVCS2"]


@pytest.mark.slow
def test_window_keeps_tracking_and_every_cycle(device_window):
    trace, _ = device_window
    assert trace.cycles == 80
    assert max(trace.loading_pct) <= 100.0


@pytest.mark.slow
def test_controller_kill_and_clock_step(cfg, real, tmp_path):
    trace, found = _window(cfg, real, tmp_path, [
        {"kind": "controller_kill", "at": "16:05", "duration_s": 90},
        {"kind": "clock_step", "at": "16:20", "step_s": -20}], "16:00", 35)
    k = found[("controller_kill", None)]
    assert k["every_charger_at_failsafe_in_time"] and k["every_converter_at_watchdog"], k
    timeout = k["failsafe_timeout_s"]
    assert all(k["failsafe_after_s"][s] <= timeout[s] + 5.0 for s in timeout), k
    assert k["ready_s"] is not None and k["ready_s"] <= 30.0, k
    assert k["recovered_s"] is not None
    assert k["store_gap_ok"] and k["corrupt_rows"] == 0, k
    reasons = [e["reason"] for e in k["restart_events"]]
    assert any(r.startswith("plan of 2016-06-16 in force") for r in reasons), reasons
    assert not k.get("events_while_dead")  # nothing of the killed one's shutdown
    # a step of the daemon's clock (the slots within 10 min of it, the kill's not among
    # them): at most one cycle more or less in a slot, none lost
    per_slot = found[("clock_step", None)]["cycles_per_slot"]
    assert all(9 <= n <= 11 for n in per_slot.values()), per_slot
    assert trace.fallbacks <= 3  # the restarted daemon's first cycle(s) without data


@pytest.mark.slow
def test_planner_crash_next_day_on_bess_only_hold(cfg, real, tmp_path):
    trace, found = _window(cfg, real, tmp_path,
                           [{"kind": "planner_crash", "at": "23:50"}], "23:50", 15)
    f = found[("planner_crash", None)]
    assert f["detected_s"] is not None and "planning 2016-06-17 failed" in f["detected_by"]
    assert f["recovered_s"] is not None, f
    assert "holding the GCP with the BESS only" in f["next_day_fallback_event"]
    assert "no plan for 2016-06-17" in f["status"]  # what STATUS= says
    assert trace.cycles == 30


# --------------------------------------------------------------------------- DST days


def _flat_plan(cfg, day: dt.date, p_kw: float = 20.0) -> PlanMessage:
    t0 = dt.datetime.combine(day, dt.time(0), tzinfo=cfg.tz).astimezone(dt.UTC)
    t1 = dt.datetime.combine(day + dt.timedelta(days=1), dt.time(0),
                             tzinfo=cfg.tz).astimezone(dt.UTC)
    n = int((t1 - t0).total_seconds() // 300)
    return PlanMessage(site=cfg.site.id, day=day, t0=t0, dt_s=300.0, p_dp_kw=[p_kw] * n)


@pytest.mark.slow
@pytest.mark.parametrize("day, slots, start", [
    (dt.date(2016, 3, 27), 276, dt.time(1, 40)),   # 02:00 CET -> 03:00 CEST
    (dt.date(2016, 10, 30), 300, dt.time(2, 40)),  # 03:00 CEST -> 02:00 CET (the first)
])
def test_dst_day_midnight_switch_and_the_changed_hour(cfg, tmp_path, data_dir, day, slots,
                                                      start):
    """Two windows of a daylight-saving day: across local midnight (the daemon takes the
    next day's plan of 276 / 300 slots from the store at 00:00 local) and across the hour
    that is skipped or repeated (every cycle runs, every slot is tracked)."""
    from evdispatch.controller.hil.lockstep import run_case
    from evdispatch.controller.hil.realization import prepare
    from evdispatch.controller.store import Store

    eve = day - dt.timedelta(days=1)
    plans = {d: _flat_plan(cfg, d) for d in (eve, day)}
    assert len(plans[day].p_dp_kw) == slots
    real = prepare(cfg, day, tmp_path / "real", data_dir, lambda *_: None, refit=False)
    # midnight: 23:50 of the eve to 00:10 of the day
    db = tmp_path / "midnight.db"
    with Store(db) as st:
        st.put_plan(plans[day])
    t0 = dt.datetime.combine(eve, dt.time(23, 50), tzinfo=cfg.tz).astimezone(dt.UTC)
    tr = asyncio.run(run_case(cfg, "bess_evcs", plans[eve], real, t0,
                              t0 + dt.timedelta(minutes=20), db))
    assert tr.cycles == 40
    with Store(db) as st:
        reasons = [e["reason"] for e in st.events(kind="plan")]
        switch = [e for e in st.events(kind="plan") if e["reason"].startswith(
            f"plan of {day} in force")]
    assert any(f"plan of {day} in force ({slots} slots)" in r for r in reasons), reasons
    local = dt.datetime.fromisoformat(switch[-1]["ts"]).astimezone(cfg.tz)
    assert (local.date(), local.hour, local.minute) == (day, 0, 0)
    # the changed hour, with the day's plan
    t0 = dt.datetime.combine(day, start, tzinfo=cfg.tz).astimezone(dt.UTC)
    tr = asyncio.run(run_case(cfg, "bess_evcs", plans[day], real, t0,
                              t0 + dt.timedelta(minutes=40), tmp_path / "hour.db"))
    from evdispatch.controller.hil.metrics import case_report

    r = case_report(tr, plans[day])
    assert tr.cycles == 80 and r["slots"] == 8
    assert r["mae_kw"] is not None and np.isfinite(r["mae_kw"])
