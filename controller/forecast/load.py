"""Day-ahead load scenarios: day-type clusters and time-correlated multivariate Gaussians.

Tool chain (paper Part I, Sec. III-A, "Load", after Gupta et al. 2022):

1. History: the SimBench profile named by the load's ``history`` (``simbench:G1-A`` ->
   columns ``G1-A_pload``, ``G1-A_qload``, per unit, 15 min, local time).
2. Days are clustered by day type: Mon-Thu, Fri, Sat, Sun (:data:`DAY_TYPES`).
3. Per day type the days are stacked as vectors ``x = [P(96), Q(96)]`` (per unit) and the
   zero-mean deviations ``x - mean`` define a multivariate Gaussian over time (P and Q jointly,
   so the P-Q correlation is kept).
4. Regularization. With about 52 days per type against 192 dimensions the sample covariance
   is singular. We use a LOW-RANK + STRUCTURED RESIDUAL model
   ``Sigma = F F^T + D^(1/2) R(rho) D^(1/2)``: ``F`` holds the leading principal components
   explaining :data:`VARIANCE_KEPT` of the deviation variance (at most ``n_days - 1``); ``D``
   is the residual variance per step, so that ``diag(Sigma)`` equals the sample variances
   exactly; ``R(rho)`` is an AR(1) correlation ``rho^|i-j|`` within the P block and within the
   Q block (one ``rho`` each, the mean lag-1 autocorrelation of the standardized residual).
   Why not Ledoit-Wolf: shrinking toward a scaled identity multiplies every off-diagonal term
   by ``1 - delta`` and so damps exactly the time correlation the scenarios are for (measured
   on G1-A: lag-1 autocorrelation 0.93 in the history, 0.46-0.73 in Ledoit-Wolf samples,
   delta 0.03-0.46), and it needs the full 192 x 192 matrix in the model file. A purely
   diagonal residual (plain factor analysis) also loses lag-1 correlation (0.49 against 0.85
   on G1-B Mon-Thu) because the residual is white noise; the AR(1) residual keeps it. The
   model is positive definite and ships as ``mean + F + d + rho``.
5. ``N_load`` scenarios are drawn from the Gaussian plus the type mean, P clipped at >= 0,
   scaled to the load's ``p_peak_kw`` (Q by ``q_peak_kvar`` relative to the profile's Q peak
   when given, otherwise by ``p_peak_kw`` like P), and interpolated from 15 min to the 5-min
   slot mid-points by local wall-clock time (DST days get 276 / 300 slots naturally).

The fitted models (per-unit, per day type) are stored in ``config/models/load-<id>.json``;
the dates used by each fit are stored, so a validation can refit leave-one-out.
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from threadpoolctl import threadpool_limits

from evdispatch.controller.forecast.ev_data import day_type
from evdispatch.errors import DataError

#: Day types of the paper: C1 Mon-Thu, C2 Fri, C3 Sat, C4 Sun.
DAY_TYPES = ("mon-thu", "fri", "sat", "sun")
#: Share of the deviation variance captured by the low-rank factor.
VARIANCE_KEPT = 0.95
#: Smallest residual variance kept per step [pu^2] (keeps Sigma positive definite).
MIN_VAR_PU2 = 1e-8
#: Steps per history day (15 min).
STEPS = 96
SIMBENCH_FILE = "simbench-profiles/load_profiles_2016_15min.csv.gz"


def local_day_times(day: _dt.date, tz, dt_s: float = 300.0) -> pd.DatetimeIndex:
    """Slot starts (UTC) of a local day: 288 x 5 min, 276 / 300 on DST change days."""
    start = pd.Timestamp(day).tz_localize(tz)
    end = pd.Timestamp(day + _dt.timedelta(days=1)).tz_localize(tz)
    return pd.date_range(start.tz_convert("UTC"), end.tz_convert("UTC"),
                         freq=pd.Timedelta(seconds=dt_s), inclusive="left")


# --------------------------------------------------------------------------- history


def parse_history(history: str | None) -> str:
    """'simbench:G1-A' -> 'G1-A'; DataError for anything else."""
    if not history or not history.startswith("simbench:") or len(history) <= len("simbench:"):
        raise DataError(f"load history {history!r} is not of the form 'simbench:<profile>'")
    return history.split(":", 1)[1]


def read_simbench_profile(path: str | Path, profile: str) -> tuple[pd.DataFrame, int]:
    """Read one SimBench load profile as per-unit daily arrays.

    Parameters
    ----------
    path : path of ``load_profiles_2016_15min.csv.gz``
    profile : str
        Profile name, e.g. ``G1-A`` (columns ``G1-A_pload``, ``G1-A_qload``).

    Returns
    -------
    days : DataFrame
        Index: local date; columns ``p0..p95``, ``q0..q95`` [pu]. Only complete days.
    dropped : int
        Days dropped because of NaN values or missing steps.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"SimBench load profiles not found: {path}")
    try:
        head = pd.read_csv(path, nrows=0)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise DataError(f"cannot read {path}: {exc}") from exc
    cols = [f"{profile}_pload", f"{profile}_qload"]
    missing = [c for c in ["time", *cols] if c not in head.columns]
    if missing:
        known = sorted({c.rsplit("_", 1)[0] for c in head.columns if c.endswith("_pload")})
        raise DataError(f"{path}: missing columns {missing} (profiles: {', '.join(known)})")
    df = pd.read_csv(path, usecols=["time", *cols])
    return daily_matrix(df.rename(columns={cols[0]: "p", cols[1]: "q"}), source=str(path))


def daily_matrix(df: pd.DataFrame, source: str = "history") -> tuple[pd.DataFrame, int]:
    """Frame with columns time ('dd.mm.yyyy HH:MM' or datetime, local), p, q -> daily rows.

    Days with a NaN value or not exactly 96 steps are dropped and counted.
    """
    if not {"time", "p", "q"} <= set(df.columns):
        raise DataError(f"{source}: needs columns time, p, q; has {list(df.columns)}")
    t = pd.to_datetime(df["time"], format="%d.%m.%Y %H:%M", errors="coerce")
    if t.isna().all():
        t = pd.to_datetime(df["time"], errors="coerce")
    frame = pd.DataFrame({"t": t, "p": pd.to_numeric(df["p"], errors="coerce"),
                          "q": pd.to_numeric(df["q"], errors="coerce")})
    frame = frame.dropna(subset=["t"])
    if frame.empty:
        raise DataError(f"{source}: no parsable time stamps")
    frame["day"] = frame["t"].dt.date
    frame["step"] = frame["t"].dt.hour * 4 + frame["t"].dt.minute // 15
    rows = {}
    dropped = 0
    for day, g in frame.groupby("day"):
        g = g.drop_duplicates("step").set_index("step").reindex(range(STEPS))
        vals = np.concatenate([g["p"].to_numpy(float), g["q"].to_numpy(float)])
        if not np.isfinite(vals).all():
            dropped += 1
            continue
        rows[day] = vals
    if not rows:
        raise DataError(f"{source}: no complete day in the history ({dropped} dropped)")
    cols = [f"p{i}" for i in range(STEPS)] + [f"q{i}" for i in range(STEPS)]
    return pd.DataFrame.from_dict(rows, orient="index", columns=cols).sort_index(), dropped


# --------------------------------------------------------------------------- model


@dataclass
class GaussianDayModel:
    """Low-rank + diagonal Gaussian of one day type, per unit.

    Attributes
    ----------
    mean : array (192,)
        Type mean of [P(96), Q(96)] [pu].
    factor : array (192, r)
        Low-rank factor F of the covariance [pu].
    diag : array (192,)
        Residual variances d [pu^2].
    rho : array (2,)
        AR(1) coefficient of the standardized residual in the P and the Q block.
    dates : list[date]
        Days used by the fit.
    """

    mean: np.ndarray
    factor: np.ndarray
    diag: np.ndarray
    rho: np.ndarray = field(default_factory=lambda: np.zeros(2))
    dates: list = field(default_factory=list)

    @property
    def rank(self) -> int:
        return int(self.factor.shape[1])

    @property
    def std(self) -> np.ndarray:
        """Marginal standard deviation per step [pu]."""
        return np.sqrt((self.factor**2).sum(axis=1) + self.diag)

    def covariance(self) -> np.ndarray:
        """Full covariance matrix [pu^2] (for checks; sampling never forms it)."""
        idx = np.arange(STEPS)
        blocks = [self.rho[b] ** np.abs(idx[:, None] - idx[None, :]) for b in range(2)]
        r = np.zeros((2 * STEPS, 2 * STEPS))
        r[:STEPS, :STEPS], r[STEPS:, STEPS:] = blocks
        sd = np.sqrt(self.diag)
        return self.factor @ self.factor.T + r * np.outer(sd, sd)

    def _residual(self, n: int, rng: np.random.Generator) -> np.ndarray:
        xi = rng.standard_normal((n, 2, STEPS))
        e = np.empty_like(xi)
        for b in range(2):
            rho = float(self.rho[b])
            e[:, b, 0] = xi[:, b, 0]
            c = np.sqrt(max(1.0 - rho * rho, 0.0))
            for t in range(1, STEPS):
                e[:, b, t] = rho * e[:, b, t - 1] + c * xi[:, b, t]
        return e.reshape(n, 2 * STEPS) * np.sqrt(self.diag)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw ``n`` vectors [P, Q] [pu], shape (n, 192); P clipped at 0."""
        z = rng.standard_normal((n, self.rank))
        with threadpool_limits(limits=1, user_api="blas"):  # small products: 1 thread
            x = self.mean + z @ self.factor.T + self._residual(n, rng)
        x[:, :STEPS] = np.clip(x[:, :STEPS], 0.0, None)
        return x

    def to_dict(self) -> dict:
        def r(a):
            return np.round(np.asarray(a, dtype=float), 6).tolist()

        return {"n_days": len(self.dates), "rank": self.rank, "mean": r(self.mean),
                "factor": r(self.factor), "diag": r(self.diag), "rho": r(self.rho),
                "dates": [d.isoformat() for d in self.dates]}

    @classmethod
    def from_dict(cls, d: dict) -> GaussianDayModel:
        mean = np.asarray(d["mean"], dtype=float)
        factor = np.asarray(d["factor"], dtype=float).reshape(mean.size, -1)
        return cls(mean, factor, np.asarray(d["diag"], dtype=float),
                   np.asarray(d.get("rho", [0.0, 0.0]), dtype=float),
                   [_dt.date.fromisoformat(s) for s in d.get("dates", [])])


def fit_gaussian(x: np.ndarray, dates=(), variance_kept: float = VARIANCE_KEPT
                 ) -> GaussianDayModel:
    """Fit the low-rank + diagonal Gaussian to daily vectors.

    Parameters
    ----------
    x : array (n_days, p)
        One row per historical day [pu]; needs n_days >= 2.
    variance_kept : float
        Share of the deviation variance carried by the factor (0..1].

    Returns
    -------
    GaussianDayModel
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[0] < 2:
        raise DataError(f"a day-type Gaussian needs at least 2 days, got {x.shape[0] if x.ndim == 2 else 0}")
    if not np.isfinite(x).all():
        raise DataError("day-type history contains NaN or infinite values")
    mean = x.mean(axis=0)
    dev = x - mean
    n = x.shape[0]
    # PCA by SVD of the deviations: S = V diag(s^2 / (n-1)) V^T. A 200 x 192 SVD is ~10 ms
    # on one thread; a multi-threaded BLAS on a busy machine makes it ~100 times slower.
    with threadpool_limits(limits=1, user_api="blas"):
        _, s, vt = np.linalg.svd(dev, full_matrices=False)
    lam = s**2 / (n - 1)
    total = lam.sum()
    if total <= 0:
        r = 0
    else:
        r = int(np.searchsorted(np.cumsum(lam) / total, variance_kept) + 1)
        r = min(r, n - 1, lam.size)
    factor = vt[:r].T * np.sqrt(lam[:r])
    var = dev.var(axis=0, ddof=1)
    diag = np.clip(var - (factor**2).sum(axis=1), MIN_VAR_PU2, None)
    resid = dev - (dev @ vt[:r].T) @ vt[:r]
    z = resid / np.sqrt(diag)
    rho = np.zeros(2)
    for b in range(2):
        zb = z[:, b * STEPS:(b + 1) * STEPS]
        num = (zb[:, 1:] * zb[:, :-1]).sum()
        den = np.sqrt((zb[:, 1:] ** 2).sum() * (zb[:, :-1] ** 2).sum())
        rho[b] = float(np.clip(num / den, 0.0, 0.99)) if den > 0 else 0.0
    return GaussianDayModel(mean, factor, diag, rho, list(dates))


@dataclass
class LoadModel:
    """Fitted day-type models of one load.

    Attributes
    ----------
    id : str
    history : str
    types : dict[str, GaussianDayModel]
        Per day type (keys from :data:`DAY_TYPES`).
    q_peak_pu : float
        Peak |Q| of the history [pu] (for scaling to ``q_peak_kvar``).
    dropped_days : int
        History days dropped (NaN / incomplete).
    """

    id: str
    history: str
    types: dict
    q_peak_pu: float = 1.0
    dropped_days: int = 0

    def to_dict(self) -> dict:
        return {"kind": "load", "version": 1, "id": self.id, "history": self.history,
                "model": "low-rank+diagonal Gaussian per day type, [P(96), Q(96)] per unit",
                "variance_kept": VARIANCE_KEPT, "steps_per_day": STEPS,
                "q_peak_pu": self.q_peak_pu, "dropped_days": self.dropped_days,
                "types": {k: v.to_dict() for k, v in self.types.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> LoadModel:
        if d.get("kind") != "load":
            raise DataError("not a load model")
        return cls(d["id"], d["history"],
                   {k: GaussianDayModel.from_dict(v) for k, v in d["types"].items()},
                   float(d.get("q_peak_pu", 1.0)), int(d.get("dropped_days", 0)))

    def type_model(self, day: _dt.date) -> GaussianDayModel:
        dtp = day_type(day)
        if dtp not in self.types:
            raise DataError(f"load {self.id}: no model for day type {dtp!r}")
        return self.types[dtp]


def fit_load_model(load_id: str, history: str, days: pd.DataFrame, dropped: int = 0,
                   exclude=(), variance_kept: float = VARIANCE_KEPT) -> LoadModel:
    """Fit every day type from daily rows (:func:`read_simbench_profile`).

    Parameters
    ----------
    exclude : iterable of date
        Days left out of the fit (the target day in a leave-one-out validation).

    Raises
    ------
    DataError
        When a day type has fewer than two days.
    """
    excl = set(exclude)
    dates = list(days.index)
    x_all = days.to_numpy(dtype=float)
    kept = np.array([d not in excl for d in dates], dtype=bool)
    types_of = np.array([day_type(d) for d in dates])
    types = {}
    problems = []
    for dtp in DAY_TYPES:
        sel = np.flatnonzero(kept & (types_of == dtp))
        if sel.size < 2:
            problems.append(f"day type {dtp}: {sel.size} day(s)")
            continue
        types[dtp] = fit_gaussian(x_all[sel], [dates[i] for i in sel], variance_kept)
    if problems:
        raise DataError(f"load {load_id} ({history}): too little history: " + "; ".join(problems))
    q = days[[c for c in days.columns if c.startswith("q")]].to_numpy()
    q_peak = float(np.abs(q).max()) if q.size else 1.0
    return LoadModel(load_id, history, types, q_peak if q_peak > 0 else 1.0, dropped)


def train_load(load_cfg, data_dir: str | Path, exclude=()) -> LoadModel:
    """Fit the model of one configured load from the SimBench history in ``data_dir``."""
    profile = parse_history(load_cfg.history)
    days, dropped = read_simbench_profile(Path(data_dir) / SIMBENCH_FILE, profile)
    return fit_load_model(load_cfg.id, load_cfg.history, days, dropped, exclude)


def model_path(models_dir: str | Path, load_id: str) -> Path:
    return Path(models_dir) / f"load-{load_id}.json"


def save_load_model(model: LoadModel, models_dir: str | Path) -> Path:
    path = model_path(models_dir, model.id)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(model.to_dict(), separators=(",", ":")) + "\n")
    return path


def load_load_model(models_dir: str | Path, load_id: str) -> LoadModel:
    path = model_path(models_dir, load_id)
    if not path.exists():
        raise DataError(f"no load model for {load_id} at {path}: run `evdispatch train`")
    try:
        return LoadModel.from_dict(json.loads(path.read_text()))
    except (ValueError, KeyError) as exc:
        raise DataError(f"{path}: malformed load model: {exc}") from exc


# --------------------------------------------------------------------------- scenarios


def to_slots(x96: np.ndarray, times: pd.DatetimeIndex, tz, dt_s: float) -> np.ndarray:
    """Interpolate 15-min daily profiles (..., 96) to slot mid-points by local wall time.

    Values are taken as means of [h, h+15 min), placed at h + 7.5 min; periodic at midnight.
    """
    mid = (pd.DatetimeIndex(times) + pd.Timedelta(seconds=dt_s / 2.0)).tz_convert(tz)
    wall = mid.hour.to_numpy() * 60.0 + mid.minute.to_numpy() + mid.second.to_numpy() / 60.0
    xc = np.arange(STEPS) * 15.0 + 7.5
    x = np.asarray(x96, dtype=float)
    flat = x.reshape(-1, STEPS)
    out = np.array([np.interp(wall, xc, row, period=1440.0) for row in flat])
    return out.reshape(*x.shape[:-1], len(wall))


@dataclass
class LoadForecast:
    """Load scenarios of one load for one day.

    Attributes
    ----------
    p_kw, q_kvar : arrays (N, T)
        Scenarios [kW, kvar] (load convention, consumption positive).
    weights : array (N,)
    mean_p_kw, mean_q_kvar : arrays (T,)
        Day-type mean [kW, kvar].
    band_p_kw : array (2, T)
        Gaussian 5 % / 95 % marginal quantiles of P [kW] (P clipped at 0).
    """

    p_kw: np.ndarray
    q_kvar: np.ndarray
    weights: np.ndarray
    mean_p_kw: np.ndarray
    mean_q_kvar: np.ndarray
    band_p_kw: np.ndarray


def scales(load_cfg, model: LoadModel) -> tuple[float, float]:
    """(kW per pu of P, kvar per pu of Q) for a configured load."""
    p_scale = float(load_cfg.p_peak_kw)
    q_peak = getattr(load_cfg, "q_peak_kvar", None)
    q_scale = p_scale if q_peak is None else float(q_peak) / model.q_peak_pu
    return p_scale, q_scale


def forecast_load(model: LoadModel, load_cfg, day: _dt.date, times: pd.DatetimeIndex, tz,
                  dt_s: float, n: int, rng: np.random.Generator) -> LoadForecast:
    """Sample ``n`` scenarios of a load for the local ``day`` (equal weights)."""
    gm = model.type_model(day)
    p_scale, q_scale = scales(load_cfg, model)
    x = gm.sample(n, rng)
    p = to_slots(x[:, :STEPS], times, tz, dt_s) * p_scale
    q = to_slots(x[:, STEPS:], times, tz, dt_s) * q_scale
    std = gm.std
    lo = np.clip(gm.mean[:STEPS] - 1.6449 * std[:STEPS], 0.0, None)
    hi = np.clip(gm.mean[:STEPS] + 1.6449 * std[:STEPS], 0.0, None)
    band = to_slots(np.stack([lo, hi]), times, tz, dt_s) * p_scale
    return LoadForecast(
        p_kw=p,
        q_kvar=q,
        weights=np.full(n, 1.0 / n),
        mean_p_kw=to_slots(gm.mean[:STEPS], times, tz, dt_s) * p_scale,
        mean_q_kvar=to_slots(gm.mean[STEPS:], times, tz, dt_s) * q_scale,
        band_p_kw=band,
    )
