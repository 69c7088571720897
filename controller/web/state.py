"""The JSON documents of the API, built from plain inputs (pure; no I/O, no web framework).

The live daemon (:mod:`.hub`) and a store (:mod:`.history`) both hand :func:`build_state` the
newest message of every device with its receive time, so the page cannot tell them apart.
Units are in every field name; times are ISO 8601 UTC; the GCP power is positive on import
and device powers follow the load convention (positive = consuming, a battery charging).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field
from typing import Any

from evdispatch.controller.realtime.slots import SlotGrid
from evdispatch.controller.realtime.snapshot import gcp_power_kw
from evdispatch.messages import BessMeasurement, DeviceKind, EvcsMeasurement, PmuMeasurement

API_VERSION = 1


def iso(t: dt.datetime | None) -> str | None:
    """ISO 8601 in UTC, or None."""
    return None if t is None else t.astimezone(dt.UTC).isoformat()


def num(x: Any) -> float | None:
    """A finite float or None (JSON has no NaN)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


@dataclass
class View:
    """What one state document is made of (the daemon's live view or a store's last rows).

    Attributes
    ----------
    now : datetime
        The source's clock (aware UTC).
    latest : dict of str to (message, datetime)
        Newest measurement per device and when it was received.
    health : dict of str to Health
        Newest ``health/<component>`` message per component.
    alive : dict of str to bool
        Liveliness token present per component (absent key: unknown).
    plan : PlanMessage or None
        The plan of the day in force.
    e_slot_kwh : float or None
        GCP energy measured so far in the current slot [kWh].
    cycle : dict or None
        The last cycle (see :func:`cycle_doc`).
    setpoints : dict of str to setpoint
        Last set-point sent per device (the envelope's).
    overrides : list of dict
        Active operator overrides.
    source : str
        ``daemon`` or ``store``.
    """

    now: dt.datetime
    latest: dict[str, tuple[Any, dt.datetime]] = field(default_factory=dict)
    health: dict[str, Any] = field(default_factory=dict)
    alive: dict[str, bool] = field(default_factory=dict)
    plan: Any = None
    e_slot_kwh: float | None = None
    cycle: dict | None = None
    setpoints: dict[str, Any] = field(default_factory=dict)
    overrides: list[dict] = field(default_factory=list)
    source: str = "daemon"


def cycle_doc(res, counters: dict | None = None, stats=None) -> dict:
    """The MPC's last decision as JSON: set-points per device, solve time, fallback."""
    sps = []
    for sp in res.setpoints:
        if hasattr(sp, "p_kw"):
            sps.append({"device": sp.device, "p_kw": num(sp.p_kw), "q_kvar": num(sp.q_kvar),
                        "valid_until": iso(sp.valid_until)})
        else:
            sps.append({"device": sp.device,
                        "limits_kw": {k: num(v) for k, v in sp.limits_kw.items()},
                        "valid_until": iso(sp.valid_until)})
    return {
        "ts": iso(res.t),
        "controller": res.controller,
        "status": stats.status if stats is not None else res.decision.status,
        "solve_s": num(res.solve_s),
        "fallback": res.fallback_reason is not None,
        "fallback_reason": res.fallback_reason,
        "p_ref_kw": num(res.inputs.p_ref_kw),
        "setpoints": sps,
        "excluded": dict(res.snapshot.excluded),
        "counters": dict(counters or {}),
    }


def _gcp_device(cfg) -> str | None:
    """The PMU at the slack bus (the GCP), chosen by the device's kind."""
    if cfg is None:
        return None
    slack = cfg.slack_bus.id
    return next((d.id for d in cfg.devices
                 if d.kind == DeviceKind.PMU and getattr(d, "bus", None) == slack), None)


#: The kind of a device known only by its measurements (a store read without its site).
_KIND_OF_MESSAGE = {BessMeasurement: DeviceKind.BESS, EvcsMeasurement: DeviceKind.EVCS,
                    PmuMeasurement: DeviceKind.PMU}


def _devices(cfg, view: View) -> list[tuple[str, str, DeviceKind | None]]:
    """(id, driver, kind) of every configured device, else of every device seen."""
    if cfg is not None:
        return [(d.id, d.driver, d.kind) for d in cfg.devices]
    out = []
    for dev, (m, _) in sorted(view.latest.items()):
        kind = _KIND_OF_MESSAGE.get(type(m))
        out.append((dev, str(kind) if kind is not None else "unknown", kind))
    return out


def plan_doc(plan) -> dict | None:
    """A plan as JSON: slot starts and the stepped 5-min GCP power [kW]."""
    if plan is None:
        return None
    n = len(plan.p_dp_kw)
    return {
        "day": plan.day.isoformat(),
        "t0": iso(plan.t0),
        "dt_s": float(plan.dt_s),
        "slots": n,
        "status": plan.status,
        "p_plan_kw": [num(x) for x in plan.p_dp_kw],
        # the scenario band (empty for a plan that does not carry one)
        "p_band_lo_kw": [num(x) for x in plan.p_lo_kw],
        "p_band_hi_kw": [num(x) for x in plan.p_hi_kw],
        "p_bess_plan_kw": {k: [num(x) for x in v] for k, v in plan.p_bess_kw.items()},
        "p_evcs_plan_kw": {k: [num(x) for x in v] for k, v in plan.p_evcs_kw.items()},
    }


def soc_plan(plan, bess) -> list[float] | None:
    """The SoC trajectory of one BESS implied by the plan's mean schedule (load convention:
    charging raises the SoC), from ``soc_init``; None without a schedule for it."""
    sched = plan.p_bess_kw.get(bess.id) if plan is not None else None
    if not sched:
        return None
    soc = [float(bess.soc_init)]
    for p_kw in sched:
        soc.append(soc[-1] + float(p_kw) * plan.dt_s / 3600.0 / float(bess.e_kwh))
    return soc


def build_state(cfg, view: View, seq: int) -> dict:
    """The ``/api/v1/state`` document (also every ``state`` event of the stream)."""
    now = view.now
    stale_after_s = cfg.realtime.stale_after_s if cfg is not None else 5.0
    period_s = cfg.realtime.period_s if cfg is not None else 30.0
    gcp_dev = _gcp_device(cfg)
    if gcp_dev is None:
        gcp_dev = next((d for d, (m, _) in view.latest.items()
                        if isinstance(m, PmuMeasurement) and len(m.phasors) >= 2), None)
    gcp = {"device": gcp_dev, "p_kw": None, "q_kvar": None, "ts": None, "age_s": None}
    if gcp_dev in view.latest:
        m, received = view.latest[gcp_dev]
        pq = gcp_power_kw(m)
        if pq is not None:
            gcp.update(p_kw=num(pq[0]), q_kvar=num(pq[1]), ts=iso(m.measured_at or m.ts),
                       age_s=num((now - received).total_seconds()))
    plan = view.plan
    slot = None
    if plan is not None:
        grid = SlotGrid.of_plan(plan)
        k = grid.slot(now)
        if k is not None:
            start = grid.start(k)
            p_plan = float(plan.p_dp_kw[k])
            elapsed = (now - start).total_seconds()
            slot = {"index": k, "start": iso(start), "dt_s": float(plan.dt_s),
                    "p_plan_kw": num(p_plan), "e_plan_kwh": num(p_plan * plan.dt_s / 3600.0),
                    "e_plan_so_far_kwh": num(p_plan * elapsed / 3600.0),
                    "e_measured_kwh": num(view.e_slot_kwh),
                    "t_left_s": num(plan.dt_s - elapsed)}
    devices, bess_docs, plugs = [], [], []
    for dev, driver, kind in _devices(cfg, view):
        item = view.latest.get(dev)
        msg, received = item if item is not None else (None, None)
        age = None if received is None else (now - received).total_seconds()
        h = view.health.get(dev)
        sp = view.setpoints.get(dev)
        valid = None if msg is None else bool(msg.valid)
        devices.append({
            "id": dev, "driver": driver, "alive": view.alive.get(dev),
            "age_s": num(age), "valid": valid,
            "stale": msg is None or age > stale_after_s,
            "health": h.status if h is not None else None,
            "health_detail": h.detail if h is not None else "",
            "restarts": int(h.counters.get("restarts", 0)) if h is not None else None,
            "reconnects": int(h.counters.get("reconnects", 0)) if h is not None else None,
            # The device runs on its own fail-safe once the last set-point has lapsed.
            "fail_safe": sp is not None and sp.valid_until < now,
            "ts": iso(msg.ts) if msg is not None else None,
        })
        if kind == DeviceKind.BESS:
            res = _resource(cfg, dev)
            traj = soc_plan(plan, res) if res is not None else None
            k = slot["index"] if slot else None
            bess_docs.append({
                "id": dev,
                "p_kw": num(getattr(msg, "p_kw", None)),
                "q_kvar": num(getattr(msg, "q_kvar", None)),
                "soc": num(getattr(msg, "soc", None)),
                "soc_min": num(res.soc_min) if res is not None else None,
                "soc_max": num(res.soc_max) if res is not None else None,
                "soc_plan": num(traj[k]) if traj is not None and k is not None else None,
                "e_kwh": num(res.e_kwh) if res is not None else None,
                "s_kva": num(res.s_kva) if res is not None else None,
                "p_charge_max_kw": num(getattr(msg, "p_charge_max_kw", None)),
                "p_discharge_max_kw": num(getattr(msg, "p_discharge_max_kw", None)),
                "p_setpoint_kw": num(getattr(sp, "p_kw", None)),
                "stale": devices[-1]["stale"],
            })
        if kind == DeviceKind.EVCS:
            res = _resource(cfg, dev)
            rating = {p.id: p.p_max_kw for p in res.plugs} if res is not None else {}
            states = {p.plug: p for p in msg.plugs} if msg is not None else {}
            for plug in (list(rating) or list(states)):
                s = states.get(plug)
                plugs.append({
                    "station": dev, "plug": plug,
                    "status": s.status if s is not None else None,
                    "p_kw": num(s.p_kw) if s is not None else None,
                    "limit_kw": num(s.limit_kw) if s is not None else None,
                    "p_max_kw": num(rating.get(plug)),
                    "soc": num(s.soc) if s is not None else None,
                    "soc_target": num(s.soc_target) if s is not None else None,
                    "departure": iso(s.departure) if s is not None else None,
                    "session_id": s.session_id if s is not None else None,
                    "e_delivered_kwh": num(s.e_delivered_kwh) if s is not None else None,
                    "stale": devices[-1]["stale"],
                })
    last_ts = view.cycle["ts"] if view.cycle else None
    cycle_age = None
    if last_ts is not None:
        cycle_age = (now - dt.datetime.fromisoformat(last_ts)).total_seconds()
    return {
        "v": API_VERSION,
        "ts": iso(now),
        "seq": int(seq),
        "source": view.source,
        "site": cfg.site.id if cfg is not None else (plan.site if plan is not None else None),
        "timezone": cfg.site.timezone if cfg is not None else "UTC",
        "period_s": float(period_s),
        "stale_after_s": float(stale_after_s),
        "gcp": gcp,
        "plan": None if plan is None else {"day": plan.day.isoformat(),
                                           "slots": len(plan.p_dp_kw)},
        "slot": slot,
        "cycle": view.cycle,
        "cycle_age_s": num(cycle_age),
        "bess": bess_docs,
        "plugs": plugs,
        "devices": devices,
        "overrides": list(view.overrides),
    }


def _resource(cfg, dev: str):
    if cfg is None:
        return None
    try:
        return cfg.resource(dev)
    except KeyError:
        return None
