"""A socketcand-protocol TCP server bridging TCP clients to in-process virtual CAN channels.

`socketcand <https://github.com/linux-can/socketcand>`_ exposes CAN interfaces over TCP with
an ASCII protocol; python-can's ``socketcand`` interface is a client of it. This server
speaks the subset that client uses, so that a driver in another process reaches a CAN bus
simulated in this process (python-can ``virtual`` channels):

1. server ``< hi >``; client ``< open CHANNEL >``; server ``< ok >``;
2. client ``< rawmode >``; server ``< ok >``;
3. then, both ways: client ``< send ID LEN B0 B1 ... >`` (hex) puts a frame on the channel;
   every frame another node puts on the channel reaches the client as
   ``< frame ID SECS.USECS DATA >`` (``ID`` 3 hex digits for 11-bit ids, 8 for 29-bit ids,
   ``DATA`` contiguous hex).

Each TCP client is one node of its channel: it sees every frame of the other nodes (local
python-can ``virtual`` buses on the same channel name, other TCP clients) but not its own.
Malformed commands are counted (``counters["bad_commands"]``) and skipped, never answered in
raw mode (an ``< error >`` reply would be read as a CAN error frame by the client).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import socket

import can

from evdispatch.drivers.evcs_can.transport import notify, stop_notifier

log = logging.getLogger(__name__)

#: Default socketcand TCP port.
DEFAULT_PORT = 29536

_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_.:\-]{1,64}$")
_HEX_RE = re.compile(r"^[0-9A-Fa-f]{1,8}$")
_MAX_COMMAND = 256
#: Bytes queued towards a client beyond which frames for it are dropped.
WRITE_BUFFER_MAX = 256 * 1024
#: Frames dropped in a row after which a client that does not read is disconnected.
SLOW_CLIENT_DROPS = 2000
#: Frames per second one client may put on a channel: classic CAN at 500 kbit/s carries
#: about 4000 frames/s of 8 data bytes (about 125 bits each with stuffing).
MAX_FRAMES_S = 4000.0


def format_frame(msg: can.Message) -> str:
    """The ``< frame ... >`` line of a CAN message (socketcand raw mode).

    Parameters
    ----------
    msg : can.Message

    Returns
    -------
    str
    """
    if msg.is_extended_id:
        can_id = f"{msg.arbitration_id & 0x1FFFFFFF:08X}"
    else:
        can_id = f"{msg.arbitration_id & 0x7FF:03X}"
    secs = f"{msg.timestamp:.6f}"
    return f"< frame {can_id} {secs} {bytes(msg.data).hex().upper()} >"


def parse_send(command: str) -> can.Message:
    """Parse a ``< send ID LEN B0 ... >`` command into a CAN message.

    Parameters
    ----------
    command : str
        One command, ``<`` to ``>`` included.

    Returns
    -------
    can.Message

    Raises
    ------
    ValueError
        Not a well-formed send command (id, length, byte count or byte values).
    """
    parts = command.strip()[1:-1].split()
    if len(parts) < 3 or parts[0] != "send":
        raise ValueError(f"not a send command: {command!r}")
    id_text, len_text, data_text = parts[1], parts[2], parts[3:]
    if not _HEX_RE.match(id_text) or not _HEX_RE.match(len_text):
        raise ValueError(f"bad id or length in {command!r}")
    can_id = int(id_text, 16)
    extended = len(id_text) > 3
    if can_id > (0x1FFFFFFF if extended else 0x7FF):
        raise ValueError(f"CAN id {id_text} out of range")
    length = int(len_text, 16)
    if not 0 <= length <= 8 or length != len(data_text):
        raise ValueError(f"length {length} does not match {len(data_text)} data bytes")
    data = bytearray()
    for b in data_text:
        if not re.match(r"^[0-9A-Fa-f]{1,2}$", b):
            raise ValueError(f"bad data byte {b!r} in {command!r}")
        data.append(int(b, 16))
    return can.Message(arbitration_id=can_id, is_extended_id=extended, data=data, dlc=length)


class SocketcandServer:
    """socketcand-protocol server on a TCP port, serving python-can ``virtual`` channels.

    Parameters
    ----------
    host : str
        Address to listen on (loopback by default).
    port : int
        TCP port; 0 picks a free one (see :attr:`port` after :meth:`start`).
    channels : iterable of str, optional
        Channel names clients may open; any name when omitted.
    max_frames_s : float
        Frames per second one client may send (paced; its TCP stream backs up beyond).

    Attributes
    ----------
    counters : dict of str to int
        ``clients`` (accepted), ``frames_in`` (TCP -> CAN), ``frames_out`` (CAN -> TCP),
        ``bad_commands``, ``rejected`` (failed handshakes), ``dropped_slow`` (frames not
        queued to a client whose write buffer is full), ``slow_disconnects``.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, channels=None,
                 max_frames_s: float = MAX_FRAMES_S):
        self.host = host
        self.max_frames_s = float(max_frames_s)
        self._port = int(port)
        self.channels = None if channels is None else set(channels)
        self.counters = {
            "clients": 0, "frames_in": 0, "frames_out": 0, "bad_commands": 0, "rejected": 0,
            "dropped_slow": 0, "slow_disconnects": 0,
        }
        self._server: asyncio.AbstractServer | None = None
        self._handlers: set[asyncio.Task] = set()

    @property
    def port(self) -> int:
        """The TCP port listened on (the real one once started)."""
        if self._server is not None and self._server.sockets:
            return self._server.sockets[0].getsockname()[1]
        return self._port

    @property
    def running(self) -> bool:
        return self._server is not None

    async def start(self) -> None:
        """Listen on ``host:port``."""
        if self._server is not None:
            return
        self._server = await asyncio.start_server(
            self._on_client, self.host, self._port, reuse_address=True
        )
        log.info("socketcand server on %s:%d", self.host, self.port)

    async def stop(self) -> None:
        """Stop listening, disconnect every client and release their CAN nodes."""
        server, self._server = self._server, None
        if server is None:
            return
        server.close()
        for task in list(self._handlers):
            task.cancel()
        if self._handlers:
            await asyncio.gather(*self._handlers, return_exceptions=True)
        await server.wait_closed()

    async def __aenter__(self):
        await self.start()
        return self

    async def __aexit__(self, *exc):
        await self.stop()

    # ------------------------------------------------------------------ per client

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        task = asyncio.current_task()
        self._handlers.add(task)
        node: dict = {}
        try:
            await self._serve(reader, writer, node)
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.CancelledError):
            pass
        finally:
            # Release the node even when cancelled while releasing it (server stop).
            cleanup = asyncio.ensure_future(_release(node, writer))
            try:
                await asyncio.shield(cleanup)
            except asyncio.CancelledError:
                await cleanup
            self._handlers.discard(task)

    async def _serve(self, reader, writer, node: dict) -> None:
        peer = writer.get_extra_info("peername")
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        buffer = bytearray()
        writer.write(b"< hi >")
        await writer.drain()
        command, buffer = await _read_command(reader, buffer)
        if command is None:  # a connection probe: nothing to do
            return
        match = re.fullmatch(r"<\s*open\s+(\S+)\s*>", command)
        channel = match.group(1) if match else None
        if (
            channel is None
            or not _CHANNEL_RE.match(channel)
            or (self.channels is not None and channel not in self.channels)
        ):
            self.counters["rejected"] += 1
            log.warning("socketcand client %s: refused %r", peer, command)
            writer.write(b"< error could not open bus >")
            await writer.drain()
            return
        # The node exists from here on, so frames sent during the handshake are queued.
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        node["bus"] = bus
        writer.write(b"< ok >")
        await writer.drain()
        command, buffer = await _read_command(reader, buffer)
        if command is None or not re.fullmatch(r"<\s*rawmode\s*>", command):
            self.counters["rejected"] += 1
            log.warning("socketcand client %s: expected rawmode, got %r", peer, command)
            return
        writer.write(b"< ok >")
        await writer.drain()
        # python-can's client reads each handshake reply with one recv(): leave it time to
        # take the last "< ok >" alone before frames follow.
        await asyncio.sleep(0.02)
        self.counters["clients"] += 1

        drops = [0]  # consecutive frames dropped for this client

        def forward(msg: can.Message) -> None:
            if msg.is_error_frame or msg.is_remote_frame or writer.is_closing():
                return
            if writer.transport.get_write_buffer_size() > WRITE_BUFFER_MAX:
                # A client that does not read loses frames, then its connection.
                self.counters["dropped_slow"] += 1
                drops[0] += 1
                if drops[0] == SLOW_CLIENT_DROPS:
                    self.counters["slow_disconnects"] += 1
                    log.warning("socketcand client %s does not read: disconnecting", peer)
                    writer.transport.abort()
                return
            drops[0] = 0
            writer.write(format_frame(msg).encode("ascii"))
            self.counters["frames_out"] += 1

        node["notifier"] = notify(bus, forward)
        loop = asyncio.get_running_loop()
        next_slot = loop.time()
        while True:
            command, buffer = await _read_command(reader, buffer)
            if command is None:
                return
            try:
                msg = parse_send(command)
            except ValueError as exc:
                self.counters["bad_commands"] += 1
                log.debug("socketcand client %s: %s", peer, exc)
                await asyncio.sleep(0)  # garbage must not hold the loop either
                continue
            bus.send(msg)
            self.counters["frames_in"] += 1
            # A CAN bus carries a bounded frame rate: pace each client to it (the TCP
            # stream backs up), and yield so one client cannot starve the others.
            now = loop.time()
            next_slot = max(next_slot, now) + 1.0 / self.max_frames_s
            await asyncio.sleep(next_slot - now if next_slot - now > 0.005 else 0)


async def _release(node: dict, writer: asyncio.StreamWriter) -> None:
    stop_notifier(node.get("notifier"))
    bus = node.get("bus")
    if bus is not None:
        bus.shutdown()
    writer.close()
    with contextlib.suppress(Exception):
        await asyncio.wait_for(writer.wait_closed(), 1.0)


async def _read_command(reader: asyncio.StreamReader, buffer: bytearray):
    """Next ``< ... >`` command from the stream, or None at EOF.

    Garbage before a ``<`` and over-long commands are skipped.
    """
    while True:
        start = buffer.find(b"<")
        if start < 0:
            buffer.clear()
        else:
            if start:
                del buffer[:start]
            end = buffer.find(b">")
            if end >= 0:
                command = bytes(buffer[: end + 1]).decode("ascii", errors="replace")
                del buffer[: end + 1]
                return command, buffer
            if len(buffer) > _MAX_COMMAND:
                buffer.clear()
        chunk = await reader.read(4096)
        if not chunk:
            return None, buffer
        buffer.extend(chunk)
