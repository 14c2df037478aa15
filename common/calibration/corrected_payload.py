"""One corrected magnetometer sample as a ``mag/corrected`` payload of the wire contract, packed
directly: byte for byte what ``messages.encode`` gives for that sample's MagBlock, without
building the block, its lists and a msgpack map (a corrected sample goes out for every device
at the magnetometer's rate)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import msgpack
import numpy as np

from common import messages
from common.packed_sample import FLOAT64, ONE, ONE_FLOAT, ONE_XYZ, XYZ, head, name


class CorrectedEncoder:
    """The payload of one corrected sample of ``device``, in ``unit``, by fit ``version``."""

    def __init__(self, device: str, unit: str, version: int) -> None:
        self.device, self.unit, self.version = device, unit, version
        pack = msgpack.packb
        self._t_device = head(10, "mag", device) + name("t_device", ONE_FLOAT)
        self._counter = name("counter", ONE)
        self._t_host = name("t_host", ONE_FLOAT)
        self._field = name("magnetic_field", ONE_XYZ)
        self._tail = name("unit", pack(unit)) + name("calibration_version", pack(version))

    def encode(
        self, t_device: float, counter: int, t_host: float, field: np.ndarray | Sequence[float]
    ) -> bytes:
        """The payload of the sample at device time ``t_device`` (s), packet ``counter``, host
        time ``t_host`` (s, Unix) with corrected ``field`` (3,) (an array or three floats); what
        ``messages.encode`` refuses (a non-finite value) raises as it does there."""
        x, y, z = field.tolist() if isinstance(field, np.ndarray) else field
        if not math.isfinite(t_device + t_host + x + y + z):
            return messages.encode(
                messages.MagBlock(
                    device=self.device,
                    t_device=np.array([t_device]),
                    counter=np.array([counter]),
                    t_host=np.array([t_host]),
                    magnetic_field=np.asarray(field, dtype=float).reshape(1, 3),
                    unit=self.unit,
                    calibration_version=self.version,
                )  # fmt: skip
            )
        return b"".join(
            (
                self._t_device,
                FLOAT64.pack(t_device),
                self._counter,
                msgpack.packb(counter),
                self._t_host,
                FLOAT64.pack(t_host),
                self._field,
                XYZ.pack(0xCB, x, 0xCB, y, 0xCB, z),
                self._tail,
            )
        )
