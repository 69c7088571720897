"""The socketcand-protocol server (sim_devices/socketcand.py) against python-can's own
socketcand client, over TCP on 127.0.0.1, bridged to python-can virtual channels."""

from __future__ import annotations

import asyncio
import uuid

import can
import pytest

from evdispatch.sim_devices.socketcand import SocketcandServer, format_frame, parse_send


def chan() -> str:
    return f"vc{uuid.uuid4().hex[:8]}"


def client(port: int, channel: str) -> can.BusABC:
    return can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port)


async def recv(bus: can.BusABC, timeout: float = 2.0):
    return await asyncio.to_thread(bus.recv, timeout)


async def until(cond, timeout_s: float = 3.0):
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not cond():
        assert loop.time() < deadline, "condition not reached"
        await asyncio.sleep(0.01)


def test_format_and_parse():
    m = can.Message(arbitration_id=0x12, data=b"\x01\xab", is_extended_id=False, timestamp=3.5)
    assert format_frame(m) == "< frame 012 3.500000 01AB >"
    m = can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True, timestamp=1.0)
    assert format_frame(m) == "< frame 001ABCDE 1.000000  >"
    p = parse_send("< send 0A2 3 1 dc ff >")
    assert (p.arbitration_id, bytes(p.data), p.is_extended_id) == (0xA2, b"\x01\xdc\xff", False)
    assert parse_send("< send 1FFFFFFF 0 >").is_extended_id
    for bad in ("< send 800 0 >", "< send 0A2 2 1 >", "< send 0A2 9 " + "0 " * 9 + ">",
                "< send zz 1 0 >", "< send 0A2 1 100 >", "< open x >"):
        with pytest.raises(ValueError):
            parse_send(bad)


def test_bridge_both_ways(arun):
    """python-can's socketcand client handshakes, receives local frames, sends frames."""

    async def main():
        ch = chan()
        async with SocketcandServer(port=0) as srv:
            local = can.Bus(interface="virtual", channel=ch)
            cl = await asyncio.to_thread(client, srv.port, ch)
            try:
                await until(lambda: srv.counters["clients"] == 1)
                await asyncio.sleep(0.05)
                for i in range(20):
                    local.send(can.Message(arbitration_id=0x110 + (i % 3),
                                           data=bytes([i] * 8), is_extended_id=False))
                got = [await recv(cl) for _ in range(20)]
                assert [m.arbitration_id for m in got] == [0x110 + i % 3 for i in range(20)]
                assert [bytes(m.data) for m in got] == [bytes([i] * 8) for i in range(20)]
                assert not got[0].is_extended_id
                ext = can.Message(arbitration_id=0x18FF50E5, data=b"\x01", is_extended_id=True)
                local.send(ext)
                m = await recv(cl)
                assert m.is_extended_id and m.arbitration_id == 0x18FF50E5

                cl.send(can.Message(arbitration_id=0x0A0, data=bytes(range(8)),
                                    is_extended_id=False))
                m = await asyncio.to_thread(local.recv, 2.0)
                assert m.arbitration_id == 0x0A0 and bytes(m.data) == bytes(range(8))
                assert srv.counters["frames_in"] == 1
            finally:
                cl.shutdown()
                local.shutdown()

    arun(main())


def test_clients_see_each_other_and_channels_are_separate(arun):
    async def main():
        ch1, ch2 = chan(), chan()
        async with SocketcandServer(port=0) as srv:
            a = await asyncio.to_thread(client, srv.port, ch1)
            b = await asyncio.to_thread(client, srv.port, ch1)
            c = await asyncio.to_thread(client, srv.port, ch2)
            try:
                await until(lambda: srv.counters["clients"] == 3)
                await asyncio.sleep(0.05)
                a.send(can.Message(arbitration_id=0x123, data=b"\x05", is_extended_id=False))
                m = await recv(b)
                assert m.arbitration_id == 0x123
                assert await recv(c, 0.3) is None  # other channel
                assert await recv(a, 0.3) is None  # not its own frame
            finally:
                for bus in (a, b, c):
                    bus.shutdown()

    arun(main())


def test_bad_commands_counted_and_skipped(arun):
    """Garbage from a client is counted; the connection and later frames still work."""

    async def main():
        ch = chan()
        async with SocketcandServer(port=0) as srv:
            local = can.Bus(interface="virtual", channel=ch)
            reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
            try:
                assert await reader.readexactly(6) == b"< hi >"
                writer.write(f"< open {ch} >".encode())
                assert await reader.readexactly(6) == b"< ok >"
                writer.write(b"< rawmode >")
                assert await reader.readexactly(6) == b"< ok >"
                writer.write(b"< send 0A2 2 1 >< send 0A2 1 1ff >junk< hello >"
                             b"< send 0A2 2 1 2 >")
                await writer.drain()
                m = await asyncio.to_thread(local.recv, 2.0)
                assert m.arbitration_id == 0xA2 and bytes(m.data) == b"\x01\x02"
                assert srv.counters["bad_commands"] == 3
                local.send(can.Message(arbitration_id=0x7FF, data=b"\xff", is_extended_id=False))
                line = await asyncio.wait_for(reader.readuntil(b">"), 2.0)
                assert line.startswith(b"< frame 7FF ") and line.endswith(b" FF >")
            finally:
                writer.close()
                await writer.wait_closed()
                local.shutdown()

    arun(main())


def test_refused_channel_and_stop_disconnects(arun):
    async def main():
        ch = chan()
        srv = SocketcandServer(port=0, channels=[ch])
        await srv.start()
        try:
            with pytest.raises(can.CanError):
                await asyncio.to_thread(client, srv.port, "not-served")
            assert srv.counters["rejected"] == 1
            cl = await asyncio.to_thread(client, srv.port, ch)
        finally:
            await srv.stop()
        try:
            # The server closed the connection: the client reads nothing more.
            assert await recv(cl, 0.2) is None
        finally:
            cl.shutdown()
        assert not srv.running

    arun(main())


class _ResetBus(can.BusABC):
    """A bus whose connection is reset on the first read, as socketcand's client raises
    ``ConnectionResetError`` when its server aborts (a link_down fault)."""

    def __init__(self):
        super().__init__(channel="reset")
        self.channel_info = "reset test bus"

    def _recv_internal(self, timeout):
        raise can.CanOperationError("connection lost") from ConnectionResetError(104, "reset")

    def send(self, msg, timeout=None):
        pass


def test_a_dropped_link_is_reported_once_and_no_reader_thread_dies(arun, monkeypatch):
    """A bus whose link resets: the notifier's ``on_error`` runs once in the loop and the
    reader thread ends when stopped, not with an unhandled exception (python-can's own
    reader re-raises, which printed a traceback in the daemon's log at every link loss)."""
    import threading

    from evdispatch.drivers.evcs_can.transport import notify, stop_notifier

    died = []
    monkeypatch.setattr(threading, "excepthook", lambda args: died.append(args.exc_value))

    async def main():
        bus = _ResetBus()
        errors, frames = [], []
        notifier = notify(bus, frames.append, errors.append)
        try:
            await until(lambda: errors, 5.0)
            await asyncio.sleep(0.3)  # a reader that re-raised would have died by now
            assert len(errors) == 1 and isinstance(errors[0], can.CanOperationError)
            assert frames == []
        finally:
            stop_notifier(notifier)
            bus.shutdown()
        assert died == []
        assert not any(t.is_alive() for t in notifier._readers)

    arun(main())
