"""The EVCS CAN database (config/can/evcs.dbc) and its codec (drivers/evcs_can.py).

cantools, reading the DBC on its own (scaling and value tables), is the oracle for what our
codec puts on the wire.
"""

from __future__ import annotations

import datetime as dt

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evdispatch.drivers.evcs_can import (
    DEFAULT_DBC,
    PLUG_STATUSES,
    CanFrameError,
    ChargingLimitFrame,
    EvcsCodec,
    HeartbeatFrame,
    LimitRejectFrame,
    PlugDepartureFrame,
    PlugMeterFrame,
    PlugSessionFrame,
    PlugStatusFrame,
    StationStatusFrame,
)

CODEC = EvcsCodec()
DB = cantools.database.load_file(str(DEFAULT_DBC), strict=True)


def q(step, lo, hi):
    """Values on the wire grid ``step`` within [lo, hi] (exactly representable after a trip)."""
    return st.integers(round(lo / step), round(hi / step)).map(lambda n: round(n * step, 6))


def opt(s):
    return st.none() | s


plug_idx = st.integers(0, 15)
tag = st.integers(0, 255)
times = st.integers(1, 4_000_000_000).map(lambda s: dt.datetime.fromtimestamp(s, dt.UTC))

frames = st.one_of(
    st.builds(StationStatusFrame, st.integers(0, 16), st.integers(0, 255),
              opt(q(0.1, 0, 6553.4)), opt(q(0.01, -327.67, 327.67)), st.integers(0, 255),
              st.booleans()),
    st.builds(PlugStatusFrame, plug_idx, st.sampled_from(PLUG_STATUSES),
              opt(st.integers(1, 2**32 - 2)), opt(q(0.1, 0, 6553.4)), st.booleans()),
    st.builds(PlugSessionFrame, plug_idx, tag, opt(q(0.1, 0, 6553.4)),
              opt(q(0.005, 0, 1)), opt(q(0.005, 0, 1)), opt(q(0.1, 0, 6553.4))),
    st.builds(PlugDepartureFrame, plug_idx, tag, opt(times)),
    st.builds(PlugMeterFrame, plug_idx, tag, opt(q(0.01, -327.67, 327.67)),
              opt(q(0.001, 0, 4294967.294))),
    st.builds(ChargingLimitFrame, plug_idx, opt(q(0.1, 0, 6553.4)),
              opt(q(0.001, 0, 4294967.294)), st.integers(0, 255)),
    st.builds(HeartbeatFrame, st.integers(0, 255), st.integers(0, 2**32 - 2)),
    st.builds(LimitRejectFrame, st.integers(0, 255), st.integers(0, 255),
              st.sampled_from(["plug_index", "length", "above_rating", "bad_value"]),
              opt(q(0.1, 0, 6553.4))),
)


def test_dbc_layout():
    """Classic CAN: every message 8 bytes, 11-bit ids, senders EVCS (charger) / CTRL."""
    assert {m.name for m in DB.messages} == {
        "ChargingLimit", "ControllerHeartbeat", "StationStatus", "PlugStatus", "PlugSession",
        "PlugDeparture", "PlugMeter", "LimitReject",
    }
    for m in DB.messages:
        assert m.length == 8, m.name
        assert not m.is_extended_frame and m.frame_id <= 0x7FF
        assert m.frame_id % 16 == 0, "low nibble is the node id"
        assert m.senders == (["CTRL"] if m.name in ("ChargingLimit", "ControllerHeartbeat")
                             else ["EVCS"])
        if m.name.startswith("Plug") or m.name == "ChargingLimit":
            assert m.get_signal_by_name("PlugIdx").start == 0
    status = DB.get_message_by_name("PlugStatus").get_signal_by_name("Status")
    assert [str(status.choices[i]) for i in range(5)] == list(PLUG_STATUSES)


@settings(max_examples=300, deadline=None)
@given(frames)
def test_round_trip(frame):
    arb_id, data = CODEC.encode(frame)
    assert len(data) == 8
    assert CODEC.decode(arb_id, data) == frame


@settings(max_examples=100, deadline=None)
@given(st.builds(PlugMeterFrame, plug_idx, tag, q(0.01, -327.67, 327.67),
                 q(0.001, 0, 4294967.294)),
       st.integers(0, 15))
def test_cantools_reads_what_we_write(frame, node):
    codec = EvcsCodec(node_id=node)
    arb_id, data = codec.encode(frame)
    assert arb_id == 0x140 + node
    values = DB.get_message_by_frame_id(0x140).decode(data)
    assert values["PlugIdx"] == frame.plug_idx
    assert values["PowerActive"] == pytest.approx(frame.p_kw, abs=1e-9)
    assert values["EnergyDelivered"] == pytest.approx(frame.e_delivered_kwh, abs=1e-9)


def test_physical_units_on_the_wire():
    """SoC fraction <-> percent, departure as UTC seconds, kW with the DBC scale."""
    dep = dt.datetime(2026, 6, 1, 16, 30, tzinfo=dt.UTC)
    arb, data = CODEC.encode(PlugSessionFrame(1, 7, 77.5, 0.425, 0.8, 150.0))
    v = DB.get_message_by_frame_id(arb).decode(data)
    assert (v["Soc"], v["SocTarget"], v["EvEnergyCapacity"], v["EvMaxPower"]) == (
        42.5, 80.0, 77.5, 150.0)
    arb, data = CODEC.encode(PlugDepartureFrame(1, 7, dep))
    assert DB.get_message_by_frame_id(arb).decode(data)["DepartureTime"] == dep.timestamp()
    arb, data = CODEC.encode(PlugStatusFrame(0, "suspended", 42, 22.0, True))
    v = DB.get_message_by_frame_id(arb).decode(data)
    assert str(v["Status"]) == "suspended" and v["LimitApplied"] == 22.0


def test_not_available_values():
    """None travels as the DBC's n/a raw value and comes back as None (never 0)."""
    arb, data = CODEC.encode(PlugSessionFrame(0, 0, None, None, None, None))
    v = DB.get_message_by_frame_id(arb).decode(data)
    assert str(v["Soc"]) == "n/a" and str(v["EvEnergyCapacity"]) == "n/a"
    assert CODEC.decode(arb, data) == PlugSessionFrame(0, 0, None, None, None, None)
    arb, data = CODEC.encode(ChargingLimitFrame(1, None, None, 3))
    assert CODEC.decode(arb, data).limit_kw is None


@pytest.mark.parametrize(
    "arb_id, data, match",
    [
        (0x110, bytes(7), "7 bytes, expected 8"),
        (0x110, bytes(9), "9 bytes"),
        (0x111, bytes(8), "unknown CAN id"),
        (0x110, bytes([0, 0x0F, 0, 0, 0, 0, 0, 0]), "Status"),  # status 15
        (0x120, bytes([0, 0, 0, 201, 0, 0, 0, 0]), "Soc"),  # 100.5 %
        (0x100, bytes([17, 0, 0, 0, 0, 0, 0, 0]), "NumPlugs"),
    ],
)
def test_bad_frames_rejected(arb_id, data, match):
    with pytest.raises(CanFrameError, match=match):
        CODEC.decode(arb_id, data)


def test_encode_out_of_range():
    with pytest.raises(CanFrameError, match="PowerActive"):
        CODEC.encode(PlugMeterFrame(0, 0, 400.0, 1.0))
    with pytest.raises(CanFrameError, match="status"):
        CODEC.encode(PlugStatusFrame(0, "finishing", None, None))
    with pytest.raises(CanFrameError, match="aware"):
        CODEC.encode(PlugDepartureFrame(0, 0, dt.datetime(2026, 1, 1)))
    with pytest.raises(CanFrameError, match="node_id"):
        EvcsCodec(node_id=16)


def test_node_ids_do_not_collide():
    a, b = EvcsCodec(node_id=0), EvcsCodec(node_id=1)
    arb, data = a.encode(PlugStatusFrame(0, "charging", 5, 11.0))
    assert a.knows(arb) and not b.knows(arb)


def test_decode_message_takes_only_this_nodes_frames():
    a, b = EvcsCodec(node_id=0), EvcsCodec(node_id=1)
    arb, data = a.encode(PlugStatusFrame(0, "charging", 5, 11.0))
    own = can.Message(arbitration_id=arb, data=data, is_extended_id=False)
    assert a.decode_message(own) == PlugStatusFrame(0, "charging", 5, 11.0)
    assert b.decode_message(own) is None  # another node's id
    for other in (
        can.Message(arbitration_id=arb, data=data, is_extended_id=True),
        can.Message(arbitration_id=arb, is_remote_frame=True, is_extended_id=False),
        can.Message(arbitration_id=arb, data=data, is_error_frame=True, is_extended_id=False),
    ):
        assert a.decode_message(other) is None
    with pytest.raises(CanFrameError, match="7 bytes"):
        a.decode_message(can.Message(arbitration_id=arb, data=data[:7], is_extended_id=False))
