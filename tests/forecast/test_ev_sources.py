"""EV history sources: the generic sessions CSV, ACN windows under any file naming, the
site-file history field, and a synthetic history whose dependence and energy the fitted
model recovers."""

from __future__ import annotations

import datetime as dt
import gzip

import numpy as np
import pandas as pd
import pytest
from threadpoolctl import threadpool_limits

from evdispatch.controller.config import EvHistorySource
from evdispatch.controller.forecast import ev, metrics
from evdispatch.controller.forecast.ev_data import FEATURE_INDEX, acn_files, read_acn_caltech
from evdispatch.controller.forecast.ev_sources import read_history, read_sessions_csv
from evdispatch.errors import DataError

TZ = "Europe/Zurich"


def true_sessions(n: int, rng: np.random.Generator) -> pd.DataFrame:
    """Arrival ~ N(10 h, 2 h); log stay falls with the arrival (corr about -0.6); energy
    lognormal (median 12 kWh) and independent of both."""
    arr = np.clip(rng.normal(10.0, 2.0, n), 0.5, 22.0)
    stay = np.exp(np.log(4.0) - 0.15 * (arr - 10.0) + rng.normal(0.0, 0.3, n))
    energy = np.exp(rng.normal(np.log(12.0), 0.5, n))
    return pd.DataFrame({"arrival_h": arr, "stay_h": stay, "energy_kwh": energy})


def write_csv(path, n_days: int, seed: int, soc: bool = False) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    day0 = dt.date(2023, 1, 2)
    for i in range(n_days):
        day = day0 + dt.timedelta(days=i)
        t = true_sessions(int(rng.integers(4, 9)), rng)
        start = pd.Timestamp(dt.datetime.combine(day, dt.time(0)), tz=TZ)
        for r in t.itertuples():
            a = start + pd.Timedelta(hours=r.arrival_h)
            row = {"arrival": a.isoformat(), "departure": (a + pd.Timedelta(hours=r.stay_h)).isoformat(),
                   "energy_kwh": round(r.energy_kwh, 4), "plug": f"P{len(rows) % 2}"}
            if soc:
                row |= {"soc_arrival": 0.2, "soc_target": 0.2 + r.energy_kwh / 60.0}
            rows.append(row)
    df = pd.DataFrame(rows)
    df.to_csv(path, index=False)
    return df


def test_synthetic_csv_history_dependence_and_energy_are_recovered(tmp_path):
    p = tmp_path / "sessions.csv"
    write_csv(p, n_days=120, seed=1)
    hist = read_sessions_csv(p, tz=TZ)
    assert hist.derived == "acn-fleet" and hist.dropped == {}
    with threadpool_limits(1):
        model = ev.fit_ev_model(hist, "EVX", orders=range(1, 5), min_sessions=100, seed=0)
    rng = np.random.default_rng(5)
    truth = true_sessions(200_000, rng)
    r_true = np.corrcoef(truth["arrival_h"], truth["stay_h"])[0, 1]
    x = model.sample_sessions(dt.date(2023, 6, 6), 4000, rng=3)
    ix = FEATURE_INDEX
    r_gen = np.corrcoef(x[:, ix["arrival_h"]], x[:, ix["stay_h"]])[0, 1]
    assert r_true < -0.4
    assert abs(r_gen - r_true) < 0.1, (r_gen, r_true)
    e_gen = (x[:, ix["soc_target"]] - x[:, ix["soc_arrival"]]) * x[:, ix["e_kwh"]]
    fresh = true_sessions(800, np.random.default_rng(9))["energy_kwh"].to_numpy()
    assert metrics.ks_test(fresh, e_gen)[1] >= 0.05
    # the chosen variant models the dependence (the univariate one has r = 0)
    assert model.group_for(dt.date(2023, 6, 6)).variant.name != "univariate"


def test_sessions_csv_bad_rows_are_counted_by_reason(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text(
        "arrival,departure,energy_kwh,soc_arrival,soc_target,plug\n"
        "2024-03-04T08:00:00+01:00,2024-03-04T12:00:00+01:00,20,0.2,0.6,A\n"
        "2024-03-04 09:00:00,2024-03-04 12:00:00,20,0.2,0.6,A\n"  # no zone
        "2024-03-04T10:00:00+01:00,2024-03-04T09:00:00+01:00,20,0.2,0.6,B\n"
        "2024-03-04T10:00:00+01:00,2024-03-04T11:00:00+01:00,-1,0.2,0.6,B\n"
        "2024-03-05T10:00:00Z,2024-03-05T11:00:00Z,,0.2,0.6,B\n"
        "2024-03-05T10:00:00Z,2024-03-05T11:00:00Z,10,0.7,0.5,B\n"
    )
    h = read_sessions_csv(p, tz=TZ)
    assert len(h.sessions) == 1 and h.derived is None
    assert h.dropped == {"missing value": 1, "time without zone or unparsable": 1,
                         "non-positive or unparsable energy": 1, "departure <= arrival": 1,
                         "soc_target <= soc_arrival": 1}
    s = h.sessions.iloc[0]
    assert (s.soc_target - s.soc_arrival) * s.e_kwh == pytest.approx(20.0)
    assert s.e_kwh == pytest.approx(50.0) and s.plug == "A"
    assert s.arrival == pd.Timestamp("2024-03-04 07:00", tz="UTC") and s.arrival_h == 8.0


def test_sessions_csv_missing_columns_and_file_are_named(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text("arrival,energy_kwh\n2024-03-04T08:00:00Z,3\n")
    with pytest.raises(DataError, match=r"s.csv: missing column\(s\) \['departure'\]"):
        read_sessions_csv(p)
    with pytest.raises(DataError, match="not found"):
        read_sessions_csv(tmp_path / "nope.csv")


ACN_HEAD = "arrival,departure,delivered_energy (kWh),station_id\n"


def _acn_file(path, rows):
    with gzip.open(path, "wt") as fh:
        fh.write(ACN_HEAD + "\n".join(rows) + "\n")


def test_acn_windows_match_any_file_naming_and_errors_list_the_files(tmp_path):
    rows = ["2019-05-01 08:00:00-07:00,2019-05-01 16:00:00-07:00,15.0,CA-1",
            "2019-05-01 09:00:00-07:00,2019-05-01 12:00:00-07:00,8.0,CA-2"]
    _acn_file(tmp_path / "2019-05-01 2019-08-31.csv.gz", rows)  # ACN's own naming: a space
    _acn_file(tmp_path / "jpl_2019-09-01_2019-12-31.csv.gz", rows)
    assert [f.name for f in acn_files(tmp_path, ("2019-05-01_2019-08-31",))] == [
        "2019-05-01 2019-08-31.csv.gz"]
    assert len(acn_files(tmp_path, None)) == 2
    h = read_acn_caltech(tmp_path, windows=("2019-05-01_2019-08-31",), source="acn:x")
    assert len(h.sessions) == 2 and h.source == "acn:x" and h.derived == "acn-fleet"
    with pytest.raises(DataError) as exc:
        acn_files(tmp_path, ("2020-01-01_2020-02-01",))
    msg = str(exc.value)
    assert "'2019-05-01 2019-08-31.csv.gz'" in msg and "'jpl_2019-09-01_2019-12-31.csv.gz'" in msg
    with pytest.raises(DataError, match="no such file or folder"):
        acn_files(tmp_path / "missing")
    (tmp_path / "bad.csv").write_text("arrival,departure\n1,2\n")
    with pytest.raises(DataError, match=r"bad.csv: missing column"):
        read_acn_caltech(tmp_path, windows=None)


def test_history_field_of_the_site_file_selects_the_reader(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    write_csv(site / "mine.csv", n_days=3, seed=0, soc=True)
    src = EvHistorySource(format="sessions-csv", path="mine.csv", tz=TZ)
    h = read_history(src, data_dir=tmp_path / "nodata", site_dir=site)
    assert h.source == "sessions-csv:mine.csv" and h.derived is None and len(h.sessions) > 8
    data = tmp_path / "data"
    (data / "acn-x").mkdir(parents=True)
    _acn_file(data / "acn-x" / "2019-05-01 2019-08-31.csv.gz",
              ["2019-05-01 08:00:00-07:00,2019-05-01 16:00:00-07:00,15.0,CA-1"])
    h = read_history(EvHistorySource(format="acn", path="data:acn-x"), data_dir=data,
                     site_dir=site)
    assert h.tz == "US/Pacific" and len(h.sessions) == 1
    with pytest.raises(DataError, match="unknown EV history"):
        read_history("caltech", data_dir=data)
    with pytest.raises(ValueError):
        EvHistorySource(format="acn", path="x", tz="Mars/Olympus")
