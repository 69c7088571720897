"""The BESS simulator is as strict as a converter, seen by a plain pymodbus client.

Out-of-range set-points get exception 03 and change nothing; coil and discrete-input
functions get exception 01 and never touch the holding registers; after a watchdog trip the
converter waits for a fresh enable; a wrong unit id gets exception 0B and one log line;
requests pipelined in one TCP segment are all answered, in order; a malformed request gets
the exception of its own function code.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import struct

import pytest
from pymodbus.client import AsyncModbusTcpClient

from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.bess import BessSim

UNIT = 1


@pytest.fixture(scope="module")
def site():
    return load_config(CONFIG_DIR / "ell-sim.yaml")


def make_sim(site, port, **kw) -> BessSim:
    dev = site.device("BESS1").model_copy(update={"port": port, "unit": UNIT})
    kw.setdefault("heartbeat_timeout_s", None)
    return BessSim(site.resource("BESS1"), dev, SimClock(speed=1.0), **kw)


async def with_client(sim, body):
    await sim.start()
    client = AsyncModbusTcpClient("127.0.0.1", port=sim.port, timeout=2, retries=0)
    try:
        assert await client.connect()
        return await body(client)
    finally:
        client.close()
        await sim.stop()


def words(sim, **values):
    return sim.map.encode_block(values)


@pytest.mark.parametrize(
    "values",
    [
        {"p_set_kw": 1000.0, "q_set_kvar": 0.0, "enable": 1},
        {"p_set_kw": -1000.0, "q_set_kvar": 0.0, "enable": 1},
        {"p_set_kw": 10.0, "q_set_kvar": 0.0, "enable": 7},
        {"p_set_kw": 10.0, "q_set_kvar": 900.0, "enable": 1},
    ],
)
def test_out_of_range_setpoint_gets_exception_03_and_changes_nothing(
    site, free_port, arun, values
):
    sim = make_sim(site, free_port())

    async def body(client):
        start, ws = words(sim, **values)
        rr = await client.write_registers(start, ws, device_id=UNIT)
        assert rr.isError() and rr.exception_code == 3
        # raw -2^31 in p_set_kw (the most negative int32), alone
        rr = await client.write_registers(100, [0x8000, 0x0000], device_id=UNIT)
        assert rr.isError() and rr.exception_code == 3
        # the device still takes a valid one
        start, ws = words(sim, p_set_kw=20.0, q_set_kvar=0.0, enable=1)
        assert not (await client.write_registers(start, ws, device_id=UNIT)).isError()

    arun(with_client(sim, body))
    assert (sim.p_set_kw, sim.enabled) == (20.0, True)
    assert sim.counters["rejected_writes"] == 2
    assert sim.counters["setpoint_writes"] == 1


def test_coil_functions_are_illegal_and_do_not_touch_holding_registers(site, free_port, arun):
    sim = make_sim(site, free_port())

    async def body(client):
        codes = []
        codes.append(await client.write_coil(103, True, device_id=UNIT))  # FC5 on "enable"
        codes.append(await client.read_coils(100, count=16, device_id=UNIT))  # FC1
        codes.append(await client.read_discrete_inputs(0, count=16, device_id=UNIT))  # FC2
        codes.append(await client.write_coils(1648, [True] * 16, device_id=UNIT))  # FC15
        assert all(r.isError() and r.exception_code == 1 for r in codes), codes
        rr = await client.read_holding_registers(103, count=1, device_id=UNIT)
        return rr.registers

    assert arun(with_client(sim, body)) == [0]
    assert not sim.enabled


def test_watchdog_trip_waits_for_a_fresh_enable(site, free_port, arun):
    sim = make_sim(site, free_port(), heartbeat_timeout_s=0.2)

    async def body(client):
        start, ws = words(sim, p_set_kw=50.0, q_set_kvar=0.0, enable=1)
        await client.write_registers(start, ws, device_id=UNIT)
        await client.write_registers(104, [1], device_id=UNIT)
        sim.step(1.0)
        assert sim.p_kw > 0
        await asyncio.sleep(0.3)  # heartbeat stops longer than the watchdog
        sim.step(1.0)
        assert sim.heartbeat_lost and sim.p_kw == 0.0
        await client.write_registers(104, [2], device_id=UNIT)  # heartbeat is back
        sim.step(1.0)
        assert not sim.heartbeat_lost
        assert sim.target() == (0.0, 0.0) and sim.p_kw == 0.0  # not by itself
        rr = await client.read_holding_registers(103, count=1, device_id=UNIT)
        assert rr.registers == [0]  # the trip cleared enable
        start, ws = words(sim, p_set_kw=50.0, q_set_kvar=0.0, enable=1)
        await client.write_registers(start, ws, device_id=UNIT)
        sim.step(1.0)
        assert sim.p_kw > 0

    arun(with_client(sim, body))


def test_wrong_unit_id_answers_0B_and_logs_once(site, free_port, arun, caplog):
    sim = make_sim(site, free_port())

    async def body(client):
        for _ in range(5):
            rr = await client.read_holding_registers(0, count=2, device_id=7)
            assert rr.isError() and rr.exception_code == 0x0B
        return (await client.read_holding_registers(0, count=2, device_id=UNIT)).isError()

    with caplog.at_level(logging.DEBUG):
        assert arun(with_client(sim, body)) is False
    ours = [r for r in caplog.records if r.name.startswith("evdispatch")
            and r.levelno >= logging.WARNING]
    assert len(ours) == 1 and "unit id 7" in ours[0].getMessage()
    assert not any(r.exc_info for r in caplog.records)
    assert not any("Traceback" in r.getMessage() for r in caplog.records)


def _mbap(tid: int, unit: int, pdu: bytes) -> bytes:
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu


def _read_replies(sock: socket.socket, n: int) -> list[tuple[int, bytes]]:
    buf = b""
    out = []
    while len(out) < n:
        chunk = sock.recv(4096)
        assert chunk, "server closed the connection"
        buf += chunk
        while len(buf) >= 7:
            tid, _, length, _ = struct.unpack(">HHHB", buf[:7])
            if len(buf) < 6 + length:
                break
            out.append((tid, buf[7 : 6 + length]))
            buf = buf[6 + length :]
    return out


def test_pipelined_and_malformed_requests_in_one_segment_all_answered(site, free_port, arun):
    sim = make_sim(site, free_port())

    def client_side(port):
        with socket.create_connection(("127.0.0.1", port), timeout=3) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            segment = (
                _mbap(1, UNIT, struct.pack(">BHH", 3, 0, 2))  # p_kw
                + _mbap(2, UNIT, struct.pack(">BHH", 3, 103, 1))  # enable
                + _mbap(3, UNIT, bytes([3, 0, 0]))  # FC3 with a short body: malformed
                + _mbap(4, UNIT, struct.pack(">BHH", 3, 50, 1))  # unmapped address
                + _mbap(5, UNIT, struct.pack(">BHH", 4, 0, 1))  # input registers: illegal
            )
            sock.sendall(segment)
            return _read_replies(sock, 5)

    async def body():
        await sim.start()
        try:
            return await asyncio.to_thread(client_side, sim.port)
        finally:
            await sim.stop()

    replies = arun(body())
    assert [t for t, _ in replies] == [1, 2, 3, 4, 5]
    assert replies[0][1][:2] == bytes([3, 4])
    assert replies[1][1] == bytes([3, 2, 0, 0])
    assert replies[2][1] == bytes([0x83, 3])  # not pymodbus's "80 01"
    assert replies[3][1] == bytes([0x83, 2])
    assert replies[4][1] == bytes([0x84, 1])
