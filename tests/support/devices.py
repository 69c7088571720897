"""Helpers of the device-layer tests that are not fixtures (imported by the test modules)."""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import signal
import subprocess
import sys


async def terminate(proc: subprocess.Popen, timeout_s: float = 10.0):
    """Stop a child process as the operator would: SIGTERM, then SIGKILL after ``timeout_s``.

    Returns what it wrote to its piped stdout (bytes or text, as ``proc`` was opened); the
    exit status is left in ``proc.returncode``.
    """
    proc.send_signal(signal.SIGTERM)
    try:
        out, _ = await asyncio.to_thread(proc.communicate, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


def driver_process(device_id: str, cfg_file, log_path, *extra: str,
                   env: dict | None = None) -> tuple[subprocess.Popen, object]:
    """``evdispatch driver DEVICE_ID --config CFG_FILE [EXTRA]`` as a child process writing
    its output to ``log_path``; returns the process and the open log (close it after
    :func:`terminate`)."""
    log = open(log_path, "w")  # noqa: SIM115 - the caller closes it after the child ends
    proc = subprocess.Popen([sys.executable, "-m", "evdispatch", "driver", device_id,
                             "--config", str(cfg_file), *extra],
                            stdout=log, stderr=subprocess.STDOUT, env=env)
    return proc, log


@contextlib.asynccontextmanager
async def driving(drv, timeout_s: float = 5.0):
    """Run ``drv.run()`` as a task inside the block; on leaving it, stop the driver and wait
    (at most ``timeout_s``) for the task to end. Yields the task."""
    task = asyncio.create_task(drv.run(), name=f"driver-{drv.device_id}")
    try:
        yield task
    finally:
        drv.stop()
        await asyncio.wait_for(task, timeout_s)


async def until(cond, timeout_s: float = 20.0, what: str = "condition"):
    """Poll ``cond()`` every 10 ms until it is truthy and return its value; fail the test
    with ``what`` once ``timeout_s`` of the loop's time has passed (a functional deadline,
    not a timing assert)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        assert loop.time() < deadline, f"{what} not reached in {timeout_s} s"
        await asyncio.sleep(0.01)


def ev_session(clock, plug: str, p_max_kw: float, soc: float = 0.3, target: float = 0.9,
               e_kwh: float = 60.0, hours: float = 2.0, arrived_s: float = 0.0) -> dict:
    """One EV session as the charger simulators take it: plugged in ``arrived_s`` before the
    clock's now, staying ``hours``."""
    now = clock.now()
    return {"arrival": now - dt.timedelta(seconds=arrived_s),
            "departure": now + dt.timedelta(hours=hours), "e_kwh": e_kwh, "soc_arrival": soc,
            "soc_target": target, "p_max_kw": p_max_kw, "plug_id": plug}


def socketcand_site(path, can_port: int, zenoh_port: int, poll_s: float) -> tuple[str, str]:
    """Write at ``path`` the ELL simulation site with one station, EVCS1, on a socketcand
    server at ``127.0.0.1:can_port`` (a fresh virtual channel) and a zenoh peer listening on
    ``zenoh_port`` under a fresh prefix; returns ``(prefix, channel)``."""
    import uuid

    from evdispatch.drivers.evcs_can import DEFAULT_DBC
    from evdispatch.paths import CONFIG_DIR

    prefix = f"t{uuid.uuid4().hex[:10]}"
    channel = f"vc{uuid.uuid4().hex[:8]}"
    path.write_text(
        f"extends: {CONFIG_DIR / 'ell-sim.yaml'}\n"
        "devices:\n"
        f"  - {{id: EVCS1, driver: evcs_can, interface: socketcand, channel: {channel},\n"
        f"     host: 127.0.0.1, port: {can_port}, dbc: '{DEFAULT_DBC}', poll_s: {poll_s}}}\n"
        f"bus: {{prefix: {prefix}, zenoh: {{mode: peer, listen: ['tcp/127.0.0.1:{zenoh_port}'],"
        " multicast: false}}\n")
    return prefix, channel
