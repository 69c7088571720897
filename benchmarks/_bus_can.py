"""CAN (EVCS) latency benchmark, called by ``benchmarks/bus.py``; also runnable alone.

The production driver (:class:`evdispatch.drivers.evcs_can.EvcsCanDriver`) against the simulated charger
(:class:`evdispatch.sim_devices.evcs.EvcsSimulator`) on two CAN transports -- a python-can ``virtual``
channel in-process, and the socketcand server over TCP on 127.0.0.1 (the path between
processes) -- with the driver on one zenoh peer and the benchmark on another (TCP loopback
between them), all in one process:

* set-point -> device: an ``EvcsSetpoint`` published on ``cmd/EVCS1`` until the charger
  accepts the ``ChargingLimit`` frame carrying it (the driver writes on arrival);
* device change -> zenoh: the charger's metered power changes (and it transmits at once)
  until the benchmark peer receives an ``EvcsMeasurement`` showing it; bounded below by the
  driver's poll period, the change lands at a random phase of the poll cycle.

Median and p99 over N round trips (1000; 100 with ``quick``). Target: set-point p99 < 50 ms.

    python -m benchmarks._bus_can [--n 1000] [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import uuid

from benchmarks._latency import (
    SetpointArrivals,
    change_samples,
    driver_on_bus,
    free_port,
    latency_stats,
)
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.messages import EvcsMeasurement, EvcsSetpoint
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.evcs import EvcsSimulator

TARGET_SETPOINT_P99_MS = 50.0


async def can_latency(interface: str, n: int, poll_s: float = 0.01) -> list[dict]:
    """The two latency rows of one CAN transport (``virtual`` or ``socketcand``)."""
    site = load_config(CONFIG_DIR / "ell-sim.yaml")
    update = {
        "interface": interface,
        "channel": f"vbench{uuid.uuid4().hex[:6]}",
        "poll_s": poll_s,
        "timeout_s": 0.5,
    }
    if interface == "socketcand":
        update.update(host="127.0.0.1", port=free_port())
    dev = site.device("EVCS1").model_copy(update=update)
    clock = SimClock()
    now = clock.now()
    ev = {
        "arrival": now - dt.timedelta(seconds=1),
        "departure": now + dt.timedelta(hours=8),
        "e_kwh": 80.0,
        "soc_arrival": 0.2,
        "soc_target": 0.9,
        "p_max_kw": 150.0,
        "plug_id": "CCS2",
    }
    sim = EvcsSimulator(site.resource("EVCS1"), dev, clock, [ev], preparing_s=0.0)
    label = f"CAN {interface}"
    rows = []
    async with sim:
        sim.step(0.0)  # the EV plugs in; no physics runs afterwards: the benchmark sets p_kw
        async with driver_on_bus(site, dev, EvcsMeasurement, stop_timeout_s=10) as rig:
            # set-point on zenoh -> ChargingLimit accepted by the charger
            arrivals = SetpointArrivals()

            def on_limit(plug_id, limit_kw):
                if plug_id == "CCS2":
                    arrivals.seen(limit_kw)

            sim.on_limit.append(on_limit)
            valid_until = dt.datetime.now(dt.UTC) + dt.timedelta(hours=1)
            samples = await arrivals.samples(
                n,
                lambda i: round(10.0 + (i % 1000) * 0.1, 1),
                lambda want: rig.bench.publish(
                    rig.cmd_key,
                    EvcsSetpoint(device="EVCS1", limits_kw={"CCS2": want}, valid_until=valid_until),
                ),
            )
            sim.on_limit.remove(on_limit)
            rows.append(
                {
                    "protocol": label,
                    "path": "set-point zenoh -> device",
                    **latency_stats(samples),
                    "target_p99_ms": TARGET_SETPOINT_P99_MS,
                }
            )

            # device change -> measurement on zenoh
            p2 = sim.plug("CCS2")

            def change(value):
                p2.p_kw = value  # the metered power changes ...
                sim.kick()  # ... and the charger transmits at once

            samples = await change_samples(
                rig.meas,
                n,
                poll_s,
                lambda i: round(1.0 + (i % 1000) * 0.13, 2),
                change,
                lambda m, value: m.valid and abs((m.plugs[1].p_kw or -1.0) - value) < 1e-6,
            )
            rows.append(
                {
                    "protocol": label,
                    "path": f"device -> zenoh (poll {poll_s:g} s)",
                    **latency_stats(samples),
                }
            )
    return rows


def run(quick: bool = False, n: int | None = None) -> list[dict]:
    """Latency rows for CAN over ``virtual`` and ``socketcand`` (see the module doc)."""
    n = n or (100 if quick else 1000)
    rows = []
    for interface in ("virtual", "socketcand"):
        rows.extend(asyncio.run(can_latency(interface, n)))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=None, help="round trips per path")
    ap.add_argument("--quick", action="store_true", help="100 round trips")
    args = ap.parse_args(argv)
    rows = run(args.quick, args.n)
    for r in rows:
        print(
            f"{r['protocol']:15s} {r['path']:28s} n={r['n']:5d} median {r['median_ms']:7.2f} ms"
            f"  p99 {r['p99_ms']:7.2f} ms  max {r['max_ms']:7.2f} ms"
        )
    bad = [r for r in rows if "target_p99_ms" in r and not r["p99_ms"] < r["target_p99_ms"]]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
