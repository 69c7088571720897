"""The operator's overrides: named, time-limited set-points that lapse by themselves.

An override is a request, like the MPC's: :meth:`OverrideBook.apply` hands it to the cycle's
:class:`~evdispatch.controller.realtime.envelope.SafetyEnvelope`, right after each cycle (so
the override has the last word over the MPC's set-point of that cycle) and once when it is
posted, so it reaches the device within a cycle and every clamp of the envelope holds.
Kinds:

- ``bess``: a BESS active power ``p_kw`` (load convention: > 0 charges);
- ``plug``: a maximum ``p_max_kw`` for one EV plug (the MPC's limit, capped);
- ``mode``: ``safe`` (every BESS 0 kW, every EV limit 0 kW), ``hold`` (the BESS follow the
  plan's residual by the fallback rule, EVs keep the MPC's limits) or ``auto`` (ends the
  active mode override).

Every change (posted, ended, lapsed) is recorded as an event with the token's name.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import itertools
import math
from dataclasses import dataclass
from typing import Any

#: Longest TTL an override may ask for [s] (longer is an error, not a silent cap).
TTL_MAX_S = 86400.0
MODES = ("auto", "hold", "safe")


class InputError(ValueError):
    """A bad request field: the API answers 400 naming ``field``."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass
class Override:
    """One active override."""

    id: int
    kind: str  # bess | plug | mode
    device: str | None
    plug: str | None
    p_kw: float | None
    mode: str | None
    created: dt.datetime
    until: dt.datetime
    by: str
    reason: str = ""

    def doc(self, now: dt.datetime) -> dict:
        return {"id": self.id, "kind": self.kind, "device": self.device, "plug": self.plug,
                "p_kw": self.p_kw, "mode": self.mode, "created": self.created.isoformat(),
                "until": self.until.isoformat(),
                "ttl_left_s": max(0.0, (self.until - now).total_seconds()), "by": self.by,
                "reason": self.reason}

    def describe(self) -> str:
        if self.kind == "bess":
            what = f"{self.device} p_kw={self.p_kw:g}"
        elif self.kind == "plug":
            what = f"{self.device}/{self.plug} p_max_kw={self.p_kw:g}"
        else:
            what = f"mode {self.mode}"
        return f"override #{self.id} {what} until {self.until.isoformat()}"


def _number(body: dict, name: str) -> float:
    v = body.get(name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(name, "expected a finite number")
    return float(v)


def parse_override(cfg, body: Any) -> dict:
    """Validate a ``POST /api/v1/overrides`` body against the site (field-named errors).

    Returns the fields of an :class:`Override` (``kind``, ``device``, ``plug``, ``p_kw``,
    ``mode``, ``ttl_s``, ``reason``).
    """
    if not isinstance(body, dict):
        raise InputError("body", "expected a JSON object")
    known = {"kind", "device", "plug", "p_kw", "p_max_kw", "mode", "ttl_s", "reason"}
    extra = sorted(set(body) - known)
    if extra:
        raise InputError(extra[0], "unknown field")
    kind = body.get("kind")
    if kind not in ("bess", "plug", "mode"):
        raise InputError("kind", "expected 'bess', 'plug' or 'mode'")
    ttl_s = _number(body, "ttl_s")
    if not 0.0 < ttl_s <= TTL_MAX_S:
        raise InputError("ttl_s", f"must be > 0 and <= {TTL_MAX_S:g} s")
    reason = body.get("reason", "")
    if not isinstance(reason, str) or len(reason) > 200:
        raise InputError("reason", "expected a text of at most 200 characters")
    out = {"kind": kind, "device": None, "plug": None, "p_kw": None, "mode": None,
           "ttl_s": ttl_s, "reason": reason}
    if kind == "mode":
        mode = body.get("mode")
        if mode not in MODES:
            raise InputError("mode", f"expected one of {', '.join(MODES)}")
        out["mode"] = mode
        return out
    device = body.get("device")
    if kind == "bess":
        bess = {b.id: b for b in cfg.resources.bess}
        if device not in bess:
            raise InputError("device", f"not a BESS of the site ({', '.join(bess) or 'none'})")
        p_kw = _number(body, "p_kw")
        s = float(bess[device].s_kva)
        if abs(p_kw) > s:
            raise InputError("p_kw", f"beyond the converter's rating +-{s:g} kW")
        out.update(device=device, p_kw=p_kw)
        return out
    evcs = {e.id: e for e in cfg.resources.evcs}
    if device not in evcs:
        raise InputError("device", f"not an EV station of the site ({', '.join(evcs) or 'none'})")
    plugs = {p.id: p for p in evcs[device].plugs}
    plug = body.get("plug")
    if plug not in plugs:
        raise InputError("plug", f"not a plug of {device} ({', '.join(plugs)})")
    p_max = _number(body, "p_max_kw")
    if not 0.0 <= p_max <= float(plugs[plug].p_max_kw):
        raise InputError("p_max_kw", f"must be in [0, {plugs[plug].p_max_kw:g}] kW")
    out.update(device=device, plug=plug, p_kw=p_max)
    return out


class OverrideBook:
    """The active overrides and their application through the envelope.

    Parameters
    ----------
    cfg : SiteConfig
    now : callable
        The daemon's clock (aware UTC): TTLs run on it, so they lapse in simulated time too.
    record_event : callable
        ``record_event(kind, component, reason)`` (the store's event log).
    """

    def __init__(self, cfg, now, record_event):
        self.cfg = cfg
        self.now = now
        self.record_event = record_event
        self._ids = itertools.count(1)
        self.active: dict[int, Override] = {}
        #: The MPC's last plug limits per station (the base a plug cap lowers; never the
        #: overrides' own output, so a cap that ends or rises lets the MPC's limit back).
        self.mpc_limits: dict[str, dict[str, float]] = {}

    def add(self, fields: dict, by: str) -> Override:
        now = self.now()
        if fields["kind"] == "mode":
            for o in [o for o in self.active.values() if o.kind == "mode"]:
                self.end(o.id, by, "replaced")
        ov = Override(next(self._ids), fields["kind"], fields["device"], fields["plug"],
                      fields["p_kw"], fields["mode"], now,
                      now + dt.timedelta(seconds=fields["ttl_s"]), by, fields["reason"])
        if ov.kind == "mode" and ov.mode == "auto":
            self.record_event("override", f"web:{by}", f"mode auto: the MPC is in control"
                              f"{' (' + ov.reason + ')' if ov.reason else ''}")
            return ov
        self.active[ov.id] = ov
        self.record_event("override", f"web:{by}", ov.describe()
                          + (f" ({ov.reason})" if ov.reason else ""))
        return ov

    def end(self, oid: int, by: str, why: str = "ended") -> Override | None:
        ov = self.active.pop(oid, None)
        if ov is not None:
            self.record_event("override", f"web:{by}", f"{ov.describe()} {why}")
        return ov

    def expire(self) -> list[Override]:
        """Drop the overrides whose TTL ran out (each recorded as lapsed)."""
        now = self.now()
        gone = [o for o in self.active.values() if o.until <= now]
        for o in gone:
            self.active.pop(o.id, None)
            self.record_event("override", f"web:{o.by}", f"{o.describe()} lapsed")
        return gone

    def docs(self) -> list[dict]:
        now = self.now()
        return [o.doc(now) for o in sorted(self.active.values(), key=lambda o: o.id)]

    def proposal(self, cycle, snapshot, inputs=None) -> tuple[dict, dict]:
        """The BESS set-points and plug limits the active overrides ask for (``safe``: every
        BESS at 0 kW and every plug at 0 kW, through the live clamps like any request)."""
        bess: dict[str, tuple[float, float]] = {}
        evcs: dict[str, dict[str, float]] = {}
        mode = next((o.mode for o in self.active.values() if o.kind == "mode"), None)
        if mode == "safe":
            return ({b.id: (0.0, 0.0) for b in self.cfg.resources.bess},
                    {e.id: {p.id: 0.0 for p in e.plugs} for e in self.cfg.resources.evcs})
        if mode == "hold":
            if inputs is None:
                inputs = cycle.inputs(snapshot)
            bess.update(cycle.fallback.solve(inputs).bess_kw)
        for o in self.active.values():
            if o.kind == "bess":
                bess[o.device] = (float(o.p_kw), 0.0)
        caps: dict[str, dict[str, float]] = {}
        for o in self.active.values():
            if o.kind == "plug":  # the lowest of the caps on one plug
                cap = caps.setdefault(o.device, {})
                cap[o.plug] = min(float(o.p_kw), cap.get(o.plug, math.inf))
        for station, cap in caps.items():
            base = self.mpc_limits.get(station, {})
            res = self.cfg.resource(station)
            limits = {}
            for p in res.plugs:
                v = base.get(p.id, float(p.p_max_kw))
                limits[p.id] = min(v, cap[p.id]) if p.id in cap else v
            evcs[station] = limits
        return bess, evcs

    def adjust(self, cycle, inputs, decision):
        """The cycle's decision with the active overrides in it (the cycle's hook before
        the envelope): their BESS set-points replace the controller's, a plug cap lowers the
        controller's limit, ``safe`` and ``hold`` replace what they name."""
        self.mpc_limits = {st: dict(lim) for st, lim in decision.evcs_kw.items()}
        self.expire()
        if not self.active:
            return decision
        bess, evcs = self.proposal(cycle, inputs.snapshot, inputs)
        return dataclasses.replace(decision, bess_kw={**decision.bess_kw, **bess},
                                   evcs_kw={**decision.evcs_kw, **evcs})

    def apply(self, cycle, snapshot=None, inputs=None, mpc_setpoints=()):
        """Send the active overrides through the envelope; the :class:`Sent` or None.

        ``mpc_setpoints`` are the set-points the cycle has just sent (their plug limits are
        the base of the plug caps).
        """
        for sp in mpc_setpoints:
            if hasattr(sp, "limits_kw"):
                self.mpc_limits[sp.device] = dict(sp.limits_kw)
        self.expire()
        if not self.active:
            return None
        if snapshot is None:
            snapshot = cycle.cache.snapshot(self.cfg.realtime.stale_after_s)
        bess, evcs = self.proposal(cycle, snapshot, inputs)
        return cycle.envelope.send(bess, evcs, snapshot)
