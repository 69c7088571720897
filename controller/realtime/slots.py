"""Plan slots: the one slot arithmetic of the real-time side.

A plan's slots start at its ``t0`` (a local midnight, in UTC) and are ``dt_s`` long; a DST
day has 276 or 300 of them, which needs nothing special here because every instant is an
aware UTC time. The GCP meter integrates on the grid of the same slot length anchored at the
Unix epoch: a local midnight lies on it whenever the zone's UTC offset is a whole multiple
of the slot length (every zone's offset is a multiple of 15 min), so the meter's slot and
the plan's slot holding an instant are the same interval.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
#: An instant this close before a boundary counts in the next slot [s] (float rounding).
_TOL_S = 1e-6


@dataclass(frozen=True)
class SlotGrid:
    """Slots of ``dt_s`` seconds from ``t0``; ``n`` of them, or unbounded when None."""

    t0: dt.datetime
    dt_s: float
    n: int | None = None

    @classmethod
    def of_plan(cls, plan) -> SlotGrid:
        """The slots of a plan (a :class:`~evdispatch.messages.PlanMessage` or a view with
        ``t0``, ``dt_s`` and ``p_dp_kw``)."""
        return cls(plan.t0, float(plan.dt_s), len(plan.p_dp_kw))

    @classmethod
    def epoch(cls, dt_s: float) -> SlotGrid:
        """Unbounded slots of ``dt_s`` from the Unix epoch (the GCP meter's)."""
        return cls(_EPOCH, float(dt_s))

    def index_s(self, t_s: float) -> int:
        """Index of the slot holding the epoch time ``t_s`` [s] (may lie outside 0..n-1)."""
        return math.floor((t_s - self.t0.timestamp() + _TOL_S) / self.dt_s)

    def index(self, t: dt.datetime) -> int:
        """Index of the slot holding ``t`` (may lie outside 0..n-1)."""
        return self.index_s(t.timestamp())

    def slot(self, t: dt.datetime) -> int | None:
        """Index of the slot holding ``t``, None outside the grid."""
        k = self.index(t)
        return k if k >= 0 and (self.n is None or k < self.n) else None

    def start(self, k: int) -> dt.datetime:
        """Start of slot ``k`` (aware UTC)."""
        return self.t0 + dt.timedelta(seconds=k * self.dt_s)

    def start_s(self, k: int) -> float:
        """Start of slot ``k`` as epoch seconds."""
        return self.t0.timestamp() + k * self.dt_s

    def seconds_left(self, t: dt.datetime) -> float:
        """Time from ``t`` to the end of its slot [s]."""
        return max(0.0, self.start_s(self.index(t) + 1) - t.timestamp())
