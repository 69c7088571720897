"""Fixtures shared by every test area.

- ``data_dir``: the real data folder. Outside CI a test that needs it is skipped when the
  folder is missing; with ``CI=true`` it fails with a clear message instead.
- an autouse leak check: a test must not leave threads or child processes behind.
- ``free_port``: a factory, ``free_port() -> int``, a TCP port on 127.0.0.1 free right now
  (never the same one twice in a session).
- ``bus_pair``: two connected zenoh peers ``(a, b)`` on loopback, multicast off, with a
  unique key prefix per test; both closed after the test.
- ``arun``: ``arun(coro, timeout=30)`` runs a coroutine in a fresh event loop and FAILS the
  test if it leaves asyncio tasks behind (the leak check for tasks).
- autouse ``_no_socket_leaks``: fails a test that leaves TCP sockets of this process open
  (listening ports of servers, client connections, zenoh links).
"""

from __future__ import annotations

import os
import threading
import time
import uuid

import pytest

from evdispatch.paths import data_dir as _data_dir
from tests.support import net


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


@pytest.fixture
def free_port():
    """Factory of free TCP ports on 127.0.0.1: ``port = free_port()``."""
    return net.free_port

@pytest.fixture
def bus_pair(free_port):
    """Two zenoh peers on loopback: ``a`` listens, ``b`` listens and connects to ``a``."""
    prefix = f"t{uuid.uuid4().hex[:10]}"
    pa, pb = free_port(), free_port()
    a = net.open_bus(prefix, [f"tcp/127.0.0.1:{pa}"], [])
    try:
        b = net.open_bus(prefix, [f"tcp/127.0.0.1:{pb}"], [f"tcp/127.0.0.1:{pa}"])
    except Exception:
        a.close()
        raise
    try:
        net.wait_connected(a, b)
        yield a, b
    finally:
        b.close()
        a.close()


@pytest.fixture
def arun():
    """Run a coroutine in a fresh loop; fail on leftover tasks: ``arun(coro, timeout=30)``."""
    return lambda coro, timeout=30.0: net.run_checked(coro, timeout)


@pytest.fixture(autouse=True)
def _no_socket_leaks(request):
    before = net.my_tcp_sockets()
    yield
    deadline = time.monotonic() + 5.0
    while True:
        left = net.my_tcp_sockets() - before
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    if left:
        pytest.fail(
            f"{request.node.nodeid} left TCP sockets open: {', '.join(sorted(left))}",
            pytrace=False,
        )
