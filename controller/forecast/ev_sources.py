"""EV history sources chosen per station in the site file, and the generic sessions CSV.

The ``history`` of an EVCS in the site YAML is one of

- ``desl-level3`` or ``acn-caltech``: the shipped histories of the data folder;
- ``{format: desl-level3 | acn | sessions-csv, path: ..., tz: ..., windows: [...]}``: any
  history; ``path`` is relative to the site file's folder, or to the data folder with the
  prefix ``data:``.

Generic sessions CSV (``format: sessions-csv``), one row per charging session, the export a
lab can make from its own charger back-end. Columns (header names as written here; others
are ignored):

``arrival``, ``departure`` (required)
    Plug-in and plug-out times, ISO 8601 with their UTC offset or ``Z``
    (``2024-03-04T08:15:00+01:00``); a time without zone is a bad row.
``energy_kwh`` (required)
    Energy delivered to the EV [kWh] > 0.
``soc_arrival``, ``soc_target`` (optional, together)
    SoC at plug-in and at plug-out (or the user's target) [-] in [0, 1]. With both, every
    feature is measured and the capacity is the lossless-equivalent
    ``energy_kwh / (soc_target - soc_arrival)`` (as for DESL).
``capacity_kwh`` (optional)
    Battery capacity [kWh]; with ``soc_arrival`` but no ``soc_target`` the target is
    ``soc_arrival + energy_kwh / capacity_kwh``.
``p_max_kw`` (optional)
    The EV's maximum charging power in the session [kW]; default the fleet rule of
    :func:`evdispatch.controller.forecast.ev_data.derive_fleet`.
``plug`` (optional)
    Plug or EVSE id (default ``"1"``).

Without SoC at arrival only arrival, stay and energy are measured; the capacity, SoCs and EV
power are derived as for ACN data and the model fits the measured ones only. The local day
and clock hour of a session are those of ``tz`` (default UTC).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from evdispatch.controller.forecast.ev_data import (
    EvHistory,
    count_dropped,
    day_type,
    derive_fleet,
    finish_sessions,
    read_acn_caltech,
    read_desl_level3,
)
from evdispatch.errors import DataError

__all__ = ["SESSIONS_CSV_REQUIRED", "SESSIONS_CSV_OPTIONAL", "read_sessions_csv",
           "history_label", "history_path", "read_history"]

SESSIONS_CSV_REQUIRED = ("arrival", "departure", "energy_kwh")
SESSIONS_CSV_OPTIONAL = ("soc_arrival", "soc_target", "capacity_kwh", "p_max_kw", "plug")
_ZONED = r"(?:Z|[+-]\d{2}:?\d{2})\s*$"
#: Zone of each format's local days when the site file does not give one.
DEFAULT_TZ = {"desl-level3": "Europe/Zurich", "acn": "US/Pacific", "sessions-csv": "UTC"}


def _times(col: pd.Series) -> pd.Series:
    text = col.astype("string").str.strip()
    zoned = text.str.contains(_ZONED, regex=True, na=False)
    t = pd.to_datetime(text.where(zoned), utc=True, errors="coerce", format="ISO8601")
    return t


def read_sessions_csv(path: str | Path, tz: str = "UTC", seed: int = 20190501,
                      source: str | None = None) -> EvHistory:
    """Read a generic sessions CSV (columns in the module docstring).

    Parameters
    ----------
    path : str or Path
        The CSV file (optionally ``.gz``).
    tz : str, default "UTC"
        Zone of the local days and clock hours of the history's site.
    seed : int
        Seed of the derived features (when SoCs are missing).
    source : str, optional
        Label of the history (default ``sessions-csv:<file name>``).

    Returns
    -------
    EvHistory
        Observed days are the days with at least one session.

    Raises
    ------
    DataError
        Missing file, unreadable CSV, missing columns (the message names them and lists the
        columns found), or no valid session.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"sessions CSV not found: {path}")
    try:
        raw = pd.read_csv(path, dtype=str)
    except Exception as exc:  # pandas raises several types on malformed files
        raise DataError(f"{path}: cannot read CSV ({exc})") from exc
    missing = [c for c in SESSIONS_CSV_REQUIRED if c not in raw.columns]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; found {list(raw.columns)}")
    if ("soc_target" in raw.columns) and ("soc_arrival" not in raw.columns):
        raise DataError(f"{path}: column soc_target needs soc_arrival")
    dropped: dict[str, int] = {}
    n0 = len(raw)
    raw = raw.dropna(subset=list(SESSIONS_CSV_REQUIRED))
    count_dropped(dropped, "missing value", n0 - len(raw))
    arrival, departure = _times(raw["arrival"]), _times(raw["departure"])
    count_dropped(dropped, "time without zone or unparsable",
                  int((arrival.isna() | departure.isna()).sum()))
    num = {c: pd.to_numeric(raw[c], errors="coerce").to_numpy(float)
           for c in ("energy_kwh", *SESSIONS_CSV_OPTIONAL[:-1]) if c in raw.columns}
    e = num["energy_kwh"]
    bad_e = ~(e > 0)
    count_dropped(dropped, "non-positive or unparsable energy", int(bad_e.sum()))
    stay_h = (departure - arrival).dt.total_seconds().to_numpy() / 3600.0
    rng = np.random.default_rng(seed)
    e_fleet, soc_a, soc_t, p_fleet = derive_fleet(np.where(bad_e, 1.0, e), stay_h, rng)
    measured = "soc_arrival" in num
    if measured:
        soc_a = num["soc_arrival"]
        if "soc_target" in num:
            soc_t = num["soc_target"]
        elif "capacity_kwh" in num:
            soc_t = soc_a + e / num["capacity_kwh"]
        else:
            raise DataError(f"{path}: column soc_arrival needs soc_target or capacity_kwh")
        no_charge = ~(soc_t > soc_a)
        count_dropped(dropped, "soc_target <= soc_arrival", int((no_charge & ~bad_e).sum()))
        bad_e = bad_e | no_charge
        with np.errstate(divide="ignore", invalid="ignore"):
            e_kwh = np.where(soc_t > soc_a, e / (soc_t - soc_a), np.nan)
    else:
        e_kwh = e_fleet
    p_max = num["p_max_kw"] if "p_max_kw" in num else p_fleet
    frame = pd.DataFrame({"arrival": arrival, "departure": departure, "soc_arrival": soc_a,
                          "soc_target": soc_t, "e_kwh": e_kwh, "p_max_kw": p_max,
                          "plug": raw["plug"].fillna("1") if "plug" in raw.columns else "1"},
                         index=raw.index)
    frame = frame[~bad_e & arrival.notna().to_numpy() & departure.notna().to_numpy()]
    sessions = finish_sessions(frame, tz, dropped)
    if sessions.empty:
        raise DataError(f"{path}: no valid session (dropped: {dropped})")
    counts = sessions.groupby("day").size()
    day_counts = pd.DataFrame({"day": list(counts.index),
                               "day_type": [day_type(d) for d in counts.index],
                               "n_sessions": counts.to_numpy(dtype=int)})
    return EvHistory(source or f"sessions-csv:{path.name}", tz, sessions, day_counts, dropped,
                     derived=None if measured else "acn-fleet")


def history_label(history) -> str:
    """The text a model records as its history: the name, or ``format:path``."""
    if isinstance(history, str):
        return history
    return f"{history.format}:{history.path}"


def history_path(path: str, data_dir: Path, site_dir: Path | None) -> Path:
    """A history path: ``data:REL`` under the data folder, else relative to the site file."""
    if path.startswith("data:"):
        return Path(data_dir) / path[len("data:"):]
    p = Path(path).expanduser()
    if p.is_absolute() or site_dir is None:
        return p
    return Path(site_dir) / p


def read_history(history, data_dir: str | Path, plugs_per_station: int = 2,
                 site_dir: str | Path | None = None) -> EvHistory:
    """Read a station's history as given in the site file.

    Parameters
    ----------
    history : str or EvHistorySource
        ``"desl-level3"``, ``"acn-caltech"`` or a source object (``format``, ``path``,
        ``tz``, ``windows``).
    data_dir : path
        The data folder (shipped histories and ``data:`` paths).
    plugs_per_station : int
        Parking spots of the station (ACN station-days).
    site_dir : path, optional
        Folder of the site file (relative paths).
    """
    data_dir = Path(data_dir)
    if isinstance(history, str):
        if history == "desl-level3":
            return read_desl_level3(data_dir / "desl-level3-ev-sessions")
        if history == "acn-caltech":
            return read_acn_caltech(data_dir / "acn-caltech-sessions",
                                    plugs_per_station=plugs_per_station)
        raise DataError(f"unknown EV history {history!r}; expected 'desl-level3', "
                        "'acn-caltech' or {format, path}")
    label = history_label(history)
    path = history_path(history.path, data_dir, Path(site_dir) if site_dir else None)
    tz = history.tz or DEFAULT_TZ[history.format]
    if history.format == "desl-level3":
        h = read_desl_level3(path, tz=tz)
        h.source = label
        return h
    if history.format == "acn":
        windows = tuple(history.windows) if history.windows is not None else None
        return read_acn_caltech(path, windows=windows, plugs_per_station=plugs_per_station,
                                tz=tz, source=label)
    if history.format == "sessions-csv":
        return read_sessions_csv(path, tz=tz, source=label)
    raise DataError(f"unknown EV history format {history.format!r}")

