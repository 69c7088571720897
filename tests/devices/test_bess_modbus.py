"""BESS Modbus driver against the BESS simulator over real sockets on 127.0.0.1.

Both sides use the shipped register map; the driver publishes on a real zenoh peer and the
test observes from another peer. Set-points are checked in the simulator's state.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from evdispatch.bus import keys
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.drivers import create, driver_class
from evdispatch.drivers.bess_modbus import BessModbusDriver, clamp_pq
from evdispatch.drivers.modbus_map import RegisterMapError, load_map, parse_map
from evdispatch.messages import BessMeasurement, BessSetpoint, EvcsSetpoint, Health
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.bess import BessSim
from tests.support.devices import terminate

SIM_CFG = CONFIG_DIR / "ell-sim.yaml"
POLL = 0.1


@pytest.fixture(scope="module")
def site():
    return load_config(SIM_CFG)


def utc_in(seconds: float) -> dt.datetime:
    return dt.datetime.now(dt.UTC) + dt.timedelta(seconds=seconds)


async def until(cond, timeout_s=5.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


class Rig:
    """Simulator + driver (in this loop) + an observer peer; torn down in ``close``."""

    def __init__(
        self, site, bus_pair, port, *, poll_s=POLL, hb_timeout_s=None, speed=1.0, **sim_kw
    ):
        self.observer, self.drv_bus = bus_pair
        self.dev = site.device("BESS1").model_copy(
            update={"port": port, "poll_s": poll_s, "timeout_s": 0.2}
        )
        self.res = site.resource("BESS1")
        self.clock = SimClock(speed=speed)
        self.site = site
        self.sim = BessSim(
            self.res,
            self.dev,
            self.clock,
            autostep_s=0.02,
            heartbeat_timeout_s=hb_timeout_s,
            **sim_kw,
        )
        self.driver = None
        self.task = None

    async def start(self, **drv_kw):
        await self.sim.start()
        self.meas = self.observer.subscribe_queue(
            keys.meas(self.observer.prefix, "BESS1"), expected=BessMeasurement
        )
        self.health = self.observer.subscribe_queue(
            keys.health(self.observer.prefix, "BESS1"), expected=Health
        )
        self.start_driver(**drv_kw)
        await until(lambda: self.driver.last is not None, what="first valid read")
        self.cmd_key = keys.cmd(self.observer.prefix, "BESS1")
        assert await self.observer.await_subscribers(self.cmd_key)
        return self

    def start_driver(self, **drv_kw):
        self.driver = create(self.dev, self.drv_bus, site_cfg=self.site, **drv_kw)
        self.task = asyncio.create_task(self.driver.run())

    async def stop_driver(self):
        if self.task is not None:
            self.driver.stop()
            await asyncio.wait_for(self.task, 3)
            self.task = None

    async def close(self):
        await self.stop_driver()
        for sub in (getattr(self, "meas", None), getattr(self, "health", None)):
            if sub is not None:
                sub.close()
        await self.sim.stop()

    async def next_meas(self, pred=lambda m: True, timeout_s=3.0):
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("no matching measurement")
            _, m = await asyncio.wait_for(self.meas.get(), left)
            if pred(m):
                return m

    async def fresh_meas(self, timeout_s=3.0):
        """The next measurement published after now (older ones discarded)."""
        while not self.meas.queue.empty():
            self.meas.queue.get_nowait()
        return await self.next_meas(timeout_s=timeout_s)

    def send(self, p_kw, q_kvar=0.0, valid_s=30.0, **kw):
        sp = BessSetpoint(
            device="BESS1", p_kw=p_kw, q_kvar=q_kvar, valid_until=utc_in(valid_s), **kw
        )
        self.observer.publish(self.cmd_key, sp)
        return sp


def run_rig(arun, site, bus_pair, free_port, body, **kw):
    async def main():
        rig = Rig(site, bus_pair, free_port(), **kw)
        try:
            await rig.start()
            await body(rig)
        finally:
            await rig.close()

    arun(main(), timeout=60)


# --------------------------------------------------------------------------- map, pure


def test_shipped_map_round_trips():
    m = load_map(CONFIG_DIR / "registers" / "bess.yaml")
    vals = {"p_set_kw": -123.45, "q_set_kvar": 12.3, "enable": 1}
    start, words = m.encode_block(vals)
    assert start == 100 and len(words) == 4
    assert m.decode_block(start, words) == pytest.approx(vals)
    assert m.blocks() == [(0, 11), (100, 5)]
    assert m["p_kw"].decode(m["p_kw"].encode(-150.0)) == pytest.approx(-150.0)
    with pytest.raises(RegisterMapError, match="does not fit"):
        m["q_set_kvar"].encode(5000.0)
    assert m.alarm_names(m.alarm_bit("dc_fault") | m.alarm_bit("soc_low")) == [
        "dc_fault",
        "soc_low",
    ]


def test_bad_map_lists_every_problem(tmp_path):
    bad = {
        "registers": {
            "a": {"address": 0, "type": "int32"},
            "b": {"address": 1, "type": "uint16"},  # overlaps a
            "c": {"address": 5, "type": "float128"},
            "d": {"address": 6, "type": "int16", "access": "x", "scale": 1},
            "e": {"address": 7, "type": "int16", "colour": "red"},
        },
        "word_order": "middle",
    }
    with pytest.raises(RegisterMapError) as info:
        parse_map(bad, "bad.yaml")
    text = str(info.value)
    for needle in ("overlap", "float128", "access", "colour", "word_order"):
        assert needle in text
    p = tmp_path / "x.yaml"
    p.write_text("registers: {a: {address: 0, type: int16}")
    with pytest.raises(RegisterMapError, match="not valid YAML"):
        load_map(p)


def test_clamp_pq():
    assert clamp_pq(200, 0, 150, 150, 150) == (150, 0)
    assert clamp_pq(-200, 0, 150, 100, 150) == (-100, 0)
    p, q = clamp_pq(120, 120, 150, 150, 150)
    assert p == 120 and q == pytest.approx(90.0)
    assert clamp_pq(10, -5, 0, 150, 150) == (0, -5)


def test_registry_finds_the_driver():
    assert driver_class("bess_modbus") is BessModbusDriver


def test_simulator_physics(site):
    res = site.resource("BESS2")
    sim = BessSim(
        res,
        site.device("BESS2"),
        SimClock(),
        efficiency=0.9,
        ramp_kw_s=5.0,
        heartbeat_timeout_s=None,
    )
    sim.enabled, sim.p_set_kw = True, 100.0  # above 25 kVA
    sim.step(1.0)
    assert sim.p_kw == pytest.approx(5.0)  # ramp
    for _ in range(10):
        sim.step(1.0)
    assert sim.p_kw == pytest.approx(25.0)  # apparent power limit
    soc0 = sim.soc
    sim.step(360.0)
    assert sim.soc - soc0 == pytest.approx(0.9 * 25.0 * 0.1 / 25.0)  # losses
    for _ in range(100):
        sim.step(360.0)
    assert sim.soc == pytest.approx(res.soc_max) and sim.p_kw == 0.0
    assert sim.limits() == (0.0, 25.0)
    sim.p_set_kw = -25.0
    for _ in range(20):
        sim.step(1.0)
    assert sim.p_kw == pytest.approx(-25.0)
    sim.set_alarm("dc_fault")
    assert sim.target() == (0.0, 0.0) and sim.status == "fault"


# --------------------------------------------------------------------------- in process


def test_measurements_and_setpoints(arun, site, bus_pair, free_port):
    async def body(rig):
        m = await rig.next_meas()
        assert m.valid and m.device == "BESS1"
        assert m.soc == pytest.approx(rig.res.soc_init, abs=1e-3)
        assert (m.p_charge_max_kw, m.p_discharge_max_kw, m.s_max_kva) == (150.0, 150.0, 150.0)
        assert m.p_kw == 0.0 and m.enabled is False
        hb0 = rig.sim.counters["heartbeats"]
        await until(lambda: rig.sim.counters["heartbeats"] >= hb0 + 3,
                    what="a heartbeat every poll")

        rig.send(-60.0, 20.0)
        await until(lambda: rig.sim.p_set_kw == -60.0, what="set-point in the device")
        assert rig.sim.q_set_kvar == 20.0 and rig.sim.enabled
        rig.clock.advance(1.0)  # the converter ramps to the set-point (150 kW/s)
        m = await rig.next_meas(lambda m: m.p_kw == pytest.approx(-60.0, abs=0.01))
        assert m.q_kvar == pytest.approx(20.0, abs=0.01) and m.enabled
        assert m.status == rig.sim.map.status_code("running")
        soc_before = rig.sim.soc
        rig.clock.advance(50.0)  # 50 s at 60 kW: -0.83 kWh
        await until(lambda: rig.sim.soc < soc_before, what="the simulator steps")
        m = await rig.fresh_meas()
        assert m.soc < rig.res.soc_init - 0.002  # discharging
        assert m.soc == pytest.approx(rig.sim.soc, abs=2e-4)
        # clamped to the live limits: P to 150 kW, Q to the circle
        rig.send(400.0, 100.0)
        await until(lambda: rig.sim.p_set_kw == 150.0, what="clamped set-point")
        assert rig.sim.q_set_kvar == 0.0
        assert rig.driver.counters["setpoints_clamped"] == 1
        assert rig.driver.counters["write_errors"] == 0

    # a manual clock: the simulated time passes when the test advances it, so the SoC the
    # driver reads is the simulator's whatever the delay of the measurement
    run_rig(arun, site, bus_pair, free_port, body, speed=None)


def test_expired_setpoint_not_applied(arun, site, bus_pair, free_port):
    async def body(rig):
        rig.send(50.0, valid_s=-1.0)  # already expired
        await until(lambda: rig.driver.counters["setpoints_expired"] == 1, what="drop")
        await asyncio.sleep(3 * POLL)
        assert rig.sim.p_set_kw == 0.0 and rig.sim.counters["setpoint_writes"] == 0
        # a set-point that expires while in force: the driver writes 0 kW
        rig.send(40.0, valid_s=0.5)
        await until(lambda: rig.sim.p_set_kw == 40.0, what="applied")
        await until(lambda: rig.sim.p_set_kw == 0.0, what="reset at expiry")
        assert rig.driver.counters["setpoints_expired_active"] == 1

    run_rig(arun, site, bus_pair, free_port, body)


def test_malformed_bus_message_dropped_and_counted(arun, site, bus_pair, free_port):
    async def body(rig):
        rig.observer.publish_raw(rig.cmd_key, b"\x00not json")
        rig.observer.publish_raw(rig.cmd_key, b'{"v":1,"kind":"bess.cmd","ts":"x","seq":0}')
        rig.observer.publish(
            rig.cmd_key, EvcsSetpoint(device="BESS1", limits_kw={"A": 1.0}, valid_until=utc_in(30))
        )
        await until(lambda: rig.drv_bus.counters["malformed"] == 3, what="3 dropped")
        rig.send(25.0)
        await until(lambda: rig.sim.p_set_kw == 25.0, what="driver still applies")
        assert rig.sim.counters["setpoint_writes"] == 1

    run_rig(arun, site, bus_pair, free_port, body)


def test_simulator_restart_invalid_then_reconnect(arun, site, bus_pair, free_port):
    async def body(rig):
        rig.send(30.0)
        await until(lambda: rig.sim.p_set_kw == 30.0, what="first set-point")
        await rig.next_meas(lambda m: m.valid)
        seq_stop = rig.driver._seq  # the next measurement published
        await rig.sim.stop()
        bad = await rig.next_meas(lambda m: not m.valid)
        # invalid within 2 polls: the poll in flight at the stop may still have succeeded
        assert bad.seq <= seq_stop + 1, "invalid within 2 poll periods"
        assert bad.p_kw is None and bad.soc is None and bad.p_charge_max_kw is None
        _, h = await asyncio.wait_for(rig.health.get(), 2)
        while h.status == "ok":
            _, h = await asyncio.wait_for(rig.health.get(), 2)
        assert h.status in ("invalid", "down")
        rig.send(-20.0)  # arrives while the device is unreachable: kept, not lost
        await asyncio.sleep(0.5)  # stays down a while: connect attempts fail, back off
        assert rig.driver.counters["connect_errors"] >= 1
        assert rig.sim.p_set_kw == 30.0
        await rig.sim.start()
        await rig.next_meas(lambda m: m.valid, timeout_s=5)
        assert rig.driver.counters["reconnects"] == 1
        await until(lambda: rig.sim.p_set_kw == -20.0, what="pending set-point written")
        rig.send(-10.0)  # and set-points flow again
        await until(lambda: rig.sim.p_set_kw == -10.0, what="set-point after reconnect")
        assert rig.driver.counters["write_errors"] == 0
        # a reboot loses the set-points: the driver's next one is written again
        await rig.sim.restart(down_s=0.1, reboot=True)
        assert rig.sim.p_set_kw == 0.0 and not rig.sim.enabled
        await rig.next_meas(lambda m: m.valid and m.enabled is False, timeout_s=5)
        rig.send(5.0)
        await until(lambda: rig.sim.p_set_kw == 5.0 and rig.sim.enabled, what="after reboot")

    run_rig(arun, site, bus_pair, free_port, body)


def test_heartbeat_stop_drives_converter_to_zero(arun, site, bus_pair, free_port):
    async def body(rig):
        rig.send(80.0, valid_s=60)
        await until(lambda: rig.sim.p_kw == pytest.approx(80.0), what="running at 80 kW")
        await rig.stop_driver()  # the heartbeat stops, the set-point stays in the device
        assert rig.sim.p_set_kw == 80.0
        await until(lambda: rig.sim.heartbeat_lost, timeout_s=10, what="watchdog")
        await until(lambda: rig.sim.p_kw == 0.0, timeout_s=10, what="0 kW")
        assert rig.sim.status == "heartbeat_timeout"
        assert rig.sim.alarms_now() & rig.sim.map.alarm_bit("heartbeat_timeout")
        rig.start_driver()  # heartbeat back: the trip cleared enable, the converter waits
        await until(lambda: not rig.sim.heartbeat_lost, what="heartbeat back")
        m = await rig.next_meas(lambda m: m.status == rig.sim.map.status_code("off"))
        assert m.p_kw == 0.0 and not m.enabled
        rig.send(80.0, valid_s=60)  # a fresh enable
        m = await rig.next_meas(lambda m: m.p_kw == pytest.approx(80.0, abs=0.01))
        assert m.alarms & rig.sim.map.alarm_bit("heartbeat_timeout") == 0

    # A watchdog well above the driver's heartbeat period, so a loaded machine cannot trip it
    # again between the fresh enable and the measurement.
    run_rig(arun, site, bus_pair, free_port, body, hb_timeout_s=1.5)


def test_alarm_trip_reports_zero_limits_and_rejects_nothing(arun, site, bus_pair, free_port):
    async def body(rig):
        rig.sim.set_alarm("overtemperature")
        m = await rig.next_meas(lambda m: m.alarms)
        assert (m.p_charge_max_kw, m.p_discharge_max_kw) == (0.0, 0.0)
        assert m.status == rig.sim.map.status_code("fault")
        await until(lambda: rig.driver.last.alarms, what="driver sees alarm")
        rig.send(50.0)
        await until(lambda: rig.sim.counters["setpoint_writes"] == 1, what="write")
        assert rig.sim.p_set_kw == 0.0  # clamped to the live limits (0 kW while tripped)

    run_rig(arun, site, bus_pair, free_port, body)


# --------------------------------------------------------------------------- processes


def write_site(tmp_path: Path, modbus_port: int, zenoh_port: int, prefix: str) -> Path:
    cfg = {
        "extends": str(SIM_CFG),
        "devices": [
            {
                "id": "BESS1",
                "driver": "bess_modbus",
                "host": "127.0.0.1",
                "port": modbus_port,
                "unit": 1,
                "registers": str(CONFIG_DIR / "registers" / "bess.yaml"),
                "poll_s": POLL,
                "timeout_s": 0.5,
            }
        ],
        "bus": {
            "prefix": prefix,
            "zenoh": {
                "mode": "peer",
                "listen": [f"tcp/127.0.0.1:{zenoh_port}"],
                "multicast": False,
            },
        },
    }
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_driver_as_separate_process(arun, tmp_path, free_port):
    from evdispatch.bus import Bus

    mb_port, z_port = free_port(), free_port()
    prefix = f"p{os.getpid()}"
    cfg_path = write_site(tmp_path, mb_port, z_port, prefix)
    site = load_config(cfg_path)

    async def main():
        bus = Bus.open({"prefix": prefix, "zenoh": {"listen": [f"tcp/127.0.0.1:{z_port}"]}})
        sim = BessSim(
            site.resource("BESS1"),
            site.device("BESS1"),
            SimClock(),
            autostep_s=0.02,
            heartbeat_timeout_s=None,
        )
        await sim.start()
        proc = subprocess.Popen(
            [sys.executable, "-m", "evdispatch", "driver", "BESS1", "--config", str(cfg_path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        meas = bus.subscribe_queue(keys.meas(prefix, "BESS1"), expected=BessMeasurement)
        try:
            _, m = await asyncio.wait_for(meas.get(), 20)
            assert m.device == "BESS1"
            while not m.valid:
                _, m = await asyncio.wait_for(meas.get(), 5)
            assert m.soc == pytest.approx(0.5, abs=1e-3)
            key = keys.cmd(prefix, "BESS1")
            assert await bus.await_subscribers(key, 10)
            bus.publish(
                key, BessSetpoint(device="BESS1", p_kw=-42.0, q_kvar=7.0, valid_until=utc_in(30))
            )
            await until(lambda: sim.p_set_kw == -42.0, what="set-point in the device")
            assert sim.q_set_kvar == 7.0
            while not (m.valid and m.p_kw == pytest.approx(-42.0, abs=0.01)):
                _, m = await asyncio.wait_for(meas.get(), 5)
        finally:
            out = await terminate(proc, 10)
            meas.close()
            bus.close()
            await sim.stop()
        assert proc.returncode == 0, out.decode(errors="replace")

    arun(main(), timeout=60)
