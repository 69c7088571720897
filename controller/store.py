"""The daemon's store: SQLite in WAL mode (plans, 1-s measurements, set-points, solver
statistics, events).

Writes go through one writer thread that commits at most every ``commit_s`` (1 s): the
control loop never waits for the disk, and a process killed with SIGKILL loses at most the
last second. WAL mode with ``synchronous=NORMAL`` keeps the database consistent across a
kill (a committed transaction is in the WAL; an uncommitted one is rolled back when the next
process opens the file). Measurements are kept at most once per second per device (the PMUs
stream faster). Rows older than ``retention_days`` are deleted once an hour (plans are kept).

Reading is for any thread or process: :meth:`Store.plan`, :meth:`Store.rows` open their own
connection.

Tables (times as ISO 8601 UTC text and as epoch seconds for ranges)::

    plans(day TEXT PRIMARY KEY, created TEXT, message TEXT)
    measurements(t REAL, ts TEXT, device TEXT, message TEXT)
    setpoints(t REAL, ts TEXT, device TEXT, message TEXT)
    solver_stats(t REAL, ts TEXT, component TEXT, status TEXT, solve_s REAL, fallback INT,
                 message TEXT)
    events(t REAL, ts TEXT, kind TEXT, component TEXT, reason TEXT)
    samples(t REAL, device TEXT, quantity TEXT, value REAL)
    samples_1m(t REAL, device TEXT, quantity TEXT, sum REAL, n INT)  -- per whole minute

``samples`` holds the numbers of each logged measurement that the web pages chart (one row
per quantity: ``pmu_p_kw``, ``bess_soc``, ``plug_p_kw:P1``, ...), indexed by device, quantity
and time (a covering index: the means of a day read the index only), so that a day of 1-s
values is read without parsing a day of JSON messages; ``samples_1m`` keeps their sum and
count per minute, so a day's means in steps of whole minutes read 1440 rows (the partial
minutes at the ends of a range from ``samples``, so the means stay exact).
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import queue
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

from evdispatch.messages import MessageError, PlanMessage, decode, encode

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS plans(day TEXT PRIMARY KEY, created TEXT NOT NULL,
                                 message TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS measurements(t REAL NOT NULL, ts TEXT NOT NULL,
                                        device TEXT NOT NULL, message TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS measurements_t ON measurements(t);
CREATE TABLE IF NOT EXISTS setpoints(t REAL NOT NULL, ts TEXT NOT NULL, device TEXT NOT NULL,
                                     message TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS setpoints_t ON setpoints(t);
CREATE TABLE IF NOT EXISTS solver_stats(t REAL NOT NULL, ts TEXT NOT NULL,
                                        component TEXT NOT NULL, status TEXT NOT NULL,
                                        solve_s REAL NOT NULL, fallback INTEGER NOT NULL,
                                        message TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS solver_stats_t ON solver_stats(t);
CREATE TABLE IF NOT EXISTS events(t REAL NOT NULL, ts TEXT NOT NULL, kind TEXT NOT NULL,
                                  component TEXT NOT NULL, reason TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS events_t ON events(t);
CREATE TABLE IF NOT EXISTS samples(t REAL NOT NULL, device TEXT NOT NULL,
                                   quantity TEXT NOT NULL, value REAL NOT NULL);
CREATE INDEX IF NOT EXISTS samples_dqtv ON samples(device, quantity, t, value);
CREATE TABLE IF NOT EXISTS samples_1m(t REAL NOT NULL, device TEXT NOT NULL,
                                      quantity TEXT NOT NULL, sum REAL NOT NULL,
                                      n INTEGER NOT NULL, PRIMARY KEY (device, quantity, t))
                                      WITHOUT ROWID;
"""

#: Tables with a time column ``t`` that retention prunes.
_TIMED = ("measurements", "setpoints", "solver_stats", "events", "samples", "samples_1m")

_STOP = object()

#: SQL expression of each measured quantity the web API serves (over the JSON ``message``).
#: The GCP power is ``3 |V| |I| cos(angle V - angle I)`` of the slack PMU's first phasors
#: (import > 0), as :func:`~evdispatch.controller.realtime.loop.gcp_power_kw` computes it.
SERIES_SQL = {
    "gcp_p_kw": ("3.0 * json_extract(message, '$.phasors[0].mag') * "
                 "json_extract(message, '$.phasors[1].mag') * "
                 "cos(json_extract(message, '$.phasors[0].angle_rad') - "
                 "json_extract(message, '$.phasors[1].angle_rad')) / 1000.0"),
    "bess_p_kw": "json_extract(message, '$.p_kw')",
    "bess_q_kvar": "json_extract(message, '$.q_kvar')",
    "bess_soc": "json_extract(message, '$.soc')",
    "pmu_f_hz": "json_extract(message, '$.f_hz')",
    "pmu_v_pu": "json_extract(message, '$.v_pu')",
    "evcs_p_kw": ("(SELECT SUM(json_extract(value, '$.p_kw')) FROM "
                  "json_each(message, '$.plugs'))"),
    "plug_p_kw": ("(SELECT SUM(json_extract(value, '$.p_kw')) FROM "
                  "json_each(message, '$.plugs') WHERE json_extract(value, '$.plug') = ?)"),
}


def samples_of(msg: Any) -> list[tuple[str, float]]:
    """The charted numbers of one measurement: ``[(quantity, value)]`` (None left out).

    ``pmu_p_kw`` is the active power through a PMU's first voltage and current phasors,
    ``3 |V| |I| cos(angle V - angle I)`` [kW] (the GCP power at the slack bus, import > 0, as
    :func:`~evdispatch.controller.realtime.loop.gcp_power_kw` computes it).
    """
    out: list[tuple[str, float]] = []
    if not getattr(msg, "valid", False):
        return out
    kind = getattr(msg, "kind", "")
    if kind == "pmu.meas":
        if len(msg.phasors) >= 2:
            v, i = msg.phasors[0], msg.phasors[1]
            out.append(("pmu_p_kw", 3.0 * v.mag * i.mag * math.cos(v.angle_rad - i.angle_rad)
                        / 1e3))
        out += [("pmu_f_hz", msg.f_hz), ("pmu_v_pu", msg.v_pu)]
    elif kind == "bess.meas":
        out += [("bess_p_kw", msg.p_kw), ("bess_q_kvar", msg.q_kvar), ("bess_soc", msg.soc)]
    elif kind == "evcs.meas":
        plugs = [(p.plug, p.p_kw) for p in msg.plugs if p.p_kw is not None]
        out.append(("evcs_p_kw", sum(p for _, p in plugs)))
        out += [(f"plug_p_kw:{plug}", p) for plug, p in plugs]
    return [(q, float(v)) for q, v in out if v is not None and math.isfinite(float(v))]


def _iso(t: float) -> str:
    return dt.datetime.fromtimestamp(float(t), dt.UTC).isoformat()


def _connect(path: Path) -> sqlite3.Connection:
    con = sqlite3.connect(str(path), timeout=10.0, check_same_thread=False)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA synchronous=NORMAL")
    return con


class Store:
    """The SQLite store of one daemon.

    Parameters
    ----------
    path : str or Path
        Database file (created with its folder if absent).
    retention_days : float
        Age after which measurements, set-points, statistics and events are deleted [days].
    commit_s : float
        Longest time a write waits for its commit [s].
    now : callable, optional
        Clock of the rows (aware UTC; default the system clock): retention counts on it, so
        a simulated day is not pruned as old.
    """

    #: Default longest wait of a written row for its commit [s, wall clock].
    COMMIT_S = 1.0

    def __init__(self, path: str | Path, retention_days: float = 30.0, commit_s: float = COMMIT_S,
                 now=None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.retention_days = float(retention_days)
        self.commit_s = float(commit_s)
        self.now = now or (lambda: dt.datetime.now(dt.UTC))
        con = _connect(self.path)
        try:
            mode = con.execute("PRAGMA journal_mode").fetchone()[0]
            if mode.lower() != "wal":
                raise sqlite3.OperationalError(f"journal mode {mode!r}, expected wal")
            con.executescript(_SCHEMA)
            con.commit()
        finally:
            con.close()
        self._q: queue.Queue = queue.Queue()
        self._last_meas: dict[str, float] = {}
        self.counters = {"written": 0, "dropped": 0, "commits": 0, "pruned": 0}
        self._thread = threading.Thread(target=self._writer, name="store-writer", daemon=True)
        self._thread.start()

    # -- writes (any thread; queued) ---------------------------------------------------------

    def put_plan(self, plan: PlanMessage) -> None:
        """Keep ``plan`` as the plan of its day (replacing an older one)."""
        self._q.put(("INSERT OR REPLACE INTO plans VALUES (?, ?, ?)",
                     (plan.day.isoformat(), plan.ts.isoformat(), encode(plan).decode())))

    def put_measurement(self, msg: Any) -> None:
        """Log a measurement, at most one per device and second (by its ``ts``)."""
        t = msg.ts.timestamp()
        last = self._last_meas.get(msg.device)
        if last is not None and int(t) <= int(last):
            return
        self._last_meas[msg.device] = t
        self._q.put(("INSERT INTO measurements VALUES (?, ?, ?, ?)",
                     (t, msg.ts.isoformat(), msg.device, encode(msg).decode())))
        t_min = math.floor(t / 60.0) * 60.0
        for quantity, value in samples_of(msg):
            self._q.put(("INSERT INTO samples VALUES (?, ?, ?, ?)",
                         (t, msg.device, quantity, value)))
            self._q.put(("INSERT INTO samples_1m VALUES (?, ?, ?, ?, 1) ON CONFLICT"
                         "(device, quantity, t) DO UPDATE SET sum = sum + excluded.sum, "
                         "n = n + 1", (t_min, msg.device, quantity, value)))

    def put_setpoint(self, sp: Any) -> None:
        self._q.put(("INSERT INTO setpoints VALUES (?, ?, ?, ?)",
                     (sp.ts.timestamp(), sp.ts.isoformat(), sp.device, encode(sp).decode())))

    def put_stats(self, st: Any) -> None:
        self._q.put(("INSERT INTO solver_stats VALUES (?, ?, ?, ?, ?, ?, ?)",
                     (st.ts.timestamp(), st.ts.isoformat(), st.component, st.status,
                      float(st.solve_s), int(bool(st.fallback)), encode(st).decode())))

    def put_event(self, ts: dt.datetime, kind: str, component: str, reason: str) -> None:
        self._q.put(("INSERT INTO events VALUES (?, ?, ?, ?, ?)",
                     (ts.timestamp(), ts.isoformat(), kind, component, reason)))

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything queued so far is committed."""
        done = threading.Event()
        self._q.put(("__flush__", done))
        return done.wait(timeout_s)

    def close(self) -> None:
        """Commit what is queued and stop the writer (idempotent)."""
        if self._thread.is_alive():
            self._q.put(_STOP)
            self._thread.join(10.0)

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reads (own connection) --------------------------------------------------------------

    def plan(self, day: dt.date) -> PlanMessage | None:
        """The stored plan of local ``day``, or None (an unreadable one is logged and None)."""
        con = _connect(self.path)
        try:
            row = con.execute("SELECT message FROM plans WHERE day = ?",
                              (day.isoformat(),)).fetchone()
        finally:
            con.close()
        if row is None:
            return None
        try:
            return decode(row[0], PlanMessage)
        except MessageError as exc:
            log.error("stored plan of %s is unreadable: %s", day, exc)
            return None

    def rows(self, table: str, where: str = "", params: tuple = ()) -> list[tuple]:
        """All rows of ``table`` (one of the store's) matching an optional SQL ``where``."""
        if table not in ("plans",) + _TIMED:
            raise ValueError(f"unknown table {table!r}")
        con = _connect(self.path)
        try:
            sql = f"SELECT * FROM {table}" + (f" WHERE {where}" if where else "")
            return con.execute(sql, params).fetchall()
        finally:
            con.close()

    # -- queries of the web pages (own connection; every SQL of the API lives here) ----------

    def _query(self, sql: str, params: tuple = ()) -> list[tuple]:
        con = _connect(self.path)
        try:
            return con.execute(sql, params).fetchall()
        finally:
            con.close()

    def plan_days(self) -> list[dt.date]:
        """The local days that have a stored plan, oldest first."""
        return [dt.date.fromisoformat(r[0])
                for r in self._query("SELECT day FROM plans ORDER BY day")]

    def time_range(self) -> tuple[float, float] | None:
        """First and last measurement time in the store [epoch s], None when empty."""
        # Two subqueries: SQLite reads one end of the index for a lone MIN or MAX, but
        # scans the whole of it for both in one SELECT.
        row = self._query("SELECT (SELECT MIN(t) FROM measurements), "
                          "(SELECT MAX(t) FROM measurements)")[0]
        return None if row[0] is None else (float(row[0]), float(row[1]))

    def latest_measurements(self, window_s: float = 3600.0) -> dict[str, tuple[float, str]]:
        """The newest logged measurement of every device that logged in the last
        ``window_s`` of the store: ``{device: (t, message JSON)}`` (an index range, not a
        scan of the whole table)."""
        rows = self._query("SELECT device, MAX(t), message FROM measurements WHERE t >= "
                           "(SELECT MAX(t) FROM measurements) - ? GROUP BY device",
                           (float(window_s),))
        return {r[0]: (float(r[1]), r[2]) for r in rows}

    def last_solver_stats(self) -> tuple[float, str] | None:
        """The newest solver statistics ``(t, message JSON)``, None when there are none."""
        rows = self._query("SELECT t, message FROM solver_stats ORDER BY t DESC LIMIT 1")
        return (float(rows[0][0]), rows[0][1]) if rows else None

    def series(self, quantity: str, device: str, t0: float, t1: float,
               step_s: float) -> list[tuple[float, float]]:
        """Mean of one measured quantity of ``device`` per ``step_s`` bin in ``[t0, t1)``.

        Downsampling runs in SQLite (``GROUP BY`` on the bin) so that a day of 1-s rows
        never crosses into Python row by row.

        Parameters
        ----------
        quantity : str
            One of :data:`SERIES_SQL` (``gcp_p_kw``, ``bess_p_kw``, ``bess_soc``, ...).
        device : str
            Device id (a station ``EVCS1`` or one plug ``EVCS1/P1`` for ``plug_p_kw``).
        t0, t1 : float
            Range [epoch s].
        step_s : float
            Bin width [s]; each point is stamped at its bin's start.

        Returns
        -------
        list of (t_epoch_s, value)
        """
        dev, extra, key = device, (), {"gcp_p_kw": "pmu_p_kw"}.get(quantity, quantity)
        if quantity == "plug_p_kw":
            dev, plug = device.split("/", 1)
            extra, key = (plug,), f"plug_p_kw:{plug}"
        if step_s >= 60.0 and step_s % 60.0 == 0.0:
            rows = self._minute_means(dev, key, float(t0), float(t1), float(step_s))
            if rows:
                return rows
        rows = self._query("SELECT CAST(t / ? AS INTEGER) * ? AS bin, AVG(value) FROM samples "
                           "WHERE device = ? AND quantity = ? AND t >= ? AND t < ? "
                           "GROUP BY bin ORDER BY bin",
                           (float(step_s), float(step_s), dev, key, float(t0), float(t1)))
        if rows:
            return [(float(b), float(v)) for b, v in rows]
        # A store written before the samples table: the same means from the JSON messages.
        expr = SERIES_SQL[quantity]
        sql = (f"SELECT bin, AVG(v) FROM (SELECT CAST(t / ? AS INTEGER) * ? AS bin, {expr} AS v "
               "FROM measurements WHERE device = ? AND t >= ? AND t < ?) WHERE v IS NOT NULL "
               "GROUP BY bin ORDER BY bin")
        rows = self._query(sql, (float(step_s), float(step_s)) + extra
                           + (dev, float(t0), float(t1)))
        return [(float(b), float(v)) for b, v in rows]

    def _minute_means(self, dev: str, key: str, t0: float, t1: float,
                      step_s: float) -> list[tuple[float, float]]:
        """Bin means from the per-minute sums, the partial minutes at the ends from
        ``samples`` (exactly the means of the samples in ``[t0, t1)``)."""
        a = math.ceil(t0 / 60.0) * 60.0
        b = max(a, math.floor(t1 / 60.0) * 60.0)
        con = _connect(self.path)
        try:
            mid = con.execute("SELECT CAST(t / ? AS INTEGER) * ? AS bin, SUM(sum), SUM(n) "
                              "FROM samples_1m WHERE device = ? AND quantity = ? AND t >= ? "
                              "AND t < ? GROUP BY bin", (step_s, step_s, dev, key, a, b))
            acc = {float(k): [s, n] for k, s, n in mid}
            if not acc:
                return []
            ends = con.execute("SELECT CAST(t / ? AS INTEGER) * ? AS bin, SUM(value), COUNT(*) "
                               "FROM samples WHERE device = ? AND quantity = ? AND ((t >= ? "
                               "AND t < ?) OR (t >= ? AND t < ?)) GROUP BY bin",
                               (step_s, step_s, dev, key, t0, min(a, t1), max(b, t0), t1))
            for k, s, n in ends:
                cell = acc.setdefault(float(k), [0.0, 0])
                cell[0] += s
                cell[1] += n
        finally:
            con.close()
        return [(k, s / n) for k, (s, n) in sorted(acc.items()) if n]

    def setpoint_series(self, device: str, t0: float, t1: float) -> list[tuple[float, float]]:
        """Active power of every BESS set-point sent to ``device`` in ``[t0, t1)`` [kW]."""
        rows = self._query("SELECT t, json_extract(message, '$.p_kw') FROM setpoints "
                           "WHERE device = ? AND t >= ? AND t < ? ORDER BY t",
                           (device, float(t0), float(t1)))
        return [(float(t), float(v)) for t, v in rows if v is not None]

    def solver_stats(self, t0: float, t1: float, limit: int = 5000) -> list[dict]:
        """Solver statistics in ``[t0, t1)``, oldest first (``ts``, ``status``, ``solve_s``,
        ``fallback``, ``detail``)."""
        rows = self._query("SELECT ts, status, solve_s, fallback, "
                           "json_extract(message, '$.detail') FROM solver_stats "
                           "WHERE t >= ? AND t < ? ORDER BY t LIMIT ?",
                           (float(t0), float(t1), int(limit)))
        return [{"ts": r[0], "status": r[1], "solve_s": float(r[2]), "fallback": bool(r[3]),
                 "detail": r[4] or ""} for r in rows]

    def events(self, since: float | None = None, until: float | None = None,
               kind: str | None = None, component: str | None = None,
               limit: int = 500) -> list[dict]:
        """Events newest first, optionally after ``since`` / before ``until`` [epoch s] and
        of one ``kind`` or ``component``."""
        where, params = [], []
        for cond, value in (("t > ?", since), ("t < ?", until), ("kind = ?", kind),
                            ("component = ?", component)):
            if value is not None:
                where.append(cond)
                params.append(value)
        sql = ("SELECT t, ts, kind, component, reason FROM events"
               + (" WHERE " + " AND ".join(where) if where else "")
               + " ORDER BY t DESC, rowid DESC LIMIT ?")
        rows = self._query(sql, tuple(params) + (int(limit),))
        return [{"t_s": float(r[0]), "ts": r[1], "kind": r[2], "component": r[3],
                 "reason": r[4]} for r in rows]

    def ev_sessions(self, devices: list[str], t0: float, t1: float) -> list[dict]:
        """EV sessions seen in ``[t0, t1)``: one row per (station, plug, session id).

        Built in SQLite from the plug states of the 1-s log (``json_each`` over the plugs),
        so a day of rows is one query.
        """
        if not devices:
            return []
        marks = ",".join("?" * len(devices))
        sql = f"""
            SELECT m.device, json_extract(p.value, '$.plug') AS plug,
                   json_extract(p.value, '$.session_id') AS sid,
                   MIN(m.t), MAX(m.t),
                   MIN(json_extract(p.value, '$.soc')), MAX(json_extract(p.value, '$.soc')),
                   MAX(json_extract(p.value, '$.soc_target')),
                   MAX(json_extract(p.value, '$.e_delivered_kwh')),
                   MAX(json_extract(p.value, '$.e_ev_kwh')),
                   MAX(json_extract(p.value, '$.departure')),
                   MAX(json_extract(p.value, '$.p_kw'))
            FROM measurements AS m, json_each(m.message, '$.plugs') AS p
            WHERE m.device IN ({marks}) AND m.t >= ? AND m.t < ?
                  AND json_extract(p.value, '$.session_id') IS NOT NULL
            GROUP BY m.device, plug, sid ORDER BY MIN(m.t)"""
        rows = self._query(sql, tuple(devices) + (float(t0), float(t1)))
        out = []
        for r in rows:
            out.append({"station": r[0], "plug": r[1], "session_id": str(r[2]),
                        "start": _iso(r[3]), "end": _iso(r[4]),
                        "soc_first": r[5], "soc_last": r[6], "soc_target": r[7],
                        "e_delivered_kwh": r[8], "e_ev_kwh": r[9], "departure": r[10],
                        "p_max_seen_kw": r[11]})
        return out

    # -- writer thread -----------------------------------------------------------------------

    def _writer(self) -> None:
        con = _connect(self.path)
        pending = 0
        first_at = None
        next_prune = time.monotonic()
        try:
            while True:
                timeout = None if first_at is None else max(
                    0.0, first_at + self.commit_s - time.monotonic())
                try:
                    item = self._q.get(timeout=timeout)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    break
                if item is not None and item[0] == "__flush__":
                    if pending:
                        con.commit()
                        self.counters["commits"] += 1
                        pending, first_at = 0, None
                    item[1].set()
                    continue
                if item is not None:
                    try:
                        con.execute(*item)
                        pending += 1
                        self.counters["written"] += 1
                    except sqlite3.Error as exc:
                        self.counters["dropped"] += 1
                        log.error("store: write failed (%s): %s", item[0].split("(")[0], exc)
                    if first_at is None:
                        first_at = time.monotonic()
                if pending and time.monotonic() >= (first_at or 0.0) + self.commit_s:
                    con.commit()
                    self.counters["commits"] += 1
                    pending, first_at = 0, None
                if time.monotonic() >= next_prune:
                    self._prune(con)
                    next_prune = time.monotonic() + 3600.0
        finally:
            try:
                con.commit()
            finally:
                con.close()

    def _prune(self, con: sqlite3.Connection) -> None:
        cutoff = self.now().timestamp() - self.retention_days * 86400.0
        n = 0
        for table in _TIMED:
            n += con.execute(f"DELETE FROM {table} WHERE t < ?", (cutoff,)).rowcount
        con.commit()
        self.counters["pruned"] += n

    def prune_before(self, t: dt.datetime) -> int:
        """Delete timed rows before ``t`` now (also what retention does hourly)."""
        con = _connect(self.path)
        try:
            n = sum(con.execute(f"DELETE FROM {table} WHERE t < ?",
                                (t.timestamp(),)).rowcount for table in _TIMED)
            con.commit()
            return n
        finally:
            con.close()


def default_db_path(cfg) -> Path:
    """``realtime.db_path`` (relative to the config file), else ``$STATE_DIRECTORY``
    (systemd's ``StateDirectory=``), else ``$XDG_STATE_HOME/evdispatch`` (default
    ``~/.local/state/evdispatch``): where a daemon keeps its state, never the folder it
    happened to be started from. The folder is made when missing."""
    import os

    if cfg.realtime.db_path:
        return cfg.resolve(cfg.realtime.db_path)
    state = os.environ.get("STATE_DIRECTORY")
    if state:
        folder = Path(state.split(":")[0])
    else:
        xdg = os.environ.get("XDG_STATE_HOME")
        folder = (Path(xdg) if xdg else Path.home() / ".local" / "state") / "evdispatch"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / "evdispatch.db"
