"""Helpers shared by the bus latency benchmarks (``bus.py``, ``_bus_can.py``, ``_bus_pmu.py``).

A free loopback port, two zenoh peers on loopback TCP, and the median/p99/max row of a list of
latency samples: one definition of p99 for every row of the latency table.
"""

from __future__ import annotations

import socket
import statistics

from controller.bus import Bus


def free_port() -> int:
    """A TCP port on 127.0.0.1 free at the time of the call."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def latency_stats(samples_s: list[float]) -> dict:
    """``n``, ``median_ms``, ``p99_ms``, ``max_ms`` of latency samples in seconds.

    p99 is the nearest-rank percentile; with no samples the three figures are None.
    """
    ms = sorted(1e3 * x for x in samples_s)
    if not ms:
        return {"n": 0, "median_ms": None, "p99_ms": None, "max_ms": None}
    p99 = ms[min(len(ms) - 1, max(0, round(0.99 * len(ms)) - 1))]
    return {
        "n": len(ms),
        "median_ms": round(statistics.median(ms), 3),
        "p99_ms": round(p99, 3),
        "max_ms": round(ms[-1], 3),
    }


def zenoh_peers(prefix: str) -> tuple[Bus, Bus]:
    """Two buses on loopback TCP, the second connecting to the first."""
    pa, pb = free_port(), free_port()
    a = Bus.open({"prefix": prefix, "zenoh": {"listen": [f"tcp/127.0.0.1:{pa}"]}})
    b = Bus.open(
        {
            "prefix": prefix,
            "zenoh": {"listen": [f"tcp/127.0.0.1:{pb}"], "connect": [f"tcp/127.0.0.1:{pa}"]},
        }
    )
    return a, b
