"""Day-ahead PV power scenarios: weather quantile forecasts through a pvlib model chain.

Tool chain (paper Part I, Sec. III-A, "PV generation"):

1. A forecast source delivers quantile forecasts of the global horizontal irradiance (GHI)
   and the air temperature at 15 min (5, 50 and 95 % or any other levels).
2. They are interpolated linearly to the 5-min slot mid-points.
3. Each quantile path goes through a physical model chain per plant (pvlib): solar position
   (NREL SPA), decomposition of GHI into DNI/DHI (DIRINDEX, the clear-sky-aware DIRINT model,
   because the clear-sky irradiance is known), transposition to the plant's tilt and azimuth
   (Hay-Davies), incidence-angle modifier (physical, glass cover), SAPM cell temperature
   (open-rack glass/polymer), PVWatts DC with the plant's kWp, PVWatts system losses and the
   PVWatts inverter.

Forecast sources (one interface, :class:`ForecastSource`):

- :class:`CsvForecastSource`: a provider's file with columns ``time`` (ISO time stamps, UTC
  unless an offset is given) and ``ghi_qXX`` / ``temp_air_qXX`` [W/m^2, degC] for levels XX in
  percent, e.g. ``ghi_q05, ghi_q50, ghi_q95, temp_air_q05, temp_air_q50, temp_air_q95``.
  ``temp_air`` columns are optional (20 degC when absent); a single ``temp_air`` column is
  used for every level.
- :class:`AnalogEnsembleSource`: a built-in provider. From a GHI history (BSRN Payerne, June
  2016) it stores the clear-sky index ``k = GHI / GHI_clear`` of every history day at 5 min by
  apparent solar time; the forecast for a day takes, for each 15-min solar-time slot, the
  quantiles of ``k`` pooled over the neighbouring slots of all history days EXCEPT the target
  day (leave-one-day-out), times the clear-sky GHI of the target site and date (Ineichen with
  climatological Linke turbidity). For a date outside the history the same time-of-day
  quantiles apply with the clear sky of that date. Its parameters ship in
  ``config/models/pv-analog.json``.

Scenarios are comonotonic quantile paths (the same level at every time step and for every
plant of the site): ``N`` levels spread over [0.05, 0.95]; the weight of a level is the
probability mass between the mid-points to its neighbours (so 5/50/95 % get 0.275/0.45/0.275).
Every path uses the median air temperature (see :func:`forecast_pv`); the generation band is
the image of the 5-95 % GHI interval (min/max over 19 levels), because the chain is not
monotone in GHI at low sun.

Measured (tests): from clear-sky GHI alone our chain is within 1 % of pvlib's ModelChain fed
with the full Ineichen clear sky (daily energy and peak, three ELL plants, three seasons);
the analog band covers 83.9 % of the realized 5-min PV of PV1 over the 30 Payerne days
(leave-one-day-out).
"""

from __future__ import annotations

import datetime as _dt
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import pandas as pd
import pvlib

from evdispatch.errors import DataError

#: PVWatts temperature coefficient of the DC power [1/degC].
GAMMA_PDC = -0.004
#: PVWatts nominal inverter efficiency [-].
ETA_INV_NOM = 0.96
#: Wind speed used by the cell-temperature model when no forecast exists [m/s].
WIND_SPEED_MS = 1.0
#: Air temperature used when a source has none [degC].
TEMP_AIR_DEFAULT_C = 20.0
#: Clear-sky index kept in [0, K_MAX]; the index is only taken with the sun this high.
K_MAX = 1.6
MIN_ELEVATION_DEG = 5.0
_SAPM = pvlib.temperature.TEMPERATURE_MODEL_PARAMETERS["sapm"]["open_rack_glass_polymer"]
_QCOL = re.compile(r"^(ghi|temp_air)_q(\d{1,2}(?:\.\d+)?)$")


# --------------------------------------------------------------------------- model chain


@dataclass(frozen=True)
class PvPlant:
    """A PV plant as the model chain needs it.

    Parameters
    ----------
    id : str
    kwp : float
        DC nameplate power at STC [kWp].
    tilt_deg, azimuth_deg : float
        Surface tilt from horizontal and azimuth (180 = south) [deg].
    """

    id: str
    kwp: float
    tilt_deg: float = 20.0
    azimuth_deg: float = 180.0

    @classmethod
    def from_config(cls, pv_cfg) -> PvPlant:
        return cls(pv_cfg.id, float(pv_cfg.kwp), float(pv_cfg.tilt_deg), float(pv_cfg.azimuth_deg))


def system_losses_pct() -> float:
    """PVWatts default system losses (soiling, shading, mismatch, wiring, ...) [%]."""
    return float(pvlib.pvsystem.pvwatts_losses())


def solar_geometry(times: pd.DatetimeIndex, latitude: float, longitude: float,
                   altitude_m: float) -> pd.DataFrame:
    """Solar position and clear-sky irradiance at the given instants.

    Returns
    -------
    DataFrame indexed by ``times`` with columns apparent_zenith, zenith, azimuth [deg],
    ghi_clear, dni_clear, dhi_clear [W/m^2], dni_extra [W/m^2].
    """
    loc = pvlib.location.Location(latitude, longitude, "UTC", altitude_m)
    sp = loc.get_solarposition(times)
    cs = loc.get_clearsky(times, model="ineichen", solar_position=sp)
    return pd.DataFrame(
        {
            "apparent_zenith": sp["apparent_zenith"].to_numpy(),
            "zenith": sp["zenith"].to_numpy(),
            "azimuth": sp["azimuth"].to_numpy(),
            "ghi_clear": cs["ghi"].to_numpy(),
            "dni_clear": cs["dni"].to_numpy(),
            "dhi_clear": cs["dhi"].to_numpy(),
            "dni_extra": pvlib.irradiance.get_extra_radiation(times).to_numpy(),
        },
        index=times,
    )


def decompose_ghi(ghi_wm2, geometry: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Split GHI into DNI and DHI with DIRINDEX (clear-sky-aware DIRINT, no time-variability
    term, so every instant is decomposed on its own and smooth forecast paths and measured
    series are treated alike).

    Parameters
    ----------
    ghi_wm2 : array (T,) or (L, T)
        Global horizontal irradiance [W/m^2]; several paths over the same instants at once.
    geometry : DataFrame
        From :func:`solar_geometry` for the T instants.

    Returns
    -------
    dni_wm2, dhi_wm2 : arrays shaped like ``ghi_wm2`` [W/m^2], non-negative,
    DHI + DNI cos(zenith) = GHI.
    """
    ghi = np.clip(np.nan_to_num(np.asarray(ghi_wm2, dtype=float)), 0.0, None)
    shape = ghi.shape
    g2 = ghi.reshape(-1, shape[-1])
    n = g2.shape[0]
    # (integers in ns: pandas 3 keeps times in microseconds or seconds as parsed)
    idx = pd.DatetimeIndex(np.tile(geometry.index.as_unit("ns").asi8, n)).tz_localize("UTC")
    rep = {c: np.tile(geometry[c].to_numpy(), n) for c in ("ghi_clear", "dni_clear",
                                                           "apparent_zenith", "zenith")}
    dni = pvlib.irradiance.dirindex(
        pd.Series(g2.ravel(), index=idx),
        pd.Series(rep["ghi_clear"], index=idx),
        pd.Series(rep["dni_clear"], index=idx),
        pd.Series(rep["apparent_zenith"], index=idx),
        idx,
        use_delta_kt_prime=False,
    ).to_numpy()
    g = g2.ravel()
    cosz = np.cos(np.radians(rep["zenith"]))
    dni = np.where(np.isfinite(dni) & (cosz > 0.0), np.clip(dni, 0.0, None), 0.0)
    dni = np.minimum(dni, np.where(cosz > 0.0, g / np.maximum(cosz, 1e-6), 0.0))
    dhi = np.clip(g - dni * cosz, 0.0, None)
    return dni.reshape(shape), dhi.reshape(shape)


def pv_ac_kw(
    geometry: pd.DataFrame,
    ghi_wm2,
    temp_air_c,
    plant: PvPlant,
    *,
    dni_wm2=None,
    dhi_wm2=None,
    wind_speed_ms: float = WIND_SPEED_MS,
    losses_pct: float | None = None,
    gamma_pdc: float = GAMMA_PDC,
    eta_inv_nom: float = ETA_INV_NOM,
) -> np.ndarray:
    """AC power of one plant from GHI and air temperature (pvlib model chain).

    Parameters
    ----------
    geometry : DataFrame
        Solar geometry of the instants (:func:`solar_geometry`).
    ghi_wm2 : array (T,) or (L, T)
        Global horizontal irradiance [W/m^2]; several paths over the same instants at once.
    temp_air_c : array (T,) or float
        Air temperature [degC].
    plant : PvPlant
    dni_wm2, dhi_wm2 : arrays shaped like ``ghi_wm2``, optional
        Direct normal and diffuse horizontal irradiance [W/m^2]; decomposed from GHI when
        not given.
    wind_speed_ms : float
        Wind speed for the cell temperature [m/s].
    losses_pct : float, optional
        System losses [%]; PVWatts defaults (:func:`system_losses_pct`) when None.

    Returns
    -------
    p_ac_kw : array shaped like ``ghi_wm2``
        AC power delivered, >= 0 [kW] (generation; the caller applies the load sign).
    """
    ghi = np.clip(np.nan_to_num(np.asarray(ghi_wm2, dtype=float)), 0.0, None)
    if dni_wm2 is None or dhi_wm2 is None:
        dni, dhi = decompose_ghi(ghi, geometry)
    else:
        dni, dhi = np.asarray(dni_wm2, dtype=float), np.asarray(dhi_wm2, dtype=float)
    tilt, azim = plant.tilt_deg, plant.azimuth_deg
    zen, az = geometry["apparent_zenith"].to_numpy(), geometry["azimuth"].to_numpy()
    poa = pvlib.irradiance.get_total_irradiance(
        tilt, azim, zen, az, dni, ghi, dhi,
        dni_extra=geometry["dni_extra"].to_numpy(), model="haydavies",
    )
    aoi = pvlib.irradiance.aoi(tilt, azim, zen, az)
    iam = pvlib.iam.physical(aoi)
    eff = np.nan_to_num(np.asarray(poa["poa_direct"]) * iam + np.asarray(poa["poa_diffuse"]))
    eff = np.clip(eff, 0.0, None)
    t_cell = pvlib.temperature.sapm_cell(
        np.asarray(poa["poa_global"]), temp_air_c, wind_speed_ms, **_SAPM
    )
    pdc0_w = plant.kwp * 1000.0
    pdc = pvlib.pvsystem.pvwatts_dc(eff, t_cell, pdc0_w, gamma_pdc)
    loss = system_losses_pct() if losses_pct is None else float(losses_pct)
    pdc = np.asarray(pdc) * (1.0 - loss / 100.0)
    pac = pvlib.inverter.pvwatts(pdc, pdc0_w / eta_inv_nom, eta_inv_nom)
    return np.clip(np.nan_to_num(np.asarray(pac, dtype=float)), 0.0, None) / 1000.0


# --------------------------------------------------------------------------- quantile forecasts


@dataclass
class WeatherQuantiles:
    """Quantile forecasts of GHI and air temperature at the provider's resolution.

    Attributes
    ----------
    times : DatetimeIndex (UTC)
        Instants of the values.
    levels : array (L,)
        Quantile levels in (0, 1), increasing.
    ghi_wm2 : array (L, T)
        GHI quantiles [W/m^2] (non-decreasing along L).
    temp_air_c : array (L, T)
        Air temperature quantiles [degC].
    """

    times: pd.DatetimeIndex
    levels: np.ndarray
    ghi_wm2: np.ndarray
    temp_air_c: np.ndarray

    def at_levels(self, levels) -> tuple[np.ndarray, np.ndarray]:
        """GHI and temperature paths at other levels (linear in the level, clipped to range)."""
        lv = np.clip(np.asarray(levels, dtype=float), self.levels[0], self.levels[-1])
        ghi = np.array([np.interp(lv, self.levels, col) for col in self.ghi_wm2.T]).T
        tmp = np.array([np.interp(lv, self.levels, col) for col in self.temp_air_c.T]).T
        return ghi.reshape(len(lv), -1), tmp.reshape(len(lv), -1)

    def interpolate(self, times: pd.DatetimeIndex) -> WeatherQuantiles:
        """Linear interpolation in time to other instants (e.g. 15 min -> 5 min)."""
        x = self.times.as_unit("ns").asi8.astype(float)  # one unit for both (pandas 3)
        xi = pd.DatetimeIndex(times).as_unit("ns").asi8.astype(float)
        if len(x) < 2 or xi.min() < x.min() - 9e11 or xi.max() > x.max() + 9e11:
            raise DataError(
                f"PV forecast covers {self.times.min()}..{self.times.max()}, "
                f"not the requested {times.min()}..{times.max()}"
            )
        ghi = np.array([np.interp(xi, x, row) for row in self.ghi_wm2])
        tmp = np.array([np.interp(xi, x, row) for row in self.temp_air_c])
        return WeatherQuantiles(pd.DatetimeIndex(times), self.levels.copy(), ghi, tmp)


class ForecastSource(Protocol):
    """Anything that delivers weather quantile forecasts for the instants of a day."""

    def quantiles(self, times: pd.DatetimeIndex, latitude: float, longitude: float,
                  altitude_m: float) -> WeatherQuantiles: ...


def _level_of(text: str) -> float:
    return float(text) / 100.0


class CsvForecastSource:
    """A provider's quantile forecast file (see module docstring for the columns).

    Rows with a NaN GHI are dropped and counted in ``dropped_rows``; a missing ``time`` or
    ``ghi_qXX`` column, unparsable times or fewer than two rows raise :class:`DataError`.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.dropped_rows = 0
        self._data = self._read()

    def _read(self) -> WeatherQuantiles:
        try:
            df = pd.read_csv(self.path)
        except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
            raise DataError(f"cannot read PV forecast {self.path}: {exc}") from exc
        if "time" not in df.columns:
            raise DataError(f"{self.path}: no 'time' column (columns: {list(df.columns)})")
        ghi_cols = {}
        tmp_cols = {}
        for col in df.columns:
            m = _QCOL.match(col)
            if m:
                (ghi_cols if m.group(1) == "ghi" else tmp_cols)[_level_of(m.group(2))] = col
        if not ghi_cols:
            raise DataError(f"{self.path}: no GHI quantile columns 'ghi_qXX' (e.g. ghi_q50)")
        try:
            times = pd.to_datetime(df["time"], utc=True)
        except (ValueError, TypeError) as exc:
            raise DataError(f"{self.path}: unparsable 'time' values: {exc}") from exc
        levels = np.array(sorted(ghi_cols))
        ghi = df[[ghi_cols[lv] for lv in levels]].to_numpy(dtype=float).T
        if tmp_cols:
            tl = np.array(sorted(tmp_cols))
            tv = df[[tmp_cols[lv] for lv in tl]].to_numpy(dtype=float).T
            tmp = np.array([np.interp(levels, tl, col) for col in tv.T]).T
        elif "temp_air" in df.columns:
            tmp = np.tile(df["temp_air"].to_numpy(dtype=float), (len(levels), 1))
        else:
            tmp = np.full_like(ghi, TEMP_AIR_DEFAULT_C)
        ok = np.isfinite(ghi).all(axis=0) & times.notna().to_numpy()
        self.dropped_rows = int((~ok).sum())
        tmp = np.where(np.isfinite(tmp), tmp, TEMP_AIR_DEFAULT_C)
        if ok.sum() < 2:
            raise DataError(f"{self.path}: fewer than two valid forecast rows")
        t_ok = pd.DatetimeIndex(times[ok])
        order = np.argsort(t_ok.asi8)
        ghi = np.sort(np.clip(ghi[:, ok][:, order], 0.0, None), axis=0)
        tmp = np.sort(tmp[:, ok][:, order], axis=0)
        return WeatherQuantiles(t_ok[order], levels, ghi, tmp)

    def quantiles(self, times, latitude, longitude, altitude_m) -> WeatherQuantiles:
        return self._data


# --------------------------------------------------------------------------- analog ensemble


def apparent_solar_minutes(times: pd.DatetimeIndex, longitude: float) -> np.ndarray:
    """Apparent solar time of day [min in 0..1440) at a longitude (equation of time, Spencer)."""
    t = pd.DatetimeIndex(times).tz_convert("UTC")
    utc_min = t.hour.to_numpy() * 60.0 + t.minute.to_numpy() + t.second.to_numpy() / 60.0
    eot = pvlib.solarposition.equation_of_time_spencer71(t.day_of_year.to_numpy())
    return np.mod(utc_min + 4.0 * longitude + np.asarray(eot), 1440.0)


@dataclass
class AnalogModel:
    """History of the clear-sky index by apparent solar time, and its quantiles.

    Attributes
    ----------
    station : dict
        name, latitude, longitude, altitude_m of the history station.
    days : list[date]
        History days (UTC dates).
    k : array (n_days, 288)
        5-min mean clear-sky index per day and solar-time slot (NaN at night/low sun).
    temp_air_c : array (n_days, 288)
        5-min mean air temperature [degC].
    levels : array (L,)
        Quantile levels of ``k_quantiles``.
    k_quantiles : array (L, 96)
        Quantiles of k per 15-min solar-time slot over ALL days (for dates outside history).
    window_slots : int
        Neighbouring 15-min slots pooled on each side.
    """

    station: dict
    days: list
    k: np.ndarray
    temp_air_c: np.ndarray
    levels: np.ndarray = field(default_factory=lambda: np.round(np.arange(0.05, 0.951, 0.05), 2))
    k_quantiles: np.ndarray | None = None
    t_quantiles: np.ndarray | None = None
    window_slots: int = 1

    def to_dict(self) -> dict:
        def enc(a):
            return [[None if not np.isfinite(v) else round(float(v), 4) for v in row] for row in a]

        return {
            "kind": "pv-analog",
            "version": 1,
            "station": self.station,
            "days": [d.isoformat() for d in self.days],
            "slot_min": 5,
            "window_slots": self.window_slots,
            "levels": [float(v) for v in self.levels],
            "k": enc(self.k),
            "temp_air_c": enc(self.temp_air_c),
            "k_quantiles": enc(self.k_quantiles),
            "t_quantiles": enc(self.t_quantiles),
        }

    @classmethod
    def from_dict(cls, d: dict) -> AnalogModel:
        if d.get("kind") != "pv-analog":
            raise DataError("not a pv-analog model file")

        def dec(a):
            return np.array([[np.nan if v is None else v for v in row] for row in a], dtype=float)

        return cls(
            station=dict(d["station"]),
            days=[_dt.date.fromisoformat(s) for s in d["days"]],
            k=dec(d["k"]),
            temp_air_c=dec(d["temp_air_c"]),
            levels=np.asarray(d["levels"], dtype=float),
            k_quantiles=dec(d["k_quantiles"]),
            t_quantiles=dec(d["t_quantiles"]),
            window_slots=int(d.get("window_slots", 1)),
        )

    def slot_quantiles(self, levels, exclude: _dt.date | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Quantiles of k and temperature per 15-min solar slot, optionally without one day.

        Returns
        -------
        k_q, t_q : arrays (L, 96)
        """
        keep = np.array([d != exclude for d in self.days], dtype=bool)
        if keep.sum() < 2:
            raise DataError("analog ensemble needs at least two history days")
        return _pooled_quantiles(self.k[keep], self.temp_air_c[keep], levels, self.window_slots)


def _pooled_quantiles(k, temp, levels, window: int):
    n_days = k.shape[0]
    k15 = k.reshape(n_days, 96, 3)
    t15 = temp.reshape(n_days, 96, 3)
    levels = np.asarray(levels, dtype=float)
    kq = np.full((len(levels), 96), np.nan)
    tq = np.full((len(levels), 96), np.nan)
    for j in range(96):
        idx = [(j + o) % 96 for o in range(-window, window + 1)]
        kv = k15[:, idx, :].ravel()
        tv = t15[:, idx, :].ravel()
        kv, tv = kv[np.isfinite(kv)], tv[np.isfinite(tv)]
        if kv.size >= 5:
            kq[:, j] = np.quantile(kv, levels)
        if tv.size >= 5:
            tq[:, j] = np.quantile(tv, levels)
    return _fill_periodic(kq, 1.0), _fill_periodic(tq, TEMP_AIR_DEFAULT_C)


def _fill_periodic(q: np.ndarray, default: float) -> np.ndarray:
    """Fill NaN slots by periodic linear interpolation along the slot axis."""
    out = q.copy()
    x = np.arange(q.shape[1])
    for i, row in enumerate(q):
        ok = np.isfinite(row)
        if not ok.any():
            out[i] = default
        elif not ok.all():
            out[i] = np.interp(x, x[ok], row[ok], period=q.shape[1])
    return out


def fit_analog_model(weather: pd.DataFrame, latitude: float, longitude: float,
                     altitude_m: float, name: str = "history", window_slots: int = 1,
                     levels=None) -> AnalogModel:
    """Fit the analog ensemble from a GHI/temperature history (1-min or coarser).

    Parameters
    ----------
    weather : DataFrame
        UTC-indexed, columns ``ghi`` [W/m^2] and ``temp_air`` [degC]. NaN rows are dropped.
    latitude, longitude, altitude_m : float
        History station [deg, deg, m].

    Returns
    -------
    AnalogModel
    """
    if not {"ghi", "temp_air"} <= set(weather.columns):
        raise DataError(f"weather history needs columns ghi and temp_air, has {list(weather.columns)}")
    if weather.index.tz is None:
        raise DataError("weather history index must be tz-aware (UTC)")
    w = weather[["ghi", "temp_air"]].dropna(subset=["ghi"])
    if w.empty:
        raise DataError("weather history has no valid GHI rows")
    geo = solar_geometry(w.index, latitude, longitude, altitude_m)
    elev = 90.0 - geo["zenith"].to_numpy()
    ghi = np.clip(w["ghi"].to_numpy(dtype=float), 0.0, None)
    kt = np.where((elev > MIN_ELEVATION_DEG) & (geo["ghi_clear"].to_numpy() > 1.0),
                  np.clip(ghi / np.maximum(geo["ghi_clear"].to_numpy(), 1.0), 0.0, K_MAX), np.nan)
    solar_min = apparent_solar_minutes(w.index, longitude)
    slot = np.floor(solar_min / 5.0).astype(int) % 288
    # the solar day of a sample is the date of its apparent solar time
    eot = pvlib.solarposition.equation_of_time_spencer71(w.index.day_of_year.to_numpy())
    sday = (w.index + pd.to_timedelta(4.0 * longitude + np.asarray(eot), unit="min")).date
    frame = pd.DataFrame({"day": sday, "slot": slot, "k": kt, "t": w["temp_air"].to_numpy()})
    days = sorted(set(frame["day"]))
    grid_k = frame.pivot_table(index="day", columns="slot", values="k", aggfunc="mean")
    grid_t = frame.pivot_table(index="day", columns="slot", values="t", aggfunc="mean")
    grid_k = grid_k.reindex(index=days, columns=range(288))
    grid_t = grid_t.reindex(index=days, columns=range(288))
    # a day with too little daylight data is not an analog
    n_valid = grid_k.notna().sum(axis=1)
    good = n_valid >= 0.5 * n_valid.max()
    days = [d for d, g in zip(days, good, strict=True) if g]
    k = grid_k.loc[days].to_numpy(dtype=float)
    t = grid_t.loc[days].to_numpy(dtype=float)
    t = np.array([_fill_periodic(row[None, :], TEMP_AIR_DEFAULT_C)[0] for row in t])
    model = AnalogModel(
        station={"name": name, "latitude": latitude, "longitude": longitude,
                 "altitude_m": altitude_m},
        days=list(days), k=k, temp_air_c=t, window_slots=window_slots,
    )
    if levels is not None:
        model.levels = np.asarray(levels, dtype=float)
    model.k_quantiles, model.t_quantiles = model.slot_quantiles(model.levels)
    return model


def read_payerne(data_dir: str | Path) -> pd.DataFrame:
    """Read the BSRN Payerne June 2016 file (1 min, UTC) -> DataFrame ghi, temp_air."""
    path = Path(data_dir) / "bsrn-payerne-2016-06" / "payerne_2016-06_1min.csv.gz"
    if not path.exists():
        raise DataError(f"Payerne weather history not found: {path}")
    df = pd.read_csv(path, index_col=0)
    missing = {"ghi", "temp_air"} - set(df.columns)
    if missing:
        raise DataError(f"{path}: missing columns {sorted(missing)}")
    df.index = pd.to_datetime(df.index, utc=True)
    return df[["ghi", "temp_air"]]


#: The BSRN station Payerne (MeteoSwiss).
PAYERNE = {"name": "BSRN Payerne", "latitude": 46.815, "longitude": 6.944, "altitude_m": 491.0}


def fit_payerne(data_dir: str | Path) -> AnalogModel:
    """Fit the analog ensemble from the Payerne June 2016 history."""
    return fit_analog_model(read_payerne(data_dir), PAYERNE["latitude"], PAYERNE["longitude"],
                            PAYERNE["altitude_m"], name=PAYERNE["name"])


class AnalogEnsembleSource:
    """Built-in provider: clear-sky index quantiles by solar time (leave-one-day-out).

    Parameters
    ----------
    model : AnalogModel
    levels : sequence of float, optional
        Quantile levels to deliver (default: the model's levels).
    """

    def __init__(self, model: AnalogModel, levels=None):
        self.model = model
        self.levels = np.asarray(model.levels if levels is None else levels, dtype=float)

    def quantiles(self, times, latitude, longitude, altitude_m) -> WeatherQuantiles:
        times = pd.DatetimeIndex(times)
        day_utc = (times[0] + (times[-1] - times[0]) / 2).date()
        if day_utc in self.model.days or any(t.date() in self.model.days for t in times[[0, -1]]):
            excl = {t.date() for t in times} & set(self.model.days)
            keep_days = [d for d in self.model.days if d not in excl]
            sub = AnalogModel(self.model.station, keep_days,
                              self.model.k[[d not in excl for d in self.model.days]],
                              self.model.temp_air_c[[d not in excl for d in self.model.days]],
                              window_slots=self.model.window_slots)
            kq, tq = sub.slot_quantiles(self.levels)
        elif np.allclose(self.levels, self.model.levels) and self.model.k_quantiles is not None:
            kq, tq = self.model.k_quantiles, self.model.t_quantiles
        else:
            kq, tq = self.model.slot_quantiles(self.levels)
        t15 = pd.date_range(times[0].floor("15min"), times[-1].ceil("15min") + pd.Timedelta("15min"),
                            freq="15min")
        geo = solar_geometry(t15, latitude, longitude, altitude_m)
        smin = apparent_solar_minutes(t15, longitude)
        # slot centres at 7.5, 22.5, ... solar minutes; periodic interpolation
        xc = np.arange(96) * 15.0 + 7.5
        k = np.array([np.interp(smin, xc, row, period=1440.0) for row in kq])
        tmp = np.array([np.interp(smin, xc, row, period=1440.0) for row in tq])
        ghi = np.clip(k, 0.0, None) * geo["ghi_clear"].to_numpy()[None, :]
        return WeatherQuantiles(t15, self.levels.copy(), np.sort(ghi, axis=0), np.sort(tmp, axis=0))


def load_analog_model(models_dir: str | Path) -> AnalogModel:
    path = Path(models_dir) / "pv-analog.json"
    if not path.exists():
        raise DataError(f"no PV analog model at {path}: run `evdispatch train`")
    try:
        return AnalogModel.from_dict(json.loads(path.read_text()))
    except (ValueError, KeyError) as exc:
        raise DataError(f"{path}: malformed PV analog model: {exc}") from exc


def save_analog_model(model: AnalogModel, models_dir: str | Path) -> Path:
    path = Path(models_dir) / "pv-analog.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(model.to_dict(), separators=(",", ":")) + "\n")
    return path


# --------------------------------------------------------------------------- scenarios


def scenario_levels(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Quantile levels and probability weights of ``n`` PV scenarios.

    Levels are ``linspace(0.05, 0.95, n)`` (0.5 for n = 1); the weight of a level is the mass
    between the mid-points to its neighbours, the end bins reaching 0 and 1.
    """
    if n < 1:
        raise ValueError("n must be >= 1")
    if n == 1:
        return np.array([0.5]), np.array([1.0])
    lv = np.linspace(0.05, 0.95, n)
    edges = np.concatenate([[0.0], (lv[1:] + lv[:-1]) / 2.0, [1.0]])
    return lv, np.diff(edges)


@dataclass
class PvForecast:
    """PV scenarios of a day for every plant.

    Attributes
    ----------
    times : DatetimeIndex (UTC)
        Slot starts.
    levels, weights : arrays (N,)
        Quantile level and probability of each scenario.
    p_kw : dict[str, array (N, T)]
        AC generation per plant [kW] (>= 0, generation positive here).
    ghi_wm2, temp_air_c : arrays (N, T)
        The weather paths at the slot mid-points.
    band_kw : dict[str, array (2, T)]
        5 % and 95 % quantile of the generation per plant [kW].
    """

    times: pd.DatetimeIndex
    levels: np.ndarray
    weights: np.ndarray
    p_kw: dict
    ghi_wm2: np.ndarray
    temp_air_c: np.ndarray
    band_kw: dict


#: Quantile levels on which the 5-95 % band of the generation is evaluated.
BAND_LEVELS = np.round(np.arange(0.05, 0.951, 0.05), 2)


def forecast_pv(times: pd.DatetimeIndex, dt_s: float, plants: list[PvPlant], latitude: float,
                longitude: float, altitude_m: float, source: ForecastSource, n: int
                ) -> PvForecast:
    """PV scenarios of the slots ``times`` (slot starts, UTC) from a weather forecast source.

    Every scenario takes GHI at its quantile level and the MEDIAN air temperature: the
    temperature acts on PV only through the cell temperature (-0.4 %/K) and coupling its
    high quantile with the high GHI quantile would bias the high-GHI paths low.

    The generation band is not the chain applied to the 5 % and 95 % GHI paths: the chain is
    not monotone in GHI at low sun (more beam, sun behind the panel, less POA). The band is the
    pointwise min / max of the generation over GHI levels 0.05, 0.10, ..., 0.95, i.e. the image
    of the 5-95 % GHI interval. For the same reason the scenario paths are sorted pointwise
    (scenario i is the i-th lowest generation), which only changes low-sun slots.
    """
    times = pd.DatetimeIndex(times)
    mid = times + pd.Timedelta(seconds=dt_s / 2.0)
    wq = source.quantiles(times, latitude, longitude, altitude_m).interpolate(mid)
    levels, weights = scenario_levels(n)
    ghi, _ = wq.at_levels(levels)
    _, t50 = wq.at_levels([0.5])
    t50 = t50[0]
    band_ghi, _ = wq.at_levels(BAND_LEVELS)
    geo = solar_geometry(mid, latitude, longitude, altitude_m)
    all_ghi = np.vstack([ghi, band_ghi])
    all_dni, all_dhi = decompose_ghi(all_ghi, geo)
    p = {}
    band = {}
    for plant in plants:
        # every path in one call: the chain is elementwise, so this equals path by path
        pa = pv_ac_kw(geo, all_ghi, t50, plant, dni_wm2=all_dni, dhi_wm2=all_dhi)
        # rearranged pointwise so that scenario i is the i-th lowest generation (at low sun
        # the GHI order and the PV order can differ, see above)
        p[plant.id] = np.sort(pa[: len(levels)], axis=0)
        pb = pa[len(levels):]
        band[plant.id] = np.stack([pb.min(axis=0), pb.max(axis=0)])
    return PvForecast(times, levels, weights, p, ghi, np.tile(t50, (len(levels), 1)), band)


def realized_weather(weather: pd.DataFrame, times: pd.DatetimeIndex, dt_s: float
                     ) -> pd.DataFrame | None:
    """Slot means of measured GHI/temperature for the slots ``times``; None if not covered."""
    times = pd.DatetimeIndex(times)
    end = times[-1] + pd.Timedelta(seconds=dt_s)
    w = weather.loc[(weather.index >= times[0]) & (weather.index < end)]
    if w["ghi"].notna().sum() < 0.5 * len(w) or len(w) == 0:
        return None
    g = w.resample(pd.Timedelta(seconds=dt_s), origin=times[0]).mean()
    g = g.reindex(times)
    g["ghi"] = g["ghi"].clip(lower=0.0).fillna(0.0)
    g["temp_air"] = g["temp_air"].interpolate(limit_direction="both").fillna(TEMP_AIR_DEFAULT_C)
    return g


def realized_pv_kw(weather: pd.DataFrame, times: pd.DatetimeIndex, dt_s: float,
                   plants: list[PvPlant], latitude: float, longitude: float, altitude_m: float
                   ) -> dict | None:
    """Realized PV per plant [kW]: our chain on measured slot-mean GHI and temperature."""
    g = realized_weather(weather, times, dt_s)
    if g is None:
        return None
    mid = pd.DatetimeIndex(times) + pd.Timedelta(seconds=dt_s / 2.0)
    geo = solar_geometry(mid, latitude, longitude, altitude_m)
    ghi = g["ghi"].to_numpy()
    dni, dhi = decompose_ghi(ghi, geo)  # once for all plants: it does not depend on the plant
    return {pl.id: pv_ac_kw(geo, ghi, g["temp_air"].to_numpy(), pl, dni_wm2=dni, dhi_wm2=dhi)
            for pl in plants}
