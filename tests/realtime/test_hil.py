"""Closed-loop HIL window: the three cases in lock-step against the simulated ELL.

One run (module fixture) of ``run_hil`` over a short window of validation day 2016-06-16:
simulators, drivers and the daemon wired through their real sockets and zenoh peers on one
manual clock; checks tracking, plant limits, EV service and the report's contract.
"""

from __future__ import annotations

import datetime as dt
import json

import pytest

from evdispatch.controller.config import load_config
from evdispatch.controller.paths import CONFIG_DIR

DAY = dt.date(2016, 6, 16)
KEYS = {"mae_kw": float, "rmse_kw": float, "max_abs_kw": float, "energy_error_kwh": float,
        "ev_target_miss_pp": list, "v_min_pu": float, "v_max_pu": float,
        "max_loading_pct": float}

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def hil(tmp_path_factory, data_dir):
    from evdispatch.controller.commands._hil_run import run_hil

    data = data_dir
    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    out = tmp_path_factory.mktemp("hil")
    report = run_hil(CONFIG_DIR / "ell-sim.yaml", cfg, DAY, out, data,
                     start=dt.time(10, 0), hours=1.0, progress=lambda *_: None)
    return cfg, out, report


def test_report_keys_and_types(hil):
    _, out, report = hil
    on_disk = json.loads((out / "report.json").read_text())
    for case in ("no_control", "bess", "bess_evcs"):
        for key, typ in KEYS.items():
            assert isinstance(on_disk[case][key], typ), (case, key)
    for case in ("bess", "bess_evcs"):
        assert isinstance(on_disk[case]["solve_ms_p50"], float)
        assert on_disk[case]["solve_ms_p99"] >= on_disk[case]["solve_ms_p50"]
        assert on_disk[case]["cycles"] == 120
    assert on_disk["no_control"]["solve_ms_p50"] is None
    for png in ("gcp_vs_plan", "tracking_error", "bess_soc", "ev_soc_departure", "solve_ms"):
        assert (out / f"{png}.png").stat().st_size > 10_000


def test_tracking_beats_no_control(hil):
    _, _, report = hil
    assert report["bess_evcs"]["mae_kw"] <= 0.2 * report["no_control"]["mae_kw"]
    assert report["bess"]["mae_kw"] < report["no_control"]["mae_kw"]


def test_plant_limits_hold(hil):
    cfg, _, report = hil
    lim = cfg.grid.limits
    for case in ("bess", "bess_evcs"):
        assert lim.v_min_pu <= report[case]["v_min_pu"]
        assert report[case]["v_max_pu"] <= lim.v_max_pu
        assert report[case]["max_loading_pct"] <= 100.0


def test_evs_that_stay_reach_target(hil):
    _, _, report = hil
    assert all(m <= 5.0 for m in report["bess_evcs"]["ev_long_enough_miss_pp"])
