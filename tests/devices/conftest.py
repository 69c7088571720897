"""Fixtures of the device-layer tests (real sockets on 127.0.0.1, no mocks).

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

import asyncio
import os
import socket
import time
import uuid

import pytest

from evdispatch.bus import Bus

_handed_out: set[int] = set()


def _free_port() -> int:
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _handed_out:
            _handed_out.add(port)
            return port
    raise RuntimeError("no free port found")


@pytest.fixture
def free_port():
    """Factory of free TCP ports on 127.0.0.1: ``port = free_port()``."""
    return _free_port


def open_bus(prefix: str, listen: list[str], connect: list[str]) -> Bus:
    return Bus.open(
        {
            "prefix": prefix,
            "zenoh": {"mode": "peer", "listen": listen, "connect": connect, "multicast": False},
        }
    )


def wait_connected(a: Bus, b: Bus, timeout_s: float = 10.0) -> None:
    """Block until a message published by ``b`` reaches ``a`` and vice versa."""
    from evdispatch.messages import Health

    for src, dst in ((b, a), (a, b)):
        got = []
        key = f"{dst.prefix}/probe/{uuid.uuid4().hex[:8]}"
        sub = dst.subscribe(key, lambda k, m, got=got: got.append(m), expected=Health)
        try:
            deadline = time.monotonic() + timeout_s
            while not got:
                if time.monotonic() > deadline:
                    raise TimeoutError("zenoh peers did not connect")
                src.publish(key, Health(component="probe", status="ok"))
                time.sleep(0.02)
        finally:
            sub.close()


@pytest.fixture
def bus_pair(free_port):
    """Two zenoh peers on loopback: ``a`` listens, ``b`` listens and connects to ``a``."""
    prefix = f"t{uuid.uuid4().hex[:10]}"
    pa, pb = free_port(), free_port()
    a = open_bus(prefix, [f"tcp/127.0.0.1:{pa}"], [])
    try:
        b = open_bus(prefix, [f"tcp/127.0.0.1:{pb}"], [f"tcp/127.0.0.1:{pa}"])
    except Exception:
        a.close()
        raise
    try:
        wait_connected(a, b)
        yield a, b
    finally:
        b.close()
        a.close()


def _run_checked(coro, timeout: float):
    async def main():
        failed = False
        try:
            return await asyncio.wait_for(coro, timeout)
        except BaseException:
            failed = True
            raise
        finally:
            for _ in range(3):  # let finished tasks settle
                await asyncio.sleep(0)
            me = asyncio.current_task()
            left = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
            for t in left:
                t.cancel()
            await asyncio.gather(*left, return_exceptions=True)
            # a test that already failed keeps its own traceback; leftovers are its echo
            if left and not failed:
                names = ", ".join(sorted(t.get_name() for t in left))
                pytest.fail(f"asyncio tasks left running: {names}", pytrace=False)

    return asyncio.run(main())


@pytest.fixture
def arun():
    """Run a coroutine in a fresh loop; fail on leftover tasks: ``arun(coro, timeout=30)``."""
    return lambda coro, timeout=30.0: _run_checked(coro, timeout)


def _my_tcp_sockets() -> set[str]:
    """Descriptions of the TCP sockets this process holds (local:remote state)."""
    inodes = set()
    fd_dir = "/proc/self/fd"
    for fd in os.listdir(fd_dir):
        try:
            target = os.readlink(os.path.join(fd_dir, fd))
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as fh:
                lines = fh.readlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 9 and f[9] in inodes:
                local_port = int(f[1].rsplit(":", 1)[1], 16)
                remote_port = int(f[2].rsplit(":", 1)[1], 16)
                state = {"0A": "LISTEN", "01": "ESTABLISHED"}.get(f[3], f[3])
                found.add(f"{local_port}->{remote_port} {state} (inode {f[9]})")
    return found


@pytest.fixture(autouse=True)
def _no_socket_leaks(request):
    before = _my_tcp_sockets()
    yield
    deadline = time.monotonic() + 5.0
    while True:
        left = _my_tcp_sockets() - before
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    if left:
        pytest.fail(
            f"{request.node.nodeid} left TCP sockets open: {', '.join(sorted(left))}",
            pytrace=False,
        )
