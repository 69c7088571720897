"""Helpers shared by the bus latency benchmarks (``bus.py``, ``_bus_can.py``, ``_bus_pmu.py``).

A free loopback port, two zenoh peers on loopback TCP, the two measurement loops (set-point
on zenoh -> device, device change -> measurement on zenoh) and the median/p99/max row of a
list of latency samples: one method and one definition of p99 for every row of the table.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import random
import socket
import statistics
import time
import uuid

from evdispatch.bus import Bus, keys
from evdispatch.drivers import create


def free_port() -> int:
    """A TCP port on 127.0.0.1 free at the time of the call."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def latency_stats(samples_s: list[float]) -> dict:
    """``n``, ``median_ms``, ``p99_ms``, ``max_ms`` of latency samples in seconds.

    p99 is the nearest-rank percentile; with no samples the three figures are None.
    """
    ms = sorted(1e3 * x for x in samples_s)
    if not ms:
        return {"n": 0, "median_ms": None, "p99_ms": None, "max_ms": None}
    p99 = ms[min(len(ms) - 1, max(0, round(0.99 * len(ms)) - 1))]
    return {
        "n": len(ms),
        "median_ms": round(statistics.median(ms), 3),
        "p99_ms": round(p99, 3),
        "max_ms": round(ms[-1], 3),
    }


def zenoh_peers(prefix: str) -> tuple[Bus, Bus]:
    """Two buses on loopback TCP, the second connecting to the first."""
    pa, pb = free_port(), free_port()
    a = Bus.open({"prefix": prefix, "zenoh": {"listen": [f"tcp/127.0.0.1:{pa}"]}})
    b = Bus.open(
        {
            "prefix": prefix,
            "zenoh": {"listen": [f"tcp/127.0.0.1:{pb}"], "connect": [f"tcp/127.0.0.1:{pa}"]},
        }
    )
    return a, b


class SetpointArrivals:
    """Set-point -> device latency: the simulated device reports each value it receives.

    Hook :meth:`seen` into the simulator's set-point callback (it runs in the event loop),
    then :meth:`samples` publishes set-points one at a time and times their arrival.
    """

    def __init__(self):
        self._want = None
        self._arrived: asyncio.Future | None = None

    def seen(self, value) -> None:
        """The device received ``value`` (called from the simulator's callback)."""
        if self._arrived is not None and not self._arrived.done() and value == self._want:
            self._arrived.set_result(time.monotonic())

    async def samples(self, n: int, value_of, publish) -> list[float]:
        """Latencies [s] of ``n`` set-points: ``publish(value_of(i))`` until the device sees it."""
        loop = asyncio.get_running_loop()
        out = []
        for i in range(n):
            self._want = value_of(i)
            self._arrived = loop.create_future()
            t0 = time.monotonic()
            publish(self._want)
            out.append(await asyncio.wait_for(self._arrived, 5) - t0)
        self._arrived = None
        return out


async def change_samples(meas, n: int, poll_s: float, value_of, change, shows) -> list[float]:
    """Latencies [s] from a device change to the first measurement on zenoh showing it.

    Each of the ``n`` changes, ``change(value_of(i))``, lands at a random phase (seeded) of
    the driver's poll period ``poll_s``; ``meas`` is the bench peer's measurement queue and
    ``shows(m, value)`` tells whether measurement ``m`` carries the changed value.
    """
    rng = random.Random(1)
    out = []
    for i in range(n):
        value = value_of(i)
        await asyncio.sleep(rng.uniform(0.0, poll_s))
        change(value)
        t0 = time.monotonic()
        while True:
            _, m = await asyncio.wait_for(meas.get(), 5)
            if shows(m, value):
                break
        out.append(time.monotonic() - t0)
    return out


@dataclasses.dataclass
class DriverRig:
    """A running production driver and the benchmark's peer (see :func:`driver_on_bus`)."""

    bench: Bus
    driver: object
    meas: object  # the bench peer's queue of the device's measurements
    cmd_key: str


@contextlib.asynccontextmanager
async def driver_on_bus(site, dev, meas_type, stop_timeout_s: float = 5.0):
    """The production driver of ``dev`` on one zenoh peer, the benchmark on another.

    Yields a :class:`DriverRig` once the driver has read the (already running) device and its
    set-point subscription reaches the bench peer; stops the driver and closes both peers
    on leaving.
    """
    prefix = f"bench{uuid.uuid4().hex[:6]}"
    bench, drv_bus = zenoh_peers(prefix)
    driver = create(dev, drv_bus, site_cfg=site)
    task = asyncio.create_task(driver.run())
    meas = bench.subscribe_queue(keys.meas(prefix, dev.id), expected=meas_type)
    rig = DriverRig(bench, driver, meas, keys.cmd(prefix, dev.id))
    try:
        deadline = time.monotonic() + 15
        while driver.last is None:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{dev.id}: the driver did not connect: {driver.detail}")
            await asyncio.sleep(0.01)
        if not await bench.await_subscribers(rig.cmd_key, 10):
            raise RuntimeError("the driver's cmd subscription did not reach the bench peer")
        yield rig
    finally:
        driver.stop()
        await asyncio.wait_for(task, stop_timeout_s)
        meas.close()
        drv_bus.close()
        bench.close()
