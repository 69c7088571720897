"""The whole closed-loop day of ``evdispatch hil`` in lock-step: 2,880 cycles per controlled
case, the three cases, on validation day 2016-06-16 (a cloudy Thursday).

This is the command's own run (:func:`run_hil`): the plan made before the day with EV models
refitted without the replayed day, load and PV of the day from the data, EV sessions
replayed from a held-out day, the simulators, drivers and daemon over their real protocols.
It takes about 12 minutes on a busy 2-core machine (the cases in two worker processes), so
the ``day`` marker keeps it out of the suite's default run
(``addopts``); ``.ci/run`` runs it after the suite with ``pytest -m day``.
"""

from __future__ import annotations

import datetime as dt
import json

import pytest

from evdispatch.controller.config import load_config
from evdispatch.paths import CONFIG_DIR

DAY = dt.date(2016, 6, 16)
CYCLES = 24 * 3600 // 30

#: The day's budget on a loaded 2-core machine; the suite's per-test timeout is for tests.
# also slow: `-m "not slow"` replaces the default `-m "not day"` and must still leave it out
pytestmark = [pytest.mark.day, pytest.mark.slow, pytest.mark.timeout(3600)]


@pytest.fixture(scope="module")
def day(tmp_path_factory, data_dir):
    from evdispatch.controller.hil.day import run_hil

    path = CONFIG_DIR / "ell-sim.yaml"
    cfg = load_config(path)
    out = tmp_path_factory.mktemp("hil-day")
    report = run_hil(path, cfg, DAY, out, data_dir, progress=lambda *_: None)
    return cfg, out, report


def test_every_cycle_ran_in_lock_step(day):
    _, out, report = day
    assert json.loads((out / "report.json").read_text())["meta"]["speed"] == "max"
    assert report["no_control"]["slots"] == 288
    for case in ("bess", "bess_evcs"):
        assert report[case]["cycles"] == CYCLES, case
        assert report[case]["barrier_timeouts"] == 0, case


def test_tracking_with_bess_and_evcs_within_20_pct_of_uncontrolled(day):
    _, _, report = day
    assert report["bess_evcs"]["mae_kw"] <= 0.2 * report["no_control"]["mae_kw"]
    assert report["bess"]["mae_kw"] < report["no_control"]["mae_kw"]


def test_no_voltage_or_current_limit_violated_in_the_plant(day):
    cfg, _, report = day
    lim = cfg.grid.limits
    for case, r in report.items():
        assert lim.v_min_pu <= r["v_min_pu"] <= r["v_max_pu"] <= lim.v_max_pu, case
        assert r["max_loading_pct"] <= 100.0, case


def test_every_ev_that_stays_long_enough_reaches_its_target_within_5_pp(day):
    _, _, report = day
    served = report["bess_evcs"]["ev_long_enough_miss_pp"]
    assert served, "the replayed day must hold EVs that stay long enough"
    assert max(served) <= 5.0
    assert len(report["bess_evcs"]["ev_target_miss_pp"]) == \
        len(report["no_control"]["ev_target_miss_pp"])
