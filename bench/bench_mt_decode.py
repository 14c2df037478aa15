"""Frames decoded per second for a typical IMU-plus-magnetometer MTData2 frame, one core.

The frame: PacketCounter, SampleTimeFine, StatusWord, Acceleration, RateOfTurn, MagneticField
(Float32). Measured: the streaming parser plus the decoder on a byte stream read in 64 KiB
chunks, against a baseline in the same run (a per-byte state machine and one struct call per
item). Target: 100 000 frames/s (250 devices at 400 Hz). Rates are per second of this process's
CPU time, so that other load on a shared machine does not count against them.
"""

from __future__ import annotations

import random
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.mt.frame import FrameParser, encode_frame  # noqa: E402
from common.mt.mtdata2 import MTData2Decoder, encode_mtdata2, xdi  # noqa: E402

FRAMES = 100_000
TARGET = 100_000
CHUNK = 1 << 16


def typical_stream(count: int) -> bytes:
    rng = random.Random(1)
    frames = []
    for k in range(count):
        items = [
            (xdi("PacketCounter"), k & 0xFFFF),
            (xdi("SampleTimeFine"), (k * 25) & 0xFFFFFFFF),
            (xdi("StatusWord"), 3),
            (xdi("Acceleration"), (rng.gauss(0, 1), rng.gauss(0, 1), 9.81 + rng.gauss(0, 1))),
            (xdi("RateOfTurn"), (rng.gauss(0, 1), rng.gauss(0, 1), rng.gauss(0, 1))),
            (xdi("MagneticField"), (rng.gauss(0, 1), rng.gauss(0, 1), rng.gauss(0, 1))),
        ]
        frames.append(encode_frame(0x36, encode_mtdata2(items)))
    return b"".join(frames)


def streaming(stream: bytes) -> int:
    parser = FrameParser()
    decoder = MTData2Decoder()
    decode = decoder.decode
    count = 0
    for i in range(0, len(stream), CHUNK):
        for frame in parser.feed(stream[i : i + CHUNK]):
            decode(frame.payload)
            count += 1
    for frame in parser.finish():
        decode(frame.payload)
        count += 1
    return count


_BASELINE_FORMATS = {0x1020: ">H", 0x1060: ">I", 0xE020: ">I", 0x4020: ">3f", 0x8020: ">3f",
                     0xC020: ">3f"}  # fmt: skip
_BASELINE_NAMES = {
    0x1020: "PacketCounter", 0x1060: "SampleTimeFine", 0xE020: "StatusWord",
    0x4020: "Acceleration", 0x8020: "RateOfTurn", 0xC020: "MagneticField",
}  # fmt: skip


def baseline(stream: bytes) -> int:
    """Per-byte state machine, checksum accumulated per byte, one struct call per item."""
    count = 0
    state = 0
    payload = bytearray()
    length = total = 0
    for chunk_start in range(0, len(stream), CHUNK):
        for byte in stream[chunk_start : chunk_start + CHUNK]:
            if state == 0:
                if byte == 0xFA:
                    state, total = 1, 0
            elif state == 1:
                total += byte
                state = 2 if byte == 0xFF else 0
            elif state == 2:
                total += byte
                state = 3
            elif state == 3:
                total += byte
                length = byte
                payload = bytearray()
                state = 4 if length else 5
            elif state == 4:
                total += byte
                payload.append(byte)
                if len(payload) == length:
                    state = 5
            else:
                total += byte
                state = 0
                if total & 0xFF == 0:
                    out = {}
                    pos = 0
                    while pos + 3 <= len(payload):
                        identifier = (payload[pos] << 8) | payload[pos + 1]
                        size = payload[pos + 2]
                        fmt = _BASELINE_FORMATS.get(identifier & 0xFFF0)
                        if fmt:
                            value = struct.unpack_from(fmt, payload, pos + 3)
                            out[_BASELINE_NAMES[identifier & 0xFFF0]] = (
                                value[0] if len(value) == 1 else value
                            )
                        pos += 3 + size
                    count += 1
    return count


def measure(function: Callable[[bytes], int], stream: bytes, repeats: int = 3) -> float:
    """Frames per second of CPU time of this process (one core), best of ``repeats``."""
    best = float("inf")
    for _ in range(repeats):
        start = time.process_time()
        count = function(stream)
        best = min(best, time.process_time() - start)
    return count / best


def main() -> int:
    stream = typical_stream(FRAMES)
    frame_bytes = len(stream) // FRAMES
    fast = measure(streaming, stream)
    slow = measure(baseline, stream[: frame_bytes * (FRAMES // 10)], repeats=2)
    print(f"frame: {frame_bytes} bytes (IMU + magnetometer, Float32), {FRAMES} frames")
    print(f"streaming parser + decoder: {fast:,.0f} frames/s")
    print(f"baseline per-byte parser + struct per item: {slow:,.0f} frames/s")
    print(f"ratio: {fast / slow:.1f}x")
    print(f"target {TARGET:,} frames/s: {'met' if fast >= TARGET else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
