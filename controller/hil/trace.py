"""What a HIL case records: the plant's truth at every step and every EV that left.

:class:`CaseTrace` is filled by the lock-step run (:mod:`~evdispatch.controller.hil.lockstep`)
and by the twin child of a ``--speed`` run (:mod:`~evdispatch.controller.hil.processes`),
with the same two functions, and has one JSON form (:meth:`CaseTrace.to_json`).
"""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np

from evdispatch.sim_devices.site import SiteTwin

#: An EV counts as "stayed long enough" when its stay is at least 1.5x the time its energy
#: needs at its own maximum power, plus 5 min (plug-in preparation and actuation lag).
STAY_MARGIN, STAY_EXTRA_H = 1.5, 5.0 / 60.0


@dataclasses.dataclass
class CaseTrace:
    """Everything recorded of one case (plant truth, EVs, solver)."""

    name: str
    t: list = dataclasses.field(default_factory=list)
    p_gcp_kw: list = dataclasses.field(default_factory=list)
    v_min_pu: list = dataclasses.field(default_factory=list)
    v_max_pu: list = dataclasses.field(default_factory=list)
    loading_pct: list = dataclasses.field(default_factory=list)
    soc: dict = dataclasses.field(default_factory=dict)  # BESS id -> list
    evs: list = dataclasses.field(default_factory=list)  # one dict per departed EV
    solve_ms: list = dataclasses.field(default_factory=list)
    fallbacks: int = 0
    cycles: int = 0
    barrier_timeouts: int = 0
    wall_s: float = 0.0
    #: Separate-process runs: child pids and exit codes, the daemon's events, plant extras.
    procs: dict = dataclasses.field(default_factory=dict)
    extra: dict = dataclasses.field(default_factory=dict)
    #: Per plug with an EV on it: when that EV first drew power (``station/plug``).
    started: dict = dataclasses.field(default_factory=dict)

    #: The plant-truth fields of the JSON form, written by a twin child and by the report.
    SERIES = ("p_gcp_kw", "v_min_pu", "v_max_pu", "loading_pct", "soc", "evs", "solve_ms")

    def to_json(self) -> dict:
        """The trace's one JSON form (aware ISO times): ``traces.json`` of a report and the
        file a twin child hands the runner."""
        return {"t": [x.isoformat() for x in self.t],
                **{k: getattr(self, k) for k in self.SERIES}}

    def take_json(self, data: dict) -> None:
        """Fill the plant-truth fields from :meth:`to_json`'s form."""
        self.t = [dt.datetime.fromisoformat(x) for x in data["t"]]
        for k in self.SERIES:
            if k in data:
                setattr(self, k, data[k])


def record_departures(twin: SiteTwin, t_next: dt.datetime, trace: CaseTrace) -> None:
    for sid, sim in twin.evcs.items():
        for p in sim.plugs:
            s = p.session
            if s is not None and t_next >= s.departure:
                stay_h = (s.departure - p.connected_at).total_seconds() / 3600.0
                need_h = (s.soc_target - s.soc_arrival) * s.e_kwh / max(
                    min(s.p_max_kw, p.p_max_kw), 1e-6)
                trace.evs.append({
                    "station": sid, "plug": p.plug_id,
                    "arrival": p.connected_at.isoformat(), "departure": s.departure.isoformat(),
                    "soc_arrival": s.soc_arrival, "soc_target": s.soc_target,
                    "soc_departure": float(p.soc),
                    "miss_pp": 100.0 * max(0.0, s.soc_target - float(p.soc)),
                    "long_enough": bool(stay_h >= STAY_MARGIN * need_h + STAY_EXTRA_H),
                    "start_delay_min": _start_delay_min(trace, sid, p),
                })


def _start_delay_min(trace: CaseTrace, sid: str, plug) -> float | None:
    """Minutes from the EV's plug-in to its first draw (None: it never drew power)."""
    first = trace.started.pop(f"{sid}/{plug.plug_id}", None)
    if first is None or first < plug.connected_at:
        return None
    return round((first - plug.connected_at).total_seconds() / 60.0, 2)


def sample(twin: SiteTwin, trace: CaseTrace, ampacity_a: np.ndarray) -> None:
    st = twin.plant.state
    for sid, sim in twin.evcs.items():
        for p in sim.plugs:
            key = f"{sid}/{p.plug_id}"
            if p.session is not None and p.p_kw > 1e-3 and key not in trace.started:
                trace.started[key] = st.t
    v = np.abs(st.v)
    trace.t.append(st.t)
    trace.p_gcp_kw.append(float(st.p_gcp_kw))
    trace.v_min_pu.append(float(v.min()))
    trace.v_max_pu.append(float(v.max()))
    trace.loading_pct.append(float(np.max(np.asarray(st.i_a) / ampacity_a) * 100.0))
    for bid, sim in twin.bess.items():
        trace.soc.setdefault(bid, []).append(float(sim.soc))
