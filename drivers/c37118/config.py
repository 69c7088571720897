"""C37.118.2 configuration frames (CFG-2, and CFG-1 of the same layout): the channels of each
PMU block, their formats and scalings.

Pure: bytes in, frozen dataclasses out, and back; no I/O.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from evdispatch.drivers.c37118.frames import (
    _HEADER,
    _HEADER_SIZE,
    INT16_MAX,
    INT16_MIN,
    VERSION_2011,
    C37118Error,
    EncodeError,
    FrameLengthError,
    FrameType,
    _check_range,
    _name_bytes,
    _name_str,
    _pack_header,
    _with_crc,
)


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


# --------------------------------------------------------------------------- configuration

_CFG_PMU_FIXED = struct.Struct(">16sHHHHH")  # STN, IDCODE, FORMAT, PHNMR, ANNMR, DGNMR


def _encode_config(f: ConfigFrame) -> bytes:
    if f.cfg_type not in (FrameType.CFG1, FrameType.CFG2):
        raise EncodeError(f"cfg_type {f.cfg_type} is not CFG-1 (2) or CFG-2 (3)")
    _check_range("TIME_BASE", f.time_base, 1, 0xFFFFFF)
    _check_range("NUM_PMU", len(f.pmus), 1, 0xFFFF)
    _check_range("DATA_RATE", f.data_rate, INT16_MIN, INT16_MAX)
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


