"""Physics of the simulated charging station (sim_devices/evcs.py), without the CAN bus."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evdispatch.clock import SimClock
from evdispatch.controller.config import Evcs as EvcsCfg
from evdispatch.drivers.evcs_can import ChargingLimitFrame
from evdispatch.drivers.evcs_can.config import EvcsCanDevice
from evdispatch.sim_devices.evcs import EvcsSimulator, share_power, taper_kw

T0 = dt.datetime(2026, 6, 1, 8, 0, tzinfo=dt.UTC)


def station(max_active=2, p_max_kw=172.5, plug_kw=(150.0, 150.0)):
    return EvcsCfg(id="EV1", bus="B02", max_active_plugs=max_active, p_max_kw=p_max_kw,
                   plugs=[{"id": f"P{i + 1}", "p_max_kw": p} for i, p in enumerate(plug_kw)])


DEVICE = EvcsCanDevice(id="EV1", driver="evcs_can", interface="virtual", channel="unused")


def ev(plug=None, e_kwh=60.0, soc=0.2, target=0.8, p_max_kw=150.0, dep_s=7200.0, arr_s=-60.0):
    return {"arrival": T0 + dt.timedelta(seconds=arr_s),
            "departure": T0 + dt.timedelta(seconds=dep_s), "e_kwh": e_kwh,
            "soc_arrival": soc, "soc_target": target, "p_max_kw": p_max_kw, "plug_id": plug}


def sim(sessions, **kw):
    kw.setdefault("preparing_s", 0.0)
    st_cfg = kw.pop("station", station())
    # a manual clock: validity and preparing times pass when the test advances it
    return EvcsSimulator(st_cfg, DEVICE, SimClock(speed=None, start=T0), sessions, **kw)


def test_taper():
    assert taper_kw(0.5, 100.0) == 100.0
    assert taper_kw(0.9, 100.0) == pytest.approx(50.0)
    assert taper_kw(1.0, 100.0) == 0.0
    np.testing.assert_allclose(taper_kw(np.array([0.0, 0.8, 0.95]), 50.0), [50, 50, 12.5])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0, 400), min_size=1, max_size=6), st.floats(0, 600))
def test_share_power(demand, p_max):
    p = share_power(demand, p_max)
    assert np.all(p >= 0) and np.all(p <= np.array(demand) + 1e-9)
    assert p.sum() <= p_max + 1e-6
    # water-filling: the station is either not binding or fully used, and fair
    if sum(demand) > p_max:
        assert p.sum() == pytest.approx(p_max)
        cut = np.array(demand) > p + 1e-9
        if cut.any():
            assert np.all(p[cut] >= p.max() - 1e-6)


def test_charging_integrates_energy_and_stops_at_target():
    s = sim([ev(plug="P2", e_kwh=50.0, soc=0.5, target=0.7, p_max_kw=100.0)])
    s.step(0.0)
    p2 = s.plug("P2")
    assert p2.status == "charging" and s.plug("P1").status == "available"
    e_needed = (0.7 - 0.5) * 50.0
    steps = 0
    while p2.p_kw > 0 or steps == 0:
        soc_before = p2.soc
        s.step(60.0)
        steps += 1
        assert p2.p_kw <= 100.0 + 1e-9
        assert p2.soc - soc_before == pytest.approx(p2.p_kw * 60 / 3600 / 50.0)
        assert steps < 100
    assert p2.soc == pytest.approx(0.7)
    assert p2.e_delivered_kwh == pytest.approx(e_needed)
    s.step(60.0)
    assert p2.status == "suspended" and p2.p_kw == 0.0
    assert s.p_kw == 0.0 and s.q_kvar == 0.0


def test_taper_near_full():
    s = sim([ev(e_kwh=40.0, soc=0.9, target=1.0, p_max_kw=100.0)])
    s.step(0.0)
    s.step(1.0)
    assert s.plugs[0].p_kw == pytest.approx(100.0 * (1 - 0.9) / 0.2, rel=1e-3)


def test_station_limit_shared():
    s = sim([ev(plug="P1"), ev(plug="P2")])
    s.step(0.0)
    s.step(10.0)
    assert [p.p_kw for p in s.plugs] == pytest.approx([86.25, 86.25])
    assert s.p_kw == pytest.approx(172.5)
    # a plug limited below its share leaves the rest to the other
    s.apply_limit(ChargingLimitFrame(0, 30.0, 600.0, 1))
    s.step(10.0)
    assert [p.p_kw for p in s.plugs] == pytest.approx([30.0, 142.5])


def test_limit_expires_to_default():
    s = sim([ev(plug="P1", p_max_kw=120.0)], default_limit_kw=100.0)
    s.step(0.0)
    s.step(1.0)
    assert s.plug("P1").p_kw == pytest.approx(100.0)
    s.apply_limit(ChargingLimitFrame(0, 40.0, 0.3, 7))
    s.step(1.0)
    assert s.plug("P1").p_kw == pytest.approx(40.0) and s.last_request_id == 7
    s.clock.advance(0.35)
    s.step(1.0)
    assert s.plug("P1").p_kw == pytest.approx(100.0)
    assert s.plug("P1").limit_kw is None and s.counters["limits_expired"] == 1
    # a limit above the plug rating is rejected (nothing changes); None clears
    s.apply_limit(ChargingLimitFrame(0, 500.0, None, 8))
    assert s.plug("P1").limit_kw is None and s.counters["limits_rejected"] == 1
    assert s.last_request_id == 7
    s.apply_limit(ChargingLimitFrame(0, 150.0, None, 8))
    assert s.plug("P1").limit_kw == 150.0 and s.plug("P1").limit_until is None
    s.apply_limit(ChargingLimitFrame(0, None, None, 9))
    assert s.plug("P1").limit_kw is None and s.counters["limits_cleared"] == 1


def test_zero_limit_suspends():
    s = sim([ev(plug="P1")])
    s.step(0.0)
    s.apply_limit(ChargingLimitFrame(0, 0.0, 60.0, 1))
    s.step(1.0)
    assert s.plug("P1").status == "suspended" and s.plug("P1").p_kw == 0.0


def test_preparing_then_charging_then_departure():
    s = sim([ev(plug="P1", arr_s=0.0, dep_s=1.5)], preparing_s=0.2)
    s.step(0.0)
    assert s.plug("P1").status == "preparing" and s.plug("P1").p_kw == 0.0
    s.clock.advance(0.25)
    s.step(0.25)
    assert s.plug("P1").status == "charging"
    sid = s.plug("P1").session_id
    assert sid is not None
    s.clock.advance(1.3)
    s.step(1.3)
    p = s.plug("P1")
    assert p.status == "available" and p.session is None and p.p_kw == 0.0
    assert s.counters["sessions_ended"] == 1


def test_max_active_plugs_and_plug_choice():
    s = sim([ev(plug="P2"), ev(plug="P2"), ev()], station=station(max_active=2,
                                                                  plug_kw=(22, 22, 22)))
    s.step(0.0)
    assert [p.session is not None for p in s.plugs] == [True, True, False]
    assert s.plug("P2").session is not None  # the first EV got the plug it asked for
    assert s.counters["sessions_rejected"] == 1 and s.counters["sessions_started"] == 2
    ids = {p.session_id for p in s.plugs if p.session}
    assert len(ids) == 2


def test_fault():
    s = sim([ev(plug="P1")])
    s.step(0.0)
    s.set_fault("P1")
    s.step(1.0)
    assert s.plug("P1").status == "faulted" and s.plug("P1").p_kw == 0.0
    s.set_fault("P1", False)
    s.step(1.0)
    assert s.plug("P1").status == "charging"


def test_sessions_accept_dataclasses_and_reject_bad():
    from dataclasses import dataclass

    import pandas as pd

    @dataclass
    class Visit:
        arrival: object
        departure: object
        e_kwh: float
        soc_arrival: float
        soc_target: float
        p_max_kw: float

    v = Visit(pd.Timestamp(T0), pd.Timestamp(T0 + dt.timedelta(hours=1)), 40, 0.1, 0.9, 11)
    s = sim([v])
    assert s.pending[0].arrival == T0
    with pytest.raises(ValueError, match="departure"):
        sim([ev(dep_s=-120.0)])
    with pytest.raises(ValueError, match="aware"):
        sim([{**ev(), "arrival": dt.datetime(2026, 1, 1)}])
