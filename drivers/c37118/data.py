"""C37.118.2 data frames: the measurements of each PMU block, and :class:`DataCodec`, the
encoder/decoder of the data frames of one configuration.

The decoder unpacks a whole frame with one :class:`struct.Struct` built from the
configuration, then cuts the values tuple into PMU blocks with precomputed indices and
scalings (plain code, no generated source).
"""

from __future__ import annotations

import binascii
import cmath
import math
import struct
from typing import NamedTuple

from evdispatch.drivers.c37118.config import ConfigFrame, PmuConfig
from evdispatch.drivers.c37118.frames import (
    _HEADER_SIZE,
    DATA_SYNC2,
    INT16_MAX,
    INT16_MIN,
    SYNC_BYTE,
    VERSION_2011,
    C37118Error,
    ConfigMismatchError,
    CrcError,
    EncodeError,
    FrameLengthError,
    FrameType,
    TruncatedFrameError,
    _check_range,
    _pack_header,
    _with_crc,
    peek,
)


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


# --------------------------------------------------------------------------- data


class _PmuLayout:
    """Precomputed decoding parameters of one PMU block.

    ``at`` is the index of the block's STAT in the values tuple of the whole frame (the
    header's 6 values come first); ``start``/``stop`` delimit the block in the body values.
    """

    __slots__ = ("start", "at", "n_ph", "polar", "ph_float", "ph_scales", "f_nom",
                 "freq_float", "n_an", "an_float", "an_scales", "n_dg", "stop", "cfg")

    def __init__(self, p: PmuConfig, start: int):
        self.cfg = p
        self.start = start
        self.at = _N_HEADER_VALUES + start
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

    def decoder(self):
        """A function ``v -> PmuData`` for the values tuple of the whole frame.

        A closure over this block's value indices and scalings, precomputed per phasor
        (local names and a comprehension over constant tuples are the fastest plain code).
        """
        o, polar = self.at, self.polar
        first = range(o + 1, o + 1 + 2 * self.n_ph, 2)  # index of each phasor's first number
        if self.ph_float:
            scaled = None
            at = tuple((i, i + 1) for i in first)
        elif polar:  # magnitude * PHUNIT, angle in 1e-4 rad
            scaled = tuple((i, i + 1, s, 1e-4)
                           for i, s in zip(first, self.ph_scales, strict=True))
        else:
            scaled = tuple((i, i + 1, s, s) for i, s in zip(first, self.ph_scales, strict=True))
        f_at = o + 1 + 2 * self.n_ph
        an_lo = f_at + 2
        dg_lo = an_lo + self.n_an
        dg_hi = dg_lo + self.n_dg
        f_nom = None if self.freq_float else self.f_nom
        analogs = None if self.an_float else tuple(zip(range(an_lo, dg_lo), self.an_scales,
                                                       strict=True))

        def decode(v: tuple) -> PmuData:
            if scaled is None:
                ph = tuple([(v[i], v[j]) for i, j in at])
            else:
                ph = tuple([(v[i] * s1, v[j] * s2) for i, j, s1, s2 in scaled])
            if f_nom is None:
                fr, df = v[f_at], v[f_at + 1]
            else:  # FREQ in mHz from nominal, DFREQ in 0.01 Hz/s
                fr, df = f_nom + v[f_at] * 1e-3, v[f_at + 1] * 1e-2
            an = v[an_lo:dg_lo] if analogs is None else tuple([v[i] * s for i, s in analogs])
            # tuple.__new__ directly: the named tuple without its Python-level __new__
            return _new_tuple(PmuData, (v[o], ph, fr, df, an, v[dg_lo:dg_hi], polar))

        return decode


#: Values of the common header in the unpacked tuple: sync, type, size, idcode, soc, fracsec.
_N_HEADER_VALUES = 6
_new_tuple = tuple.__new__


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
    The whole frame is unpacked by one :class:`struct.Struct` built here; decoding cost is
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
        self._decoders = tuple(lay.decoder() for lay in layouts)

    # -- decoding
    def decode(self, buf: bytes | bytearray | memoryview) -> DataFrame:
        """Decode one data frame (exactly one frame in ``buf``).

        Raises
        ------
        TruncatedFrameError, FrameLengthError, CrcError, SyncError, UnknownFrameTypeError,
        ConfigMismatchError
        """
        size = self.frame_size
        if len(buf) != size or buf[0] != SYNC_BYTE or buf[1] not in DATA_SYNC2 or \
                (buf[2] << 8 | buf[3]) != size:
            self._diagnose(buf)
        v = self._whole.unpack(buf)
        if binascii.crc_hqx(memoryview(buf)[: size - 2], 0xFFFF) != v[-1]:
            raise CrcError("data frame CRC does not match")
        idcode = v[3]
        if self.check_idcode and idcode != self.config.idcode:
            raise ConfigMismatchError(
                f"data frame IDCODE {idcode} is not the configuration's {self.config.idcode}")
        pmus = tuple([decode(v) for decode in self._decoders])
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
                        vals += (_int_of(a / sc, INT16_MIN, INT16_MAX, f"PMU {i} phasor {j} re"),
                                 _int_of(b / sc, INT16_MIN, INT16_MAX, f"PMU {i} phasor {j} im"))
            if lay.freq_float:
                vals += (d.freq_hz, d.rocof_hz_s)
            else:
                vals += (_int_of((d.freq_hz - lay.f_nom) * 1e3, INT16_MIN, INT16_MAX,
                                 f"PMU {i} FREQ"),
                         _int_of(d.rocof_hz_s * 1e2, INT16_MIN, INT16_MAX, f"PMU {i} DFREQ"))
            if lay.an_float:
                vals += d.analogs
            else:
                for j, (a, sc) in enumerate(zip(d.analogs, lay.an_scales, strict=True)):
                    if sc == 0:
                        raise EncodeError(f"PMU {i} analog {j}: ANUNIT scale 0 in integer format")
                    vals.append(_int_of(a / sc, INT16_MIN, INT16_MAX, f"PMU {i} analog {j}"))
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


