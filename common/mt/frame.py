"""Xsens MT framing: encode one message, and a streaming parser that never raises on input.

A message on the wire (MT Low Level Communication Protocol, "Message structure"):
``0xFA`` preamble, bus identifier (``0xFF`` for the master), message identifier, length (one byte,
or ``0xFF`` followed by a 16-bit big-endian length for payloads of 255 bytes and more), payload,
checksum. Every byte after the preamble, checksum included, sums to 0 modulo 256.
"""

from __future__ import annotations

from dataclasses import dataclass

PREAMBLE = 0xFA
BUS_MASTER = 0xFF
EXTENDED_LENGTH = 0xFF
MAX_PAYLOAD = 4096
"""Longest payload the parser accepts; a longer announced length is treated as a damaged header."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One message with a valid checksum; ``offset`` is the stream position of its preamble."""

    mid: int
    payload: bytes
    offset: int
    bus_id: int = BUS_MASTER


@dataclass(frozen=True, slots=True)
class BadFrame:
    """Bytes that did not form a valid message: ``reason`` is checksum, length or garbage."""

    offset: int
    reason: str
    size: int


def checksum(body: bytes | bytearray) -> int:
    """Checksum byte for ``body`` (bus id through the last payload byte)."""
    return (-sum(body)) & 0xFF


def encode_frame(mid: int, payload: bytes = b"", bus_id: int = BUS_MASTER) -> bytes:
    """Wire bytes of one message; payloads of 255 bytes and more get the extended length."""
    n = len(payload)
    if n > 0xFFFF:
        raise ValueError(f"payload of {n} bytes does not fit a 16-bit extended length")
    if n < EXTENDED_LENGTH:
        body = bytes((bus_id, mid, n)) + payload
    else:
        body = bytes((bus_id, mid, EXTENDED_LENGTH, n >> 8, n & 0xFF)) + payload
    return bytes((PREAMBLE,)) + body + bytes((checksum(body),))


class FrameParser:
    """Incremental parser: feed bytes in chunks of any size, get the complete valid frames.

    After garbage or a bad checksum it resyncs on the next preamble, so a damaged frame costs
    only itself. Bad frames and skipped garbage are counted and kept as :class:`BadFrame` records
    (take them with :meth:`take_errors`). No input makes it raise.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        self._buf = bytearray()
        self._base = 0
        self._max_payload = max_payload
        self._clean_since_good = True
        self._errors: list[BadFrame] = []
        self.frames = 0
        self.bad_frames = 0
        self.skipped_bytes = 0

    @property
    def offset(self) -> int:
        """Stream offset of the first byte not yet consumed."""
        return self._base

    def take_errors(self) -> list[BadFrame]:
        """The bad-frame records since the last call, in stream order."""
        errors, self._errors = self._errors, []
        return errors

    def _bad(self, offset: int, reason: str, size: int) -> None:
        self.bad_frames += 1
        self._clean_since_good = False
        self._errors.append(BadFrame(offset, reason, size))

    def _skip(self, start: int, stop: int) -> None:
        if stop > start:
            self.skipped_bytes += stop - start
            if self._clean_since_good:
                self._bad(self._base + start, "garbage", stop - start)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add bytes; return the frames completed by them, in order."""
        buf = self._buf
        buf += data
        frames: list[Frame] = []
        n = len(buf)
        pos = 0
        base = self._base
        max_payload = self._max_payload
        while True:
            start = buf.find(PREAMBLE, pos)
            if start < 0:
                self._skip(pos, n)
                pos = n
                break
            if start > pos:
                self._skip(pos, start)
                pos = start
            if n - start < 4:
                break
            if buf[start + 1] != BUS_MASTER:
                self._skip(start, start + 1)
                pos = start + 1
                continue
            length = buf[start + 3]
            header = 4
            if length == EXTENDED_LENGTH:
                if n - start < 6:
                    break
                length = (buf[start + 4] << 8) | buf[start + 5]
                header = 6
                if length > max_payload:
                    self._bad(base + start, "length", header)
                    self.skipped_bytes += 1
                    pos = start + 1
                    continue
            end = start + header + length + 1
            if end > n:
                break
            if sum(buf[start + 1 : end]) & 0xFF:
                self._bad(base + start, "checksum", end - start)
                self.skipped_bytes += 1
                pos = start + 1
                continue
            frames.append(Frame(buf[start + 2], bytes(buf[start + header : end - 1]), base + start))
            self._clean_since_good = True
            pos = end
        if pos:
            del buf[:pos]
            self._base = base + pos
        self.frames += len(frames)
        return frames

    def finish(self) -> list[Frame]:
        """End of stream: an incomplete frame left over is reported, and the rest rescanned."""
        frames: list[Frame] = []
        while self._buf:
            rest = bytes(self._buf)
            offset = self._base
            self._buf = bytearray()
            self._bad(offset, "truncated", len(rest))
            self.skipped_bytes += 1
            self._base = offset + 1
            frames += self.feed(rest[1:])
        return frames
