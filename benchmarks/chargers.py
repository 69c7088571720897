"""Many chargers on one daemon: the campus site's 48 OCPP wallboxes (12 central systems of 4
charge points) and 2 CAN stations, an EV at every plug, the daemon and every driver in one
process (its MPC in the daemon's solver process), against the site's simulators (a process
of their own, as devices are) over their real protocols on loopback.

Per cycle (a shared clock at ``--speed``; the cycle period is the site's 30 s):

* the cycle: snapshot to set-points published (the daemon's ``CycleResult.cycle_s``, wall);
* per charge point: its cycle's set-point published on ``cmd/<station>`` until the driver
  has the charge point's "Accepted" to the SetChargingProfile TxProfile carrying it (wall),
  and whether every charge point accepted one in that cycle.

The named peer, in the same run: one charge point alone (``benchmarks._bus_ocpp``), the same
path from the bus to the accepted profile. Targets: cycle p99 < 1 s, set-point -> profile
p99 with every charger < 1 s, every charger's profile accepted every cycle.

    python -m benchmarks.chargers [--cycles 20] [--speed 10] [--markdown FILE]
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._latency import latency_stats
from evdispatch import drivers
from evdispatch.bus import Bus
from evdispatch.clock import CLOCK_ENV, SimClock
from evdispatch.controller.config import load_config
from evdispatch.controller.daemon import Daemon
from evdispatch.controller.hil.processes import speed_config, write_site
from evdispatch.controller.realtime.mpc_adapter import mpc_controller
from evdispatch.controller.store import Store
from evdispatch.messages import EvcsSetpoint, PlanMessage
from evdispatch.paths import CONFIG_DIR

START = dt.datetime(2016, 6, 16, 8, 0, 2, tzinfo=dt.UTC)
TARGET_CYCLE_P99_MS = 1000.0
TARGET_PROFILE_P99_MS = 1000.0


def _sessions(cfg, start: dt.datetime) -> dict:
    """An EV at every plug, plugged in before the start, staying all day (JSON rows)."""
    return {st.id: [{"arrival": (start - dt.timedelta(seconds=5)).isoformat(),
                     "departure": (start + dt.timedelta(hours=8)).isoformat(), "e_kwh": 80.0,
                     "soc_arrival": 0.2, "soc_target": 0.9, "p_max_kw": min(22.0, p.p_max_kw),
                     "plug_id": p.id} for p in st.plugs] for st in cfg.resources.evcs}


def _timed_tx(drv, accepted: list) -> None:
    """Record when each TxProfile of an OCPP driver is accepted by its charge point."""
    send = drv._send_tx

    async def timed(link, conn_id, limit_kw, valid_until):
        await send(link, conn_id, limit_kw, valid_until)
        accepted.append((time.perf_counter(), drv.device_id, link.id))

    drv._send_tx = timed


async def measure(n_cycles: int, speed: float, progress=None) -> dict:
    """The simulators in a process of their own (as devices are), the daemon and its drivers
    here, on one shared clock."""
    folder = Path(tempfile.mkdtemp(prefix="bench-chargers-"))
    cfg = speed_config(load_config(CONFIG_DIR / "campus-sim.yaml"), 1.0, speed)
    cfg = cfg.model_copy(update={"realtime": cfg.realtime.model_copy(
        update={"drivers": "in_process", "ready_timeout_s": 120.0})})
    cfg = load_config(write_site(cfg, folder / "site.yaml"))
    day = START.astimezone(cfg.tz).date()
    t0 = dt.datetime(day.year, day.month, day.day, tzinfo=cfg.tz).astimezone(dt.UTC)
    db = folder / "store.db"
    with Store(db) as st:
        st.put_plan(PlanMessage(site=cfg.site.id, day=day, t0=t0, dt_s=300,
                                p_dp_kw=[600.0] * 288))
        st.flush()
    (folder / "sessions.json").write_text(json.dumps(_sessions(cfg, START)))
    clock = SimClock(speed=speed, start=START, epoch_file=folder / "epoch")
    n_steps = int((n_cycles + 4) * cfg.realtime.period_s)
    twin = subprocess.Popen(
        [sys.executable, "-m", "evdispatch.controller.hil.processes", "--config",
         str(cfg.path), "--case", "bess_evcs", "--day", day.isoformat(), "--sessions",
         str(folder / "sessions.json"), "--step-s", "1.0", "--steps", str(n_steps),
         "--trace", str(folder / "trace.json")],
        env={**os.environ, CLOCK_ENV: clock.spec()}, stdout=subprocess.PIPE,
        stderr=open(folder / "twin.log", "w"), text=True)
    ocpp = {d.id: d for d in cfg.devices if hasattr(d, "charge_points")}  # the OCPP stations
    n_cp = sum(len(d.charge_points) for d in ocpp.values())
    accepted: list[tuple[float, str, str]] = []  # (wall, station, charge point)
    marks: list[tuple[float, str]] = []  # (wall, station) of each set-point published
    cycles: list[dict] = []
    done = asyncio.Event()

    async def on_cycle(res):
        cycles.append({"cycle_s": res.cycle_s, "fallback": res.fallback_reason})
        if progress is not None:
            progress(len(cycles), n_cycles)
        if len(cycles) >= n_cycles + 2:
            done.set()

    bus = Bus.open(cfg.bus)
    publish = bus.publish

    def timed_publish(key, msg):
        if isinstance(msg, EvcsSetpoint) and msg.device in ocpp and not done.is_set():
            marks.append((time.perf_counter(), msg.device))
        return publish(key, msg)

    bus.publish = timed_publish  # the envelope takes its publish from the bus it is given
    daemon = Daemon(cfg, clock, db, compute_plans=False, controller_factory=mpc_controller,
                    on_cycle=on_cycle, solve_timeout_s=None, bus=bus,
                    driver_factory=drivers.create)
    task = None
    try:
        line = await asyncio.to_thread(twin.stdout.readline)
        if "READY" not in line:
            raise RuntimeError(f"the simulators did not start: {line!r}")
        task = asyncio.create_task(daemon._main())
        while not daemon.drivers:
            await asyncio.sleep(0.01)
        for drv in daemon.drivers:
            if drv.device_id in ocpp:
                _timed_tx(drv, accepted)
        clock.set_epoch(time.time() + 0.2)
        await asyncio.wait_for(done.wait(), n_cycles * 30.0 / speed + 300.0)
    finally:
        daemon.stop_event.set()
        if task is not None:
            await asyncio.wait_for(task, 30)
        twin.terminate()
        twin.wait(15)
        bus.close()
    # per cycle and station: the set-point's publish time, then each charge point's first
    # accepted TxProfile after it and before that station's next cycle's set-point (the
    # last cycle only bounds the one before it: the shutdown's safe set-points follow it)
    by_station: dict[str, list[float]] = {}
    for t_pub, sid in marks:
        by_station.setdefault(sid, []).append(t_pub)
    n_seen = min((len(v) for v in by_station.values()), default=0)
    lat, complete = [], []
    for k in range(1, n_seen - 1):  # the first cycle meets chargers still setting up
        got_all = True
        for sid, pubs in by_station.items():
            t_pub, t_next = pubs[k], pubs[k + 1]
            cps = {cp.id for cp in ocpp[sid].charge_points}
            firsts = {}
            for t, s, cp in accepted:
                if s == sid and t_pub <= t < t_next and cp not in firsts:
                    firsts[cp] = t - t_pub
            lat += list(firsts.values())
            got_all &= set(firsts) == cps
        complete.append(got_all)
    cyc = np.array([c["cycle_s"] for c in cycles[1:n_cycles + 1]]) * 1000.0
    return {"charge_points": n_cp, "stations": len(cfg.resources.evcs), "cycles": len(cyc),
            "cycle_median_ms": float(np.median(cyc)),
            "cycle_p99_ms": float(np.percentile(cyc, 99)), "cycle_max_ms": float(cyc.max()),
            "fallbacks": sum(c["fallback"] is not None for c in cycles[1:]),
            "fallback_reasons": sorted({c["fallback"] for c in cycles[1:] if c["fallback"]}),
            "profile": latency_stats(lat), "cycles_all_accepted": int(sum(complete)),
            "cycles_checked": len(complete)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20, help="cycles measured")
    ap.add_argument("--speed", type=float, default=10.0,
                    help="simulated seconds per wall second (30-s cycles every 30/speed s)")
    ap.add_argument("--peer-n", type=int, default=200, help="round trips of the peer")
    ap.add_argument("--markdown", metavar="FILE", help="also write the table as markdown")
    args = ap.parse_args(argv)

    def show(done, total):
        if done % 5 == 0:
            print(f"  cycle {done}/{total}", file=sys.stderr, flush=True)

    r = asyncio.run(measure(args.cycles, args.speed, show))
    from benchmarks import _bus_ocpp

    peer = _bus_ocpp.run(n=args.peer_n)[0]
    p = r["profile"]
    header = ["path", "n", "median ms", "p99 ms", "max ms", "p99 / one charger's p99"]
    rows = [
        ["cycle: snapshot to set-points published", str(r["cycles"]),
         f"{r['cycle_median_ms']:.1f}", f"{r['cycle_p99_ms']:.1f}", f"{r['cycle_max_ms']:.1f}",
         "-"],
        [f"set-point -> TxProfile accepted, {r['charge_points']} charge points", str(p["n"]),
         f"{p['median_ms']:.1f}", f"{p['p99_ms']:.1f}", f"{p['max_ms']:.1f}",
         f"{p['p99_ms'] / peer['p99_ms']:.1f}"],
        ["peer: one charge point alone", str(peer["n"]), f"{peer['median_ms']:.1f}",
         f"{peer['p99_ms']:.1f}", f"{peer['max_ms']:.1f}", "1.0"],
    ]
    widths = [max(len(header[i]), *(len(row[i]) for row in rows)) for i in range(len(header))]
    for row in [header, *rows]:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    all_ok = r["cycles_all_accepted"] == r["cycles_checked"]
    print(f"cycles with every charge point's TxProfile accepted: {r['cycles_all_accepted']}/"
          f"{r['cycles_checked']}; fallbacks {r['fallbacks']} {r['fallback_reasons']}")
    ok = (r["cycle_p99_ms"] < TARGET_CYCLE_P99_MS and p["p99_ms"] is not None
          and p["p99_ms"] < TARGET_PROFILE_P99_MS and all_ok)
    print(f"targets (cycle p99 < {TARGET_CYCLE_P99_MS:g} ms, profile p99 < "
          f"{TARGET_PROFILE_P99_MS:g} ms, all accepted): {'PASS' if ok else 'FAIL'}")
    if args.markdown:
        from benchmarks._markdown import write_table

        write_table(args.markdown, "Many chargers on one daemon",
                    f"python -m benchmarks.chargers --cycles {args.cycles} --speed "
                    f"{args.speed:g}", header, rows, [
                        f"the campus site: {r['stations']} stations, {r['charge_points']} OCPP "
                        "1.6J charge points (4 per central system, basic auth), an EV at every "
                        "plug; the daemon and every driver in one process, the MPC in the daemon's "
                        "solver process.",
                        f"cycles with every charge point's TxProfile accepted: "
                        f"{r['cycles_all_accepted']}/{r['cycles_checked']}; the first cycle "
                        "(chargers still setting up) is left out.",
                        "set-point -> TxProfile: from the envelope's publish on cmd/<station> "
                        "until the charge point accepts its SetChargingProfile."])
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
