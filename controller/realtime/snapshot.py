"""The cycle's first stage: every device's newest measurement, frozen into a snapshot.

:class:`MeasurementCache` keeps the newest bus measurement of every device with the time it
arrived (controller clock: the hosts of remote drivers need not share the controller's
clock). :meth:`MeasurementCache.snapshot` freezes the fresh ones into a :class:`Snapshot`; a
device whose newest data is invalid or older than ``realtime.stale_after_s`` is *excluded*
(with its reason) and comes back by itself once it is fresh again. The GCP power comes from
the PMU at the slack bus (voltage and current phasor), and the energy that has flowed in the
current plan slot is integrated from every GCP sample (:class:`GcpMeter`).

Sign convention: load convention; the GCP power is positive on import.
"""

from __future__ import annotations

import datetime as dt
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from evdispatch.controller.realtime.slots import SlotGrid
from evdispatch.messages import BessMeasurement, EvcsMeasurement, PmuMeasurement


@dataclass(frozen=True)
class Snapshot:
    """The frozen inputs of one cycle (only fresh, valid measurements).

    Attributes
    ----------
    t : datetime
        Controller time of the cycle (aware UTC).
    bess, evcs, pmu : dict of str to measurement
        Fresh measurements by device id.
    excluded : dict of str to str
        Every configured device left out, with the reason.
    p_gcp_kw, q_gcp_kvar : float or None
        GCP power from the slack-bus PMU (import > 0) [kW], [kvar].
    """

    t: dt.datetime
    bess: dict[str, BessMeasurement]
    evcs: dict[str, EvcsMeasurement]
    pmu: dict[str, PmuMeasurement]
    excluded: dict[str, str]
    p_gcp_kw: float | None = None
    q_gcp_kvar: float | None = None


def gcp_power_kw(meas: PmuMeasurement) -> tuple[float, float] | None:
    """GCP power from the slack PMU's first voltage and current phasors [kW], [kvar].

    ``S = 3 V_ln conj(I)`` with ``V`` phase-to-neutral [V] and ``I`` the phase current drawn
    from the upstream grid [A] (so import > 0). None without both phasors.
    """
    if not meas.valid or len(meas.phasors) < 2:
        return None
    v, i = meas.phasors[0], meas.phasors[1]
    ang = v.angle_rad - i.angle_rad
    s_va = 3.0 * v.mag * i.mag
    return s_va * math.cos(ang) / 1e3, s_va * math.sin(ang) / 1e3


class GcpMeter:
    """Energy at the GCP per plan slot, integrated from every GCP sample (hold-last).

    Thread-safe: :meth:`add` runs on the bus thread, the cycle reads.

    Parameters
    ----------
    dt_s : float
        Slot length [s].
    max_gap_s : float
        A gap between samples longer than this is not integrated (no data, no energy).
    """

    def __init__(self, dt_s: float = 300.0, max_gap_s: float = 5.0):
        self.dt_s = float(dt_s)
        #: The meter's slots (epoch-anchored; a plan's slot is one of them, see ``slots``).
        self.grid = SlotGrid.epoch(dt_s)
        self.max_gap_s = float(max_gap_s)
        self._lock = threading.Lock()
        self._last: tuple[float, float] | None = None  # (epoch s, p_kw)
        self._e_kwh: dict[int, float] = {}
        self._covered_s: dict[int, float] = {}

    def add(self, t: dt.datetime, p_kw: float) -> None:
        """A GCP power sample at ``t`` [kW]; integrates from the previous sample."""
        ts = t.timestamp()
        with self._lock:
            if self._last is not None:
                t0, p0 = self._last
                if 0.0 < ts - t0 <= self.max_gap_s:
                    self._integrate(t0, ts, p0)
                if ts <= t0:
                    return
            self._last = (ts, float(p_kw))
            # Keep the tables small: one day of slots.
            if len(self._e_kwh) > 400:
                for k in sorted(self._e_kwh)[:-300]:
                    self._e_kwh.pop(k, None)
                    self._covered_s.pop(k, None)

    def _integrate(self, t0: float, t1: float, p_kw: float) -> None:
        while t0 < t1:
            k = self.grid.index_s(t0)
            end = min(t1, self.grid.start_s(k + 1))
            self._e_kwh[k] = self._e_kwh.get(k, 0.0) + p_kw * (end - t0) / 3600.0
            self._covered_s[k] = self._covered_s.get(k, 0.0) + (end - t0)
            t0 = end

    def energy_kwh(self, slot: int) -> tuple[float, float]:
        """Measured energy [kWh] and the seconds covered by samples [s] in the meter's
        ``slot`` (:attr:`grid` index)."""
        with self._lock:
            return self._e_kwh.get(slot, 0.0), self._covered_s.get(slot, 0.0)

    def energy_at(self, t: dt.datetime) -> tuple[float, float]:
        """:meth:`energy_kwh` of the slot holding ``t``."""
        return self.energy_kwh(self.grid.index(t))


class MeasurementCache:
    """Newest measurement per device and the GCP meter, fed from bus callbacks.

    Parameters
    ----------
    cfg : SiteConfig
    now : callable
        Controller clock (aware UTC): receipt times and ages use it.
    dt_s : float
        Plan slot length for the GCP meter [s].
    on_measurement : callable, optional
        Called with every accepted measurement (the store's 1-s log).
    """

    def __init__(self, cfg, now: Callable[[], dt.datetime], dt_s: float = 300.0,
                 on_measurement: Callable[[Any], None] | None = None):
        self.cfg = cfg
        self.now = now
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[Any, dt.datetime]] = {}
        #: Each configured device and the measurement type its family publishes.
        self._types = {d.id: d.measurement_type for d in cfg.devices}
        gcp = cfg.gcp_pmu
        self.gcp_pmu = None if gcp is None else gcp.id
        self.meter = GcpMeter(dt_s, max_gap_s=max(5.0, cfg.realtime.stale_after_s))
        self.on_measurement = on_measurement
        self._gcp_last: tuple[float, float] | None = None

    def put(self, key: str, msg: Any) -> None:
        """Bus callback: keep ``msg`` if it is the newest of its device."""
        dev = getattr(msg, "device", None)
        if not isinstance(msg, self._types.get(dev, ())):
            return  # not a configured device, or not the measurement its family sends
        received = self.now()
        with self._lock:
            old = self._latest.get(dev)
            if old is not None and msg.ts < old[0].ts:
                return  # reordered: an older message after a newer one
            self._latest[dev] = (msg, received)
        if dev == self.gcp_pmu and isinstance(msg, PmuMeasurement):
            pq = gcp_power_kw(msg)
            if pq is not None:
                self._gcp_last = pq
                self.meter.add(msg.measured_at or msg.ts, pq[0])
        if self.on_measurement is not None:
            self.on_measurement(msg)

    def latest_ts(self) -> dict[str, dt.datetime]:
        """The ``ts`` of each device's newest measurement (a lock-step run waits on it)."""
        with self._lock:
            return {dev: item[0].ts for dev, item in self._latest.items()}

    def snapshot(self, stale_after_s: float) -> Snapshot:
        """Freeze the fresh, valid measurements of every configured device."""
        now = self.now()
        with self._lock:
            latest = dict(self._latest)
        bess, evcs, pmu, excluded = {}, {}, {}, {}
        section = {BessMeasurement: bess, EvcsMeasurement: evcs, PmuMeasurement: pmu}
        for dev in self._types:
            item = latest.get(dev)
            if item is None:
                excluded[dev] = "no measurement yet"
                continue
            msg, received = item
            age_s = (now - received).total_seconds()
            if age_s > stale_after_s:
                excluded[dev] = f"stale ({age_s:.1f} s > {stale_after_s:g} s)"
                continue
            if not msg.valid:
                excluded[dev] = "invalid measurement (device unreachable or read failed)"
                continue
            section[type(msg)][dev] = msg
        p = q = None
        if self.gcp_pmu in pmu:
            pq = gcp_power_kw(pmu[self.gcp_pmu])
            if pq is not None:
                p, q = pq
        return Snapshot(now, bess, evcs, pmu, excluded, p, q)
