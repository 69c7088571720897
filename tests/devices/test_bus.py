"""The zenoh bus wrapper between two real peers on loopback (multicast off)."""

from __future__ import annotations

import asyncio
import datetime as dt
import threading
import time

import pytest

from evdispatch.bus import Bus, BusError, keys
from evdispatch.messages import BessMeasurement, BessSetpoint, Health


def wait_for(cond, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_keys():
    assert keys.meas("ell", "BESS1") == "ell/meas/BESS1"
    assert keys.cmd("ell", "BESS1") == "ell/cmd/BESS1"
    assert keys.health("ell", "mpc") == "ell/health/mpc"
    assert keys.alive("ell", "PMU-B01") == "ell/alive/PMU-B01"
    assert keys.plan("ell", dt.date(2026, 6, 1)) == "ell/plan/2026-06-01"
    assert keys.grid_state("ell") == "ell/state/grid"
    assert keys.mpc_solve("ell") == "ell/mpc/solve"
    assert keys.all("ell", "meas") == "ell/meas/**"
    for bad in ("", "a*", "a/**", "x y", "a$b"):
        with pytest.raises(BusError):
            keys.meas("ell", bad)
    with pytest.raises(BusError):
        keys.plan("ell", "tomorrow")


def test_publish_subscribe_between_peers(bus_pair):
    a, b = bus_pair
    got = []
    sub = a.subscribe(keys.all(a.prefix, "meas"), lambda k, m: got.append((k, m)))
    assert b.wait_subscribers(keys.meas(b.prefix, "BESS1"))
    msgs = [BessMeasurement(device="BESS1", valid=True, p_kw=float(i), seq=i) for i in range(20)]
    for m in msgs:
        b.publish(keys.meas(b.prefix, "BESS1"), m)
    assert wait_for(lambda: len(got) == 20)
    assert [m for _, m in got] == msgs
    assert {k for k, _ in got} == {keys.meas(a.prefix, "BESS1")}
    assert sub.received == 20 and a.counters["received"] >= 20
    assert b.counters["published"] >= 20


def test_malformed_dropped_and_counted(bus_pair):
    a, b = bus_pair
    got = []
    key = keys.cmd(a.prefix, "BESS1")
    sub = a.subscribe(key, lambda k, m: got.append(m), expected=BessSetpoint)
    assert b.wait_subscribers(key)
    good = BessSetpoint(device="BESS1", p_kw=5, valid_until=dt.datetime(2030, 1, 1, tzinfo=dt.UTC))
    b.publish_raw(key, b"{garbage")
    b.publish(key, Health(component="x", status="ok"))  # valid message, wrong kind
    b.publish_raw(key, b'{"v": 9, "kind": "bess.cmd", "ts": "2026-01-01T00:00:00Z", "seq": 0}')
    b.publish(key, good)
    assert wait_for(lambda: len(got) == 1)
    assert got == [good]
    assert sub.malformed == 3 and a.counters["malformed"] == 3


def test_callback_error_is_counted_not_raised(bus_pair):
    a, b = bus_pair
    seen = []

    def bad(k, m):
        seen.append(m)
        raise RuntimeError("consumer bug")

    a.subscribe(keys.health(a.prefix, "x"), bad)
    assert b.wait_subscribers(keys.health(b.prefix, "x"))
    for _ in range(2):
        b.publish(keys.health(b.prefix, "x"), Health(component="x", status="ok"))
    assert wait_for(lambda: a.counters["callback_errors"] == 2)
    assert len(seen) == 2


def test_liveliness_presence(bus_pair):
    a, b = bus_pair
    events = []
    lock = threading.Lock()

    def on_alive(key, alive):
        with lock:
            events.append((key, alive))

    a.subscribe_alive(keys.all(a.prefix, "alive"), on_alive)
    token = b.declare_token(keys.alive(b.prefix, "BESS1"))
    assert wait_for(lambda: (keys.alive(a.prefix, "BESS1"), True) in events)
    token.undeclare()
    assert wait_for(lambda: (keys.alive(a.prefix, "BESS1"), False) in events)


def _peer(prefix, listen, connect=()):
    return Bus.open(
        {
            "prefix": prefix,
            "zenoh": {
                "mode": "peer",
                "listen": [listen],
                "connect": list(connect),
                "multicast": False,
            },
        }
    )


def test_close_stops_callbacks(free_port):
    pa, pb = free_port(), free_port()
    a = _peer("c", f"tcp/127.0.0.1:{pa}")
    b = _peer("c", f"tcp/127.0.0.1:{pb}", [f"tcp/127.0.0.1:{pa}"])
    try:
        calls = []
        a.subscribe("c/**", lambda k, m: calls.append(time.monotonic()))
        key = keys.health("c", "x")
        assert wait_for(lambda: b.publish(key, Health(component="x", status="ok")) or calls)
        a.close()
        closed_at = time.monotonic()
        for _ in range(50):
            b.publish(key, Health(component="x", status="ok"))
        # a test of absence: no callback within a window far longer than a delivery over
        # loopback takes (before the close every publish arrived within milliseconds)
        time.sleep(0.3)
        assert all(t <= closed_at for t in calls)
    finally:
        b.close()
        a.close()


def test_queue_subscription_in_asyncio(bus_pair, arun):
    a, b = bus_pair

    async def main():
        sub = a.subscribe_queue(keys.all(a.prefix, "health"), expected=Health)
        try:
            assert b.wait_subscribers(keys.health(b.prefix, "c1"))
            b.publish(keys.health(b.prefix, "c1"), Health(component="c1", status="down"))
            key, msg = await asyncio.wait_for(sub.get(), 5)
            assert key == keys.health(a.prefix, "c1") and msg.status == "down"
        finally:
            sub.close()
        b.publish(keys.health(b.prefix, "c1"), Health(component="c1", status="ok"))
        await asyncio.sleep(0.2)
        assert sub.queue.empty()  # closed: nothing delivered any more

    arun(main())


def test_closed_bus_refuses_and_close_is_idempotent(free_port):
    bus = Bus.open({"prefix": "x", "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]}})
    bus.close()
    bus.close()
    assert bus.closed
    with pytest.raises(BusError, match="closed"):
        bus.publish("x/meas/a", Health(component="a", status="ok"))


def test_bad_config_is_a_clear_error(free_port):
    with pytest.raises(BusError, match="prefix"):
        Bus.open({"prefix": "a/*", "zenoh": {}})
    with pytest.raises(BusError, match="mode"):
        Bus.open({"prefix": "x", "zenoh": {"mode": "router"}})
    with pytest.raises(BusError):
        Bus.open({"prefix": "x", "zenoh": {"listen": ["nonsense"]}})
    # client mode with no router reachable
    with pytest.raises(BusError, match="cannot open"):
        Bus.open(
            {
                "prefix": "x",
                "zenoh": {"mode": "client", "connect": [f"tcp/127.0.0.1:{free_port()}"]},
            }
        )


def test_joining_config_connects_to_the_site_endpoints():
    from evdispatch.bus import joining_config

    site = {
        "prefix": "ell",
        "zenoh": {
            "mode": "peer",
            "listen": ["tcp/0.0.0.0:7447"],
            "connect": ["tcp/10.0.0.2:7447"],
            "multicast": False,
        },
    }
    got = joining_config(site)
    assert got == {
        "prefix": "ell",
        "zenoh": {
            "mode": "peer",
            "listen": ["tcp/0.0.0.0:0"],
            "connect": ["tcp/10.0.0.2:7447", "tcp/127.0.0.1:7447"],
            "multicast": False,
        },
    }
    got = joining_config(site, listen=["tcp/127.0.0.1:7450"], connect=["tcp/127.0.0.1:1"])
    assert got["zenoh"]["listen"] == ["tcp/127.0.0.1:7450"]
    assert got["zenoh"]["connect"] == ["tcp/127.0.0.1:1"]
