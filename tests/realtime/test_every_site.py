"""Every bundled site runs: ``check-config``, then ``evdispatch run`` as systemd would run it
against that site's simulators on loopback (a shared accelerated clock): READY and WATCHDOG,
set-points reaching every controllable device over its own protocol (a Modbus write on each
converter, a ChargingLimit frame on a CAN station, a TxProfile on an OCPP charge point),
SIGTERM exiting 0 with every device at its safe value, and after a SIGKILL every charger at
its station's fail-safe within ``failsafe_timeout_s``."""

from __future__ import annotations

import asyncio
import datetime as dt
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from evdispatch.clock import CLOCK_ENV, SimClock
from evdispatch.controller.config import load_config
from evdispatch.controller.hil.processes import speed_config, write_site
from evdispatch.controller.store import Store
from evdispatch.messages import PlanMessage
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.evcs import EvcsSimulator
from evdispatch.sim_devices.ocpp_cp import OcppStationSim
from evdispatch.sim_devices.site import SiteTwin
from tests.support.devices import ev_session, until
from tests.support.procs import start

SPEED = 10.0
START = dt.datetime(2016, 6, 16, 9, 0, 2, tzinfo=dt.UTC)


def _bundled_sites() -> list[str]:
    return sorted(p.name for p in CONFIG_DIR.glob("*.yaml")
                  if "site" in (yaml.safe_load(p.read_text()) or {})
                  or "extends" in (yaml.safe_load(p.read_text()) or {}))


SITES = _bundled_sites()


def test_every_bundled_site_is_found():
    assert {"ell.yaml", "ell-sim.yaml", "ell-sim-ocpp.yaml"} <= set(SITES)


@pytest.mark.parametrize("name", SITES)
def test_check_config_accepts_the_bundled_site(name):
    out = subprocess.run([sys.executable, "-m", "evdispatch", "check-config",
                          str(CONFIG_DIR / name)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "OK" in out.stdout


class Notify:
    """systemd's ``$NOTIFY_SOCKET``, read without blocking."""

    def __init__(self, path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setblocking(False)
        self.messages: list[str] = []

    def poll(self) -> list[str]:
        while True:
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except BlockingIOError:
                return self.messages

    def close(self):
        self.sock.close()


def _site(tmp_path, name: str):
    """The bundled site on free loopback ports, its timeouts stretched for ``SPEED`` (as
    ``hil --speed`` does), drivers in the daemon, a 10-s cycle."""
    cfg = speed_config(load_config(CONFIG_DIR / name), 1.0, SPEED)
    rt = cfg.realtime.model_copy(update={"drivers": "in_process", "period_s": 10.0,
                                         "ready_timeout_s": 30.0})
    cfg = cfg.model_copy(update={"realtime": rt})
    path = write_site(cfg, tmp_path / "site.yaml")
    return load_config(path)


def _plan(cfg, db):
    day = START.astimezone(cfg.tz).date()
    t0 = dt.datetime(day.year, day.month, day.day, tzinfo=cfg.tz).astimezone(dt.UTC)
    with Store(db) as st:
        st.put_plan(PlanMessage(site=cfg.site.id, day=day, t0=t0, dt_s=300,
                                p_dp_kw=[40.0] * 288))
        assert st.flush()


def _sessions(cfg, clock) -> dict:
    """One EV at the first plug of every station, plugged in now, staying all morning."""
    return {st.id: [ev_session(clock, st.plugs[0].id, min(22.0, st.plugs[0].p_max_kw),
                               soc=0.2, target=0.9, e_kwh=80.0, hours=6.0)]
            for st in cfg.resources.evcs}


def _limits_received(sim) -> int:
    """Charging limits a station simulator took from its driver, whatever its protocol."""
    if isinstance(sim, OcppStationSim):
        return sim.counters["tx_profiles_installed"]
    if isinstance(sim, EvcsSimulator):
        return sim.counters["limits_received"]
    raise AssertionError(f"unknown station simulator {type(sim).__name__}")


def _not_safe(twin: SiteTwin, converters: bool = True) -> list[str]:
    """What is not at its safe value now: a plug above or below its station's fail-safe
    limit, and (``converters``) a BESS set-point other than 0 kW / 0 kvar."""
    out = [f"{b}: p_set {s.p_set_kw} kW" for b, s in twin.bess.items()
           if converters and (s.p_set_kw != 0.0 or s.q_set_kvar != 0.0)]
    for sid, sim in twin.evcs.items():
        st = twin.cfg.resource(sid)
        out += [f"{sid}/{p.plug_id}: {sim.limit_in_force(p):g} kW" for p in sim.plugs
                if abs(sim.limit_in_force(p) - min(st.failsafe_limit_kw, p.p_max_kw)) > 1e-6]
    return out


def _daemon(cfg, db, notify, clock, log):
    env = {**os.environ, "NOTIFY_SOCKET": notify.path, CLOCK_ENV: clock.spec(),
           "PYTHONUNBUFFERED": "1"}
    return start(["run", "--config", str(cfg.path), "--db", str(db), "--no-planner"],
                 env=env, log=log)


def _output(proc) -> str:
    """The process's output (killed first if it still runs)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)
    return Path(proc.log).read_text(errors="replace")


@pytest.mark.slow
@pytest.mark.parametrize("name", SITES)
def test_the_daemon_runs_every_bundled_site(name, tmp_path, arun):
    cfg = _site(tmp_path, name)
    db = tmp_path / "store.db"
    _plan(cfg, db)
    clock = SimClock(speed=SPEED, start=START, epoch=time.time())
    notify = Notify(tmp_path / "notify")
    controllable = [d.id for d in cfg.devices if d.controllable]
    assert controllable

    async def main():
        twin = SiteTwin(cfg, clock, None, _sessions(cfg, clock))
        await twin.start()
        procs = []
        try:
            # 1. as systemd runs it: READY, WATCHDOG every cycle, set-points everywhere
            proc = _daemon(cfg, db, notify, clock, tmp_path / "daemon-1.log")
            procs.append(proc)
            try:
                await until(lambda: "READY=1" in notify.poll() or proc.poll() is not None, 90,
                            "READY=1")
            except AssertionError as exc:
                raise AssertionError(f"{exc}; daemon output:\n{_output(proc)}") from None
            assert proc.poll() is None, _output(proc)
            writes0 = {b: s.counters["setpoint_writes"] for b, s in twin.bess.items()}
            await until(lambda: all(s.counters["setpoint_writes"] > writes0[b]
                                    for b, s in twin.bess.items())
                        and all(_limits_received(s) > 0 for s in twin.evcs.values())
                        or proc.poll() is not None, 90, "set-points on every device")
            assert proc.poll() is None, _output(proc)
            await until(lambda: notify.poll().count("WATCHDOG=1") >= 2, 60, "two watchdog kicks")
            # a broken configuration on SIGHUP is refused, the running one kept
            good = cfg.path.read_text()
            cfg.path.write_text(good.replace("period_s: 10.0", "period_s: -1"))
            proc.send_signal(signal.SIGHUP)
            await until(lambda: any(m.startswith("STATUS=reload refused")
                                    for m in notify.poll()), 60, "reload refused")
            cfg.path.write_text(good)
            n_kicks = notify.poll().count("WATCHDOG=1")
            await until(lambda: notify.poll().count("WATCHDOG=1") > n_kicks, 60,
                        "cycling on after the refused reload")
            assert proc.poll() is None
            # 2. SIGTERM: exit 0 within 5 s, every device at its safe value
            proc.send_signal(signal.SIGTERM)
            t_term = time.monotonic()
            while proc.poll() is None and time.monotonic() - t_term < 8.0:
                await asyncio.sleep(0.05)
            assert proc.returncode == 0, _output(proc)
            assert time.monotonic() - t_term < 5.0
            out = _output(proc)
            assert "Traceback" not in out, out
            assert "STOPPING=1" in notify.poll()
            try:
                await until(lambda: not _not_safe(twin), 10,
                            "every device at its safe value")
            except AssertionError as exc:
                raise AssertionError(f"{exc}: {_not_safe(twin)}") from None
            # 3. SIGKILL: no safe set-points; each charger falls to its fail-safe by itself
            proc = _daemon(cfg, db, notify, clock, tmp_path / "daemon-2.log")
            procs.append(proc)
            limits0 = {s: _limits_received(sim) for s, sim in twin.evcs.items()}
            # a functional deadline: the restarted daemon builds its models and every charge
            # point reconnects on its own back-off (about 16 s on a quiet machine)
            def waiting() -> list[str]:
                return [s for s, sim in twin.evcs.items() if _limits_received(sim) <= limits0[s]]

            try:
                await until(lambda: not waiting() or proc.poll() is not None, 180,
                            "limits again after the restart")
            except AssertionError as exc:
                raise AssertionError(f"{exc}: still waiting {waiting()}; daemon output:\n"
                                     f"{_output(proc)}") from None
            assert proc.poll() is None, _output(proc)
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            t_kill = clock.elapsed_s()
            await until(lambda: not _not_safe(twin, converters=False), 60,
                        "chargers at their fail-safe")
            waited = clock.elapsed_s() - t_kill
            timeout = max(st.failsafe_timeout_s for st in cfg.resources.evcs)
            # slack for the last frames still on their way and the loop's own delays on a
            # loaded machine (5 simulated s = 0.5 s of wall time here); a profile or limit
            # that outlived the timeout (before: a 300-s TxProfile, a 20-s limit then the
            # plug rating) is far beyond it
            assert waited <= timeout + 5.0, (waited, timeout)
        finally:
            for p in procs:
                _output(p)
            await twin.stop()

    try:
        arun(main(), timeout=300)
    finally:
        notify.close()
