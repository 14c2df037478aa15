"""Filter output rows (``kernel.OUT``) as pose messages of the wire contract.

``pose_block`` makes the PoseBlock of any number of rows. ``PoseEncoder`` packs the payload of
one row directly, byte for byte what ``messages.encode`` gives for that row's PoseBlock, with
one ``struct`` call instead of building the block, its lists and a msgpack map: a live pose
goes out for every device at up to 100 Hz.
"""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np

from common import messages
from common.ins import kernel as K

POSE_COLUMNS: tuple[tuple[str, int | None, int], ...] = (
    ("t_device", K.OUT.t, 0),
    ("t_host", None, 0),
    ("position", K.OUT.position, 3),
    ("velocity", K.OUT.velocity, 3),
    ("quaternion", K.OUT.quaternion, 4),
    ("heading", K.OUT.yaw, 0),
    ("position_std", K.OUT.position_std, 3),
    ("velocity_std", K.OUT.velocity_std, 3),
    ("attitude_std", K.OUT.attitude_std, 3),
    ("heading_std", K.OUT.attitude_std + 2, 0),
    ("stance", K.OUT.stance, 0),
    ("heading_update", K.OUT.heading_update, 0),
)
"""Each per-sample pose field: its first column in a filter output row (None: the host time,
not in the row) and its width (0: one value). Booleans are rows' values over 0.5."""
_BOOLEAN_FIELDS = ("stance", "heading_update")


def pose_block(device: str, rows: np.ndarray, t_host: float, mag_aided: bool) -> messages.PoseBlock:
    """The pose message of filter output rows (n, N_OUT), all stamped ``t_host`` (s, Unix)."""
    n = len(rows)
    values: dict[str, object] = {}
    for name, column, width in POSE_COLUMNS:
        if column is None:
            values[name] = np.full(n, t_host)
        elif name in _BOOLEAN_FIELDS:
            values[name] = rows[:, column] > 0.5
        else:
            values[name] = rows[:, column : column + width] if width else rows[:, column]
    return messages.PoseBlock(device=device, mag_aided=mag_aided, **values)


class PoseEncoder:
    """The payload of one pose of ``device`` from one filter output row."""

    def __init__(self, device: str) -> None:
        self.device = device
        pieces: list[bytes] = []
        formats: list[str] = []
        columns: list[int] = []
        head = b"\xde" + struct.pack(">H", 3 + len(messages.FIELDS["pose"]))
        head += b"".join(msgpack.packb(x) for x in ("v", messages.SCHEMA_VERSION, "type", "pose"))
        head += msgpack.packb("n") + msgpack.packb(1)
        pending = head + msgpack.packb("device") + msgpack.packb(device)
        for name, column, width in POSE_COLUMNS:
            pending += msgpack.packb(name) + b"\x91"
            if width:
                pending += bytes([0x90 | width])
            if name in _BOOLEAN_FIELDS:
                pieces.append(pending)
                formats.append(f"{len(pending)}sB")
                pending = b""
                continue
            for k in range(max(width, 1)):
                pieces.append(pending + b"\xcb")
                formats.append(f"{len(pending) + 1}sd")
                pending = b""
                if column is not None:
                    columns.append(column + k)
        pieces.append(pending + msgpack.packb("mag_aided"))
        formats.append(f"{len(pieces[-1])}sB")
        self._struct = struct.Struct(">" + "".join(formats))
        self._args: list[object] = [None] * (2 * len(pieces))
        self._args[0::2] = pieces
        self._columns = np.array(columns, dtype=np.int64)
        self._stance, self._heading_update = K.OUT.stance, K.OUT.heading_update

    def encode(self, row: np.ndarray, t_host: float, mag_aided: bool) -> bytes:
        """The payload of filter output ``row`` (N_OUT,) stamped ``t_host`` (s, Unix); what
        ``messages.encode`` refuses (a non-finite value) raises as it does there."""
        floats = row[self._columns].tolist()
        if not math.isfinite(sum(floats) + t_host):
            return messages.encode(pose_block(self.device, row[None, :], t_host, mag_aided))
        args = self._args
        args[1] = floats[0]
        args[3] = t_host
        args[5:-6:2] = floats[1:]
        args[-5] = 0xC3 if row[self._stance] > 0.5 else 0xC2
        args[-3] = 0xC3 if row[self._heading_update] > 0.5 else 0xC2
        args[-1] = 0xC3 if mag_aided else 0xC2
        return self._struct.pack(*args)
