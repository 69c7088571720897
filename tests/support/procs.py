"""Child processes of the tests: stopped as systemd would stop them, their output kept."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path


def start(args, env=None, log: Path | None = None, **kw) -> subprocess.Popen:
    """``python -m evdispatch ARGS``; its output in a pipe, or appended to ``log`` (a process
    that logs much must not block on a full pipe)."""
    out = subprocess.PIPE if log is None else open(log, "a")
    proc = subprocess.Popen([sys.executable, "-m", "evdispatch", *args], env=env, stdout=out,
                            stderr=subprocess.STDOUT, text=True, **kw)
    proc.log = log
    if log is not None:
        out.close()  # the child holds its own copy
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
