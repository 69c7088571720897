"""Overrides through the real safety envelope and cycle logic (no sockets): validation names
the field, a BESS set-point and a plug cap are clamped like the MPC's, ``safe`` and ``hold``
modes, TTLs on the daemon's clock, and every change recorded as an event."""

from __future__ import annotations

import datetime as dt

import pytest

from evdispatch.controller.config import parse_config
from evdispatch.controller.realtime.loop import Cycle
from evdispatch.controller.realtime.snapshot import MeasurementCache
from evdispatch.controller.web.overrides import InputError, OverrideBook, parse_override
from evdispatch.messages import BessMeasurement, EvcsMeasurement, PlugState
from tests.support.sites import site_dict

T0 = dt.datetime(2026, 6, 16, 10, tzinfo=dt.UTC)


class Clock:
    def __init__(self):
        self.t = T0

    def now(self):
        return self.t


class Bus:
    prefix = "t"

    def __init__(self):
        self.sent = []

    def publish(self, key, msg):
        self.sent.append((key, msg))


@pytest.fixture
def rig():
    d = site_dict()
    d["devices"].append({"id": "EVCS1", "driver": "evcs_can", "interface": "virtual",
                         "channel": "t-ov"})
    cfg = parse_config(d)
    clock, bus = Clock(), Bus()
    cache = MeasurementCache(cfg, clock.now)
    cycle = Cycle(cfg, bus, cache, clock.now)
    events = []
    book = OverrideBook(cfg, clock.now, lambda *e: events.append(e))
    cache.put("m", BessMeasurement(device="BESS1", valid=True, ts=T0, p_kw=0.0, soc=0.895,
                                   p_charge_max_kw=50.0, p_discharge_max_kw=50.0))
    cache.put("m", EvcsMeasurement(device="EVCS1", valid=True, ts=T0, plugs=[
        PlugState(plug="P1", status="charging", p_kw=10.0),
        PlugState(plug="P2", status="charging", p_kw=10.0)]))
    yield cfg, clock, bus, cycle, book, events
    cycle.close()


def _sent(bus, device):
    return [m for k, m in bus.sent if k == f"t/cmd/{device}"]


def test_bess_override_is_clamped_by_the_soc_window(rig):
    cfg, clock, bus, cycle, book, events = rig
    book.add(parse_override(cfg, {"kind": "bess", "device": "BESS1", "p_kw": 40.0,
                                  "ttl_s": 60}), "operator")
    sent = book.apply(cycle)
    (sp,) = _sent(bus, "BESS1")
    # soc 0.895 of 100 kWh, soc_max 0.9: 0.5 kWh left over the set-point's validity.
    assert sp.p_kw == pytest.approx(0.5 * 3600 / cycle.envelope.validity_s)
    assert [c.device for c in sent.clamps] == ["BESS1"]
    assert events[0][:2] == ("override", "web:operator")


def test_plug_cap_keeps_the_other_plug_and_lapses_on_the_daemons_clock(rig):
    cfg, clock, bus, cycle, book, events = rig
    book.add(parse_override(cfg, {"kind": "plug", "device": "EVCS1", "plug": "P2",
                                  "p_max_kw": 7.0, "ttl_s": 30}), "operator")
    book.apply(cycle)
    (sp,) = _sent(bus, "EVCS1")
    # Without an MPC limit yet, P1 keeps its rating; 22 + 7 fits the station's 30 kW.
    assert sp.limits_kw == {"P1": 22.0, "P2": 7.0}
    clock.t += dt.timedelta(seconds=31)
    assert book.apply(cycle) is None and book.active == {}
    assert "lapsed" in events[-1][2]
    cycle.cache.put("m", EvcsMeasurement(device="EVCS1", valid=True, ts=clock.t, plugs=[
        PlugState(plug="P1", status="charging"), PlugState(plug="P2", status="charging")]))
    book.add(parse_override(cfg, {"kind": "plug", "device": "EVCS1", "plug": "P1",
                                  "p_max_kw": 22.0, "ttl_s": 30}), "operator")
    book.add(parse_override(cfg, {"kind": "plug", "device": "EVCS1", "plug": "P2",
                                  "p_max_kw": 22.0, "ttl_s": 30}), "operator")
    sent = book.apply(cycle)
    limits = _sent(bus, "EVCS1")[-1].limits_kw
    assert sum(limits.values()) == pytest.approx(30.0)  # the station's rating still holds
    assert any("station rating" in c.reason for c in sent.clamps)
    # The MPC's limits are the base: a cap lowers them, never raises them.
    book.apply(cycle, mpc_setpoints=[type(sp)(device="EVCS1", limits_kw={"P1": 5.0, "P2": 3.0},
                                              valid_until=T0, ts=T0)])
    assert _sent(bus, "EVCS1")[-1].limits_kw == {"P1": 5.0, "P2": 3.0}


def test_safe_and_hold_modes(rig):
    cfg, clock, bus, cycle, book, events = rig
    book.add(parse_override(cfg, {"kind": "mode", "mode": "safe", "ttl_s": 60}), "op")
    book.apply(cycle)
    assert _sent(bus, "BESS1")[-1].p_kw == 0.0
    assert set(_sent(bus, "EVCS1")[-1].limits_kw.values()) == {0.0}
    book.add(parse_override(cfg, {"kind": "mode", "mode": "hold", "ttl_s": 60}), "op")
    assert [o.mode for o in book.active.values()] == ["hold"]  # replaces the safe mode
    assert any("replaced" in e[2] for e in events)
    book.add(parse_override(cfg, {"kind": "mode", "mode": "auto", "ttl_s": 60}), "op")
    assert book.active == {}


@pytest.mark.parametrize(("body", "field"), [
    ({"kind": "plug", "device": "EVCS1", "plug": "P9", "p_max_kw": 5, "ttl_s": 9}, "plug"),
    ({"kind": "plug", "device": "EVCS1", "plug": "P1", "p_max_kw": 23, "ttl_s": 9}, "p_max_kw"),
    ({"kind": "plug", "device": "BESS1", "plug": "P1", "p_max_kw": 5, "ttl_s": 9}, "device"),
    ({"kind": "bess", "device": "BESS1", "p_kw": -51, "ttl_s": 9}, "p_kw"),
    ({"kind": "bess", "device": "BESS1", "p_kw": 1, "ttl_s": -1}, "ttl_s"),
    ({"kind": "bess", "device": "BESS1", "p_kw": 1, "ttl_s": True}, "ttl_s"),
    ({"kind": "mode", "mode": "safe", "ttl_s": 9, "reason": "x" * 201}, "reason"),
])
def test_bad_fields_are_named(rig, body, field):
    with pytest.raises(InputError) as err:
        parse_override(rig[0], body)
    assert err.value.field == field


def test_an_active_override_goes_out_with_the_cycle_through_one_envelope_pass(rig):
    """With the cycle's hook, an override and the controller's decision are one proposal:
    one set-point per device per cycle (the override's, clamped), and a plug cap lowers the
    decision's plug limit."""
    from evdispatch.controller.realtime.control import Decision

    cfg, clock, bus, cycle, book, events = rig
    cycle.adjust = lambda inputs, decision: book.adjust(cycle, inputs, decision)
    book.add(parse_override(cfg, {"kind": "bess", "device": "BESS1", "p_kw": -30.0,
                                  "ttl_s": 60}), "operator")
    book.add(parse_override(cfg, {"kind": "plug", "device": "EVCS1", "plug": "P2",
                                  "p_max_kw": 5.0, "ttl_s": 60}), "operator")
    snap = cycle.cache.snapshot(cfg.realtime.stale_after_s)
    decision = cycle._adjusted(cycle.inputs(snap), Decision(
        {"BESS1": (-20.0, 0.0)}, {"EVCS1": {"P1": 11.0, "P2": 11.0}}))
    assert decision.bess_kw["BESS1"] == (-30.0, 0.0)
    assert decision.evcs_kw["EVCS1"] == {"P1": 11.0, "P2": 5.0}
    sent, _ = cycle.apply(decision, snap)
    assert [sp.device for sp in sent.setpoints].count("BESS1") == 1
    (sp,) = _sent(bus, "BESS1")
    assert sp.p_kw == pytest.approx(-30.0)
    (ev,) = _sent(bus, "EVCS1")
    assert ev.limits_kw["P2"] == pytest.approx(5.0) and ev.limits_kw["P1"] == pytest.approx(11.0)
    # the override lapses: the controller's decision goes out unchanged
    clock.t += dt.timedelta(seconds=61)
    back = cycle._adjusted(cycle.inputs(snap), Decision({"BESS1": (-20.0, 0.0)}))
    assert back.bess_kw["BESS1"] == (-20.0, 0.0)
