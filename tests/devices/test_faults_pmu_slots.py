"""The PMU simulator reports on exact slots: consecutive frames carry consecutive time tags.

A client turns the stream on and reads frames with the driver's codec. With a manual clock
(time does not move) the simulator must still count report slots; with a real-time clock no
two frames may share a time tag, however the event loop jitters.
"""

from __future__ import annotations

import asyncio
import datetime as dt

import pytest

from evdispatch.clock import SimClock
from evdispatch.drivers import c37118 as c
from evdispatch.drivers.pmu_c37118 import PmuDevice
from evdispatch.sim_devices.pmu import PmuSimulator

RATE = 50


async def read_tags(sim: PmuSimulator, n: int) -> list[int]:
    """Time tags of the next ``n`` data frames, in microseconds since the epoch."""
    reader, writer = await asyncio.open_connection("127.0.0.1", sim.port)
    try:
        writer.write(c.encode_frame(c.CommandFrame(sim.idcode, c.Command.SEND_CFG2)))
        writer.write(c.encode_frame(c.CommandFrame(sim.idcode, c.Command.DATA_ON)))
        await writer.drain()
        splitter = c.FrameSplitter()
        codec, tags = None, []
        while len(tags) < n:
            data = await reader.read(4096)
            assert data, "simulator closed the stream"
            for raw in splitter.feed(data):
                ftype = c.peek(raw)[0]
                if ftype == c.FrameType.CFG2:
                    codec = c.DataCodec(c.decode_frame(raw))
                elif ftype == c.FrameType.DATA and codec is not None:
                    d = codec.decode(raw)
                    tags.append(d.soc * 1_000_000 + d.fracsec)
        return tags[:n]
    finally:
        writer.close()
        await writer.wait_closed()


@pytest.mark.parametrize("speed", [None, 1.0], ids=["manual-clock", "real-time"])
def test_time_tags_never_repeat(free_port, arun, speed):
    start = dt.datetime(2025, 6, 2, 10, 0, 0, 7_000, tzinfo=dt.UTC)  # off the 20 ms grid
    clock = SimClock(speed=speed, start=start)
    dev = PmuDevice(id="PMU-T", driver="pmu_c37118", host="127.0.0.1", port=free_port(),
                    idcode=9, bus="B01")
    sim = PmuSimulator(dev, clock, kv=0.4, data_rate=RATE)

    async def body():
        await sim.start()
        try:
            return await read_tags(sim, 40)
        finally:
            await sim.stop()

    tags = arun(body())
    step_us = 1_000_000 // RATE
    assert all(t % step_us == 0 for t in tags)  # on the reporting grid
    steps = [b - a for a, b in zip(tags, tags[1:], strict=False)]
    assert all(s >= step_us for s in steps), steps  # never a repeated tag
    if speed is None:  # nothing else moves the tags: exactly one slot per frame
        assert set(steps) == {step_us}
