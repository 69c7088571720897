"""The plan's figures: local clock time on daylight-saving days, weighted bands."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from evdispatch.controller.dayahead import figures
from evdispatch.controller.dayahead.plan import DispatchPlan
from evdispatch.controller.forecast.scenarios import local_day_times

TZ = "Europe/Zurich"


def _plan(day: dt.date, S: int = 3, tz: str = TZ) -> DispatchPlan:
    times = local_day_times(day, tz, 300.0)
    T = len(times)
    rng = np.random.default_rng(0)
    p = rng.normal(50, 10, (S, T))
    return DispatchPlan(
        times=times, tz=tz, dt_s=300.0, p_disp_kw=p.mean(0), weights=np.full(S, 1 / S),
        p_gcp_kw=p, q_gcp_kvar=0 * p, p_bess_kw={"B1": 0 * p}, q_bess_kvar={"B1": 0 * p},
        soc_bess={"B1": 0.5 + 0 * p}, p_evcs_kw={"E1": 0 * p}, ev=[[] for _ in range(S)],
        v_min_pu=1 + 0 * p, v_max_pu=1 + 0 * p, loading_max_pct=0 * p,
        meta={"bess_soc_init": {"B1": 0.5}, "bess_soc_window": {"B1": (0.1, 0.9)}})


@pytest.mark.parametrize(("day", "slots", "hours", "first_gap_h"), [
    (dt.date(2016, 3, 27), 276, 23, 2),  # 02:00 -> 03:00 CEST: 00:00 to 03:00 is 2 h
    (dt.date(2016, 10, 30), 300, 25, 4),  # 03:00 -> 02:00 CET: 00:00 to 03:00 is 4 h
    (dt.date(2016, 6, 16), 288, 24, 3),
])
@pytest.mark.parametrize("make", [lambda p: figures.make_gcp_figure(p, None, TZ),
                                  lambda p: figures.make_bess_figure(p, TZ)])
def test_time_axis_is_local_clock_time_on_daylight_saving_days(day, slots, hours,
                                                               first_gap_h, make):
    """Tick labels read back from the drawn figure: every 3 h of local clock time from
    00:00 to the next 00:00, each label the local time of its position, the axis as long as
    the day (23 or 25 h), the zone and the date named."""
    import matplotlib.dates as mdates
    import matplotlib.pyplot as plt
    from dateutil import tz as dtz

    plan = _plan(day)
    assert plan.n_slots == slots
    fig = make(plan)
    try:
        fig.canvas.draw()
        ax = fig.axes[-1]
        ticks = [(x, t.get_text()) for x, t in zip(ax.get_xticks(), ax.get_xticklabels(),
                                                   strict=True)]
        lo, hi = ax.get_xlim()
        ticks = [(x, s) for x, s in ticks if lo - 1e-9 <= x <= hi + 1e-9]
        labels = [s for _, s in ticks]
        assert labels == ["00:00", "03:00", "06:00", "09:00", "12:00", "15:00", "18:00",
                          "21:00", "00:00"]
        zone = dtz.gettz(TZ)
        for x, s in ticks:
            assert f"{mdates.num2date(x, tz=zone):%H:%M}" == s
        assert (hi - lo) * 24 == pytest.approx(hours)
        assert (ticks[1][0] - ticks[0][0]) * 24 == pytest.approx(first_gap_h)
        assert mdates.num2date(lo, tz=zone).date() == day
        assert TZ in ax.get_xlabel() and str(day) in ax.get_xlabel()
    finally:
        plt.close(fig)


@pytest.mark.parametrize("tz", ["Asia/Kolkata", "America/St_Johns"])
def test_time_axis_ticks_local_whole_hours_in_zones_off_the_utc_hour(tz):
    """A zone 30 min off UTC (India; Newfoundland, on its daylight-saving day) gets ticks at
    its own whole hours, not at UTC's."""
    import matplotlib.dates as mdates
    import matplotlib.pyplot as plt
    from dateutil import tz as dtz

    day = dt.date(2016, 3, 13)
    fig = figures.make_gcp_figure(_plan(day, tz=tz), None, tz)
    try:
        fig.canvas.draw()
        ax = fig.axes[-1]
        lo, hi = ax.get_xlim()
        ticks = [(x, t.get_text()) for x, t in zip(ax.get_xticks(), ax.get_xticklabels(),
                                                   strict=True) if lo - 1e-9 <= x <= hi + 1e-9]
        assert [s for _, s in ticks] == ["00:00", "03:00", "06:00", "09:00", "12:00", "15:00",
                                         "18:00", "21:00", "00:00"]
        for x, s in ticks:
            assert f"{mdates.num2date(x, tz=dtz.gettz(tz)):%H:%M}" == s
    finally:
        plt.close(fig)


def test_weighted_quantiles_follow_the_weights():
    y = np.array([[0.0], [10.0], [20.0]])
    med = figures.weighted_quantiles(y, np.array([1, 1, 1]) / 3, [0.5])
    assert med[0, 0] == pytest.approx(10.0)
    heavy = figures.weighted_quantiles(y, np.array([0.1, 0.1, 0.8]), [0.5])
    assert 15.0 < heavy[0, 0] <= 20.0  # between the midpoints of 10's and 20's weights
    q = figures.weighted_quantiles(y, np.array([0.8, 0.1, 0.1]), [0.05, 0.95])
    assert q[0, 0] == pytest.approx(0.0) and 10.0 < q[1, 0] <= 20.0
