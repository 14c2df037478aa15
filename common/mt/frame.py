"""Xsens MT framing: encode one message, and a streaming parser that never raises on input.

A message on the wire (MT Low Level Communication Protocol, "Message structure"):
``0xFA`` preamble, bus identifier (``0xFF`` for the master), message identifier, length (one byte,
or ``0xFF`` followed by a 16-bit big-endian length for payloads of 255 bytes and more), payload,
checksum. Every byte after the preamble, checksum included, sums to 0 modulo 256.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

PREAMBLE = 0xFA
BUS_MASTER = 0xFF
EXTENDED_LENGTH = 0xFF
MAX_PAYLOAD = 4096
"""Longest payload the parser accepts; a longer announced length is treated as a damaged header."""


class Frame(NamedTuple):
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


_VALID, _INCOMPLETE, _BAD_LENGTH, _BAD_CHECKSUM, _BAD_STRUCTURE, _NOT_A_FRAME, _SHARED = range(7)
MTDATA2_MID = 0x36


def items_cover_payload(
    payload: bytes | bytearray, start: int = 0, stop: int | None = None
) -> bool:
    """True when MTData2 items (identifier, size, data) tile ``payload[start:stop]`` exactly."""
    stop = len(payload) if stop is None else stop
    pos = start
    while pos + 3 <= stop:
        pos += 3 + payload[pos + 2]
    return pos == stop


class FrameParser:
    """Incremental parser: feed bytes in chunks of any size, get the complete valid frames.

    A frame is accepted when its checksum holds, an MTData2 payload is tiled exactly by its
    items, and no other valid frame starts inside it (a frame that swallowed the preamble of
    the next one, after a lost byte or a damaged length, is rejected that way). After garbage
    or a rejected frame it resyncs on the next preamble, so damage costs only the damaged
    frames. Bad frames and skipped garbage are counted and kept as :class:`BadFrame` records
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

    def _probe(self, buf: bytearray, start: int, n: int) -> tuple[int, int, int]:
        """(status, header length, end) of a frame candidate at ``start`` (a preamble)."""
        if n - start < 2:
            return _INCOMPLETE, 0, 0
        if buf[start + 1] != BUS_MASTER:
            return _NOT_A_FRAME, 0, 0
        if n - start < 4:
            return _INCOMPLETE, 0, 0
        length = buf[start + 3]
        header = 4
        if length == EXTENDED_LENGTH:
            if n - start < 6:
                return _INCOMPLETE, 0, 0
            length = (buf[start + 4] << 8) | buf[start + 5]
            header = 6
            if length > self._max_payload:
                return _BAD_LENGTH, header, start + header
        end = start + header + length + 1
        if end > n:
            return _INCOMPLETE, header, end
        if sum(buf[start + 1 : end]) & 0xFF:
            return _BAD_CHECKSUM, header, end
        if buf[start + 2] == MTDATA2_MID and not items_cover_payload(buf, start + header, end - 1):
            return _BAD_STRUCTURE, header, end
        return _VALID, header, end

    def _nested(self, buf: bytearray, start: int, end: int, n: int, final: bool) -> int:
        """_VALID if a valid frame starts inside (start, end - 1), _SHARED if one starts at the
        checksum byte (a 0xFA checksum standing in for the next frame's lost preamble: both are
        kept), _INCOMPLETE if undecided yet."""
        q = buf.find(PREAMBLE, start + 1, end)
        while q >= 0:
            status = self._probe(buf, q, n)[0]
            if status == _VALID:
                return _SHARED if q == end - 1 else _VALID
            if status == _INCOMPLETE and not final:
                return _INCOMPLETE
            q = buf.find(PREAMBLE, q + 1, end)
        return _NOT_A_FRAME

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add bytes; return the frames completed by them, in order."""
        self._buf += data
        return self._parse(final=False)

    def _parse(self, final: bool) -> list[Frame]:
        buf = self._buf
        frames: list[Frame] = []
        n = len(buf)
        pos = 0
        base = self._base
        reasons = {_BAD_LENGTH: "length", _BAD_CHECKSUM: "checksum", _BAD_STRUCTURE: "structure"}
        while True:
            start = buf.find(PREAMBLE, pos)
            if start < 0:
                self._skip(pos, n)
                pos = n
                break
            if start > pos:
                self._skip(pos, start)
                pos = start
            if (
                n - start >= 6
                and buf[start + 1] == BUS_MASTER
                and buf[start + 3] != EXTENDED_LENGTH
            ):
                header = 4
                end = start + 5 + buf[start + 3]
                if end > n:
                    break
                if sum(buf[start + 1 : end]) & 0xFF:
                    status = _BAD_CHECKSUM
                elif buf[start + 2] == MTDATA2_MID:
                    item, stop = start + 4, end - 1
                    while item + 3 <= stop:
                        item += 3 + buf[item + 2]
                    status = _VALID if item == stop else _BAD_STRUCTURE
                else:
                    status = _VALID
            else:
                status, header, end = self._probe(buf, start, n)
            if status == _INCOMPLETE:
                break
            if status == _NOT_A_FRAME:
                self._skip(start, start + 1)
                pos = start + 1
                continue
            if status != _VALID:
                self._bad(base + start, reasons[status], end - start)
                self.skipped_bytes += 1
                pos = start + 1
                continue
            nested = (
                _NOT_A_FRAME
                if buf.find(PREAMBLE, start + 1, end) < 0
                else self._nested(buf, start, end, n, final)
            )
            if nested == _INCOMPLETE:
                break
            if nested == _VALID:
                self._bad(base + start, "overlap", end - start)
                self.skipped_bytes += 1
                pos = start + 1
                continue
            frames.append(Frame(buf[start + 2], bytes(buf[start + header : end - 1]), base + start))
            self._clean_since_good = True
            pos = end - 1 if nested == _SHARED else end
        if pos:
            del buf[:pos]
            self._base = base + pos
        self.frames += len(frames)
        return frames

    def finish(self) -> list[Frame]:
        """End of stream: frames waiting on look-ahead are decided, an incomplete frame left
        over is reported as truncated, and the bytes after its preamble rescanned."""
        frames = self._parse(final=True)
        while self._buf:
            rest = bytes(self._buf)
            offset = self._base
            self._buf = bytearray()
            self._bad(offset, "truncated", len(rest))
            self.skipped_bytes += 1
            self._base = offset + 1
            self._buf += rest[1:]
            frames += self._parse(final=True)
        return frames
