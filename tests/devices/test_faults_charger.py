"""The charger's fail-safe and negative acknowledgements (issue 13, point 4).

The simulated station on a python-can ``virtual`` channel, spoken to by a plain python-can
client with the project's DBC codec; a manual clock moves the fail-safe timer.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt

import can

from evdispatch.clock import SimClock
from evdispatch.drivers.evcs_can import (
    ChargingLimitFrame,
    EvcsCanDriver,
    EvcsCodec,
    HeartbeatFrame,
    LimitRejectFrame,
)
from evdispatch.messages import EvcsSetpoint
from evdispatch.sim_devices.evcs import EvcsSimulator
from tests.devices.test_evcs_driver import CFG, STATION, device, one_ev, until


class Client:
    """A controller on the station's virtual channel: sends frames, collects LimitRejects."""

    def __init__(self, dev):
        self.codec = EvcsCodec(node_id=dev.node_id)
        self.bus = can.Bus(interface="virtual", channel=dev.channel, receive_own_messages=False)
        self.rejects: list[LimitRejectFrame] = []
        self.reader = can.Notifier(self.bus, [self._on])

    def _on(self, msg):
        if msg.arbitration_id == self.codec.frame_id(LimitRejectFrame):
            self.rejects.append(self.codec.decode_message(msg))

    def send(self, frame):
        arb, data = self.codec.encode(frame)
        self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def send_raw(self, arb, data):
        self.bus.send(can.Message(arbitration_id=arb, data=bytes(data), is_extended_id=False))

    def close(self):
        self.reader.stop()
        self.bus.shutdown()


def test_config_defaults_are_conservative():
    assert STATION.failsafe_limit_kw == 0.0 and STATION.failsafe_timeout_s == 30.0


def test_failsafe_after_controller_silence(arun):
    async def main():
        dev = device()
        clock = SimClock(speed=None)
        station = STATION.model_copy(update={"failsafe_limit_kw": 4.1})
        sim = EvcsSimulator(station, dev, clock, one_ev(clock), preparing_s=0.0)
        await sim.start()
        client = Client(dev)
        try:
            ccs2 = sim.plug("CCS2")
            client.send(HeartbeatFrame(1, 0))
            client.send(ChargingLimitFrame(1, 40.0, None, 7))  # no validity: no expiry
            await until(lambda: ccs2.limit_kw == 40.0, what="limit taken")
            clock.advance(29.0)
            sim.step(29.0)
            assert sim.limit_in_force(ccs2) == 40.0 and ccs2.p_kw == 40.0
            clock.advance(2.0)  # 31 s without a heartbeat or a limit
            sim.step(2.0)
            assert sim.failsafe and ccs2.limit_kw is None
            assert sim.limit_in_force(ccs2) == 4.1 and ccs2.p_kw == 4.1
            assert sim.limit_in_force(sim.plug("CCS1")) == 4.1
            assert sim.counters["failsafe_trips"] == 1
            clock.advance(600.0)  # stays in fail-safe while the controller is silent
            sim.step(600.0)
            assert ccs2.p_kw == 4.1 and sim.counters["failsafe_trips"] == 1
            client.send(HeartbeatFrame(2, 0))  # the controller returns: the old limit stays gone
            await until(lambda: not sim.failsafe, what="heartbeat back")
            sim.step(1.0)
            assert ccs2.limit_kw is None and sim.limit_in_force(ccs2) == ccs2.p_max_kw
        finally:
            client.close()
            await sim.stop()

    arun(main())


def test_no_controller_no_failsafe(arun):
    """A station that never heard a controller charges at its default (standalone)."""
    clock = SimClock(speed=None)
    sim = EvcsSimulator(STATION, device(), clock, one_ev(clock), preparing_s=0.0)
    clock.advance(3600.0)
    sim.step(3600.0)
    assert not sim.failsafe and sim.limit_in_force(sim.plug("CCS2")) == 150.0


def test_negative_acknowledgements(arun):
    async def main():
        dev = device()
        clock = SimClock(speed=None)
        sim = EvcsSimulator(STATION, dev, clock, one_ev(clock), preparing_s=0.0)
        await sim.start()
        client = Client(dev)
        try:
            ccs2 = sim.plug("CCS2")
            client.send(ChargingLimitFrame(1, 50.0, 60.0, 1))
            await until(lambda: ccs2.limit_kw == 50.0, what="limit taken")
            client.send(ChargingLimitFrame(5, 20.0, 60.0, 2))  # two plugs only
            client.send(ChargingLimitFrame(1, 200.0, 60.0, 3))  # plug rated 150 kW
            arb, data = client.codec.encode(ChargingLimitFrame(1, 10.0, 60.0, 4))
            client.send_raw(arb, data[:5])  # wrong length
            client.send_raw(arb, b"")
            await until(lambda: len(client.rejects) == 4, what="four LimitReject frames")
            got = [(r.request_id, r.plug_idx, r.reason, r.limit_kw) for r in client.rejects]
            assert got == [(2, 5, "plug_index", 20.0), (3, 1, "above_rating", 200.0),
                           (0, 1, "length", None), (0, 255, "length", None)]
            assert ccs2.limit_kw == 50.0 and sim.last_request_id == 1  # nothing changed
            assert sim.counters["limits_rejected"] == 4
        finally:
            client.close()
            await sim.stop()

    arun(main())


@contextlib.asynccontextmanager
async def station_and_driver(bus, **drv_kw):
    """A simulated station on a virtual channel and its driver, running until the exit."""
    dev = device()
    clock = SimClock()
    sim = EvcsSimulator(STATION, dev, clock, one_ev(clock), preparing_s=0.0)
    drv = EvcsCanDriver(dev, bus, site_cfg=CFG, now=clock.now, **drv_kw)
    await sim.start()
    task = asyncio.create_task(drv.run())
    try:
        await until(lambda: drv.last is not None, 10.0, "first valid read")
        yield sim, drv, clock
    finally:
        drv.stop()
        await asyncio.wait_for(task, 10)
        await sim.stop()


def test_driver_invalid_soon_after_station_dies(bus_pair, arun):
    """With ``stale_s`` at 30 s, a dead station is still seen within a few of its cycles."""

    async def main():
        async with station_and_driver(bus_pair[0], stale_s=30.0) as (sim, drv, _clock):
            await until(lambda: len(drv._station_gaps) >= 4, 10.0, "station cycles seen")
            await sim.stop()
            await until(lambda: drv.last is None, 10.0, "invalid after the station died")
            assert drv.counters["invalid_published"] >= 1

    arun(main(), timeout=40)


def test_driver_reports_a_rejected_limit(bus_pair, arun):
    """A LimitReject of the driver's own request fails the write (counted, kept pending)."""

    async def main():
        async with station_and_driver(bus_pair[0]) as (sim, drv, clock):
            drv._plug_max["CCS2"] = 400.0  # a driver whose rating is wrong asks for too much
            sp = EvcsSetpoint(device="EVCS1", limits_kw={"CCS2": 300.0}, ts=clock.now(),
                              valid_until=clock.now() + dt.timedelta(seconds=60))
            await drv.handle_setpoint(sp)
            assert drv.counters["limits_rejected"] == 1 and drv.counters["write_errors"] == 1
            assert drv.active is None and sim.plug("CCS2").limit_kw is None

    arun(main(), timeout=40)
