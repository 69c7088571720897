"""Network helpers of the tests: free loopback ports, zenoh peer pairs, the asyncio task-leak
check and the TCP-socket census behind the socket-leak check (fixtures in tests/conftest.py)."""

from __future__ import annotations

import asyncio
import os
import socket
import time
import uuid

import pytest

from evdispatch.bus import Bus

_handed_out: set[int] = set()


def free_port() -> int:
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _handed_out:
            _handed_out.add(port)
            return port
    raise RuntimeError("no free port found")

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

def run_checked(coro, timeout: float):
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

def my_tcp_sockets() -> set[str]:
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


def port_open(host: str, port: int) -> bool:
    """Whether something accepts TCP connections on ``host:port`` now."""
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0
