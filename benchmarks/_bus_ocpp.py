"""OCPP 1.6J (EVCS) latency benchmark, called by ``benchmarks/bus.py``; also runnable alone.

The production driver (:class:`evdispatch.drivers.evcs_ocpp16.driver.EvcsOcpp16Driver`, the
central system) and the simulated charge point
(:class:`evdispatch.sim_devices.ocpp_cp.OcppStationSim`) over a WebSocket on 127.0.0.1
(security profile 1, basic auth), the driver on one zenoh peer and the benchmark on another,
all in one process:

* set-point on the bus -> profile accepted by the charger: an ``EvcsSetpoint`` published on
  ``cmd/EVCS2`` until the charge point accepts the SetChargingProfile (TxProfile) carrying
  it -- one OCPP-J CALL and its schema validation on both ends.

Median and p99 over N round trips (1000; 100 with ``quick``). Target: p99 < 100 ms.

    python -m benchmarks._bus_ocpp [--n 1000] [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt

from benchmarks._latency import SetpointArrivals, driver_on_bus, free_port, latency_stats
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.messages import EvcsMeasurement, EvcsSetpoint
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.ocpp_cp import OcppStationSim

TARGET_SETPOINT_P99_MS = 100.0


async def ocpp_latency(n: int, poll_s: float = 0.05) -> list[dict]:
    site = load_config(CONFIG_DIR / "ell-sim-ocpp.yaml")
    dev = site.device("EVCS2").model_copy(update={"port": free_port(), "poll_s": poll_s,
                                                  "timeout_s": 1.0})
    clock = SimClock()
    now = clock.now()
    ev = {"arrival": now - dt.timedelta(seconds=1), "departure": now + dt.timedelta(hours=8),
          "e_kwh": 60.0, "soc_arrival": 0.3, "soc_target": 0.9, "p_max_kw": 22.0,
          "plug_id": "T2-2"}
    sim = OcppStationSim(site.resource("EVCS2"), dev, clock, [ev], preparing_s=0.0,
                         rate_units="Power")
    async with sim:
        sim.step(0.0)  # the EV plugs in; its transaction starts once the charger is online
        async with driver_on_bus(site, dev, EvcsMeasurement, stop_timeout_s=10) as rig:
            conn = sim.charge_points["EVCS2-CP1"].conns[2]
            while conn.transaction_id is None:
                await asyncio.sleep(0.01)
            arrivals = SetpointArrivals()

            def on_profile(cp_id, connector_id, profile):
                if connector_id == 2 and profile["chargingProfilePurpose"] == "TxProfile":
                    limit = profile["chargingSchedule"]["chargingSchedulePeriod"][0]["limit"]
                    arrivals.seen(round(float(limit) / 1000.0, 1))

            sim.on_profile.append(on_profile)
            valid_until = dt.datetime.now(dt.UTC) + dt.timedelta(hours=1)
            samples = await arrivals.samples(
                n,
                lambda i: round(6.0 + (i % 150) * 0.1, 1),
                lambda want: rig.bench.publish(
                    rig.cmd_key,
                    EvcsSetpoint(device="EVCS2", limits_kw={"T2-2": want},
                                 valid_until=valid_until)),
            )
            sim.on_profile.remove(on_profile)
    return [{"protocol": "OCPP 1.6J ws", "path": "set-point zenoh -> profile accepted",
             **latency_stats(samples), "target_p99_ms": TARGET_SETPOINT_P99_MS}]


def run(quick: bool = False, n: int | None = None) -> list[dict]:
    """The OCPP latency row (see the module doc)."""
    return asyncio.run(ocpp_latency(n or (100 if quick else 1000)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=None, help="round trips")
    ap.add_argument("--quick", action="store_true", help="100 round trips")
    args = ap.parse_args(argv)
    rows = run(args.quick, args.n)
    for r in rows:
        print(f"{r['protocol']:15s} {r['path']:36s} n={r['n']:5d} median {r['median_ms']:7.2f}"
              f" ms  p99 {r['p99_ms']:7.2f} ms  max {r['max_ms']:7.2f} ms")
    bad = [r for r in rows if not r["p99_ms"] < r["target_p99_ms"]]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
