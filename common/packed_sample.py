"""The msgpack pieces of a one-sample payload of the wire contract packed directly
(common.imu_payload, common.calibration.corrected_payload): what ``messages.encode`` writes for a
block of one sample, field by field, so that a packer joins constant bytes and packed floats
instead of building a block and a map."""

from __future__ import annotations

import struct

import msgpack

from common import messages

FLOAT64 = struct.Struct(">d")
"""A float64's eight bytes, after its 0xcb marker."""
XYZ = struct.Struct(">BdBdBd")
"""Three float64s, each with its marker: ``XYZ.pack(0xCB, x, 0xCB, y, 0xCB, z)``."""
ONE_FLOAT = b"\x91\xcb"
"""An array of one float64, whose eight bytes follow."""
ONE_XYZ = b"\x91\x93"
"""An array of one array of three, whose three marked float64s follow (``XYZ``)."""
ONE = b"\x91"
"""An array of one, whose msgpack value follows."""


def name(field: str, then: bytes = b"") -> bytes:
    """A map key ``field`` and the constant start of its value ``then``."""
    return msgpack.packb(field) + then


def head(entries: int, kind: str, device: str) -> bytes:
    """The start of a one-sample payload's map of ``entries`` entries: the schema version, the
    message ``kind``, one sample, and the ``device``."""
    pack = msgpack.packb
    body = b"".join(pack(x) for x in ("v", messages.SCHEMA_VERSION, "type", kind, "n", 1))
    return bytes([0x80 | entries]) + body + name("device") + pack(device)
