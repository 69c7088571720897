"""The lock-step HIL on the bundled OCPP site (EVCS2 over OCPP 1.6J, EVCS1 over CAN): a
20-minute window of validation day 2016-06-16 with its load, PV and replayed EV sessions.
The ``bess`` case leaves every charger uncontrolled whatever its protocol (no driver, no
set-point); ``bess_evcs`` controls both, the OCPP one through TxProfiles it accepts."""

from __future__ import annotations

import datetime as dt
import json
import sqlite3

import pytest

from evdispatch.controller.config import load_config
from evdispatch.paths import CONFIG_DIR
from tests.support.hil import scripted_window

DAY = dt.date(2016, 6, 16)
T0 = dt.datetime(2016, 6, 16, 9, 0, tzinfo=dt.timezone(dt.timedelta(hours=2)))
MINUTES = 20

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ocpp_hil(tmp_path_factory, data_dir):
    cfg = load_config(CONFIG_DIR / "ell-sim-ocpp.yaml")
    out = tmp_path_factory.mktemp("hil-ocpp")
    # a reference the uncontrolled site misses by +-10 kW, which the batteries can deliver
    _, _, traces, report = scripted_window(cfg, DAY, T0, MINUTES, 10.0, 1, out, data_dir)
    (out / "report.json").write_text(json.dumps(report))
    return cfg, out, report, traces


def _setpoints(db, device: str) -> list[dict]:
    con = sqlite3.connect(db)
    try:
        rows = con.execute("SELECT message FROM setpoints WHERE device = ?", (device,))
        return [json.loads(r[0]) for r in rows]
    finally:
        con.close()


def _limits_measured(db, device: str) -> list[float]:
    con = sqlite3.connect(db)
    try:
        rows = con.execute("SELECT message FROM measurements WHERE device = ?", (device,))
        msgs = [json.loads(r[0]) for r in rows]
    finally:
        con.close()
    return [p["limit_kw"] for m in msgs if m.get("valid") for p in m.get("plugs", [])
            if p.get("limit_kw") is not None]


def test_every_case_ran_every_cycle(ocpp_hil):
    cfg, _, _, traces = ocpp_hil
    n_cycles = MINUTES * 60 // int(cfg.realtime.period_s)
    for case in ("bess", "bess_evcs"):
        assert traces[case].cycles >= n_cycles - 1, case
        assert traces[case].fallbacks == 0, case


def test_bess_case_leaves_every_charger_uncontrolled_whatever_its_protocol(ocpp_hil):
    cfg, out, _, _ = ocpp_hil
    for st in cfg.devices_of("evcs"):
        assert _setpoints(out / "bess.db", st.id) == [], st.id
    assert _setpoints(out / "bess.db", "BESS1")  # the batteries are controlled


def test_bess_evcs_case_sends_the_ocpp_charger_profiles_it_accepts(ocpp_hil):
    cfg, out, report, _ = ocpp_hil
    sent = _setpoints(out / "bess_evcs.db", "EVCS2")
    n_cycles = MINUTES * 60 // int(cfg.realtime.period_s)
    assert len(sent) >= n_cycles - 1
    assert set(sent[-1]["limits_kw"]) <= {"T2-1", "T2-2"}
    # the charger reports the TxProfile (or its fail-safe default) in force on each plug
    measured = _limits_measured(out / "bess_evcs.db", "EVCS2")
    assert measured and all(0.0 <= x <= 22.0 + 1e-6 for x in measured)
    assert report["bess_evcs"]["mae_kw"] < report["no_control"]["mae_kw"]
