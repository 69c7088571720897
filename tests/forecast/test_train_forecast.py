"""`evdispatch train` / `forecast` and evdispatch.controller.forecast.train."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from evdispatch.controller.cli import main
from evdispatch.controller.config import load_config
from evdispatch.controller.forecast import train as T
from evdispatch.errors import DataError
from evdispatch.paths import CONFIG_DIR

ELL = CONFIG_DIR / "ell.yaml"


def _no_ev(cfg):
    return cfg.model_copy(update={"resources": cfg.resources.model_copy(update={"evcs": []})})


@pytest.mark.slow
def test_train_all_loads_and_pv(data_dir, tmp_path):
    cfg = _no_ev(load_config(ELL))
    rows = T.train_all(cfg, data_dir, tmp_path, progress=False)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["load-L1-ELLA.json", "load-L2-ELLB.json", "pv-analog.json"]
    assert T.models_exist(cfg, tmp_path)
    kinds = [r["kind"] for r in rows]
    assert kinds.count("load") == 8 and kinds.count("pv") == 1
    for r in rows:
        assert set(T.SUMMARY_COLUMNS) <= set(r)
        assert np.isfinite(r["E"]) and r["E"] == pytest.approx(r["A"] + r["B"] + r["R"])
    pv_row = next(r for r in rows if r["kind"] == "pv")
    assert pv_row["order"] == 30 and "covers" in pv_row["note"]
    cover = float(pv_row["note"].split("covers ")[1].split("%")[0])
    assert cover >= 80.0
    d = json.loads((tmp_path / "load-L1-ELLA.json").read_text())
    assert d["kind"] == "load" and set(d["types"]) == {"mon-thu", "fri", "sat", "sun"}
    # the shipped model files are small
    assert all(p.stat().st_size < 400_000 for p in tmp_path.iterdir())
    table = T.format_summary(rows)
    assert "lowrank+ar1 mon-thu" in table and "analog-ensemble" in table


def test_train_without_data_folder_is_a_clear_error(tmp_path, capsys):
    cfg = load_config(ELL)
    with pytest.raises(DataError, match="data folder not found"):
        T.train_all(cfg, tmp_path / "nope", tmp_path, progress=False)
    rc = main(["train", "--config", str(ELL), "--data", str(tmp_path / "nope"),
               "--models", str(tmp_path / "m"), "--no-progress"])
    assert rc == 2
    assert "data folder not found" in capsys.readouterr().err


@pytest.mark.slow
def test_forecast_command_writes_csvs_and_plots(tmp_path, capsys):
    out = tmp_path / "fc"
    rc = main(["forecast", "--config", str(ELL), "--date", "2016-06-26", "--out", str(out),
               "--scenarios", "2x2x3", "--seed", "3"])
    assert rc == 0
    for f in ("weights.csv", "bus_p_kw.csv", "bus_q_kvar.csv", "load_scenarios.csv",
              "pv_scenarios.csv", "ev_sessions.csv", "ev.png", "pv.png", "load.png"):
        assert (out / f).stat().st_size > 0, f
    w = pd.read_csv(out / "weights.csv")
    assert len(w) == 12 and w["weight"].sum() == pytest.approx(1.0)
    p = pd.read_csv(out / "bus_p_kw.csv")
    assert len(p) == 12 * 288 and list(p.columns[:3]) == ["scenario", "time", "B01"]
    pvs = pd.read_csv(out / "pv_scenarios.csv")
    assert set(pvs["plant"]) == {"PV1", "PV2", "PV3"}
    assert {"q5", "q50", "q95", "band_q05", "band_q95"} <= set(pvs.columns)
    ev = pd.read_csv(out / "ev_sessions.csv")
    assert set(ev["ev_scenario"]) <= {0, 1} and set(ev["station"]) <= {"EVCS1", "EVCS2"}
    assert "12 scenarios (2 EV x 2 load x 3 PV)" in capsys.readouterr().out


@pytest.mark.slow
def test_forecast_command_realizations(data_dir, tmp_path):
    out = tmp_path / "fc"
    assert main(["forecast", "--config", str(ELL), "--date", "2016-06-16", "--out", str(out),
                 "--scenarios", "1x2x3", "--data", str(data_dir), "--loo"]) == 0
    pvs = pd.read_csv(out / "pv_scenarios.csv")
    loads = pd.read_csv(out / "load_scenarios.csv")
    assert "realized" in pvs.columns and pvs["realized"].max() > 1.0
    assert "realized" in loads.columns and loads["realized"].max() > 1.0


def test_forecast_command_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["forecast", "--config", str(ELL), "--date", "16.06.2016", "--out", str(tmp_path)])
    capsys.readouterr()
    # the scenario counts are checked by the command (one line naming them, exit 2)
    assert main(["forecast", "--config", str(ELL), "--date", "2016-06-16", "--out",
                 str(tmp_path / "o"), "--scenarios", "5by5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--scenarios" in err and "'5by5'" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_parallel_train_writes_the_models_of_the_serial_train(tmp_path):
    """Tasks in worker processes give the files and rows of the in-process train; a failing
    task's error reaches the caller."""
    from evdispatch.controller.config import EvHistorySource
    from tests.forecast.test_ev_sources import write_csv

    for i in (1, 2):
        write_csv(tmp_path / f"h{i}.csv", n_days=30, seed=i)
    cfg = load_config(ELL)
    evcs = [st.model_copy(update={"history": EvHistorySource(
        format="sessions-csv", path=str(tmp_path / f"h{i}.csv"), tz="Europe/Zurich")})
        for i, st in zip((1, 2), cfg.resources.evcs, strict=True)]
    small = cfg.model_copy(update={"resources": cfg.resources.model_copy(
        update={"evcs": evcs, "loads": [], "pv": []})})
    rows = {}
    for workers in (1, 2):
        rows[workers] = T.train_all(small, tmp_path, tmp_path / f"w{workers}", progress=False,
                                    workers=workers)
    ids = [r["id"] for r in rows[1]]
    assert ids == [r["id"] for r in rows[2]] and ids == sorted(ids) and set(ids) == {"EVCS1", "EVCS2"}
    for a, b in zip(rows[1], rows[2], strict=True):
        assert {k: v for k, v in a.items() if k != "seconds"} == \
            {k: v for k, v in b.items() if k != "seconds"}
    for sid in ("EVCS1", "EVCS2"):
        d1, d2 = (json.loads((tmp_path / f"w{w}" / f"ev-{sid}.json").read_text())
                  for w in (1, 2))
        d1["meta"].pop("train_s")
        d2["meta"].pop("train_s")
        assert d1 == d2
    assert d1["groups"] != json.loads((tmp_path / "w1" / "ev-EVCS1.json").read_text())["groups"]
    bad = small.model_copy(update={"resources": small.resources.model_copy(update={"evcs": [
        evcs[0], evcs[1].model_copy(update={"history": EvHistorySource(
            format="sessions-csv", path=str(tmp_path / "missing.csv"))})]})})
    with pytest.raises(DataError, match="missing.csv"):
        T.train_all(bad, tmp_path, tmp_path / "bad", progress=False, workers=2)
