"""The safety envelope: the only path from a control decision to ``<prefix>/cmd/<device>``.

The optimizer proposes; the envelope disposes. Every set-point is clamped, after the solver
and before the bus, to what the device can and may do now:

- BESS: the live charge/discharge limits of its last measurement, the converter's apparent
  power (``s_kva`` of the config and the live ``s_max_kva``; active power first, reactive
  power takes what is left), and its SoC window: the power is limited so that, held for the
  whole validity of the set-point, the SoC stays inside ``[soc_min, soc_max]``.
- EVCS: each plug's rating, 0 on a faulted plug, no plug the config does not know, and
  what IEC 61851 lets a charger signal (:func:`station_limits`): an AC plug's limit is 0 or
  at least 6 A per phase (a value in between goes to the nearer of the two), at most the
  station's ``max_active_plugs`` plugs have a limit above 0 (the largest are kept), and the
  station's total rating scales all plugs down alike, switching off the smallest where the
  scaled value would fall below its minimum.
- A non-finite value becomes 0.
- A device absent from the cycle's snapshot (stale, invalid, never seen) gets nothing: a
  device is never written while it is failed; its own fail-safe takes over when the last
  set-point lapses.

Each set-point carries ``valid_until = now + validity_s`` (about two cycles) and is re-sent
every cycle, so a dead controller leaves the devices at their fail-safe within a minute.
Every clamp is reported as a :class:`Clamp` (the loop turns them into events).

Sign convention: load convention (``p_kw > 0`` charges).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from evdispatch.bus import keys
from evdispatch.messages import (
    BessMeasurement,
    BessSetpoint,
    DeviceKind,
    EvcsMeasurement,
    EvcsSetpoint,
)

#: Tolerance below which a clamp is not reported [kW].
_EPS_KW = 1e-6


@dataclass(frozen=True)
class Clamp:
    """One limit the envelope enforced on a proposed set-point.

    Attributes
    ----------
    device : str
        Device (and plug, ``EVCS1/CCS1``) whose value changed.
    reason : str
        The limit, e.g. ``"soc window (soc 0.899 >= soc_max 0.9)"``.
    proposed, applied : float
        Value before and after [kW] or [kvar].
    """

    device: str
    reason: str
    proposed: float
    applied: float


def _finite(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def clamp_bess(p_kw: float, q_kvar: float, meas: BessMeasurement, res: Any,
               horizon_s: float) -> tuple[float, float, list[Clamp]]:
    """Limit a BESS set-point to the converter's live limits and SoC window.

    Parameters
    ----------
    p_kw, q_kvar : float
        Proposed active [kW] and reactive [kvar] power (load convention).
    meas : BessMeasurement
        The cycle's (valid) measurement of the converter.
    res : config ``Bess``
        ``e_kwh``, ``s_kva``, ``soc_min``, ``soc_max``.
    horizon_s : float
        Time the set-point may stay in force [s] (its validity): the SoC window must hold
        over it.

    Returns
    -------
    p_kw, q_kvar : float
    clamps : list of Clamp
    """
    dev = res.id
    clamps: list[Clamp] = []
    p = _finite(p_kw)
    q = _finite(q_kvar)
    if p is None:
        clamps.append(Clamp(dev, "non-finite active power", math.nan, 0.0))
        p = 0.0
    if q is None:
        clamps.append(Clamp(f"{dev}/q", "non-finite reactive power", math.nan, 0.0))
        q = 0.0
    s_max = float(res.s_kva)
    if meas.s_max_kva is not None:
        s_max = min(s_max, float(meas.s_max_kva))
    hi = s_max if meas.p_charge_max_kw is None else min(s_max, float(meas.p_charge_max_kw))
    lo = -s_max if meas.p_discharge_max_kw is None else -min(s_max,
                                                             float(meas.p_discharge_max_kw))
    why_hi, why_lo = "live charge limit", "live discharge limit"
    if meas.soc is not None and horizon_s > 0:
        e_up_kwh = max(0.0, (res.soc_max - meas.soc) * res.e_kwh)
        e_dn_kwh = max(0.0, (meas.soc - res.soc_min) * res.e_kwh)
        p_up = e_up_kwh * 3600.0 / horizon_s
        p_dn = e_dn_kwh * 3600.0 / horizon_s
        if p_up < hi:
            hi, why_hi = p_up, f"soc window (soc {meas.soc:.4f}, soc_max {res.soc_max})"
        if -p_dn > lo:
            lo, why_lo = -p_dn, f"soc window (soc {meas.soc:.4f}, soc_min {res.soc_min})"
    # Clamp exactly; report only changes above the tolerance.
    if p > hi:
        if p > hi + _EPS_KW:
            clamps.append(Clamp(dev, why_hi, p, hi))
        p = hi
    elif p < lo:
        if p < lo - _EPS_KW:
            clamps.append(Clamp(dev, why_lo, p, lo))
        p = lo
    q_max = math.sqrt(max(0.0, s_max * s_max - p * p))
    if abs(q) > q_max:
        q_new = math.copysign(q_max, q)
        if abs(q) > q_max + _EPS_KW:
            clamps.append(Clamp(f"{dev}/q", "apparent power (active power first)", q, q_new))
        q = q_new
    return p, q, clamps


@dataclass(frozen=True)
class StationBounds:
    """What :func:`station_limits` keeps a station's plug limits within.

    Attributes
    ----------
    p_min_kw, p_max_kw : dict of str to float
        Per plug: smallest limit above 0 (the IEC 61851 minimum; 0 for a DC plug) and
        rating [kW].
    station_p_max_kw : float
        The station's total rating [kW].
    max_active : int
        Plugs that may charge at once.
    """

    p_min_kw: dict[str, float]
    p_max_kw: dict[str, float]
    station_p_max_kw: float
    max_active: int

    def capped(self, p_max_kw: dict[str, float]) -> StationBounds:
        """The same bounds with other plug ratings (an EV that takes less than its plug)."""
        return StationBounds(self.p_min_kw, p_max_kw, self.station_p_max_kw, self.max_active)


def station_limits(limits_kw: dict[str, float],
                   bounds: StationBounds) -> tuple[dict[str, float], list[Clamp]]:
    """Charging limits of one station's plugs that a charger can signal (IEC 61851).

    Every returned limit is 0 or in ``[p_min_kw, p_max_kw]`` of its plug, at most
    ``max_active`` are above 0 and their sum is at most ``station_p_max_kw``.

    Parameters
    ----------
    limits_kw : dict of str to float
        Proposed finite limit per plug [kW].
    bounds : StationBounds

    Returns
    -------
    limits_kw : dict of str to float
    changes : list of Clamp
        One per plug whose limit changed (``device`` is the plug id).
    """
    p_min_kw, p_max_kw = bounds.p_min_kw, bounds.p_max_kw
    station_p_max_kw, max_active = bounds.station_p_max_kw, bounds.max_active
    out = {k: min(max(float(v), 0.0), p_max_kw[k]) for k, v in limits_kw.items()}
    changes: list[Clamp] = []

    def put(plug: str, value: float, why: str) -> None:
        if abs(value - out[plug]) > _EPS_KW:
            changes.append(Clamp(plug, why, out[plug], value))
        out[plug] = value

    for plug, v in out.items():
        lo = p_min_kw.get(plug, 0.0)
        if 0.0 < v < lo:  # nearer of 0 and the minimum (a solver's tolerance rounds up)
            up = v >= 0.5 * lo and lo <= p_max_kw[plug]
            put(plug, lo if up else 0.0, f"IEC 61851 minimum {lo:g} kW")
    on = sorted((p for p, v in out.items() if v > 0.0), key=lambda p: -out[p])
    for plug in on[max_active:]:
        put(plug, 0.0, f"max_active_plugs {max_active}")
    on = on[:max_active]
    while on and sum(out[p] for p in on) > station_p_max_kw:
        scale = station_p_max_kw / sum(out[p] for p in on)
        low = [p for p in on if out[p] * scale < p_min_kw.get(p, 0.0) - _EPS_KW]
        if not low:
            for plug in on:
                put(plug, out[plug] * scale, f"station rating {station_p_max_kw:g} kW")
            break
        # the smallest plug whose share would fall below its minimum stops charging
        drop = min(low, key=lambda p: out[p])
        put(drop, 0.0, f"station rating {station_p_max_kw:g} kW below the IEC 61851 minimum")
        on.remove(drop)
    return out, changes


def station_bounds(station: Any) -> StationBounds:
    """:func:`station_limits`' bounds of a station resource."""
    return StationBounds({p.id: p.p_min_kw for p in station.plugs},
                         {p.id: float(p.p_max_kw) for p in station.plugs},
                         float(station.p_max_kw), int(station.max_active_plugs))


def clamp_evcs(limits_kw: dict[str, float], meas: EvcsMeasurement,
               station: Any) -> tuple[dict[str, float], list[Clamp]]:
    """Limit the per-plug charging limits of one station.

    Parameters
    ----------
    limits_kw : dict of str to float
        Proposed limit per plug id [kW].
    meas : EvcsMeasurement
        The cycle's (valid) measurement of the station (plug states).
    station : config ``Evcs``
        ``plugs`` (ids, ``p_max_kw``) and the station's ``p_max_kw``.

    Returns
    -------
    limits_kw : dict of str to float
        One entry per configured plug that was proposed.
    clamps : list of Clamp
    """
    rating = {p.id: float(p.p_max_kw) for p in station.plugs}
    state = {p.plug: p for p in meas.plugs}
    out: dict[str, float] = {}
    clamps: list[Clamp] = []
    for plug, value in limits_kw.items():
        name = f"{station.id}/{plug}"
        if plug not in rating:
            clamps.append(Clamp(name, "unknown plug (not in the config)", _finite(value) or 0.0,
                                0.0))
            continue
        v = _finite(value)
        if v is None:
            clamps.append(Clamp(name, "non-finite limit", math.nan, 0.0))
            v = 0.0
        st = state.get(plug)
        if st is not None and st.status == "faulted" and v > 0:
            clamps.append(Clamp(name, "plug faulted", v, 0.0))
            v = 0.0
        if v < 0:
            clamps.append(Clamp(name, "negative limit", v, 0.0))
            v = 0.0
        if v > rating[plug]:
            if v > rating[plug] + _EPS_KW:
                clamps.append(Clamp(name, f"plug rating {rating[plug]:g} kW", v,
                                    rating[plug]))
            v = rating[plug]
        out[plug] = v
    out, changes = station_limits(out, station_bounds(station))
    clamps += [dataclasses.replace(c, device=f"{station.id}/{c.device}") for c in changes]
    return out, clamps


@dataclass
class Sent:
    """What the envelope put on the bus in one call."""

    setpoints: list = field(default_factory=list)
    clamps: list[Clamp] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)


class SafetyEnvelope:
    """Clamp and publish set-points; nothing else in the controller writes ``cmd/``.

    Parameters
    ----------
    cfg : SiteConfig
    publish : callable
        ``publish(key, message)`` (``Bus.publish``).
    now : callable
        Controller clock (aware UTC).
    validity_s : float
        Validity of each set-point [s] (about two cycles).
    prefix : str
        Site prefix of the bus keys.
    """

    def __init__(self, cfg, publish: Callable[[str, Any], None],
                 now: Callable[[], dt.datetime], validity_s: float, prefix: str):
        self.cfg = cfg
        self._publish = publish
        self.now = now
        self.validity_s = float(validity_s)
        self.prefix = prefix
        self._bess = {b.id: b for b in cfg.resources.bess}
        self._evcs = {e.id: e for e in cfg.resources.evcs}
        self._seq = 0
        #: Last set-point sent per device.
        self.last: dict[str, Any] = {}

    def send(self, bess_kw: dict[str, tuple[float, float]],
             evcs_kw: dict[str, dict[str, float]], snapshot) -> Sent:
        """Clamp and publish.

        Parameters
        ----------
        bess_kw : dict of str to (float, float)
            Proposed ``(p_kw, q_kvar)`` per BESS id.
        evcs_kw : dict of str to dict
            Proposed plug limits [kW] per station id.
        snapshot : Snapshot
            The cycle's frozen inputs; only its fresh devices are written.
        """
        out = Sent()
        now = self.now()
        until = now + dt.timedelta(seconds=self.validity_s)
        for dev, (p, q) in bess_kw.items():
            meas = snapshot.bess.get(dev)
            res = self._bess.get(dev)
            if res is None:
                out.skipped[dev] = "not a BESS of the config"
                continue
            if meas is None:
                out.skipped[dev] = snapshot.excluded.get(dev, "no fresh measurement")
                continue
            p, q, clamps = clamp_bess(p, q, meas, res, self.validity_s)
            out.clamps += clamps
            self._put(out, BessSetpoint(device=dev, p_kw=p, q_kvar=q, valid_until=until,
                                        ts=now, seq=self._next()))
        for dev, limits in evcs_kw.items():
            meas = snapshot.evcs.get(dev)
            station = self._evcs.get(dev)
            if station is None:
                out.skipped[dev] = "not an EVCS of the config"
                continue
            if meas is None:
                out.skipped[dev] = snapshot.excluded.get(dev, "no fresh measurement")
                continue
            limits, clamps = clamp_evcs(limits, meas, station)
            out.clamps += clamps
            if limits:
                self._put(out, EvcsSetpoint(device=dev, limits_kw=limits, valid_until=until,
                                            ts=now, seq=self._next()))
        return out

    def safe_state(self) -> Sent:
        """Every controllable device at its safe value, from the configuration alone (the
        shutdown; no measurement is needed, a failed device's driver keeps it pending):
        a BESS at 0 kW / 0 kvar, each plug of a station at the station's
        ``failsafe_limit_kw`` (what the charger falls to by itself when its controller is
        gone), made signalable by the IEC 61851 rules. A station's safe limit stays valid
        until its own fail-safe takes over (``failsafe_timeout_s`` after this contact), so
        no gap at the default lies between the two."""
        out = Sent()
        now = self.now()
        until = now + dt.timedelta(seconds=self.validity_s)
        for dev in self.cfg.devices:
            if dev.kind == DeviceKind.BESS and dev.id in self._bess:
                self._put(out, BessSetpoint(device=dev.id, p_kw=0.0, q_kvar=0.0,
                                            valid_until=until, ts=now, seq=self._next()))
            elif dev.kind == DeviceKind.EVCS and dev.id in self._evcs:
                st = self._evcs[dev.id]
                safe = {p.id: min(float(st.failsafe_limit_kw), float(p.p_max_kw))
                        for p in st.plugs}
                limits, _ = station_limits(safe, station_bounds(st))
                hold = dt.timedelta(seconds=max(self.validity_s, float(st.failsafe_timeout_s)))
                self._put(out, EvcsSetpoint(device=dev.id, limits_kw=limits,
                                            valid_until=now + hold, ts=now, seq=self._next()))
        return out

    def _next(self) -> int:
        self._seq += 1
        return self._seq

    def _put(self, out: Sent, sp) -> None:
        self._publish(keys.cmd(self.prefix, sp.device), sp)
        self.last[sp.device] = sp
        out.setpoints.append(sp)
