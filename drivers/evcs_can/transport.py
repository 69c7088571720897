"""The CAN transport of the charging stations, shared by the driver and the simulator.

A bus is python-can's, opened by interface name (``can.Bus(interface=...)`` resolves
``virtual``, ``socketcand``, ``socketcan``); frames reach the asyncio loop through python-can's
:class:`can.Notifier` given that loop; a failing bus is reported once and then reads as
silence until the notifier is stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable

import can

from evdispatch.drivers.evcs_can.codec import CanFrameError

__all__ = ["open_can_bus", "notify", "stop_notifier", "wait_event", "in_thread"]

#: Longest a notifier thread blocks in ``recv`` [s]: bounds the time :func:`stop_notifier`
#: waits for it.
RECV_TIMEOUT_S = 0.05


def open_can_bus(interface: str, channel: str, host: str | None = None,
                 port: int | None = None, can_filters=None) -> can.BusABC:
    """Open a python-can bus of the configured interface (blocking: run it in a thread).

    Parameters
    ----------
    interface : {"virtual", "socketcand", "socketcan"}
        python-can interface name.
    channel : str
        Virtual channel name, socketcand's remote interface, or the local CAN interface.
    host, port : str, int
        socketcand server (``socketcand`` only).
    can_filters : list of dict, optional
        python-can acceptance filters.
    """
    extra: dict = {}
    if interface == "socketcand":
        if host is None or port is None:
            raise CanFrameError("interface socketcand needs host and port")
        extra = {"host": host, "port": int(port), "tcp_tune": True}
    elif interface == "virtual":
        extra = {"receive_own_messages": False}
    return can.Bus(interface=interface, channel=channel, can_filters=can_filters, **extra)


class _EndsQuietly:
    """The bus as a notifier's reader sees it: the first failing ``recv`` is handed to the
    loop's ``on_error`` and every later one reads as silence. python-can's reader thread
    re-raises a bus error after reporting it, so a dropped link (a socketcand server gone)
    printed an unhandled-thread traceback; the driver reconnects on the report alone."""

    def __init__(self, bus: can.BusABC, loop: asyncio.AbstractEventLoop,
                 on_error: Callable[[Exception], None] | None):
        self._bus, self._loop, self._on_error = bus, loop, on_error
        self._failed = False
        self.channel_info = bus.channel_info

    def fileno(self) -> int:
        # a reader thread for every interface: a failed socket's descriptor would stay
        # readable and spin the loop
        raise NotImplementedError

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._failed:  # until the notifier is stopped
            time.sleep(timeout or 0.0)
            return None
        try:
            return self._bus.recv(timeout)
        except Exception as exc:
            self._failed = True
            if self._on_error is not None and not self._loop.is_closed():
                self._loop.call_soon_threadsafe(self._on_error, exc)
            return None


def notify(bus: can.BusABC, on_frame: Callable[[can.Message], None],
           on_error: Callable[[Exception], None] | None = None) -> can.Notifier:
    """Deliver every frame of ``bus`` to ``on_frame(msg)`` in the running loop.

    ``on_error(exc)`` runs in the loop once if the bus fails; the notifier then receives
    nothing more. Stop it with :func:`stop_notifier` before shutting the bus down.
    """
    loop = asyncio.get_running_loop()
    return can.Notifier(_EndsQuietly(bus, loop, on_error), [on_frame], timeout=RECV_TIMEOUT_S,
                        loop=loop)


def stop_notifier(notifier: can.Notifier | None) -> None:
    """Stop a notifier (waits at most about :data:`RECV_TIMEOUT_S` for its thread); the bus
    stays open."""
    if notifier is not None:
        notifier.stop(timeout=4 * RECV_TIMEOUT_S)


async def wait_event(event: asyncio.Event, timeout_s: float) -> bool:
    """Wait for ``event`` at most ``timeout_s`` [s]; True if it was set.

    Unlike ``asyncio.wait_for`` on Python 3.11 this never swallows a cancellation that
    coincides with the event being set.
    """
    if event.is_set():
        return True
    waiter = asyncio.ensure_future(event.wait())
    try:
        done, _ = await asyncio.wait({waiter}, timeout=timeout_s)
    finally:
        if not waiter.done():
            waiter.cancel()
    return bool(done)


async def in_thread(func, *args):
    """Run a blocking call that returns a bus in a worker thread; if the caller is cancelled
    (timeout), the bus it eventually returns is shut down instead of leaking."""
    loop = asyncio.get_running_loop()
    fut = loop.run_in_executor(None, func, *args)
    try:
        return await asyncio.shield(fut)
    except asyncio.CancelledError:

        def _discard(f):
            if not f.cancelled() and f.exception() is None:
                with contextlib.suppress(Exception):
                    f.result().shutdown()

        fut.add_done_callback(_discard)
        raise
