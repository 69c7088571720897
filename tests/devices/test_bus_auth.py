"""The authenticated bus: zenoh user/password login and the access-control list of the site.

A real BESS driver on a real simulator, on a bus with ``bus.auth`` on. Peers without
credentials, with a wrong password, or logged in as a tool or another driver publish
set-points on the driver's cmd key and forge its measurements: the driver never acts and the
controller never sees the forgery. Then the controller's set-point is applied.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import time
import uuid

import pytest

from evdispatch.bus import Bus, BusError, access_control, keys, site_auth
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.drivers import create
from evdispatch.messages import BessMeasurement, BessSetpoint
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.bess import BessSim

USERS = {"controller": "c-pw", "monitor": "m-pw", "BESS1": "b1-pw", "BESS2": "b2-pw"}


def bus_cfg(prefix, port, connect, credentials=None):
    cfg = {"prefix": prefix,
           "zenoh": {"mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"], "connect": connect}}
    if credentials:
        cfg["auth"] = {"enabled": True, "credentials_file": str(credentials)}
    return cfg


def test_acl_made_from_the_site():
    acl = access_control("ell", [*USERS, "planner"], commanders=["planner"],
                         drivers=["BESS1", "BESS2"])
    rules = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    assert {s["usernames"][0] for s in acl["subjects"]} == {"monitor", "planner", "BESS1",
                                                            "BESS2"}  # not the controller
    assert "ell/cmd/**" in rules["only-own-keys-monitor"] + rules["only-own-keys-BESS1"]
    assert "ell/cmd/**" not in rules["only-own-keys-planner"]
    assert "ell/meas/**" in rules["only-own-keys-monitor"]
    drv = rules["only-own-keys-BESS1"]
    assert "ell/meas/BESS2" in drv and "ell/alive/controller" in drv and "ell/plan/**" in drv
    assert not any(k.endswith("/BESS1") for k in drv)


def test_auth_is_off_by_default_and_needs_a_user_entry(tmp_path):
    assert site_auth(load_config(CONFIG_DIR / "ell-sim.yaml").bus, "controller") is None
    creds = tmp_path / "creds.txt"
    creds.write_text("controller:x\n")
    with pytest.raises(BusError, match="'BESS1' has no entry"):
        site_auth(bus_cfg("p", 1, [], creds), "BESS1")


def test_unauthenticated_cmd_put_is_never_acted_on(tmp_path, free_port, arun):
    site = load_config(CONFIG_DIR / "ell-sim.yaml")
    creds = tmp_path / "creds.txt"
    creds.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    prefix = f"t{uuid.uuid4().hex[:8]}"
    drv_port = free_port()
    hub = [f"tcp/127.0.0.1:{drv_port}"]
    devices = ["BESS1", "BESS2"]

    def open_as(user, password=None, with_creds=True):
        cfg = bus_cfg(prefix, free_port(), hub, creds if with_creds else None)
        auth = site_auth(cfg, user, devices) if with_creds else None
        if auth is not None and password is not None:
            auth["password"] = password
        return Bus.open(cfg, auth)

    dev = site.device("BESS1").model_copy(update={"port": free_port(), "poll_s": 0.1,
                                                  "timeout_s": 0.5})
    sim = BessSim(site.resource("BESS1"), dev, SimClock(), autostep_s=0.05,
                  heartbeat_timeout_s=None)
    cfg = bus_cfg(prefix, drv_port, [], creds)
    drv_bus = Bus.open(cfg, site_auth(cfg, "BESS1", devices))
    peers = []
    try:
        peers = [open_as("anonymous", with_creds=False), open_as("controller", "guess"),
                 open_as("monitor"), open_as("BESS2")]
        ctl = open_as("controller")
        peers.append(ctl)

        async def body():
            await sim.start()
            driver = create(dev, drv_bus, site_cfg=site)
            task = asyncio.create_task(driver.run())
            meas = ctl.subscribe_queue(keys.meas(prefix, "BESS1"), expected=BessMeasurement)
            try:
                deadline = time.monotonic() + 10
                while driver.last is None and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
                cmd = keys.cmd(prefix, "BESS1")
                assert await ctl.await_subscribers(cmd)
                until = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=30)
                for i, intruder in enumerate(peers[:-1]):
                    for _ in range(3):
                        intruder.publish(cmd, BessSetpoint(device="BESS1", p_kw=40.0 + i,
                                                           valid_until=until))
                        intruder.publish(keys.meas(prefix, "BESS1"), BessMeasurement(
                            device="BESS1", valid=True, p_kw=990.0 + i))
                # a test of absence: nothing from the intruders within a window far longer
                # than a delivery over loopback; the controller's set-point then arrives
                await asyncio.sleep(1.0)
                assert driver.counters["setpoints_received"] == 0
                assert sim.counters["setpoint_writes"] == 0
                ctl.publish(cmd, BessSetpoint(device="BESS1", p_kw=25.0, valid_until=until))
                deadline = time.monotonic() + 5
                while sim.p_set_kw != 25.0 and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
                assert sim.p_set_kw == 25.0
                assert driver.counters["setpoints_received"] == 1
                seen = []
                while not meas.queue.empty():
                    seen.append(meas.queue.get_nowait()[1])
                forged = sorted({m.p_kw for m in seen if m.p_kw is not None and m.p_kw >= 990})
                assert seen and not forged, forged
            finally:
                meas.close()
                driver.stop()
                await asyncio.wait_for(task, 5)
                await sim.stop()

        arun(body(), timeout=60)
    finally:
        for p in peers:
            p.close()
        drv_bus.close()
