"""Replay: a recording's bus messages put back on the bus, with their original relative timing.

Messages are sent in file order (the order the recorder received them), each at
``start + (publish_time - first_publish_time) / rate``; ``rate`` None sends as fast as the bus takes
them. Only bus payloads are replayed (channels with message encoding ``msgpack`` or ``raw``, byte
for byte); derived channels (the Foxglove poses) are not. Publishers use congestion control BLOCK
so that nothing is dropped on the way out. As acquisition does, a replayed counted stream
(common.backfill) keeps its recent payloads behind its backfill queryable while the replay runs,
and an imu stream declares its device's presence.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common import backfill, bus, messages
from common.io import mcap_reader
from services.recorder import schemas

log = logging.getLogger("magstep.replay")

BUS_ENCODINGS = (schemas.MESSAGE_ENCODING, schemas.RAW_MESSAGE_ENCODING)
MATCH_TIMEOUT_S = 3.0


def parse_rate(text: str) -> float | None:
    """``max`` -> None (no waiting); a positive number -> that speed-up factor."""
    if text.strip().lower() == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        raise ValueError(f"rate must be a positive number or 'max', got {text!r}") from None
    if not rate > 0 or rate == float("inf"):
        raise ValueError(f"rate must be a positive number or 'max', got {text!r}")
    return rate


def due_offset_s(publish_ns: int, first_publish_ns: int, rate: float) -> float:
    """Seconds after the replay's start at which a message is due: its original offset / rate."""
    return max(0.0, (publish_ns - first_publish_ns) / 1e9 / rate)


def retarget(topic: str, namespace: str | None) -> str:
    """The topic with its first chunk (the namespace it was recorded under) replaced."""
    if namespace is None:
        return topic
    _, sep, rest = topic.partition("/")
    return f"{namespace}/{rest}" if sep else namespace


@dataclass
class ReplayResult:
    """Messages sent, per key, and whether the recording was read to its end."""

    sent: int
    per_key: dict[str, int]
    complete: bool
    reason: str


def bus_messages(
    path: Path, key_filter: Callable[[str], bool] | None = None
) -> tuple[mcap_reader.RecordingReader, Iterable[mcap_reader.RecordedMessage]]:
    """A reader and its bus messages (optionally only topics that ``key_filter`` accepts)."""
    reader = mcap_reader.RecordingReader(path)

    def selected() -> Iterable[mcap_reader.RecordedMessage]:
        for message in reader.messages():
            if message.message_encoding not in BUS_ENCODINGS:
                continue
            if key_filter is not None and not key_filter(message.topic):
                continue
            yield message

    return reader, selected()


def key_matcher(expr: str | None) -> Callable[[str], bool] | None:
    """A test for topics under a zenoh key expression (None: every topic)."""
    if expr is None:
        return None
    selector = zenoh.KeyExpr(expr)
    return lambda topic: selector.intersects(zenoh.KeyExpr(topic))


def _wait_matching(
    publisher: zenoh.Publisher, timeout_s: float, stopping: Callable[[], bool]
) -> float:
    begin = time.monotonic()
    while not publisher.matching_status.matching and not stopping():
        waited = time.monotonic() - begin
        if waited >= timeout_s:
            return waited
        time.sleep(0.01)
    return time.monotonic() - begin


def replay(
    session: zenoh.Session,
    path: Path,
    *,
    rate: float | None = 1.0,
    key_expr: str | None = None,
    namespace: str | None = None,
    stopping: Callable[[], bool] = lambda: False,
    match_timeout_s: float = MATCH_TIMEOUT_S,
) -> ReplayResult:
    """Put the bus messages of ``path`` on ``session``; returns what was sent.

    Before the first message on a key, wait up to ``match_timeout_s`` for a subscriber to be known
    (a fresh session learns of remote subscribers shortly after it opens); the timing is shifted by
    that wait. An imu key's presence token (bus.declare_presence) is declared before that wait,
    so that a consumer which subscribes device by device (navigation) is among those waited for.
    """
    reader, selected = bus_messages(path, key_matcher(key_expr))
    publishers: dict[str, zenoh.Publisher] = {}
    presence: list[zenoh.LivelinessToken] = []
    rings: dict[str, backfill.CounterRing] = {}
    queryables: list[zenoh.Queryable] = []
    per_key: dict[str, int] = {}
    first_publish: int | None = None
    start = time.monotonic()
    sent = 0
    for message in selected:
        if stopping():
            break
        if rate is not None:
            if first_publish is None:
                first_publish = message.publish_time_ns
            due = start + due_offset_s(message.publish_time_ns, first_publish, rate)
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        key = retarget(message.topic, namespace)
        publisher = publishers.get(key)
        if publisher is None:
            publisher = publishers[key] = session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
            token = bus.declare_presence(session, key)
            if token is not None:
                presence.append(token)
            if backfill.is_recoverable(key):
                ring = rings[key] = backfill.CounterRing()
                queryables.append(
                    session.declare_queryable(
                        backfill.backfill_key(key), lambda query, r=ring: _answer_backfill(query, r)
                    )
                )
            waited = _wait_matching(publisher, match_timeout_s, stopping)
            start += waited
            if waited >= match_timeout_s:
                log.warning("no_subscriber key=%s after_s=%.1f; sending anyway", key, waited)
        publisher.put(message.data)
        ring = rings.get(key)
        if ring is not None:
            _keep(ring, message.data)
        per_key[key] = per_key.get(key, 0) + 1
        sent += 1
    for entity in [*presence, *queryables, *publishers.values()]:
        entity.undeclare()
    result = reader.result
    if not result.complete and not stopping():
        log.warning(
            "recording_truncated path=%s stopped_at=%d reason=%s (try `magstep record recover`)",
            path,
            result.stopped_at,
            result.reason,
        )
    log.info("replayed path=%s messages=%d keys=%d", path, sent, len(per_key))
    return ReplayResult(sent, per_key, result.complete, result.reason)


def _keep(ring: backfill.CounterRing, payload: bytes) -> None:
    """Keep a replayed payload by its counters (one that does not decode is only replayed)."""
    try:
        counters = getattr(messages.decode(payload), "counter", None)
    except (messages.PayloadError, ValueError):
        return
    if counters is not None:
        ring.add(counters, payload)


def _answer_backfill(query: zenoh.Query, ring: backfill.CounterRing) -> None:
    with query:
        bus.reply_backfill(query, ring.between)
