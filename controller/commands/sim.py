"""``evdispatch sim --config FILE [--speed 60] [--date D]``: the site's devices, simulated.

Starts, on the loopback addresses of the config's ``devices``, every device simulator of
``sim_devices`` speaking its real protocol -- BESS converters (Modbus TCP servers), charging
stations (CAN nodes, reached through socketcand TCP servers shared per host:port), PMUs
(IEEE C37.118 TCP servers) -- and the plant (the grid twin) that steps their physics and
solves the load flow every ``--step-s`` wall seconds, so that the PMUs stream the true
phasors. It runs until SIGINT or SIGTERM (or ``--duration``), then stops everything and
exits 0. Drivers (``evdispatch driver ID``) or the daemon connect to it like to the site.

The site twin itself is :class:`evdispatch.sim_devices.site.SiteTwin`; this module only
parses the arguments and reports. ``$EVDISPATCH_CLOCK`` (a multi-process simulation's shared
clock, :func:`evdispatch.clock.clock_from_env`) replaces ``--speed``, ``--date`` and
``--start``. Realizations for the day ``--date`` (local; default today):
loads and PV from the data sets, EV arrivals sampled from the fitted EV models beside the
site file; without data or models those resources stay at 0 and the log says so.

Start-up: the ports open first (devices answer with their initial state), the day's
realizations load in a worker thread (from the day cache when this day was simulated before:
no pandas, no pvlib), then the plant starts and ``ready`` is printed: from that line on the
twin runs on the day's data.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import logging
import signal
import sys

from evdispatch.controller.config import load_config
from evdispatch.errors import ConfigError, EvDispatchError

log = logging.getLogger(__name__)


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "sim",
        help="run the site's device simulators (BESS, EVCS, PMU, plant) on loopback",
        description="Start every device simulator of the config on its loopback port and the "
        "grid twin stepping them, until SIGINT/SIGTERM.",
    )
    parser.add_argument("--config", required=True, help="site configuration YAML "
                        "(e.g. config/ell-sim.yaml)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="simulated seconds per wall-clock second (default 1)")
    parser.add_argument("--date", type=dt.date.fromisoformat, default=None, metavar="YYYY-MM-DD",
                        help="local day simulated (default: today)")
    parser.add_argument("--start", default=None, metavar="HH:MM",
                        help="local start time on that day (default 00:00 with --date, "
                        "else now)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S wall-clock seconds (default: run until a signal)")
    parser.add_argument("--step-s", type=float, default=0.1,
                        help="plant step period [wall-clock s] (default 0.1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the EV arrivals")
    parser.add_argument("--no-data", action="store_true",
                        help="no load/PV profiles and no EV arrivals (devices only)")
    parser.set_defaults(func=run)
    return parser


def _start_time(cfg, day: dt.date | None, start: str | None) -> dt.datetime:
    tz = cfg.tz
    if day is None and start is None:
        return dt.datetime.now(dt.UTC)
    local_now = dt.datetime.now(tz)
    day = day or local_now.date()
    if start is None:
        hh, mm = 0, 0
    else:
        try:
            hh, mm = (int(x) for x in start.split(":"))
            dt.time(hh, mm)
        except ValueError:
            raise ConfigError([f"--start: expected HH:MM, got {start!r}"]) from None
    return dt.datetime(day.year, day.month, day.day, hh, mm, tzinfo=tz).astimezone(dt.UTC)


async def _serve(args, cfg) -> int:
    from evdispatch.clock import SimClock
    from evdispatch.controller.commands._options import env_clock
    from evdispatch.controller.hil.realization import load_realizations
    from evdispatch.sim_devices.site import SiteTwin

    shared = env_clock()
    start = shared.start if shared else _start_time(cfg, args.date, args.start)
    sim = SiteTwin(cfg, shared or SimClock(speed=args.speed, start=start), step_s=args.step_s)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        try:
            await sim.start(plant=False)
        except OSError as exc:  # typically a port already in use
            raise EvDispatchError(f"cannot start the simulators: {exc} (is another "
                                  "`evdispatch sim` running on these ports?)") from None
        # Ports first, so drivers started beside us connect at once; "ready" only once the
        # plant runs on the day's data, so nothing seen after it is a load-less grid.
        log.info("ports open; loading the realizations of %s", sim.day)
        if not args.no_data:
            sim.set_realizations(*await asyncio.to_thread(load_realizations, cfg, sim.day,
                                                          args.seed))
        sim.start_plant()
        await asyncio.sleep(0)  # the plant's first load flow: PMUs carry the day's phasors
        print(f"evdispatch sim: ready, {len(cfg.devices)} devices, speed {sim.clock.speed:g}x, "
              f"simulated day {sim.day} from {start.isoformat()} ({sim.n_sessions} EV "
              f"sessions, profiles {'yes' if sim.profiles is not None else 'no'})", flush=True)
        for line in sim.endpoints():
            print(f"  {line}", flush=True)
        t_end = None if args.duration is None else loop.time() + args.duration
        while not stop.is_set():
            timeout = 10.0 if t_end is None else min(10.0, max(0.0, t_end - loop.time()))
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout)
            log.info("%s", sim.status())
            if t_end is not None and loop.time() >= t_end:
                break
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await sim.stop()
    print(f"evdispatch sim: stopped at {sim.clock.now().isoformat(timespec='seconds')} "
          f"({sim.plant.counters['steps']} plant steps)", flush=True)
    return 0


def run(args) -> int:
    if not args.speed > 0:
        raise ConfigError([f"--speed must be > 0, got {args.speed}"])
    if not args.step_s > 0:
        raise ConfigError([f"--step-s must be > 0, got {args.step_s}"])
    cfg = load_config(args.config)
    if not cfg.devices:
        print(f"evdispatch sim: {args.config} has no devices to simulate", file=sys.stderr)
        return 2
    return asyncio.run(_serve(args, cfg))
