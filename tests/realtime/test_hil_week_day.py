"""Two whole consecutive closed-loop days (``evdispatch hil --days 2``): the real planner
child plans the second day from the SoC expected at midnight, and the twin's batteries start
it where the first day left them. Two whole days with their plans cost up to an hour of a
2-core machine, more than CI's budget beside the rest, so the ``week`` marker keeps it out of
the default run and out of CI: run it by hand with ``pytest -m week``."""

from __future__ import annotations

import datetime as dt
import json

import pytest

from evdispatch.controller.config import load_config
from evdispatch.paths import CONFIG_DIR

pytestmark = [pytest.mark.week, pytest.mark.slow, pytest.mark.timeout(5400)]


def test_two_days_carry_the_soc_and_plan_from_the_expected_one(tmp_path, data_dir):
    from evdispatch.controller.hil.week import run_week

    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    week = run_week(cfg.path, cfg, dt.date(2016, 6, 15), 2, tmp_path, data_dir,
                    terminals=["free"], step_s=30.0, workers=1, progress=lambda *_: None)
    d1, d2 = week["variants"]["free"]["days"]
    run2 = json.loads((tmp_path / "free" / "2016-06-16" / "plan" / "run.json").read_text())
    assert run2["bess_soc_init"] == pytest.approx(d2["soc_planned_from"])
    assert d2["soc_start"] == pytest.approx(d1["soc_end"])
    for d in (d1, d2):
        assert d["fallbacks"] == 0 and d["barrier_timeouts"] == 0
        assert cfg.grid.limits.v_min_pu <= d["v_min_pu"] <= d["v_max_pu"] <= \
            cfg.grid.limits.v_max_pu
        assert d["mae_ratio"] is not None and d["mae_ratio"] < 0.5
