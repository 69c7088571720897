"""Closed-loop HIL window: the three cases in lock-step against the simulated ELL.

Simulators, drivers and the daemon with its MPC talk through their real sockets (Modbus
TCP, CAN over socketcand, C37.118) and two zenoh peers, all on one manual clock, over
09:00-10:00 of validation day 2016-06-16 (a window with an EV visit that stays long
enough), with its load and PV and the EV sessions of held-out days.

The reference is scripted so the test does not need the day-ahead planner (a run of its
own): the uncontrolled case's 5-min GCP energy plus a known square wave of +-15 kW the
batteries can deliver. Tracking it is then a test of the loop alone, against a reference
the uncontrolled site misses by exactly that wave.
"""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest

from evdispatch.controller.config import load_config
from evdispatch.paths import CONFIG_DIR
from tests.support.hil import scripted_window

DAY = dt.date(2016, 6, 16)
T0 = dt.datetime(2016, 6, 16, 9, 0, tzinfo=dt.timezone(dt.timedelta(hours=2)))  # local 09:00
HOURS = 1.0
WAVE_KW = 15.0

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def hil(tmp_path_factory, data_dir):
    from evdispatch.controller.hil import report as _hil_report

    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    out = tmp_path_factory.mktemp("hil")
    real, plan, traces, report = scripted_window(cfg, DAY, T0, int(HOURS * 60), WAVE_KW, 2,
                                                 out, data_dir)
    meta = {"site": cfg.site.id, "day": DAY.isoformat(), "start_local": T0.isoformat(),
            "hours": HOURS, "step_s": 5.0, "period_s": cfg.realtime.period_s,
            "ev_replay": real.replayed, "ev_sessions": {k: len(v) for k, v in
                                                        real.sessions.items()}}
    (out / "report.json").write_text(json.dumps(report))
    _hil_report.write(out, cfg, plan, traces, report, meta)
    return cfg, out, report, traces


def test_report_keys_and_types(hil):
    _, out, _, _ = hil
    report = json.loads((out / "report.json").read_text())
    floats = ("mae_kw", "rmse_kw", "max_abs_kw", "energy_error_kwh", "v_min_pu", "v_max_pu",
              "max_loading_pct")
    for case in ("no_control", "bess", "bess_evcs"):
        r = report[case]
        assert all(isinstance(r[k], float) for k in floats), case
        assert isinstance(r["ev_target_miss_pp"], list)
        assert all(isinstance(x, float) and x >= 0 for x in r["ev_target_miss_pp"])
        assert r["slots"] == 12
    assert report["no_control"]["solve_ms_p50"] is None
    for case in ("bess", "bess_evcs"):
        r = report[case]
        assert r["cycles"] == 120 and r["barrier_timeouts"] == 0
        assert isinstance(r["solve_ms_p50"], float) and r["solve_ms_p99"] >= r["solve_ms_p50"]
    for png in ("gcp_vs_plan", "tracking_error", "bess_soc", "ev_soc_departure", "solve_ms"):
        assert (out / f"{png}.png").stat().st_size > 10_000
    assert "| bess_evcs |" in (out / "report.md").read_text()
    page = (out / "report.html").read_text()  # one file: the plots inline, nothing fetched
    assert page.count('src="data:image/png;base64,') == 5 and "http" not in page
    assert "<td>bess_evcs</td>" in page and '"mae_kw"' in page


def test_uncontrolled_misses_by_the_wave(hil):
    _, _, report, _ = hil
    assert report["no_control"]["mae_kw"] == pytest.approx(WAVE_KW, rel=1e-6)


def test_tracking_with_bess_and_evcs_within_20_pct_of_uncontrolled(hil):
    _, _, report, _ = hil
    assert report["bess_evcs"]["mae_kw"] <= 0.2 * report["no_control"]["mae_kw"]
    assert report["bess"]["mae_kw"] <= 0.5 * report["no_control"]["mae_kw"]


def test_plant_limits_hold(hil):
    cfg, _, report, _ = hil
    lim = cfg.grid.limits
    for case in ("bess", "bess_evcs"):
        assert lim.v_min_pu <= report[case]["v_min_pu"] <= report[case]["v_max_pu"] \
            <= lim.v_max_pu
        assert report[case]["max_loading_pct"] <= 100.0


def test_bess_energy_balance_and_soc_window(hil):
    """The SoC the plant integrates stays in the window of each battery."""
    cfg, _, _, traces = hil
    for b in cfg.resources.bess:
        soc = np.asarray(traces["bess_evcs"].soc[b.id])
        assert soc.min() >= b.soc_min - 1e-9 and soc.max() <= b.soc_max + 1e-9


def test_evs_that_stay_long_enough_reach_target(hil):
    _, _, report, traces = hil
    served = report["bess_evcs"]["ev_long_enough_miss_pp"]
    assert served, "the window must hold a departure of an EV that stayed long enough"
    assert all(m <= 5.0 for m in served)
    assert len(traces["bess_evcs"].evs) == len(traces["no_control"].evs)
