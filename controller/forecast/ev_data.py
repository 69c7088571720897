"""Readers of the EV-session histories into one per-session feature table.

Two sources are supported (the ``history`` field of an EVCS in the site config):

``desl-level3``
    ``desl-level3-ev-sessions/sessions.csv`` (DESL-EPFL level-3 station, 2 CCS plugs, local
    Europe/Zurich times). SoC at arrival/departure and an energy capacity are measured. The
    capacity used here is the *lossless-equivalent* capacity
    ``e_kwh = Energy / (SOC departure - SOC arrival)``: the source's "Energy capacity" column
    equals ``Energy / (0.95 dSoC)`` (a 95 % charging efficiency), while evdispatch integrates
    ``SoC_t = SoC_{t-1} + p dt / E`` without losses, so this choice makes
    ``(soc_target - soc_arrival) * e_kwh`` equal the measured AC energy. The target SoC is the
    SoC at departure. ``p_max_kw`` is the session's maximum measured AC power ``Pmax`` (the
    EV's ``Preq_max`` often exceeds the station rating and is not a usable EV limit).
    Days without any session (228 of 449 calendar days, in runs of up to 69 days) are data
    gaps, not empty days: with a mean of 8.5 sessions per active day an empty day is
    improbable (Poisson ``exp(-8.5) = 2e-4``). Only days with sessions count.

``acn-caltech``
    ``acn-caltech-sessions/*.csv.gz`` (ACN-Data, Caltech garage of ~50 level-2 EVSEs, times
    with a US/Pacific offset). By default only the two 2019 windows are used: the 2020 window
    covers the COVID-19 lockdown (median 5 sessions per day in the garage against 34) and the
    2021 window holds sessions whose mean power reaches 40-800 kW, i.e. not a level-2 station.
    The data carry neither SoC nor battery capacity; they are derived per session with a
    seeded random generator (reproducible) as follows, using the delivered energy ``E``:

    * a vehicle class (capacity and on-board charger power) is drawn from a plausible 2019
      US workplace fleet (:data:`ACN_FLEET`), restricted to the classes with
      ``0.8 e_kwh >= E`` (the energy fits between 10 % and 90 % SoC); the capacity is the
      class capacity times a uniform spread in [0.85, 1.15] (many models per class), but at
      least ``E / 0.8``; if no class fits, ``e_kwh = E / 0.8``;
    * ``soc_target = 0.9`` (a typical user charge limit), ``soc_arrival = 0.9 - E / e_kwh``;
    * ``p_max_kw = max(on-board charger power, E / stay)`` so that the session is feasible;
      the charger power is the class value times a uniform spread in [0.9, 1.1].

    The per-day session count must describe a station with ``plugs_per_station`` parking
    spots, not the whole garage: on every observed day the EVSEs of the window are shuffled
    (seeded) and grouped ``plugs_per_station`` at a time; each group is one station-day and
    its count the number of sessions of those EVSEs that day (zeros are real here).

Bad rows (missing values, departure <= arrival, non-positive energy, implausible capacity,
non-existent or ambiguous local times) are dropped and counted in ``EvHistory.dropped``;
a missing file or column raises :class:`evdispatch.errors.DataError`.
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from evdispatch.errors import DataError

__all__ = [
    "FEATURES",
    "FEATURE_INDEX",
    "DAY_TYPES",
    "ACN_FLEET",
    "ACN_DEFAULT_WINDOWS",
    "EvHistory",
    "day_type",
    "read_desl_level3",
    "read_acn_caltech",
    "acn_files",
    "window_of",
    "derive_fleet",
    "finish_sessions",
    "count_dropped",
]

#: Per-session features, in model order (units in names; hours are local clock / elapsed).
FEATURES: tuple[str, ...] = (
    "arrival_h",  # arrival time of day, local clock [h] in [0, 24)
    "stay_h",  # stay (departure - arrival) [h] > 0
    "soc_arrival",  # SoC at arrival [-] in [0, 1]
    "soc_target",  # target SoC [-] in [soc_arrival, 1]
    "e_kwh",  # EV battery energy capacity [kWh] > 0
    "p_max_kw",  # EV maximum charging power [kW] > 0
)

#: Column of each feature in a session feature array (n, len(FEATURES)).
FEATURE_INDEX: dict[str, int] = {f: i for i, f in enumerate(FEATURES)}

#: Day types (same as the load model): Monday-Thursday, Friday, Saturday, Sunday.
DAY_TYPES: tuple[str, ...] = ("mon-thu", "fri", "sat", "sun")

#: Plausible 2019 US workplace fleet for the ACN derivation:
#: (class, battery capacity [kWh], on-board charger [kW], share [-]).
ACN_FLEET: tuple[tuple[str, float, float, float], ...] = (
    ("phev", 16.0, 3.6, 0.15),
    ("small-bev", 40.0, 6.6, 0.15),
    ("mid-bev", 64.0, 7.2, 0.25),
    ("large-bev", 75.0, 11.0, 0.30),
    ("xl-bev", 100.0, 11.5, 0.15),
)

#: ACN windows (file stems) used by default: the two 2019 windows (see module docstring).
ACN_DEFAULT_WINDOWS: tuple[str, ...] = ("2019-05-01_2019-08-31", "2019-09-01_2019-12-31")

#: Longest stay kept [h]; longer ones are parked or abandoned vehicles, not charging sessions.
MAX_STAY_H: float = 48.0

#: Plausible range of an EV battery capacity [kWh]; outside it a row is dropped.
E_KWH_RANGE: tuple[float, float] = (5.0, 200.0)

DESL_COLUMNS = (
    "CCS",
    "Arrival",
    "Departure",
    "Energy (Wh)",
    "Pmax (W)",
    "SOC arrival",
    "SOC departure",
)
ACN_COLUMNS = ("arrival", "departure", "delivered_energy (kWh)", "station_id")


def day_type(day: dt.date) -> str:
    """Day type of a local date: ``"mon-thu"``, ``"fri"``, ``"sat"`` or ``"sun"``."""
    wd = day.weekday()
    if wd <= 3:
        return "mon-thu"
    return ("fri", "sat", "sun")[wd - 4]


@dataclass
class EvHistory:
    """Per-session features and per-day session counts of one EV history.

    Attributes
    ----------
    source : str
        ``"desl-level3"`` or ``"acn-caltech"``.
    tz : str
        Time zone of the history's site (its local days and clock hours).
    sessions : pandas.DataFrame
        One row per kept session: ``day`` (local date), ``day_type``, ``arrival``,
        ``departure`` (UTC), ``plug`` and the :data:`FEATURES` columns.
    day_counts : pandas.DataFrame
        One row per observed station-day: ``day``, ``day_type``, ``n_sessions``.
    dropped : dict[str, int]
        Number of dropped rows per reason.
    resolution : dict[str, float]
        Recording resolution of rounded features [feature units] (e.g. 1 min, 1 % SoC);
        the fit dequantizes those values (see ``evdispatch.controller.forecast.ev.dequantize``).
    derived : str or None
        ``"acn-fleet"`` when only arrival, stay and delivered energy are measured and the
        capacity, SoCs and EV power are derived from them (:func:`derive_fleet`); None when
        every feature is measured.
    """

    source: str
    tz: str
    sessions: pd.DataFrame
    day_counts: pd.DataFrame
    dropped: dict[str, int] = field(default_factory=dict)
    resolution: dict[str, float] = field(default_factory=dict)
    derived: str | None = None

    @property
    def days(self) -> list[dt.date]:
        """Sorted distinct observed days."""
        return sorted(set(self.day_counts["day"]))

    def subset(self, days) -> EvHistory:
        """The history restricted to the given local days (e.g. a train/test split)."""
        keep = set(days)
        s = self.sessions[self.sessions["day"].isin(keep)].reset_index(drop=True)
        c = self.day_counts[self.day_counts["day"].isin(keep)].reset_index(drop=True)
        return EvHistory(self.source, self.tz, s, c, dict(self.dropped), dict(self.resolution),
                         self.derived)


def count_dropped(dropped: dict[str, int], reason: str, n: int) -> None:
    if n:
        dropped[reason] = dropped.get(reason, 0) + int(n)


def _require(df: pd.DataFrame, columns, path: Path) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; found {list(df.columns)}")


def finish_sessions(
    frame: pd.DataFrame, tz: str, dropped: dict[str, int]
) -> pd.DataFrame:
    """Common checks and feature columns from UTC arrival/departure and raw features."""
    n0 = len(frame)
    frame = frame.dropna(subset=["arrival", "departure"])
    count_dropped(dropped, "unparsable or non-existent time", n0 - len(frame))
    bad = frame["departure"] <= frame["arrival"]
    count_dropped(dropped, "departure <= arrival", bad.sum())
    frame = frame[~bad]
    long = (frame["departure"] - frame["arrival"]) > pd.Timedelta(hours=MAX_STAY_H)
    count_dropped(dropped, f"stay > {MAX_STAY_H:g} h (abandoned vehicle)", long.sum())
    frame = frame[~long].copy()
    local = frame["arrival"].dt.tz_convert(tz)
    frame["day"] = [t.date() for t in local]
    frame["day_type"] = [day_type(d) for d in frame["day"]]
    frame["arrival_h"] = local.dt.hour + local.dt.minute / 60.0 + local.dt.second / 3600.0
    frame["stay_h"] = (frame["departure"] - frame["arrival"]).dt.total_seconds() / 3600.0
    feats = list(FEATURES)
    n1 = len(frame)
    frame = frame[np.isfinite(frame[feats].to_numpy(dtype=float)).all(axis=1)]
    count_dropped(dropped, "NaN feature", n1 - len(frame))
    bad = ~(
        (frame["soc_arrival"] >= 0)
        & (frame["soc_target"] <= 1)
        & (frame["soc_target"] > frame["soc_arrival"])
        & (frame["e_kwh"].between(*E_KWH_RANGE))
        & (frame["p_max_kw"] > 0)
    )
    count_dropped(dropped, "implausible SoC, capacity or power", bad.sum())
    frame = frame[~bad]
    cols = ["day", "day_type", "arrival", "departure", "plug", *feats]
    return frame[cols].sort_values("arrival").reset_index(drop=True)


def read_desl_level3(path: str | Path, tz: str = "Europe/Zurich") -> EvHistory:
    """Read the DESL level-3 sessions (``sessions.csv`` or its folder).

    Parameters
    ----------
    path : str or Path
        The CSV file or the folder ``desl-level3-ev-sessions`` holding it.
    tz : str, default "Europe/Zurich"
        Time zone of the naive local times in the file.

    Returns
    -------
    EvHistory
        Session features; the day counts hold only days with at least one session (empty
        days are data gaps, see the module docstring).

    Raises
    ------
    DataError
        Missing file, unreadable CSV, missing columns, or no valid session.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "sessions.csv"
    if not path.exists():
        raise DataError(f"DESL level-3 sessions not found: {path}")
    try:
        raw = pd.read_csv(path)
    except Exception as exc:  # pandas raises several types on malformed files
        raise DataError(f"{path}: cannot read CSV ({exc})") from exc
    _require(raw, DESL_COLUMNS, path)
    dropped: dict[str, int] = {}
    n0 = len(raw)
    raw = raw.dropna(subset=list(DESL_COLUMNS))
    count_dropped(dropped, "missing value", n0 - len(raw))

    def to_utc(col: pd.Series) -> pd.Series:
        naive = pd.to_datetime(col, errors="coerce")
        return naive.dt.tz_localize(tz, ambiguous="NaT", nonexistent="NaT").dt.tz_convert("UTC")

    num = raw[["Energy (Wh)", "Pmax (W)", "SOC arrival", "SOC departure"]].apply(
        pd.to_numeric, errors="coerce"
    )
    no_charge = ~(num["SOC departure"] > num["SOC arrival"])
    count_dropped(dropped, "SoC at departure <= SoC at arrival", no_charge.sum())
    raw, num = raw[~no_charge], num[~no_charge]
    frame = pd.DataFrame({"arrival": to_utc(raw["Arrival"]), "departure": to_utc(raw["Departure"])})
    soc_a = num["SOC arrival"].to_numpy() / 100.0
    soc_d = num["SOC departure"].to_numpy() / 100.0
    e_ac_kwh = num["Energy (Wh)"].to_numpy() / 1000.0
    dsoc = soc_d - soc_a
    with np.errstate(divide="ignore", invalid="ignore"):
        e_kwh = np.where(dsoc > 0, e_ac_kwh / dsoc, np.nan)
    frame["soc_arrival"] = soc_a
    frame["soc_target"] = soc_d
    frame["e_kwh"] = e_kwh
    frame["p_max_kw"] = num["Pmax (W)"].to_numpy() / 1000.0
    frame["plug"] = raw["CCS"].astype(str).to_numpy()
    frame.index = raw.index
    sessions = finish_sessions(frame, tz, dropped)
    if sessions.empty:
        raise DataError(f"{path}: no valid session (dropped: {dropped})")
    counts = sessions.groupby("day").size()
    day_counts = pd.DataFrame(
        {
            "day": list(counts.index),
            "day_type": [day_type(d) for d in counts.index],
            "n_sessions": counts.to_numpy(dtype=int),
        }
    )
    # Times are recorded to the minute, SoCs (mostly) to the percent.
    resolution = {"arrival_h": 1 / 60, "stay_h": 1 / 60, "soc_arrival": 0.01, "soc_target": 0.01}
    return EvHistory("desl-level3", tz, sessions, day_counts, dropped, resolution)


def derive_fleet(e_kwh_delivered: np.ndarray, stay_h: np.ndarray, rng: np.random.Generator):
    """Capacity, SoCs and EV power of sessions that measure only energy and stay.

    Parameters
    ----------
    e_kwh_delivered : ndarray
        Delivered energy per session [kWh] > 0.
    stay_h : ndarray
        Stay per session [h].
    rng : numpy Generator

    Returns
    -------
    (e_kwh, soc_arrival, soc_target, p_max_kw) : ndarrays
        Capacity [kWh], SoCs [-] and EV maximum power [kW] (see the module docstring).
    """
    caps = np.array([c[1] for c in ACN_FLEET])
    p_obc = np.array([c[2] for c in ACN_FLEET])
    share = np.array([c[3] for c in ACN_FLEET])
    e_kwh_delivered = np.asarray(e_kwh_delivered, dtype=float)
    n = e_kwh_delivered.size
    u = rng.random(n)
    spread = rng.uniform(0.85, 1.15, n)
    spread_p = rng.uniform(0.9, 1.1, n)
    fits = 0.8 * caps[None, :] >= e_kwh_delivered[:, None]
    w = np.where(fits, share[None, :], 0.0)
    any_fit = fits.any(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cdf = np.cumsum(w, axis=1) / w.sum(axis=1, keepdims=True)
    k = np.minimum(np.sum(cdf <= u[:, None], axis=1), len(caps) - 1)
    e_kwh = np.where(any_fit, np.maximum(caps[k] * spread, e_kwh_delivered / 0.8),
                     e_kwh_delivered / 0.8)
    p_ev = np.where(any_fit, p_obc[k] * spread_p, p_obc[-1])
    soc_target = np.full(n, 0.9)
    soc_arrival = soc_target - e_kwh_delivered / e_kwh
    with np.errstate(divide="ignore", invalid="ignore"):
        p_avg = np.where(stay_h > 0, e_kwh_delivered / stay_h, np.nan)
    p_max = np.maximum(p_ev, p_avg)
    return e_kwh, soc_arrival, soc_target, p_max


#: The two dates of an ACN window in a file name, with any separator (``_``, a space, ...).
_WINDOW_RE = re.compile(r"(\d{4}-\d{2}-\d{2})\D+?(\d{4}-\d{2}-\d{2})")


def window_of(name: str) -> str | None:
    """The window ``"YYYY-MM-DD_YYYY-MM-DD"`` of an ACN file name, or None without dates."""
    m = _WINDOW_RE.search(name)
    return f"{m.group(1)}_{m.group(2)}" if m else None


def acn_files(path: str | Path, windows: tuple[str, ...] | None = None) -> list[Path]:
    """The session files of an ACN site folder (``*.csv.gz``, ``*.csv``) of the given windows.

    Parameters
    ----------
    path : str or Path
        The folder, or one file (then ``windows`` is not applied).
    windows : tuple of str or None
        Windows ``"YYYY-MM-DD_YYYY-MM-DD"`` to keep, matched on the two dates in each file
        name whatever separates them; None keeps every file.

    Raises
    ------
    DataError
        No matching file; the message lists the files found.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise DataError(f"ACN sessions not found: {path} (no such file or folder)")
    found = sorted(path.glob("*.csv.gz")) + sorted(path.glob("*.csv"))
    files = found if windows is None else [f for f in found if window_of(f.name) in set(windows)]
    if not files:
        names = ", ".join(repr(f.name) for f in found) or "no *.csv or *.csv.gz file"
        raise DataError(f"no ACN session file of windows {list(windows or [])} under {path} "
                        f"(found: {names})")
    return files


def read_acn_caltech(
    path: str | Path,
    windows: tuple[str, ...] | None = ACN_DEFAULT_WINDOWS,
    plugs_per_station: int = 2,
    tz: str = "US/Pacific",
    seed: int = 20190501,
    source: str = "acn-caltech",
) -> EvHistory:
    """Read the sessions of an ACN-Data site and derive capacity, SoC and EV power.

    Parameters
    ----------
    path : str or Path
        The site folder (``*.csv.gz``, ``*.csv``; e.g. ``acn-caltech-sessions``) or one file.
    windows : tuple of str or None
        Windows to use (see :func:`acn_files`); ``None`` uses every file of the folder.
    plugs_per_station : int, default 2
        Parking spots of the modelled station (EVSEs grouped per station-day).
    tz : str, default "US/Pacific"
        Local time zone of the garage (day types, clock hours).
    seed : int
        Seed of the derivation and of the EVSE grouping (reproducible).
    source : str
        Label of the history (:attr:`EvHistory.source`).

    Raises
    ------
    DataError
        No file (the message lists what was found), missing columns, or no valid session.
    """
    path = Path(path)
    files = acn_files(path, windows)
    if plugs_per_station < 1:
        raise DataError(f"plugs_per_station must be >= 1, got {plugs_per_station}")
    rng = np.random.default_rng(seed)
    dropped: dict[str, int] = {}
    parts = []
    groups = []
    for f in files:
        try:
            raw = pd.read_csv(f)
        except Exception as exc:
            raise DataError(f"{f}: cannot read CSV ({exc})") from exc
        _require(raw, ACN_COLUMNS, f)
        n0 = len(raw)
        evses_all = sorted(set(raw["station_id"].dropna().astype(str)))
        raw = raw.dropna(subset=list(ACN_COLUMNS))
        count_dropped(dropped, "missing value", n0 - len(raw))
        arrival = pd.to_datetime(raw["arrival"], utc=True, errors="coerce")
        departure = pd.to_datetime(raw["departure"], utc=True, errors="coerce")
        e_del = pd.to_numeric(raw["delivered_energy (kWh)"], errors="coerce").to_numpy(float)
        bad_e = ~(e_del > 0)
        count_dropped(dropped, "non-positive delivered energy", bad_e.sum())
        keep = ~bad_e
        arrival, departure, e_del = arrival[keep], departure[keep], e_del[keep]
        evse = raw["station_id"].astype(str).to_numpy()[keep]
        stay_h = (departure - arrival).dt.total_seconds().to_numpy() / 3600.0
        e_kwh, soc_a, soc_t, p_max = derive_fleet(e_del, stay_h, rng)
        frame = pd.DataFrame(
            {
                "arrival": arrival.to_numpy(),
                "departure": departure.to_numpy(),
                "soc_arrival": soc_a,
                "soc_target": soc_t,
                "e_kwh": e_kwh,
                "p_max_kw": p_max,
                "plug": evse,
            }
        )
        frame["arrival"] = pd.to_datetime(frame["arrival"], utc=True)
        frame["departure"] = pd.to_datetime(frame["departure"], utc=True)
        s = finish_sessions(frame, tz, dropped)
        parts.append(s)
        groups.append((f, s, evses_all))
    sessions = pd.concat(parts, ignore_index=True).sort_values("arrival").reset_index(drop=True)
    if sessions.empty:
        raise DataError(f"{path}: no valid session (dropped: {dropped})")
    rows = []
    for _f, s, evses in groups:
        if len(evses) < plugs_per_station:
            continue
        per = s.groupby(["day", "plug"]).size()
        for day in sorted(set(s["day"])):  # days with >= 1 session in the garage are observed
            counts_day = per.loc[day] if day in per.index.get_level_values(0) else pd.Series()
            order = rng.permutation(len(evses))
            for g in range(len(evses) // plugs_per_station):
                ids = [evses[j] for j in order[g * plugs_per_station : (g + 1) * plugs_per_station]]
                n = int(sum(int(counts_day.get(i, 0)) for i in ids))
                rows.append((day, day_type(day), n))
    day_counts = pd.DataFrame(rows, columns=["day", "day_type", "n_sessions"])
    return EvHistory(source, tz, sessions, day_counts, dropped, derived="acn-fleet")
