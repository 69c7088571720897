"""Short-term forecast: the residual blend and its error against persistence on held-out days."""

from __future__ import annotations

import datetime as dt
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from evdispatch.controller.realtime.shortterm import (
    Baseline,
    ShortTermForecaster,
    baseline_from_scenarios,
    blend,
    uncontrollable_now,
)
from evdispatch.controller.realtime.types import GridEstimate

T0 = dt.datetime(2016, 6, 16, 0, 0, tzinfo=dt.UTC)


def test_blend_starts_at_the_measurement_and_returns_to_the_baseline():
    x_now, b_now = np.array([10.0, -5.0]), np.array([4.0, -1.0])
    ahead = np.array([[4.0, -1.0], [6.0, 0.0], [6.0, 0.0]])
    out = blend(x_now, b_now, ahead, [0.0, 1800.0, 1e6], tau_s=1800.0)
    assert out[0] == pytest.approx(x_now)
    assert out[1] == pytest.approx(ahead[1] + (x_now - b_now) * np.exp(-1.0))
    assert out[2] == pytest.approx(ahead[2])
    # tau = inf keeps the residual: persistence of the deviation from the baseline
    assert blend(x_now, b_now, ahead, [0, 60, 120], np.inf)[2] == pytest.approx(
        ahead[2] + x_now - b_now)


def test_forecaster_without_baseline_is_persistence():
    f = ShortTermForecaster(horizon_s=3600.0, step_s=600.0)
    fc = f.forecast(T0, [1.0, 2.0, 3.0], [0.0, 0.5, 0.0])
    assert fc.offsets_s.tolist() == [0, 600, 1200, 1800, 2400, 3000, 3600]
    assert np.all(fc.p_kw == np.array([1.0, 2.0, 3.0]))
    assert fc.method == "persistence"


def test_forecaster_follows_the_baseline_shape():
    # baseline ramps 1 kW per 5-min slot on bus 1
    n = 288
    p = np.zeros((n, 2))
    p[:, 1] = np.arange(n, dtype=float)
    base = Baseline(T0, 300.0, p, np.zeros((n, 2)))
    f = ShortTermForecaster(base, horizon_s=3600.0, step_s=300.0, tau_s=1800.0)
    t = T0 + dt.timedelta(seconds=10 * 300 + 150)  # mid-slot 10: baseline 10 kW
    fc = f.forecast(t, [0.0, 13.0], [0.0, 0.0])
    assert fc.p_kw[0, 1] == pytest.approx(13.0)
    expected = (10.0 + 12.0) + 3.0 * np.exp(-3600.0 / 1800.0)
    assert fc.p_kw[-1, 1] == pytest.approx(expected)
    lo, _ = fc.mean_over(0.0, 3600.0)
    assert fc.p_kw[:, 1].min() < lo[1] < fc.p_kw[:, 1].max()


def test_baseline_is_the_weighted_median_of_the_scenarios():
    times = pd.date_range(T0, periods=3, freq="5min")
    p = np.array([[[1.0]] * 3, [[5.0]] * 3, [[9.0]] * 3])  # (S=3, T=3, n=1)
    scen = SimpleNamespace(times=times, dt_s=300.0, p_kw=p, q_kvar=-p,
                           weights=np.array([0.2, 0.2, 0.6]))
    base = baseline_from_scenarios(scen)
    assert base.p_kw[:, 0].tolist() == [9.0, 9.0, 9.0]
    assert base.q_kvar[:, 0].tolist() == [-9.0, -9.0, -9.0]
    scen.weights = np.array([0.3, 0.4, 0.3])
    assert baseline_from_scenarios(scen).p_kw[0, 0] == 5.0


def test_uncontrollable_now_removes_the_device_meters(ell_net):
    n = ell_net.n_bus
    p = np.arange(n, dtype=float)
    est = GridEstimate(t=T0, bus_ids=list(ell_net.bus_ids), v=np.ones(n, complex), p_kw=p,
                       q_kvar=np.zeros(n), p_gcp_kw=0.0, q_gcp_kvar=0.0, i_a=np.zeros(1),
                       residual=0.0, dof=0)
    pu, qu = uncontrollable_now(est, ell_net, {"BESS1": (5.0, 1.0), "EVCS1": (3.0, 0.0)})
    k = ell_net.resource_bus
    assert pu[k["BESS1"]] == p[k["BESS1"]] - 5.0 and qu[k["BESS1"]] == -1.0
    assert pu[k["EVCS1"]] == p[k["EVCS1"]] - 3.0
    assert pu[ell_net.slack] == 0.0


@pytest.mark.slow
def test_blend_beats_persistence_on_held_out_days(ell_cfg, data_dir):
    from benchmarks.shortterm import HELD_OUT, DaySeries, mae_table
    from evdispatch.controller.realtime.shortterm import DEFAULT_TAU_S

    days = [HELD_OUT[0], HELD_OUT[4], HELD_OUT[10]]  # 16, 20 and 26 June 2016
    series = DaySeries(ell_cfg, data_dir, exclude=HELD_OUT)
    mae = mae_table(series, days, DEFAULT_TAU_S)
    # an hour ahead the day-ahead shape (office hours, the sun) beats the last value
    assert mae["blend"][-1] < 0.9 * mae["persistence"][-1]
    # a few minutes ahead the blend is persistence
    assert mae["blend"][0] <= 1.05 * mae["persistence"][0]
