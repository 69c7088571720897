"""EVCS CAN driver (drivers/evcs_can.py) against the simulated charger (sim_devices/evcs.py).

Real transports only: python-can ``virtual`` channels in-process, the socketcand server over
TCP on 127.0.0.1, zenoh peers on loopback (the driver publishes on one peer, the test
listens and commands on the other).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import uuid

import can

from evdispatch.bus import keys
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.drivers.evcs_can import (
    EvcsCanDriver,
    EvcsCodec,
    PlugSessionFrame,
    PlugStatusFrame,
)
from evdispatch.messages import EvcsMeasurement, EvcsSetpoint, Health
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.evcs import EvcsSimulator
from tests.support.devices import driver_process, ev_session, terminate, until

CFG = load_config(CONFIG_DIR / "ell-sim.yaml")
STATION = CFG.resource("EVCS1")  # CCS1, CCS2 of 150 kW, station 172.5 kW


def device(interface="virtual", port=None, **kw):
    update = {"interface": interface, "channel": f"vc{uuid.uuid4().hex[:8]}",
              "poll_s": 0.1, **kw}
    if port is not None:
        update.update(host="127.0.0.1", port=port)
    return CFG.device("EVCS1").model_copy(update=update)


def one_ev(clock, plug="CCS2", p_max_kw=120.0, soc=0.3, target=0.9, e_kwh=60.0):
    return [ev_session(clock, plug, p_max_kw, soc, target, e_kwh, arrived_s=1.0)]


class Rig:
    """Simulator + driver (bus ``a``) + a listener and commander on bus ``b``."""

    def __init__(self, bus_pair, dev, sessions_fn=one_ev, **sim_kw):
        self.a, self.b = bus_pair
        self.dev = dev
        self.clock = SimClock()
        sim_kw.setdefault("preparing_s", 0.0)
        sim_kw.setdefault("autostep_s", 0.05)
        self.sim = EvcsSimulator(STATION, dev, self.clock, sessions_fn(self.clock), **sim_kw)
        self.driver = EvcsCanDriver(dev, self.a, site_cfg=CFG, now=self.clock.now)
        self.meas: list[EvcsMeasurement] = []
        self.health: list[Health] = []

    async def __aenter__(self):
        p = self.a.prefix
        self.subs = [
            self.b.subscribe(keys.meas(p, "EVCS1"), lambda k, m: self.meas.append(m),
                             expected=EvcsMeasurement),
            self.b.subscribe(keys.health(p, "EVCS1"), lambda k, m: self.health.append(m),
                             expected=Health),
        ]
        await self.sim.start()
        self.task = asyncio.create_task(self.driver.run(), name="evcs-driver")
        return self

    async def __aexit__(self, *exc):
        self.driver.stop()
        await asyncio.wait_for(self.task, 10)
        await self.sim.stop()
        for s in self.subs:
            s.close()

    def last_valid(self):
        good = [m for m in self.meas if m.valid]
        return good[-1] if good else None

    async def measurement(self, pred, timeout_s=5.0, what="measurement"):
        def check():
            m = self.last_valid()
            return m if m is not None and pred(m) else None

        return await until(check, timeout_s, what)

    def command(self, limits, valid_s=30.0):
        sp = EvcsSetpoint(device="EVCS1", limits_kw=limits, ts=self.clock.now(),
                          valid_until=self.clock.now() + dt.timedelta(seconds=valid_s))
        self.b.publish(keys.cmd(self.a.prefix, "EVCS1"), sp)
        return sp


def plug(m, plug_id):
    return next(p for p in m.plugs if p.plug == plug_id)


async def check_measurements(rig):
    m = await rig.measurement(lambda m: plug(m, "CCS2").status == "charging"
                              and plug(m, "CCS2").e_delivered_kwh, what="charging")
    s = rig.sim.plug("CCS2")
    c2, c1 = plug(m, "CCS2"), plug(m, "CCS1")
    assert [p.plug for p in m.plugs] == ["CCS1", "CCS2"]
    assert c2.session_id == str(s.session_id)
    assert (c2.e_ev_kwh, c2.soc_target, c2.p_ev_max_kw) == (60.0, 0.9, 120.0)
    assert abs(c2.soc - s.soc) < 0.01
    assert c2.departure == s.session.departure.replace(microsecond=0) or \
        abs((c2.departure - s.session.departure).total_seconds()) <= 0.5
    assert c2.p_kw == 120.0 and c2.limit_kw == 150.0
    assert 0 < c2.e_delivered_kwh <= s.e_delivered_kwh + 1e-3
    assert c1.status == "available" and c1.session_id is None and c1.soc is None
    assert c1.e_ev_kwh is None and c1.departure is None and c1.p_kw == 0.0
    await until(lambda: rig.health and rig.health[-1].status == "ok", what="health ok")
    assert rig.driver.counters["bad_frames"] == 0


async def check_setpoint(rig):
    rig.command({"CCS2": 40.0, "CCS1": 11.0})
    await until(lambda: rig.sim.plug("CCS2").limit_kw == 40.0, what="limit in the charger")
    assert rig.sim.plug("CCS1").limit_kw == 11.0
    await until(lambda: rig.sim.plug("CCS2").p_kw == 40.0, what="charger follows the limit")
    m = await rig.measurement(lambda m: plug(m, "CCS2").p_kw == 40.0)
    assert plug(m, "CCS2").limit_kw == 40.0 and plug(m, "CCS1").limit_kw == 11.0
    assert rig.driver.counters["limits_confirmed"] >= 1


def test_virtual_measurements_and_setpoints(bus_pair, arun):
    async def main():
        async with Rig(bus_pair, device()) as rig:
            await check_measurements(rig)
            await check_setpoint(rig)
            # above the plug rating: clamped by the driver to 150 kW, unknown plug ignored
            rig.command({"CCS1": 500.0, "NOPE": 3.0})
            await until(lambda: rig.sim.plug("CCS1").limit_kw == 150.0, what="clamped limit")
            assert rig.driver.counters["setpoints_clamped"] == 1

    arun(main())


def test_expired_setpoint_not_applied(bus_pair, arun):
    async def main():
        async with Rig(bus_pair, device()) as rig:
            await rig.measurement(lambda m: plug(m, "CCS2").status == "charging")
            received = rig.sim.counters["limits_received"]
            rig.command({"CCS2": 10.0}, valid_s=-1.0)
            await until(lambda: rig.driver.counters["setpoints_expired"] == 1)
            await asyncio.sleep(0.2)
            assert rig.sim.counters["limits_received"] == received
            assert rig.sim.plug("CCS2").limit_kw is None and rig.sim.plug("CCS2").p_kw == 120.0
            # a short-lived limit applies, then the charger reverts to its default
            rig.command({"CCS2": 20.0}, valid_s=1.5)
            await until(lambda: rig.sim.plug("CCS2").limit_kw == 20.0)
            await rig.measurement(lambda m: plug(m, "CCS2").p_kw == 20.0)
            await until(lambda: rig.sim.plug("CCS2").limit_kw is None, what="expiry")
            m = await rig.measurement(lambda m: plug(m, "CCS2").p_kw == 120.0)
            assert plug(m, "CCS2").limit_kw == 150.0

    arun(main())


def test_bad_frames_counted_and_skipped(bus_pair, arun):
    async def main():
        dev = device()
        async with Rig(bus_pair, dev) as rig:
            m0 = await rig.measurement(lambda m: plug(m, "CCS2").status == "charging")
            codec = EvcsCodec()
            intruder = can.Bus(interface="virtual", channel=dev.channel)
            try:
                arb, data = codec.encode(PlugSessionFrame(1, 1, 60.0, 0.5, 0.9, 120.0))
                bad = [
                    (arb, data[:7]),                          # too short
                    (arb, data[:3] + bytes([250]) + data[4:]),  # SoC 125 %
                    codec.encode(PlugStatusFrame(5, "faulted", 9, 1.0)),  # plug 5 of 2
                ]
                for arb_id, payload in bad:
                    intruder.send(can.Message(arbitration_id=arb_id, data=payload,
                                              is_extended_id=False))
                await until(lambda: rig.driver.counters["bad_frames"] == 3, what="bad frames")
            finally:
                intruder.shutdown()
            n = len(rig.meas)
            await until(lambda: len(rig.meas) > n + 2)
            m = rig.meas[-1]
            assert m.valid and plug(m, "CCS2").soc < 0.5 and plug(m, "CCS2").status == "charging"
            assert plug(m, "CCS2").session_id == plug(m0, "CCS2").session_id
            await until(lambda: rig.health[-1].counters.get("bad_frames") == 3)

    arun(main())


def test_socketcand_in_process_and_charger_restart(bus_pair, free_port, arun):
    """Over TCP (socketcand): measurements and set-points; the charger going away makes
    the driver publish invalid, its return makes it reconnect by itself."""

    async def main():
        dev = device("socketcand", port=free_port())
        async with Rig(bus_pair, dev) as rig:
            assert rig.sim.server.port == dev.port
            await check_measurements(rig)
            await check_setpoint(rig)
            await rig.sim.stop()
            n = len(rig.meas)
            await until(lambda: any(not m.valid for m in rig.meas[n:]), 5.0, "invalid")
            bad = next(m for m in rig.meas[n:] if not m.valid)
            assert bad.plugs == []
            await rig.sim.start()
            await rig.measurement(lambda m: m.ts > bad.ts, 10.0, "valid again")
            assert rig.driver.counters["reconnects"] >= 1

    arun(main(), timeout=40)


def test_driver_process_over_socketcand(free_port, tmp_path, arun):
    """``evdispatch driver EVCS1`` in its own process reaches the charger simulated here
    through the socketcand server (TCP) and this process's zenoh peer."""

    from evdispatch.bus import Bus
    from tests.support.devices import socketcand_site

    can_port, zenoh_port = free_port(), free_port()
    cfg_file = tmp_path / "site.yaml"
    prefix, _ = socketcand_site(cfg_file, can_port, zenoh_port, poll_s=0.1)
    site = load_config(cfg_file)
    dev = site.device("EVCS1")

    async def main():
        clock = SimClock()
        sim = EvcsSimulator(STATION, dev, clock, one_ev(clock), preparing_s=0.0,
                            autostep_s=0.05)
        await sim.start()
        bus = Bus.open(site.bus)
        meas: list[EvcsMeasurement] = []
        sub = bus.subscribe(keys.meas(prefix, "EVCS1"), lambda k, m: meas.append(m),
                            expected=EvcsMeasurement)
        proc, log = driver_process("EVCS1", cfg_file, tmp_path / "driver.log")
        try:
            def charging():
                good = [m for m in meas if m.valid]
                return good and plug(good[-1], "CCS2").status == "charging" \
                    and plug(good[-1], "CCS2").p_kw == 120.0
            await until(lambda: charging() or proc.poll() is not None, 30, "measurements")
            assert proc.poll() is None, (tmp_path / "driver.log").read_text()
            m = [m for m in meas if m.valid][-1]
            assert plug(m, "CCS2").session_id == str(sim.plug("CCS2").session_id)
            assert plug(m, "CCS1").status == "available"
            cmd_key = keys.cmd(prefix, "EVCS1")
            assert await bus.await_subscribers(cmd_key, 10)
            bus.publish(cmd_key, EvcsSetpoint(
                device="EVCS1", limits_kw={"CCS2": 33.3},
                valid_until=clock.now() + dt.timedelta(seconds=30)))
            await until(lambda: sim.plug("CCS2").limit_kw == 33.3, 5, "limit in the charger")
            await until(lambda: [m for m in meas if m.valid
                                 and plug(m, "CCS2").p_kw == 33.3], 5, "limited power")
        finally:
            if proc.poll() is None:
                await terminate(proc, 15.0)
            code = proc.returncode
            log.close()
            sub.close()
            bus.close()
            await sim.stop()
        assert code == 0, (tmp_path / "driver.log").read_text()

    arun(main(), timeout=60)


def test_two_stations_share_one_socketcand_server(bus_pair, free_port, arun):
    """As in ell-sim.yaml: EVCS1 and EVCS2 behind one socketcand port, one channel each."""
    from evdispatch.sim_devices.socketcand import SocketcandServer

    async def main():
        a, b = bus_pair
        port = free_port()
        clock = SimClock()
        devs = {
            sid: CFG.device(sid).model_copy(update={
                "channel": f"vc{uuid.uuid4().hex[:8]}", "port": port, "poll_s": 0.1})
            for sid in ("EVCS1", "EVCS2")
        }
        plugs = {sid: CFG.resource(sid).plugs[0].id for sid in devs}
        meas: dict[str, list] = {sid: [] for sid in devs}
        subs = [b.subscribe(keys.meas(a.prefix, sid), lambda k, m, s=sid: meas[s].append(m),
                            expected=EvcsMeasurement) for sid in devs]
        async with SocketcandServer("127.0.0.1", port) as server:
            sims = {sid: EvcsSimulator(CFG.resource(sid), devs[sid], clock,
                                       one_ev(clock, plug=plugs[sid], p_max_kw=11.0),
                                       server=server, preparing_s=0.0, autostep_s=0.05)
                    for sid in devs}
            drivers = [EvcsCanDriver(devs[sid], a, site_cfg=CFG) for sid in devs]
            for s in sims.values():
                await s.start()
            tasks = [asyncio.create_task(d.run()) for d in drivers]
            try:
                for sid in devs:
                    await until(lambda s=sid: [m for m in meas[s] if m.valid and
                                               plug(m, plugs[s]).status == "charging"],
                                5, f"{sid} charging")
                    m = [m for m in meas[sid] if m.valid][-1]
                    assert [p.plug for p in m.plugs] == [p.id for p in CFG.resource(sid).plugs]
                    assert plug(m, plugs[sid]).p_kw == 11.0
            finally:
                for d in drivers:
                    d.stop()
                await asyncio.gather(*tasks)
                for s in sims.values():
                    await s.stop()
            assert server.running and server.counters["clients"] == 2
        for s in subs:
            s.close()

    arun(main())
