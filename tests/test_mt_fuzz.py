"""Fuzzing the streaming parser: 100 000 mutated streams (flipped, dropped and inserted bytes,
random chunk splits). No exception escapes, and every frame the damage did not touch comes out,
at its offset, with its payload."""

from __future__ import annotations

import random

from common.mt.frame import FrameParser, encode_frame
from common.mt.mtdata2 import FP1632, MTData2Decoder, encode_mtdata2, xdi

STREAMS = 100_000


def base_frames(rng: random.Random) -> list[bytes]:
    frames = []
    for k in range(rng.randint(4, 9)):
        kind = rng.random()
        if kind < 0.7:
            items = [
                (xdi("PacketCounter"), k),
                (xdi("SampleTimeFine"), rng.randrange(2**32)),
                (xdi("Acceleration"), [rng.uniform(-20, 20) for _ in range(3)]),
                (xdi("RateOfTurn"), [rng.uniform(-5, 5) for _ in range(3)]),
                (xdi("MagneticField", FP1632), [rng.uniform(-2, 2) for _ in range(3)]),
                (xdi("StatusWord"), rng.randrange(2**32)),
            ]
            frames.append(encode_frame(0x36, encode_mtdata2(items[: rng.randint(1, 6)])))
        elif kind < 0.95:
            payload = bytes(rng.randrange(256) for _ in range(rng.randint(0, 12)))
            frames.append(encode_frame(rng.choice([0x31, 0x11, 0x01, 0x13, 0x42]), payload))
        else:
            frames.append(encode_frame(0x91, bytes(rng.randrange(256) for _ in range(300))))
    return frames


def mutate(rng: random.Random, frames: list[bytes]) -> tuple[bytes, list[tuple[int, bytes]]]:
    """The damaged stream and the (offset in it, frame) of every frame left untouched."""
    stream = b"".join(frames)
    bounds = []
    pos = 0
    for frame in frames:
        bounds.append((pos, pos + len(frame)))
        pos += len(frame)
    edits = []
    for _ in range(rng.randint(1, 4)):
        op = rng.random()
        if op < 0.4:
            edits.append(("flip", rng.randrange(len(stream))))
        elif op < 0.7:
            edits.append(("drop", rng.randrange(len(stream))))
        else:
            junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
            if rng.random() < 0.3:
                junk = b"\xfa\xff" + junk
            edits.append(("insert", rng.randrange(len(stream) + 1), junk))
    touched = set()
    for edit in edits:
        where = edit[1]
        for index, (a, b) in enumerate(bounds):
            if (edit[0] != "insert" and a <= where < b) or (edit[0] == "insert" and a < where < b):
                touched.add(index)
    out = bytearray()
    shift = [0] * (len(stream) + 1)
    flips = {e[1]: rng.randrange(1, 256) for e in edits if e[0] == "flip"}
    drops = {e[1] for e in edits if e[0] == "drop"}
    inserts: dict[int, bytes] = {}
    for e in edits:
        if e[0] == "insert":
            inserts[e[1]] = inserts.get(e[1], b"") + e[2]
    for i in range(len(stream) + 1):
        if i in inserts:
            out += inserts[i]
        shift[i] = len(out)
        if i == len(stream):
            break
        if i in drops:
            continue
        out.append(stream[i] ^ flips.get(i, 0))
    intact = [
        (shift[a], frames[index]) for index, (a, _) in enumerate(bounds) if index not in touched
    ]
    return bytes(out), intact


def test_fuzzed_streams_recover_every_untouched_frame():
    rng = random.Random(20261214)
    bases = [base_frames(rng) for _ in range(500)]
    decoder = MTData2Decoder()
    missed = 0
    damaged_streams = 0
    for _ in range(STREAMS):
        frames = rng.choice(bases)
        stream, intact = mutate(rng, frames)
        parser = FrameParser()
        got = []
        pos = 0
        while pos < len(stream):
            step = rng.choice((1, 2, 3, 7, 16, 64, 1000))
            got += parser.feed(stream[pos : pos + step])
            pos += step
        got += parser.finish()
        for frame in got:
            if frame.mid == 0x36:
                decoder.decode(frame.payload)
        found = {(f.offset, f.mid, f.payload) for f in got}
        for offset, frame in intact:
            if (offset, frame[2], frame[4:-1] if frame[3] != 0xFF else frame[6:-1]) not in found:
                missed += 1
        if len(intact) < len(frames):
            damaged_streams += 1
    assert damaged_streams > STREAMS // 2
    assert missed == 0
