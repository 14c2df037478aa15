"""The recording service: every sample under a key expression into rotating MCAP files.

One subscriber (default ``{ns}/**``) queues samples in a bounded FifoChannel drained by one writer
thread; when the writer falls behind, the channel fills and the publishers (congestion control
BLOCK) wait, so memory stays bounded whatever the rate. The writer thread records what it took in
one go as a batch: the one-sample imu and mag/raw payloads of a batch (at least BULK_MIN) have
their kind, counter and host time read in one compiled pass (``common.bulk_decode``, which
accepts only what it checks completely; every other payload is classified alone), the messages
are written under one lock, each stream's counters are counted once per batch, and a sensor
sample is unpacked for its Foxglove copy only when that copy is due. A timer thread closes idle
chunks every 0.1 s so that a killed recorder loses at most the last ``chunk_seconds``.

Per sample: log time is the first sample's host time ``t_host[0]`` when the payload has one, else
the receive time; publish time is the zenoh timestamp when the sample carries one, else the receive
time. Pose, imu, mag and calibration payloads are also written as Foxglove JSON channels under
``{key}/foxglove`` (``common.foxglove``: PoseInFrame, FrameTransform, the track as a SceneUpdate,
plottable imu and mag samples with their norms). The fits in force are recorded on
``{ns}/dev/{dev}/calibration``: those the calibration service puts when it activates one, and any
version a mag/corrected block names that was not seen, asked for from the calibration service.

Samples that a link dropped are fetched again: a step in a counted stream's counter opens a range
in a GapLedger, and a filler thread asks the stream's backfill queryable (common/backfill.py) for
it every BACKFILL_PERIOD_S, at most BACKFILL_ATTEMPTS times; what comes back is written with its
own log time and no longer counts as lost (``backfilled``).

Status (``details`` of the runtime's status): current file, files written, messages and bytes per
key, samples missing from the recorded counters per key (``lost_samples``), payloads read in bulk
(``read_in_bulk``), batches taken off the subscriber (``batches``), and ``recorder_lost``:
messages received but not written (must stay zero).
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import msgpack
import numpy as np
import zenoh

from common import backfill, bulk_decode, bus, keys
from common.foxglove import FoxgloveConverter
from services.calibration.client import fit_version
from services.recorder import rotation, schemas
from services.runtime import Service

log = logging.getLogger("magstep.recorder")

STATUS_KEYS = 32
"""Keys listed in the status details (the busiest); ``keys_recorded`` gives how many there are."""

SERVICE_NAME = "recorder"
DEFAULT_QUEUE = 1024
TICK_SECONDS = 0.1
BACKFILL_PERIOD_S = 1.0
BACKFILL_ATTEMPTS = 10
BACKFILL_TIMEOUT_S = 5.0
CALIBRATION_TIMEOUT_S = 10.0
CALIBRATION_RETRY_S = 10.0
"""A fit asked for and not answered is asked again at most this often (s)."""


_FITS = ("calibration", "mag/corrected")
"""The device streams that tell which fits are in force."""

BULK_KINDS = {"imu": "imu", "mag/raw": "mag"}
"""Device streams whose one-sample payloads are read in bulk, and their message kind (not the
streams that tell of fits: their payloads are unpacked for the fit's version)."""
BULK_MIN = 8
"""Payloads of one bulk kind in a batch from which they are read in one pass."""


class _Bulk(NamedTuple):
    """The payloads of one key read in bulk in a batch: their indices in the batch (in arrival
    order), counters and host times (s)."""

    rows: list[int]
    counters: np.ndarray
    t_host_s: list[float]


Entry = tuple[str, bytes, int]
"""One received payload: key, payload bytes, publish time (ns since the epoch)."""

_UNREAD = schemas.Classified("", None, None)
"""A payload not read yet (the bulk pass marks what it read with None)."""


def _written(group: _Bulk, failed: set[int]) -> _Bulk:
    """A key's bulk payloads without those that could not be written."""
    kept = [at for at, index in enumerate(group.rows) if index not in failed]
    return _Bulk(
        [group.rows[at] for at in kept],
        group.counters[np.asarray(kept, dtype=np.intp)],
        [group.t_host_s[at] for at in kept],
    )


class _Stream:
    """What the recorder keeps per key: its (device, stream) when it is a device key, whether
    it is recoverable and tells of fits, its sequence number, counter gaps and gap ledger."""

    __slots__ = ("bulk", "device", "fits", "gaps", "ledger", "recoverable", "sequence")

    def __init__(self, device: tuple[str, str] | None, recoverable: bool, fits: bool) -> None:
        self.device = device
        self.recoverable = recoverable
        self.fits = fits
        self.bulk = BULK_KINDS.get(device[1]) if device is not None else None
        self.sequence = 0
        self.gaps: schemas.CounterGaps | None = None
        self.ledger: backfill.GapLedger | None = None


class Recorder:
    """Writes what a Service's session receives under ``key_expr`` through a RecordingWriter."""

    def __init__(
        self,
        service: Service,
        writer: rotation.RecordingWriter,
        key_expr: str,
        queue: int = DEFAULT_QUEUE,
    ) -> None:
        self.service = service
        self.writer = writer
        self.key_expr = key_expr
        self.queue = queue
        self.lost_samples: dict[str, schemas.CounterGaps] = {}
        self._streams: dict[str, _Stream] = {}
        self.received = 0
        self.written = 0
        self.raw = 0
        self.lost_total = 0
        self.recorder_lost = 0
        self.backfilled = 0
        self.read_in_bulk = 0
        self.batches = 0
        self.ledgers: dict[str, backfill.GapLedger] = {}
        self.calibrations: dict[str, set[int]] = {}
        self._calibration_asked: dict[tuple[str, int], float] = {}
        self._record_lock = threading.Lock()
        self._published: dict[str, int] = {}
        self._count_lock = threading.Lock()
        self._subscriber: bus.ChannelSubscriber | None = None
        self._pending: list[zenoh.Sample] = []
        self.foxglove = FoxgloveConverter()
        self._ticker: threading.Thread | None = None
        service.add_details(self.details)

    def start(self) -> None:
        """Load the bulk reader's compiled code (so that no sample waits for it), subscribe and
        start the chunk timer; the service must be started. (The status details are added when
        the recorder is made, so that a status answered before this has them.)"""
        assert self.service.session is not None
        self.service.add_closer(self.publish_counters)
        self.service.add_closer(self.writer.close)
        bulk_decode.load()
        self._subscriber = bus.ChannelSubscriber(
            self.service.session,
            self.key_expr,
            self._pending.append,
            capacity=self.queue,
            on_error=self._on_error,
            name="recorder-writer",
            flush=self.flush,
            max_batch=self.queue,
        )
        self.service.add_closer(self._subscriber.close)
        self._ticker = threading.Thread(target=self._tick, name="recorder-chunks", daemon=True)
        self._ticker.start()
        threading.Thread(target=self._fill_gaps, name="recorder-backfill", daemon=True).start()
        log.info("recording key_expr=%s out=%s", self.key_expr, self.writer.out_dir)

    def _tick(self) -> None:
        while not self.service.stopping.wait(TICK_SECONDS):
            try:
                self.writer.tick(TICK_SECONDS)
            except Exception:
                log.exception("chunk_close_failed")
            self.publish_counters()

    def publish_counters(self) -> None:
        """Move this recorder's counts into the service counters (kept local on the hot path)."""
        with self._count_lock:
            self._publish_counters()

    def _publish_counters(self) -> None:
        current = {
            "received": self.received,
            "written": self.written,
            "raw": self.raw,
            "lost_samples": self.lost_total,
            "recorder_lost": self.recorder_lost,
            "backfilled": self.backfilled,
        }
        for name, value in current.items():
            delta = value - self._published.get(name, 0)
            if delta:
                self.service.count(name, delta)
                self._published[name] = value

    def flush(self) -> None:
        """Record the samples the subscriber took off its channel since the last flush; a
        failure of the whole batch counts each of its samples in ``recorder_lost``."""
        samples = self._pending[:]
        self._pending.clear()
        if not samples:
            return
        self.batches += 1
        received_ns = time.time_ns()
        try:
            entries: list[Entry] = []
            for sample in samples:
                stamp = sample.timestamp
                entries.append(
                    (
                        str(sample.key_expr),
                        sample.payload.to_bytes(),
                        received_ns if stamp is None else stamp.get_time_as_ntp64().as_nanos(),
                    )
                )
            self.record_many(entries, received_ns)
        except Exception:
            self.recorder_lost += len(samples)
            log.exception("record_failed samples=%d", len(samples))

    def record(self, key: str, payload: bytes, received_ns: int, publish_ns: int) -> None:
        """Classify and write one payload received on ``key``."""
        self.record_many([(key, payload, publish_ns)], received_ns)

    def record_many(self, entries: list[Entry], received_ns: int) -> None:
        """Classify and write payloads in the order received, all received at ``received_ns``
        (the log time of those that carry no host time)."""
        with self._record_lock:
            self._record_many(entries, received_ns)

    def _stream(self, key: str) -> _Stream:
        """What the recorder keeps per key, made on its first sample, when the key is also
        declared on the session (Service.declare_key: zenoh then routes the key's samples
        without matching each against the recorder's wildcard)."""
        stream = self._streams.get(key)
        if stream is None:
            self.service.declare_key(key)
            parsed = keys.parse_device_key(self.service.namespace, key)
            stream = self._streams[key] = _Stream(
                parsed, backfill.is_recoverable(key), parsed is not None and parsed[1] in _FITS
            )
        return stream

    def _classify(
        self, entries: list[Entry], streams: list[_Stream]
    ) -> tuple[list[schemas.Classified | None], list[int | None], dict[str, _Bulk]]:
        """Each payload's classification (None when read in bulk) and log time (None: none in
        the payload), and per key the payloads read in bulk: the one-sample imu and mag/raw
        payloads of a kind with at least BULK_MIN in the batch are read in one pass, every other
        one by ``schemas.classify``."""
        rows_of: dict[str, list[int]] = {}
        for index, stream in enumerate(streams):
            if stream.bulk is not None:
                rows_of.setdefault(stream.bulk, []).append(index)
        found: list[schemas.Classified | None] = [_UNREAD] * len(entries)
        log_ns: list[int | None] = [None] * len(entries)
        bulk: dict[str, _Bulk] = {}
        for kind, rows in rows_of.items():
            if len(rows) < BULK_MIN:
                continue
            columns = bulk_decode.decode_columns([entries[i][1] for i in rows], kind)
            accepted = columns.accepted
            t_host = columns.column("t_host")[accepted]
            counters = columns.column("counter")[accepted]
            times = np.where(t_host >= 0.0, np.rint(t_host * 1e9), -1.0).astype(np.int64)
            by_key: dict[str, list[int]] = {}
            for at, (index, log) in enumerate(
                zip(np.asarray(rows)[accepted].tolist(), times.tolist(), strict=True)
            ):
                found[index] = None
                log_ns[index] = log if log >= 0 else None
                by_key.setdefault(entries[index][0], []).append(at)
            self.read_in_bulk += len(times)
            for key, at in by_key.items():
                picked = np.asarray(at)
                bulk[key] = _Bulk(
                    np.asarray(rows)[accepted][picked].tolist(),
                    counters[picked],
                    t_host[picked].tolist(),
                )
        for index, row in enumerate(found):
            if row is _UNREAD:
                row = found[index] = schemas.classify(entries[index][1])
                log_ns[index] = row.log_time_ns
        return found, log_ns, bulk

    def _record_many(self, entries: list[Entry], received_ns: int) -> None:
        self.received += len(entries)
        known = self._streams.get
        streams = [known(key) or self._stream(key) for key, _, _ in entries]
        found, log_ns, bulk = self._classify(entries, streams)
        records: list[rotation.Record] = []
        schema_for = schemas.schema_for
        for (key, payload, publish_ns), stream, row, log_time in zip(
            entries, streams, found, log_ns, strict=True
        ):
            stream.sequence += 1
            records.append(
                (
                    key,
                    schema_for(stream.bulk if row is None else row.kind),  # type: ignore[arg-type]
                    payload,
                    received_ns if log_time is None else log_time,
                    publish_ns,
                    stream.sequence & 0xFFFFFFFF,
                )
            )
        failed = self.writer.write_many(records)
        for index, exc in failed:
            key, payload, _ = entries[index]
            log.error("write_failed key=%s bytes=%d error=%r", key, len(payload), exc)
        self.recorder_lost += len(failed)
        skip = {index for index, _ in failed}
        if skip:
            bulk = {key: _written(group, skip) for key, group in bulk.items()}
        copies: list[rotation.Record] = []
        done = dict.fromkeys(bulk, 0)
        for index, row in enumerate(found):
            if row is None or index in skip:
                continue
            key, _, publish_ns = entries[index]
            group = bulk.get(key)
            if group is not None:
                upto = bisect.bisect(group.rows, index)
                self._after_bulk(key, group, done[key], upto, entries, copies)
                done[key] = upto
            try:
                self._after_write(key, streams[index], row, publish_ns, copies)
            except Exception as exc:
                self.recorder_lost += 1
                log.error("record_failed key=%s error=%r", key, exc, exc_info=exc)
        for key, group in bulk.items():
            self._after_bulk(key, group, done[key], len(group.rows), entries, copies)
        for index, exc in self.writer.write_many(copies):
            log.error("write_failed key=%s error=%r", copies[index][0], exc)
        # counted last: a status that shows a batch written shows its raw and lost counts too
        self.written += len(entries) - len(failed)

    def _after_bulk(
        self,
        key: str,
        group: _Bulk,
        start: int,
        stop: int,
        entries: list[Entry],
        copies: list[rotation.Record],
    ) -> None:
        """Count the counters of a key's bulk payloads ``start``..``stop - 1`` and copy those
        due for Foxglove (unpacked only then)."""
        if stop <= start:
            return
        self._count(key, self._streams[key], group.counters[start:stop])
        times = group.t_host_s[:stop]
        at = self.foxglove.first_due(key, times, start)
        while at < stop:
            _, payload, publish_ns = entries[group.rows[at]]
            self._foxglove_copies(key, msgpack.unpackb(payload), publish_ns, copies)
            at = self.foxglove.first_due(key, times, at + 1)

    def _after_write(
        self,
        key: str,
        stream: _Stream,
        found: schemas.Classified,
        publish_ns: int,
        copies: list[rotation.Record],
    ) -> None:
        """Count, copy for Foxglove and note the fit of one payload classified alone."""
        kind = found.kind
        if kind == schemas.RAW_KIND:
            self.raw += 1
        elif kind in schemas.COUNTER_KINDS:
            counters = found.body.get("counter")  # type: ignore[union-attr]
            if isinstance(counters, list):
                self._count(key, stream, [c for c in counters if type(c) is int])
        if found.body is not None:
            self._foxglove_copies(key, found.body, publish_ns, copies)
            if stream.fits:
                self._note_calibration(stream.device, kind, found.body)

    def _count(self, key: str, stream: _Stream, counters: list[int] | np.ndarray) -> None:
        """Feed a stream's counters, in the order received, to its gap count and gap ledger."""
        gaps = stream.gaps
        if gaps is None:
            gaps = stream.gaps = self.lost_samples[key] = schemas.CounterGaps()
        lost = gaps.update(counters)
        if stream.recoverable:
            ledger = stream.ledger
            if ledger is None:
                ledger = stream.ledger = self.ledgers.setdefault(key, backfill.GapLedger())
            ledger.observe(counters)
        if lost:
            self.lost_total += lost
            if lost > 0:
                log.warning("counter_gap key=%s lost_samples=%d", key, lost)

    def _note_calibration(self, parsed: Any, kind: str, body: dict[str, Any]) -> None:
        """Keep the fits in force in the recording: a calibration record marks its version as
        recorded; a mag/corrected block naming a version not recorded yet has that fit asked for
        (``?version=N``) and written on ``{ns}/dev/{dev}/calibration``, from another thread.
        ``parsed`` is the (device, stream) of the key. Called under the record lock."""
        device, stream = parsed
        if kind == "calibration" and stream == "calibration":
            version = body.get("version")
            if isinstance(version, int):
                self.calibrations.setdefault(device, set()).add(version)
            return
        version = body.get("calibration_version")
        if stream != "mag/corrected" or not isinstance(version, int):
            return
        if version in self.calibrations.get(device, ()):
            return
        now = time.monotonic()
        if self._calibration_asked.get((device, version), -float("inf")) > now:
            return
        self._calibration_asked[(device, version)] = now + CALIBRATION_RETRY_S
        threading.Thread(
            target=self._fetch_calibration, args=(device, version), daemon=True
        ).start()

    def _fetch_calibration(self, device: str, version: int) -> None:
        session = self.service.session
        ns = self.service.namespace
        if session is None:
            return
        try:
            payload = fit_version(session, ns, device, version, CALIBRATION_TIMEOUT_S)
        except Exception as exc:  # the session closing under the query
            log.warning(
                "calibration_fetch_failed device=%s version=%d error=%r", device, version, exc
            )
            return
        if payload is None:
            return
        with self._record_lock:
            if version in self.calibrations.get(device, ()):
                return
            now_ns = time.time_ns()
            self._record_many([(keys.calibration(ns, device), payload, now_ns)], now_ns)
        log.info("calibration_recorded device=%s version=%d (asked for)", device, version)

    def _foxglove_copies(
        self, key: str, body: dict[str, Any], publish_ns: int, copies: list[rotation.Record]
    ) -> None:
        for message in self.foxglove.convert(key, body):
            copies.append(
                (message.topic, message.schema, message.data, message.log_time_ns, publish_ns, 0)
            )

    def _fill_gaps(self) -> None:
        while not self.service.stopping.wait(BACKFILL_PERIOD_S):
            with self._record_lock:
                wanted = [
                    (key, first, last)
                    for key, ledger in self.ledgers.items()
                    for first, last in ledger.due(BACKFILL_ATTEMPTS)
                ]
            for key, first, last in wanted:
                try:
                    self.fetch(key, first, last)
                except Exception:
                    log.exception("backfill_failed key=%s from=%d to=%d", key, first, last)

    def fetch(self, key: str, first: int, last: int) -> int:
        """Ask ``key``'s backfill queryable for counters ``first``..``last`` and write what it
        misses; the number of samples recovered."""
        session = self.service.session
        if session is None:
            return 0
        replies = session.get(
            backfill.selector(key, first, last),
            timeout=BACKFILL_TIMEOUT_S,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        recovered = 0
        for reply in replies:
            if reply.ok is None:
                log.warning("backfill_refused key=%s reason=%s", key, reply.err.payload.to_bytes())
                continue
            recovered += self._write_recovered(key, reply.ok)
        log.info("backfill key=%s from=%d to=%d recovered=%d", key, first, last, recovered)
        return recovered

    def _write_recovered(self, key: str, sample: zenoh.Sample) -> int:
        payload = sample.payload.to_bytes()
        found = schemas.classify(payload)
        counters = found.body.get("counter") if isinstance(found.body, dict) else None
        if found.kind not in schemas.COUNTER_KINDS or not isinstance(counters, list):
            return 0
        with self._record_lock:
            ledger = self.ledgers.get(key)
            filled = ledger.fill(counters) if ledger is not None else 0
            if not filled:
                return 0
            received_ns = time.time_ns()
            log_ns = received_ns if found.log_time_ns is None else found.log_time_ns
            stream = self._stream(key)
            sequence = stream.sequence = stream.sequence + 1
            self.writer.write(
                key,
                schemas.schema_for(found.kind),
                payload,
                log_ns,
                received_ns,
                sequence & 0xFFFFFFFF,
            )
            self.received += 1
            self.written += 1
            self.backfilled += filled
            self.lost_total -= filled
            self.lost_samples[key].lost -= filled
        return filled

    def _on_error(self, sample: zenoh.Sample, exc: BaseException) -> None:
        self.recorder_lost += 1
        log.error("record_failed key=%s error=%r", sample.key_expr, exc, exc_info=exc)

    def details(self) -> dict[str, Any]:
        """Status details: current file, files, per-key counters, losses."""
        current = self.writer.current_path
        per_key: dict[str, dict[str, int]] = {}
        topics = list(self.writer.topics.items())
        busiest = sorted(topics, key=lambda item: -item[1].messages)[:STATUS_KEYS]
        for key, counters in busiest:
            entry = {"messages": counters.messages, "bytes": counters.bytes}
            gaps = self.lost_samples.get(key)
            if gaps is not None:
                entry["lost_samples"] = gaps.lost
                if gaps.jumps:
                    entry["counter_jumps"] = gaps.jumps
            per_key[key] = entry
        return {
            "key_expr": self.key_expr,
            "out_dir": str(self.writer.out_dir),
            "current_file": str(current) if current is not None else "",
            "files": len(self.writer.files),
            "messages": self.writer.messages,
            "messages_in_closed_chunks": self.writer.flushed_messages,
            "raw": self.raw,
            "recorder_lost": self.recorder_lost,
            "backfilled": self.backfilled,
            "read_in_bulk": self.read_in_bulk,
            "batches": self.batches,
            "missing": {k: v.ranges() for k, v in list(self.ledgers.items()) if v.missing},
            "keys": per_key,
            "keys_recorded": len(topics),
        }


def run(
    service: Service,
    out_dir: Path,
    key_expr: str,
    *,
    chunk_bytes: int,
    chunk_seconds: float,
    rotate_bytes: int,
    rotate_seconds: float,
    queue: int = DEFAULT_QUEUE,
    fsync: bool = False,
) -> int:
    """Record until SIGINT/SIGTERM; files are closed with their summary on the way out."""
    writer = rotation.RecordingWriter(
        out_dir,
        chunk_bytes=chunk_bytes,
        chunk_seconds=chunk_seconds,
        rotate_bytes=rotate_bytes,
        rotate_seconds=rotate_seconds,
        metadata={
            "namespace": service.namespace,
            "key_expr": key_expr,
            "instance": service.instance,
        },
        fsync=fsync,
    )
    recorder = Recorder(service, writer, key_expr, queue=queue)
    with service:
        recorder.start()
        service.wait()
    return 0
