"""One inertial sample as an ``imu`` payload of the wire contract, packed directly: byte for byte
what ``messages.encode`` gives for that sample's one-sample ImuBlock, without building the block,
its arrays and a msgpack map. A sample goes out for every device at the inertial rate (400 Hz),
one per message unless acquisition is told to send blocks."""

from __future__ import annotations

import math
from collections.abc import Sequence

import msgpack
import numpy as np

from common import messages
from common.packed_sample import FLOAT64, ONE, ONE_FLOAT, ONE_XYZ, XYZ, head, name

_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


class ImuEncoder:
    """The payload of one sample of ``device``: device time, counter, host time, acceleration
    and rate of turn, and the status word when the sample has one (the optional ``status``
    field; a sample with DeltaV or DeltaQ goes through ``messages.encode``)."""

    def __init__(self, device: str) -> None:
        self.device = device
        self._heads = {
            with_status: head(entries, "imu", device) + name("t_device", ONE_FLOAT)
            for entries, with_status in ((9, False), (10, True))
        }
        self._counter = name("counter", ONE)
        self._t_host = name("t_host", ONE_FLOAT)
        self._acc = name("acc", ONE_XYZ)
        self._gyr = name("gyr", ONE_XYZ)
        self._status = name("status", ONE)

    def encode(
        self,
        t_device: float,
        counter: int,
        t_host: float,
        acc: Sequence[float],
        gyr: Sequence[float],
        status: int | None = None,
    ) -> bytes:
        """The payload of the sample at device time ``t_device`` (s), unwrapped packet
        ``counter``, host time ``t_host`` (s, Unix), acceleration ``acc`` (m/s², three floats),
        rate of turn ``gyr`` (rad/s) and StatusWord ``status`` (counter and status taken as
        integers, as the block's int64 columns take them); what the block path refuses (a
        non-finite value, an integer beyond 64 bits) raises as it does there."""
        ax, ay, az = acc
        gx, gy, gz = gyr
        counter = int(counter)
        status = None if status is None else int(status)
        if not (
            math.isfinite(t_device + t_host + ax + ay + az + gx + gy + gz)
            and _INT64_MIN <= counter <= _INT64_MAX
            and (status is None or _INT64_MIN <= status <= _INT64_MAX)
        ):
            return messages.encode(
                messages.ImuBlock(
                    device=self.device,
                    t_device=np.array([t_device], dtype=float),
                    counter=np.array([counter], dtype=np.int64),
                    t_host=np.array([t_host], dtype=float),
                    acc=np.array([acc], dtype=float),
                    gyr=np.array([gyr], dtype=float),
                    status=None if status is None else np.array([status], dtype=np.int64),
                )
            )
        parts = [
            self._heads[status is not None],
            FLOAT64.pack(t_device),
            self._counter,
            msgpack.packb(counter),
            self._t_host,
            FLOAT64.pack(t_host),
            self._acc,
            XYZ.pack(0xCB, ax, 0xCB, ay, 0xCB, az),
            self._gyr,
            XYZ.pack(0xCB, gx, 0xCB, gy, 0xCB, gz),
        ]
        if status is not None:
            parts += (self._status, msgpack.packb(status))
        return b"".join(parts)
