"""C37.118.2 frames: constants, errors, the common header and CRC, time tags, STAT words,
and the command and header frames.

Pure: bytes in, frozen dataclasses out, and back; no I/O.
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from enum import IntEnum

from evdispatch.errors import EvDispatchError

#: First byte of every frame.
SYNC_BYTE = 0xAA
#: Version nibble of the SYNC word: 1 = C37.118-2005, 2 = C37.118.2-2011.
VERSION_2005 = 1
VERSION_2011 = 2
_VERSIONS = (VERSION_2005, VERSION_2011)
DATA_SYNC2 = frozenset(_VERSIONS)  # second SYNC byte of a data frame: type 0 | version

_HEADER = struct.Struct(">BBHHII")  # sync, type|version, framesize, idcode, soc, fracsec
_HEADER_SIZE = _HEADER.size  # 14
_CRC = struct.Struct(">H")
_MIN_FRAME = _HEADER_SIZE + 2
_MAX_FRAME = 0xFFFF
_NAME_BYTES = 16
INT16_MIN, INT16_MAX = -32768, 32767


class FrameType(IntEnum):
    """Frame type, bits 6-4 of the second SYNC byte."""

    DATA = 0
    HEADER = 1
    CFG1 = 2
    CFG2 = 3
    COMMAND = 4
    CFG3 = 5


class Command(IntEnum):
    """CMD word of a command frame."""

    DATA_OFF = 1
    DATA_ON = 2
    SEND_HDR = 3
    SEND_CFG1 = 4
    SEND_CFG2 = 5
    SEND_CFG3 = 6
    EXTENDED = 8


# --------------------------------------------------------------------------- errors


class C37118Error(EvDispatchError):
    """Base class of every error of the C37.118 codec."""


class SyncError(C37118Error):
    """The frame does not start with the SYNC byte 0xAA."""


class UnknownFrameTypeError(C37118Error):
    """The SYNC word names a frame type or version that the standard does not define."""


class UnsupportedFrameError(C37118Error):
    """A valid frame type this codec does not decode (CFG-3)."""


class TruncatedFrameError(C37118Error):
    """Fewer bytes than the header or the FRAMESIZE field announces."""


class FrameLengthError(C37118Error):
    """The FRAMESIZE field is inconsistent (too small, trailing bytes, or not the size that
    the configuration implies)."""


class CrcError(C37118Error):
    """The CRC-CCITT check word does not match the frame."""


class ConfigMismatchError(C37118Error):
    """A data frame does not belong to the configuration it is decoded with."""


class EncodeError(C37118Error):
    """A value cannot be represented in the frame's format (range, name length, ASCII)."""


# --------------------------------------------------------------------------- helpers


def crc_ccitt(data: bytes | bytearray | memoryview) -> int:
    """CRC-CCITT of ``data`` as C37.118.2 defines it (poly 0x1021, init 0xFFFF, no xor-out).

    Parameters
    ----------
    data : bytes-like
        The frame without its two check bytes.

    Returns
    -------
    int
        The 16-bit check word.
    """
    return binascii.crc_hqx(data, 0xFFFF)


def split_time(t_s: float, time_base: int) -> tuple[int, int]:
    """Split a POSIX time into (SOC, FRACSEC count) for a TIME_BASE.

    Parameters
    ----------
    t_s : float
        Seconds since 1970-01-01 UTC [s].
    time_base : int
        Counts per second of FRACSEC.

    Returns
    -------
    (int, int)
        Second of century and the fraction-of-second count (0 <= count < time_base).
    """
    soc = math.floor(t_s)
    count = round((t_s - soc) * time_base)
    if count >= time_base:
        soc, count = soc + 1, count - time_base
    return int(soc), int(count)


def frame_time(soc: int, fracsec: int, time_base: int) -> float:
    """POSIX time [s] of SOC + FRACSEC / TIME_BASE."""
    return soc + fracsec / time_base


def frame_datetime(soc: int, fracsec: int, time_base: int) -> datetime:
    """Aware UTC datetime of SOC + FRACSEC / TIME_BASE (microsecond resolution)."""
    micro = round(fracsec * 1_000_000 / time_base)
    return datetime.fromtimestamp(soc, tz=UTC) + timedelta(microseconds=micro)


def decode_stat(stat: int) -> dict[str, int | bool]:
    """Unpack a STAT word into named fields.

    Returns
    -------
    dict
        ``data_error`` (0 good, 1 PMU error, 2 test mode, 3 PMU error: do not use),
        ``sync_lost`` (bit 13), ``sort_by_arrival`` (12), ``trigger`` (11),
        ``config_changed`` (10), ``data_modified`` (9), ``time_quality`` (bits 8-6),
        ``unlocked`` (bits 5-4), ``trigger_reason`` (bits 3-0), and ``ok`` (data usable:
        no data error and the PMU in sync).
    """
    data_error = (stat >> 14) & 0x3
    sync_lost = bool(stat & 0x2000)
    return {
        "data_error": data_error,
        "sync_lost": sync_lost,
        "sort_by_arrival": bool(stat & 0x1000),
        "trigger": bool(stat & 0x0800),
        "config_changed": bool(stat & 0x0400),
        "data_modified": bool(stat & 0x0200),
        "time_quality": (stat >> 6) & 0x7,
        "unlocked": (stat >> 4) & 0x3,
        "trigger_reason": stat & 0xF,
        "ok": data_error == 0 and not sync_lost,
    }


def make_stat(
    data_error: int = 0,
    sync_lost: bool = False,
    sort_by_arrival: bool = False,
    trigger: bool = False,
    config_changed: bool = False,
    data_modified: bool = False,
    time_quality: int = 0,
    unlocked: int = 0,
    trigger_reason: int = 0,
) -> int:
    """Build a STAT word from its fields (see :func:`decode_stat`)."""
    return (
        (data_error & 0x3) << 14
        | int(bool(sync_lost)) << 13
        | int(bool(sort_by_arrival)) << 12
        | int(bool(trigger)) << 11
        | int(bool(config_changed)) << 10
        | int(bool(data_modified)) << 9
        | (time_quality & 0x7) << 6
        | (unlocked & 0x3) << 4
        | (trigger_reason & 0xF)
    )


def _name_bytes(name: str) -> bytes:
    try:
        raw = name.encode("ascii")
    except UnicodeEncodeError as exc:
        raise EncodeError(f"name {name!r} is not ASCII") from exc
    if len(raw) > _NAME_BYTES:
        raise EncodeError(f"name {name!r} is longer than {_NAME_BYTES} bytes")
    return raw.ljust(_NAME_BYTES, b" ")


def _name_str(raw: bytes) -> str:
    return raw.rstrip(b" \x00").decode("ascii", errors="replace")


def _check_range(what: str, value: int, lo: int, hi: int) -> int:
    if not lo <= value <= hi:
        raise EncodeError(f"{what} = {value} is outside [{lo}, {hi}]")
    return value


# --------------------------------------------------------------------------- frames


@dataclass(frozen=True, slots=True)
class CommandFrame:
    """A command frame (client -> PMU/PDC).

    Attributes
    ----------
    idcode : int
        IDCODE of the destination data stream.
    command : int
        CMD word (see :class:`Command`).
    soc, fracsec, time_quality : int
        Time stamp of the command (fracsec = 24-bit count, time_quality = the FRACSEC
        top byte).
    extframe : bytes
        Extended frame data (even length, for CMD 8 or user commands).
    version : int
        Version nibble of the SYNC word.
    """

    idcode: int
    command: int
    soc: int = 0
    fracsec: int = 0
    time_quality: int = 0
    extframe: bytes = b""
    version: int = VERSION_2011


@dataclass(frozen=True, slots=True)
class HeaderFrame:
    """A header frame: human-readable ASCII description of the stream."""

    idcode: int
    text: str
    soc: int = 0
    fracsec: int = 0
    time_quality: int = 0
    version: int = VERSION_2011


# --------------------------------------------------------------------------- header


def peek(buf: bytes | bytearray | memoryview) -> tuple[FrameType, int, int, int]:
    """Read the common header of a frame without checking its CRC.

    Parameters
    ----------
    buf : bytes-like
        At least the first 6 bytes of a frame.

    Returns
    -------
    (FrameType, int, int, int)
        Frame type, version, FRAMESIZE [bytes], IDCODE.

    Raises
    ------
    TruncatedFrameError, SyncError, UnknownFrameTypeError
    """
    if len(buf) < 6:
        raise TruncatedFrameError(f"frame of {len(buf)} bytes is shorter than its 6-byte header")
    if buf[0] != SYNC_BYTE:
        raise SyncError(f"first byte 0x{buf[0]:02X} is not the SYNC byte 0xAA")
    t = buf[1]
    ftype, version = (t >> 4) & 0x7, t & 0xF
    if t & 0x80 or ftype > FrameType.CFG3:
        raise UnknownFrameTypeError(f"SYNC second byte 0x{t:02X}: unknown frame type {ftype}")
    if version not in _VERSIONS:
        raise UnknownFrameTypeError(f"SYNC second byte 0x{t:02X}: unknown version {version}")
    size = buf[2] << 8 | buf[3]
    return FrameType(ftype), version, size, buf[4] << 8 | buf[5]


def _check_frame(buf, min_size: int = _MIN_FRAME) -> tuple[FrameType, int, int]:
    """Checks common to every frame: sync, type, length field, CRC. Returns (type, version,
    idcode)."""
    ftype, version, size, idcode = peek(buf)
    if size < min_size:
        raise FrameLengthError(f"FRAMESIZE {size} is below the minimum of {min_size} bytes")
    n = len(buf)
    if n < size:
        raise TruncatedFrameError(f"frame has {n} bytes, FRAMESIZE announces {size}")
    if n > size:
        raise FrameLengthError(f"frame has {n} bytes, FRAMESIZE announces {size}")
    expected = crc_ccitt(memoryview(buf)[: size - 2])
    got = buf[size - 2] << 8 | buf[size - 1]
    if got != expected:
        raise CrcError(f"CRC 0x{got:04X} does not match the computed 0x{expected:04X}")
    return ftype, version, idcode


def _pack_header(ftype: int, version: int, size: int, idcode: int, soc: int, fracsec: int,
                 time_quality: int) -> bytes:
    if version not in _VERSIONS:
        raise EncodeError(f"version {version} is not 1 (2005) or 2 (2011)")
    _check_range("FRAMESIZE", size, _MIN_FRAME, _MAX_FRAME)
    _check_range("IDCODE", idcode, 0, 0xFFFF)
    _check_range("SOC", soc, 0, 0xFFFFFFFF)
    _check_range("FRACSEC", fracsec, 0, 0xFFFFFF)
    _check_range("time quality", time_quality, 0, 0xFF)
    return _HEADER.pack(SYNC_BYTE, ftype << 4 | version, size, idcode, soc,
                        time_quality << 24 | fracsec)


def _with_crc(body: bytes) -> bytes:
    return body + _CRC.pack(crc_ccitt(body))


# --------------------------------------------------------------------------- command, header


def _encode_command(f: CommandFrame) -> bytes:
    if len(f.extframe) % 2:
        raise EncodeError("EXTFRAME must have an even number of bytes")
    _check_range("CMD", f.command, 0, 0xFFFF)
    size = _HEADER_SIZE + 2 + len(f.extframe) + 2
    head = _pack_header(FrameType.COMMAND, f.version, size, f.idcode, f.soc, f.fracsec,
                        f.time_quality)
    return _with_crc(head + struct.pack(">H", f.command) + bytes(f.extframe))


def _decode_command(buf, version: int) -> CommandFrame:
    if len(buf) < _HEADER_SIZE + 4:
        raise FrameLengthError(f"command frame of {len(buf)} bytes has no CMD word")
    _, _, _, idcode, soc, frac = _HEADER.unpack_from(buf)
    (cmd,) = struct.unpack_from(">H", buf, _HEADER_SIZE)
    ext = bytes(buf[_HEADER_SIZE + 2 : -2])
    return CommandFrame(idcode, cmd, soc, frac & 0xFFFFFF, frac >> 24, ext, version)


def encode_command(idcode: int, command: int, soc: int = 0, fracsec: int = 0,
                   version: int = VERSION_2011) -> bytes:
    """Bytes of a command frame (shortcut for ``encode_frame(CommandFrame(...))``)."""
    return _encode_command(CommandFrame(idcode, command, soc, fracsec, version=version))


def _encode_header(f: HeaderFrame) -> bytes:
    try:
        text = f.text.encode("ascii")
    except UnicodeEncodeError as exc:
        raise EncodeError("header text is not ASCII") from exc
    size = _HEADER_SIZE + len(text) + 2
    head = _pack_header(FrameType.HEADER, f.version, size, f.idcode, f.soc, f.fracsec,
                        f.time_quality)
    return _with_crc(head + text)


def _decode_header(buf, version: int) -> HeaderFrame:
    _, _, _, idcode, soc, frac = _HEADER.unpack_from(buf)
    text = bytes(buf[_HEADER_SIZE:-2]).decode("ascii", errors="replace")
    return HeaderFrame(idcode, text, soc, frac & 0xFFFFFF, frac >> 24, version)


