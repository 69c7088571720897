"""``evdispatch hil --ev-days N``: the replay days drawn by a seed (never day D itself, quiet to
busy), and the distribution figures computed from the runs (a stand-in for the HIL day)."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pandas as pd
import pytest

from evdispatch.controller.forecast.ev_data import day_type
from evdispatch.controller.hil.many import distribution, draws, run_ev_days, run_label
from evdispatch.controller.hil.realization import draw_replay_days
from evdispatch.errors import DataError
from evdispatch.paths import data_dir

DAY = dt.date(2016, 6, 16)  # a Thursday


def _history(n_days: int = 40) -> pd.DataFrame:
    """Sessions of ``n_days`` consecutive days from 2023-01-02, day k with k % 9 + 1 sessions."""
    rows = []
    for k in range(n_days):
        d = dt.date(2023, 1, 2) + dt.timedelta(days=k)
        rows += [{"day": d}] * (k % 9 + 1)
    return pd.DataFrame(rows)


def test_draw_is_deterministic_by_seed_and_of_the_day_type():
    h = _history()
    a, b = draw_replay_days(h, DAY, 5, seed=3), draw_replay_days(h, DAY, 5, seed=3)
    assert a == b and len(set(a)) == 5
    assert all(day_type(d) == day_type(DAY) for d in a)
    assert any(draw_replay_days(h, DAY, 5, seed=s) != a for s in range(4, 12))


def test_draw_never_takes_the_day_itself_and_spans_quiet_to_busy():
    day = dt.date(2023, 1, 5)  # in the history, a Thursday
    h = _history()
    counts = h.groupby("day").size()
    cand = [d for d in counts.index if day_type(d) == day_type(day) and d != day]
    for seed in range(20):
        got = draw_replay_days(h, day, 4, seed)
        assert day not in got
        # one draw from each quarter of the candidates sorted by count: the quietest and
        # the busiest quarter are always represented
        ranked = sorted(cand, key=lambda d: (counts[d], d))
        assert got[0] in ranked[:len(ranked) // 4 + 1]
        assert got[-1] in ranked[-(len(ranked) // 4 + 1):]


def test_draw_refuses_more_days_than_the_history_has():
    with pytest.raises(DataError, match="cannot draw"):
        draw_replay_days(_history(7), DAY, 5, seed=0)


def test_draws_of_the_ell_stations_exclude_nothing_they_need(ell_cfg):
    got = draws(ell_cfg, DAY, 3, 0, data_dir())
    assert len(got) == 3 and all(set(r) == {"EVCS1", "EVCS2"} for r in got)
    assert got == draws(ell_cfg, DAY, 3, 0, data_dir())
    assert len({run_label(r) for r in got}) == 3


def _report(mae_ctl, mae_unc, misses=(), v=(0.98, 1.02), loading=50.0):
    case = {"mae_kw": mae_ctl, "ev_long_enough_miss_pp": list(misses), "v_min_pu": v[0],
            "v_max_pu": v[1], "max_loading_pct": loading}
    return {"bess_evcs": case, "no_control": {**case, "mae_kw": mae_unc}}


def test_distribution_is_computed_from_the_runs(ell_cfg):
    runs = [_report(1.0, 20.0), _report(2.0, 20.0, [1.0, 7.0]), _report(4.0, 20.0),
            _report(6.0, 20.0, [], (0.94, 1.01), 101.0)]
    d = distribution(ell_cfg, runs)
    ratios = np.array([0.05, 0.1, 0.2, 0.3])
    assert d["mae_ratio_median"] == pytest.approx(np.median(ratios))
    assert d["mae_ratio_p90"] == pytest.approx(np.percentile(ratios, 90))
    assert d["mae_ratio_worst"] == pytest.approx(0.3)
    assert (d["ev_misses"], d["ev_long_enough"], d["runs_with_a_miss"]) == (1, 2, 1)
    assert d["ev_miss_worst_pp"] == 7.0
    assert (d["v_min_pu"], d["max_loading_pct"]) == (0.94, 101.0)
    assert d["limits_violated"]
    assert not distribution(ell_cfg, runs[:3])["limits_violated"]


def test_run_ev_days_runs_each_draw_and_reads_finished_ones_back(ell_cfg, tmp_path):
    calls = []

    def fake_hil(config_path, cfg, day, out, data, *, replay, progress, **kw):
        calls.append(replay)
        out.mkdir(parents=True)
        rep = _report(float(len(calls)), 10.0)
        (out / "report.json").write_text(json.dumps({**rep, "meta": {"ev_sessions": {}}}))
        return rep

    res = run_ev_days(ell_cfg.path, ell_cfg, DAY, 3, 5, tmp_path, data_dir(), run_fn=fake_hil,
                      progress=lambda *_: None)
    assert calls == draws(ell_cfg, DAY, 3, 5, data_dir())
    assert res["distribution"]["mae_ratios"] == pytest.approx([0.1, 0.2, 0.3])
    again = run_ev_days(ell_cfg.path, ell_cfg, DAY, 3, 5, tmp_path, data_dir(),
                        run_fn=fake_hil, progress=lambda *_: None)
    assert len(calls) == 3  # nothing run twice
    assert again["distribution"] == res["distribution"]
    assert "median 20.0 %" in (tmp_path / "ev-days.md").read_text()


def test_the_documentation_table_is_the_runs_distribution(ell_cfg, tmp_path):
    from benchmarks.hil_days import ev_day_reports, ev_days_row

    for k, (ctl, unc) in enumerate([(1.0, 20.0), (3.0, 20.0), (2.0, 10.0)]):
        run = tmp_path / f"run{k}"
        (run / "plan").mkdir(parents=True)
        rep = _report(ctl, unc, [2.0])
        rep["bess_evcs"]["wall_s"] = rep["no_control"]["wall_s"] = 60.0
        (run / "report.json").write_text(json.dumps({**rep, "meta": {"day": "2016-06-16"}}))
        (run / "plan" / "run.json").write_text(json.dumps({"wall_s": {"total": 120.0}}))
    (tmp_path / "unfinished").mkdir()  # a run still going has no report yet
    row = ev_days_row(ell_cfg, "2016-06-16", ev_day_reports(tmp_path))
    assert row[:5] == ["2016-06-16", 3, "15.0 %", "19.0 %", "20.0 %"]
    assert row[5] == "0 of 3 (2.0)" and row[-2] == "no" and row[-1] == "9 (3)"
