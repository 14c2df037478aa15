"""Recovering device samples that a link dropped: the publisher's bounded ring of recent blocks,
indexed by unwrapped packet counter, and a subscriber's ledger of the counter ranges it misses.

Wire: a counted stream ``K`` (``imu``, ``mag/raw``, ``mag/corrected``) has a queryable
``K/backfill``; a query ``K/backfill?from=A;to=B`` (inclusive counters) is answered with every
stored payload whose counters meet [A, B], each as it was published. A payload holds whole blocks,
so a reply may carry counters outside the range; the asker keeps what it misses.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

BACKFILL_SUFFIX = "backfill"
RECOVERABLE_STREAMS = ("imu", "mag/raw", "mag/corrected")
# 5 min of a 100 Hz stream: about 5 MB of one-sample payloads.
DEFAULT_RING_SAMPLES = 30_000


def backfill_key(stream_key: str) -> str:
    """The backfill queryable of a stream key: ``{key}/backfill``."""
    return f"{stream_key}/{BACKFILL_SUFFIX}"


def stream_of_backfill(key: str) -> str | None:
    """The stream key a backfill key serves, or None if ``key`` is not one."""
    suffix = "/" + BACKFILL_SUFFIX
    return key[: -len(suffix)] if key.endswith(suffix) else None


def is_recoverable(key: str) -> bool:
    """True for the keys of streams whose samples carry a packet counter."""
    return any(key.endswith("/" + stream) for stream in RECOVERABLE_STREAMS)


def range_parameters(first: int, last: int) -> str:
    """Selector parameters asking for counters ``first`` to ``last`` inclusive."""
    return f"from={int(first)};to={int(last)}"


def selector(stream_key: str, first: int, last: int) -> str:
    """The query of ``stream_key``'s backfill for counters ``first`` to ``last`` inclusive."""
    return f"{backfill_key(stream_key)}?{range_parameters(first, last)}"


def parse_range(parameters: Mapping[str, str]) -> tuple[int, int]:
    """``(from, to)`` of a backfill query; ValueError naming what is missing or wrong."""
    try:
        first, last = int(parameters["from"]), int(parameters["to"])
    except KeyError as exc:
        raise ValueError(f"backfill query needs from= and to= counters, missing {exc}") from None
    except ValueError:
        raise ValueError(
            f"backfill counters must be integers, got from={parameters.get('from')!r} "
            f"to={parameters.get('to')!r}"
        ) from None
    if last < first:
        raise ValueError(f"backfill range is empty: from={first} > to={last}")
    return first, last


@dataclass(frozen=True)
class StoredBlock:
    """One published payload and the span of its counters."""

    first: int
    last: int
    samples: int
    payload: bytes


class CounterRing:
    """The most recent blocks of one stream, at most ``capacity_samples`` samples in all.

    Thread-safe: the publishing thread adds, a queryable's thread reads. A counter lower than the
    newest stored one (a device restart) empties the ring, since old and new counters would clash.
    """

    def __init__(self, capacity_samples: int = DEFAULT_RING_SAMPLES) -> None:
        if capacity_samples < 1:
            raise ValueError(f"ring capacity must be at least 1 sample, got {capacity_samples}")
        self.capacity_samples = capacity_samples
        self._blocks: deque[StoredBlock] = deque()
        self._samples = 0
        self._lock = threading.Lock()
        self.evicted_samples = 0

    def add(self, counters: Iterable[int], payload: bytes) -> None:
        """Keep ``payload``, whose samples have the unwrapped ``counters``."""
        values = np.asarray(list(counters) if not isinstance(counters, np.ndarray) else counters)
        if values.size == 0:
            return
        self.add_span(int(values.min()), int(values.max()), int(values.size), payload)

    def add_span(self, first: int, last: int, samples: int, payload: bytes) -> None:
        """Keep ``payload``, whose ``samples`` samples have unwrapped counters ``first`` to
        ``last``."""
        block = StoredBlock(first, last, samples, payload)
        with self._lock:
            if self._blocks and block.first <= self._blocks[-1].last:
                self._blocks.clear()
                self._samples = 0
            self._blocks.append(block)
            self._samples += block.samples
            while self._samples > self.capacity_samples and len(self._blocks) > 1:
                old = self._blocks.popleft()
                self._samples -= old.samples
                self.evicted_samples += old.samples

    def between(self, first: int, last: int) -> list[bytes]:
        """Payloads whose counters meet ``[first, last]``, oldest first."""
        with self._lock:
            return [b.payload for b in self._blocks if b.last >= first and b.first <= last]

    def span(self) -> tuple[int, int] | None:
        """The lowest and highest counter held, or None when empty."""
        with self._lock:
            if not self._blocks:
                return None
            return self._blocks[0].first, self._blocks[-1].last

    def __len__(self) -> int:
        with self._lock:
            return self._samples


class CounterStride:
    """The counter step between consecutive samples of one stream: 1 for a stream at the packet
    rate, k for one that is output every k-th packet (an MTi magnetometer at 100 Hz beside
    inertial data at 400 Hz: 4). Learnt as the greatest common divisor of the forward steps,
    trusted from the second step on (one step alone cannot tell a stride from a loss: until then
    1). ``first_step`` is kept so that the verdict on it can be corrected; ``steps`` counts the
    steps noted."""

    __slots__ = ("_divisor", "first_step", "steps", "value")

    def __init__(self) -> None:
        self.value = 1
        self.first_step: int | None = None
        self._divisor = 0
        self.steps = 0

    def note(self, step: int) -> int:
        """A forward step (the counter grew by ``step`` > 0); the stride to judge it by."""
        self._divisor = math.gcd(self._divisor, step)
        self.steps += 1
        if self.steps == 1:
            self.first_step = step
        else:
            self.value = self._divisor
        return self.value

    def reset(self) -> None:
        """Learn again (the device restarted, perhaps with another output configuration)."""
        self.__init__()

    def continues(self, last: int | None, counters: np.ndarray) -> bool:
        """Whether ``counters`` go on from ``last`` by the stride learnt (from two steps or
        more) at every step: nothing lost, nothing new to learn, so only the last counter is to
        be kept."""
        if last is None or self.steps < 2 or counters.size == 0:
            return False
        step = self.value
        return int(counters[0]) - last == step and bool((np.diff(counters) == step).all())


class GapLedger:
    """The counter ranges one stream misses, fed with each block's counters as it arrives.

    ``observe`` opens a range for every step of more than the stream's stride (CounterStride);
    a range holds the counters first, first + stride, ..., last. ``fill`` closes what recovered
    counters cover. A counter below the last seen one (a device restart) starts a new run and
    forgets the old run's open ranges. Each range remembers how often it was asked for.
    """

    def __init__(self) -> None:
        self.last: int | None = None
        self.stride = CounterStride()
        self._ranges: list[list[int]] = []  # [first, last, attempts]
        self.opened = 0
        self.filled = 0
        self.forgotten = 0

    def observe(self, counters: Iterable[int]) -> list[tuple[int, int]]:
        """Counters in the order received; the ranges this block opened."""
        if isinstance(counters, np.ndarray) and self.stride.continues(self.last, counters):
            self.last = int(counters[-1])
            return []
        opened: list[tuple[int, int]] = []
        last = self.last
        for value in counters:
            value = int(value)
            if last is not None and value < last:
                self.forgotten += self.missing
                self._ranges = []
                self.stride.reset()
            elif last is not None and value > last:
                before = self.stride.value
                stride = self.stride.note(value - last)
                if stride != before:
                    self._restride(before, stride)
                if value > last + stride:
                    self._ranges.append([last + stride, value - stride, 0])
                    opened.append((last + stride, value - stride))
                    self.opened += (value - last) // stride - 1
            last = value
        self.last = last
        return opened

    def _restride(self, before: int, after: int) -> None:
        """Open ranges laid out again for a new stride: each lies between two samples."""
        kept = []
        for first, last, attempts in self._ranges:
            low, high = first - before + after, last + before - after
            self.opened -= (last - first) // before + 1
            if low <= high:
                kept.append([low, high, attempts])
                self.opened += (high - low) // after + 1
        self._ranges = kept

    def fill(self, counters: Iterable[int]) -> int:
        """Recovered counters; how many of them were missing (each counted once)."""
        got = np.unique(np.asarray(list(counters), dtype=np.int64))
        if got.size == 0 or not self._ranges:
            return 0
        stride = self.stride.value
        filled = 0
        kept: list[list[int]] = []
        for first, last, attempts in self._ranges:
            inside = got[(got >= first) & (got <= last) & ((got - first) % stride == 0)]
            if inside.size == 0:
                kept.append([first, last, attempts])
                continue
            filled += int(inside.size)
            start = first
            for value in inside.tolist():
                if value > start:
                    kept.append([start, value - stride, attempts])
                start = value + stride
            if start <= last:
                kept.append([start, last, attempts])
        self._ranges = kept
        self.filled += filled
        return filled

    def due(self, max_attempts: int) -> list[tuple[int, int]]:
        """The open ranges asked for fewer than ``max_attempts`` times, each now counted asked."""
        out = []
        for entry in self._ranges:
            if entry[2] < max_attempts:
                entry[2] += 1
                out.append((entry[0], entry[1]))
        return out

    def ranges(self) -> list[tuple[int, int]]:
        """The open ranges, inclusive."""
        return [(a, b) for a, b, _ in self._ranges]

    @property
    def missing(self) -> int:
        """Counters still missing."""
        return sum((b - a) // self.stride.value + 1 for a, b, _ in self._ranges)
