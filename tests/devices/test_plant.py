"""The grid twin: its voltages are our load flow's, power balances, PMUs stream its phasors."""

from __future__ import annotations

import asyncio
import datetime as dt
import math
import time

import numpy as np
import pandas as pd
import pytest

from evdispatch.bus import keys
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.controller.hil.realization import load_profiles
from evdispatch.drivers.pmu_c37118 import PmuDriver
from evdispatch.errors import DataError
from evdispatch.messages import PmuMeasurement
from evdispatch.paths import CONFIG_DIR
from evdispatch.physics import loadflow
from evdispatch.sim_devices.bess import BessSim
from evdispatch.sim_devices.evcs import EvcsSimulator
from evdispatch.sim_devices.plant import Plant, Profiles
from evdispatch.sim_devices.pmu import PmuSimulator
from tests.support.devices import terminate

START = dt.datetime(2016, 6, 16, 10, 0, tzinfo=dt.UTC)


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG_DIR / "ell-sim.yaml")


def day_profiles(cfg) -> Profiles:
    times = pd.date_range(START - dt.timedelta(hours=1), periods=3, freq="1h")
    res = cfg.resources
    return Profiles(
        times,
        p_load_kw={ld.id: np.array([0.5, 0.8, 0.6]) * ld.p_peak_kw for ld in res.loads},
        q_load_kvar={ld.id: np.array([0.1, 0.2, 0.1]) * ld.p_peak_kw for ld in res.loads},
        p_pv_kw={pv.id: np.array([0.3, 0.7, 0.5]) * pv.kwp for pv in res.pv},
    )


def devices(cfg, clock):
    """Real BESS and EVCS simulators (servers not started: the plant only steps physics)."""
    res = cfg.resources
    out = {}
    for b in res.bess:
        sim = BessSim(b, cfg.device(b.id), clock, heartbeat_timeout_s=None)
        sim.enabled = True
        out[b.id] = sim
    out["BESS1"].p_set_kw, out["BESS1"].q_set_kvar = 80.0, 10.0     # charging
    out["BESS2"].p_set_kw, out["BESS2"].q_set_kvar = -20.0, -5.0    # discharging
    for e in res.evcs:
        out[e.id] = EvcsSimulator(e, cfg.device(e.id), clock, preparing_s=0.0)
    plug = res.evcs[0].plugs[0].id
    out["EVCS1"].add_session({"arrival": START - dt.timedelta(minutes=5),
                              "departure": START + dt.timedelta(hours=2), "e_kwh": 60.0,
                              "soc_arrival": 0.3, "soc_target": 0.8, "p_max_kw": 120.0,
                              "plug_id": plug})
    return out


def test_plant_voltages_are_the_load_flow_and_power_balances(cfg):
    clock = SimClock(speed=1.0, start=START)
    sims = devices(cfg, clock)
    pmus = [PmuSimulator(d, clock, kv=next(b.kv for b in cfg.grid.buses if b.id == d.bus),
                         current_name="I1", port=0)
            for d in cfg.devices if d.driver == "pmu_c37118"]
    plant = Plant(cfg, clock, day_profiles(cfg), devices=sims, pmus=pmus)
    for _ in range(5):
        state = plant.step(2.0)  # ramps the converters, plugs the EV in, charges
    assert state.converged and plant.counters["not_converged"] == 0
    net = plant.net

    # injections: p_node = p_load - p_pv + p_evcs + p_bess at the configured buses
    p_load, q_load, p_pv = plant.profiles.at(state.t)
    exp_p, exp_q = np.zeros(net.n_bus), np.zeros(net.n_bus)
    res = cfg.resources
    for ld in res.loads:
        exp_p[net.bus_index(ld.bus)] += p_load[ld.id]
        exp_q[net.bus_index(ld.bus)] += q_load[ld.id]
    for pv in res.pv:
        exp_p[net.bus_index(pv.bus)] -= p_pv[pv.id]
    for rid in ("BESS1", "BESS2", "EVCS1", "EVCS2"):
        r = next(x for x in [*res.bess, *res.evcs] if x.id == rid)
        exp_p[net.bus_index(r.bus)] += sims[rid].p_kw
        exp_q[net.bus_index(r.bus)] += sims[rid].q_kvar
    np.testing.assert_allclose(state.p_kw, exp_p, atol=1e-12)
    np.testing.assert_allclose(state.q_kvar, exp_q, atol=1e-12)
    assert sims["BESS1"].p_kw > 0 and sims["BESS2"].p_kw < 0 and sims["EVCS1"].p_kw > 0
    assert sims["EVCS2"].p_kw == 0.0

    # voltages: those of our load flow solved independently, and they satisfy the equations
    lf = loadflow.solve(net, exp_p, exp_q)
    np.testing.assert_allclose(state.v, lf.v, atol=1e-9)
    assert np.abs(loadflow.mismatch_kva(net, state.v, exp_p, exp_q)).max() < 1e-6

    # power balance at the GCP: import = sum of the injections + losses, losses >= 0
    assert state.losses_kw > 0
    assert state.p_gcp_kw == pytest.approx(exp_p.sum() + state.losses_kw, abs=1e-6)
    assert state.parts_kw["BESS1"] == sims["BESS1"].p_kw
    assert sum(state.parts_kw.values()) == pytest.approx(exp_p.sum(), abs=1e-9)

    # every PMU simulator holds the true phasor of its bus; at the slack the GCP current
    for pmu in pmus:
        v = state.v[net.bus_index(pmu.bus_id)]
        assert pmu.v_pu == pytest.approx(abs(v), abs=1e-12)
        assert pmu.v_angle_rad == pytest.approx(np.angle(v), abs=1e-12)
    gcp = next(p for p in pmus if p.bus_id == "B01")
    s_kva = math.hypot(state.p_gcp_kw, state.q_gcp_kvar)
    assert gcp.i_a == pytest.approx(s_kva * 1e3 / (math.sqrt(3) * 20e3 * gcp.v_pu), rel=1e-9)
    # B02 -> B05 line current, consistent with the load flow's magnitude
    b02 = next(p for p in pmus if p.bus_id == "B02")
    assert b02.i_a == pytest.approx(state.i_a[net.branch_index("L02-05")], rel=1e-9)


@pytest.mark.parametrize("unit", ["ns", "s"])  # pandas 3 parses times to s or us
def test_profiles_interpolate_and_hold_edges(unit):
    times = pd.date_range("2016-06-16 00:00", periods=3, freq="1h", tz="UTC").as_unit(unit)
    pr = Profiles(times, {"L": np.array([0.0, 10.0, 20.0])}, {"L": np.zeros(3)},
                  {"PV": np.array([0.0, 4.0, 0.0])})
    p, q, pv = pr.at(dt.datetime(2016, 6, 16, 0, 30, tzinfo=dt.UTC))
    assert p["L"] == pytest.approx(5.0) and pv["PV"] == pytest.approx(2.0)
    p, _, _ = pr.at(dt.datetime(2016, 6, 17, tzinfo=dt.UTC))
    assert p["L"] == 20.0
    with pytest.raises(DataError):
        Profiles(times.tz_localize(None), {"L": np.zeros(3)})
    with pytest.raises(DataError):
        Profiles(times, {"L": np.zeros(2)})


def test_plant_without_profiles_and_unknown_resource(cfg):
    plant = Plant(cfg, SimClock(start=START))
    state = plant.step(1.0)
    assert state.converged
    np.testing.assert_allclose(np.abs(state.v), 1.0, atol=1e-12)
    assert state.p_gcp_kw == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(KeyError):
        plant.attach("NOPE", object())


@pytest.mark.slow  # reads a day of the real data sets
def test_load_profiles_from_the_data_sets(cfg, data_dir):
    pr = load_profiles(cfg, dt.date(2016, 6, 16), data_dir=data_dir)
    assert len(pr.times) == 96 and str(pr.times.tz) == "UTC"
    assert pr.times[0] == pd.Timestamp("2016-06-15 22:00", tz="UTC")  # local midnight
    for ld in cfg.resources.loads:
        p = pr.p_load_kw[ld.id]
        assert p.min() >= 0 and 0.3 * ld.p_peak_kw < p.max() <= ld.p_peak_kw + 1e-9
    for pv in cfg.resources.pv:
        p = pr.p_pv_kw[pv.id]
        assert p.min() >= 0 and p.max() <= pv.kwp
        assert p[0] == 0.0 and p[48] > 0.0    # local midnight dark, noon producing
    # a daylight-saving day has 92 quarter hours; PV from the SimBench profiles then
    dst = load_profiles(cfg, dt.date(2016, 3, 27), data_dir=data_dir, pv_source="simbench")
    assert len(dst.times) == 92 and dst.times.is_monotonic_increasing
    assert (dst.times[1:] - dst.times[:-1]).max() == pd.Timedelta("15min")


def test_pmu_driver_publishes_the_plant_phasors(cfg, bus_pair, free_port, arun):
    """End to end: plant load flow -> PMU simulator -> C37.118/TCP -> driver -> zenoh."""
    a, b = bus_pair
    clock = SimClock(speed=1.0, start=START)
    dev = cfg.device("PMU-B01").model_copy(update={"port": free_port(), "publish_hz": 20.0})
    dev6 = dev.model_copy(update={"id": "PMU-B06", "bus": "B06", "idcode": 6,
                                  "port": free_port()})

    async def main():
        sims = devices(cfg, clock)
        pmus = [PmuSimulator(d, clock, kv=next(x.kv for x in cfg.grid.buses if x.id == d.bus),
                             current_name="I1" if d.bus == "B01" else None)
                for d in (dev, dev6)]
        plant = Plant(cfg, clock, day_profiles(cfg), devices=sims, pmus=pmus)
        got = {"PMU-B01": [], "PMU-B06": []}
        subs = [a.subscribe(keys.meas(a.prefix, k), lambda _k, m, k=k: got[k].append(m),
                            expected=PmuMeasurement) for k in got]
        drivers = [PmuDriver(d, b, site_cfg=cfg, now=clock.now) for d in (dev, dev6)]
        for p in pmus:
            await p.start()
        tasks = [asyncio.create_task(d.run()) for d in drivers]
        try:
            for _ in range(5):
                state = plant.step(2.0)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                await asyncio.sleep(0.05)
                last = [got[k][-1] if got[k] else None for k in got]
                if all(m is not None and m.valid and m.measured_at > state.t for m in last):
                    break
            last = {k: v[-1] for k, v in got.items()}
        finally:
            for d in drivers:
                d.stop()
            await asyncio.gather(*tasks)
            for p in pmus:
                await p.stop()
            for s in subs:
                s.close()
        return state, last, plant

    state, last, plant = arun(main())
    net = plant.net
    for dev_id, bus in (("PMU-B01", "B01"), ("PMU-B06", "B06")):
        m = last[dev_id]
        v = state.v[net.bus_index(bus)]
        assert m.valid and m.bus == bus
        assert m.v_pu == pytest.approx(abs(v), rel=1e-6)     # float32 on the wire
        assert m.v_angle_rad == pytest.approx(np.angle(v), abs=1e-6)
        assert m.f_hz == pytest.approx(50.0)
    i1 = last["PMU-B01"].phasors[1]
    assert i1.name == "I1"
    assert i1.mag == pytest.approx(abs(plant.gcp_current_a(state)), rel=1e-6)
    assert abs(state.v[net.bus_index("B06")]) < 1.0   # the charging EV pulls B06 down


@pytest.mark.slow  # a whole `evdispatch sim` process: the longest test of tests/devices
def test_sim_command_serves_every_device_and_stops_cleanly(tmp_path, free_port, arun):
    """`evdispatch sim` in its own process: all protocol servers up, the PMUs stream the
    plant's phasors, SIGTERM stops it with exit code 0."""
    import os
    import subprocess
    import sys

    import yaml

    from evdispatch.drivers import c37118 as c

    ports = {k: free_port() for k in ("BESS1", "BESS2", "can", "PMU-B01", "PMU-B06")}
    regs = str(CONFIG_DIR / "registers" / "bess.yaml")
    dbc = str(CONFIG_DIR / "can" / "evcs.dbc")
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump({
        "extends": str(CONFIG_DIR / "ell-sim.yaml"),
        "devices": [
            {"id": "BESS1", "driver": "bess_modbus", "host": "127.0.0.1",
             "port": ports["BESS1"], "unit": 1, "registers": regs},
            {"id": "BESS2", "driver": "bess_modbus", "host": "127.0.0.1",
             "port": ports["BESS2"], "unit": 1, "registers": regs},
            {"id": "EVCS1", "driver": "evcs_can", "interface": "socketcand", "channel": "vcan0",
             "host": "127.0.0.1", "port": ports["can"], "dbc": dbc},
            {"id": "EVCS2", "driver": "evcs_can", "interface": "socketcand", "channel": "vcan1",
             "host": "127.0.0.1", "port": ports["can"], "dbc": dbc},
            {"id": "PMU-B01", "driver": "pmu_c37118", "host": "127.0.0.1",
             "port": ports["PMU-B01"], "idcode": 1, "bus": "B01"},
            {"id": "PMU-B06", "driver": "pmu_c37118", "host": "127.0.0.1",
             "port": ports["PMU-B06"], "idcode": 6, "bus": "B06"},
        ],
        "bus": {"prefix": f"sim{os.getpid()}", "zenoh": {
            "mode": "peer", "listen": [f"tcp/127.0.0.1:{free_port()}"], "multicast": False}},
    }))

    async def pmu_frames(port: int, idcode: int, n: int = 3):
        r, w = await asyncio.open_connection("127.0.0.1", port)
        try:
            w.write(c.encode_command(idcode, c.Command.SEND_CFG2))
            w.write(c.encode_command(idcode, c.Command.DATA_ON))
            await w.drain()
            sp, cfg, data = c.FrameSplitter(), None, []
            while len(data) < n:
                for f in sp.feed(await asyncio.wait_for(r.read(4096), 5)):
                    if c.peek(f)[0] == c.FrameType.CFG2:
                        cfg = c.decode_frame(f)
                    elif cfg is not None:
                        data.append(c.decode_frame(f, cfg))
            return cfg, data
        finally:
            w.close()
            await w.wait_closed()

    async def greeting(port: int) -> bytes:
        r, w = await asyncio.open_connection("127.0.0.1", port)
        try:
            return await asyncio.wait_for(r.readuntil(b">"), 5)
        finally:
            w.close()
            await w.wait_closed()

    async def main():
        proc = subprocess.Popen(
            [sys.executable, "-m", "evdispatch", "sim", "--config", str(path), "--speed",
             "60", "--date", "2016-06-16", "--start", "12:00"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        lines = []
        try:
            deadline = time.monotonic() + 240  # a generous wait, not a speed check
            while not any("ready" in ln for ln in lines):
                line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline),
                                              max(1.0, deadline - time.monotonic()))
                if not line:
                    raise AssertionError("sim exited early:\n" + "".join(lines))
                lines.append(line)
            cfg1, frames1 = await pmu_frames(ports["PMU-B01"], 1)
            cfg6, frames6 = await pmu_frames(ports["PMU-B06"], 6)
            for p in ("BESS1", "BESS2"):
                _, w = await asyncio.open_connection("127.0.0.1", ports[p])  # Modbus TCP up
                w.close()
                await w.wait_closed()
            hello = await greeting(ports["can"])
        finally:
            out = await terminate(proc, 15)
        return proc.returncode, "".join(lines) + out, cfg1, frames1, cfg6, frames6, hello

    rc, out, cfg1, frames1, cfg6, frames6, hello = arun(main(), timeout=300)
    assert rc == 0, out
    assert "stopped" in out
    assert hello == b"< hi >"
    assert [ch.name for ch in cfg1.pmus[0].phasors] == ["V1", "I1"]  # GCP current at the slack
    assert [ch.name for ch in cfg6.pmus[0].phasors] == ["V1"]
    v_base = {1: 20e3 / math.sqrt(3), 6: 400 / math.sqrt(3)}
    for idcode, frames in ((1, frames1), (6, frames6)):
        for f in frames:
            mag, _ = f.pmus[0].phasors[0]
            assert 0.9 < mag / v_base[idcode] < 1.1
            t = c.frame_datetime(f.soc, f.fracsec, 1_000_000)
            assert dt.datetime(2016, 6, 16, 10, tzinfo=dt.UTC) <= t < dt.datetime(
                2016, 6, 16, 11, tzinfo=dt.UTC)      # 12:00 local at 60x
    # the slack bus holds 1 pu (float32 on the wire)
    assert frames1[0].pmus[0].phasors[0][0] / v_base[1] == pytest.approx(1.0, rel=1e-6)


def test_sim_profile_day_keeps_date_and_weekday():
    from evdispatch.controller.hil.realization import profile_day

    for day in (dt.date(2026, 12, 12), dt.date(2025, 1, 1), dt.date(2024, 2, 29),
                dt.date(2026, 12, 31), dt.date(2016, 6, 16)):
        p = profile_day(day)
        assert p.year == 2016 and p.weekday() == day.weekday()
        assert abs((p - dt.date(2016, day.month, day.day)).days) <= 7
    assert profile_day(dt.date(2016, 6, 16)) == dt.date(2016, 6, 16)
