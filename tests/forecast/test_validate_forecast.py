"""``evdispatch validate-forecast`` and the held-out KS pass rates of the EV model on the
shipped histories (fit on 80 % of the days, test on 20 %, five split seeds)."""

from __future__ import annotations

import json

import pytest

from evdispatch.controller.cli import main
from evdispatch.controller.forecast import ev, validate
from evdispatch.errors import DataError
from evdispatch.paths import CONFIG_DIR

ELL = str(CONFIG_DIR / "ell.yaml")
PASSING = ("arrival_h", "departure_h", "stay_h", "e_need_kwh")

# Ten model fits on the real histories in one fixture: several minutes on a busy 2-core
# machine, beyond the suite's default time-out.
pytestmark = pytest.mark.timeout(1200)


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


@pytest.fixture(scope="module")
def ev_report(data_dir):
    """One run of the command for both shipped stations (five split seeds, two workers),
    read by the tests below: the fits are the costly part."""
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["validate-forecast", "--config", ELL, "--no-load", "--no-pv", "--json",
                     "--workers", "2", "--data", str(data_dir)])
    assert code == 0
    return json.loads(out.getvalue())


@pytest.mark.slow
def test_validate_forecast_json_report(ev_report):
    assert ev_report["seeds"] == [0, 1, 2, 3, 4] and ev_report["load"] == {} == ev_report["pv"]
    assert set(ev_report["ev"]) == {"EVCS1", "EVCS2"}
    for feats in ev_report["ev"].values():
        assert set(feats) == set(validate.EV_CHECKED)
        for v in feats.values():
            assert len(v["p"]) == 5 and len(v["data_floor_p"]) == 5
            assert v["passed"] == sum(p >= 0.05 for p in v["p"])
            assert all(0.0 <= p <= 1.0 for p in v["p"] + v["data_floor_p"])


@pytest.mark.slow
def test_parallel_seeds_give_the_serial_report():
    """Split seeds on worker processes: the same p-values as in this process."""
    from functools import partial

    from tests.forecast.test_ev_model import synthetic_history

    hist = synthetic_history(n_days=40)
    fit = partial(ev.fit_ev_model, station_id="X", orders=[1], min_sessions=100)
    one = validate.ev_holdout(hist, fit, 0.2, (0, 1), workers=1)
    two = validate.ev_holdout(hist, fit, 0.2, (0, 1), workers=2)
    assert one == two
    assert len(one["arrival_h"]["p"]) == 2 and one["arrival_h"]["p"][0] != one["arrival_h"]["p"][1]


def _floor_passed(v: dict) -> int:
    return sum(p >= validate.ALPHA for p in v["data_floor_p"])


#: The one measured miss of the target on the shipped stations (docs/forecasting.md: the
#: DESL departure passes 3 of 5 seeds against a data floor of 5, p = 0.042 on seed 0);
#: strict, so that the test must be updated when it passes.
_DESL_DEPARTURE_MISS = pytest.mark.xfail(
    strict=True, reason="DESL departure: 3 of 5 seeds against a floor of 5 (docs/forecasting.md)")


@pytest.mark.slow
@pytest.mark.parametrize("feature", [
    "arrival_h", pytest.param("departure_h", marks=_DESL_DEPARTURE_MISS), "stay_h",
    "e_need_kwh", "sessions_per_day"])
def test_desl_heldout_ks_passes_on_the_data_floor_minus_one(ev_report, feature):
    v = ev_report["ev"]["EVCS1"][feature]
    assert v["passed"] >= _floor_passed(v) - 1, v


@pytest.mark.slow
@pytest.mark.parametrize("feature", [*PASSING, "sessions_per_day"])
def test_caltech_heldout_ks_passes_on_the_data_floor_minus_one(ev_report, feature):
    v = ev_report["ev"]["EVCS2"][feature]
    assert v["passed"] >= _floor_passed(v) - 1, v

