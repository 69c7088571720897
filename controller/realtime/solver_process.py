"""The cycle's controller in a process of its own.

PIQP (and OSQP) hold Python's GIL for the whole solve: run in the daemon's worker thread, a
campus-size MPC solve stalls the event loop that serves every driver, the OCPP central
systems, the bus and the web page for as long as it lasts. :class:`SolverProcess` keeps the
controller (the :class:`~evdispatch.controller.realtime.mpc_adapter.MpcController` with its
warm solver) in one worker process; the cycle's worker thread only waits on a pipe for the
answer, which frees the GIL. A worker that dies is replaced on the next solve (the cycle it
died in takes the fallback, as for any failed solve).
"""

from __future__ import annotations

import logging
import signal
import socket
import subprocess
import sys
import threading
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

log = logging.getLogger(__name__)


def _serve(conn: Connection) -> None:
    """The worker: build the controller from the first message ``(factory, cfg)``, then
    answer one solve per message until the pipe closes (the daemon stopped or died)."""
    try:
        factory, cfg = conn.recv()
        controller = factory(cfg)
    except BaseException:
        conn.send(("error", traceback.format_exc(limit=4)))
        return
    conn.send(("ready", controller.name))
    while True:
        try:
            inputs = conn.recv()
        except (EOFError, OSError):
            return
        if inputs is None:
            return
        try:
            conn.send(("ok", controller.solve(inputs)))
        except Exception as exc:  # the daemon's cycle reports it and takes the fallback
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class SolverProcess:
    """A :class:`~evdispatch.controller.realtime.control.Controller` whose ``solve`` runs
    that of ``factory(cfg)`` in one worker process.

    Parameters
    ----------
    factory : callable
        ``factory(cfg) -> controller``, importable by name: the worker is a new interpreter
        (not a fork: the daemon has threads), its end of a socket pair the one link.
    cfg : SiteConfig
    start_timeout_s : float
        How long the worker may take to start and build its controller.

    Raises
    ------
    RuntimeError
        When the worker cannot build its controller (its traceback in the message).
    """

    def __init__(self, factory: Callable[[Any], Any], cfg, start_timeout_s: float = 120.0):
        self._factory, self._cfg = factory, cfg
        self._start_timeout_s = start_timeout_s
        self._lock = threading.Lock()
        self._proc = self._conn = None
        self.name = self._start()

    def _start(self) -> str:
        ours, theirs = socket.socketpair()
        proc = subprocess.Popen(
            [sys.executable, "-m", __name__, str(theirs.fileno())], pass_fds=(theirs.fileno(),),
            stdin=subprocess.DEVNULL)
        theirs.close()
        conn = Connection(ours.detach())
        try:
            conn.send((self._factory, self._cfg))
            kind, value = conn.recv() if conn.poll(self._start_timeout_s) else (
                "error", f"no answer within {self._start_timeout_s:g} s")
        except (EOFError, OSError) as exc:
            kind, value = "error", f"it exited ({exc or 'pipe closed'})"
        if kind != "ready":
            _end(proc, conn)
            raise RuntimeError(f"the solver process could not start: {value}")
        self._proc, self._conn = proc, conn
        return value

    @property
    def pid(self) -> int | None:
        """The worker's process id (None while none runs)."""
        return None if self._proc is None else self._proc.pid

    def solve(self, inputs):
        """The controller's decision for ``inputs``; blocks the calling thread (not the GIL).

        Raises RuntimeError when the worker died (a new one is started for the next solve)
        or when the controller raised."""
        with self._lock:
            if self._proc is None:
                self._start()
            try:
                self._conn.send(inputs)
                kind, value = self._conn.recv()
            except (EOFError, OSError) as exc:
                log.error("the solver process died (%s): a new one starts for the next solve",
                          exc or "pipe closed")
                self._stop()
                raise RuntimeError("the solver process died") from exc
            if kind != "ok":
                raise RuntimeError(value)
            return value

    def _stop(self) -> None:
        if self._proc is not None:
            _end(self._proc, self._conn)
        self._proc = self._conn = None

    def close(self) -> None:
        """Stop the worker (a solve in progress is abandoned)."""
        if self._proc is None:
            return
        try:  # a worker that is waiting exits on its own; one that is solving is stopped
            self._conn.send(None)
            self._proc.wait(1.0)
        except (OSError, subprocess.TimeoutExpired):
            pass
        self._stop()


def _end(proc: subprocess.Popen, conn: Connection) -> None:
    """Stop the worker if it still runs, and reap it."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    conn.close()


def main(argv=None) -> int:
    """The worker process: ``python -m evdispatch.controller.realtime.solver_process FD``."""
    argv = sys.argv[1:] if argv is None else argv
    # Ctrl-C in the daemon's terminal reaches its whole process group: the daemon stops the
    # worker itself; SIGTERM (the default action) ends it without a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _serve(Connection(int(argv[0])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
