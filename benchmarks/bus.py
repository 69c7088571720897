"""Bus latency benchmark: device change -> measurement on zenoh, set-point on zenoh -> device.

Per protocol, on loopback, median and p99 over N round trips (default 1000):

- Modbus (BESS): driver and simulator over a real Modbus TCP socket, the driver on one zenoh
  peer, the benchmark on another (TCP loopback between them), all in one process.
  * set-point -> device: ``BessSetpoint`` published on ``cmd/BESS1`` until its write request
    reaches the simulated converter (the driver writes on arrival, not at the next poll).
  * device change -> zenoh: the simulated converter's power changes until the benchmark peer
    receives a ``BessMeasurement`` showing it (bounded below by the poll period).
- CAN (EVCS), PMU (C37.118) and OCPP 1.6J (EVCS, ``_bus_ocpp.py``: set-point -> profile
  accepted by the charger, target p99 < 100 ms): ``benchmarks/_bus_can.py:run()`` and
  ``benchmarks/_bus_pmu.py:run()`` when present (written with those drivers); each returns
  rows (dicts); rows with ``median_ms``/``p99_ms`` join the latency table.

Target: set-point -> device p99 < 50 ms.

Run: ``python -m benchmarks.bus [--n 1000] [--quick]``.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import importlib.util
import sys
from pathlib import Path

from benchmarks._latency import (
    SetpointArrivals,
    change_samples,
    driver_on_bus,
    free_port,
    latency_stats,
)
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.messages import BessMeasurement, BessSetpoint
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.bess import BessSim

TARGET_SETPOINT_P99_MS = 50.0


async def modbus(n: int, poll_s: float = 0.01) -> list[dict]:
    """The two Modbus latency rows."""
    site = load_config(CONFIG_DIR / "ell-sim.yaml")
    dev = site.device("BESS1").model_copy(
        update={"port": free_port(), "poll_s": poll_s, "timeout_s": 0.5}
    )
    sim = BessSim(site.resource("BESS1"), dev, SimClock(), heartbeat_timeout_s=None)
    rows = []
    async with sim, driver_on_bus(site, dev, BessMeasurement) as rig:
        # set-point on zenoh -> device
        arrivals = SetpointArrivals()
        sim.on_setpoint = lambda p_kw, q_kvar: arrivals.seen(p_kw)
        valid_until = dt.datetime.now(dt.UTC) + dt.timedelta(hours=1)
        samples = await arrivals.samples(
            n,
            lambda i: float((i % 200) - 100) + 0.5,
            lambda want: rig.bench.publish(
                rig.cmd_key, BessSetpoint(device="BESS1", p_kw=want, valid_until=valid_until)
            ),
        )
        sim.on_setpoint = None
        rows.append(
            {
                "protocol": "Modbus TCP",
                "path": "set-point zenoh -> device",
                **latency_stats(samples),
                "target_p99_ms": TARGET_SETPOINT_P99_MS,
            }
        )

        # device change -> measurement on zenoh, at a random phase of the poll cycle
        def change(value):
            sim.p_kw = value  # the converter's power changes (no physics step running)

        samples = await change_samples(
            rig.meas,
            n,
            poll_s,
            lambda i: float((i % 200) - 100) + 0.25,
            change,
            lambda m, value: m.valid and m.p_kw is not None and abs(m.p_kw - value) < 1e-6,
        )
        rows.append(
            {
                "protocol": "Modbus TCP",
                "path": f"device -> zenoh (poll {poll_s:g} s)",
                **latency_stats(samples),
            }
        )
    return rows


def _sibling(name: str):
    path = Path(__file__).with_name(name)
    if not path.exists():
        return None
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def print_table(rows: list[dict], markdown: str | None = None, command: str = "") -> None:
    head = ("protocol", "path", "n", "median ms", "p99 ms", "max ms", "target")
    table = [head]
    for r in rows:
        target = r.get("target_p99_ms")
        verdict = (
            ""
            if target is None
            else (f"p99<{target:g}: {'PASS' if r['p99_ms'] < target else 'FAIL'}")
        )
        path = r.get("path") or str(r.get("benchmark", ""))
        if "publish_hz" in r:
            path += f" (publish {r['publish_hz']:g} Hz)"
        table.append(
            (
                str(r.get("protocol", "")),
                path,
                str(r.get("n", r.get("received", ""))),
                f"{r['median_ms']:.2f}",
                f"{r['p99_ms']:.2f}",
                f"{r.get('max_ms', float('nan')):.2f}",
                verdict,
            )
        )
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    if markdown:
        from benchmarks._markdown import write_table

        write_table(markdown, "Bus latency on loopback", command, list(head),
                    [list(r) for r in table[1:]],
                    ["Modbus, CAN and OCPP: a set-point put on the bus until the device "
                     "holds it; PMU: a phasor change at the simulator until the driver's "
                     "measurement on the bus."])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="round trips per path (Modbus)")
    ap.add_argument("--quick", action="store_true", help="fewer round trips everywhere")
    ap.add_argument("--poll-s", type=float, default=0.01, help="Modbus driver poll period [s]")
    ap.add_argument("--markdown", metavar="FILE", help="also write the latency table as "
                    "markdown (e.g. docs/benchmarks/bus.md)")
    args = ap.parse_args(argv)
    n = 100 if args.quick else args.n
    latency = asyncio.run(modbus(n, args.poll_s))
    for name, label in (("_bus_can.py", "CAN"), ("_bus_pmu.py", "PMU"), ("_bus_ocpp.py", "OCPP")):
        module = _sibling(name)
        if module is None:
            print(f"{label}: benchmarks/{name} not present, section skipped")
            continue
        rows = module.run(quick=args.quick)
        for r in rows:
            r.setdefault("protocol", label)
        lat = [r for r in rows if "median_ms" in r and "p99_ms" in r]
        other = [r for r in rows if r not in lat]
        latency.extend(lat)
        if other and hasattr(module, "_print"):
            module._print(other)
        else:
            for r in other:
                print(f"{label}: " + ", ".join(f"{k}={v}" for k, v in r.items()))
    print()
    print_table(latency, args.markdown,
                "python -m benchmarks.bus" + (" --quick" if args.quick else ""))
    bad = [
        r
        for r in latency
        if r.get("target_p99_ms") is not None and not r["p99_ms"] < r["target_p99_ms"]
    ]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
