"""IEEE C37.118.2 codec: property round trips, hand-assembled frames, typed rejections."""

from __future__ import annotations

import collections
import collections.abc
import math
import os
import struct
from datetime import UTC, datetime

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evdispatch.drivers import c37118 as c

# --------------------------------------------------------------------------- oracles


def crc_bitwise(data: bytes) -> int:
    """CRC-CCITT written out bit by bit from the standard's definition (an independent
    oracle for the codec's table/C implementation)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def with_crc(body: bytes) -> bytes:
    return body + struct.pack(">H", crc_bitwise(body))


# --------------------------------------------------------------------------- strategies

_ALPHABET = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_.:/ "
names = st.text(alphabet=_ALPHABET, max_size=16).map(str.rstrip)
u16 = st.integers(0, 0xFFFF)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)

phasor_channels = st.builds(c.PhasorChannel, names, st.booleans(), st.integers(1, 0xFFFFFF))
analog_channels = st.builds(c.AnalogChannel, names, st.integers(0, 255),
                            st.integers(-(1 << 23), (1 << 23) - 1).filter(bool))
digital_words = st.builds(c.DigitalWord, st.tuples(*[names] * 16), u16, u16)


@st.composite
def pmu_configs(draw):
    return c.PmuConfig(
        station=draw(names), idcode=draw(u16),
        phasors=tuple(draw(st.lists(phasor_channels, max_size=4))),
        analogs=tuple(draw(st.lists(analog_channels, max_size=3))),
        digitals=tuple(draw(st.lists(digital_words, max_size=2))),
        polar=draw(st.booleans()), phasor_float=draw(st.booleans()),
        analog_float=draw(st.booleans()), freq_float=draw(st.booleans()),
        f_nom_hz=draw(st.sampled_from([50.0, 60.0])), cfgcnt=draw(u16),
    )


@st.composite
def config_frames(draw, max_pmus=4):
    return c.ConfigFrame(
        idcode=draw(u16), pmus=tuple(draw(st.lists(pmu_configs(), min_size=1,
                                                    max_size=max_pmus))),
        time_base=draw(st.integers(1, 0xFFFFFF)), data_rate=draw(st.integers(-32768, 32767)),
        soc=draw(st.integers(0, 0xFFFFFFFF)), fracsec=draw(st.integers(0, 0xFFFFFF)),
        time_quality=draw(st.integers(0, 255)),
        cfg_type=draw(st.sampled_from([c.FrameType.CFG1, c.FrameType.CFG2])),
        version=draw(st.sampled_from([1, 2])),
    )


@st.composite
def raw_pmu_block(draw, p: c.PmuConfig):
    """Raw wire values of one PMU block, with the struct format and the engineering values
    the standard's scalings give (the expected decode)."""
    fmt, raw, ph = "H", [draw(u16)], []
    stat = raw[0]
    for ch in p.phasors:
        if p.phasor_float:
            a, b = draw(f32), draw(f32)
            fmt += "ff"
            ph.append((a, b))
        elif p.polar:
            a, b = draw(u16), draw(st.integers(-31416, 31416))
            fmt += "Hh"
            ph.append((a * ch.scale * 1e-5, b * 1e-4))
        else:
            a, b = draw(st.integers(-32768, 32767)), draw(st.integers(-32768, 32767))
            fmt += "hh"
            ph.append((a * ch.scale * 1e-5, b * ch.scale * 1e-5))
        raw += (a, b)
    if p.freq_float:
        fr, df = draw(f32), draw(f32)
        fmt += "ff"
        freq, dfreq = fr, df
    else:
        fr, df = draw(st.integers(-32768, 32767)), draw(st.integers(-32768, 32767))
        fmt += "hh"
        freq, dfreq = p.f_nom_hz + fr / 1000, df / 100
    raw += (fr, df)
    an = []
    for ch in p.analogs:
        if p.analog_float:
            a = draw(f32)
            fmt += "f"
            an.append(a)
        else:
            a = draw(st.integers(-32768, 32767))
            fmt += "h"
            an.append(a * ch.scale * 1e-5)
        raw.append(a)
    dg = [draw(u16) for _ in p.digitals]
    fmt += "H" * len(dg)
    raw += dg
    expected = c.PmuData(stat, tuple(ph), freq, dfreq, tuple(an), tuple(dg), p.polar)
    return fmt, raw, expected


@st.composite
def config_and_data(draw, max_pmus=4):
    cfg = draw(config_frames(max_pmus))
    blocks = [draw(raw_pmu_block(p)) for p in cfg.pmus]
    fmt = ">" + "".join(b[0] for b in blocks)
    body = struct.pack(fmt, *[v for b in blocks for v in b[1]])
    soc, frac, tq = draw(st.integers(0, 0xFFFFFFFF)), draw(st.integers(0, 0xFFFFFF)), \
        draw(st.integers(0, 255))
    size = 14 + len(body) + 2
    head = struct.pack(">BBHHII", 0xAA, cfg.version, size, cfg.idcode, soc, tq << 24 | frac)
    frame = with_crc(head + body)
    expected = c.DataFrame(cfg.idcode, soc, frac, tuple(b[2] for b in blocks), tq, cfg.version)
    return cfg, frame, expected


def close(a, b) -> bool:
    """Equality of decoded values up to float rounding of the integer scalings."""
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
    return a == b


def data_equal(got: c.DataFrame, exp: c.DataFrame) -> bool:
    if (got.idcode, got.soc, got.fracsec, got.time_quality, got.version) != \
            (exp.idcode, exp.soc, exp.fracsec, exp.time_quality, exp.version):
        return False
    for g, e in zip(got.pmus, exp.pmus, strict=True):
        if g.stat != e.stat or g.digitals != e.digitals or g.polar != e.polar:
            return False
        if not (close(g.phasors, e.phasors) and close(g.analogs, e.analogs)
                and close(g.freq_hz, e.freq_hz) and close(g.rocof_hz_s, e.rocof_hz_s)):
            return False
    return True


_settings = settings(max_examples=60, deadline=None,
                     suppress_health_check=[HealthCheck.too_slow])

# --------------------------------------------------------------------------- round trips


@pytest.mark.slow
@_settings
@given(config_frames())
def test_config_frame_round_trip(cfg):
    raw = c.encode_frame(cfg)
    assert len(raw) == struct.unpack(">H", raw[2:4])[0]
    assert crc_bitwise(raw[:-2]) == struct.unpack(">H", raw[-2:])[0]
    back = c.decode_frame(raw)
    assert back == cfg
    assert c.encode_frame(back) == raw


@_settings
@given(config_and_data())
def test_data_frame_decodes_raw_wire_values_and_reencodes_bytes(case):
    cfg, frame, expected = case
    # the configuration goes over the wire too
    cfg = c.decode_frame(c.encode_frame(cfg))
    codec = c.DataCodec(cfg)
    assert codec.frame_size == len(frame)
    got = codec.decode(frame)
    assert data_equal(got, expected)
    assert c.decode_frame(frame, cfg) == got
    assert codec.encode(got) == frame
    assert c.encode_frame(got, cfg) == frame


@_settings
@given(st.data())
def test_data_frame_value_round_trip_float_formats(data):
    """Values given in the other phasor coordinates are converted by the encoder."""
    p = data.draw(pmu_configs().filter(lambda p: p.phasor_float and p.phasors))
    cfg = c.ConfigFrame(1, (p,))
    codec = c.DataCodec(cfg)
    z = [complex(data.draw(st.floats(-1e4, 1e4)), data.draw(st.floats(-1e4, 1e4)))
         for _ in p.phasors]
    given_rect = c.PmuData(0, tuple((v.real, v.imag) for v in z), 50.0, 0.0,
                           tuple(0.0 for _ in p.analogs), tuple(0 for _ in p.digitals),
                           polar=False)
    back = codec.decode(codec.encode(c.DataFrame(1, 0, 0, (given_rect,))))
    for got, want in zip(back.pmus[0].phasors_complex(), z, strict=True):
        assert abs(got - want) <= 1e-6 * max(1.0, abs(want))


def test_several_pmus_mixed_formats_hand_values():
    pmus = (
        c.PmuConfig("PMU-B01", 11, (c.PhasorChannel("V1", False, 100000),
                                    c.PhasorChannel("I1", True, 1000)),
                    (c.AnalogChannel("T", 1, 100000),), (c.DigitalWord(),), polar=True,
                    phasor_float=False, analog_float=False, freq_float=False),
        c.PmuConfig("PMU-B02", 12, (c.PhasorChannel("V1"),), polar=False),
        c.PmuConfig("PMU-B03", 13, (c.PhasorChannel("V1"),), polar=True, f_nom_hz=60.0),
    )
    cfg = c.ConfigFrame(10, pmus, time_base=1_000_000, data_rate=50)
    codec = c.DataCodec(cfg)
    frame = c.DataFrame(10, 1_765_000_000, 500_000, (
        c.PmuData(0, ((11547.0, 0.1234), (12.3, -2.5)), 50.012, -0.05, (21.0,), (0x8001,)),
        c.PmuData(c.make_stat(data_error=2), ((230.0, -1.0),), 49.9, 0.1, polar=False),
        c.PmuData(0, ((231.0, 3.0),), 60.01, 0.0),
    ))
    got = codec.decode(codec.encode(frame))
    a, b, d = got.pmus
    assert close(a.phasors, ((11547.0, 0.1234), (12.3, -2.5)))
    assert math.isclose(a.freq_hz, 50.012) and math.isclose(a.rocof_hz_s, -0.05)
    assert close(a.analogs, (21.0,)) and a.digitals == (0x8001,)
    assert c.decode_stat(b.stat)["data_error"] == 2 and not c.decode_stat(b.stat)["ok"]
    assert b.phasors == ((230.0, -1.0),) and not b.polar
    assert math.isclose(d.freq_hz, 60.01, rel_tol=1e-7)
    assert c.frame_datetime(got.soc, got.fracsec, cfg.time_base) == \
        datetime(2025, 12, 6, 5, 46, 40, 500_000, tzinfo=UTC)


# --------------------------------------------------------------------------- known frames


def test_crc_check_value():
    assert c.crc_ccitt(b"123456789") == 0x29B1 == crc_bitwise(b"123456789")


def test_hand_assembled_command_frame():
    # AA 42 = command frame, version 2; FRAMESIZE 18; IDCODE 1; SOC, FRACSEC; CMD 5 (send CFG-2)
    body = bytes.fromhex("AA42 0012 0001 5C0A3F00 0A0186A0 0005".replace(" ", ""))
    raw = with_crc(body)
    f = c.decode_frame(raw)
    assert f == c.CommandFrame(1, c.Command.SEND_CFG2, 0x5C0A3F00, 0x0186A0, 0x0A)
    assert c.encode_frame(f) == raw
    assert c.encode_command(1, c.Command.SEND_CFG2, 0x5C0A3F00, 0x0186A0)[:-2] == \
        bytes.fromhex("AA42001200015C0A3F00000186A00005")


def test_hand_assembled_cfg2_and_data_frame():
    stn = b"PMU-B01".ljust(16, b" ")
    cfg_body = (
        bytes.fromhex("AA32") + b"\x00\x00" + bytes.fromhex("0001 5C0A3F00 00000000".replace(" ", ""))
        + struct.pack(">IH", 1_000_000, 1)                       # TIME_BASE, NUM_PMU
        + stn + struct.pack(">HHHHH", 1, 0b0001, 1, 0, 1)        # IDCODE, FORMAT polar int
        + b"VA".ljust(16, b" ") + b"".join(f"D{i}".encode().ljust(16, b" ") for i in range(16))
        + struct.pack(">I", 1000)                                # PHUNIT: V, 0.01 V/bit
        + struct.pack(">HH", 0x0000, 0xFFFF)                     # DIGUNIT
        + struct.pack(">HH", 1, 3)                               # FNOM 50 Hz, CFGCNT 3
        + struct.pack(">h", 50)                                  # DATA_RATE
    )
    cfg_body = cfg_body[:2] + struct.pack(">H", len(cfg_body) + 2) + cfg_body[4:]
    cfg = c.decode_frame(with_crc(cfg_body))
    assert isinstance(cfg, c.ConfigFrame) and cfg.cfg_type == c.FrameType.CFG2
    (p,) = cfg.pmus
    assert (p.station, p.idcode, p.polar, p.phasor_float, p.freq_float) == \
        ("PMU-B01", 1, True, False, False)
    assert p.phasors == (c.PhasorChannel("VA", False, 1000),)
    assert p.digitals[0].names[15] == "D15" and p.f_nom_hz == 50.0 and p.cfgcnt == 3
    assert cfg.data_rate == 50 and cfg.data_frame_size == 28

    # data frame: STAT 0, |V| = 0x5A00 * 0.01 V, angle 3000e-4 rad, FREQ +12 mHz,
    # DFREQ -5 (= -0.05 Hz/s), one digital word
    data_body = bytes.fromhex("AA02001C00015C0A3F000807A120 0000 5A00 0BB8 000C FFFB 0001"
                              .replace(" ", ""))
    raw = with_crc(data_body)
    f = c.decode_frame(raw, cfg)
    assert (f.idcode, f.soc, f.fracsec, f.time_quality) == (1, 0x5C0A3F00, 500_000, 0x08)
    (d,) = f.pmus
    assert d.stat == 0 and d.digitals == (1,)
    assert math.isclose(d.phasors[0][0], 0x5A00 * 0.01) and math.isclose(d.phasors[0][1], 0.3)
    assert math.isclose(d.freq_hz, 50.012) and math.isclose(d.rocof_hz_s, -0.05)
    assert c.encode_frame(f, cfg) == raw


def test_header_frame_round_trip():
    f = c.HeaderFrame(3, "ELL PMU simulator, B01", 10, 20, 0)
    assert c.decode_frame(c.encode_frame(f)) == f


# --------------------------------------------------------------------------- rejections

_small_cases = config_and_data(max_pmus=2)


@_settings
@given(_small_cases, st.data())
def test_corrupted_byte_is_rejected_with_crc_error(case, data):
    cfg, frame, _ = case
    pos = data.draw(st.integers(4, len(frame) - 1))
    bit = data.draw(st.integers(0, 7))
    bad = bytearray(frame)
    bad[pos] ^= 1 << bit
    with pytest.raises(c.CrcError):
        c.DataCodec(cfg).decode(bytes(bad))
    with pytest.raises(c.CrcError):
        c.decode_frame(bytes(bad), cfg)


@_settings
@given(_small_cases, st.data())
def test_truncated_frame_is_rejected(case, data):
    cfg, frame, _ = case
    k = data.draw(st.integers(0, len(frame) - 1))
    with pytest.raises(c.TruncatedFrameError):
        c.decode_frame(frame[:k], cfg)
    with pytest.raises(c.TruncatedFrameError):
        c.DataCodec(cfg).decode(frame[:k])


@_settings
@given(_small_cases, st.data())
def test_wrong_length_field_is_rejected(case, data):
    cfg, frame, _ = case
    n = len(frame)
    size = data.draw(st.integers(0, 0xFFFF).filter(lambda s: s != n))
    bad = frame[:2] + struct.pack(">H", size) + frame[4:-2]
    bad = with_crc(bad)  # a consistent CRC: only the length field is wrong
    expected = c.TruncatedFrameError if size > n else c.FrameLengthError
    with pytest.raises(expected):
        c.decode_frame(bad, cfg)
    with pytest.raises(expected):
        c.DataCodec(cfg).decode(bad)


def test_data_frame_of_another_size_than_its_config():
    cfg = c.ConfigFrame(1, (c.PmuConfig("A", 1, (c.PhasorChannel("V"),)),))
    codec = c.DataCodec(cfg)
    raw = codec.encode(c.DataFrame(1, 0, 0, (c.PmuData(0, ((1.0, 0.0),), 50.0, 0.0),)))
    longer = with_crc(raw[:2] + struct.pack(">H", len(raw) + 2) + raw[4:-2] + b"\x00\x00")
    with pytest.raises(c.FrameLengthError, match="configuration implies"):
        codec.decode(longer)
    other = with_crc(raw[:4] + b"\x00\x02" + raw[6:-2])
    with pytest.raises(c.ConfigMismatchError):
        codec.decode(other)


@pytest.mark.parametrize(
    ("second_byte", "error"),
    [(0x61, c.UnknownFrameTypeError), (0x71, c.UnknownFrameTypeError),
     (0x03, c.UnknownFrameTypeError), (0x81, c.UnknownFrameTypeError),
     (0x52, c.UnsupportedFrameError)],
)
def test_unknown_and_unsupported_frame_types(second_byte, error):
    raw = with_crc(bytes([0xAA, second_byte]) + struct.pack(">HHII", 18, 1, 0, 0) + b"\x00\x00")
    with pytest.raises(error):
        c.decode_frame(raw)
    assert issubclass(error, c.C37118Error)


def test_other_rejections():
    ok = c.encode_command(1, c.Command.DATA_ON)
    with pytest.raises(c.SyncError):
        c.decode_frame(b"\x00" + ok[1:])
    with pytest.raises(c.C37118Error, match="configuration"):
        c.decode_frame(c.DataCodec(c.ConfigFrame(1, (c.PmuConfig("A", 1),))).encode(
            c.DataFrame(1, 0, 0, (c.PmuData(0, (), 50.0, 0.0),))))
    cfg = c.ConfigFrame(1, (c.PmuConfig("A", 1, (c.PhasorChannel("V", False, 1),),
                                        phasor_float=False),))
    codec = c.DataCodec(cfg)
    with pytest.raises(c.EncodeError, match="magnitude"):
        codec.encode(c.DataFrame(1, 0, 0, (c.PmuData(0, ((230.0, 0.0),), 50.0, 0.0),)))
    with pytest.raises(c.EncodeError, match="longer than 16"):
        c.encode_frame(c.ConfigFrame(1, (c.PmuConfig("X" * 17, 1),)))
    with pytest.raises(c.EncodeError):
        codec.encode(c.DataFrame(1, 0, 0, ()))
    for err in (c.CrcError, c.TruncatedFrameError, c.FrameLengthError, c.SyncError,
                c.UnknownFrameTypeError, c.EncodeError, c.ConfigMismatchError):
        assert issubclass(err, c.C37118Error)


# --------------------------------------------------------------------------- stream splitting


@_settings
@given(st.data())
def test_splitter_recovers_good_frames_around_bad_ones(data):
    cfg, frame, _ = data.draw(_small_cases)
    codec = c.DataCodec(c.decode_frame(c.encode_frame(cfg)))
    kinds = data.draw(st.lists(st.sampled_from(["good", "crc", "trunc", "garbage", "cmd"]),
                               min_size=1, max_size=12))
    stream, good = b"", []
    for k in kinds:
        if k == "good":
            stream += frame
            good.append(frame)
        elif k == "cmd":
            cmd = c.encode_command(cfg.idcode, c.Command.SEND_CFG2)
            stream += cmd
            good.append(cmd)
        elif k == "crc":
            stream += frame[:-1] + bytes([frame[-1] ^ 0x5A])
        elif k == "trunc":
            stream += frame[: data.draw(st.integers(1, len(frame) - 1))]
        else:
            stream += data.draw(st.binary(max_size=40).filter(lambda b: b"\xaa" not in b))
    # a trailing good frame so that a bad frame at the end is recognised as bad
    stream += frame
    good.append(frame)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=8)))
    sp = c.FrameSplitter()
    sp.expected_sizes[c.FrameType.DATA] = codec.frame_size
    out, prev = [], 0
    for cut in [*cuts, len(stream)]:
        out += sp.feed(stream[prev:cut])
        prev = cut
    # a corrupted or cut frame must never hide a good frame: every good one comes out
    assert out == good
    assert sp.counters["frames"] == len(good)
    n_bad = kinds.count("crc") + kinds.count("trunc")
    assert sp.counters["bad_crc"] + sp.counters["bad_length"] + sp.counters["unknown_type"] \
        >= (1 if n_bad else 0)


def test_splitter_counts_bad_crc_and_false_length():
    cfg = c.ConfigFrame(1, (c.PmuConfig("A", 1, (c.PhasorChannel("V"),)),))
    codec = c.DataCodec(cfg)
    fb = codec.encode(c.DataFrame(1, 0, 0, (c.PmuData(0, ((1.0, 0.0),), 50.0, 0.0),)))
    sp = c.FrameSplitter()  # no expected size: a false SYNC with a huge length field
    frames = sp.feed(b"\x00\xaa\x01" + fb + fb[:-1] + b"\x00" + fb)
    assert frames == [fb, fb]
    assert sp.counters["bad_crc"] == 1 and sp.counters["bad_length"] == 1
    assert sp.pending == 0
    assert {type(e) for e in sp.errors} == {c.CrcError, c.FrameLengthError}


def test_time_helpers():
    soc, frac = c.split_time(1_765_000_000.25, 1_000_000)
    assert (soc, frac) == (1_765_000_000, 250_000)
    assert c.frame_time(soc, frac, 1_000_000) == 1_765_000_000.25
    assert c.split_time(9.9999999, 1000) == (10, 0)
    st_ = c.make_stat(data_error=3, sync_lost=True, config_changed=True, trigger_reason=5)
    d = c.decode_stat(st_)
    assert d["data_error"] == 3 and d["sync_lost"] and d["config_changed"]
    assert d["trigger_reason"] == 5 and not d["ok"]
    assert c.decode_stat(0)["ok"]


def test_against_independent_parser_if_installed(monkeypatch):
    """Cross-check with the PyPI `synchrophasor` package (pyPMU), when present."""
    if os.environ.get("CI", "").lower() in {"1", "true", "yes"}:
        import synchrophasor.frame as frame_mod  # a test dependency: must be there in CI
    else:
        frame_mod = pytest.importorskip("synchrophasor.frame")
    # pyPMU 1.0.0a0 still uses collections.Sequence (removed in Python 3.10)
    monkeypatch.setattr(collections, "Sequence", collections.abc.Sequence, raising=False)
    pmu = c.PmuConfig("PMU-B01", 1, (c.PhasorChannel("VA", False, 1000),
                                     c.PhasorChannel("IA", True, 100)),
                      (c.AnalogChannel("X", 1, 100000),), (c.DigitalWord(),), polar=True,
                      phasor_float=False, analog_float=False, freq_float=False)
    cfg = c.ConfigFrame(1, (pmu,), time_base=1_000_000, data_rate=50, soc=1_765_000_000)
    raw_cfg = c.encode_frame(cfg)
    theirs = frame_mod.CommonFrame.convert2frame(raw_cfg)
    assert theirs.get_num_pmu() == 1 and theirs.get_data_rate() == 50
    assert theirs.get_station_name().strip() == "PMU-B01"
    codec = c.DataCodec(cfg)
    raw = codec.encode(c.DataFrame(1, 1_765_000_000, 250_000, (
        c.PmuData(0, ((230.5, 0.25), (12.0, -1.5)), 50.02, 0.03, (7.0,), (3,)),)))
    d = frame_mod.CommonFrame.convert2frame(raw, theirs)
    # pyPMU scales polar integer angles by PHUNIT as well; compare its raw wire integers
    raw_ph = [frame_mod.DataFrame._int2phasor(p, theirs.get_data_format()) for p in d._phasors]
    assert raw_ph == [(23050, 2500), (12000, -15000)]
    assert math.isclose(d.get_phasors()[0][0], 230.5)
    assert d.get_freq() == 20 and d.get_dfreq() == 3
    assert d.get_analog() == [7] and d.get_digital() == [3]


def test_float_freq_against_independent_parser(monkeypatch):
    """Float FREQ/DFREQ (and float phasors and analogs) cross-checked with `synchrophasor`.

    IEEE C37.118.2 carries a floating-point FREQ as the actual frequency [Hz], an integer one
    as the deviation from nominal [mHz]. pyPMU 1.0.0a0 range-checks a float FREQ in
    ``DataFrame._freq2int`` as if it were the deviation in Hz (|FREQ| <= 32.767), so it
    refuses 50.02 Hz while decoding; that one check is patched out here, nothing else.
    """
    if os.environ.get("CI", "").lower() in {"1", "true", "yes"}:
        import synchrophasor.frame as frame_mod
    else:
        frame_mod = pytest.importorskip("synchrophasor.frame")
    monkeypatch.setattr(collections, "Sequence", collections.abc.Sequence, raising=False)
    original = frame_mod.DataFrame._freq2int

    def freq2int(freq, data_format):
        fmt = data_format
        if isinstance(fmt, int):
            fmt = frame_mod.DataFrame._int2format(fmt)
        if fmt[3]:  # float: the actual frequency, any finite value
            return struct.unpack("!I", struct.pack("!f", float(freq)))[0]
        return original(freq, data_format)

    monkeypatch.setattr(frame_mod.DataFrame, "_freq2int", staticmethod(freq2int))
    pmu = c.PmuConfig("PMU-F01", 2, (c.PhasorChannel("VA", False, 1000),),
                      (c.AnalogChannel("X", 1, 100000),), (c.DigitalWord(),), polar=True,
                      phasor_float=True, analog_float=True, freq_float=True)
    cfg = c.ConfigFrame(2, (pmu,), time_base=1_000_000, data_rate=50, soc=1_765_000_000)
    theirs = frame_mod.CommonFrame.convert2frame(c.encode_frame(cfg))
    assert theirs.get_data_format() == (True, True, True, True)  # polar, float x3
    codec = c.DataCodec(cfg)
    raw = codec.encode(c.DataFrame(2, 1_765_000_000, 500_000, (
        c.PmuData(0, ((11547.0, 0.5),), 50.0213, -0.125, (7.25,), (3,)),)))
    d = frame_mod.CommonFrame.convert2frame(raw, theirs)
    assert math.isclose(d.get_freq(), 50.0213, rel_tol=1e-6)  # absolute Hz, not deviation
    assert math.isclose(d.get_dfreq(), -0.125)
    mag, ang = d.get_phasors()[0]
    assert math.isclose(mag, 11547.0, rel_tol=1e-6) and math.isclose(ang, 0.5, rel_tol=1e-6)
    assert math.isclose(d.get_analog()[0], 7.25) and d.get_digital() == [3]
    ours = codec.decode(raw).pmus[0]
    assert math.isclose(ours.freq_hz, d.get_freq(), rel_tol=1e-7)
