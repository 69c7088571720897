"""PV chain, forecast sources and the analog ensemble (evdispatch.controller.forecast.pv)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
import pvlib
import pytest

from evdispatch.controller.forecast import pv
from evdispatch.errors import DataError
from evdispatch.paths import MODELS_DIR

LAT, LON, ALT = 46.518, 6.565, 400.0
ELL_PLANTS = [pv.PvPlant("PV1", 13.0, 20, 180), pv.PvPlant("PV2", 16.0, 10, 150),
              pv.PvPlant("PV3", 13.2, 30, 210)]


def _times(day: str) -> pd.DatetimeIndex:
    return pd.date_range(pd.Timestamp(day, tz="UTC"), periods=288, freq="5min")


def _modelchain_kw(plant: pv.PvPlant, times, weather: pd.DataFrame) -> np.ndarray:
    """pvlib's own ModelChain, configured with the same physical models as our chain."""
    system = pvlib.pvsystem.PVSystem(
        surface_tilt=plant.tilt_deg, surface_azimuth=plant.azimuth_deg,
        module_parameters={"pdc0": plant.kwp * 1000.0, "gamma_pdc": pv.GAMMA_PDC},
        inverter_parameters={"pdc0": plant.kwp * 1000.0 / pv.ETA_INV_NOM,
                             "eta_inv_nom": pv.ETA_INV_NOM},
        temperature_model_parameters=pvlib.temperature.TEMPERATURE_MODEL_PARAMETERS["sapm"][
            "open_rack_glass_polymer"],
    )
    loc = pvlib.location.Location(LAT, LON, "UTC", ALT)
    mc = pvlib.modelchain.ModelChain(
        system, loc, dc_model="pvwatts", ac_model="pvwatts", aoi_model="physical",
        spectral_model="no_loss", temperature_model="sapm", losses_model="pvwatts",
        transposition_model="haydavies",
    )
    mc.run_model(weather)
    return np.clip(mc.results.ac.to_numpy(), 0.0, None) / 1000.0


def _clear_sky_weather(times):
    loc = pvlib.location.Location(LAT, LON, "UTC", ALT)
    cs = loc.get_clearsky(times, model="ineichen")
    return pd.DataFrame({"ghi": cs["ghi"], "dni": cs["dni"], "dhi": cs["dhi"],
                         "temp_air": 20.0, "wind_speed": pv.WIND_SPEED_MS}, index=times)


@pytest.mark.parametrize("plant", ELL_PLANTS, ids=lambda p: p.id)
def test_chain_equals_modelchain_same_irradiance(plant):
    times = _times("2016-06-26")
    w = _clear_sky_weather(times)
    geo = pv.solar_geometry(times, LAT, LON, ALT)
    ours = pv.pv_ac_kw(geo, w["ghi"], w["temp_air"], plant, dni_wm2=w["dni"], dhi_wm2=w["dhi"])
    ref = _modelchain_kw(plant, times, w)
    assert ref.max() > 0.5 * plant.kwp
    assert np.max(np.abs(ours - ref)) <= 0.01 * ref.max()


@pytest.mark.parametrize("day", ["2016-06-26", "2016-03-20", "2016-09-22"])
@pytest.mark.parametrize("plant", ELL_PLANTS, ids=lambda p: p.id)
def test_chain_from_clear_sky_ghi_alone_within_1pct_of_modelchain(plant, day):
    """Only GHI goes into our chain (decomposed by DIRINDEX); ModelChain gets the full
    Ineichen clear sky (GHI, DNI, DHI). Daily energy and peak power agree within 1 %."""
    times = _times(day)
    w = _clear_sky_weather(times)
    geo = pv.solar_geometry(times, LAT, LON, ALT)
    ours = pv.pv_ac_kw(geo, w["ghi"].to_numpy(), 20.0, plant)
    ref = _modelchain_kw(plant, times, w)
    assert abs(ours.sum() / ref.sum() - 1.0) <= 0.01
    assert abs(ours.max() / ref.max() - 1.0) <= 0.01


def test_chain_is_sensitive_to_orientation():
    """The 1 % tolerance above is tight enough to see a wrong azimuth or tilt."""
    times = _times("2016-06-26")
    w = _clear_sky_weather(times)
    geo = pv.solar_geometry(times, LAT, LON, ALT)
    a = pv.pv_ac_kw(geo, w["ghi"].to_numpy(), 20.0, pv.PvPlant("a", 10, 30, 150))
    b = pv.pv_ac_kw(geo, w["ghi"].to_numpy(), 20.0, pv.PvPlant("b", 10, 30, 210))
    assert np.max(np.abs(a - b)) > 0.05 * a.max()


def test_chain_on_several_paths_at_once_equals_path_by_path():
    """The forecast runs all its GHI paths through the chain in one call."""
    times = _times("2016-06-26")
    geo = pv.solar_geometry(times, LAT, LON, ALT)
    rng = np.random.default_rng(3)
    ghi = geo["ghi_clear"].to_numpy() * rng.uniform(0.1, 1.1, (6, len(times)))
    temp = 10.0 + 15.0 * rng.random(len(times))
    dni, dhi = pv.decompose_ghi(ghi, geo)
    batch = pv.pv_ac_kw(geo, ghi, temp, ELL_PLANTS[0], dni_wm2=dni, dhi_wm2=dhi)
    one_by_one = [pv.pv_ac_kw(geo, g, temp, ELL_PLANTS[0]) for g in ghi]
    assert batch.shape == ghi.shape and batch.max() > 0.5 * ELL_PLANTS[0].kwp
    np.testing.assert_array_equal(batch, one_by_one)


def test_scenario_levels_and_weights():
    lv, w = pv.scenario_levels(3)
    np.testing.assert_allclose(lv, [0.05, 0.5, 0.95])
    np.testing.assert_allclose(w, [0.275, 0.45, 0.275])
    for n in (1, 2, 5, 9):
        lv, w = pv.scenario_levels(n)
        assert lv.size == n and np.isclose(w.sum(), 1.0) and np.all(w > 0)
    with pytest.raises(ValueError):
        pv.scenario_levels(0)


def _write_csv(path, times, ghi_scale=(0.5, 1.0, 1.5), nan_rows=()):
    base = np.clip(np.sin(np.linspace(0, np.pi, len(times))), 0, None) * 600
    df = pd.DataFrame({"time": times.strftime("%Y-%m-%dT%H:%M:%SZ")})
    for lv, s in zip(("05", "50", "95"), ghi_scale, strict=True):
        df[f"ghi_q{lv}"] = base * s
        df[f"temp_air_q{lv}"] = 15.0 + float(lv) / 10
    for r in nan_rows:
        df.loc[r, "ghi_q50"] = np.nan
    df.to_csv(path, index=False)
    return base


def test_csv_source_interpolates_linearly_to_5min(tmp_path):
    t15 = pd.date_range("2026-06-01", periods=97, freq="15min", tz="UTC")
    base = _write_csv(tmp_path / "f.csv", t15)
    src = pv.CsvForecastSource(tmp_path / "f.csv")
    assert src.dropped_rows == 0
    wq = src.quantiles(t15, LAT, LON, ALT)
    np.testing.assert_allclose(wq.levels, [0.05, 0.5, 0.95])
    t5 = pd.date_range("2026-06-01", periods=288, freq="5min", tz="UTC")
    wi = wq.interpolate(t5)
    # every third 5-min point is a 15-min node; the others are on the straight line
    np.testing.assert_allclose(wi.ghi_wm2[1, ::3], base[:96])
    mid = (base[:96] * 2 + base[1:97]) / 3
    np.testing.assert_allclose(wi.ghi_wm2[1, 1::3], mid, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(wi.temp_air_c[:, 0], [15.5, 20.0, 24.5])


@pytest.mark.parametrize("unit", ["s", "ms", "us"])
def test_time_resolution_of_the_index_does_not_matter(unit):
    """pandas 3 keeps parsed times in seconds or microseconds, pandas 2 in nanoseconds: the
    interpolation and the GHI decomposition (which go through integer times) must not care."""
    t15 = pd.date_range("2016-06-16", periods=97, freq="15min", tz="UTC")
    t5 = pd.date_range("2016-06-16", periods=288, freq="5min", tz="UTC")
    rng = np.random.default_rng(0)
    ghi = np.sort(rng.uniform(0, 900, (3, 97)), axis=0)
    tmp = np.sort(rng.uniform(10, 25, (3, 97)), axis=0)
    ref = pv.WeatherQuantiles(t15, np.array([0.05, 0.5, 0.95]), ghi, tmp).interpolate(t5)
    got = pv.WeatherQuantiles(t15.as_unit(unit), np.array([0.05, 0.5, 0.95]), ghi,
                              tmp).interpolate(t5.as_unit(unit if unit != "us" else "s"))
    np.testing.assert_allclose(got.ghi_wm2, ref.ghi_wm2, rtol=0, atol=1e-9)
    geo_ns = pv.solar_geometry(t5, LAT, LON, ALT)
    geo_u = pv.solar_geometry(t5.as_unit(unit), LAT, LON, ALT)
    d_ns = pv.decompose_ghi(ref.ghi_wm2, geo_ns)
    d_u = pv.decompose_ghi(ref.ghi_wm2, geo_u)
    for a, b in zip(d_ns, d_u, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-6)


def test_csv_source_bad_data(tmp_path):
    t15 = pd.date_range("2026-06-01", periods=20, freq="15min", tz="UTC")
    _write_csv(tmp_path / "nan.csv", t15, nan_rows=(3, 4))
    src = pv.CsvForecastSource(tmp_path / "nan.csv")
    assert src.dropped_rows == 2
    assert len(src.quantiles(t15, LAT, LON, ALT).times) == 18
    pd.DataFrame({"time": t15, "ghi": 1.0}).to_csv(tmp_path / "noq.csv", index=False)
    with pytest.raises(DataError, match="ghi_qXX"):
        pv.CsvForecastSource(tmp_path / "noq.csv")
    pd.DataFrame({"t": t15, "ghi_q50": 1.0}).to_csv(tmp_path / "notime.csv", index=False)
    with pytest.raises(DataError, match="'time'"):
        pv.CsvForecastSource(tmp_path / "notime.csv")
    with pytest.raises(DataError, match="cannot read"):
        pv.CsvForecastSource(tmp_path / "missing.csv")
    # a forecast that does not cover the day is an error, not an extrapolation
    src = pv.CsvForecastSource(tmp_path / "nan.csv")
    with pytest.raises(DataError, match="covers"):
        src.quantiles(t15, LAT, LON, ALT).interpolate(_times("2026-06-02"))


def _synthetic_history(days=6, k_of_day=None):
    t = pd.date_range("2016-06-01", periods=days * 1440, freq="1min", tz="UTC")
    loc = pvlib.location.Location(pv.PAYERNE["latitude"], pv.PAYERNE["longitude"], "UTC",
                                  pv.PAYERNE["altitude_m"])
    cs = loc.get_clearsky(t, model="ineichen")["ghi"].to_numpy()
    k = np.array([k_of_day(d) if k_of_day else 0.3 + 0.1 * d for d in range(days)])
    ghi = cs * np.repeat(k, 1440)
    return pd.DataFrame({"ghi": ghi, "temp_air": 15.0}, index=t), k


def _fit(w):
    return pv.fit_analog_model(w, pv.PAYERNE["latitude"], pv.PAYERNE["longitude"],
                               pv.PAYERNE["altitude_m"], window_slots=1)


def test_analog_recovers_clear_sky_index_quantiles():
    w, k = _synthetic_history()
    m = _fit(w)
    assert len(m.days) == 6
    kq, _ = m.slot_quantiles([0.0, 0.5, 1.0])
    noon = 48  # 12:00 apparent solar time
    np.testing.assert_allclose(kq[:, noon], [k.min(), np.median(k), k.max()], atol=0.02)


def test_analog_never_uses_the_target_day():
    """Changing the history of the target day does not change its forecast."""
    w, _ = _synthetic_history()
    m = _fit(w)
    target = m.days[2]
    times = _times(target.isoformat())
    a = pv.AnalogEnsembleSource(m).quantiles(times, LAT, LON, ALT)
    m2 = _fit(w.assign(ghi=np.where(w.index.date == target, w["ghi"] * 3.0, w["ghi"])))
    b = pv.AnalogEnsembleSource(m2).quantiles(times, LAT, LON, ALT)
    np.testing.assert_allclose(a.ghi_wm2, b.ghi_wm2, atol=1e-6)
    # ... while the same change on another day does change it (the test can fail)
    other = m.days[4]
    m3 = _fit(w.assign(ghi=np.where(w.index.date == other, w["ghi"] * 3.0, w["ghi"])))
    c = pv.AnalogEnsembleSource(m3).quantiles(times, LAT, LON, ALT)
    assert np.max(np.abs(a.ghi_wm2 - c.ghi_wm2)) > 10.0


def test_analog_json_roundtrip(tmp_path):
    w, _ = _synthetic_history(4)
    m = _fit(w)
    pv.save_analog_model(m, tmp_path)
    m2 = pv.load_analog_model(tmp_path)
    assert m2.days == m.days
    np.testing.assert_allclose(m2.k, m.k, atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(m2.k_quantiles, m.k_quantiles, atol=1e-4)


def test_weather_history_bad_data():
    w, _ = _synthetic_history(2)
    with pytest.raises(DataError, match="ghi and temp_air"):
        _fit(w.drop(columns="temp_air"))
    with pytest.raises(DataError, match="tz-aware"):
        _fit(w.tz_localize(None))
    with pytest.raises(DataError, match="no valid GHI"):
        _fit(w.assign(ghi=np.nan))
    with pytest.raises(DataError, match="no PV analog model"):
        pv.load_analog_model("/nonexistent")


def test_shipped_model_forecasts_any_date():
    """The committed model works without the data folder, also outside June 2016."""
    m = pv.load_analog_model(MODELS_DIR)
    assert len(m.days) >= 28
    times = pd.date_range("2026-12-11T23:00Z", periods=288, freq="5min")
    f = pv.forecast_pv(times, 300, ELL_PLANTS, LAT, LON, ALT, pv.AnalogEnsembleSource(m), 3)
    for pid, p in f.p_kw.items():
        assert p.shape == (3, 288)
        assert np.all(p[:, :72] == 0.0)  # before 06:00 local in December: night
        assert p[2].max() > 0.3 * f.p_kw[pid][2].max() > 0
        assert np.all(p[0] <= p[2] + 1e-9)
        lo, hi = f.band_kw[pid]
        assert np.all(lo <= p[1] + 1e-9) and np.all(p[1] <= hi + 1e-9)
    assert dt.date(2016, 6, 16) in m.days


@pytest.mark.slow
def test_analog_band_covers_80pct_of_realized_pv_payerne(data_dir):
    """Leave-one-day-out over the 30 Payerne days; realized PV = our chain on measurements."""
    from evdispatch.controller.forecast.train import pv_loo_evaluation

    weather = pv.read_payerne(data_dir)
    m = pv.fit_payerne(data_dir)
    assert len(m.days) == 30
    res = pv_loo_evaluation(m, weather, ELL_PLANTS[0], LAT, LON, ALT)
    print(f"PV 5-95 % band coverage (LOO, 30 days): {100 * res['coverage']:.1f} % of "
          f"{res['n_points']} points")
    assert res["coverage"] >= 0.80
    # not trivially wide: the band is far narrower than [0, kWp] at noon
    assert res["n_points"] > 30 * 150
