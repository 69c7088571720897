"""End-to-end latency: PMU frame -> controller cycle -> set-point written at the device.

The whole simulated ELL (``config/ell-sim.yaml``, every device on free loopback ports) in
its own process (``evdispatch sim --no-data``: PMU, BESS and charger simulators, the plant
stepping them in real time), except a second simulator of the first BESS in this process
whose Modbus writes are timed (the driver of that BESS talks to it). In this process, as in
the daemon: the production drivers on one zenoh peer and the controller (measurement cache,
cycle with the state estimator, the MPC and the safety envelope) on a second peer,
connected over loopback TCP. The cycle runs every ``period_s`` (0.5 s by default, far faster than the 30 s of the
daemon) at a random phase of the PMU stream. For each cycle:

- ``PMU frame -> Modbus write``: from the time tag of the GCP PMU's frame (the newest one
  the cycle's snapshot holds) until the BESS simulator receives the set-point's Modbus
  write; this is what a grid change waits for before the battery acts on it;
- its parts: the frame's age when the cycle starts (C37.118 -> driver -> zenoh, plus the
  wait for the cycle), the cycle itself (snapshot, estimation, MPC, envelope, publish), and
  the set-point's way (zenoh -> BESS driver -> Modbus TCP -> simulator).

The named peer, measured in the same run on the same rig: the bare bus round trip, a
``BessSetpoint`` put on the controller's peer until the simulator receives its write.

Run: ``python -m benchmarks.e2e [--cycles N] [--period-s S]`` (also a section of
``python -m benchmarks.mpc``). Target: p99 < 250 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import random
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import yaml

from benchmarks._latency import free_port, latency_stats, zenoh_peers

#: Target of the issue: p99 of PMU frame -> set-point at the device [ms].
TARGET_P99_MS = 250.0


def _site(folder: Path):
    """ell-sim.yaml with every device on a free port (the stations share one socketcand),
    written to ``folder/site.yaml`` with absolute register-map and DBC paths; the loaded
    site and the free port of a second simulator of the first BESS."""
    from evdispatch.controller.config import load_config
    from evdispatch.paths import CONFIG_DIR

    site = load_config(CONFIG_DIR / "ell-sim.yaml")
    doc = site.model_dump(mode="json", by_alias=True, exclude_none=True)
    ports: dict = {}  # devices sharing an endpoint (socketcand) keep sharing it
    for dev, d in zip(site.devices, doc["devices"], strict=True):
        if dev.endpoint is not None:
            d["port"] = ports.setdefault(dev.endpoint, free_port())
        for rel in ("registers", "dbc"):
            if rel in d:
                d[rel] = str(site.resolve(d[rel]))
    path = folder / "site.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(path), free_port()


def _plan(site, t: dt.datetime):
    """A flat plan for the local day of ``t`` (the latency does not depend on its values)."""
    from evdispatch.messages import PlanMessage

    t0 = t.replace(hour=0, minute=0, second=0, microsecond=0)
    return PlanMessage(site=site.site.id, day=t0.date(), t0=t0, dt_s=300.0,
                       p_dp_kw=[20.0] * 288, ts=t, seq=1)


async def _wait_listening(site, sim, timeout_s: float = 30.0) -> None:
    """Until every simulator port of the child process accepts a connection."""
    ports = {d.endpoint for d in site.devices if d.endpoint is not None}
    deadline = time.monotonic() + timeout_s
    while ports:
        if sim.poll() is not None:
            raise RuntimeError(f"evdispatch sim exited: {sim.stderr.read().decode()[-500:]}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"simulators not listening after {timeout_s:g} s: {ports}")
        for host, port in list(ports):
            try:
                _, w = await asyncio.open_connection(host, port)
            except OSError:
                continue
            w.close()
            ports.discard((host, port))
        await asyncio.sleep(0.1)


async def _write_seen(writes: list, n_before: int, want_kw: float) -> float | None:
    """Time [s] of the first Modbus write of ``want_kw`` after the first ``n_before`` (the
    register's 0.01-kW resolution), or None after 2 s."""
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        hit = next((t for t, p in writes[n_before:] if abs(p - want_kw) < 0.011), None)
        if hit is not None:
            return hit
        await asyncio.sleep(0.0005)
    return None


async def _run(n_cycles: int, period_s: float, n_peer: int, progress) -> dict:
    from evdispatch.bus import keys
    from evdispatch.clock import SimClock
    from evdispatch.controller.realtime.loop import Cycle, default_observer
    from evdispatch.controller.realtime.mpc_adapter import mpc_controller
    from evdispatch.controller.realtime.snapshot import MeasurementCache
    from evdispatch.drivers import create
    from evdispatch.messages import (
        BessMeasurement,
        BessSetpoint,
        EvcsMeasurement,
        PmuMeasurement,
    )
    from evdispatch.sim_devices.bess import BessSim

    folder = Path(tempfile.mkdtemp(prefix="e2e-"))
    site, bess_port = _site(folder)
    clock = SimClock(speed=1.0, start=dt.datetime.now(dt.UTC))  # the wall clock
    bess_id = site.resources.bess[0].id
    # the site's simulators in their own process, as the devices are; the driver of the
    # first BESS talks to a second simulator in this process, which times its writes
    sim = subprocess.Popen([sys.executable, "-m", "evdispatch", "sim", "--config",
                            str(folder / "site.yaml"), "--no-data", "-q"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    dev_bess = site.device(bess_id).model_copy(update={"port": bess_port})
    site = site.model_copy(update={"devices": [dev_bess if d.id == bess_id else d
                                               for d in site.devices]})
    bess_sim = BessSim(site.resource(bess_id), dev_bess, clock, config_dir=folder)
    prefix = f"e2e{uuid.uuid4().hex[:6]}"
    ctrl_bus, drv_bus = zenoh_peers(prefix)
    writes: list[tuple[float, float]] = []  # (wall time [s], p_kw) of each Modbus set-point
    gcp_pmu = site.gcp_pmu.id
    drivers, tasks, sub, cycle = [], [], None, None
    out = {"e2e": [], "age": [], "cycle": [], "delivery": [], "peer": [], "fallbacks": 0,
           "solve_status": {}}
    try:
        await bess_sim.start()
        bess_sim.on_setpoint = lambda p_kw, q_kvar: writes.append(
            (clock.now().timestamp(), p_kw))
        await _wait_listening(site, sim)
        for dev in site.devices:
            drv = create(dev, drv_bus, site_cfg=site, now=clock.now)
            drivers.append(drv)
            tasks.append(asyncio.create_task(drv.run(), name=f"driver-{dev.id}"))
        cache = MeasurementCache(site, clock.now, 300.0)
        sub = ctrl_bus.subscribe(keys.all(prefix, "meas"), cache.put,
                                 expected=(BessMeasurement, EvcsMeasurement, PmuMeasurement))
        cycle = Cycle(site, ctrl_bus, cache, clock.now, mpc_controller(site),
                      observer=default_observer(site), solve_timeout_s=10.0)
        cycle.plan = _plan(site, clock.now())
        deadline = time.monotonic() + 30
        while cache.snapshot(site.realtime.stale_after_s).excluded:
            if time.monotonic() > deadline:
                excl = cache.snapshot(site.realtime.stale_after_s).excluded
                raise RuntimeError(f"devices not fresh after 30 s: {excl}")
            await asyncio.sleep(0.1)
        if not await ctrl_bus.await_subscribers(keys.cmd(prefix, bess_id), 10):
            raise RuntimeError("the BESS driver's cmd subscription did not reach the controller")
        rng = random.Random(1)
        await cycle.run_once()  # first solve sets the solver up: not a sample
        for c in range(n_cycles):
            await asyncio.sleep(period_s * (0.5 + rng.uniform(0.0, 1.0)))
            n_before = len(writes)
            t_start = clock.now().timestamp()
            res = await cycle.run_once()
            t_done = clock.now().timestamp()
            if res.fallback_reason is not None:
                out["fallbacks"] += 1
            st = res.decision.status
            out["solve_status"][st] = out["solve_status"].get(st, 0) + 1
            sent = [s for s in res.setpoints if s.device == bess_id]
            frame = res.snapshot.pmu.get(gcp_pmu)
            if not sent or frame is None or frame.measured_at is None:
                continue
            want = sent[0].p_kw
            hit = await _write_seen(writes, n_before, want)
            if hit is None:
                continue
            t_frame = frame.measured_at.timestamp()
            out["e2e"].append(hit - t_frame)
            out["age"].append(t_start - t_frame)
            out["cycle"].append(t_done - t_start)
            out["delivery"].append(hit - t_done)
            if progress is not None:
                progress(c + 1, n_cycles)
        # the peer: a bare set-point on the controller's peer until the simulator has it
        until = clock.now() + dt.timedelta(hours=1)
        key = keys.cmd(prefix, bess_id)
        for i in range(n_peer):
            want = 0.5 * ((i % 40) - 20) + 0.25
            n_before = len(writes)
            t0 = clock.now().timestamp()
            ctrl_bus.publish(key, BessSetpoint(device=bess_id, p_kw=want, valid_until=until))
            hit = await _write_seen(writes, n_before, want)
            if hit is not None:
                out["peer"].append(hit - t0)
            await asyncio.sleep(0.02)
    finally:
        for drv in drivers:
            drv.stop()
        await asyncio.gather(*tasks, return_exceptions=True)
        if sub is not None:
            sub.close()
        if cycle is not None:
            cycle.close()
        await bess_sim.stop()
        sim.terminate()
        try:
            sim.wait(10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
        shutil.rmtree(folder, ignore_errors=True)
        drv_bus.close()
        ctrl_bus.close()
    out["n_cycles"] = n_cycles
    out["period_s"] = period_s
    return out


def run(n_cycles: int = 60, period_s: float = 0.5, n_peer: int = 100,
        progress=None) -> list[dict]:
    """Latency rows (median/p99/max [ms]) of the end-to-end path, its parts and the peer."""
    if progress is None:
        def progress(done, total):
            if done == total or done % 10 == 0:
                print(f"  e2e: {done}/{total} cycles", file=sys.stderr, flush=True)
    r = asyncio.run(_run(n_cycles, period_s, n_peer, progress))
    note = (f"{r['n_cycles']} cycles, {0.5 * r['period_s']:g}-{1.5 * r['period_s']:g} s apart, "
            f"fallbacks {r['fallbacks']}, decisions {r['solve_status']}")
    rows = [
        {"path": "PMU frame -> Modbus write at the BESS (end to end)", **latency_stats(r["e2e"]),
         "target_p99_ms": TARGET_P99_MS, "note": note},
        {"path": "  frame age at the cycle start (C37.118, driver, zenoh, wait)",
         **latency_stats(r["age"])},
        {"path": "  cycle: snapshot, estimator, MPC, envelope, publish",
         **latency_stats(r["cycle"])},
        {"path": "  set-point: zenoh -> BESS driver -> Modbus TCP", **latency_stats(r["delivery"])},
        {"path": "peer: bare set-point zenoh -> Modbus write (same rig)", **latency_stats(r["peer"])},
    ]
    e2e, peer = rows[0]["median_ms"], rows[-1]["median_ms"]
    rows[0]["ratio_to_peer"] = None if not (e2e and peer) else round(e2e / peer, 1)
    return rows


def passed(rows: list[dict]) -> bool:
    """The end-to-end p99 is under its target."""
    p99 = rows[0]["p99_ms"]
    return p99 is not None and p99 < TARGET_P99_MS


def _table(rows: list[dict]) -> tuple[list[str], list[list[str]]]:
    head = ["path", "n", "median ms", "p99 ms", "max ms", "median / peer median"]
    peer = rows[-1]["median_ms"]
    body = []
    for r in rows:
        ratio = "" if r["median_ms"] is None or not peer else f"{r['median_ms'] / peer:.1f}"
        body.append([r["path"].strip(), str(r["n"]), *(f"{r[k]:.1f}" if r[k] is not None
                                                       else "-" for k in
                                                       ("median_ms", "p99_ms", "max_ms")),
                     ratio])
    return head, body


def print_rows(rows: list[dict]) -> None:
    head, body = _table(rows)
    widths = [max(len(head[i]), *(len(b[i]) for b in body)) for i in range(len(head))]
    for row in [head, *body]:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    p99 = rows[0]["p99_ms"]
    print(f"end-to-end p99 {p99} ms, target < {TARGET_P99_MS:g} ms: "
          f"{'PASS' if passed(rows) else 'FAIL'}; {rows[0]['note']}")


def write_markdown(path, rows: list[dict], append: bool = False, command: str | None = None):
    from benchmarks._markdown import write_table

    head, body = _table(rows)
    write_table(path, "End-to-end latency: PMU frame -> set-point at the device",
                command or "python -m benchmarks.mpc", head, body,
                [rows[0]["note"] + ".",
                 "end to end = from the GCP PMU frame's time tag (the newest in the cycle's "
                 "snapshot) until the BESS simulator receives the Modbus write of the cycle's "
                 "set-point; both processes tell time by the host's clock (the simulators' "
                 "real-time clock starts at the wall time and stamps the PMU frames).",
                 "the parts are measured on the same cycles; the peer is a BessSetpoint put on "
                 "the controller's zenoh peer until the simulator receives its write."],
                append=append)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=60, help="controller cycles (>= 50)")
    ap.add_argument("--period-s", type=float, default=0.5, help="mean cycle period [s]")
    ap.add_argument("--markdown", metavar="FILE", help="also write the table as markdown")
    args = ap.parse_args(argv)
    rows = run(args.cycles, args.period_s)
    print_rows(rows)
    if args.markdown:
        write_markdown(args.markdown, rows, command="python -m benchmarks.e2e")
    return 0 if passed(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
