"""Limits of what a service accepts from the bus: named settings with safe defaults.

A payload is checked where it enters a service, before and after decoding: its size, the number
of samples in a block, the block's own clock (device time must not go backwards inside a block)
and the physical range of its values (an MTi measures at most ±16 g and ±2000 °/s; the bounds
below leave room for other sensors and stay far from the 1e308 a forged payload may carry).
A refusal raises :class:`LimitExceeded` with a short ``reason`` for counting and logging.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common import messages

MAX_SAMPLE_RATE_HZ = 400
"""The highest sample rate a device stream carries (MTi inertial outputs: 400 Hz)."""

BLOCK_SECONDS = 5.0
"""The longest span of samples one block may hold: a replay or a batching acquisition stays well
under it; one block can therefore never stand for more than a few seconds of walking."""

CATCH_UP_S = 0.01
"""The most device time a publisher joins into one live imu block when it sends a backlog (what
one serial read returned after a stall, or what a late fleet finds due): navigation's pose
interval (10 ms), so that a backlog still gets a pose for every interval."""


def _default_max_block() -> dict[str, int]:
    samples = int(MAX_SAMPLE_RATE_HZ * BLOCK_SECONDS)
    return {"imu": samples, "mag": samples, "pose": samples}


def _default_max_payload() -> dict[str, int]:
    return {"imu": 1 << 20, "mag": 512 << 10, "pose": 1 << 20, "calibration": 256 << 10,
            "status": 1 << 20, "nav_state": 64 << 10}  # fmt: skip


PHYSICAL_RANGE: dict[str, float] = {
    "acc": 2000.0,
    "gyr": 200.0,
    "delta_v": 100.0,
    "magnetic_field": 1e5,
}
"""Largest magnitude accepted per component of each block field, in its unit (m/s², rad/s, m/s,
µT or device units): far beyond any sensor, far below what breaks the filter."""


@dataclass(frozen=True)
class Limits:
    """What one service accepts; every value is a named setting of the wire contract.

    max_payload_bytes: the largest payload per message kind, checked before decoding.
    max_block: the most samples per block per kind (``BLOCK_SECONDS`` at ``MAX_SAMPLE_RATE_HZ``).
    max_devices: devices one service keeps state for; more are refused and counted.
    device_idle_s: a device not heard from for this long is forgotten (its state freed).
    rejection_log_interval_s: rejections are logged once per key and reason, then summed up
        in one line per key and reason at most this often.
    """

    max_payload_bytes: dict[str, int] = field(default_factory=_default_max_payload)
    max_block: dict[str, int] = field(default_factory=_default_max_block)
    max_devices: int = 64
    device_idle_s: float = 120.0
    rejection_log_interval_s: float = 5.0

    def payload_limit(self, kind: str | None) -> int:
        """The byte limit for ``kind`` (the largest of all when the kind is not known)."""
        if kind in self.max_payload_bytes:
            return self.max_payload_bytes[kind]
        return max(self.max_payload_bytes.values())


DEFAULT_LIMITS = Limits()


class LimitExceeded(messages.PayloadError):
    """A payload refused by a limit; ``reason`` is a short name for counting and logging."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def check_size(kind: str | None, size_bytes: int, limits: Limits = DEFAULT_LIMITS) -> None:
    """LimitExceeded when a payload is larger than its kind may be."""
    limit = limits.payload_limit(kind)
    if size_bytes > limit:
        raise LimitExceeded(
            "payload_too_large", f"{size_bytes} bytes, at most {limit} for {kind or 'any'}"
        )


def check_message(message: messages.Message, limits: Limits = DEFAULT_LIMITS) -> None:
    """LimitExceeded for a block with too many samples, device time going backwards inside it,
    counters going backwards inside it, or a value outside ``PHYSICAL_RANGE``."""
    kind = message.KIND
    if kind not in messages.BLOCK_KINDS:
        return
    n = len(message)
    most = limits.max_block.get(kind)
    if most is not None and n > most:
        raise LimitExceeded("block_too_large", f"{n} samples, at most {most} per {kind} block")
    if n > 1:
        if np.any(np.diff(message.t_device) < 0):
            raise LimitExceeded("time_backwards", "device time goes backwards inside the block")
        counter = getattr(message, "counter", None)
        if counter is not None and np.any(np.diff(counter) <= 0):
            raise LimitExceeded("counter_backwards", "packet counters do not increase")
    for name, bound in PHYSICAL_RANGE.items():
        values = getattr(message, name, None)
        if values is None or not values.size:
            continue
        if n == 1:
            largest = max(map(abs, values.ravel().tolist()))
        else:
            largest = float(np.max(np.abs(values)))
        if largest > bound:
            raise _out_of_range(name, bound, largest)


def _out_of_range(name: str, bound: float, largest: float) -> LimitExceeded:
    return LimitExceeded("out_of_range", f"{name} beyond ±{bound:g} (largest {largest:.3g})")
