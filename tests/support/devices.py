"""Helpers of the device-layer tests that are not fixtures (imported by the test modules)."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import subprocess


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
