"""PMU path benchmarks (called by ``benchmarks/bus.py``; also runnable alone).

1. C37.118.2 data-frame decode throughput [frames/s] of our codec (:mod:`evdispatch.drivers.c37118`),
   on the bare frame and through the stream splitter (CRC + framing + decode, as the driver
   does), against an independent parser from PyPI measured in the same run: the
   ``synchrophasor`` package (pyPMU, ``pip install synchrophasor``) when it is installed.
   Both parse the same bytes; their values are checked to agree before timing.
2. Latency from a device change (the PMU simulator's phasor set) to the PmuMeasurement
   carrying it on zenoh, over the real path: simulator -> C37.118/TCP -> driver -> zenoh
   (two peers on loopback) -> subscriber callback. Median and p99 [ms]. Changes happen at a
   random phase of the publish period, so the figure includes the wait for the next frame
   (50 frames/s) and for the next publication (``publish_hz``, the decimation).

Rates are the median of 5 timed runs.

    python -m benchmarks._bus_pmu [--quick] [--decode-only]
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import collections.abc
import math
import random
import statistics
import threading
import time
import uuid

from benchmarks._latency import free_port, latency_stats, zenoh_peers
from evdispatch.drivers import c37118 as c

# --------------------------------------------------------------------------- frames


def _frames() -> dict[str, tuple[c.ConfigFrame, bytes]]:
    """Representative streams: one PMU float-polar; four PMUs integer-rectangular."""
    single = c.ConfigFrame(
        1,
        (
            c.PmuConfig(
                "PMU-B01",
                1,
                (
                    c.PhasorChannel("VA"),
                    c.PhasorChannel("VB"),
                    c.PhasorChannel("VC"),
                    c.PhasorChannel("V1"),
                    c.PhasorChannel("IA", True),
                    c.PhasorChannel("IB", True),
                    c.PhasorChannel("IC", True),
                    c.PhasorChannel("I1", True),
                ),
                (c.AnalogChannel("P"), c.AnalogChannel("Q")),
                (c.DigitalWord(),),
                # FREQ as int16: pyPMU range-checks a float FREQ to +-32.767 (a deviation), whereas
                # C37.118.2-2011 sends the actual frequency in float; int16 is read alike by both
                polar=True,
                phasor_float=True,
                analog_float=True,
                freq_float=False,
            ),
        ),
        data_rate=50,
    )
    multi = c.ConfigFrame(
        10,
        tuple(
            c.PmuConfig(
                f"PMU-B0{k}",
                k,
                (
                    c.PhasorChannel("V1", False, 1000),
                    c.PhasorChannel("I1", True, 10000),
                    c.PhasorChannel("I2", True, 10000),
                ),
                (),
                (c.DigitalWord(),),
                polar=False,
                phasor_float=False,
                analog_float=False,
                freq_float=False,
            )
            for k in range(1, 5)
        ),
        data_rate=50,
    )
    out = {}
    for name, cfg in (
        ("1 PMU, 8 phasors float polar, 2 float analogs, 1 digital", single),
        ("4 PMUs x 3 phasors int16 rectangular, 1 digital", multi),
    ):
        codec = c.DataCodec(cfg)
        pmus = []
        for p in cfg.pmus:
            ph = tuple(
                (230.0 + i, 0.1 * i) if p.polar else (200.0 + i, -50.0 + i)
                for i, _ in enumerate(p.phasors)
            )
            pmus.append(
                c.PmuData(
                    0,
                    ph,
                    50.01,
                    0.02,
                    tuple(1.0 for _ in p.analogs),
                    tuple(1 for _ in p.digitals),
                    polar=p.polar,
                )
            )
        out[name] = (
            cfg,
            codec.encode(c.DataFrame(cfg.idcode, 1_765_000_000, 250_000, tuple(pmus))),
        )
    return out


#: Decode throughput target of the issue [frames/s].
TARGET_FRAMES_S = 20000


def _rate(fn, n: int, repeats: int = 5) -> float:
    """Calls of ``fn`` per second: the median of ``repeats`` timed runs of ``n`` calls."""
    fn()  # warm up
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def _peer():
    """The independent parser, or (None, reason)."""
    try:
        if not hasattr(collections, "Sequence"):  # pyPMU 1.0.0a0 predates Python 3.10
            collections.Sequence = collections.abc.Sequence
        from importlib.metadata import version

        from synchrophasor import frame as pypmu

        return pypmu, f"synchrophasor {version('synchrophasor')} (pyPMU)"
    except Exception as exc:  # not installed or broken: the ratio is then missing
        return None, f"synchrophasor not available: {type(exc).__name__}: {exc}"


def decode_throughput(n: int = 20000) -> list[dict]:
    """Frames/s of our decoder and of the peer on the same bytes."""
    pypmu, peer_name = _peer()
    rows = []
    for name, (cfg, raw) in _frames().items():
        codec = c.DataCodec(cfg)
        ours = _rate(lambda raw=raw, codec=codec: codec.decode(raw), n)
        stream = raw * 100

        def split_and_decode(stream=stream, codec=codec):
            sp = c.FrameSplitter()
            for f in sp.feed(stream):
                codec.decode(f)

        ours_stream = _rate(split_and_decode, max(1, n // 100)) * 100
        row = {
            "benchmark": "c37118 decode",
            "frame": name,
            "frame_bytes": len(raw),
            "ours_frames_s": round(ours),
            "ours_stream_frames_s": round(ours_stream),
            "peer": peer_name,
            "peer_frames_s": None,
            "ratio": None,
            "agree": None,
            "target_frames_s": TARGET_FRAMES_S,
        }
        if pypmu is not None:
            their_cfg = pypmu.CommonFrame.convert2frame(c.encode_frame(cfg))
            theirs = pypmu.CommonFrame.convert2frame(raw, their_cfg)
            row["agree"] = _agree(codec.decode(raw), theirs, cfg)
            peer = _rate(
                lambda raw=raw, tc=their_cfg: pypmu.CommonFrame.convert2frame(raw, tc),
                max(1, n // 10),
            )
            row["peer_frames_s"] = round(peer)
            row["ratio"] = round(ours / peer, 1)
        rows.append(row)
    return rows


def _agree(ours: c.DataFrame, theirs, cfg: c.ConfigFrame) -> bool:
    """Same frequency and phasor magnitudes from both parsers."""
    freqs = theirs.get_freq()
    phs = theirs.get_phasors()
    if len(cfg.pmus) == 1:
        freqs, phs = [freqs], [phs]
    for p, d, f_their, ph_their in zip(cfg.pmus, ours.pmus, freqs, phs, strict=True):
        f = f_their if p.freq_float else p.f_nom_hz + f_their / 1000.0
        if not math.isclose(f, d.freq_hz, rel_tol=1e-6):
            return False
        for (m_ours, _), ph in zip(d.phasors_polar(), ph_their, strict=True):
            if not math.isclose(m_ours, ph[0], rel_tol=1e-6):
                return False
    return True


# --------------------------------------------------------------------------- latency


async def _latency(n: int, publish_hz: float) -> dict:
    from evdispatch.bus import keys
    from evdispatch.clock import SimClock
    from evdispatch.drivers.pmu_c37118 import PmuDriver
    from evdispatch.drivers.pmu_c37118.config import PmuDevice
    from evdispatch.messages import PmuMeasurement
    from evdispatch.sim_devices.pmu import PmuSimulator

    prefix = f"bench{uuid.uuid4().hex[:8]}"
    port = free_port()
    observer, drv_bus = zenoh_peers(prefix)
    dev = PmuDevice(id="PMU-BENCH", driver="pmu_c37118", host="127.0.0.1", port=port,
                    idcode=7, bus="B01", publish_hz=publish_hz, timeout_s=1.0)
    sim = PmuSimulator(dev, SimClock(), kv=20.0)
    lock = threading.Lock()
    state = {"marker": None, "t0": 0.0, "done": threading.Event(), "lat": []}
    rng = random.Random(1)

    def on_meas(_key, m):
        with lock:
            mk = state["marker"]
            if mk is not None and m.valid and abs(m.v_pu - mk) < 1e-7:
                state["lat"].append(time.perf_counter() - state["t0"])
                state["marker"] = None
                state["done"].set()

    sub = observer.subscribe(keys.meas(prefix, "PMU-BENCH"), on_meas, expected=PmuMeasurement)
    drv = PmuDriver(dev, drv_bus, v_base_v=20e3 / math.sqrt(3))
    await sim.start()
    task = asyncio.create_task(drv.run())
    try:
        deadline = time.monotonic() + 20
        while drv.counters["published"] - drv.counters["invalid_published"] < 3:
            if time.monotonic() > deadline:
                raise RuntimeError("PMU driver did not start publishing")
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)  # let zenoh routes settle
        for k in range(n):
            value = 1.0 + 1e-4 * ((k % 400) + 1)
            state["done"].clear()
            with lock:
                state["marker"] = value
                state["t0"] = time.perf_counter()
            sim.set_state(value, 0.0)
            t_end = time.monotonic() + 2.0
            while not state["done"].is_set() and time.monotonic() < t_end:
                await asyncio.sleep(0.0005)
            # the next change at a uniformly random phase of the publish period
            await asyncio.sleep(rng.uniform(0.0, 1.0 / publish_hz))
    finally:
        drv.stop()
        await asyncio.gather(task, return_exceptions=True)
        await sim.stop()
        sub.close()
        drv_bus.close()
        observer.close()
    stats = latency_stats(state["lat"])
    return {
        "benchmark": "device change -> zenoh measurement",
        "protocol": "pmu_c37118",
        "publish_hz": publish_hz,
        "frames_per_s": sim.data_rate,
        **stats,
        "n": n,
        "received": stats["n"],
        "bad_frames": drv.counters["bad_frames"],
    }


def latency(n: int = 1000, publish_hz: float = 50.0) -> dict:
    """Latency of the PMU path (see the module docstring)."""
    return asyncio.run(_latency(n, publish_hz))


# --------------------------------------------------------------------------- entry


def run(quick: bool = False, decode_only: bool = False) -> list[dict]:
    """All PMU-path figures: decode throughput (with the peer ratio) and latencies."""
    rows = decode_throughput(5000 if quick else 20000)
    if decode_only:
        return rows
    rows.append(latency(100 if quick else 1000, publish_hz=50.0))
    rows.append(latency(30 if quick else 200, publish_hz=10.0))
    return rows


def _print(rows: list[dict]) -> None:
    for r in rows:
        if r["benchmark"] == "c37118 decode":
            ratio = f"{r['ratio']}x" if r["ratio"] is not None else "n/a"
            print(
                f"C37.118 decode [{r['frame']}, {r['frame_bytes']} B]: ours "
                f"{r['ours_frames_s']:,} frames/s (stream {r['ours_stream_frames_s']:,}), "
                f"{r['peer']}: {r['peer_frames_s'] or 'n/a'} frames/s, ratio {ratio}, "
                f"values agree: {r['agree']}; target {r['target_frames_s']:,}: "
                f"{'PASS' if r['ours_stream_frames_s'] >= r['target_frames_s'] else 'FAIL'}"
            )
        else:
            print(
                f"PMU device change -> zenoh (publish {r['publish_hz']:g} Hz, "
                f"{r['frames_per_s']} frames/s): median {r['median_ms']} ms, p99 "
                f"{r['p99_ms']} ms, max {r['max_ms']} ms over {r['received']}/{r['n']}"
            )


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames and round trips")
    ap.add_argument("--decode-only", action="store_true",
                    help="only the decode throughput (no sockets, no zenoh)")
    args = ap.parse_args()
    _print(run(quick=args.quick, decode_only=args.decode_only))
