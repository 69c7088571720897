"""The shared driver lifecycle (drivers/base.py) with a minimal in-memory device.

The device here is a plain object standing in for hardware; the code under test (the base
lifecycle, the bus, the codec) is the production code. Protocol drivers are tested against
their simulators over real sockets in the other test modules.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import time

from evdispatch.bus import keys
from evdispatch.clock import SimClock
from evdispatch.drivers.base import Driver
from evdispatch.drivers.config import PolledDeviceModel
from evdispatch.messages import BessMeasurement, BessSetpoint, Health
from tests.support.devices import driving


class Device:
    def __init__(self):
        self.up = True
        self.p_kw = 1.0
        self.written: list = []
        self.writes_fail = False


class MemDriver(Driver):
    kind = "mem"
    measurement_type = BessMeasurement
    setpoint_type = BessSetpoint

    def __init__(self, device, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.device = device
        self.connect_times: list[float] = []
        self.backoffs_s: list[float] = []  # the delay before the next attempt if this one fails

    async def connect(self):
        self.connect_times.append(time.monotonic())
        self.backoffs_s.append(self._backoff_s)
        if not self.device.up:
            raise ConnectionRefusedError("device down")

    async def read(self):
        if not self.device.up:
            raise ConnectionResetError("lost")
        return BessMeasurement(
            device=self.device_id,
            valid=True,
            p_kw=self.device.p_kw,
            p_charge_max_kw=10.0,
            p_discharge_max_kw=5.0,
            ts=self.now(),
        )

    async def write(self, sp):
        if self.device.writes_fail:
            raise OSError("write refused")
        self.device.written.append((sp.p_kw, sp.q_kvar))

    async def close(self):
        pass

    def clamp(self, sp):
        if self.last is None:
            return None
        p = min(max(sp.p_kw, -self.last.p_discharge_max_kw), self.last.p_charge_max_kw)
        return sp if p == sp.p_kw else sp.model_copy(update={"p_kw": p})

    async def on_expired(self, sp):
        if self.device.writes_fail:
            raise OSError("write refused")
        self.device.written.append("safe")


def collector(bus, family):
    sub = bus.subscribe_queue(keys.all(bus.prefix, family))
    return sub


async def drain(sub):
    out = []
    while not sub.queue.empty():
        out.append(sub.queue.get_nowait()[1])
    return out


def until(cond, timeout_s=5.0):
    async def wait():
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert time.monotonic() < deadline, "condition not reached"
            await asyncio.sleep(0.01)

    return wait()


def test_polls_publishes_and_reconnects(bus_pair, arun):
    a, b = bus_pair
    dev = Device()
    poll = 0.05

    async def main():
        meas = collector(a, "meas")
        health = collector(a, "health")
        alive = []
        a.subscribe_alive(keys.all(a.prefix, "alive"), lambda k, up: alive.append(up))
        drv = MemDriver(dev, PolledDeviceModel(id="M1", poll_s=poll, timeout_s=0.05), b,
                        backoff_max_s=0.2)
        try:
            async with driving(drv, 2):
                # the first health message can precede the discovery of this subscriber by the peer;
                # it is repeated every health_period_s, so wait for one to arrive
                await until(
                    lambda: meas.queue.qsize() >= 3 and not health.queue.empty() and alive == [True]
                )
                ms = await drain(meas)
                assert all(m.valid and m.p_kw == 1.0 and m.device == "M1" for m in ms)
                assert [m.seq for m in ms] == list(range(ms[0].seq, ms[0].seq + len(ms)))
                hs = await drain(health)
                assert hs and isinstance(hs[-1], Health) and hs[-1].status == "ok"

                dev.up = False
                seq_down = drv._seq  # the next measurement published, read after the loss
                item = await asyncio.wait_for(meas.get(), 1)
                while item[1].valid:
                    item = await asyncio.wait_for(meas.get(), 1)
                assert item[1].seq == seq_down  # invalid at the first poll after the loss
                bad = item[1]
                assert bad.p_kw is None and bad.soc is None
                deadline = time.monotonic() + 10  # until the back-off reaches its cap
                while (drv.counters["connect_errors"] < 3 or len(drv.backoffs_s) < 4
                       or drv.backoffs_s[-1] < 0.2):
                    assert time.monotonic() < deadline, (drv.counters, drv.backoffs_s)
                    await asyncio.sleep(0.02)
                backoffs = drv.backoffs_s[1:]  # the attempts after the loss
                assert backoffs[0] < backoffs[1] < backoffs[-1] == 0.2  # exponential, capped
                hs = await drain(health)
                assert hs[-1].status == "down" and "connect failed" in hs[-1].detail
                await drain(meas)

                dev.up = True
                await until(lambda: drv.connected and drv.counters["reconnects"] == 1)
                item = await asyncio.wait_for(meas.get(), 1)
                while not item[1].valid:  # invalid ones still in flight
                    item = await asyncio.wait_for(meas.get(), 1)
                assert item[1].p_kw == 1.0
        finally:
            meas.close()
            health.close()
        await until(lambda: alive[-1] is False)

    arun(main())


def test_setpoint_rules(bus_pair, arun):
    a, b = bus_pair
    dev = Device()

    async def main():
        clock = SimClock(speed=None)  # validity ends when the test advances the clock
        drv = MemDriver(dev, PolledDeviceModel(id="M2", poll_s=0.05), b, now=clock.now)
        key = keys.cmd(a.prefix, "M2")
        now = clock.now()
        later = now + dt.timedelta(seconds=30)
        async with driving(drv, 2):
            await until(lambda: drv.last is not None)
            assert await a.await_subscribers(key)
            a.publish(key, BessSetpoint(device="M2", p_kw=3.0, valid_until=now, ts=now))
            a.publish(key, BessSetpoint(device="OTHER", p_kw=3.0, valid_until=later, ts=now))
            a.publish_raw(key, b'{"v":1,"kind":"bess.cmd"}')
            a.publish(key, BessSetpoint(device="M2", p_kw=50.0, valid_until=later, ts=now))
            await until(lambda: len(dev.written) == 1)
            assert dev.written == [(10.0, 0.0)]  # clamped to the live charge limit
            old = now - dt.timedelta(seconds=1)
            a.publish(key, BessSetpoint(device="M2", p_kw=-1.0, valid_until=later, ts=old))
            soon = clock.now() + dt.timedelta(seconds=0.3)
            a.publish(key, BessSetpoint(device="M2", p_kw=-2.0, valid_until=soon))
            await until(lambda: len(dev.written) == 2)
            assert dev.written[1] == (-2.0, 0.0)
            clock.advance(0.5)
            await until(lambda: "safe" in dev.written)  # the set-point in force expired
            c = drv.counters
            assert (
                c["setpoints_expired"],
                c["setpoints_rejected"],
                c["setpoints_stale"],
                c["setpoints_clamped"],
                c["setpoints_applied"],
                c["setpoints_expired_active"],
            ) == (1, 1, 1, 1, 2, 1)
            assert b.counters["malformed"] == 1

    arun(main())


def test_setpoint_while_down_is_applied_on_reconnect(bus_pair, arun):
    a, b = bus_pair
    dev = Device()
    dev.up = False

    async def main():
        drv = MemDriver(dev, PolledDeviceModel(id="M3", poll_s=0.05), b, backoff_max_s=0.1)
        key = keys.cmd(a.prefix, "M3")
        async with driving(drv, 2):
            assert await a.await_subscribers(key)
            later = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=30)
            a.publish(key, BessSetpoint(device="M3", p_kw=0.5, valid_until=later))
            await until(lambda: drv._pending is not None)
            assert dev.written == []
            dev.up = True  # written after the first valid read gives the live limits
            await until(lambda: dev.written == [(0.5, 0.0)])
            assert drv.counters["setpoints_rejected"] == 0
            assert drv.counters["setpoints_applied"] == 1

    arun(main())


def test_failed_writes_are_counted_and_kept_pending(bus_pair, arun):
    a, b = bus_pair
    dev = Device()

    async def main():
        clock = SimClock(speed=None)  # validity ends when the test advances the clock
        drv = MemDriver(dev, PolledDeviceModel(id="M4", poll_s=0.05), b, now=clock.now)
        key = keys.cmd(a.prefix, "M4")
        async with driving(drv, 2):
            await until(lambda: drv.last is not None)
            assert await a.await_subscribers(key)
            soon = clock.now() + dt.timedelta(seconds=0.3)
            a.publish(key, BessSetpoint(device="M4", p_kw=2.0, valid_until=soon))
            await until(lambda: dev.written == [(2.0, 0.0)])
            dev.writes_fail = True
            clock.advance(0.5)
            # the set-point in force expires; its safe state cannot be written
            await until(lambda: drv.counters["write_errors"] == 1)
            assert drv.active is None and drv.counters["setpoints_expired_active"] == 1
            later = clock.now() + dt.timedelta(seconds=30)
            a.publish(key, BessSetpoint(device="M4", p_kw=3.0, valid_until=later))
            await until(lambda: drv.counters["write_errors"] == 2)
            assert drv._pending is not None and drv._pending.p_kw == 3.0
            assert drv.active is None and drv.counters["setpoints_applied"] == 1
            assert dev.written == [(2.0, 0.0)]

    arun(main())


def test_polls_on_a_manual_clock_once_per_advance(bus_pair, arun):
    """With ``sleep=`` of a manual clock the driver reads on the clock's grid: nothing while
    the clock stands still, one read per advance (however far), stamped with the clock."""
    a, b = bus_pair
    dev = Device()
    clock = SimClock(speed=None, start=dt.datetime(2016, 6, 16, 10, tzinfo=dt.UTC))

    async def main():
        # poll_s far above the test's wall time: every read after the first is the clock's
        drv = MemDriver(dev, PolledDeviceModel(id="M1", poll_s=30.0, timeout_s=0.5), b,
                        now=clock.now, sleep=clock.sleep)
        async with driving(drv, 2):
            await until(lambda: drv.counters["reads"] == 1)
            await asyncio.sleep(0.2)  # wall time passes, the simulated clock does not
            assert drv.counters["reads"] == 1
            for k in range(2, 5):
                clock.advance(75.0)  # past two ticks of poll_s: one read, not two
                await until(lambda k=k: drv.counters["reads"] == k)
                await asyncio.sleep(0.05)
                assert drv.counters["reads"] == k
                assert drv.last.ts == clock.now()

    arun(main())


class SlowDevice(Device):
    """A device whose set-point writes wait until released (a slow link)."""

    def __init__(self):
        super().__init__()
        self.started = asyncio.Event()
        self.release = asyncio.Event()


class SlowWriteDriver(MemDriver):
    async def write(self, sp):
        self.device.started.set()
        await self.device.release.wait()
        await super().write(sp)


def test_an_expired_setpoint_never_overwrites_a_newer_one(arun):
    """A set-point whose write holds the I/O lock when the previous one expires: the expiry's
    safe state, which waited for the lock, must not overwrite it (it did: the device was left
    at its safe state while the driver believed the new set-point in force)."""
    from evdispatch.bus import MemoryBus

    t0 = dt.datetime(2016, 6, 16, 12, tzinfo=dt.UTC)
    clock = SimClock(speed=None, start=t0)
    dev = SlowDevice()

    def sp(p_kw: float, at: dt.datetime) -> BessSetpoint:
        return BessSetpoint(device="M1", p_kw=p_kw, q_kvar=0.0, ts=at,
                            valid_until=at + dt.timedelta(seconds=30))

    async def main():
        with MemoryBus("t") as bus:
            drv = SlowWriteDriver(dev, PolledDeviceModel(id="M1", poll_s=1.0, timeout_s=5.0),
                                  bus, now=clock.now)
            drv.last = await drv.read()
            dev.release.set()
            first = sp(2.0, t0)
            await drv._apply(first)
            assert drv.active == first and dev.written == [(2.0, 0.0)]
            dev.release.clear()
            dev.started.clear()
            clock.advance(30.0)  # the first set-point's validity ends now
            newer = sp(3.0, clock.now())
            writing = asyncio.create_task(drv._apply(newer))
            await dev.started.wait()  # the newer set-point's write holds the lock
            expiring = asyncio.create_task(drv._expire_active())
            for _ in range(5):
                await asyncio.sleep(0)  # the expiry now waits for the lock
            dev.release.set()
            await asyncio.gather(writing, expiring)
            assert drv.active == newer
            assert dev.written == [(2.0, 0.0), (3.0, 0.0)], dev.written
            assert drv.counters["setpoints_expired_active"] == 0

    arun(main(), timeout=30)
