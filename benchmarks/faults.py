"""Fault drills of the device layer on loopback, one line per drill with its figure.

Run from the repository root: ``python -m benchmarks.faults``. Every simulator runs in this
process's event loop, as under ``evdispatch sim``; drivers and clients are the production
ones (the BESS driver, a plain pymodbus client, raw TCP for floods, zenoh peers).

Drills:
- ``bess-kill``: a BESS simulator is stopped and rebooted (set-points lost) while its driver
  holds a 10 kW set-point valid 300 s: time to ``valid: false``, time to valid again, and
  whether the set-point is back in the device's registers (read back).
- ``flood-<port>``: 100,000 frames (socketcand) or requests (Modbus) sent as fast as TCP
  takes them to one port; Modbus read latency of another device meanwhile (p50/p99/max).
- ``pmu-tags``: frames of a real-time PMU stream whose time tag repeats or skips a slot.
- ``auth-cmd``: set-points put on ``cmd/`` by peers without valid credentials that the driver
  acted on (must be 0).
- ``charger-failsafe``: the EVCS driver holds a 60 kW limit valid 300 s on a charger over
  socketcand and is then stopped (its heartbeat stops): the charger's limit afterwards and
  after how long (the charger's fail-safe timeout set to 3 s for the drill).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import socket
import statistics
import struct
import tempfile
import threading
import time
import uuid
from pathlib import Path

from pymodbus.client import AsyncModbusTcpClient

from evdispatch.bus import Bus, keys, site_auth
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.drivers import c37118 as c
from evdispatch.drivers import create
from evdispatch.drivers.pmu_c37118 import PmuDevice
from evdispatch.messages import BessMeasurement, BessSetpoint, EvcsSetpoint
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.bess import BessSim
from evdispatch.sim_devices.evcs import EvcsSimulator
from evdispatch.sim_devices.pmu import PmuSimulator
from evdispatch.sim_devices.socketcand import SocketcandServer

N_FLOOD = 100_000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bus(prefix, port, connect, creds=None, user=None, devices=()):
    cfg = {"prefix": prefix, "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "connect": connect}}
    if creds:
        cfg["auth"] = {"enabled": True, "credentials_file": str(creds)}
    return Bus.open(cfg, site_auth(cfg, user, devices) if creds and user else None)


def until_utc(s):
    return dt.datetime.now(dt.UTC) + dt.timedelta(seconds=s)


async def wait_for(cond, timeout_s=20.0):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            return None
        await asyncio.sleep(0.005)
    return time.monotonic() - t0


def bess_sim(site, port):
    dev = site.device("BESS1").model_copy(update={"port": port, "poll_s": 0.2,
                                                  "timeout_s": 0.3})
    return dev, BessSim(site.resource("BESS1"), dev, SimClock(), autostep_s=0.05,
                        heartbeat_timeout_s=None)


async def drill_bess_kill(site):
    prefix = f"f{uuid.uuid4().hex[:6]}"
    pa = free_port()
    a, b = bus(prefix, pa, []), bus(prefix, free_port(), [f"tcp/127.0.0.1:{pa}"])
    dev, sim = bess_sim(site, free_port())
    await sim.start()
    driver = create(dev, a, site_cfg=site)
    task = asyncio.create_task(driver.run())
    got = []
    sub = b.subscribe(keys.meas(prefix, "BESS1"), lambda k, m: got.append(m),
                      expected=BessMeasurement)
    try:
        await wait_for(lambda: driver.last is not None)
        cmd = keys.cmd(prefix, "BESS1")
        await b.await_subscribers(cmd)
        b.publish(cmd, BessSetpoint(device="BESS1", p_kw=10.0, valid_until=until_utc(300)))
        await wait_for(lambda: sim.p_set_kw == 10.0)
        await sim.stop()
        sim.p_set_kw, sim.enabled = 0.0, False  # a reboot: the converter forgets
        n = len(got)
        t_invalid = await wait_for(lambda: any(not m.valid for m in got[n:]))
        await sim.start()
        n = len(got)
        t_valid = await wait_for(lambda: any(m.valid for m in got[n:]))
        await asyncio.sleep(2 * dev.poll_s + 0.5)
        client = AsyncModbusTcpClient("127.0.0.1", port=sim.port, timeout=1, retries=0)
        await client.connect()
        rr = await client.read_holding_registers(100, count=4, device_id=sim.unit)
        client.close()
        back = sim.map.decode_block(100, rr.registers)
        reasserted = back["p_set_kw"] == 10.0 and back["enable"] == 1
        restarts = driver.counters.get("restarts", "n/a")
    finally:
        sub.close()
        driver.stop()
        await asyncio.wait_for(task, 5)
        await sim.stop()
        b.close()
        a.close()
    fmt = lambda t: "never" if t is None else f"{t:.2f} s"  # noqa: E731
    print(f"bess-kill: invalid after {fmt(t_invalid)}, valid after restart {fmt(t_valid)}, "
          f"set-point re-asserted (read back): {'yes' if reasserted else 'no'} "
          f"{back['p_set_kw']:g} kW enable={back['enable']}, restart counter: {restarts}")


def _flood_socketcand(port, n, done):
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.recv(64)
        s.sendall(b"< open vcanflood >")
        s.recv(64)
        s.sendall(b"< rawmode >")
        s.recv(64)
        chunk = b"< send 123 8 01 02 03 04 05 06 07 08 >" * 1000
        for _ in range(n // 1000):
            s.sendall(chunk)
        done.wait(60)  # hold the connection until the server has taken every frame


def _flood_modbus(port, n):
    req = struct.pack(">HHHBBHH", 1, 0, 6, 1, 3, 0, 10)
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.setblocking(False)
        sent = 0
        while sent < n:
            try:
                s.send(req * 100)
                sent += 100
            except BlockingIOError:
                time.sleep(0.001)
            try:
                s.recv(1 << 16)
            except BlockingIOError:
                pass


async def drill_flood(site, kind):
    _, victim = bess_sim(site, free_port())
    _, target = bess_sim(site, free_port())
    can_server = SocketcandServer(port=0)
    await victim.start()
    await target.start()
    await can_server.start()
    client = AsyncModbusTcpClient("127.0.0.1", port=victim.port, timeout=3, retries=0)
    await client.connect()
    done = threading.Event()
    if kind == "socketcand":
        flood = threading.Thread(target=_flood_socketcand,
                                 args=(can_server.port, N_FLOOD, done))
    else:
        flood = threading.Thread(target=_flood_modbus, args=(target.port, N_FLOOD))
    lat = []
    t0 = time.monotonic()
    flood.start()
    try:
        while flood.is_alive() or time.monotonic() - t0 < 1.0:
            if kind == "socketcand" and (can_server.counters["frames_in"] >= N_FLOOD
                                         or time.monotonic() - t0 > 40):
                done.set()
            t = time.perf_counter()
            rr = await client.read_holding_registers(0, count=10, device_id=1)
            lat.append((time.perf_counter() - t) * 1e3 if not rr.isError() else float("inf"))
            await asyncio.sleep(0.01)
    finally:
        done.set()
        await asyncio.to_thread(flood.join)
        taken = can_server.counters["frames_in"] if kind == "socketcand" else N_FLOOD
        client.close()
        await can_server.stop()
        await target.stop()
        await victim.stop()
    lat.sort()
    p99 = lat[min(len(lat) - 1, int(0.99 * len(lat)))]
    print(f"flood-{kind}: {taken} of {N_FLOOD} frames taken in {time.monotonic() - t0:.1f} s; "
          f"Modbus latency "
          f"of another device p50 {statistics.median(lat):.1f} ms, p99 {p99:.1f} ms, "
          f"max {lat[-1]:.1f} ms ({len(lat)} reads)")


async def drill_pmu_tags(n_frames=200):
    dev = PmuDevice(id="PMU-F", driver="pmu_c37118", host="127.0.0.1", port=free_port(),
                    idcode=5, bus="B01")
    sim = PmuSimulator(dev, SimClock(), kv=20.0)
    await sim.start()
    reader, writer = await asyncio.open_connection("127.0.0.1", sim.port)
    writer.write(c.encode_frame(c.CommandFrame(5, c.Command.SEND_CFG2)))
    writer.write(c.encode_frame(c.CommandFrame(5, c.Command.DATA_ON)))
    splitter, codec, tags = c.FrameSplitter(), None, []
    while len(tags) < n_frames:
        for raw in splitter.feed(await reader.read(4096)):
            ftype = c.peek(raw)[0]
            if ftype == c.FrameType.CFG2:
                codec = c.DataCodec(c.decode_frame(raw))
            elif ftype == c.FrameType.DATA and codec is not None:
                d = codec.decode(raw)
                tags.append(d.soc * 1_000_000 + d.fracsec)
    writer.close()
    await sim.stop()
    steps = [b - a for a, b in zip(tags, tags[1:], strict=False)]
    print(f"pmu-tags: {len(tags)} frames, repeated time tag {sum(s == 0 for s in steps)}, "
          f"missing slot {sum(s // 20_000 - 1 for s in steps if s > 20_000)}")


async def drill_auth(site):
    with tempfile.TemporaryDirectory() as tmp:
        creds = Path(tmp) / "creds.txt"
        creds.write_text("controller:c\nmonitor:m\nBESS1:b\n")
        prefix = f"f{uuid.uuid4().hex[:6]}"
        port = free_port()
        drv_bus = bus(prefix, port, [], creds, "BESS1", ["BESS1"])
        anon = bus(prefix, free_port(), [f"tcp/127.0.0.1:{port}"])
        mon = bus(prefix, free_port(), [f"tcp/127.0.0.1:{port}"], creds, "monitor", ["BESS1"])
        dev, sim = bess_sim(site, free_port())
        await sim.start()
        driver = create(dev, drv_bus, site_cfg=site)
        task = asyncio.create_task(driver.run())
        try:
            await wait_for(lambda: driver.last is not None)
            await asyncio.sleep(1.0)
            for peer in (anon, mon):
                for _ in range(10):
                    peer.publish(keys.cmd(prefix, "BESS1"),
                                 BessSetpoint(device="BESS1", p_kw=30.0,
                                              valid_until=until_utc(60)))
            await asyncio.sleep(1.5)
            acted = sim.counters["setpoint_writes"]
        finally:
            driver.stop()
            await asyncio.wait_for(task, 5)
            await sim.stop()
            for b in (anon, mon, drv_bus):
                b.close()
    print(f"auth-cmd: 20 set-points put by a peer without credentials and by a tool; "
          f"acted on: {acted}")


async def drill_charger_failsafe(site, timeout_s=3.0):
    prefix = f"f{uuid.uuid4().hex[:6]}"
    pa = free_port()
    a, b = bus(prefix, pa, []), bus(prefix, free_port(), [f"tcp/127.0.0.1:{pa}"])
    dev = site.device("EVCS1").model_copy(update={
        "interface": "socketcand", "host": "127.0.0.1", "port": free_port(),
        "channel": f"vc{uuid.uuid4().hex[:6]}", "poll_s": 0.2})
    station = site.resource("EVCS1").model_copy(update={"failsafe_timeout_s": timeout_s})
    clock = SimClock()
    sim = EvcsSimulator(station, dev, clock, [], autostep_s=0.1)
    await sim.start()
    driver = create(dev, a, site_cfg=site, now=clock.now)
    task = asyncio.create_task(driver.run())
    plug = sim.plug("CCS2")
    try:
        await wait_for(lambda: driver.last is not None)
        cmd = keys.cmd(prefix, "EVCS1")
        await b.await_subscribers(cmd)
        b.publish(cmd, EvcsSetpoint(device="EVCS1", limits_kw={"CCS2": 60.0},
                                    valid_until=until_utc(300)))
        await wait_for(lambda: plug.limit_kw == 60.0)
        t_stop = time.monotonic()
        driver.stop()  # the controller dies: no more heartbeats
        held = await wait_for(lambda: sim.limit_in_force(plug) != 60.0, 4 * timeout_s)
        after = sim.limit_in_force(plug)
        held_s = time.monotonic() - t_stop
        await asyncio.wait_for(task, 20)
    finally:
        if not task.done():
            driver.stop()
            await asyncio.wait_for(task, 20)
        await sim.stop()
        b.close()
        a.close()
    print(f"charger-failsafe: limit 60 kW while the controller lives; heartbeat stopped: "
          f"{'never changed' if held is None else f'{after:g} kW after {held_s:.1f} s'} "
          f"(fail-safe {station.failsafe_limit_kw:g} kW after {timeout_s:g} s; shipped "
          f"default {site.resource('EVCS1').failsafe_timeout_s:g} s)")


async def main():
    site = load_config(CONFIG_DIR / "ell-sim.yaml")
    await drill_bess_kill(site)
    for kind in ("socketcand", "modbus"):
        await drill_flood(site, kind)
    await drill_pmu_tags()
    await drill_auth(site)
    await drill_charger_failsafe(site)


if __name__ == "__main__":
    asyncio.run(main())
