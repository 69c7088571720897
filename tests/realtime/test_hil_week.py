"""``evdispatch hil --days N``: the batteries' SoC carried over midnight, each day planned from
the SoC expected at midnight (short windows, a stand-in planner: seconds, not a week)."""

from __future__ import annotations

import datetime as dt
import functools
import json

import pytest

from evdispatch.controller.hil.realization import prepare
from evdispatch.controller.hil.trace import CaseTrace
from evdispatch.controller.hil.week import edge_of, expected_midnight_soc, run_week, with_soc
from evdispatch.messages import PlanMessage
from evdispatch.paths import CONFIG_DIR, data_dir

pytestmark = pytest.mark.timeout(600)


def _flat_plan(cfg, day: dt.date, p_bess_kw: float = 0.0) -> PlanMessage:
    t0 = dt.datetime.combine(day, dt.time(0, 0), tzinfo=cfg.tz).astimezone(dt.UTC)
    n = 288
    return PlanMessage(site=cfg.site.id, day=day, t0=t0, dt_s=300.0, p_dp_kw=[20.0] * n,
                       p_bess_kw={b.id: [p_bess_kw] * n for b in cfg.resources.bess})


class _Planner:
    """Stands in for the planner child: a flat plan, each call's start SoC recorded."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.calls = []

    def __call__(self, config_path, cfg, day, models_dir, out, *, soc_init=None,
                 bess_soc_terminal=None):
        self.calls.append((day, dict(soc_init), bess_soc_terminal))
        return _flat_plan(self.cfg, day)


def test_expected_soc_is_measured_at_run_at_plus_the_plans_rest(ell_cfg):
    day = dt.date(2016, 6, 16)
    plan = _flat_plan(ell_cfg, day, p_bess_kw=30.0)  # charging 30 kW all day
    t0 = plan.t0
    tr = CaseTrace("bess_evcs")
    tr.t = [t0 + dt.timedelta(hours=h) for h in range(25)]
    tr.soc = {b.id: [0.5] * 23 + [0.6] * 2 for b in ell_cfg.resources.bess}  # 0.5 at 22:00
    exp = expected_midnight_soc(ell_cfg, tr, plan)
    for b in ell_cfg.resources.bess:
        # two hours at 30 kW left after run_at 22:00
        assert exp[b.id] == pytest.approx(min(0.5 + 60.0 / b.e_kwh, b.soc_max))


def test_edges_of_the_soc_window(ell_cfg):
    lo = {b.id: b.soc_min for b in ell_cfg.resources.bess}
    hi = {b.id: b.soc_max - 0.005 for b in ell_cfg.resources.bess}
    assert set(edge_of(ell_cfg, lo).values()) == {"empty"}
    assert set(edge_of(ell_cfg, hi).values()) == {"full"}
    assert edge_of(ell_cfg, {b.id: 0.5 for b in ell_cfg.resources.bess}) == {}


def test_with_soc_keeps_the_site_file(ell_cfg):
    new = with_soc(ell_cfg, {"BESS1": 0.33})
    assert new.path == ell_cfg.path
    assert {b.id: b.soc_init for b in new.resources.bess}["BESS1"] == 0.33


@pytest.mark.slow
def test_soc_carried_over_midnight_and_next_plan_from_expected(tmp_path):
    from evdispatch.controller.config import load_config

    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    planner = _Planner(cfg)
    week = run_week(cfg.path, cfg, dt.date(2016, 6, 16), 2, tmp_path, data_dir(),
                    terminals=["free"], start=dt.time(21, 50), hours=0.25, step_s=30.0,
                    workers=1, prepare_fn=functools.partial(prepare, refit=False),
                    plan_fn=planner, progress=lambda *_: None)
    days = week["variants"]["free"]["days"]
    assert [c[0] for c in planner.calls] == [dt.date(2016, 6, 16), dt.date(2016, 6, 17)]
    assert all(c[2] == "free" for c in planner.calls)
    # day 1 starts from the site's SoC, day 2 from day 1's end (twin) and expected SoC (plan)
    assert days[0]["soc_start"] == {b.id: b.soc_init for b in cfg.resources.bess}
    tr1 = json.loads((tmp_path / "free" / "2016-06-16" / "trace.json").read_text())
    tr2 = json.loads((tmp_path / "free" / "2016-06-17" / "trace.json").read_text())
    for b in cfg.resources.bess:
        assert tr2["soc"][b.id][0] == pytest.approx(tr1["soc"][b.id][-1], abs=1e-9)
        assert days[1]["soc_start"][b.id] == pytest.approx(tr1["soc"][b.id][-1])
    t1 = [dt.datetime.fromisoformat(x) for x in tr1["t"]]
    plan1 = _flat_plan(cfg, dt.date(2016, 6, 16))
    trace = CaseTrace("bess_evcs")
    trace.t, trace.soc = t1, tr1["soc"]
    assert planner.calls[1][1] == pytest.approx(expected_midnight_soc(cfg, trace, plan1))
    assert days[1]["soc_planned_from"] == pytest.approx(planner.calls[1][1])
    summary = week["variants"]["free"]["week"]
    assert summary["days"] == 2
    assert summary["soc_midnight"]["BESS1"][1] == pytest.approx(days[0]["soc_end"]["BESS1"])
    assert (tmp_path / "week.md").read_text().count("| free |") == 3
    # a second run reads the finished days back instead of running them again
    stamps = {p: p.stat().st_mtime_ns for p in tmp_path.glob("free/*/trace.json")}
    again = run_week(cfg.path, cfg, dt.date(2016, 6, 16), 2, tmp_path, data_dir(),
                     terminals=["free"], start=dt.time(21, 50), hours=0.25, step_s=30.0,
                     workers=1, prepare_fn=functools.partial(prepare, refit=False),
                     plan_fn=planner, progress=lambda *_: None)
    assert again["variants"]["free"]["days"] == days
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("free/*/trace.json")} == stamps
