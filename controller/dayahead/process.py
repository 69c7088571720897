"""The planner as a child process: ``evdispatch plan`` run by the daemon (today's missing
plan, tomorrow's at ``dayahead.run_at``) and by the HIL (the plan of the day it simulates).

A separate process keeps the LP's memory and CPU out of the controller: the cycle never
waits for it, and a crash of the planner is an error message, not a dead daemon.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import shutil
import sys
import tempfile
from pathlib import Path

from evdispatch.errors import EvDispatchError
from evdispatch.messages import PlanMessage


def planner_argv(config_path: Path, day: dt.date, out: Path,
                 models_dir: Path | None = None, *, soc_init: dict[str, float] | None = None,
                 bess_soc_terminal: str | None = None) -> list[str]:
    """The command line of the planner child (no evaluation, no figures, quiet); with
    ``soc_init`` the day starts from those batteries' SoC, with ``bess_soc_terminal`` that
    terminal setting instead of the site's."""
    argv = [sys.executable, "-m", "evdispatch", "plan", "--config", str(config_path),
            "--date", day.isoformat(), "--out", str(out), "--no-evaluate", "--no-figures",
            "--quiet"]
    if models_dir is not None:
        argv += ["--models", str(models_dir)]
    if soc_init:
        argv += ["--soc-init", ",".join(f"{b}={v:.6f}" for b, v in soc_init.items())]
    if bess_soc_terminal is not None:
        argv += ["--bess-soc-terminal", bess_soc_terminal]
    return argv


async def run_planner(config_path: Path, cfg, day: dt.date, *, out: Path | None = None,
                      models_dir: Path | None = None, soc_init: dict[str, float] | None = None,
                      bess_soc_terminal: str | None = None) -> PlanMessage:
    """Run ``evdispatch plan`` for ``day`` in a child process and read its plan.

    With ``out`` the outputs stay there; without, in a temporary folder removed afterwards.
    Cancelling the call kills the child.

    Raises
    ------
    EvDispatchError
        The planner failed (its last lines of stderr in the message).
    """
    from evdispatch.controller.dayahead.result import plan_from_outputs

    folder = Path(out) if out is not None else Path(
        tempfile.mkdtemp(prefix=f"evdispatch-plan-{day}-"))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        proc = await asyncio.create_subprocess_exec(
            *planner_argv(config_path, day, folder, models_dir, soc_init=soc_init,
                          bess_soc_terminal=bess_soc_terminal),
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
        try:
            _, err = await proc.communicate()
        except asyncio.CancelledError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
            raise
        if proc.returncode != 0:
            tail = " | ".join(err.decode(errors="replace").strip().splitlines()[-3:])
            raise EvDispatchError(f"planner exited {proc.returncode}: {tail}")
        return plan_from_outputs(folder, cfg, day)
    finally:
        if out is None:
            shutil.rmtree(folder, ignore_errors=True)
