"""``evdispatch validate-forecast`` and the held-out KS pass rates of the EV model on the
shipped histories (fit on 80 % of the days, test on 20 %, five split seeds)."""

from __future__ import annotations

import json

import pytest

from evdispatch.controller.cli import main
from evdispatch.controller.forecast import ev, validate
from evdispatch.controller.forecast.ev_data import read_acn_caltech, read_desl_level3
from evdispatch.controller.paths import CONFIG_DIR
from evdispatch.errors import DataError

ELL = str(CONFIG_DIR / "ell.yaml")
PASSING = ("arrival_h", "departure_h", "stay_h", "e_need_kwh")


def test_bad_input_exits_2(capsys, data_dir):
    assert main(["validate-forecast", "--config", ELL, "--station", "NOPE",
                 "--data", str(data_dir)]) == 2
    assert "no such EVCS" in capsys.readouterr().err
    for bad in (["--holdout", "1.5"], ["--seeds", "a,b"]):
        with pytest.raises(SystemExit) as exc:
            main(["validate-forecast", "--config", ELL, *bad])
        assert exc.value.code == 2
    with pytest.raises(DataError, match="empty split"):
        validate.split_days(list(range(3)), 0.1, 0)


def test_split_days_is_a_partition():
    train, test = validate.split_days(list(range(50)), 0.2, 3)
    assert len(test) == 10 and sorted(train + test) == list(range(50))
    assert validate.split_days(list(range(50)), 0.2, 3) == (train, test)
    assert validate.split_days(list(range(50)), 0.2, 4) != (train, test)


@pytest.mark.slow
def test_validate_forecast_json_report(capsys, data_dir):
    code = main(["validate-forecast", "--config", ELL, "--station", "EVCS1", "--seeds", "0",
                 "--no-load", "--no-pv", "--json", "--data", str(data_dir)])
    assert code == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep["ev"]) == {"EVCS1"}
    feats = rep["ev"]["EVCS1"]
    assert set(feats) == set(validate.EV_CHECKED)
    for v in feats.values():
        assert len(v["p"]) == 1 and len(v["data_floor_p"]) == 1
        assert v["passed"] == int(v["p"][0] >= 0.05)
        assert 0.0 <= v["p"][0] <= 1.0


def _pass_rates(hist):
    return validate.ev_holdout(hist, lambda tr: ev.fit_ev_model(tr, "X", seed=0), 0.2,
                               range(5))


@pytest.mark.slow
def test_desl_heldout_ks_passes_on_four_of_five_seeds(data_dir):
    res = _pass_rates(read_desl_level3(data_dir / "desl-level3-ev-sessions"))
    for f in PASSING:
        assert res[f]["passed"] >= 4, (f, res[f])


@pytest.mark.slow
def test_caltech_heldout_ks_passes_on_four_of_five_seeds(data_dir):
    res = _pass_rates(read_acn_caltech(data_dir / "acn-caltech-sessions", plugs_per_station=2))
    for f in PASSING:
        assert res[f]["passed"] >= 4, (f, res[f])
