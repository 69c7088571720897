"""The set-point in force survives a device restart: re-asserted and counted (issue 13, 1).

Real simulators on loopback: the BESS Modbus TCP server is stopped and rebooted on the same
port (its registers back at disabled / 0 kW), the charger forgets its limits; the drivers
must write the set-point in force again, verified by read-back, and count the restart in
their Health counters.
"""

from __future__ import annotations

import asyncio

from pymodbus.client import AsyncModbusTcpClient

from tests.devices.test_bess_modbus import Rig as BessRig
from tests.devices.test_bess_modbus import (
    site,  # noqa: F401 - fixture
    until,
)
from tests.devices.test_evcs_driver import Rig as EvcsRig
from tests.devices.test_evcs_driver import device, plug


async def read_commands(sim):
    """The command registers of the simulator read over a plain pymodbus client."""
    start, words = sim.map.encode_block({"p_set_kw": 0.0, "q_set_kvar": 0.0, "enable": 0})
    client = AsyncModbusTcpClient("127.0.0.1", port=sim.port, timeout=1, retries=0)
    await client.connect()
    try:
        rr = await client.read_holding_registers(start, count=len(words), device_id=sim.unit)
    finally:
        client.close()
    return sim.map.decode_block(start, rr.registers)


def test_bess_reboot_setpoint_reasserted_and_counted(arun, site, bus_pair, free_port):  # noqa: F811
    async def main():
        rig = BessRig(site, bus_pair, free_port())
        try:
            await rig.start()
            rig.send(10.0, valid_s=300.0)
            # in force at the driver too: a reboot before its write returns fails that write,
            # which is then pending, not a set-point the device lost
            await until(lambda: rig.sim.p_set_kw == 10.0 and rig.driver.active is not None,
                        what="set-point written")
            await rig.sim.restart(down_s=0.3, reboot=True)
            assert rig.sim.p_set_kw == 0.0 and not rig.sim.enabled
            await until(lambda: rig.sim.p_set_kw == 10.0 and rig.sim.enabled, 5.0,
                        "set-point re-asserted after the reboot")
            back = await read_commands(rig.sim)
            assert back["p_set_kw"] == 10.0 and back["enable"] == 1
            c = rig.driver.counters
            assert c["restarts"] == 1 and c["setpoints_reasserted"] >= 1
            assert c["reconnects"] == 1 and c["write_errors"] == 0
            # The converter drops the set-point without the link dropping (a watchdog
            # trip, a local reset): the next read shows it, the driver writes it again.
            rig.sim.p_set_kw, rig.sim.enabled = 0.0, False
            await until(lambda: rig.sim.p_set_kw == 10.0 and rig.sim.enabled, 5.0,
                        "set-point re-asserted after a silent reset")
            await until(lambda: c["restarts"] == 2, what="second restart counted")
            _, h = await asyncio.wait_for(rig.health.get(), 2)
            while h.counters.get("restarts") != 2:
                _, h = await asyncio.wait_for(rig.health.get(), 2)
            assert c["reconnects"] == 1
        finally:
            await rig.close()

    arun(main(), timeout=60)


def test_evcs_restart_limit_reasserted_and_counted(bus_pair, free_port, arun):
    async def main():
        dev = device("socketcand", port=free_port())
        async with EvcsRig(bus_pair, dev) as rig:
            await until(lambda: rig.driver.last is not None, 10.0, "first valid read")
            await rig.b.await_subscribers(rig.driver.cmd_key)
            rig.command({"CCS2": 60.0}, valid_s=300.0)
            # confirmed at the driver too: a reboot before the station's confirmation arrives
            # fails that write, which is then pending, not a limit the station lost
            await until(lambda: rig.sim.plug("CCS2").limit_kw == 60.0
                        and rig.driver.active is not None, 5.0, "limit")
            await rig.sim.stop()
            for p in rig.sim.plugs:  # a reboot: the charger forgets its profiles
                p.limit_kw = p.limit_until = None
            await asyncio.sleep(0.2)
            await rig.sim.start()
            await until(lambda: rig.sim.plug("CCS2").limit_kw == 60.0, 15.0,
                        "limit re-asserted after the restart")
            c = rig.driver.counters
            assert c["reconnects"] >= 1 and c["setpoints_reasserted"] >= 1
            # A silent reset of the profile (link up): seen in PlugStatus, written again.
            rig.sim.plug("CCS2").limit_kw = None
            await until(lambda: c["restarts"] >= 1, 5.0, "restart counted")
            await until(lambda: rig.sim.plug("CCS2").limit_kw == 60.0, 5.0, "re-asserted")
            m = await rig.measurement(lambda m: plug(m, "CCS2").limit_kw == 60.0)
            assert m.valid

    arun(main(), timeout=40)
