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
"""

from __future__ import annotations

import datetime as dt
import logging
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
"""

#: Tables with a time column ``t`` that retention prunes.
_TIMED = ("measurements", "setpoints", "solver_stats", "events")

_STOP = object()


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

    def __init__(self, path: str | Path, retention_days: float = 30.0, commit_s: float = 1.0,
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
