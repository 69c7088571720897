"""PMU driver against the PMU simulator over real TCP on 127.0.0.1, publishing on zenoh."""

from __future__ import annotations

import asyncio
import datetime as dt
import math
import time

import pytest

from evdispatch.bus import keys
from evdispatch.clock import SimClock
from evdispatch.drivers import c37118 as c
from evdispatch.drivers.pmu_c37118 import PmuDevice, PmuDriver
from evdispatch.messages import BessSetpoint, Health, PmuMeasurement
from evdispatch.sim_devices.pmu import PmuSimulator
from tests.support.devices import driving, terminate

V_BASE_LV = 400.0 / math.sqrt(3.0)


def pmu_cfg(port: int, **kw) -> PmuDevice:
    cfg = {"id": "PMU-B02", "driver": "pmu_c37118", "host": "127.0.0.1", "port": port,
           "idcode": 2, "bus": "B02", "publish_hz": 10.0, "timeout_s": 0.5}
    cfg.update(kw)
    return PmuDevice(**cfg)


class Collector:
    """Messages received on one key (zenoh callback thread -> list)."""

    def __init__(self, bus, key, expected):
        self.items: list = []
        self.sub = bus.subscribe(key, lambda k, m: self.items.append(m), expected=expected)

    async def wait(self, cond, timeout_s=5.0):
        deadline = time.monotonic() + timeout_s
        while not cond(self.items):
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out; last items: {self.items[-3:]}")
            await asyncio.sleep(0.02)

    def close(self):
        self.sub.close()


def test_driver_publishes_simulator_phasors(bus_pair, free_port, arun):
    a, b = bus_pair
    port = free_port()
    start = dt.datetime(2016, 6, 16, 10, 0, tzinfo=dt.UTC)
    clock = SimClock(speed=60.0, start=start)

    async def main():
        sim = PmuSimulator(pmu_cfg(port), clock, kv=0.4, current_name="I1")
        sim.set_state(1.023, -0.0512, f_hz=50.013, rocof_hz_s=-0.02, i_a=41.5,
                      i_angle_rad=-0.3)
        meas = Collector(a, keys.meas(a.prefix, "PMU-B02"), PmuMeasurement)
        health = Collector(a, keys.health(a.prefix, "PMU-B02"), Health)
        drv = PmuDriver(pmu_cfg(port), b, v_base_v=V_BASE_LV, now=clock.now)
        async with sim, driving(drv):
            await meas.wait(lambda xs: any(m.valid for m in xs))
            t0, n0 = time.monotonic(), len(meas.items)
            await asyncio.sleep(1.0)  # a window to count the stream's frames over
            rate = (len(meas.items) - n0) / (time.monotonic() - t0)
            m = meas.items[-1]
            sim_now = clock.now()
            assert sim.streaming_clients == 1
        meas.close()
        await health.wait(lambda xs: any(h.status == "down" for h in xs))
        health.close()
        return m, rate, sim_now, drv, sim

    m, rate, sim_now, drv, sim = arun(main())
    assert m.valid and m.device == "PMU-B02" and m.bus == "B02" and m.idcode == 2
    assert m.v_pu == pytest.approx(1.023, rel=1e-6)
    assert m.v_angle_rad == pytest.approx(-0.0512, abs=1e-6)
    assert m.f_hz == pytest.approx(50.013, abs=1e-5)
    assert m.rocof_hz_s == pytest.approx(-0.02, abs=1e-6)
    assert [p.name for p in m.phasors] == ["V1", "I1"]
    assert m.phasors[0].mag == pytest.approx(1.023 * V_BASE_LV, rel=1e-6)
    assert m.phasors[1].mag == pytest.approx(41.5, rel=1e-6)
    assert m.phasors[1].angle_rad == pytest.approx(-0.3, abs=1e-6)
    # time tags follow the accelerated simulation clock (60x: 0.2 s wall = 12 s)
    assert abs((sim_now - m.measured_at).total_seconds()) < 15.0
    assert m.measured_at > start
    # decimated from 50 frames/s to publish_hz = 10
    assert 7.0 <= rate <= 12.0
    assert drv.counters["data_frames"] > 3 * drv.counters["published"] - 10
    assert drv.counters["bad_frames"] == 0 and drv.counters["read_errors"] == 0
    assert sim.counters["commands"] >= 3  # off, send CFG-2, on (and off on close)


@pytest.mark.parametrize("polar", [True, False])
def test_integer_formats_over_tcp(bus_pair, free_port, arun, polar):
    a, b = bus_pair
    port = free_port()
    clock = SimClock()

    async def main():
        sim = PmuSimulator(pmu_cfg(port), clock, kv=0.4, current_name="I1", polar=polar,
                           phasor_float=False, freq_float=False)
        sim.set_state(0.987, 0.25, f_hz=49.987, rocof_hz_s=0.12, i_a=123.4, i_angle_rad=2.9)
        meas = Collector(a, keys.meas(a.prefix, "PMU-B02"), PmuMeasurement)
        drv = PmuDriver(pmu_cfg(port), b, v_base_v=V_BASE_LV)
        async with sim, driving(drv):
            await meas.wait(lambda xs: any(m.valid for m in xs))
        meas.close()
        return [m for m in meas.items if m.valid][-1], drv

    m, drv = arun(main())
    cfg = drv.config.pmus[0]
    assert (cfg.polar, cfg.phasor_float, cfg.freq_float) == (polar, False, False)
    v_step = cfg.phasors[0].scale * 1e-5  # [V per bit]
    assert m.phasors[0].mag == pytest.approx(0.987 * V_BASE_LV, abs=2 * v_step)
    assert m.v_angle_rad == pytest.approx(0.25, abs=2e-3 if not polar else 1e-4)
    assert m.phasors[1].mag == pytest.approx(123.4, abs=0.2)
    assert m.phasors[1].angle_rad == pytest.approx(2.9, abs=2e-3)
    assert m.f_hz == pytest.approx(49.987, abs=1e-3)
    assert m.rocof_hz_s == pytest.approx(0.12, abs=1e-2)


def test_bad_frames_are_counted_and_skipped(bus_pair, free_port, arun):
    a, b = bus_pair
    port = free_port()
    clock = SimClock()

    async def main():
        sim = PmuSimulator(pmu_cfg(port), clock, kv=0.4)
        meas = Collector(a, keys.meas(a.prefix, "PMU-B02"), PmuMeasurement)
        health = Collector(a, keys.health(a.prefix, "PMU-B02"), Health)
        drv = PmuDriver(pmu_cfg(port), b, v_base_v=V_BASE_LV)
        async with sim, driving(drv):
            await meas.wait(lambda xs: any(m.valid for m in xs))
            for kind in ("crc", "truncate", "length", "garbage", "false_sync", "crc"):
                sim.inject(kind)
                await asyncio.sleep(0.05)
            sim.set_state(1.01, 0.1)
            await meas.wait(lambda xs: xs[-1].valid and xs[-1].v_pu == pytest.approx(
                1.01, rel=1e-6))
            await asyncio.sleep(0.3)
            n_valid = len(meas.items)
        meas.close()
        await health.wait(lambda xs: any(h.counters.get("bad_crc", 0) >= 2 for h in xs))
        health.close()
        return meas.items[:n_valid], drv, sim

    items, drv, sim = arun(main())
    assert sim.counters["faults_sent"] == 6
    k = drv.counters
    # two CRC faults, a truncated frame (seen as a bad CRC or a length overrunning the next
    # frame, depending on how the bytes arrive), a wrong length field, a false SYNC
    assert k["bad_crc"] >= 2 and k["bad_length"] >= 2
    assert k["bad_crc"] + k["bad_length"] >= 5
    assert k["skipped_bytes"] > 0                 # garbage
    assert k["bad_frames"] >= 5
    # never raised out of the driver: no failed read, no reconnect, no invalid publication
    assert k["read_errors"] == 0 and k["reconnects"] == 0 and k["connects"] == 1
    assert all(m.valid for m in items)


def test_stat_error_gives_invalid_measurement(bus_pair, free_port, arun):
    a, b = bus_pair
    port = free_port()

    async def main():
        sim = PmuSimulator(pmu_cfg(port), SimClock(), kv=0.4)
        meas = Collector(a, keys.meas(a.prefix, "PMU-B02"), PmuMeasurement)
        drv = PmuDriver(pmu_cfg(port), b, v_base_v=V_BASE_LV)
        async with sim, driving(drv):
            await meas.wait(lambda xs: any(m.valid for m in xs))
            sim.stat = c.make_stat(data_error=3)
            await meas.wait(lambda xs: not xs[-1].valid)
            sim.stat = 0
            await meas.wait(lambda xs: xs[-1].valid)
        meas.close()
        return meas.items, drv

    items, drv = arun(main())
    bad = [m for m in items if not m.valid]
    assert bad and all(m.v_pu is None and m.phasors == [] for m in bad)
    assert drv.counters["stat_errors"] >= 1 and drv.counters["reconnects"] == 0


def test_simulator_restart_invalid_then_reconnect(bus_pair, free_port, arun):
    a, b = bus_pair
    port = free_port()

    async def main():
        clock = SimClock()
        meas = Collector(a, keys.meas(a.prefix, "PMU-B02"), PmuMeasurement)
        drv = PmuDriver(pmu_cfg(port), b, v_base_v=V_BASE_LV, backoff_max_s=0.4)
        sim = PmuSimulator(pmu_cfg(port), clock, kv=0.4)
        await sim.start()
        try:
            async with driving(drv):
                await meas.wait(lambda xs: any(m.valid for m in xs))
                await sim.stop()
                t_stop = time.monotonic()
                await meas.wait(lambda xs: not xs[-1].valid)
                t_invalid = time.monotonic() - t_stop
                sim = PmuSimulator(pmu_cfg(port), clock, kv=0.4)
                sim.set_state(0.99, 0.0)
                await sim.start()
                await meas.wait(
                    lambda xs: xs[-1].valid and abs(xs[-1].v_pu - 0.99) < 1e-6, timeout_s=10.0
                )
        finally:
            await sim.stop()
        meas.close()
        return t_invalid, drv

    t_invalid, drv = arun(main())
    # the stream ends at once (EOF): invalid within two publish periods plus scheduling slack
    assert t_invalid < 2 * drv.poll_s + 0.3
    assert drv.counters["reconnects"] >= 1 and drv.counters["read_errors"] >= 1


def test_no_config_from_device_is_a_connect_error(bus_pair, free_port, arun):
    """A TCP server that is not a PMU (closes at once): connect fails, backoff, no raise."""
    a, b = bus_pair
    port = free_port()

    async def main():
        async def hang_up(reader, writer):
            writer.close()

        server = await asyncio.start_server(hang_up, "127.0.0.1", port)
        meas = Collector(a, keys.meas(a.prefix, "PMU-B02"), PmuMeasurement)
        drv = PmuDriver(pmu_cfg(port), b, v_base_v=V_BASE_LV)
        try:
            async with driving(drv):
                await meas.wait(lambda xs: len(xs) >= 3)
        finally:
            server.close()
            await server.wait_closed()
        meas.close()
        return meas.items, drv

    items, drv = arun(main())
    assert not any(m.valid for m in items)
    assert drv.counters["connect_errors"] >= 1


def test_setpoint_to_a_pmu_is_rejected(bus_pair, free_port, arun):
    a, b = bus_pair
    port = free_port()

    async def main():
        sim = PmuSimulator(pmu_cfg(port), SimClock(), kv=0.4)
        drv = PmuDriver(pmu_cfg(port), b, v_base_v=V_BASE_LV)
        meas = Collector(a, keys.meas(a.prefix, "PMU-B02"), PmuMeasurement)
        async with sim, driving(drv):
            await meas.wait(lambda xs: any(m.valid for m in xs))
            key = keys.cmd(a.prefix, "PMU-B02")
            await a.await_subscribers(key)
            a.publish(key, BessSetpoint(device="PMU-B02", p_kw=1.0,
                                        valid_until=dt.datetime.now(dt.UTC)
                                        + dt.timedelta(seconds=10)))
            deadline = time.monotonic() + 5
            while drv.counters["setpoints_rejected"] == 0 and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
        meas.close()
        return drv

    drv = arun(main())
    assert drv.counters["setpoints_rejected"] == 1 and drv.counters["setpoints_applied"] == 0


def test_simulator_answers_commands_of_several_clients(free_port, arun):
    port = free_port()

    async def client(cmds):
        r, w = await asyncio.open_connection("127.0.0.1", port)
        sp = c.FrameSplitter()
        for cmd in cmds:
            w.write(c.encode_command(2, cmd))
        await w.drain()
        frames = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and len(frames) < 6:
            try:
                data = await asyncio.wait_for(r.read(4096), 0.5)
            except TimeoutError:
                break
            if not data:
                break
            frames += sp.feed(data)
        w.close()
        await w.wait_closed()
        return [c.peek(f)[0] for f in frames], frames

    async def main():
        sim = PmuSimulator(pmu_cfg(port), SimClock(), kv=20.0)
        async with sim:
            (t1, f1), (t2, _) = await asyncio.gather(
                client([c.Command.SEND_HDR, c.Command.SEND_CFG2, c.Command.DATA_ON]),
                client([c.Command.SEND_CFG1]))
        return t1, f1, t2, sim

    t1, f1, t2, sim = arun(main())
    assert t1[:2] == [c.FrameType.HEADER, c.FrameType.CFG2]
    assert set(t1[2:]) == {c.FrameType.DATA} and len(t1) >= 4
    assert t2 == [c.FrameType.CFG1]  # transmission never turned on: configuration only
    cfg = c.decode_frame(f1[1])
    data = c.decode_frame(f1[2], cfg)
    assert data.pmus[0].phasors[0][0] == pytest.approx(20e3 / math.sqrt(3), rel=1e-6)
    assert "PMU-B02" in c.decode_frame(f1[0]).text
    assert sim.counters["clients"] == 2


def test_driver_as_separate_process(arun, tmp_path, free_port):
    """`evdispatch driver PMU-B03 --config FILE` in its own process against the simulator."""
    import os
    import subprocess
    import sys

    import yaml

    from evdispatch.bus import Bus
    from evdispatch.controller.config import load_config
    from evdispatch.paths import CONFIG_DIR

    pmu_port, z_port = free_port(), free_port()
    prefix = f"pmu{os.getpid()}"
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump({
        "extends": str(CONFIG_DIR / "ell-sim.yaml"),
        "devices": [{"id": "PMU-B03", "driver": "pmu_c37118", "host": "127.0.0.1",
                     "port": pmu_port, "idcode": 3, "bus": "B03", "publish_hz": 10.0,
                     "timeout_s": 0.5}],
        "bus": {"prefix": prefix, "zenoh": {"mode": "peer",
                                            "listen": [f"tcp/127.0.0.1:{z_port}"],
                                            "multicast": False}},
    }))
    site = load_config(path)

    async def main():
        bus = Bus.open({"prefix": prefix, "zenoh": {"listen": [f"tcp/127.0.0.1:{z_port}"]}})
        sim = PmuSimulator(site.device("PMU-B03"), SimClock(), kv=0.4)
        sim.set_state(1.0123, 0.0456, f_hz=49.995)
        await sim.start()
        proc = subprocess.Popen(
            [sys.executable, "-m", "evdispatch", "driver", "PMU-B03", "--config",
             str(path)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        meas = bus.subscribe_queue(keys.meas(prefix, "PMU-B03"), expected=PmuMeasurement)
        try:
            _, m = await asyncio.wait_for(meas.get(), 20)
            while not m.valid:
                _, m = await asyncio.wait_for(meas.get(), 5)
            first = m
            sim.set_state(0.9876, -0.1)  # a device change reaches the bus
            while not (m.valid and abs(m.v_pu - 0.9876) < 1e-6):
                _, m = await asyncio.wait_for(meas.get(), 5)
        finally:
            out = await terminate(proc, 10)
            meas.close()
            bus.close()
            await sim.stop()
        assert proc.returncode == 0, out.decode(errors="replace")
        return first, m

    first, m = arun(main(), timeout=60)
    assert first.device == "PMU-B03" and first.bus == "B03" and first.idcode == 3
    assert first.v_pu == pytest.approx(1.0123, rel=1e-6)       # base from the site config
    assert first.v_angle_rad == pytest.approx(0.0456, abs=1e-6)
    assert first.f_hz == pytest.approx(49.995, abs=1e-5)
    assert m.v_angle_rad == pytest.approx(-0.1, abs=1e-6)


def test_pmu_reconfigured_mid_stream(bus_pair, free_port, arun):
    """The PMU changes its data format: the driver notices the frame size, asks for the new
    CFG-2 and goes on publishing without a reconnect."""
    a, b = bus_pair
    port = free_port()

    async def main():
        sim = PmuSimulator(pmu_cfg(port), SimClock(), kv=0.4)  # float polar
        meas = Collector(a, keys.meas(a.prefix, "PMU-B02"), PmuMeasurement)
        drv = PmuDriver(pmu_cfg(port), b, v_base_v=V_BASE_LV)
        async with sim, driving(drv):
            await meas.wait(lambda xs: any(m.valid for m in xs))
            sim.reconfigure(polar=False, phasor_float=False, freq_float=False)
            sim.set_state(1.031, 0.2)
            await meas.wait(lambda xs: xs[-1].valid and abs(xs[-1].v_pu - 1.031) < 1e-3)
        meas.close()
        return drv

    drv = arun(main())
    p = drv.config.pmus[0]
    assert (p.polar, p.phasor_float, p.freq_float, p.cfgcnt) == (False, False, False, 1)
    assert drv.counters["cfg_frames"] == 2 and drv.counters["cfg_requests"] >= 1
    assert drv.counters["reconnects"] == 0


def test_registry_finds_the_pmu_driver():
    from evdispatch.drivers import driver_class

    assert driver_class("pmu_c37118") is PmuDriver
