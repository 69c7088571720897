"""``evdispatch monitor`` and ``evdispatch driver`` command lines (real processes, real bus)."""

from __future__ import annotations

import datetime as dt
import subprocess
import sys
import threading
import time

import pytest
import yaml

from evdispatch.bus import Bus, keys
from evdispatch.controller.commands.monitor import format_table, summarize
from evdispatch.messages import (
    BessMeasurement,
    EvcsMeasurement,
    Health,
    PlugState,
    PmuMeasurement,
)
from evdispatch.paths import CONFIG_DIR
from tests.support.net import port_open

NOW = dt.datetime(2026, 6, 1, 12, 0, tzinfo=dt.UTC)


def test_table_shows_values_invalid_and_missing():
    state = {
        "BESS1": {
            "meas": BessMeasurement(
                device="BESS1",
                valid=True,
                p_kw=-42.0,
                q_kvar=1.0,
                soc=0.5,
                p_charge_max_kw=150,
                p_discharge_max_kw=150,
                status=2,
                alarms=0,
                ts=NOW - dt.timedelta(seconds=2),
            ),
            "health": Health(component="BESS1", status="ok"),
            "alive": True,
        },
        "BESS2": {
            "meas": BessMeasurement(device="BESS2", valid=False, ts=NOW),
            "health": Health(component="BESS2", status="down", detail="connect failed"),
            "alive": True,
        },
    }
    text = format_table(["BESS1", "BESS2", "PMU-B01"], state, NOW)
    lines = text.splitlines()
    assert lines[0].split() == ["DEVICE", "ALIVE", "AGE", "MEASUREMENT", "HEALTH", "DETAIL"]
    assert "P -42.0 kW" in lines[1] and "SoC 50.0 %" in lines[1] and "2.0s" in lines[1]
    assert "INVALID" in lines[2] and "connect failed" in lines[2]
    assert "(no data)" in lines[3] and " ? " in lines[3]
    ev = EvcsMeasurement(
        device="E",
        valid=True,
        plugs=[
            PlugState(plug="CCS1", status="charging", p_kw=50.0, limit_kw=80.0),
            PlugState(plug="CCS2", status="available"),
        ],
    )
    assert summarize(ev) == "P 50.0 kW  CCS1:charging@50.0/80 CCS2:available"
    pmu = PmuMeasurement(device="P", valid=True, f_hz=50.0, v_pu=1.01, v_angle_rad=0.0)
    assert "f 50.000 Hz" in summarize(pmu) and "V 1.0100 pu" in summarize(pmu)


def site_file(tmp_path, z_port, prefix):
    cfg = {
        "extends": str(CONFIG_DIR / "ell-sim.yaml"),
        "devices": [
            {
                "id": "BESS1",
                "driver": "bess_modbus",
                "host": "127.0.0.1",
                "port": 1502,
                "registers": str(CONFIG_DIR / "registers" / "bess.yaml"),
            }
        ],
        "bus": {"prefix": prefix, "zenoh": {"listen": [f"tcp/127.0.0.1:{z_port}"]}},
    }
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def monitor_once(path, duration_s: float) -> subprocess.CompletedProcess:
    """``evdispatch monitor --once`` on the site file ``path`` as a real process."""
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "evdispatch",
            "monitor",
            "--config",
            str(path),
            "--once",
            "--duration",
            f"{duration_s:g}",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_monitor_once_prints_the_live_table(tmp_path, free_port):
    z_port = free_port()
    prefix = "mon"
    path = site_file(tmp_path, z_port, prefix)
    stop = threading.Event()
    with Bus.open({"prefix": prefix, "zenoh": {"listen": [f"tcp/127.0.0.1:{z_port}"]}}) as bus:
        token = bus.declare_token(keys.alive(prefix, "BESS1"))

        def publish():
            while not stop.is_set():
                bus.publish(
                    keys.meas(prefix, "BESS1"),
                    BessMeasurement(device="BESS1", valid=True, p_kw=-42.0, q_kvar=0.0, soc=0.61),
                )
                bus.publish(keys.health(prefix, "BESS1"), Health(component="BESS1", status="ok"))
                stop.wait(0.1)

        thread = threading.Thread(target=publish, name="test-publisher")
        thread.start()
        try:
            proc = monitor_once(path, 2.5)
        finally:
            stop.set()
            thread.join()
            token.undeclare()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    row = next(line for line in proc.stdout.splitlines() if line.startswith("BESS1"))
    assert "yes" in row and "P -42.0 kW" in row and "SoC 61.0 %" in row and "ok" in row


def test_monitor_once_exits_1_without_data(tmp_path, free_port):
    path = site_file(tmp_path, free_port(), "mon2")
    t0 = time.monotonic()
    proc = monitor_once(path, 0.5)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "(no data)" in proc.stdout and time.monotonic() - t0 < 30


def test_driver_unknown_device_is_a_clear_error(tmp_path, free_port):
    path = site_file(tmp_path, free_port(), "drv")
    proc = subprocess.run(
        [sys.executable, "-m", "evdispatch", "driver", "NOPE", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "no device 'NOPE'" in proc.stderr and "BESS1" in proc.stderr


@pytest.mark.slow  # two processes: one of the longest tests of tests/devices
def test_driver_and_monitor_processes_meet_without_a_daemon(tmp_path, free_port, arun):
    """The operator flow: simulator, `evdispatch driver` and `evdispatch monitor` from one
    config; the first process takes the site endpoint, the other joins it."""
    import asyncio
    import signal

    from evdispatch.clock import SimClock
    from evdispatch.controller.config import load_config
    from evdispatch.sim_devices.bess import BessSim

    mb_port = free_port()
    path = site_file(tmp_path, free_port(), "meet")
    text = path.read_text().replace("port: 1502", f"port: {mb_port}")
    path.write_text(text)
    site = load_config(path)

    async def main():
        sim = BessSim(
            site.resource("BESS1"), site.device("BESS1"), SimClock(), heartbeat_timeout_s=None
        )
        await sim.start()
        drv = subprocess.Popen(
            [sys.executable, "-m", "evdispatch", "driver", "BESS1", "--config", str(path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        try:
            # the driver takes the site endpoint first (the monitor then joins it)
            endpoint = site.bus.zenoh.listen[0].removeprefix("tcp/")
            host, port = endpoint.rsplit(":", 1)
            deadline = time.monotonic() + 30
            while not port_open(host, int(port)):
                assert drv.poll() is None and time.monotonic() < deadline, "no driver endpoint"
                await asyncio.sleep(0.05)
            mon = await asyncio.to_thread(monitor_once, path, 4)
        finally:
            drv.send_signal(signal.SIGTERM)
            out, _ = await asyncio.to_thread(drv.communicate, timeout=15)
            await sim.stop()
        assert drv.returncode == 0, out
        assert mon.returncode == 0, mon.stdout + mon.stderr
        row = next(line for line in mon.stdout.splitlines() if line.startswith("BESS1"))
        assert "yes" in row and "SoC 50.0 %" in row and " ok" in row

    arun(main(), timeout=90)
