"""The simulator's start: the day cache reads back exactly what it computed, its key follows
every input, and the twin serves its ports before the day is loaded."""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import os

import numpy as np
import pytest
from pymodbus.client import AsyncModbusTcpClient

from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.controller.hil import day_cache
from evdispatch.controller.hil.realization import (
    _PROFILE_SOURCES,
    day_profiles,
    ev_sessions,
    profiles_key,
    sessions_key,
)
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.ev_session import SimSession
from evdispatch.sim_devices.plant import Profiles
from evdispatch.sim_devices.site import SiteTwin

START = dt.datetime(2016, 6, 16, 10, 0, tzinfo=dt.UTC)


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG_DIR / "ell-sim.yaml")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    path = tmp_path / "cache"
    monkeypatch.setenv("EVDISPATCH_CACHE", str(path))
    return path


def assert_same_profiles(a: Profiles, b: Profiles) -> None:
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    assert a.times.equals(b.times)
    for kind in ("p_load_kw", "q_load_kvar", "p_pv_kw"):
        da, db = getattr(a, kind), getattr(b, kind)
        assert sorted(da) == sorted(db), kind
        for rid in da:
            np.testing.assert_array_equal(da[rid], db[rid])  # bit for bit


def test_cached_profiles_are_the_computed_ones(cfg, data_dir, cache, caplog):
    day = dt.date(2026, 6, 18)  # a Thursday outside the data: the shifted 2016 stand-in
    fresh = day_profiles(cfg, day, data_dir=data_dir)  # computed, then stored
    assert fresh is not None and len(list(cache.glob("profiles-*.npz"))) == 1
    with caplog.at_level(logging.INFO, logger="evdispatch.controller.hil.realization"):
        again = day_profiles(cfg, day, data_dir=data_dir)
    assert "from the cache" in caplog.text
    assert_same_profiles(fresh, again)
    # local midnight of the simulated day, not of its 2016 stand-in
    assert again.times[0] == dt.datetime(2026, 6, 17, 22, tzinfo=dt.UTC)
    assert again.at(START.replace(year=2026, day=18)) == fresh.at(START.replace(year=2026,
                                                                                 day=18))


def test_the_key_follows_every_input(cfg, tmp_path):
    root = tmp_path / "data"
    day = dt.date(2016, 6, 16)
    k0 = profiles_key(cfg, day, root)
    assert profiles_key(cfg, day, root) == k0  # deterministic
    assert profiles_key(cfg, dt.date(2016, 6, 17), root) != k0
    pv = cfg.resources.pv[0].model_copy(update={"kwp": cfg.resources.pv[0].kwp + 1})
    other = cfg.model_copy(update={"resources": cfg.resources.model_copy(
        update={"pv": [pv, *cfg.resources.pv[1:]]})})
    assert profiles_key(other, day, root) != k0
    src = root / _PROFILE_SOURCES[0]
    src.parent.mkdir(parents=True)
    src.write_bytes(b"v1")
    k1 = profiles_key(cfg, day, root)
    assert k1 != k0  # a source file appears
    os.utime(src, ns=(1, src.stat().st_mtime_ns + 10**9))
    assert profiles_key(cfg, day, root) != k1  # ... or is modified
    s0 = sessions_key(cfg, day, 0)
    assert sessions_key(cfg, day, 1) != s0 and sessions_key(cfg, day, 0) == s0


def test_a_hit_reads_no_data_and_a_stale_entry_is_never_read(cfg, tmp_path, cache):
    """An entry stands in for data files that are not even there; once a source file
    changes, the entry is not read again (its key is another)."""
    root = tmp_path / "data"  # no data files at all
    day = dt.date(2016, 6, 16)
    t_ns = np.array([0, 900, 1800], dtype=np.int64) * 10**9 + 1_466_028_000 * 10**9
    stored = Profiles.from_epoch_ns(t_ns, {"L1-ELLA": np.array([1.5, 2.25, 3.0])},
                                    {"L1-ELLA": np.array([0.1, 0.2, 0.3])},
                                    {"PV1": np.array([0.0, 5.0, 0.0])})
    day_cache.write_profiles(profiles_key(cfg, day, root), stored)
    assert_same_profiles(day_profiles(cfg, day, data_dir=root), stored)
    src = root / _PROFILE_SOURCES[0]
    src.parent.mkdir(parents=True)
    src.write_bytes(b"not the SimBench file")
    assert day_profiles(cfg, day, data_dir=root) is None  # recomputed: the data is bad


def test_cache_off_and_unwritable_folder(cfg, tmp_path, monkeypatch):
    monkeypatch.setenv("EVDISPATCH_CACHE", "off")
    assert day_cache.cache_dir() is None
    day_cache.write_sessions("k", {"EVCS1": []})
    assert day_cache.read_sessions("k") is None
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("EVDISPATCH_CACHE", str(blocker / "sub"))  # under a regular file
    day_cache.write_sessions("k", {"EVCS1": []})  # logged, not raised
    assert day_cache.read_sessions("k") is None


def test_cached_sessions_are_the_sampled_ones(cfg, cache):
    from evdispatch.controller.forecast.ev import load_ev_models

    day = dt.date(2016, 6, 16)
    models, rng = load_ev_models(cfg.models_dir), np.random.default_rng(3)
    sampled = {st.id: [SimSession.from_any(s) for s in models[st.id].sample_days(
        day, 1, st, cfg.tz, rng)[0]] for st in cfg.resources.evcs}
    first = ev_sessions(cfg, day, seed=3)  # sampled, then stored
    again = ev_sessions(cfg, day, seed=3)
    assert len(list(cache.glob("sessions-*.json"))) == 1
    assert first == again and sum(map(len, again.values())) > 0
    # what the charger simulators get from the cache is the model's sample, value for value
    assert {k: [SimSession.from_any(s) for s in v] for k, v in again.items()} == sampled
    other = ev_sessions(cfg, day, seed=4)
    assert other != again and len(list(cache.glob("sessions-*.json"))) == 2


def test_twin_serves_its_ports_before_the_day_is_loaded(cfg, free_port, arun):
    """start(plant=False): every port answers with the initial state and the plant has not
    stepped; the realizations given afterwards are those the plant then runs on."""
    devices = [d.model_copy(update={"port": free_port()}) for d in cfg.devices
               if d.driver in ("bess_modbus", "pmu_c37118")]
    site = cfg.model_copy(update={"devices": devices})
    twin = SiteTwin(site, SimClock(speed=None, start=START))
    bess = twin.bess["BESS1"]
    times = [START - dt.timedelta(hours=1), START + dt.timedelta(hours=1)]
    loads = {ld.id: np.array([10.0, 30.0]) for ld in site.resources.loads}
    profiles = Profiles(times, loads, {k: np.zeros(2) for k in loads})

    async def main():
        await twin.start(plant=False)
        try:
            client = AsyncModbusTcpClient("127.0.0.1", port=bess.port, timeout=2, retries=0)
            await client.connect()
            try:
                rr = await client.read_holding_registers(0, count=10, device_id=bess.unit)
            finally:
                client.close()
            assert not rr.isError()
            soc = bess.map.decode_block(0, rr.registers)["soc"]
            for d in devices:
                _, w = await asyncio.open_connection("127.0.0.1", d.port)
                w.close()
                await w.wait_closed()
            steps_before = twin.plant.counters["steps"]
            twin.set_realizations(profiles, {})
            twin.start_plant()
            return soc, steps_before
        finally:
            await twin.stop()

    soc, steps_before = arun(main())
    assert soc == pytest.approx(site.resource("BESS1").soc_init)  # the initial state
    assert steps_before == 0
    assert twin.plant.counters["steps"] == 1
    parts = twin.plant.state.parts_kw
    for ld in site.resources.loads:
        assert parts[ld.id] == pytest.approx(20.0)  # mid-way between 10 and 30 kW at START
    assert twin.plant.state.p_gcp_kw > 0  # the loads are drawn through the GCP
