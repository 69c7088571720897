"""The site twin: every device simulator of a site config and the plant stepping them.

:class:`SiteTwin` starts, on the addresses of the config's ``devices``, one simulator per
device speaking its real protocol -- BESS converters (Modbus TCP servers), charging stations
(CAN nodes, reached through socketcand TCP servers shared per host:port), PMUs (IEEE C37.118
TCP servers) -- and the plant (the grid twin) that steps their physics and solves the load
flow, so that the PMUs stream the true phasors. Drivers connect to it as to the site.

It is used by ``evdispatch sim`` (real time or accelerated), by hardware-in-the-loop runs and
by tests. With a manual clock (``SimClock(speed=None)``) the plant does not run by itself:
:meth:`SiteTwin.advance` moves the clock and steps the plant in lock-step.

The twin takes a day's realizations (load and PV profiles, EV sessions) as given: the
controller's HIL package makes them from the data sets and the fitted models
(:mod:`evdispatch.controller.hil.realization`); the simulators never read either.

``evdispatch sim`` opens the ports first (``start(plant=False)``: the devices answer with
their initial state), loads the day in a worker thread, then starts the plant
(:meth:`SiteTwin.set_realizations`, :meth:`SiteTwin.start_plant`).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from evdispatch.clock import SimClock
from evdispatch.drivers import simulator_class
from evdispatch.messages import DeviceKind
from evdispatch.sim_devices.bess import BessSim
from evdispatch.sim_devices.context import SimContext
from evdispatch.sim_devices.ev_session import StationPhysics
from evdispatch.sim_devices.plant import (
    Plant,
    Profiles,
)
from evdispatch.sim_devices.pmu import PmuSimulator

if TYPE_CHECKING:
    from evdispatch.controller.config import SiteConfig

__all__ = ["SiteTwin"]

log = logging.getLogger(__name__)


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
    net : PlantNetwork or Network, optional
        The plant's own grid (:func:`~evdispatch.sim_devices.plant.perturbed_network`);
        default the site file's.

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
                 lockstep_tx_period_s: float = 0.2, net=None):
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
                           pmus=list(self.pmus.values()), net=net)
        self._task: asyncio.Task | None = None

    @classmethod
    def for_day(cls, cfg: SiteConfig, start: dt.datetime, profiles: Profiles | None = None,
                sessions: Mapping[str, Sequence] | None = None, *,
                speed: float | None = 1.0, step_s: float = 0.1) -> SiteTwin:
        """The twin of the local day of ``start``, on a clock starting at ``start``
        (``speed`` simulated seconds per wall second; None for a manual clock, :meth:`advance`),
        with the day's realizations (``evdispatch.controller.hil.realization`` makes them)."""
        return cls(cfg, SimClock(speed=speed, start=start), profiles, sessions, step_s=step_s)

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
