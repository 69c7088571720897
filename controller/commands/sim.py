"""``evdispatch sim --config FILE [--speed 60] [--date D]``: the site's devices, simulated.

Starts, on the loopback addresses of the config's ``devices``, every device simulator of
``sim_devices`` speaking its real protocol -- BESS converters (Modbus TCP servers), charging
stations (CAN nodes, reached through socketcand TCP servers shared per host:port), PMUs
(IEEE C37.118 TCP servers) -- and the plant (the grid twin) that steps their physics and
solves the load flow every ``--step-s`` wall seconds, so that the PMUs stream the true
phasors. It runs until SIGINT or SIGTERM (or ``--duration``), then stops everything and
exits 0. Drivers (``evdispatch driver ID``) or the daemon connect to it like to the site.

Realizations for the day ``--date`` (local; default today): loads and PV from the data sets
(:func:`evdispatch.sim_devices.plant.load_profiles`; a day outside 2016 takes the 2016 day of the same
date and weekday), EV arrivals sampled from the fitted EV models (``config/models``). Without
data or models the simulation runs with those resources at 0 and says so in the log.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import logging
import signal
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from evdispatch.controller.config import load_config
from evdispatch.errors import ConfigError, DataError, EvDispatchError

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


# --------------------------------------------------------------------------- composition


def profile_day(day: dt.date) -> dt.date:
    """The day of the 2016 data sets standing in for ``day``: same date, same weekday."""
    if day.year == 2016:
        return day
    cand = dt.date(2016, day.month, day.day)  # 2016 is a leap year: every date exists
    shift = (day.weekday() - cand.weekday() + 3) % 7 - 3  # in [-3, 3]
    out = cand + dt.timedelta(days=shift)
    if out.year != 2016:
        out += dt.timedelta(days=7 if out.year < 2016 else -7)
    return out


def day_profiles(cfg, day: dt.date, data_dir=None):
    """Realization profiles of ``day`` (2016 stand-in shifted onto ``day``) or None."""
    from evdispatch.sim_devices.plant import Profiles, load_profiles

    src = profile_day(day)
    try:
        pr = load_profiles(cfg, src, data_dir=data_dir)
    except (DataError, OSError) as exc:
        log.warning("no load/PV profiles for %s (%s): those resources run at 0 kW", day, exc)
        return None
    if src == day:
        return pr
    times = pr.times + pd.Timedelta(days=(day - src).days)
    return Profiles(times, pr.p_load_kw, pr.q_load_kvar, pr.p_pv_kw)


def ev_sessions(cfg, day: dt.date, seed: int = 0) -> dict[str, list]:
    """One sampled day of EV sessions per station from the fitted models ({} if none)."""
    try:
        from evdispatch.controller.forecast.ev import load_ev_models
        models = load_ev_models(cfg.models_dir)
    except Exception as exc:  # models missing or unreadable: chargers stay idle
        log.warning("no EV models (%s): no EV arrivals", exc)
        return {}
    rng = np.random.default_rng(seed)
    out = {}
    for st in cfg.resources.evcs:
        model = models.get(st.id)
        if model is None:
            log.warning("no EV model for %s: no EV arrivals", st.id)
            continue
        try:
            out[st.id] = list(model.sample_days(day, 1, st, cfg.tz, rng)[0])
        except Exception as exc:
            log.warning("cannot sample EV sessions of %s: %s", st.id, exc)
    return out


@dataclass
class Simulation:
    """Every simulator of a site and the plant stepping them.

    Attributes
    ----------
    bess, evcs, pmus : dict of str to simulator
        By resource id (BESS, EVCS) and device id (PMU).
    servers : list of SocketcandServer
    plant : Plant
    """

    cfg: Any
    clock: Any
    bess: dict[str, Any] = field(default_factory=dict)
    evcs: dict[str, Any] = field(default_factory=dict)
    pmus: dict[str, Any] = field(default_factory=dict)
    servers: list[Any] = field(default_factory=list)
    plant: Any = None
    step_s: float = 0.1
    _task: asyncio.Task | None = None

    @classmethod
    def build(cls, cfg, clock, profiles=None, sessions=None, step_s: float = 0.1) -> Simulation:
        """Create (not start) the simulators of every device of ``cfg``."""
        from evdispatch.sim_devices.bess import BessSim
        from evdispatch.sim_devices.evcs import EvcsSimulator
        from evdispatch.sim_devices.plant import Plant
        from evdispatch.sim_devices.pmu import PmuSimulator
        from evdispatch.sim_devices.socketcand import SocketcandServer

        sessions = sessions or {}
        config_dir = cfg.path.parent if cfg.path is not None else None
        sim = cls(cfg, clock, step_s=step_s)
        kv = {b.id: b.kv for b in cfg.grid.buses}
        slack = next(b.id for b in cfg.grid.buses if b.slack)
        cans: dict[tuple[str, int], Any] = {}
        for dev in cfg.devices:
            if dev.driver == "bess_modbus":
                sim.bess[dev.id] = BessSim(cfg.resource(dev.id), dev, clock,
                                           config_dir=config_dir)
            elif dev.driver == "evcs_can":
                server = None
                if dev.interface == "socketcand":
                    key = (dev.host or "127.0.0.1", int(dev.port))
                    if key not in cans:
                        cans[key] = SocketcandServer(*key)
                    server = cans[key]
                sim.evcs[dev.id] = EvcsSimulator(cfg.resource(dev.id), dev, clock,
                                                 sessions.get(dev.id, ()), server=server,
                                                 config_dir=config_dir)
            elif dev.driver == "pmu_c37118":
                sim.pmus[dev.id] = PmuSimulator(dev, clock, kv=kv[dev.bus],
                                                f_nom_hz=cfg.grid.f_hz,
                                                current_name="I1" if dev.bus == slack else None)
        sim.servers = list(cans.values())
        sim.plant = Plant(cfg, clock, profiles, devices={**sim.bess, **sim.evcs},
                          pmus=list(sim.pmus.values()))
        return sim

    async def start(self) -> None:
        """Start every server, then the plant loop (stops what started on failure)."""
        try:
            for s in self.servers:
                await s.start()
            for group in (self.bess, self.evcs, self.pmus):
                for s in group.values():
                    await s.start()
        except BaseException:
            await self.stop()
            raise
        self._task = asyncio.create_task(self.plant.run(self.step_s), name="plant")

    async def stop(self) -> None:
        """Stop the plant and every simulator (idempotent)."""
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        for group in (self.pmus, self.evcs, self.bess):
            for s in group.values():
                with contextlib.suppress(Exception):
                    await s.stop()
        for s in self.servers:
            with contextlib.suppress(Exception):
                await s.stop()

    def endpoints(self) -> list[str]:
        """One line per device: id, protocol and address."""
        out = []
        for dev in self.cfg.devices:
            if dev.driver == "evcs_can":
                where = (f"socketcand {dev.host}:{dev.port} channel {dev.channel}"
                         if dev.interface == "socketcand" else f"{dev.interface} {dev.channel}")
            else:
                where = f"{dev.host}:{dev.port}"
            out.append(f"{dev.id} ({dev.driver}) on {where}")
        return out

    def status(self) -> str:
        """A one-line summary of the plant state."""
        st = self.plant.state
        if st is None:
            return "plant not stepped yet"
        v = np.abs(st.v)
        socs = ", ".join(f"{k} SoC {s.soc:.3f} P {s.p_kw:.1f} kW" for k, s in self.bess.items())
        evs = ", ".join(f"{k} {s.p_kw:.1f} kW" for k, s in self.evcs.items())
        return (f"{st.t.isoformat(timespec='seconds')} GCP {st.p_gcp_kw:.1f} kW "
                f"{st.q_gcp_kvar:.1f} kvar, |V| {v.min():.4f}..{v.max():.4f} pu; {socs}; {evs}")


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

    start = _start_time(cfg, args.date, args.start)
    clock = SimClock(speed=args.speed, start=start)
    day = start.astimezone(cfg.tz).date()
    profiles = sessions = None
    if not args.no_data:
        profiles = day_profiles(cfg, day)
        sessions = ev_sessions(cfg, day, args.seed)
    sim = Simulation.build(cfg, clock, profiles, sessions, step_s=args.step_s)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        try:
            await sim.start()
        except OSError as exc:  # typically a port already in use
            raise EvDispatchError(f"cannot start the simulators: {exc} (is another "
                                  "`evdispatch sim` running on these ports?)") from None
        n_ev = sum(len(s) for s in (sessions or {}).values())
        print(f"evdispatch sim: ready, {len(cfg.devices)} devices, speed {args.speed:g}x, "
              f"simulated day {day} from {start.isoformat()} ({n_ev} EV sessions, "
              f"profiles {'yes' if profiles is not None else 'no'})", flush=True)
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
    print(f"evdispatch sim: stopped at {clock.now().isoformat(timespec='seconds')} "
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
