"""The site twin: every device simulator of a site config and the plant stepping them.

:class:`SiteTwin` starts, on the addresses of the config's ``devices``, one simulator per
device speaking its real protocol -- BESS converters (Modbus TCP servers), charging stations
(CAN nodes, reached through socketcand TCP servers shared per host:port), PMUs (IEEE C37.118
TCP servers) -- and the plant (the grid twin) that steps their physics and solves the load
flow, so that the PMUs stream the true phasors. Drivers connect to it as to the site.

It is used by ``evdispatch sim`` (real time or accelerated), by hardware-in-the-loop runs and
by tests. With a manual clock (``SimClock(speed=None)``) the plant does not run by itself:
:meth:`SiteTwin.advance` moves the clock and steps the plant in lock-step.

Realizations for a day (:meth:`SiteTwin.for_day`): loads and PV from the data sets
(:func:`evdispatch.sim_devices.plant.load_profiles`; a day outside 2016 takes the 2016 day of
the same date and weekday), EV arrivals sampled from the fitted EV models beside the site
file. Without data or models those resources stay at 0, and the log says so. Both are kept
in the day cache (:mod:`evdispatch.sim_devices.day_cache`), so a day simulated before is read
back in milliseconds, without pandas or pvlib.

``evdispatch sim`` opens the ports first (``start(plant=False)``: the devices answer with
their initial state), loads the day in a worker thread, then starts the plant
(:meth:`SiteTwin.set_realizations`, :meth:`SiteTwin.start_plant`).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import importlib.util
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from evdispatch.clock import SimClock
from evdispatch.drivers import simulator_class
from evdispatch.errors import DataError
from evdispatch.messages import DeviceKind
from evdispatch.sim_devices import day_cache
from evdispatch.sim_devices.bess import BessSim
from evdispatch.sim_devices.context import SimContext
from evdispatch.sim_devices.ev_session import SimSession, StationPhysics
from evdispatch.sim_devices.plant import (
    _SIMBENCH_LOAD,
    _SIMBENCH_PV,
    Plant,
    Profiles,
    load_profiles,
)
from evdispatch.sim_devices.pmu import PmuSimulator

if TYPE_CHECKING:
    from evdispatch.controller.config import SiteConfig

__all__ = ["SiteTwin", "profile_day", "day_profiles", "ev_sessions", "load_realizations"]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- realizations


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


#: Source folder of the forecast code whose results are cached (found without importing it).
_FORECAST_DIR = Path(importlib.util.find_spec("evdispatch.controller.forecast").origin).parent

#: The data files a day's profiles are computed from (relative to the data folder): the
#: SimBench profiles and the Payerne weather read by the PV chain.
_PROFILE_SOURCES = (_SIMBENCH_LOAD, _SIMBENCH_PV,
                    Path("bsrn-payerne-2016-06") / "payerne_2016-06_1min.csv.gz")


def profiles_key(cfg: SiteConfig, day: dt.date, root: Path) -> str:
    """Day-cache key of the profiles of ``day`` from the data folder ``root``: the site's
    ``site``/loads/PV sections, the source files' stamps, the code and library versions."""
    from evdispatch.sim_devices import plant

    return day_cache.fingerprint({
        "what": "day_profiles", "day": day.isoformat(), "source_day": profile_day(day),
        "site": cfg.site.model_dump(mode="json"),
        "loads": [x.model_dump(mode="json") for x in cfg.resources.loads],
        "pv": [x.model_dump(mode="json") for x in cfg.resources.pv],
        "files": [day_cache.file_stamp(root / rel) for rel in _PROFILE_SOURCES],
        "code": day_cache.code_stamp([plant.__file__, __file__, _FORECAST_DIR / "pv.py"]),
        "versions": day_cache.versions("evdispatch", "numpy", "pandas", "pvlib"),
    })


def day_profiles(cfg: SiteConfig, day: dt.date, data_dir: Path | None = None, *,
                 cache: bool = True) -> Profiles | None:
    """Realization profiles of ``day`` (2016 stand-in shifted onto ``day``) or None.

    With ``cache`` the result is read from, or else stored in, the day cache
    (:mod:`evdispatch.sim_devices.day_cache`): the same arrays without reading the data sets
    or running pvlib again.
    """
    from evdispatch.controller.paths import data_dir as _data_dir

    root = Path(data_dir) if data_dir is not None else _data_dir()
    key = profiles_key(cfg, day, root) if cache else None
    if key is not None:
        hit = day_cache.read_profiles(key)
        if hit is not None:
            log.info("load/PV profiles of %s from the cache", day)
            return hit
    src = profile_day(day)
    try:
        pr = load_profiles(cfg, src, data_dir=root)
    except (DataError, OSError) as exc:
        log.warning("no load/PV profiles for %s (%s): those resources run at 0 kW", day, exc)
        return None
    if src != day:
        pr = pr.shifted((day - src).days)
    if key is not None:
        day_cache.write_profiles(key, pr)
    return pr


def _session_dict(s) -> dict:
    """The values of an EV visit that the charger simulators use (JSON-able, exact)."""
    n = SimSession.from_any(s)
    return {"arrival": n.arrival.isoformat(), "departure": n.departure.isoformat(),
            "e_kwh": n.e_kwh, "soc_arrival": n.soc_arrival, "soc_target": n.soc_target,
            "p_max_kw": n.p_max_kw, "plug_id": n.plug_id}


def sessions_key(cfg: SiteConfig, day: dt.date, seed: int) -> str:
    """Day-cache key of the EV sessions of ``day`` and ``seed``: the stations, the fitted
    model files' stamps, the code and library versions."""
    return day_cache.fingerprint({
        "what": "ev_sessions", "day": day.isoformat(), "seed": int(seed),
        "timezone": cfg.site.timezone,
        "evcs": [x.model_dump(mode="json") for x in cfg.resources.evcs],
        "models": [day_cache.file_stamp(p) for p in sorted(cfg.models_dir.glob("ev-*.json"))],
        "code": day_cache.code_stamp([*_FORECAST_DIR.glob("ev*.py"), __file__]),
        "versions": day_cache.versions("evdispatch", "numpy", "pandas", "scikit-learn"),
    })


def ev_sessions(cfg: SiteConfig, day: dt.date, seed: int = 0, *,
                cache: bool = True) -> dict[str, list[dict]]:
    """One sampled day of EV sessions per station from the fitted models ({} if none).

    Each session is a dict of the values a charger simulator takes (``arrival``,
    ``departure`` as aware ISO times, ``e_kwh``, ``soc_arrival``, ``soc_target``,
    ``p_max_kw``, ``plug_id``). With ``cache`` a complete sample is read from, or else stored
    in, the day cache.
    """
    key = sessions_key(cfg, day, seed) if cache else None
    if key is not None:
        hit = day_cache.read_sessions(key)
        if hit is not None:
            log.info("EV sessions of %s (seed %d) from the cache", day, seed)
            return hit
    try:
        from evdispatch.controller.forecast.ev import load_ev_models

        models = load_ev_models(cfg.models_dir)
    except Exception as exc:  # models missing or unreadable: chargers stay idle
        log.warning("no EV models (%s): no EV arrivals", exc)
        return {}
    rng = np.random.default_rng(seed)
    out, complete = {}, True
    for st in cfg.resources.evcs:
        model = models.get(st.id)
        if model is None:
            log.warning("no EV model for %s: no EV arrivals", st.id)
            continue
        try:
            out[st.id] = [_session_dict(s) for s in model.sample_days(day, 1, st, cfg.tz,
                                                                      rng)[0]]
        except Exception as exc:
            complete = False
            log.warning("cannot sample EV sessions of %s: %s", st.id, exc)
    if key is not None and complete:
        day_cache.write_sessions(key, out)
    return out


def load_realizations(cfg: SiteConfig, day: dt.date, seed: int = 0,
                      data_dir: Path | None = None, *, cache: bool = True
                      ) -> tuple[Profiles | None, dict[str, list[dict]]]:
    """The day's load/PV profiles and EV sessions (:func:`day_profiles`, :func:`ev_sessions`).

    Blocking (reads files, may run pvlib): call it in a worker thread from a running loop.
    """
    return (day_profiles(cfg, day, data_dir=data_dir, cache=cache),
            ev_sessions(cfg, day, seed, cache=cache))


# --------------------------------------------------------------------------- the twin


class SiteTwin:
    """Every simulator of a site and the plant stepping them.

    Parameters
    ----------
    cfg : SiteConfig
        The site; its ``devices`` say which simulators run where.
    clock : SimClock
        Shared by every simulator and the plant; manual (``speed=None``) for lock-step runs.
    profiles : Profiles, optional
        Load and PV realizations (None: those resources at 0 kW).
    sessions : mapping of str to list, optional
        EV visits per station id (``EvSession``-like).
    step_s : float
        Plant step period [s, wall clock] when the clock runs by itself.
    lockstep_tx_period_s : float
        On a manual clock: the PMUs send one frame per clock advance (and at DATA_ON) and
        the chargers their full status every this many wall seconds and after an accepted
        limit, and after each step only the frames that changed, since the plant state
        changes only at a step. Keep it well below the CAN driver's 0.5-s floor of station
        silence (wall clock), which a slow cycle between two steps must not reach.

    Attributes
    ----------
    bess, evcs, pmus : dict of str to simulator
        By resource id (BESS, EVCS) and device id (PMU).
    servers : list of SocketcandServer
        The socketcand servers, one per host:port (several stations may share one).
    plant : Plant

    Examples
    --------
    >>> twin = SiteTwin.for_day(cfg, dt.datetime(2016, 6, 16, tzinfo=dt.UTC), speed=60)  # doctest: +SKIP
    >>> async with twin:                                # doctest: +SKIP
    ...     ...  # drivers connect to cfg.devices
    """

    def __init__(self, cfg: SiteConfig, clock: SimClock, profiles: Profiles | None = None,
                 sessions: Mapping[str, Sequence] | None = None, *, step_s: float = 0.1,
                 lockstep_tx_period_s: float = 0.2):
        if not step_s > 0:
            raise ValueError(f"step_s must be > 0, got {step_s}")
        self.cfg = cfg
        self.clock = clock
        self.profiles = profiles
        self.sessions = dict(sessions or {})
        self.step_s = float(step_s)
        self.bess: dict[str, BessSim] = {}
        self.evcs: dict[str, StationPhysics] = {}
        self.pmus: dict[str, PmuSimulator] = {}
        config_dir = cfg.path.parent if cfg.path is not None else None
        ctx = SimContext(cfg, clock, self.sessions, config_dir, float(lockstep_tx_period_s))
        groups = {DeviceKind.BESS: self.bess, DeviceKind.EVCS: self.evcs,
                  DeviceKind.PMU: self.pmus}
        for dev in cfg.devices:
            groups[dev.kind][dev.id] = simulator_class(dev).for_device(dev, ctx)
        #: Servers several devices share (socketcand), started before the simulators.
        self.servers = list(ctx.shared.values())
        self.plant = Plant(cfg, clock, profiles, devices={**self.bess, **self.evcs},
                           pmus=list(self.pmus.values()))
        self._task: asyncio.Task | None = None

    @classmethod
    def for_day(cls, cfg: SiteConfig, start: dt.datetime, *, speed: float | None = 1.0,
                with_data: bool = True, seed: int = 0, step_s: float = 0.1,
                data_dir: Path | None = None) -> SiteTwin:
        """The twin of the local day of ``start``, on a clock starting at ``start``.

        Parameters
        ----------
        cfg : SiteConfig
        start : datetime
            Simulated start (aware).
        speed : float or None
            Simulated seconds per wall second; None for a manual clock (:meth:`advance`).
        with_data : bool
            Load/PV realizations and sampled EV arrivals (False: devices only).
        seed : int
            Seed of the EV arrivals.
        step_s : float
            Plant step period [s, wall clock].
        data_dir : Path, optional
            The data folder (default :func:`evdispatch.controller.paths.data_dir`).
        """
        clock = SimClock(speed=speed, start=start)
        day = start.astimezone(cfg.tz).date()
        profiles = sessions = None
        if with_data:
            profiles, sessions = load_realizations(cfg, day, seed, data_dir=data_dir)
        return cls(cfg, clock, profiles, sessions, step_s=step_s)

    @property
    def day(self) -> dt.date:
        """The local day the clock started on."""
        return self.clock.start.astimezone(self.cfg.tz).date()

    @property
    def n_sessions(self) -> int:
        """EV visits planned over all stations."""
        return sum(len(s) for s in self.sessions.values())

    # ------------------------------------------------------------------ lifecycle

    async def start(self, *, plant: bool = True) -> None:
        """Start every server, then (with ``plant``) the plant (:meth:`start_plant`); stops
        what started on failure (e.g. ``OSError`` for a port in use).

        With ``plant=False`` the ports are open and the devices answer with their initial
        state (BESS at ``soc_init`` and 0 kW, no EV plugged, PMUs at 1 pu) until
        :meth:`start_plant`: a caller loads the day (:meth:`set_realizations`) meanwhile.
        """
        try:
            for s in self.servers:
                await s.start()
            for group in (self.bess, self.evcs, self.pmus):
                for s in group.values():
                    await s.start()
        except BaseException:
            await self.stop()
            raise
        if plant:
            self.start_plant()

    def start_plant(self) -> None:
        """Step the plant once now, then every ``step_s`` (unless the clock is manual)."""
        if self.clock.manual:
            self.plant.step(0.0, step_devices=False)
        elif self._task is None:
            self._task = asyncio.create_task(self.plant.run(self.step_s), name="plant")

    def set_realizations(self, profiles: Profiles | None,
                         sessions: Mapping[str, Sequence] | None = None) -> None:
        """Give the twin the day's load/PV profiles and EV visits (before :meth:`start_plant`;
        visits of a station without a simulator are ignored)."""
        self.profiles = profiles
        self.plant.profiles = profiles
        for sid, visits in (sessions or {}).items():
            sim = self.evcs.get(sid)
            if sim is None:
                continue
            for v in visits:
                sim.add_session(v)
            self.sessions[sid] = [*self.sessions.get(sid, ()), *visits]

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

    async def __aenter__(self) -> SiteTwin:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    def advance(self, dt_s: float) -> None:
        """Lock-step (manual clock): move the clock by ``dt_s`` simulated seconds, then step
        the plant and every device over them."""
        if not self.clock.manual:
            raise RuntimeError("advance() needs a manual clock (SimClock(speed=None))")
        self.clock.advance(dt_s)
        self.plant.step(float(dt_s))

    # ------------------------------------------------------------------ reporting

    def endpoints(self) -> list[str]:
        """One line per device: id, protocol and address."""
        return [f"{dev.id} ({dev.driver}) on {dev.where()}" for dev in self.cfg.devices]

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
