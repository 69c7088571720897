"""Day-type load model (evdispatch.controller.forecast.load)."""

from __future__ import annotations

import datetime as dt
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pytest

from evdispatch.controller.forecast import load as L
from evdispatch.errors import DataError

TZ = ZoneInfo("Europe/Zurich")

#: Tolerances of the scenario statistics against the history (4000 draws):
MEAN_TOL_PU = 0.03   # max over the 96 steps of |mean(samples) - type mean| [pu of peak]
LAG1_TOL = 0.10      # |mean lag-1 autocorrelation (samples) - (history)|


def lag1(x: np.ndarray) -> float:
    """Mean over steps of the across-days correlation of step t and t+1 (P block)."""
    a, b = x[:, : L.STEPS - 1], x[:, 1 : L.STEPS]
    a, b = a - a.mean(0), b - b.mean(0)
    den = np.sqrt((a * a).sum(0) * (b * b).sum(0))
    ok = den > 0
    return float(np.mean((a * b).sum(0)[ok] / den[ok]))


def test_day_types():
    assert [L.day_type(dt.date(2016, 6, d)) for d in range(13, 20)] == [
        "mon-thu", "mon-thu", "mon-thu", "mon-thu", "fri", "sat", "sun"]


@pytest.mark.parametrize("day,n", [(dt.date(2026, 6, 16), 288), (dt.date(2026, 3, 29), 276),
                                   (dt.date(2026, 10, 25), 300)])
def test_local_day_times(day, n):
    t = L.local_day_times(day, TZ, 300)
    assert len(t) == n and str(t.tz) == "UTC"
    assert t[0].tz_convert(TZ).date() == day and t[0].tz_convert(TZ).hour == 0
    assert (t[-1] + pd.Timedelta("5min")).tz_convert(TZ).date() == day + dt.timedelta(days=1)


def _synthetic_days(n_days=300, rho=0.9, seed=1):
    """Days with a known mean and AR(1) deviations (P and Q)."""
    rng = np.random.default_rng(seed)
    t = np.arange(L.STEPS)
    mean_p = 0.3 + 0.5 * np.exp(-((t - 50) / 15.0) ** 2)
    mean_q = 0.1 + 0.1 * np.exp(-((t - 50) / 15.0) ** 2)
    e = np.zeros((n_days, 2, L.STEPS))
    xi = rng.standard_normal(e.shape)
    e[:, :, 0] = xi[:, :, 0]
    for k in range(1, L.STEPS):
        e[:, :, k] = rho * e[:, :, k - 1] + np.sqrt(1 - rho**2) * xi[:, :, k]
    level = rng.standard_normal((n_days, 1)) * 0.05
    p = mean_p + 0.05 * e[:, 0] + level
    q = mean_q + 0.02 * e[:, 1]
    start = dt.date(2016, 1, 1)
    idx = [start + dt.timedelta(days=i) for i in range(n_days)]
    cols = [f"p{i}" for i in range(L.STEPS)] + [f"q{i}" for i in range(L.STEPS)]
    return pd.DataFrame(np.hstack([p, q]), index=idx, columns=cols), mean_p


def test_gaussian_recovers_known_mean_and_lag1():
    days, mean_p = _synthetic_days()
    gm = L.fit_gaussian(days.to_numpy(), list(days.index))
    x = gm.sample(4000, np.random.default_rng(0))
    assert np.max(np.abs(x[:, : L.STEPS].mean(0) - mean_p)) < MEAN_TOL_PU
    assert abs(lag1(x) - lag1(days.to_numpy())) < LAG1_TOL
    # the marginal variances are exactly the sample variances
    np.testing.assert_allclose(gm.std**2, days.to_numpy().var(0, ddof=1), rtol=1e-6)
    # positive definite although n_days < 192 would make the sample covariance singular
    gm_small = L.fit_gaussian(days.to_numpy()[:50])
    assert np.linalg.eigvalsh(gm_small.covariance()).min() > 0
    assert gm_small.rank <= 49


def test_white_residual_would_fail_the_lag1_tolerance():
    """The AR(1) residual is what keeps the lag-1 correlation: without it the test fails."""
    days, _ = _synthetic_days(n_days=60, rho=0.97)
    gm = L.fit_gaussian(days.to_numpy(), variance_kept=0.5)
    hist = lag1(days.to_numpy())
    ok = lag1(gm.sample(4000, np.random.default_rng(0)))
    gm.rho[:] = 0.0
    white = lag1(gm.sample(4000, np.random.default_rng(0)))
    assert abs(ok - hist) < LAG1_TOL < abs(white - hist)


def test_model_json_roundtrip(tmp_path):
    days, _ = _synthetic_days(n_days=40)
    m = L.fit_load_model("X", "simbench:Z", days)
    L.save_load_model(m, tmp_path)
    m2 = L.load_load_model(tmp_path, "X")
    assert set(m2.types) == set(L.DAY_TYPES)
    for k in L.DAY_TYPES:
        np.testing.assert_allclose(m2.types[k].mean, m.types[k].mean, atol=1e-6)
        np.testing.assert_allclose(m2.types[k].std, m.types[k].std, atol=1e-4)
        assert m2.types[k].dates == m.types[k].dates
    with pytest.raises(DataError, match="run `evdispatch train`"):
        L.load_load_model(tmp_path, "nope")


def test_forecast_load_scales_and_dst(tmp_path):
    days, mean_p = _synthetic_days(n_days=60)
    m = L.fit_load_model("X", "simbench:Z", days)
    cfg = type("C", (), {"id": "X", "p_peak_kw": 20.0, "q_peak_kvar": None})()
    day = dt.date(2026, 3, 29)
    times = L.local_day_times(day, TZ, 300)
    f = L.forecast_load(m, cfg, day, times, TZ, 300, 7, np.random.default_rng(0))
    assert f.p_kw.shape == (7, 276) and f.q_kvar.shape == (7, 276)
    assert np.isclose(f.weights.sum(), 1.0)
    assert np.all(f.p_kw >= 0)
    # the mean at local noon (wall time 12:00 -> step 48) is mean_p * p_peak
    t_local = (times + pd.Timedelta("150s")).tz_convert(TZ)
    k = int(np.flatnonzero((t_local.hour == 12) & (t_local.minute == 2))[0])
    expect = np.interp(12 * 60 + 2.5, np.arange(96) * 15 + 7.5,
                       m.types["sun"].mean[: L.STEPS]) * 20.0
    assert f.mean_p_kw[k] == pytest.approx(expect)
    assert np.all(f.band_p_kw[0] <= f.mean_p_kw + 1e-9)
    cfg_q = type("C", (), {"id": "X", "p_peak_kw": 20.0, "q_peak_kvar": 4.0})()
    fq = L.forecast_load(m, cfg_q, day, times, TZ, 300, 3, np.random.default_rng(0))
    assert fq.mean_q_kvar.max() <= 4.0 + 1e-9


def test_bad_data(tmp_path):
    days, _ = _synthetic_days(n_days=60)
    # an empty day type -> DataError naming it
    only_weekdays = days[[d.weekday() < 5 for d in days.index]]
    with pytest.raises(DataError, match="day type sat: 0 day"):
        L.fit_load_model("X", "simbench:Z", only_weekdays)
    with pytest.raises(DataError, match="simbench:<profile>"):
        L.parse_history("G1-A")
    # NaN rows: the day is dropped and counted
    t = pd.date_range("2016-01-01", periods=96 * 3, freq="15min")
    df = pd.DataFrame({"time": t.strftime("%d.%m.%Y %H:%M"), "p": 0.5, "q": 0.1})
    df.loc[100, "p"] = np.nan
    df = df.drop(index=200)  # a missing step
    out, dropped = L.daily_matrix(df)
    assert dropped == 2 and len(out) == 1
    with pytest.raises(DataError, match="no complete day"):
        L.daily_matrix(df.assign(p=np.nan))
    with pytest.raises(DataError, match="needs columns"):
        L.daily_matrix(df.drop(columns="q"))
    # missing profile columns in the file -> the known profiles are listed
    path = tmp_path / "lp.csv"
    pd.DataFrame({"time": df["time"], "H0-A_pload": 1.0, "H0-A_qload": 0.0}).to_csv(
        path, index=False)
    with pytest.raises(DataError, match=r"missing columns.*H0-A"):
        L.read_simbench_profile(path, "G1-A")
    with pytest.raises(DataError, match="not found"):
        L.read_simbench_profile(tmp_path / "nope.csv", "G1-A")
    with pytest.raises(DataError, match="NaN"):
        L.fit_gaussian(np.full((3, 4), np.nan))


@pytest.fixture(scope="module")
def simbench(data_dir):
    return {p: L.read_simbench_profile(data_dir / L.SIMBENCH_FILE, p) for p in ("G1-A", "G1-B")}


@pytest.mark.parametrize("profile", ["G1-A", "G1-B"])
def test_real_scenarios_reproduce_mean_and_lag1(simbench, profile):
    days, dropped = simbench[profile]
    assert dropped <= 2 and len(days) >= 360
    m = L.fit_load_model("X", f"simbench:{profile}", days, dropped)
    rng = np.random.default_rng(0)
    for dtp, gm in m.types.items():
        assert len(gm.dates) >= 50
        hist = days.loc[gm.dates].to_numpy()
        x = gm.sample(4000, rng)
        err = np.max(np.abs(x[:, : L.STEPS].mean(0) - hist[:, : L.STEPS].mean(0)))
        d_lag = lag1(x) - lag1(hist)
        print(f"{profile} {dtp}: rank {gm.rank}, mean err {err:.4f} pu, lag-1 hist "
              f"{lag1(hist):.3f} samples {lag1(x):.3f}")
        assert err < MEAN_TOL_PU
        assert abs(d_lag) < LAG1_TOL


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["G1-A", "G1-B"])
def test_real_band_covers_held_out_days(simbench, profile):
    """Leave-one-out: every 4th day of the year is held out of its fit; its 15-min P points
    are checked against the 5-95 % band of the fitted Gaussian."""
    days, _ = simbench[profile]
    inside = total = 0
    for d in days.index[::4]:
        gm = L.fit_load_model("X", "s", days, exclude=[d]).type_model(d)
        assert d not in gm.dates
        x = days.loc[d].to_numpy()[: L.STEPS]
        lo = np.clip(gm.mean[: L.STEPS] - 1.6449 * gm.std[: L.STEPS], 0, None)
        hi = gm.mean[: L.STEPS] + 1.6449 * gm.std[: L.STEPS]
        inside += int(((x >= lo) & (x <= hi)).sum())
        total += x.size
    print(f"{profile}: 5-95 % band covers {100 * inside / total:.1f} % of held-out points")
    assert inside / total >= 0.80
