"""Sample assembly from decoded MTData2 items: unwrapped device time and counter, lost samples.

PacketCounter is 16 bits and SampleTimeFine 32 bits of 10 kHz ticks (MT Low Level Communication
Protocol, "Timestamp"); both wrap around. The assembler unwraps them, uses SampleTimeFine to tell
how many times the counter wrapped during a long gap, counts the samples a gap lost, drops
duplicates, and re-anchors after a device reset (device time going back by more than a second)
so that the unwrapped counter keeps increasing. Packets stamped a little earlier than their
predecessor (GNSS packets) keep their own, earlier, device time.
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass
from typing import Any

SAMPLE_TIME_FINE_HZ = 10_000.0
COUNTER_MODULUS = 1 << 16
FINE_MODULUS = 1 << 32
RESET_BACKWARDS_TICKS = 10_000
"""SampleTimeFine going back by more than this (1 s) is a device restart; less is a packet
stamped earlier than the one before (GNSS data carry the time of their measurement)."""


@dataclass(slots=True)
class Sample:
    """One assembled sample: unwrapped ``counter`` and ``sample_time_fine`` (ticks), device time
    ``t_device`` (s), host receive time ``t_host`` (s); sensor values as tuples or None."""

    counter: int
    sample_time_fine: int
    t_device: float
    t_host: float
    acc: tuple[float, float, float] | None = None
    gyr: tuple[float, float, float] | None = None
    mag: tuple[float, float, float] | None = None
    delta_v: tuple[float, float, float] | None = None
    delta_q: tuple[float, float, float, float] | None = None
    status: int | None = None


class Unwrapper:
    """Unwraps a counter of ``modulus`` counts: every step is taken as the forward difference."""

    __slots__ = ("modulus", "last_raw")

    def __init__(self, modulus: int) -> None:
        self.modulus = modulus
        self.last_raw: int | None = None

    def step(self, raw: int) -> int:
        """Forward difference from the previous raw value modulo the modulus (0 for the first)."""
        if self.last_raw is None:
            self.last_raw = raw
            return 0
        delta = (raw - self.last_raw) % self.modulus
        self.last_raw = raw
        return delta


class SampleAssembler:
    """Turns decoded MTData2 item dicts into :class:`Sample` records with counters.

    ``lost_samples``: counter steps skipped by gaps; ``duplicates``: repeated counters (dropped);
    ``resets``: device restarts detected; ``samples``: assembled.
    """

    def __init__(self) -> None:
        self._counter = Unwrapper(COUNTER_MODULUS)
        self._fine = Unwrapper(FINE_MODULUS)
        self._recent_periods: deque[int] = deque(maxlen=16)
        self.counter = -1
        self.fine = 0
        self.samples = 0
        self.lost_samples = 0
        self.duplicates = 0
        self.resets = 0
        self.without_counter = 0

    def _period(self) -> float | None:
        """Median SampleTimeFine ticks between consecutive packets, lately."""
        if not self._recent_periods:
            return None
        return float(statistics.median(self._recent_periods))

    def add(self, items: dict[str, Any], t_host: float) -> Sample | None:
        """The sample of one MTData2 packet, or None when it is a duplicate."""
        raw_counter = items.get("PacketCounter")
        raw_fine = items.get("SampleTimeFine")
        fine_step = None if raw_fine is None else self._fine.step(raw_fine)
        if raw_counter is None:
            self.without_counter += 1
            counter_step = 1 if self.counter >= 0 else 0
        else:
            counter_step = self._counter.step(raw_counter)
        first = self.counter < 0
        if first:
            self.counter = raw_counter if raw_counter is not None else 0
            self.fine = raw_fine if raw_fine is not None else 0
        else:
            if fine_step is not None and fine_step > FINE_MODULUS // 2:
                fine_step -= FINE_MODULUS
                if fine_step < -RESET_BACKWARDS_TICKS:
                    self.resets += 1
                    fine_step = None
                    counter_step = 1
            if counter_step == 0:
                self.duplicates += 1
                return None
            period = self._period()
            if fine_step is not None:
                if counter_step == 1 and fine_step > 0:
                    self._recent_periods.append(fine_step)
                elif period:
                    wraps = round((fine_step / period - counter_step) / COUNTER_MODULUS)
                    if wraps > 0:
                        counter_step += wraps * COUNTER_MODULUS
                self.fine += fine_step
            else:
                self.fine += max(1, round(counter_step * (period or 0)))
            self.lost_samples += counter_step - 1
            self.counter += counter_step
        self.samples += 1
        return Sample(
            counter=self.counter,
            sample_time_fine=self.fine,
            t_device=self.fine / SAMPLE_TIME_FINE_HZ,
            t_host=t_host,
            acc=items.get("Acceleration"),
            gyr=items.get("RateOfTurn"),
            mag=items.get("MagneticField"),
            delta_v=items.get("DeltaV"),
            delta_q=items.get("DeltaQ"),
            status=items.get("StatusWord"),
        )
