"""``bus.auth`` of a site file is used by the daemon (``evdispatch run``) and by
``evdispatch driver``: a peer without the right credentials cannot make a driver act.

Real zenoh peers on loopback, a real BESS simulator (Modbus TCP), the production daemon and
driver; the site file names a credentials file beside it. Intruders (no credentials, a wrong
password, a valid tool that may not command) put set-points on the driver's ``cmd`` key: none
reaches the converter. A tool the site names as commander (or the controller) then does.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import subprocess
import sys
import time
import uuid

import pytest
import yaml
import zenoh

from evdispatch import drivers
from evdispatch.bus import Bus, BusError, component_auth, keys, router_config, site_auth
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.drivers import create
from evdispatch.messages import BessMeasurement, BessSetpoint
from evdispatch.sim_devices.bess import BessSim
from tests.support.devices import terminate
from tests.support.sites import site_dict

USERS = {"controller": "c-pw", "planner": "p-pw", "monitor": "m-pw", "BESS1": "b1-pw"}


def write_site(tmp_path, bess_port: int, bus_port: int):
    """A one-BESS site with ``bus.auth`` on and its credentials file beside it."""
    d = site_dict(bess_port=bess_port, bus_port=bus_port, period_s=3600.0)
    d["devices"] = [d["devices"][0]]  # BESS1 only
    d["bus"]["prefix"] = f"t{uuid.uuid4().hex[:8]}"
    d["bus"]["auth"] = {"enabled": True, "credentials_file": "creds.txt",
                        "commanders": ["planner"]}
    (tmp_path / "creds.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(d))
    return load_config(path)


def peer(cfg, port: int, endpoint: str, user: str | None, password: str | None = None) -> Bus:
    """A zenoh peer dialling ``endpoint``; ``user`` None: no credentials at all."""
    bus = {"prefix": cfg.bus.prefix, "zenoh": {"mode": "peer",
                                               "listen": [f"tcp/127.0.0.1:{port}"],
                                               "connect": [endpoint]}}
    auth = None
    if user is not None:
        auth = site_auth(cfg.bus, user, [d.id for d in cfg.devices],
                         base_dir=str(cfg.resolve(".")))
        if password is not None:
            auth["password"] = password
    return Bus.open(bus, auth)


async def until(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        await asyncio.sleep(0.05)
    return True


async def intrude_then_command(cfg, sim: BessSim, endpoint: str, free_port, commander: str,
                               acted, result: dict) -> None:
    """Intruders put set-points of 40 kW; then ``commander`` puts 25 kW. Returns the
    converter's set-point writes after the intruders (``result["writes"]``) and its
    set-point at the end (``result["p_end"]``)."""
    cmd = keys.cmd(cfg.bus.prefix, "BESS1")
    until_t = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=60)
    intruders = [peer(cfg, free_port(), endpoint, None),
                 peer(cfg, free_port(), endpoint, "controller", "guess"),
                 peer(cfg, free_port(), endpoint, "monitor")]
    boss = peer(cfg, free_port(), endpoint, commander)
    try:
        # give every intruder the time to link (with auth only the valid tool does)
        await intruders[2].await_subscribers(cmd, 15)
        await intruders[0].await_subscribers(cmd, 3)
        for i, bus in enumerate(intruders):
            for _ in range(5):
                bus.publish(cmd, BessSetpoint(device="BESS1", p_kw=40.0 + i,
                                              valid_until=until_t))
        # a test of absence: the intruders' set-points must not act within a window far
        # longer than a delivery over loopback takes (milliseconds), then the valid tool's
        # does, which shows that the link itself works
        await asyncio.sleep(1.5)
        result["writes"] = acted()
        assert await boss.await_subscribers(cmd, 15), "the commander never saw the driver"
        boss.publish(cmd, BessSetpoint(device="BESS1", p_kw=25.0, valid_until=until_t))
        await until(lambda: sim.p_set_kw == 25.0, 10)
        result["p_end"] = sim.p_set_kw
    finally:
        for bus in (*intruders, boss):
            bus.close()


def test_daemon_with_auth_acts_only_on_authorized_commands(tmp_path, free_port, arun):
    from evdispatch.controller.daemon import Daemon

    bus_port = free_port()
    cfg = write_site(tmp_path, free_port(), bus_port)
    sim = BessSim(cfg.resource("BESS1"), cfg.device("BESS1"), SimClock(), autostep_s=0.05,
                  heartbeat_timeout_s=None)
    # a clock 5 s past the hour: the daemon's first cycle (hourly here) is far away, so every
    # set-point the converter sees comes from the bus
    start = dt.datetime.now(dt.UTC).replace(minute=0, second=5, microsecond=0)
    daemon = Daemon(cfg, SimClock(speed=1.0, start=start), tmp_path / "store.db",
                    compute_plans=False, driver_factory=drivers.create)

    async def main():
        await sim.start()
        task = asyncio.create_task(daemon._main())
        try:
            assert await until(lambda: daemon.drivers and daemon.drivers[0].last is not None,
                               20), "the in-process driver never read the converter"
            drv = daemon.drivers[0]
            await intrude_then_command(
                cfg, sim, f"tcp/127.0.0.1:{bus_port}", free_port, "planner",
                lambda: drv.counters["setpoints_received"] + sim.counters["setpoint_writes"],
                result)
        finally:
            daemon.stop_event.set()
            await asyncio.wait_for(task, 15)
            await sim.stop()

    result: dict = {}
    try:
        arun(main(), timeout=90)
    finally:  # checked first: without auth the commander cannot link at all
        assert result.get("writes", 0) == 0, "an intruder's set-point reached the driver"
    assert result["p_end"] == 25.0  # the commander named in the site is obeyed


@pytest.mark.slow
def test_driver_process_with_auth_acts_only_on_the_controller(tmp_path, free_port, arun):
    cfg = write_site(tmp_path, free_port(), free_port())
    sim = BessSim(cfg.resource("BESS1"), cfg.device("BESS1"), SimClock(), autostep_s=0.05,
                  heartbeat_timeout_s=None)
    drv_port = free_port()
    endpoint = f"tcp/127.0.0.1:{drv_port}"

    async def main():
        await sim.start()
        proc = subprocess.Popen(
            [sys.executable, "-m", "evdispatch", "driver", "BESS1", "--config",
             str(cfg.path), "--listen", endpoint, "--connect", f"tcp/127.0.0.1:{free_port()}"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert await until(lambda: sim.counters["heartbeats"] > 0 or proc.poll() is not None,
                               30) and proc.poll() is None, "the driver never polled"
            await intrude_then_command(cfg, sim, endpoint, free_port, "controller",
                                       lambda: sim.counters["setpoint_writes"], result)
        finally:
            out = await terminate(proc, 15)
            await sim.stop()
            assert proc.returncode == 0, out

    result: dict = {}
    try:
        arun(main(), timeout=120)
    finally:  # checked first: without auth the commander cannot link at all
        assert result.get("writes", 0) == 0, "an intruder's set-point reached the converter"
    assert result["p_end"] == 25.0


def test_drivers_on_other_hosts_through_an_authenticating_router(tmp_path, free_port, arun):
    """The lab layout on loopback: a zenoh router configured from the site file
    (:func:`router_config`) between a driver and the controller, all components in client
    mode. The router refuses clients without valid credentials and drops the ``cmd`` put of a
    logged-in tool that may not command; it still lets that tool read measurements."""
    cfg = write_site(tmp_path, free_port(), free_port())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(router_config(cfg, [endpoint]))))
    client = {"prefix": cfg.bus.prefix, "zenoh": {"mode": "client", "connect": [endpoint]}}

    def login(user, password=None):
        auth = component_auth(cfg, user)
        if password is not None:
            auth["password"] = password
        return Bus.open(client, auth)

    sim = BessSim(cfg.resource("BESS1"), cfg.device("BESS1"), SimClock(), autostep_s=0.05,
                  heartbeat_timeout_s=None)
    refused = []
    for user, password in ((None, None), ("controller", "guess")):
        try:
            (Bus.open(client) if user is None else login(user, password)).close()
        except BusError:
            refused.append(user)
    drv_bus, ctl, mon = login("BESS1"), login("controller"), login("monitor")

    async def main():
        await sim.start()
        driver = create(cfg.device("BESS1"), drv_bus, site_cfg=cfg)
        task = asyncio.create_task(driver.run())
        seen = mon.subscribe_queue(keys.meas(cfg.bus.prefix, "BESS1"), expected=BessMeasurement)
        try:
            cmd = keys.cmd(cfg.bus.prefix, "BESS1")
            assert await ctl.await_subscribers(cmd, 15)
            await mon.await_subscribers(cmd, 5)
            until_t = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=60)
            for _ in range(5):
                mon.publish(cmd, BessSetpoint(device="BESS1", p_kw=40.0, valid_until=until_t))
            # a test of absence: the monitor's set-points must not be written within a window
            # far longer than a delivery over loopback takes; the controller's then is
            await asyncio.sleep(1.5)
            writes = sim.counters["setpoint_writes"]
            ctl.publish(cmd, BessSetpoint(device="BESS1", p_kw=25.0, valid_until=until_t))
            await until(lambda: sim.p_set_kw == 25.0, 10)
            meas = await asyncio.wait_for(seen.get(), 10)
            return writes, sim.p_set_kw, meas
        finally:
            seen.close()
            driver.stop()
            await asyncio.wait_for(task, 10)
            await sim.stop()

    try:
        writes, p_end, meas = arun(main(), timeout=90)
    finally:
        for bus in (drv_bus, ctl, mon):
            bus.close()
        router.close()
    assert refused == [None, "controller"]  # no credentials, wrong password: no session
    assert writes == 0, "the router delivered a tool's cmd put"
    assert p_end == 25.0 and meas[1].valid  # the controller commands; the tool reads
