"""A small Modbus TCP server (MBAP framing; function codes 3, 6 and 16) for simulated devices.

Why not pymodbus's server: with pymodbus 3.x a TCP segment carrying several requests gets
only one answered (the transport hands the framer one frame per ``data_received`` and keeps
the rest until more bytes arrive), a request to an unknown unit id logs a traceback for each
request, and an undecodable request is answered ``80 01`` (function 0x80, not the request's
function code with bit 7 set). A converter answers each request of a pipelined segment in
order, with the standard exception of the request's own function code. This server does
that, on the device's register memory given as two callbacks.

Exceptions (Modbus Application Protocol V1.1b3, section 7): 01 for a function the device
does not implement (coils and discrete inputs FC1/2/5/15, input registers FC4 and others),
02 for an address outside the map, 03 for a malformed quantity or a value the device
refuses, 04 for an internal failure, 0B for a unit id that is not this device. A frame with
a protocol id other than 0 or an impossible length closes the connection, as the length
field can no longer be trusted to find the next frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
from collections.abc import Callable

from evdispatch.errors import EvDispatchError

log = logging.getLogger(__name__)

ILLEGAL_FUNCTION = 0x01
ILLEGAL_ADDRESS = 0x02
ILLEGAL_VALUE = 0x03
DEVICE_FAILURE = 0x04
GATEWAY_TARGET_FAILED = 0x0B

#: MBAP header: transaction id, protocol id, length (unit id + PDU), unit id.
_MBAP = struct.Struct(">HHHB")
#: Most requests answered per client before the server yields to the other clients.
_BATCH = 32


class ModbusException(EvDispatchError):
    """A request the device refuses with a Modbus exception code (see the module docstring)."""

    def __init__(self, code: int, message: str = ""):
        super().__init__(message or f"Modbus exception {code:02X}")
        self.code = int(code)


def parse_requests(buffer: bytearray) -> tuple[list[tuple[int, int, bytes]], bool]:
    """Take every complete request frame off the front of ``buffer``.

    Parameters
    ----------
    buffer : bytearray
        Bytes received and not yet parsed; consumed in place.

    Returns
    -------
    frames : list of (transaction id, unit id, PDU bytes)
    broken : bool
        True when the stream cannot be framed any more (protocol id not 0, length field
        below 2 or above 254): the caller closes the connection.
    """
    frames = []
    while len(buffer) >= _MBAP.size:
        tid, pid, length, unit = _MBAP.unpack_from(buffer)
        if pid != 0 or not 2 <= length <= 254:
            buffer.clear()
            return frames, True
        end = 6 + length
        if len(buffer) < end:
            break
        frames.append((tid, unit, bytes(buffer[_MBAP.size : end])))
        del buffer[:end]
    return frames, False


def _exception(function: int, code: int) -> bytes:
    return bytes([(function | 0x80) & 0xFF, code])


class ModbusTcpServer:
    """Modbus TCP server of one unit, on register memory given by two callbacks.

    Parameters
    ----------
    host, port : str, int
        Address to listen on; port 0 picks a free one (see :attr:`port` after start).
    unit : int
        Unit id answered; requests to another unit get exception 0B (logged once per id).
    read : callable
        ``read(address, count) -> list[int]`` of holding registers; raises
        :class:`ModbusException` (02 for an address outside the map).
    write : callable
        ``write(address, words) -> None``; raises :class:`ModbusException` (02 address, 03
        value refused). A refused write changes nothing.
    name : str
        Name in log lines.

    Attributes
    ----------
    counters : dict of str to int
        ``clients``, ``requests``, ``exceptions``, ``wrong_unit``, ``broken_streams``.
    """

    def __init__(self, host: str, port: int, unit: int, *, read: Callable, write: Callable,
                 name: str = "modbus"):
        self.host = host
        self._port = int(port)
        self.unit = int(unit)
        self._read = read
        self._write = write
        self.name = name
        self.counters = dict.fromkeys(
            ("clients", "requests", "exceptions", "wrong_unit", "broken_streams"), 0)
        self._wrong_units_logged: set[int] = set()
        self._server: asyncio.AbstractServer | None = None
        self._tasks: set[asyncio.Task] = set()

    @property
    def port(self) -> int:
        if self._server is not None and self._server.sockets:
            return self._server.sockets[0].getsockname()[1]
        return self._port

    async def start(self) -> None:
        if self._server is None:
            self._server = await asyncio.start_server(
                self._client, self.host, self._port, reuse_address=True)

    async def stop(self) -> None:
        server, self._server = self._server, None
        if server is None:
            return
        server.close()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(server.wait_closed(), 2.0)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._tasks.add(task)
        self.counters["clients"] += 1
        buffer = bytearray()
        try:
            while True:
                chunk = await reader.read(4096)
                if not chunk:
                    break
                buffer.extend(chunk)
                frames, broken = parse_requests(buffer)
                for i, (tid, unit, pdu) in enumerate(frames):
                    reply = self.handle(unit, pdu)
                    if reply is not None:
                        writer.write(_MBAP.pack(tid, 0, len(reply) + 1, unit) + reply)
                    if i % _BATCH == _BATCH - 1:
                        await asyncio.sleep(0)  # one client's burst must not starve others
                # A client that does not read its answers stops being read (TCP back-pressure).
                await writer.drain()
                if broken:
                    self.counters["broken_streams"] += 1
                    log.info("%s: unframeable Modbus TCP stream, closing the connection",
                             self.name)
                    break
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.CancelledError):
            pass  # cancelled only by stop(): end quietly (asyncio logs a cancelled handler)
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)
            self._tasks.discard(task)

    def handle(self, unit: int, pdu: bytes) -> bytes | None:
        """The response PDU to one request PDU (an exception response on refusal)."""
        self.counters["requests"] += 1
        function = pdu[0]
        try:
            if unit != self.unit:
                self.counters["wrong_unit"] += 1
                if unit not in self._wrong_units_logged:
                    self._wrong_units_logged.add(unit)
                    log.warning("%s: request to unit id %d (this device is unit %d); "
                                "answering exception 0B", self.name, unit, self.unit)
                raise ModbusException(GATEWAY_TARGET_FAILED)
            return self._dispatch(function, pdu[1:])
        except ModbusException as exc:
            self.counters["exceptions"] += 1
            return _exception(function, exc.code)
        except Exception:  # a fault of the device model must not kill the connection
            self.counters["exceptions"] += 1
            log.exception("%s: failure handling function %d", self.name, function)
            return _exception(function, DEVICE_FAILURE)

    def _dispatch(self, function: int, body: bytes) -> bytes:
        if function == 3:
            if len(body) != 4:
                raise ModbusException(ILLEGAL_VALUE)
            address, count = struct.unpack(">HH", body)
            if not 1 <= count <= 125:
                raise ModbusException(ILLEGAL_VALUE)
            words = self._read(address, count)
            return bytes([3, 2 * count]) + struct.pack(f">{count}H", *words)
        if function == 6:
            if len(body) != 4:
                raise ModbusException(ILLEGAL_VALUE)
            address, value = struct.unpack(">HH", body)
            self._write(address, [value])
            return bytes([6]) + body
        if function == 16:
            if len(body) < 5:
                raise ModbusException(ILLEGAL_VALUE)
            address, count, nbytes = struct.unpack(">HHB", body[:5])
            if not 1 <= count <= 123 or nbytes != 2 * count or len(body) != 5 + nbytes:
                raise ModbusException(ILLEGAL_VALUE)
            self._write(address, list(struct.unpack(f">{count}H", body[5:])))
            return bytes([16]) + body[:4]
        raise ModbusException(ILLEGAL_FUNCTION)
