"""The shared simulation clock: real time (``speed=1``) or accelerated.

Simulated time runs ``speed`` times faster than the monotonic wall clock, starting at
``start`` (aware UTC; default: now). Every simulator and the plant read the same clock so
that their states agree at any instant.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import time


class SimClock:
    """Simulation clock.

    Parameters
    ----------
    speed : float
        Simulated seconds per wall-clock second (> 0); 1.0 is real time.
    start : datetime, optional
        Simulated time at creation (aware; converted to UTC). Default: now.
    """

    def __init__(self, speed: float = 1.0, start: dt.datetime | None = None):
        if not speed > 0:
            raise ValueError(f"SimClock speed must be > 0, got {speed!r}")
        if start is None:
            start = dt.datetime.now(dt.UTC)
        elif start.tzinfo is None or start.utcoffset() is None:
            raise ValueError(f"SimClock start must be timezone-aware, got {start!r}")
        self.speed = float(speed)
        self.start = start.astimezone(dt.UTC)
        self._t0 = time.monotonic()

    def elapsed_s(self) -> float:
        """Simulated seconds since the clock was created [s]."""
        return (time.monotonic() - self._t0) * self.speed

    def now(self) -> dt.datetime:
        """Current simulated time (aware UTC)."""
        return self.start + dt.timedelta(seconds=self.elapsed_s())

    def wall_s(self, sim_seconds: float) -> float:
        """Wall-clock duration of ``sim_seconds`` simulated seconds [s]."""
        return sim_seconds / self.speed

    async def sleep(self, sim_seconds: float) -> None:
        """Sleep ``sim_seconds`` of simulated time."""
        await asyncio.sleep(max(0.0, sim_seconds) / self.speed)
