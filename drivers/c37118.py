"""A pure codec for IEEE C37.118.2-2011 synchrophasor frames.

Frames covered: command, header, configuration (CFG-1 and CFG-2, which share one layout) and
data frames; several PMUs per stream (``NUM_PMU``), polar or rectangular phasors, 16-bit
integer or 32-bit float phasors, analogs and FREQ/DFREQ (each chosen per PMU by its FORMAT
word), STAT and digital words, SOC / FRACSEC with the time-quality byte, TIME_BASE and the
CRC-CCITT check word (polynomial 0x1021, initial value 0xFFFF, no reflection, as the standard
prescribes; this is :func:`binascii.crc_hqx` with ``0xFFFF``). CFG-3 frames are recognised and
rejected with :class:`UnsupportedFrameError`.

Everything here is pure: bytes in, frozen dataclasses out, and back. No I/O, no logging.
A byte stream is cut into frames by :class:`FrameSplitter` (resynchronising on the SYNC byte
after a bad frame); a data frame is decoded with the :class:`DataCodec` compiled once from its
configuration frame (one precompiled :class:`struct.Struct` per stream layout).

Values are in engineering units: phasors [V] or [A], frequency [Hz] (absolute, not the
deviation), ROCOF [Hz/s]. For the integer formats the standard's scalings apply:
phasor = raw * PHUNIT * 1e-5 [V or A], polar angle = raw * 1e-4 [rad], FREQ = f_nom + raw/1000
[Hz], DFREQ = raw / 100 [Hz/s]. The standard leaves the ANUNIT scaling to the user; this codec
uses analog = raw * ANUNIT * 1e-5, the same convention as PHUNIT (with ANUNIT = 100000 an
analog is its raw integer).

Phasors are kept in the coordinates of their wire format: ``(magnitude, angle_rad)`` when the
PMU's format is polar, ``(real, imaginary)`` when rectangular, so that ``decode(encode(x))``
and ``encode(decode(b))`` are exact; :meth:`PmuData.phasors_complex` and
:meth:`PmuData.phasors_polar` convert.
"""

from __future__ import annotations

import binascii
import cmath
import math
import struct
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from enum import IntEnum
from typing import NamedTuple

from evdispatch.errors import EvDispatchError

__all__ = [
    "SYNC_BYTE",
    "VERSION_2005",
    "VERSION_2011",
    "FrameType",
    "Command",
    "C37118Error",
    "SyncError",
    "UnknownFrameTypeError",
    "UnsupportedFrameError",
    "TruncatedFrameError",
    "FrameLengthError",
    "CrcError",
    "ConfigMismatchError",
    "EncodeError",
    "CommandFrame",
    "HeaderFrame",
    "PhasorChannel",
    "AnalogChannel",
    "DigitalWord",
    "PmuConfig",
    "ConfigFrame",
    "PmuData",
    "DataFrame",
    "DataCodec",
    "FrameSplitter",
    "crc_ccitt",
    "peek",
    "decode_frame",
    "encode_frame",
    "encode_command",
    "decode_stat",
    "make_stat",
    "split_time",
    "frame_time",
    "frame_datetime",
]

#: First byte of every frame.
SYNC_BYTE = 0xAA
#: Version nibble of the SYNC word: 1 = C37.118-2005, 2 = C37.118.2-2011.
VERSION_2005 = 1
VERSION_2011 = 2
_VERSIONS = (VERSION_2005, VERSION_2011)
_DATA_SYNC2 = frozenset(_VERSIONS)  # second SYNC byte of a data frame: type 0 | version

_HEADER = struct.Struct(">BBHHII")  # sync, type|version, framesize, idcode, soc, fracsec
_HEADER_SIZE = _HEADER.size  # 14
_CRC = struct.Struct(">H")
_MIN_FRAME = _HEADER_SIZE + 2
_MAX_FRAME = 0xFFFF
_NAME_BYTES = 16
_INT16_MIN, _INT16_MAX = -32768, 32767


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


# --------------------------------------------------------------------------- frame classes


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


@dataclass(frozen=True, slots=True)
class PhasorChannel:
    """One phasor channel of a PMU: name (CHNAM) and PHUNIT.

    Attributes
    ----------
    name : str
        Channel name, at most 16 ASCII bytes.
    is_current : bool
        PHUNIT type byte: False = voltage, True = current.
    scale : int
        PHUNIT 24-bit conversion factor [1e-5 V or A per bit]; used by the integer format
        only (ignored, but transmitted, for float).
    """

    name: str
    is_current: bool = False
    scale: int = 1


@dataclass(frozen=True, slots=True)
class AnalogChannel:
    """One analog channel: name and ANUNIT (type byte and signed 24-bit scale).

    ``kind``: 0 = single point-on-wave, 1 = RMS, 2 = peak, 65-255 user defined.
    ``scale``: analog = raw * scale * 1e-5 for the integer format (this codec's convention).
    """

    name: str
    kind: int = 1
    scale: int = 100000


@dataclass(frozen=True, slots=True)
class DigitalWord:
    """One 16-bit digital status word: 16 channel names and DIGUNIT (normal, valid masks)."""

    names: tuple[str, ...] = ("",) * 16
    normal: int = 0
    valid: int = 0xFFFF


@dataclass(frozen=True, slots=True)
class PmuConfig:
    """The configuration of one PMU (one data block) of a stream.

    Attributes
    ----------
    station : str
        STN, at most 16 ASCII bytes.
    idcode : int
        IDCODE of this PMU's data source.
    phasors, analogs, digitals : tuple
        Channel definitions, in frame order.
    polar : bool
        FORMAT bit 0: phasors polar (True) or rectangular.
    phasor_float, analog_float, freq_float : bool
        FORMAT bits 1, 2, 3: 32-bit float (True) or 16-bit integer.
    f_nom_hz : float
        Nominal frequency, 50 or 60 [Hz].
    cfgcnt : int
        Configuration change count.
    """

    station: str
    idcode: int
    phasors: tuple[PhasorChannel, ...] = ()
    analogs: tuple[AnalogChannel, ...] = ()
    digitals: tuple[DigitalWord, ...] = ()
    polar: bool = True
    phasor_float: bool = True
    analog_float: bool = True
    freq_float: bool = True
    f_nom_hz: float = 50.0
    cfgcnt: int = 0

    @property
    def format_word(self) -> int:
        """The FORMAT word of this PMU."""
        return (
            int(self.polar)
            | int(self.phasor_float) << 1
            | int(self.analog_float) << 2
            | int(self.freq_float) << 3
        )

    @property
    def data_bytes(self) -> int:
        """Bytes of this PMU's block in a data frame."""
        return (
            2
            + len(self.phasors) * (8 if self.phasor_float else 4)
            + 2 * (4 if self.freq_float else 2)
            + len(self.analogs) * (4 if self.analog_float else 2)
            + 2 * len(self.digitals)
        )


@dataclass(frozen=True, slots=True)
class ConfigFrame:
    """A configuration frame (CFG-1 or CFG-2; same layout).

    Attributes
    ----------
    idcode : int
        IDCODE of the data stream (also the IDCODE of its data frames).
    pmus : tuple of PmuConfig
        One entry per PMU block (NUM_PMU).
    time_base : int
        FRACSEC counts per second (24 bits).
    data_rate : int
        Frames per second if > 0, seconds per frame if < 0.
    soc, fracsec, time_quality : int
        Time stamp of the frame.
    cfg_type : int
        :attr:`FrameType.CFG2` (default) or :attr:`FrameType.CFG1`.
    version : int
        Version nibble.
    """

    idcode: int
    pmus: tuple[PmuConfig, ...]
    time_base: int = 1_000_000
    data_rate: int = 50
    soc: int = 0
    fracsec: int = 0
    time_quality: int = 0
    cfg_type: int = FrameType.CFG2
    version: int = VERSION_2011

    @property
    def data_frame_size(self) -> int:
        """FRAMESIZE of the data frames this configuration describes [bytes]."""
        return _HEADER_SIZE + sum(p.data_bytes for p in self.pmus) + 2


class PmuData(NamedTuple):
    """The measurements of one PMU in a data frame (an immutable named tuple: cheap to build
    at tens of thousands of frames per second).

    Attributes
    ----------
    stat : int
        STAT word (see :func:`decode_stat`).
    phasors : tuple of (float, float)
        In the PMU's wire coordinates: (magnitude [V|A], angle [rad]) if ``polar``,
        else (real, imaginary) [V|A].
    freq_hz : float
        Frequency [Hz] (absolute).
    rocof_hz_s : float
        Rate of change of frequency [Hz/s].
    analogs : tuple of float
        Analog values (engineering units, see the module docstring).
    digitals : tuple of int
        Digital status words.
    polar : bool
        Whether ``phasors`` are polar pairs (set by the decoder from the configuration; the
        encoder converts if it differs from the configuration's format).
    """

    stat: int
    phasors: tuple[tuple[float, float], ...]
    freq_hz: float
    rocof_hz_s: float
    analogs: tuple[float, ...] = ()
    digitals: tuple[int, ...] = ()
    polar: bool = True

    def phasors_complex(self) -> tuple[complex, ...]:
        """Phasors as complex numbers [V|A]."""
        if self.polar:
            return tuple(cmath.rect(m, a) for m, a in self.phasors)
        return tuple(complex(re, im) for re, im in self.phasors)

    def phasors_polar(self) -> tuple[tuple[float, float], ...]:
        """Phasors as (magnitude [V|A], angle [rad]) pairs."""
        if self.polar:
            return self.phasors
        return tuple((math.hypot(re, im), math.atan2(im, re)) for re, im in self.phasors)


class DataFrame(NamedTuple):
    """A data frame: one time stamp, one block per PMU of the configuration (named tuple)."""

    idcode: int
    soc: int
    fracsec: int
    pmus: tuple[PmuData, ...]
    time_quality: int = 0
    version: int = VERSION_2011


Frame = CommandFrame | HeaderFrame | ConfigFrame | DataFrame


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


# --------------------------------------------------------------------------- configuration

_CFG_PMU_FIXED = struct.Struct(">16sHHHHH")  # STN, IDCODE, FORMAT, PHNMR, ANNMR, DGNMR


def _encode_config(f: ConfigFrame) -> bytes:
    if f.cfg_type not in (FrameType.CFG1, FrameType.CFG2):
        raise EncodeError(f"cfg_type {f.cfg_type} is not CFG-1 (2) or CFG-2 (3)")
    _check_range("TIME_BASE", f.time_base, 1, 0xFFFFFF)
    _check_range("NUM_PMU", len(f.pmus), 1, 0xFFFF)
    _check_range("DATA_RATE", f.data_rate, _INT16_MIN, _INT16_MAX)
    parts = [struct.pack(">IH", f.time_base, len(f.pmus))]
    for p in f.pmus:
        _check_range("PMU IDCODE", p.idcode, 0, 0xFFFF)
        _check_range("CFGCNT", p.cfgcnt, 0, 0xFFFF)
        if p.f_nom_hz not in (50, 60):
            raise EncodeError(f"f_nom_hz {p.f_nom_hz} is not 50 or 60")
        parts.append(_CFG_PMU_FIXED.pack(_name_bytes(p.station), p.idcode, p.format_word,
                                         len(p.phasors), len(p.analogs), len(p.digitals)))
        parts.extend(_name_bytes(c.name) for c in p.phasors)
        parts.extend(_name_bytes(c.name) for c in p.analogs)
        for d in p.digitals:
            if len(d.names) != 16:
                raise EncodeError(f"a digital word needs 16 channel names, got {len(d.names)}")
            parts.extend(_name_bytes(n) for n in d.names)
        for c in p.phasors:
            _check_range("PHUNIT scale", c.scale, 0, 0xFFFFFF)
            parts.append(struct.pack(">I", int(c.is_current) << 24 | c.scale))
        for c in p.analogs:
            _check_range("ANUNIT type", c.kind, 0, 0xFF)
            _check_range("ANUNIT scale", c.scale, -(1 << 23), (1 << 23) - 1)
            parts.append(struct.pack(">I", c.kind << 24 | (c.scale & 0xFFFFFF)))
        for d in p.digitals:
            _check_range("DIGUNIT normal", d.normal, 0, 0xFFFF)
            _check_range("DIGUNIT valid", d.valid, 0, 0xFFFF)
            parts.append(struct.pack(">HH", d.normal, d.valid))
        parts.append(struct.pack(">HH", 1 if p.f_nom_hz == 50 else 0, p.cfgcnt))
    parts.append(struct.pack(">h", f.data_rate))
    body = b"".join(parts)
    size = _HEADER_SIZE + len(body) + 2
    head = _pack_header(f.cfg_type, f.version, size, f.idcode, f.soc, f.fracsec, f.time_quality)
    return _with_crc(head + body)


def _decode_config(buf, ftype: int, version: int) -> ConfigFrame:
    end = len(buf) - 2  # first byte of the CRC

    def need(off: int, n: int, what: str) -> None:
        if off + n > end:
            raise FrameLengthError(
                f"configuration frame ends inside {what} (needs byte {off + n}, FRAMESIZE "
                f"leaves {end})"
            )

    _, _, _, idcode, soc, frac = _HEADER.unpack_from(buf)
    off = _HEADER_SIZE
    need(off, 6, "TIME_BASE/NUM_PMU")
    time_base, num_pmu = struct.unpack_from(">IH", buf, off)
    time_base &= 0xFFFFFF
    off += 6
    pmus = []
    for k in range(num_pmu):
        need(off, _CFG_PMU_FIXED.size, f"the block of PMU {k}")
        stn, pid, fmt, phn, ann, dgn = _CFG_PMU_FIXED.unpack_from(buf, off)
        off += _CFG_PMU_FIXED.size
        n_names = phn + ann + 16 * dgn
        need(off, 16 * n_names + 4 * (phn + ann + dgn) + 4, f"the channels of PMU {k}")
        names = [_name_str(buf[off + 16 * i : off + 16 * (i + 1)]) for i in range(n_names)]
        off += 16 * n_names
        units = struct.unpack_from(f">{phn + ann + dgn}I", buf, off)
        off += 4 * (phn + ann + dgn)
        phasors = []
        for i in range(phn):
            u = units[i]
            kind = u >> 24
            if kind > 1:
                raise C37118Error(f"PMU {k} phasor {i}: PHUNIT type byte {kind} is not "
                                  "0 (voltage) or 1 (current)")
            phasors.append(PhasorChannel(names[i], bool(kind), u & 0xFFFFFF))
        analogs = []
        for i in range(ann):
            u = units[phn + i]
            scale = u & 0xFFFFFF
            if scale & 0x800000:
                scale -= 1 << 24
            analogs.append(AnalogChannel(names[phn + i], u >> 24, scale))
        digitals = []
        for i in range(dgn):
            u = units[phn + ann + i]
            base = phn + ann + 16 * i
            digitals.append(DigitalWord(tuple(names[base : base + 16]), u >> 16, u & 0xFFFF))
        fnom, cfgcnt = struct.unpack_from(">HH", buf, off)
        off += 4
        pmus.append(PmuConfig(
            station=_name_str(stn), idcode=pid, phasors=tuple(phasors), analogs=tuple(analogs),
            digitals=tuple(digitals), polar=bool(fmt & 1), phasor_float=bool(fmt & 2),
            analog_float=bool(fmt & 4), freq_float=bool(fmt & 8),
            f_nom_hz=50.0 if fnom & 1 else 60.0, cfgcnt=cfgcnt,
        ))
    need(off, 2, "DATA_RATE")
    (rate,) = struct.unpack_from(">h", buf, off)
    off += 2
    if off != end:
        raise FrameLengthError(f"configuration frame has {end - off} bytes after DATA_RATE")
    return ConfigFrame(idcode, tuple(pmus), time_base, rate, soc, frac & 0xFFFFFF, frac >> 24,
                       ftype, version)


# --------------------------------------------------------------------------- data


class _PmuLayout:
    """Precomputed decoding parameters of one PMU block."""

    __slots__ = ("start", "n_ph", "polar", "ph_float", "ph_scales", "f_nom", "freq_float",
                 "n_an", "an_float", "an_scales", "n_dg", "stop", "cfg")

    def __init__(self, p: PmuConfig, start: int):
        self.cfg = p
        self.start = start
        self.n_ph = len(p.phasors)
        self.polar = p.polar
        self.ph_float = p.phasor_float
        self.ph_scales = tuple(c.scale * 1e-5 for c in p.phasors)
        self.f_nom = float(p.f_nom_hz)
        self.freq_float = p.freq_float
        self.n_an = len(p.analogs)
        self.an_float = p.analog_float
        self.an_scales = tuple(c.scale * 1e-5 for c in p.analogs)
        self.n_dg = len(p.digitals)
        # values: stat, 2*n_ph phasor numbers, freq, dfreq, n_an analogs, n_dg digitals
        self.stop = start + 1 + 2 * self.n_ph + 2 + self.n_an + self.n_dg

    def fmt(self) -> str:
        ph = ("ff" if self.ph_float else ("Hh" if self.polar else "hh")) * self.n_ph
        fr = "ff" if self.freq_float else "hh"
        an = ("f" if self.an_float else "h") * self.n_an
        return "H" + ph + fr + an + "H" * self.n_dg

    def builder(self, offset: int):
        """A function ``v -> PmuData`` for the values tuple of the whole frame, where this
        block starts at ``offset``: generated source with the indices and scalings as
        constants (the way :func:`collections.namedtuple` builds its classes)."""
        ns: dict = {"P": PmuData, "new": tuple.__new__}
        o = offset
        items = []
        for j in range(self.n_ph):
            a, b = f"v[{o + 1 + 2 * j}]", f"v[{o + 2 + 2 * j}]"
            ns[f"s{j}"] = self.ph_scales[j]
            if self.ph_float:
                items.append(f"({a}, {b})")
            elif self.polar:
                items.append(f"({a} * s{j}, {b} * 1e-4)")
            else:
                items.append(f"({a} * s{j}, {b} * s{j})")
        ph = _tuple_src(items)
        k = o + 1 + 2 * self.n_ph
        if self.freq_float:
            fr, df = f"v[{k}]", f"v[{k + 1}]"
        else:
            ns["f_nom"] = self.f_nom
            fr, df = f"f_nom + v[{k}] * 1e-3", f"v[{k + 1}] * 1e-2"
        k += 2
        if self.an_float or not self.n_an:
            an = f"v[{k}:{k + self.n_an}]"
        else:
            for j, sc in enumerate(self.an_scales):
                ns[f"a{j}"] = sc
            an = _tuple_src([f"v[{k + j}] * a{j}" for j in range(self.n_an)])
        k += self.n_an
        dg = f"v[{k}:{k + self.n_dg}]"
        # tuple.__new__ directly: the named tuple without its Python-level __new__
        src = (f"def build(v):\n    return new(P, (v[{o}], {ph}, {fr}, {df}, {an}, {dg}, "
               f"{self.polar}))\n")
        exec(src, ns)  # noqa: S102 - numbers and names generated here only, nothing from input
        return ns["build"]


_new_tuple = tuple.__new__


def _tuple_src(items: list[str]) -> str:
    if not items:
        return "()"
    return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"


class DataCodec:
    """Encoder/decoder of the data frames of one configuration (compiled once).

    Parameters
    ----------
    config : ConfigFrame
        The stream's configuration (CFG-2 or CFG-1).
    check_idcode : bool
        Reject data frames whose IDCODE is not the configuration's.

    Notes
    -----
    The whole frame is unpacked by one precompiled :class:`struct.Struct`; decoding cost is
    then a few tuple slices per PMU.
    """

    def __init__(self, config: ConfigFrame, check_idcode: bool = True):
        self.config = config
        self.check_idcode = check_idcode
        layouts, start = [], 0
        for p in config.pmus:
            lay = _PmuLayout(p, start)
            layouts.append(lay)
            start = lay.stop
        self._layouts = tuple(layouts)
        self._body = struct.Struct(">" + "".join(lay.fmt() for lay in layouts))
        self.frame_size = _HEADER_SIZE + self._body.size + 2
        assert self.frame_size == config.data_frame_size
        self._whole = struct.Struct(">BBHHII" + self._body.format[1:] + "H")
        # the body values follow the 6 header values in the unpacked tuple
        self._builders = tuple(lay.builder(6 + lay.start) for lay in layouts)

    # -- decoding
    def decode(self, buf: bytes | bytearray | memoryview) -> DataFrame:
        """Decode one data frame (exactly one frame in ``buf``).

        Raises
        ------
        TruncatedFrameError, FrameLengthError, CrcError, SyncError, UnknownFrameTypeError,
        ConfigMismatchError
        """
        size = self.frame_size
        if len(buf) != size or buf[0] != SYNC_BYTE or buf[1] not in _DATA_SYNC2 or \
                (buf[2] << 8 | buf[3]) != size:
            self._diagnose(buf)
        v = self._whole.unpack(buf)
        if binascii.crc_hqx(memoryview(buf)[: size - 2], 0xFFFF) != v[-1]:
            raise CrcError("data frame CRC does not match")
        idcode = v[3]
        if self.check_idcode and idcode != self.config.idcode:
            raise ConfigMismatchError(
                f"data frame IDCODE {idcode} is not the configuration's {self.config.idcode}")
        pmus = tuple([build(v) for build in self._builders])
        frac = v[5]
        return _new_tuple(DataFrame, (idcode, v[4], frac & 0xFFFFFF, pmus, frac >> 24,
                                      v[1] & 0xF))

    def _diagnose(self, buf) -> None:
        ftype, version, size, idcode = peek(buf)
        if ftype != FrameType.DATA:
            raise C37118Error(f"frame type {ftype.name} is not a data frame")
        if len(buf) < size:
            raise TruncatedFrameError(f"frame has {len(buf)} bytes, FRAMESIZE announces {size}")
        if len(buf) > size:
            raise FrameLengthError(f"frame has {len(buf)} bytes, FRAMESIZE announces {size}")
        raise FrameLengthError(
            f"data frame FRAMESIZE {size} is not the {self.frame_size} bytes its "
            "configuration implies")

    # -- encoding
    def encode(self, frame: DataFrame) -> bytes:
        """Bytes of a data frame of this configuration.

        Raises
        ------
        EncodeError
            Wrong number of PMU blocks or channels, or a value outside its integer range.
        """
        if len(frame.pmus) != len(self._layouts):
            raise EncodeError(f"{len(frame.pmus)} PMU blocks for a configuration of "
                              f"{len(self._layouts)}")
        vals: list = []
        for i, (lay, d) in enumerate(zip(self._layouts, frame.pmus, strict=True)):
            if len(d.phasors) != lay.n_ph or len(d.analogs) != lay.n_an or \
                    len(d.digitals) != lay.n_dg:
                raise EncodeError(
                    f"PMU {i}: {len(d.phasors)} phasors, {len(d.analogs)} analogs, "
                    f"{len(d.digitals)} digitals for a configuration of {lay.n_ph}, "
                    f"{lay.n_an}, {lay.n_dg}")
            vals.append(_check_range("STAT", d.stat, 0, 0xFFFF))
            phasors = d.phasors
            if d.polar != lay.polar:
                phasors = d.phasors_polar() if lay.polar else tuple(
                    (c.real, c.imag) for c in d.phasors_complex())
            if lay.ph_float:
                for a, b in phasors:
                    vals += (a, b)
            else:
                for j, ((a, b), sc) in enumerate(zip(phasors, lay.ph_scales, strict=True)):
                    if sc == 0:
                        raise EncodeError(f"PMU {i} phasor {j}: PHUNIT scale 0 in integer format")
                    if lay.polar:
                        ang = b * 1e4
                        if math.isfinite(ang) and not -31416 <= round(ang) <= 31416:
                            ang = math.remainder(b, math.tau) * 1e4  # wrap to [-pi, pi]
                        vals += (_int_of(a / sc, 0, 0xFFFF, f"PMU {i} phasor {j} magnitude"),
                                 _int_of(ang, -31416, 31416, f"PMU {i} phasor {j} angle"))
                    else:
                        vals += (_int_of(a / sc, _INT16_MIN, _INT16_MAX, f"PMU {i} phasor {j} re"),
                                 _int_of(b / sc, _INT16_MIN, _INT16_MAX, f"PMU {i} phasor {j} im"))
            if lay.freq_float:
                vals += (d.freq_hz, d.rocof_hz_s)
            else:
                vals += (_int_of((d.freq_hz - lay.f_nom) * 1e3, _INT16_MIN, _INT16_MAX,
                                 f"PMU {i} FREQ"),
                         _int_of(d.rocof_hz_s * 1e2, _INT16_MIN, _INT16_MAX, f"PMU {i} DFREQ"))
            if lay.an_float:
                vals += d.analogs
            else:
                for j, (a, sc) in enumerate(zip(d.analogs, lay.an_scales, strict=True)):
                    if sc == 0:
                        raise EncodeError(f"PMU {i} analog {j}: ANUNIT scale 0 in integer format")
                    vals.append(_int_of(a / sc, _INT16_MIN, _INT16_MAX, f"PMU {i} analog {j}"))
            for w in d.digitals:
                vals.append(_check_range("digital word", w, 0, 0xFFFF))
        head = _pack_header(FrameType.DATA, frame.version, self.frame_size, frame.idcode,
                            frame.soc, frame.fracsec, frame.time_quality)
        try:
            body = self._body.pack(*vals)
        except (struct.error, OverflowError) as exc:
            raise EncodeError(f"data frame value not representable: {exc}") from exc
        return _with_crc(head + body)


def _int_of(x: float, lo: int, hi: int, what: str) -> int:
    if not math.isfinite(x):
        raise EncodeError(f"{what} is not finite ({x})")
    r = round(x)
    if not lo <= r <= hi:
        raise EncodeError(f"{what} = {r} (raw) is outside [{lo}, {hi}]")
    return r


# --------------------------------------------------------------------------- generic entry


def decode_frame(buf: bytes | bytearray | memoryview,
                 config: ConfigFrame | DataCodec | None = None) -> Frame:
    """Decode one complete frame.

    Parameters
    ----------
    buf : bytes-like
        Exactly one frame, CRC included.
    config : ConfigFrame or DataCodec, optional
        Needed for data frames (pass a :class:`DataCodec` to avoid recompiling per frame).

    Returns
    -------
    CommandFrame, HeaderFrame, ConfigFrame or DataFrame

    Raises
    ------
    C37118Error
        One of its subclasses: :class:`SyncError`, :class:`UnknownFrameTypeError`,
        :class:`UnsupportedFrameError`, :class:`TruncatedFrameError`,
        :class:`FrameLengthError`, :class:`CrcError`, :class:`ConfigMismatchError`;
        a plain :class:`C37118Error` for a data frame without a configuration.
    """
    ftype, version, _ = _check_frame(buf)
    if ftype == FrameType.DATA:
        if config is None:
            raise C37118Error("a data frame needs its configuration frame to be decoded")
        codec = config if isinstance(config, DataCodec) else DataCodec(config)
        return codec.decode(buf)
    if ftype == FrameType.COMMAND:
        return _decode_command(buf, version)
    if ftype == FrameType.HEADER:
        return _decode_header(buf, version)
    if ftype in (FrameType.CFG1, FrameType.CFG2):
        return _decode_config(buf, ftype, version)
    raise UnsupportedFrameError(f"frame type {ftype.name} is not supported by this codec")


def encode_frame(frame: Frame, config: ConfigFrame | DataCodec | None = None) -> bytes:
    """Bytes of a frame (a data frame needs its configuration)."""
    if isinstance(frame, DataFrame):
        if config is None:
            raise EncodeError("a data frame needs its configuration frame to be encoded")
        codec = config if isinstance(config, DataCodec) else DataCodec(config)
        return codec.encode(frame)
    if isinstance(frame, CommandFrame):
        return _encode_command(frame)
    if isinstance(frame, ConfigFrame):
        return _encode_config(frame)
    if isinstance(frame, HeaderFrame):
        return _encode_header(frame)
    raise EncodeError(f"not a C37.118 frame: {type(frame).__name__}")


# --------------------------------------------------------------------------- stream framing


@dataclass
class FrameSplitter:
    """Cut a TCP byte stream into CRC-checked frames, resynchronising on the SYNC byte.

    A bad frame (unknown type, impossible length, bad CRC) is counted in ``counters`` and
    recorded in ``errors`` (cleared by each :meth:`feed`); the splitter then skips one byte
    and searches the next SYNC byte, so the frames that follow are recovered.

    Attributes
    ----------
    max_frame_bytes : int
        Largest FRAMESIZE accepted.
    expected_sizes : dict
        Frame type -> exact FRAMESIZE (e.g. data frames once the CFG-2 is known); a frame
        of that type with another size is rejected at once instead of waiting for its bytes.
    """

    max_frame_bytes: int = _MAX_FRAME
    expected_sizes: dict[int, int] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=lambda: {
        "frames": 0, "bad_crc": 0, "bad_length": 0, "unknown_type": 0, "skipped_bytes": 0})
    errors: list[C37118Error] = field(default_factory=list)

    def __post_init__(self):
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes buffered but not yet part of a complete frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Drop buffered bytes (e.g. after a reconnect)."""
        self._buf.clear()

    def _reject(self, counter: str, err: C37118Error) -> None:
        self.counters[counter] += 1
        self.errors.append(err)
        del self._buf[:1]

    def _later_frame(self, size: int) -> bool:
        """Whether a complete valid frame starts inside the first ``size`` bytes (after 0):
        the length field of the frame at 0 is then false (a corrupted or false SYNC)."""
        buf = self._buf
        i = 0
        while True:
            i = buf.find(SYNC_BYTE, i + 1)
            if i < 0 or i >= size or i + _MIN_FRAME > len(buf):
                return False
            t = buf[i + 1]
            if t & 0x80 or ((t >> 4) & 0x7) > FrameType.CFG3 or (t & 0xF) not in _VERSIONS:
                continue
            n = buf[i + 2] << 8 | buf[i + 3]
            if n < _MIN_FRAME or i + n > len(buf):
                continue
            j = i + n
            if crc_ccitt(memoryview(buf)[i : j - 2]) == (buf[j - 2] << 8 | buf[j - 1]):
                return True

    def feed(self, data: bytes) -> list[bytes]:
        """Add received bytes; return the complete frames with a valid CRC, in order."""
        self.errors.clear()
        buf = self._buf
        buf += data
        out: list[bytes] = []
        counters = self.counters
        while buf:
            i = buf.find(SYNC_BYTE)
            if i < 0:
                counters["skipped_bytes"] += len(buf)
                buf.clear()
                break
            if i:
                counters["skipped_bytes"] += i
                del buf[:i]
            if len(buf) < 4:
                break
            t = buf[1]
            if t & 0x80 or ((t >> 4) & 0x7) > FrameType.CFG3 or (t & 0xF) not in _VERSIONS:
                self._reject("unknown_type", UnknownFrameTypeError(
                    f"SYNC second byte 0x{t:02X} is not a known frame type/version"))
                continue
            size = buf[2] << 8 | buf[3]
            exp = self.expected_sizes.get((t >> 4) & 0x7)
            if size < _MIN_FRAME or size > self.max_frame_bytes or (exp is not None and
                                                                   size != exp):
                self._reject("bad_length", FrameLengthError(
                    f"FRAMESIZE {size} is impossible here"
                    + (f" (expected {exp})" if exp is not None else "")))
                continue
            if len(buf) < size:
                if self._later_frame(size):
                    self._reject("bad_length", FrameLengthError(
                        f"FRAMESIZE {size} runs over a later complete frame"))
                    continue
                break
            if crc_ccitt(memoryview(buf)[: size - 2]) != (buf[size - 2] << 8 | buf[size - 1]):
                self._reject("bad_crc", CrcError("frame CRC does not match"))
                continue
            out.append(bytes(buf[:size]))
            del buf[:size]
            counters["frames"] += 1
        return out
