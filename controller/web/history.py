"""History queries of the API (plan, time series, EV sessions, events) and the read-only
view of a store (``evdispatch web --db FILE``).

Every request parameter is parsed here into typed values or an :class:`InputError` naming
the field; the rows come from the store's query methods (no SQL outside the store). Time
series are downsampled in SQLite to at most :data:`MAX_POINTS` points.
"""

from __future__ import annotations

import asyncio
import csv
import datetime as dt
import io
import math
from zoneinfo import ZoneInfo

from evdispatch.controller.web.overrides import InputError
from evdispatch.controller.web.state import View, build_state, iso
from evdispatch.messages import (
    BessMeasurement,
    DeviceKind,
    EvcsMeasurement,
    MessageError,
    PmuMeasurement,
    SolverStats,
    decode,
)

#: Most points of one series in one response (the step grows to respect it).
MAX_POINTS = 5000
#: Points a series gets when the request gives no step.
DEFAULT_POINTS = 1500

#: Quantity -> (unit, needs a device).
SERIES = {
    "gcp_p_kw": ("kW", False),
    "plan_p_kw": ("kW", False),
    "tracking_error_kw": ("kW", False),
    "bess_p_kw": ("kW", True),
    "bess_q_kvar": ("kvar", True),
    "bess_soc": ("1", True),
    "bess_setpoint_p_kw": ("kW", True),
    "evcs_p_kw": ("kW", True),
    "plug_p_kw": ("kW", True),
    "pmu_f_hz": ("Hz", True),
    "pmu_v_pu": ("pu", True),
}


def parse_time(field: str, text: str | None) -> dt.datetime | None:
    """An ISO 8601 time with its UTC offset (``Z`` allowed), or None when absent."""
    if text is None or text == "":
        return None
    try:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00").replace(" ", "+"))
    except ValueError:
        raise InputError(field, f"not an ISO 8601 time: {text[:40]!r}") from None
    if t.tzinfo is None:
        raise InputError(field, "needs a UTC offset (e.g. 2026-01-01T00:00:00Z)")
    return t.astimezone(dt.UTC)


def parse_day(field: str, text: str | None) -> dt.date | None:
    if text is None or text == "":
        return None
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise InputError(field, f"not a day YYYY-MM-DD: {text[:40]!r}") from None


def parse_float(field: str, text: str | None, lo: float, hi: float) -> float | None:
    if text is None or text == "":
        return None
    try:
        v = float(text)
    except ValueError:
        raise InputError(field, f"not a number: {text[:40]!r}") from None
    if not (math.isfinite(v) and lo <= v <= hi):
        raise InputError(field, f"must be in [{lo:g}, {hi:g}]")
    return v


class History:
    """The history queries over one store (for the daemon and for ``evdispatch web``).

    Parameters
    ----------
    store : Store
    cfg : SiteConfig or None
        Names the devices and the time zone; without it they come from the store.
    """

    def __init__(self, store, cfg=None):
        self.store = store
        self.cfg = cfg

    @property
    def tz(self):
        return self.cfg.tz if self.cfg is not None else ZoneInfo("UTC")

    def devices(self) -> dict[str, str]:
        """Device id -> kind (``bess``, ``evcs``, ``pmu``): the site's, else the kind of the
        device's newest message in the store (``bess.meas`` -> ``bess``)."""
        if self.cfg is not None:
            return {d.id: str(d.kind) for d in self.cfg.devices}
        out = {}
        for dev, (_, text) in self.store.latest_measurements().items():
            k = text.split('"kind":"', 1)[-1].split('"', 1)[0] if '"kind":"' in text else ""
            out[dev] = k.split(".", 1)[0]
        return out

    def gcp_device(self) -> str | None:
        """The PMU at the slack bus (without the site: the first PMU of the store)."""
        if self.cfg is not None:
            slack = self.cfg.slack_bus.id
            return next((d.id for d in self.cfg.devices
                         if d.kind == DeviceKind.PMU and getattr(d, "bus", None) == slack),
                        None)
        pmus = sorted(d for d, k in self.devices().items() if k == DeviceKind.PMU)
        return pmus[0] if pmus else None

    # -- plan ----------------------------------------------------------------------------------

    def plan(self, day: dt.date | None):
        if day is None:
            day = dt.datetime.now(dt.UTC).astimezone(self.tz).date()
        return day, self.store.plan(day)

    # -- time series -----------------------------------------------------------------------------

    def parse_series(self, text: str | None) -> list[tuple[str, str, str | None]]:
        """``series=a,b:DEV`` -> [(name, quantity, device)]; unknown names are a 400."""
        if not text:
            raise InputError("series", f"give one or more of {', '.join(SERIES)} "
                             "(device series as quantity:DEVICE)")
        devices = self.devices()
        out = []
        for name in text.split(","):
            name = name.strip()
            quantity, _, device = name.partition(":")
            if quantity not in SERIES:
                raise InputError("series", f"unknown series {name[:60]!r}")
            needs = SERIES[quantity][1]
            if needs and not device:
                raise InputError("series", f"{quantity} needs a device: {quantity}:DEVICE")
            if not needs and device:
                raise InputError("series", f"{quantity} takes no device")
            if needs:
                station = device.split("/", 1)[0] if quantity == "plug_p_kw" else device
                if station not in devices:
                    raise InputError("series", f"unknown device {device[:60]!r}")
                if quantity == "plug_p_kw" and "/" not in device:
                    raise InputError("series", "plug_p_kw needs STATION/PLUG")
            out.append((name, quantity, device or None))
        return out

    def range_of(self, t0: dt.datetime | None, t1: dt.datetime | None
                 ) -> tuple[dt.datetime, dt.datetime]:
        """The requested range, defaulting to the last day of data; a 400 past the store."""
        span = self.store.time_range()
        if span is None:  # a daemon just started: the range asked for, with no data in it yet
            if t0 is None:
                raise InputError("from", "the store has no measurements yet")
            t1 = t0 + dt.timedelta(days=1) if t1 is None else t1
            if t1 <= t0:
                raise InputError("to", "must be after from")
            return t0, t1
        first = dt.datetime.fromtimestamp(span[0], dt.UTC)
        last = dt.datetime.fromtimestamp(span[1] + 1.0, dt.UTC)
        if t1 is None:
            t1 = last if t0 is None else min(last, t0 + dt.timedelta(days=1))
        if t0 is None:  # the last day of data, never before the first row
            t0 = max(t1 - dt.timedelta(days=1), min(first, t1 - dt.timedelta(seconds=1)))
        if t0 >= last:
            raise InputError("from", f"after the last data of the store ({iso(last)})")
        if t1 <= t0:
            raise InputError("to", "must be after from")
        if t1 <= first:
            raise InputError("to", f"before the first data of the store ({iso(first)})")
        if (t1 - t0).total_seconds() > 40 * 86400:
            raise InputError("to", "a range of at most 40 days")
        return t0, t1

    def timeseries(self, series: list, t0: dt.datetime, t1: dt.datetime,
                   step_s: float | None) -> dict:
        span_s = (t1 - t0).total_seconds()
        if step_s is None:  # whole minutes from a minute on (the store's minute sums)
            step_s = max(1.0, math.ceil(span_s / DEFAULT_POINTS))
            if step_s > 30.0:
                step_s = 60.0 * math.ceil(step_s / 60.0)
        elif span_s / step_s > MAX_POINTS:
            raise InputError("step", f"at least {math.ceil(span_s / MAX_POINTS)} s for this "
                             f"range (at most {MAX_POINTS} points)")
        a, b = t0.timestamp(), t1.timestamp()
        out = []
        for name, quantity, device in series:
            pts = self._points(quantity, device, a, b, step_s)
            out.append({"name": name, "unit": SERIES[quantity][0],
                        "t_s": [p[0] for p in pts], "values": [p[1] for p in pts]})
        return {"from": iso(t0), "to": iso(t1), "step_s": float(step_s), "series": out}

    def _points(self, quantity, device, a, b, step_s):
        st = self.store
        if quantity == "gcp_p_kw":
            dev = self.gcp_device()
            return [] if dev is None else st.series("gcp_p_kw", dev, a, b, step_s)
        if quantity == "plan_p_kw":
            return self._plan_points(a, b)
        if quantity == "tracking_error_kw":
            return self._tracking(a, b)
        if quantity == "bess_setpoint_p_kw":
            pts = st.setpoint_series(device, a, b)
            return _thin(pts, step_s)
        return st.series(quantity, device, a, b, step_s)

    def _plans_in(self, a: float, b: float):
        """The stored plans overlapping ``[a, b)`` (a day either side: without the site's
        time zone the local day of a UTC time is not known)."""
        tz = self.tz
        d0 = dt.datetime.fromtimestamp(a, dt.UTC).astimezone(tz).date() - dt.timedelta(days=1)
        d1 = dt.datetime.fromtimestamp(b, dt.UTC).astimezone(tz).date() + dt.timedelta(days=1)
        day = d0
        while day <= d1:
            plan = self.store.plan(day)
            if plan is not None:
                start = plan.t0.timestamp()
                if start < b and start + len(plan.p_dp_kw) * plan.dt_s > a:
                    yield plan
            day += dt.timedelta(days=1)

    def plan_at(self, t: dt.datetime):
        """The stored plan whose slots hold ``t``, or None."""
        a = t.timestamp()
        return next(self._plans_in(a, a + 1.0), None)

    def _plan_points(self, a, b):
        pts = []
        for plan in self._plans_in(a, b):
            t0 = plan.t0.timestamp()
            for k, p in enumerate(plan.p_dp_kw):
                t = t0 + k * plan.dt_s
                if a - plan.dt_s < t < b:
                    pts.append((t, float(p)))
        return pts

    def _tracking(self, a, b):
        """Per plan slot: mean measured GCP power minus the plan's [kW]."""
        dev = self.gcp_device()
        if dev is None:
            return []
        out = []
        for plan in self._plans_in(a, b):
            meas = dict(self.store.series("gcp_p_kw", dev, max(a, plan.t0.timestamp()), b,
                                          plan.dt_s))
            t0 = plan.t0.timestamp()
            for k, p in enumerate(plan.p_dp_kw):
                t = t0 + k * plan.dt_s
                if t in meas:
                    out.append((t, meas[t] - float(p)))
        return out

    # -- sessions, events -------------------------------------------------------------------------

    def sessions(self, t0: dt.datetime, t1: dt.datetime) -> list[dict]:
        evcs = [d for d, k in self.devices().items() if k == DeviceKind.EVCS]
        return self.store.ev_sessions(evcs, t0.timestamp(), t1.timestamp())

    def events(self, since, kind, component, limit) -> list[dict]:
        return self.store.events(since=since.timestamp() if since else None, kind=kind,
                                 component=component, limit=limit)


def _thin(pts, step_s):
    """Keep the last point of every ``step_s`` bin (set-points are sparse already)."""
    out: dict[int, tuple[float, float]] = {}
    for t, v in pts:
        out[int(t // step_s)] = (t, v)
    return list(out.values())


def csv_text(header: list[str], rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def timeseries_csv(doc: dict) -> str:
    """Long format: one row per (series, time)."""
    rows = []
    for s in doc["series"]:
        for t, v in zip(s["t_s"], s["values"], strict=True):
            rows.append((s["name"], dt.datetime.fromtimestamp(t, dt.UTC).isoformat(), t, v))
    return csv_text(["series", "time_utc", "t_s", "value"], rows)


SESSION_FIELDS = ["station", "plug", "session_id", "start", "end", "soc_first", "soc_last",
                  "soc_target", "e_delivered_kwh", "e_ev_kwh", "departure", "p_max_seen_kw"]


def sessions_csv(rows: list[dict]) -> str:
    return csv_text(SESSION_FIELDS, [[r[k] for k in SESSION_FIELDS] for r in rows])


# --------------------------------------------------------------------------- the store's view


_KINDS = {"bess.meas": BessMeasurement, "evcs.meas": EvcsMeasurement,
          "pmu.meas": PmuMeasurement}


class StoreHub:
    """The read-only view of a store (no daemon): the newest rows stand for "now".

    The stream sends the snapshot on connect and a comment every ``keepalive_s``, so a tab
    stays connected; the state is rebuilt when the store grew.
    """

    source = "store"
    overrides = None
    metrics = None

    def __init__(self, store, cfg=None, keepalive_s: float = 15.0):
        self.store = store
        self.cfg = cfg
        self.keepalive_s = keepalive_s
        self.history = History(store, cfg)
        self.seq = 0
        self.clients: set = set()
        self.counters = {"clients": 0, "dropped": 0, "events": 0}
        self._cache: tuple | None = None

    def now(self) -> dt.datetime:
        span = self.store.time_range()
        return dt.datetime.fromtimestamp(span[1], dt.UTC) if span else dt.datetime.now(dt.UTC)

    def view(self) -> View:
        now = self.now()
        latest = {}
        for dev, (t, text) in self.store.latest_measurements().items():
            kind = text.split('"kind":"', 1)[-1].split('"', 1)[0]
            cls = _KINDS.get(kind)
            if cls is None:
                continue
            try:
                latest[dev] = (decode(text, cls), dt.datetime.fromtimestamp(t, dt.UTC))
            except MessageError:
                continue
        plan = self.history.plan_at(now)
        cycle = None
        last = self.store.last_solver_stats()
        if last is not None:
            try:
                st = decode(last[1], SolverStats)
                cycle = {"ts": iso(st.ts), "controller": st.solver, "status": st.status,
                         "solve_s": st.solve_s, "fallback": st.fallback,
                         "fallback_reason": st.detail if st.fallback else None,
                         "p_ref_kw": None, "setpoints": [], "excluded": {}, "counters": {}}
            except MessageError:
                cycle = None
        return View(now=now, latest=latest, plan=plan, cycle=cycle, source="store")

    def state(self) -> dict:
        key = self.store.time_range()
        if self._cache is None or self._cache[0] != key:
            self.seq += 1
            self._cache = (key, build_state(self.cfg, self.view(), self.seq))
        return self._cache[1]

    def last_cycle_age_s(self) -> float | None:
        return None

    def subscribe(self):
        from evdispatch.controller.web.hub import Client, sse

        c = Client(8)
        self.clients.add(c)
        doc = self.state()
        c.offer(sse("state", doc, doc["seq"]))
        c.keepalive_s = self.keepalive_s
        return c

    def unsubscribe(self, c) -> None:
        self.clients.discard(c)

    async def stop(self) -> None:
        for c in list(self.clients):
            c.close()
        await asyncio.sleep(0)
