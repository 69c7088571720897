"""Cutting a C37.118.2 TCP byte stream into CRC-checked frames."""

from __future__ import annotations

from dataclasses import dataclass, field

from evdispatch.drivers.c37118.frames import (
    _MAX_FRAME,
    _MIN_FRAME,
    _VERSIONS,
    SYNC_BYTE,
    C37118Error,
    CrcError,
    FrameLengthError,
    FrameType,
    UnknownFrameTypeError,
    crc_ccitt,
)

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
