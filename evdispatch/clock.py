"""The one clock of a simulation: real time, accelerated, or manual (lock-step).

Simulated time runs ``speed`` times faster than the monotonic wall clock, starting at
``start`` (aware UTC; default: now). With ``speed=None`` the clock is manual: time moves
only when :meth:`SimClock.advance` is called, and :meth:`SimClock.sleep` returns when the
clock has been advanced past its deadline, so a test or a lock-step run does not depend on
how loaded the machine is. Simulators, the plant and drivers read the same clock so that
their states and validity times agree at any instant.

Across processes, every process builds its clock from the same ``(start, epoch, speed)``
triple (:meth:`SimClock.spec`, :meth:`SimClock.from_spec`, the environment variable
``EVDISPATCH_CLOCK`` read by :func:`clock_from_env`): simulated time is then
``start + speed * (wall - epoch)`` on the system's wall clock (``time.time()``), the same
instant in every process; before ``epoch`` it holds at ``start``. The epoch may be given as
a file (``@PATH`` in the spec) that one process writes once the others are ready
(:meth:`SimClock.set_epoch`): until it exists the clock holds at ``start``.

It is part of the bus contract (it imports nothing else of the project), so drivers can take
it as their time source without depending on the simulators.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import heapq
import itertools
import os
import threading
import time

#: Environment variable carrying the shared clock of a multi-process simulation.
CLOCK_ENV = "EVDISPATCH_CLOCK"
#: How often a clock waiting for its epoch file looks for it [s, wall clock].
EPOCH_POLL_S = 0.02


class SimClock:
    """Simulation clock.

    Parameters
    ----------
    speed : float or None
        Simulated seconds per wall-clock second (> 0); 1.0 is real time. None makes a manual
        clock that only :meth:`advance` moves.
    start : datetime, optional
        Simulated time at creation (aware; converted to UTC). Default: now.
    epoch : float, optional
        Wall-clock instant (``time.time()``, [s since 1970]) at which simulated time is
        ``start``; the clock then reads the shared wall clock, so clocks of several processes
        built with the same (start, epoch, speed) agree. Default: the creation instant, on
        the monotonic clock of this process.
    epoch_file : str or Path, optional
        Instead of ``epoch``: a file holding it (a number), read once it exists; the clock
        holds at ``start`` until then.
    """

    def __init__(self, speed: float | None = 1.0, start: dt.datetime | None = None,
                 epoch: float | None = None, epoch_file=None):
        if speed is not None and not speed > 0:
            raise ValueError(f"SimClock speed must be > 0 or None (manual), got {speed!r}")
        if start is None:
            start = dt.datetime.now(dt.UTC)
        elif start.tzinfo is None or start.utcoffset() is None:
            raise ValueError(f"SimClock start must be timezone-aware, got {start!r}")
        self.speed = None if speed is None else float(speed)
        self.start = start.astimezone(dt.UTC)
        if (epoch is not None or epoch_file is not None) and self.speed is None:
            raise ValueError("SimClock: a manual clock (speed=None) takes no epoch")
        if epoch is not None and epoch_file is not None:
            raise ValueError("SimClock: give epoch or epoch_file, not both")
        self._epoch = None if epoch is None else float(epoch)
        self.epoch_file = None if epoch_file is None else str(epoch_file)
        self._t0 = time.monotonic()
        self._manual_s = 0.0
        self._lock = threading.Lock()
        # Sleepers of a manual clock: (deadline [sim s], tie-breaker, future).
        self._sleepers: list[tuple[float, int, asyncio.Future]] = []
        self._tie = itertools.count()

    @property
    def manual(self) -> bool:
        """True when only :meth:`advance` moves the clock."""
        return self.speed is None

    @property
    def shared(self) -> bool:
        """True when the clock reads the shared wall clock (an epoch or an epoch file)."""
        return self._epoch is not None or self.epoch_file is not None

    @property
    def epoch(self) -> float | None:
        """The wall-clock instant of ``start`` [s since 1970]; None while the epoch file
        does not exist yet (or for an unshared clock)."""
        if self._epoch is None and self.epoch_file is not None:
            try:
                with open(self.epoch_file) as f:
                    self._epoch = float(f.read())
            except (FileNotFoundError, ValueError):  # not written (or not completely) yet
                return None
        return self._epoch

    def set_epoch(self, epoch: float) -> None:
        """Write the epoch file (atomically): every clock of this spec starts at ``epoch``."""
        if self.epoch_file is None:
            raise ValueError("set_epoch(): this clock has no epoch file")
        tmp = f"{self.epoch_file}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            f.write(repr(float(epoch)))
        os.replace(tmp, self.epoch_file)
        self._epoch = float(epoch)

    def elapsed_s(self) -> float:
        """Simulated seconds since the clock was created (or since its epoch) [s]."""
        if self.speed is None:
            return self._manual_s
        if self.shared:
            epoch = self.epoch
            return 0.0 if epoch is None else max(0.0, time.time() - epoch) * self.speed
        return (time.monotonic() - self._t0) * self.speed

    def now(self) -> dt.datetime:
        """Current simulated time (aware UTC)."""
        return self.start + dt.timedelta(seconds=self.elapsed_s())

    def wall_s(self, sim_seconds: float) -> float:
        """Wall-clock duration of ``sim_seconds`` simulated seconds [s] (0 when manual)."""
        if self.speed is None:
            return 0.0
        return sim_seconds / self.speed

    def advance(self, dt_s: float) -> None:
        """Move a manual clock forward by ``dt_s`` simulated seconds and wake the sleepers
        whose deadline has passed (callable from any thread)."""
        if self.speed is not None:
            raise RuntimeError("advance() is for a manual clock (SimClock(speed=None))")
        if dt_s < 0:
            raise ValueError(f"a clock cannot go back (dt_s={dt_s!r})")
        with self._lock:
            self._manual_s += float(dt_s)
            due = []
            while self._sleepers and self._sleepers[0][0] <= self._manual_s:
                due.append(heapq.heappop(self._sleepers)[2])
        for fut in due:
            fut.get_loop().call_soon_threadsafe(_wake, fut)

    async def sleep(self, sim_seconds: float) -> None:
        """Sleep ``sim_seconds`` of simulated time."""
        if self.shared:
            # Sleep to the wall instant of the deadline, so that sleeps do not drift from
            # the shared clock (and one that starts before the epoch waits for it).
            deadline = self.elapsed_s() + max(0.0, sim_seconds)
            while (epoch := self.epoch) is None:
                await asyncio.sleep(EPOCH_POLL_S)
            await asyncio.sleep(max(0.0, epoch + deadline / self.speed - time.time()))
            return
        if self.speed is not None:
            await asyncio.sleep(max(0.0, sim_seconds) / self.speed)
            return
        fut = asyncio.get_running_loop().create_future()
        with self._lock:
            deadline = self._manual_s + max(0.0, sim_seconds)
            if deadline <= self._manual_s:
                fut.set_result(None)
            else:
                heapq.heappush(self._sleepers, (deadline, next(self._tie), fut))
        # Yield at least once, as asyncio.sleep(0) would, so a loop of sleeps cannot starve.
        await asyncio.sleep(0)
        await fut


    def spec(self) -> str:
        """``START,EPOCH,SPEED`` (ISO UTC, wall seconds or ``@`` and the epoch file,
        simulated s per wall s): the text :meth:`from_spec` turns into the same clock in
        another process."""
        if not self.shared:
            raise ValueError("spec(): only a clock with an epoch or epoch file can be shared")
        epoch = f"@{self.epoch_file}" if self.epoch_file is not None else repr(self._epoch)
        return f"{self.start.isoformat()},{epoch},{self.speed!r}"

    @classmethod
    def from_spec(cls, text: str) -> SimClock:
        """The clock of :meth:`spec` text ``START,EPOCH,SPEED``.

        Raises
        ------
        ValueError
            One line naming the part that is wrong.
        """
        parts = [p.strip() for p in str(text).split(",")]
        if len(parts) != 3:
            raise ValueError(f"clock spec {text!r}: expected START,EPOCH,SPEED")
        epoch_file = parts[1][1:] if parts[1].startswith("@") else None
        if epoch_file is not None:
            if not epoch_file:
                raise ValueError(f"clock spec {text!r}: '@' needs the epoch file's path")
            parts[1] = "0"
        try:
            start = dt.datetime.fromisoformat(parts[0])
        except ValueError:
            raise ValueError(f"clock spec {text!r}: START is not an ISO time") from None
        if start.tzinfo is None:
            raise ValueError(f"clock spec {text!r}: START needs a UTC offset")
        try:
            epoch, speed = float(parts[1]), float(parts[2])
        except ValueError:
            raise ValueError(f"clock spec {text!r}: EPOCH and SPEED must be numbers") from None
        if epoch_file is not None:
            return cls(speed=speed, start=start, epoch_file=epoch_file)
        return cls(speed=speed, start=start, epoch=epoch)


def clock_from_env(environ=None) -> SimClock | None:
    """The shared clock of ``$EVDISPATCH_CLOCK`` (see :meth:`SimClock.from_spec`), or None
    when the variable is unset or empty."""
    text = (os.environ if environ is None else environ).get(CLOCK_ENV, "").strip()
    return SimClock.from_spec(text) if text else None


def _wake(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_result(None)


async def sleep_or_stop(sleep, seconds: float, stop: asyncio.Event) -> bool:
    """Await ``sleep(seconds)`` (a clock's sleep) or ``stop``, whichever comes first; True
    when ``stop`` is set."""
    sleeper = asyncio.ensure_future(sleep(seconds))
    stopper = asyncio.ensure_future(stop.wait())
    try:
        await asyncio.wait({sleeper, stopper}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in (sleeper, stopper):
            t.cancel()
        await asyncio.gather(sleeper, stopper, return_exceptions=True)
    return stop.is_set()
