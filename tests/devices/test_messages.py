"""The bus message types and their versioned JSON codec."""

from __future__ import annotations

import datetime as dt
import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from evdispatch.errors import EvDispatchError
from evdispatch.messages import (
    KINDS,
    BessMeasurement,
    BessSetpoint,
    EvcsMeasurement,
    EvcsSetpoint,
    GridState,
    Health,
    MessageError,
    Phasor,
    PlanMessage,
    PlugState,
    PmuMeasurement,
    SolverStats,
    decode,
    encode,
)

T0 = dt.datetime(2026, 6, 1, 10, 0, tzinfo=dt.UTC)
CET = dt.timezone(dt.timedelta(hours=2))


def examples():
    return [
        BessMeasurement(
            device="BESS1",
            valid=True,
            p_kw=-42.5,
            q_kvar=3.0,
            soc=0.55,
            p_charge_max_kw=150,
            p_discharge_max_kw=150,
            s_max_kva=150,
            enabled=True,
            status=1,
            alarms=0,
            ts=T0,
            seq=7,
        ),
        BessMeasurement(device="BESS1", valid=False, ts=T0, seq=8),
        EvcsMeasurement(
            device="EVCS1",
            valid=True,
            ts=T0,
            plugs=[
                PlugState(
                    plug="CCS1",
                    status="charging",
                    session_id="s1",
                    e_ev_kwh=60,
                    soc=0.3,
                    soc_target=0.8,
                    departure=T0 + dt.timedelta(hours=2),
                    p_ev_max_kw=100,
                    p_kw=50.0,
                    e_delivered_kwh=5.0,
                    limit_kw=80,
                ),
                PlugState(plug="CCS2", status="available"),
            ],
        ),
        PmuMeasurement(
            device="PMU-B01",
            valid=True,
            bus="B01",
            idcode=1,
            measured_at=T0,
            f_hz=50.01,
            rocof_hz_s=0.0,
            v_pu=1.01,
            v_angle_rad=-0.02,
            phasors=[Phasor(name="VA", mag=11560.0, angle_rad=0.1)],
            ts=T0,
        ),
        BessSetpoint(device="BESS1", p_kw=20, q_kvar=-5, valid_until=T0, ts=T0),
        EvcsSetpoint(device="EVCS1", limits_kw={"CCS1": 50.0, "CCS2": 0.0}, valid_until=T0),
        Health(component="BESS1", status="degraded", detail="x", counters={"reads": 3}),
        GridState(
            valid=True,
            bus_ids=["B01", "B02"],
            v_pu=[1.0, None],
            v_angle_rad=[0.0, None],
            p_gcp_kw=10.0,
            measured_at=T0,
        ),
        PlanMessage(
            site="ell",
            day=dt.date(2026, 6, 1),
            t0=T0,
            dt_s=300,
            p_dp_kw=[1.0, 2.0],
            p_bess_kw={"BESS1": [0.0, 1.0]},
        ),
        SolverStats(
            component="mpc",
            solver="osqp",
            status="solved",
            solve_s=0.01,
            iterations=25,
            objective=1.5,
        ),
    ]


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.kind)
def test_round_trip(msg):
    payload = encode(msg)
    obj = json.loads(payload)
    assert obj["v"] == 1 and obj["kind"] == msg.kind and "ts" in obj and "seq" in obj
    assert decode(payload) == msg
    assert decode(payload, expected=type(msg)) == msg


def test_every_kind_has_an_example():
    assert {m.kind for m in examples()} == set(KINDS)


def test_times_become_utc():
    m = BessSetpoint(
        device="B",
        p_kw=1,
        valid_until=dt.datetime(2026, 6, 1, 12, tzinfo=CET),
        ts=dt.datetime(2026, 6, 1, 12, tzinfo=CET),
    )
    assert m.valid_until == T0 and m.valid_until.utcoffset() == dt.timedelta(0)
    assert decode(encode(m)).ts.tzinfo == dt.UTC


def test_naive_time_rejected():
    with pytest.raises(ValueError):
        BessSetpoint(device="B", p_kw=1, valid_until=dt.datetime(2026, 6, 1))


def test_invalid_measurement_has_no_values():
    with pytest.raises(ValueError, match="p_kw"):
        BessMeasurement(device="B", valid=False, p_kw=0.0)
    with pytest.raises(ValueError, match="f_hz"):
        PmuMeasurement(device="P", valid=False, f_hz=50.0)


GOOD = encode(examples()[0])


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"\xff\xfe", "UTF-8"),
        (b"{not json", "not JSON"),
        (b"[1, 2]", "JSON list"),
        (b'{"kind": "health"}', "envelope"),
        (GOOD.replace(b'"v":1', b'"v":2'), "version"),
        (GOOD.replace(b'"bess.meas"', b'"bess.xyz"'), "unknown message kind"),
        (GOOD.replace(b'"p_kw":-42.5', b'"p_kw":"a lot"'), "p_kw"),
        (GOOD.replace(b'"soc":0.55', b'"soc":1.5'), "soc"),
        (GOOD.replace(b'"p_kw":-42.5', b'"p_kw":NaN'), "p_kw"),
        (GOOD.replace(b'"seq":7', b'"seq":-1'), "seq"),
        (GOOD.replace(b'"ts":"2026-06-01T10:00:00Z"', b'"ts":"2026-06-01T10:00:00"'), "ts"),
        (GOOD[:-1] + b',"extra":1}', "extra"),
        (GOOD.replace(b',"device":"BESS1"', b""), "device"),
    ],
)
def test_malformed_rejected_with_clear_error(payload, match):
    with pytest.raises(MessageError, match=match) as info:
        decode(payload)
    assert isinstance(info.value, EvDispatchError)


def test_unexpected_kind_rejected():
    with pytest.raises(MessageError, match="expected BessSetpoint"):
        decode(GOOD, expected=BessSetpoint)
    assert decode(GOOD, expected=(BessSetpoint, BessMeasurement)).device == "BESS1"


def test_encode_refuses_non_messages():
    with pytest.raises(MessageError):
        encode({"kind": "health"})


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@given(
    p=finite,
    q=finite,
    soc=st.floats(0, 1),
    seq=st.integers(0, 2**40),
    us=st.integers(0, 10**12),
    status=st.integers(0, 65535),
)
def test_bess_measurement_round_trip_property(p, q, soc, seq, us, status):
    ts = dt.datetime(2020, 1, 1, tzinfo=dt.UTC) + dt.timedelta(microseconds=us)
    m = BessMeasurement(
        device="X", valid=True, p_kw=p, q_kvar=q, soc=soc, seq=seq, ts=ts, status=status
    )
    assert decode(encode(m)) == m
