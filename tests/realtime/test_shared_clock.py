"""One simulated clock across processes (``$EVDISPATCH_CLOCK``), and a driver in its own
process that keeps to it at ``--speed 60``: the charger (this process) and the driver
(``evdispatch driver``) agree on a limit's validity and on the controller's heartbeat.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import os
import subprocess
import sys
import time

import pytest

from evdispatch.bus import Bus, keys
from evdispatch.clock import CLOCK_ENV, SimClock, clock_from_env
from evdispatch.controller.config import load_config
from evdispatch.messages import EvcsMeasurement, EvcsSetpoint
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.evcs import EvcsSimulator
from tests.support.devices import driver_process, socketcand_site, terminate

START = dt.datetime(2016, 6, 16, 7, 0, tzinfo=dt.UTC)
SPEED = 60.0


def test_spec_round_trip_and_refusals():
    clock = SimClock(speed=SPEED, start=START, epoch=1.8e9)
    again = SimClock.from_spec(clock.spec())
    assert (again.start, again.epoch, again.speed) == (START, 1.8e9, SPEED)
    assert clock_from_env({}) is None and clock_from_env({CLOCK_ENV: " "}) is None
    for bad in ("2016-06-16T07:00:00+00:00,1", "yesterday,1.0,60", "2016-06-16T07:00:00+00:00,"
                "x,60", "2016-06-16T07:00:00,1.0,60", "2016-06-16T07:00:00+00:00,1.0,0"):
        with pytest.raises(ValueError):
            SimClock.from_spec(bad)
    with pytest.raises(ValueError, match="epoch"):
        SimClock(speed=None, start=START, epoch=1.0)


def test_clock_held_before_its_epoch_then_runs_at_speed():
    clock = SimClock(speed=SPEED, start=START, epoch=time.time() + 0.3)
    assert clock.now() == START  # held until the epoch

    async def main():
        await clock.sleep(30.0)  # waits for the epoch, then 30 simulated s (0.5 s wall)
        return clock.elapsed_s(), time.time() - clock.epoch

    sim_s, wall_s = asyncio.run(main())
    assert sim_s >= 30.0 and wall_s >= 0.5 - 1e-3
    assert sim_s == pytest.approx(SPEED * wall_s, abs=1.0)


def test_every_process_reads_the_same_instant():
    clock = SimClock(speed=SPEED, start=START, epoch=time.time() - 10.0)
    code = ("import time, json; from evdispatch.clock import clock_from_env; c = clock_from_env(); "
            "print(json.dumps([(time.time(), c.now().timestamp()) for _ in range(3)]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, env={**os.environ, CLOCK_ENV: clock.spec()}, check=True)
    for wall, sim in json.loads(out.stdout):
        # sim = start + speed * (wall - epoch), to the microseconds between the two reads
        assert sim == pytest.approx(START.timestamp() + SPEED * (wall - clock.epoch), abs=0.01)


def _plug(m: EvcsMeasurement, pid: str):
    return next(p for p in m.plugs if p.plug == pid)


async def _until(cond, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"{what} not reached in {timeout_s} s"
        await asyncio.sleep(0.005)


def test_can_limit_and_heartbeat_on_the_shared_clock_at_speed_60(free_port, tmp_path, arun):
    """At 60x a limit valid 60 simulated s still holds at the charger 30 simulated s later
    and lapses after it; the driver's heartbeats keep the charger out of its fail-safe, which
    it enters once the driver process is gone, after its time-out of simulated time."""
    can_port, zenoh_port = free_port(), free_port()
    cfg_file = tmp_path / "site.yaml"
    prefix, _ = socketcand_site(cfg_file, can_port, zenoh_port, poll_s=1.0)
    site = load_config(cfg_file)
    # A fail-safe time-out of 120 simulated s (2 s of wall time at 60x) leaves a loaded
    # machine room between two heartbeats.
    station = site.resource("EVCS1").model_copy(update={"failsafe_timeout_s": 120.0})
    clock = SimClock(speed=SPEED, start=START, epoch=time.time())

    async def main():
        now = clock.now()
        ev = [{"arrival": now - dt.timedelta(seconds=1), "departure": now + dt.timedelta(hours=3),
               "e_kwh": 60.0, "soc_arrival": 0.3, "soc_target": 0.9, "p_max_kw": 120.0,
               "plug_id": "CCS2"}]
        sim = EvcsSimulator(station, site.device("EVCS1"), clock, ev, preparing_s=0.0,
                            autostep_s=1.0)
        await sim.start()
        try:
            await _drive(sim, clock, site, cfg_file, zenoh_port, prefix, tmp_path)
        finally:
            await sim.stop()

    arun(main(), timeout=90)


async def _drive(sim, clock, site, cfg_file, zenoh_port, prefix, tmp_path):
    """The driver process against the charger ``sim``: the limit, then the silence."""
    bus = Bus.open(site.bus)
    meas: list[EvcsMeasurement] = []
    sub = bus.subscribe(keys.meas(prefix, "EVCS1"), lambda k, m: meas.append(m),
                        expected=EvcsMeasurement)
    proc, log = driver_process("EVCS1", cfg_file, tmp_path / "driver.log", "--connect",
                               f"tcp/127.0.0.1:{zenoh_port}",
                               env={**os.environ, CLOCK_ENV: clock.spec()})
    try:
        await _until(lambda: any(m.valid for m in meas) or proc.poll() is not None, 30,
                     "measurements")
        assert proc.poll() is None, (tmp_path / "driver.log").read_text()
        # The driver stamps its messages on the shared clock, not the wall clock.
        m = [m for m in meas if m.valid][-1]
        assert abs((m.ts - clock.now()).total_seconds()) < 30.0
        cmd_key = keys.cmd(prefix, "EVCS1")
        assert await bus.await_subscribers(cmd_key, 10)
        sent = clock.now()
        valid_until = sent + dt.timedelta(seconds=60)
        bus.publish(cmd_key, EvcsSetpoint(device="EVCS1", limits_kw={"CCS2": 33.3},
                                          valid_until=valid_until))
        plug = sim.plug("CCS2")
        await _until(lambda: plug.limit_kw == 33.3, 5, "the limit at the charger")
        # The charger counts the validity the driver computed on the same clock: its
        # end matches the set-point's (to the simulated latency of the transfer).
        assert abs((plug.limit_until - valid_until).total_seconds()) < 10.0
        await clock.sleep((sent + dt.timedelta(seconds=30) - clock.now()).total_seconds())
        assert plug.limit_kw == 33.3 and sim.counters["limits_expired"] == 0
        assert sim.heartbeat_ok and not sim.failsafe
        await clock.sleep((valid_until + dt.timedelta(seconds=15) - clock.now())
                          .total_seconds())
        assert plug.limit_kw is None  # lapsed (charger) or cleared (driver), not held
        assert sim.counters["failsafe_trips"] == 0
        # One heartbeat per simulated second is about 75 here; a loaded machine drops some,
        # while a driver pacing them on the wall clock would send only one or two.
        assert sim.counters["heartbeats"] > 15
    finally:
        if proc.poll() is None:
            await terminate(proc, 15.0)
        log.close()
        sub.close()
        bus.close()
    assert proc.returncode == 0, (tmp_path / "driver.log").read_text()
    assert not sim.failsafe
    await clock.sleep(150.0)  # > 120 simulated s of silence (2.5 s of wall time)
    assert sim.failsafe and sim.limit_in_force(sim.plug("CCS2")) == 0.0


def test_epoch_file_starts_every_process_when_written(tmp_path):
    """A clock whose epoch is a file holds at its start until one process writes it."""
    clock = SimClock(speed=SPEED, start=START, epoch_file=tmp_path / "epoch")
    other = SimClock.from_spec(clock.spec())
    assert other.epoch_file == str(tmp_path / "epoch") and other.epoch is None
    time.sleep(0.05)
    assert other.now() == START and clock.elapsed_s() == 0.0

    async def main():
        sleeper = asyncio.ensure_future(other.sleep(6.0))  # 0.1 s of wall time once it runs
        await asyncio.sleep(0.2)
        assert not sleeper.done()  # no epoch yet: held
        t_set = time.time()
        clock.set_epoch(t_set + 0.05)
        await sleeper
        return time.time() - t_set

    wall_s = asyncio.run(main())
    assert wall_s >= 0.15 - 1e-3
    assert other.epoch == clock.epoch
    assert other.elapsed_s() == pytest.approx(clock.elapsed_s(), abs=0.05)


@pytest.mark.parametrize("command", [["driver", "BESS1"], ["run"], ["sim"], ["monitor"]])
def test_bad_clock_variable_exit_2(command):
    out = subprocess.run(
        [sys.executable, "-m", "evdispatch", *command, "--config",
         str(CONFIG_DIR / "ell-sim.yaml")], capture_output=True, text=True, timeout=60,
        env={**os.environ, CLOCK_ENV: "2016-06-16T07:00:00,1,60"})
    assert out.returncode == 2, out.stderr
    assert f"${CLOCK_ENV}" in out.stderr and "UTC offset" in out.stderr
    assert "Traceback" not in out.stderr
