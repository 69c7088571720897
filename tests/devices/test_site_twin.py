"""The site twin (:class:`evdispatch.sim_devices.site.SiteTwin`) in lock-step on a manual clock."""

from __future__ import annotations

import asyncio
import datetime as dt

import pytest

from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.site import SiteTwin

START = dt.datetime(2016, 6, 16, 10, 0, tzinfo=dt.UTC)


def test_site_twin_lock_step_serves_and_integrates(free_port, arun):
    """advance() moves the clock and steps the plant and the devices over the same time;
    start() serves every device on its port, stop() releases them all."""
    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    can_port = free_port()  # the two stations share one socketcand server
    devices = [d.model_copy(update={"port": can_port if d.driver == "evcs_can" else free_port()})
               for d in cfg.devices]
    site = cfg.model_copy(update={"devices": devices})
    twin = SiteTwin(site, SimClock(speed=None, start=START))
    assert sorted(twin.bess) == ["BESS1", "BESS2"] and len(twin.servers) == 1

    async def main():
        async with twin:
            for dev in devices:  # every protocol server is up
                _, w = await asyncio.open_connection("127.0.0.1", dev.port)
                w.close()
                await w.wait_closed()
            bess = twin.bess["BESS1"]
            bess.heartbeat_timeout_s = None  # no driver here
            bess.enabled, bess.p_set_kw = True, 60.0
            soc0 = bess.soc
            for _ in range(10):
                twin.advance(36.0)
            return bess, soc0

    bess, soc0 = arun(main())
    assert twin.clock.now() == START + dt.timedelta(seconds=360)
    assert twin.plant.state.t == twin.clock.now()
    # 60 kW for 0.1 h through the converter's efficiency
    assert (bess.soc - soc0) * bess.e_kwh == pytest.approx(60.0 * 0.1 * bess.efficiency)
    assert twin.plant.counters["steps"] == 11  # the start, then one per advance
    with pytest.raises(RuntimeError, match="manual"):
        SiteTwin(site, SimClock(speed=1.0, start=START)).advance(1.0)
