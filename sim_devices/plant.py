"""The ELL grid twin: realization profiles + simulated device powers -> load flow -> phasors.

At every :meth:`Plant.step` the plant

1. advances the device simulators' physics (``sim.step(dt_s)``; BESS converters, chargers),
2. builds the per-bus injections in LOAD convention,
   ``p_node = p_load - p_pv + p_evcs + p_bess`` (and likewise q), from the realization
   profiles of the uncontrollable resources at ``clock.now()`` and the devices' ``p_kw`` /
   ``q_kvar``,
3. solves our Newton-Raphson load flow (:func:`evdispatch.physics.loadflow.solve`, warm-started
   from the previous step) and keeps the result as :attr:`Plant.state`,
4. hands every attached PMU simulator the true phasors of its bus (voltage; for a PMU with a
   current channel the GCP current at the slack bus, else the current entering the first
   branch that starts at its bus).

Profiles come as arrays (:class:`Profiles`); the HIL makes them for a date of the data sets
(:func:`evdispatch.controller.hil.realization.load_profiles`).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from evdispatch.errors import DataError
from evdispatch.physics import loadflow
from evdispatch.physics.network import Network, build_network

if TYPE_CHECKING:
    import pandas as pd

log = logging.getLogger(__name__)

SQRT3 = math.sqrt(3.0)

# --------------------------------------------------------------------------- profiles


class Profiles:
    """Realization profiles of the uncontrollable resources (piecewise linear in time).

    Parameters
    ----------
    times : DatetimeIndex or sequence of aware instants
        Sample instants, tz-aware, increasing.
    p_load_kw, q_load_kvar : dict of str to array, optional
        Per load id, (T,) consumption [kW], [kvar] (load convention).
    p_pv_kw : dict of str to array, optional
        Per PV id, (T,) AC generation >= 0 [kW] (the plant applies the minus sign).

    Attributes
    ----------
    t_ns : ndarray of int64, (T,)
        The instants as UTC epoch nanoseconds (what the plant interpolates on).
    times : DatetimeIndex
        The instants, tz-aware UTC (built on first use: pandas is not needed to run).

    Before the first and after the last sample the edge values hold.
    :meth:`from_epoch_ns` builds profiles without pandas (a cached day).
    """

    def __init__(self, times, p_load_kw=None, q_load_kvar=None, p_pv_kw=None):
        import pandas as pd

        idx = pd.DatetimeIndex(times)
        if idx.tz is None:
            raise DataError("Profiles.times must be tz-aware (UTC)")
        self._init(idx.tz_convert("UTC").as_unit("ns").asi8, p_load_kw, q_load_kvar, p_pv_kw)

    @classmethod
    def from_epoch_ns(cls, t_ns, p_load_kw=None, q_load_kvar=None, p_pv_kw=None) -> Profiles:
        """Profiles on instants given as UTC epoch nanoseconds (int64), without pandas."""
        obj = cls.__new__(cls)
        obj._init(np.asarray(t_ns, dtype=np.int64), p_load_kw, q_load_kvar, p_pv_kw)
        return obj

    def _init(self, t_ns, p_load_kw, q_load_kvar, p_pv_kw) -> None:
        self.t_ns = np.array(t_ns, dtype=np.int64).reshape(-1)
        self._t_s = self.t_ns / 1e9
        self._times = None
        n = len(self.t_ns)
        for name, d in (("p_load_kw", p_load_kw), ("q_load_kvar", q_load_kvar),
                        ("p_pv_kw", p_pv_kw)):
            out = {}
            for rid, arr in (d or {}).items():
                a = np.asarray(arr, dtype=float)
                if a.shape != (n,):
                    raise DataError(f"Profiles.{name}[{rid}] has shape {a.shape}, times {n}")
                out[rid] = a
            setattr(self, name, out)

    @property
    def times(self) -> pd.DatetimeIndex:
        if self._times is None:
            import pandas as pd

            self._times = pd.DatetimeIndex(pd.to_datetime(self.t_ns, unit="ns", utc=True))
        return self._times

    def shifted(self, days: int) -> Profiles:
        """The same values ``days`` x 24 h later (a stand-in day moved onto another)."""
        return Profiles.from_epoch_ns(self.t_ns + int(days) * 86_400 * 10**9, self.p_load_kw,
                                      self.q_load_kvar, self.p_pv_kw)

    def at(self, t: dt.datetime) -> tuple[dict[str, float], dict[str, float], dict[str, float]]:
        """Values at instant ``t`` (aware): (p_load_kw, q_load_kvar, p_pv_kw) per id."""
        x = t.timestamp()

        def f(d):
            return {k: float(np.interp(x, self._t_s, v)) for k, v in d.items()}

        return f(self.p_load_kw), f(self.q_load_kvar), f(self.p_pv_kw)


# --------------------------------------------------------------------------- a plant that is not the model


@dataclass(frozen=True)
class PlantModel:
    """A plant's own grid where it differs from the site file's (``hil --plant-mismatch``).

    Attributes
    ----------
    net : Network
        Built by :func:`evdispatch.physics.network.build_network` from the perturbed lines
        and transformers.
    load_q_scale : dict of str to float
        Per load id, the factor on its reactive power (its power factor moved).
    factors : dict
        What was drawn, for the report: ``pct``, ``seed`` and per element its factors.
    """

    net: Network
    load_q_scale: dict
    factors: dict


def perturbed_network(cfg, pct: float, seed: int = 0) -> PlantModel:
    """The site's grid with every line's R and X, every transformer's short-circuit
    impedance (``vk_pct``, ``vkr_pct``) and every load's reactive power (as ``tan phi``) each
    scaled by its own factor drawn uniformly within +-``pct`` % (``seed``)."""
    if not 0 <= pct < 100:
        raise ValueError(f"pct must be in [0, 100), got {pct}")
    rng = np.random.default_rng(seed)

    def factor() -> float:
        return float(1.0 + rng.uniform(-pct, pct) / 100.0)

    grid = cfg.grid
    lines, trafos, drawn = [], [], {"pct": pct, "seed": seed, "lines": {},
                                    "transformers": {}, "loads_q": {}}
    for ln in grid.lines:
        fr, fx = factor(), factor()
        lines.append(ln.model_copy(update={"r_ohm_per_km": ln.r_ohm_per_km * fr,
                                           "x_ohm_per_km": ln.x_ohm_per_km * fx}))
        drawn["lines"][ln.id] = {"r": round(fr, 4), "x": round(fx, 4)}
    for tr in grid.transformers or []:
        fz, fr = factor(), factor()
        vk = tr.vk_pct * fz
        vkr = min(tr.vkr_pct * fr, 0.99 * vk)  # the resistance stays below the impedance
        trafos.append(tr.model_copy(update={"vk_pct": vk, "vkr_pct": vkr}))
        drawn["transformers"][tr.id] = {"vk": round(fz, 4), "vkr": round(vkr / tr.vkr_pct, 4)}
    q_scale = {}
    for ld in cfg.resources.loads:
        q_scale[ld.id] = factor()
        drawn["loads_q"][ld.id] = round(q_scale[ld.id], 4)
    new = cfg.model_copy(update={"grid": grid.model_copy(
        update={"lines": lines, "transformers": trafos})})
    return PlantModel(build_network(new), q_scale, drawn)


# --------------------------------------------------------------------------- plant


@dataclass(frozen=True)
class PlantState:
    """The true state of the grid twin after one step.

    Attributes
    ----------
    t : datetime
        Simulated instant (aware UTC).
    bus_ids : list of str
    v : ndarray of complex, (n_bus,)
        Bus voltages [pu].
    p_kw, q_kvar : ndarray, (n_bus,)
        Injections solved, load convention [kW], [kvar].
    p_gcp_kw, q_gcp_kvar : float
        GCP power, import > 0 [kW], [kvar].
    losses_kw : float
    i_a : ndarray, (n_branch,)
        Branch current magnitudes [A].
    converged : bool
    parts_kw : dict of str to float
        Active power per resource id, load convention (loads > 0, PV < 0, devices as read).
    """

    t: dt.datetime
    bus_ids: list[str]
    v: np.ndarray
    p_kw: np.ndarray
    q_kvar: np.ndarray
    p_gcp_kw: float
    q_gcp_kvar: float
    losses_kw: float
    i_a: np.ndarray
    converged: bool
    parts_kw: dict[str, float]


class Plant:
    """Grid twin of a site: profiles + device simulators -> load flow -> PMU phasors.

    Parameters
    ----------
    cfg : SiteConfig
    clock : SimClock
    profiles : Profiles, optional
        Realizations of the loads and PV (none: those resources at 0).
    devices : mapping of str to simulator, optional
        Resource id (``resources.bess`` / ``resources.evcs``) -> simulator with ``p_kw``,
        ``q_kvar`` and ``step(dt_s)``.
    pmus : iterable of PmuSimulator, optional
        Simulators fed with the phasors of their bus (``bus_id``).
    net : Network or PlantModel, optional
        Default ``build_network(cfg)``; a :class:`PlantModel` also moves the loads' reactive
        power.
    f_hz : float, optional
        System frequency streamed to the PMUs (default the config's nominal).

    Attributes
    ----------
    state : PlantState or None
        Result of the last step.
    counters : dict
        ``steps``, ``not_converged``.
    """

    def __init__(self, cfg, clock, profiles: Profiles | None = None, *,
                 devices: Mapping[str, Any] | None = None, pmus=(), net: Network | None = None,
                 f_hz: float | None = None):
        self.cfg = cfg
        self.clock = clock
        self.profiles = profiles
        self.load_q_scale: dict[str, float] = {}
        if isinstance(net, PlantModel):
            self.load_q_scale = dict(net.load_q_scale)
            net = net.net
        self.net = net if net is not None else build_network(cfg)
        self.f_hz = float(f_hz if f_hz is not None else cfg.grid.f_hz)
        self.rocof_hz_s = 0.0
        res = cfg.resources
        self._load_bus = {ld.id: self.net.bus_index(ld.bus) for ld in res.loads}
        self._pv_bus = {pv.id: self.net.bus_index(pv.bus) for pv in res.pv}
        self._device_bus = {r.id: self.net.bus_index(r.bus) for r in [*res.bess, *res.evcs]}
        self.devices: dict[str, Any] = {}
        for rid, sim in (devices or {}).items():
            self.attach(rid, sim)
        self.pmus: list[Any] = []
        for pmu in pmus:
            self.attach_pmu(pmu)
        self.state: PlantState | None = None
        self.counters = {"steps": 0, "not_converged": 0}
        self._v: np.ndarray | None = None
        self._last_elapsed: float | None = None

    def attach(self, resource_id: str, sim: Any) -> None:
        """Add a device simulator for a BESS or EVCS resource of the config."""
        if resource_id not in self._device_bus:
            known = ", ".join(sorted(self._device_bus)) or "none"
            raise KeyError(f"no bess/evcs resource {resource_id!r} (known: {known})")
        self.devices[resource_id] = sim

    def attach_pmu(self, pmu: Any) -> None:
        """Add a PMU simulator (its ``bus_id`` must be a bus of the grid)."""
        self.net.bus_index(pmu.bus_id)
        self.pmus.append(pmu)

    # ------------------------------------------------------------------ physics

    def injections(self, t: dt.datetime) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """Per-bus injections at ``t`` (load convention) and the active power per resource.

        Returns
        -------
        p_kw, q_kvar : ndarray, (n_bus,)
        parts_kw : dict of str to float
        """
        n = self.net.n_bus
        p, q = np.zeros(n), np.zeros(n)
        parts: dict[str, float] = {}
        if self.profiles is not None:
            pl, ql, ppv = self.profiles.at(t)
            for rid, i in self._load_bus.items():
                p[i] += pl.get(rid, 0.0)
                q[i] += ql.get(rid, 0.0) * self.load_q_scale.get(rid, 1.0)
                parts[rid] = pl.get(rid, 0.0)
            for rid, i in self._pv_bus.items():
                p[i] -= ppv.get(rid, 0.0)
                parts[rid] = -ppv.get(rid, 0.0)
        for rid, sim in self.devices.items():
            i = self._device_bus[rid]
            pk, qk = float(sim.p_kw), float(sim.q_kvar)
            p[i] += pk
            q[i] += qk
            parts[rid] = pk
        return p, q, parts

    def step(self, dt_s: float, step_devices: bool = True,
             at: dt.datetime | None = None) -> PlantState:
        """Advance the devices by ``dt_s`` simulated seconds, then solve the load flow at
        ``clock.now()`` (or ``at``) and update the PMUs.

        Parameters
        ----------
        dt_s : float
            Simulated time since the previous step [s].
        step_devices : bool
            Call ``step(dt_s)`` of every attached device simulator first.
        at : datetime, optional
            The instant of the step (aware) when the caller steps on a grid of simulated
            time and the clock has already moved a little past it.
        """
        if step_devices and dt_s > 0:
            for sim in self.devices.values():
                sim.step(dt_s)
        t = self.clock.now() if at is None else at
        p, q, parts = self.injections(t)
        res = loadflow.solve(self.net, p, q, v0=self._v)
        converged = bool(res.converged)
        if converged:
            self._v = res.v
        else:
            self.counters["not_converged"] += 1
            log.warning("plant: load flow did not converge at %s (mismatch %.3g kVA)",
                        t.isoformat(), float(res.max_mismatch_kva))
        self.counters["steps"] += 1
        self.state = PlantState(
            t=t, bus_ids=list(self.net.bus_ids), v=np.asarray(res.v), p_kw=p, q_kvar=q,
            p_gcp_kw=float(res.p_gcp_kw), q_gcp_kvar=float(res.q_gcp_kvar),
            losses_kw=float(res.losses_kw), i_a=np.asarray(res.i_a), converged=converged,
            parts_kw=parts,
        )
        if converged:
            self._update_pmus(self.state)
        return self.state

    def gcp_current_a(self, state: PlantState) -> complex:
        """Phase current drawn at the GCP from the upstream grid [A] (complex)."""
        i = self.net.slack
        v_ln = state.v[i] * self.net.bus_kv[i] * 1e3 / SQRT3
        s_va = (state.p_gcp_kw + 1j * state.q_gcp_kvar) * 1e3
        return complex(np.conj(s_va / (3.0 * v_ln)))

    def branch_current_a(self, state: PlantState, bus_id: str) -> complex | None:
        """Current entering the first branch starting at ``bus_id`` [A], or None."""
        i = self.net.bus_index(bus_id)
        hits = np.flatnonzero(self.net.branch_from == i)
        if len(hits) == 0:
            return None
        b = int(hits[0])
        i_pu = loadflow.branch_currents_pu(self.net, state.v)[b]
        return complex(i_pu * self.net.i_base_a[b])

    def _update_pmus(self, state: PlantState) -> None:
        for pmu in self.pmus:
            k = self.net.bus_index(pmu.bus_id)
            v = state.v[k]
            i_c = None
            if len(pmu.config.pmus[0].phasors) > 1:
                i_c = self.gcp_current_a(state) if k == self.net.slack else \
                    self.branch_current_a(state, pmu.bus_id)
            pmu.set_state(abs(v), float(np.angle(v)), f_hz=self.f_hz,
                          rocof_hz_s=self.rocof_hz_s,
                          i_a=abs(i_c) if i_c is not None else None,
                          i_angle_rad=float(np.angle(i_c)) if i_c is not None else None)

    async def run(self, period_s: float = 0.1) -> None:
        """Step every ``period_s`` wall seconds with the simulated time elapsed, until
        cancelled."""
        last = self.clock.elapsed_s()
        self.step(0.0, step_devices=False)
        while True:
            await asyncio.sleep(period_s)
            now = self.clock.elapsed_s()
            try:
                self.step(now - last)
            except Exception:  # a bad step must not end the simulation
                log.exception("plant step failed")
            last = now
