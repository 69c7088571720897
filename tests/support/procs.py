"""Child processes of the tests: stopped as systemd would stop them, their output kept."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path


def spawn_logged(args: list[str], log: Path, env=None) -> subprocess.Popen:
    """``python -m evdispatch ARGS`` with its output to the file ``log`` (``proc.log``), not
    a pipe: a long-running child that logs more than a pipe holds (64 KiB) while nobody
    reads it would block on its next log line and freeze."""
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "evdispatch", *args], env=env,
                                stdout=fh, stderr=subprocess.STDOUT)
    proc.log = str(log)
    return proc


def stop(proc: subprocess.Popen, sig=signal.SIGTERM) -> tuple[int, str]:
    """Stop ``proc`` (``sig``, then kill after 20 s); its exit code and output (its pipe, or
    the log file named by ``proc.log``)."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    if proc.stdout is not None:
        out = proc.stdout.read()
        proc.stdout.close()
    else:
        out = Path(proc.log).read_text(errors="replace")
    return proc.returncode, out
