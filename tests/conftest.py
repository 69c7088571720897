"""Fixtures shared by every test area.

- ``data_dir``: the real data folder. Outside CI a test that needs it is skipped when the
  folder is missing; with ``CI=true`` it fails with a clear message instead.
- an autouse leak check: a test must not leave threads or child processes behind.
"""

from __future__ import annotations

import os
import threading
import time

import pytest

from evdispatch.paths import data_dir as _data_dir


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in {"1", "true", "yes"}


@pytest.fixture(scope="session")
def data_dir():
    path = _data_dir()
    if not (path / "README.md").exists():
        msg = (
            f"data folder not found at {path}: set EVDISPATCH_DATA to the folder holding "
            "desl-level3-ev-sessions/, acn-caltech-sessions/, simbench-profiles/, "
            "bsrn-payerne-2016-06/"
        )
        if _in_ci():
            pytest.fail(msg)
        pytest.skip(msg)
    return path


def _child_pids() -> set[int]:
    """Child processes of this process (Linux /proc), excluding zombies already reaped."""
    me = os.getpid()
    pids = set()
    try:
        entries = os.listdir("/proc")
    except OSError:
        return pids
    for entry in entries:
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        state, ppid = fields[0], int(fields[1])
        if ppid == me and state != "Z" and not _persistent_helper(entry):
            pids.add(int(entry))
    return pids


def _persistent_helper(pid: str) -> bool:
    """multiprocessing's forkserver and resource tracker: started once per process for the
    scenario-LP workers and kept by design (not leaks of a test)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            cmd = fh.read()
    except OSError:
        return False
    return b"multiprocessing.forkserver" in cmd or b"multiprocessing.resource_tracker" in cmd


# Threads that libraries start once per process and keep by design (not leaks of a test).
_PERSISTENT_THREAD_PREFIXES = ("pyo3-", "zenoh", "tokio", "asyncio_", "ThreadPoolExecutor")


def _live_threads() -> set[threading.Thread]:
    return {
        t
        for t in threading.enumerate()
        if t is not threading.main_thread()
        and t.is_alive()
        and not t.name.startswith(_PERSISTENT_THREAD_PREFIXES)
    }


@pytest.fixture(autouse=True)
def _no_leaks(request):
    threads_before = _live_threads()
    children_before = _child_pids()
    yield
    deadline = time.monotonic() + 5.0
    while True:
        new_threads = _live_threads() - threads_before
        new_children = _child_pids() - children_before
        if not (new_threads or new_children) or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    problems = []
    if new_threads:
        problems.append("threads left running: " + ", ".join(sorted(t.name for t in new_threads)))
    if new_children:
        problems.append(f"child processes left running: {sorted(new_children)}")
    if problems:
        pytest.fail(f"{request.node.nodeid} leaked: " + "; ".join(problems), pytrace=False)
