"""What a recording says about its payloads: schemas, payload classification, counter gaps.

Pure functions, no I/O. A payload on the bus is classified by a light look at its msgpack map
(schema version, ``type``, block count and host times); field contents are not validated here, the
recorder stores what it receives. Anything that is not a map of a known type and version is
classified ``raw`` and recorded byte for byte.

Schemas are JSON schemas (MCAP schema encoding ``jsonschema``) derived from the field tables of
``common.messages``. The Foxglove channels beside them are made by ``common.foxglove``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cache
from typing import Any, NamedTuple

import msgpack
import numpy as np

from common import messages
from common.backfill import CounterStride
from common.limits import MAX_SAMPLE_RATE_HZ

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "msgpack"
RAW_KIND = "raw"
RAW_MESSAGE_ENCODING = "raw"
RAW_SCHEMA_NAME = "magstep.raw"
FOXGLOVE_TOPIC_SUFFIX = "/foxglove"
COUNTER_KINDS = ("imu", "mag")

RAW_SCHEMA: dict[str, Any] = {
    "title": RAW_SCHEMA_NAME,
    "description": "payload bytes exactly as received on the bus; not a valid magstep message "
    "(not msgpack, not a map, unknown schema version or type, or no usable block count)",
    "type": "string",
    "contentEncoding": "binary",
}


@dataclass(frozen=True)
class SchemaSpec:
    """One MCAP schema record: name, schema encoding, schema bytes, and its channels' encoding."""

    name: str
    encoding: str
    data: bytes
    message_encoding: str


def _json_bytes(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()


@cache
def schema_for(kind: str) -> SchemaSpec:
    """The schema of a message kind of ``common.messages.FIELDS``, or of ``raw``."""
    if kind == RAW_KIND:
        return SchemaSpec(
            RAW_SCHEMA_NAME, SCHEMA_ENCODING, _json_bytes(RAW_SCHEMA), RAW_MESSAGE_ENCODING
        )
    if kind not in messages.FIELDS:
        raise KeyError(f"unknown message kind {kind!r}")
    return SchemaSpec(
        f"magstep.{kind}",
        SCHEMA_ENCODING,
        _json_bytes(messages.json_schema(kind)),
        MESSAGE_ENCODING,
    )


class Classified(NamedTuple):
    """A payload's kind (``raw`` when unusable), its decoded map (None when raw), and log time.

    log_time_ns: the first sample's host time ``t_host[0]`` in ns since the Unix epoch for blocks,
    None when the payload carries no usable host time (the recorder then uses its receive time).
    """

    kind: str
    body: dict[str, Any] | None
    log_time_ns: int | None


_RAW = Classified(RAW_KIND, None, None)


def classify(payload: bytes) -> Classified:
    """Kind, map and host time of a payload, without judging its field contents."""
    try:
        body = msgpack.unpackb(payload, raw=False)
    except Exception:  # msgpack raises several unrelated types on corrupt input
        return _RAW
    if not isinstance(body, dict) or body.get("v") != messages.SCHEMA_VERSION:
        return _RAW
    kind = body.get("type")
    if type(kind) is not str or kind not in messages.FIELDS:
        return _RAW
    if kind not in messages.BLOCK_KINDS:
        return Classified(kind, body, None)
    n = body.get("n")
    if type(n) is not int or n < 1:
        return _RAW
    return Classified(kind, body, _first_host_time_ns(body.get("t_host")))


def _first_host_time_ns(t_host: Any) -> int | None:
    if not isinstance(t_host, list) or not t_host:
        return None
    return host_time_ns(t_host[0])


def host_time_ns(t_s: Any) -> int | None:
    """A host time in s since the Unix epoch as a log time in ns; None unless it is a finite,
    non-negative number."""
    if type(t_s) not in (float, int) or not math.isfinite(t_s) or t_s < 0:
        return None
    return int(round(t_s * 1e9))


class CounterGaps:
    """Samples missing from one key's stream, from its unwrapped packet ``counter`` column.

    A step of k strides between consecutive counters counts k - 1 lost samples (the stride:
    ``common.backfill.CounterStride``, 4 for a magnetometer at a quarter of the packet rate); a
    counter that does not increase (a device restart, a replay started again), or one that
    jumps ahead by more than MAX_COUNTER_JUMP (more than a minute of samples at the highest
    device rate: a restarted or forged stream, not a loss), starts a new run without counting,
    counted in ``jumps``.
    """

    MAX_COUNTER_JUMP = 60 * MAX_SAMPLE_RATE_HZ

    def __init__(self) -> None:
        self.last: int | None = None
        self.lost = 0
        self.jumps = 0
        self.stride = CounterStride()
        self._first_lost = 0

    def update(self, counters: Any) -> int:
        """Feed one block's counter column (a list, or an integer array); returns the samples
        lost before and inside it (negative when a stride learnt now shows that the first step
        lost fewer)."""
        if isinstance(counters, np.ndarray):
            if self.stride.continues(self.last, counters):
                self.last = int(counters[-1])
                return 0
            counters = counters.tolist()
        if not isinstance(counters, list):
            return 0
        lost = 0
        last = self.last
        stride = self.stride
        for value in counters:
            if type(value) is not int:
                continue
            if last is not None and value < last:
                stride.reset()
                self._first_lost = 0
            elif last is not None and value > last:
                step = value - last
                before = stride.value
                after = stride.note(step)
                if after != before and self._first_lost:
                    lost -= self._first_lost - (stride.first_step // after - 1)
                    self._first_lost = 0
                if step > self.MAX_COUNTER_JUMP:
                    self.jumps += 1
                elif step > after:
                    missing = step // after - 1
                    lost += missing
                    if stride.steps == 1:
                        self._first_lost = missing
            last = value
        self.last = last
        self.lost += lost
        return lost
