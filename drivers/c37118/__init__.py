"""A pure codec for IEEE C37.118.2-2011 synchrophasor frames.

Frames covered: command, header, configuration (CFG-1 and CFG-2, which share one layout) and
data frames; several PMUs per stream (``NUM_PMU``), polar or rectangular phasors, 16-bit
integer or 32-bit float phasors, analogs and FREQ/DFREQ (each chosen per PMU by its FORMAT
word), STAT and digital words, SOC / FRACSEC with the time-quality byte, TIME_BASE and the
CRC-CCITT check word (polynomial 0x1021, initial value 0xFFFF, no reflection, as the standard
prescribes; this is :func:`binascii.crc_hqx` with ``0xFFFF``). CFG-3 frames are recognised and
rejected with :class:`UnsupportedFrameError`.

Everything here is pure: bytes in, frozen dataclasses out, and back. No I/O, no logging.
The package has one module per part of the standard: :mod:`.frames` (header, CRC, time
tags, STAT, command and header frames), :mod:`.config` (CFG-1/CFG-2), :mod:`.data` (data
frames and :class:`DataCodec`, built once per configuration) and :mod:`.stream`
(:class:`FrameSplitter`, which cuts a byte stream into frames and resynchronises on the SYNC
byte after a bad frame); this module re-exports them and decodes any frame.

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

from evdispatch.drivers.c37118.config import (
    AnalogChannel,
    ConfigFrame,
    DigitalWord,
    PhasorChannel,
    PmuConfig,
    _decode_config,
    _encode_config,
)
from evdispatch.drivers.c37118.data import DataCodec, DataFrame, PmuData
from evdispatch.drivers.c37118.frames import (
    SYNC_BYTE,
    VERSION_2005,
    VERSION_2011,
    C37118Error,
    Command,
    CommandFrame,
    ConfigMismatchError,
    CrcError,
    EncodeError,
    FrameLengthError,
    FrameType,
    HeaderFrame,
    SyncError,
    TruncatedFrameError,
    UnknownFrameTypeError,
    UnsupportedFrameError,
    _check_frame,
    _decode_command,
    _decode_header,
    _encode_command,
    _encode_header,
    crc_ccitt,
    decode_stat,
    encode_command,
    frame_datetime,
    frame_time,
    make_stat,
    peek,
    split_time,
)
from evdispatch.drivers.c37118.stream import FrameSplitter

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

Frame = CommandFrame | HeaderFrame | ConfigFrame | DataFrame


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


