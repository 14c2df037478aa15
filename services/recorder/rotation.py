"""Recordings on disk: rotating, crash-safe MCAP files of bus traffic, one channel per key.

One channel per (key, schema) with the key as topic; chunks closed when they hold ``chunk_bytes``
of records or are ``chunk_seconds`` old; files rotate by size and by duration; names carry the UTC
start time and host.
"""

from __future__ import annotations

import itertools
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO

from services.recorder.chunks import MESSAGE_RECORD_OVERHEAD, ChunkedFileWriter
from services.recorder.schemas import SchemaSpec

log = logging.getLogger("magstep.recorder")

DEFAULT_CHUNK_BYTES = 1 << 20
DEFAULT_CHUNK_SECONDS = 1.0
DEFAULT_ROTATE_BYTES = 1 << 30
DEFAULT_ROTATE_SECONDS = 3600.0

Record = tuple[str, SchemaSpec, bytes, int, int, int]
"""One message for ``RecordingWriter.write_many``: topic, schema, data, log time and publish
time (ns since the epoch), sequence number."""


def host_name() -> str:
    """This machine's name, reduced to characters safe in a file name."""
    return re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname()) or "host"


def recording_name(prefix: str, start: datetime, host: str) -> str:
    """``{prefix}_{YYYYmmddTHHMMSS.mmmZ}_{host}.mcap`` for a recording started at ``start``."""
    stamp = start.astimezone(UTC).strftime("%Y%m%dT%H%M%S") + f".{start.microsecond // 1000:03d}Z"
    return f"{prefix}_{stamp}_{host}.mcap"


@dataclass
class TopicCounters:
    """Messages and payload bytes written on one topic."""

    messages: int = 0
    bytes: int = 0


@dataclass
class FileStats:
    """What went into one file."""

    path: Path
    messages: int = 0
    chunks: int = 0
    closed: bool = False


class RecordingWriter:
    """Rotating MCAP writer; thread-safe, so a timer can close idle chunks while a thread writes.

    chunk_bytes: records in a chunk (uncompressed) before it is closed.
    chunk_seconds: age of the open chunk before it is closed, checked on every write and on tick().
    rotate_bytes, rotate_seconds: size and age of a file before the next one is started.
    fsync: also put every closed chunk on disk (survives power loss, not only SIGKILL).
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        *,
        prefix: str = "magstep",
        host: str | None = None,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        chunk_seconds: float = DEFAULT_CHUNK_SECONDS,
        rotate_bytes: int = DEFAULT_ROTATE_BYTES,
        rotate_seconds: float = DEFAULT_ROTATE_SECONDS,
        metadata: dict[str, str] | None = None,
        fsync: bool = False,
    ) -> None:
        if chunk_bytes <= 0 or chunk_seconds <= 0 or rotate_bytes <= 0 or rotate_seconds <= 0:
            raise ValueError("chunk and rotation bounds must be positive")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.host = host or host_name()
        self.chunk_bytes = chunk_bytes
        self.chunk_seconds = chunk_seconds
        self.rotate_bytes = rotate_bytes
        self.rotate_seconds = rotate_seconds
        self.metadata = dict(metadata or {})
        self.fsync = fsync
        self.topics: dict[str, TopicCounters] = {}
        self.files: list[FileStats] = []
        self.messages = 0
        self.flushed_messages = 0
        self._lock = threading.Lock()
        self._stream: BinaryIO | None = None
        self._file: ChunkedFileWriter | None = None
        self._channels: dict[tuple[str, str], tuple[int, TopicCounters]] = {}
        self._schema_ids: dict[str, int] = {}
        self._chunk_deadline = 0.0
        self._file_deadline = 0.0
        self._closed = False

    @property
    def current_path(self) -> Path | None:
        """The file being written, None before the first message and after close."""
        with self._lock:
            return self.files[-1].path if self._file is not None else None

    def write(
        self,
        topic: str,
        schema: SchemaSpec,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
        sequence: int = 0,
    ) -> None:
        """Append one message on the channel (topic, schema) (``write_many`` of one record);
        what it could not write raises."""
        failed = self.write_many([(topic, schema, data, log_time_ns, publish_time_ns, sequence)])
        if failed:
            raise failed[0][1]

    def write_many(self, records: Sequence[Record]) -> list[tuple[int, Exception]]:
        """Append ``records`` in order under one lock and one clock reading, as ``write`` would
        one by one (a chunk closed once it holds ``chunk_bytes``); the records that could not be
        written, by index, with their error (the others are written)."""
        failed: list[tuple[int, Exception]] = []
        with self._lock:
            now = time.monotonic()
            index = 0
            while index < len(records):
                file = self._file
                try:
                    if file is None or now >= self._file_deadline:
                        file = self._next_file(now)
                except Exception as exc:
                    failed.append((index, exc))
                    index += 1
                    continue
                if file.pending_messages == 0:
                    self._chunk_deadline = now + self.chunk_seconds
                index = self._fill_chunk(file, records, index, failed)
                if file.pending_bytes >= self.chunk_bytes or now >= self._chunk_deadline:
                    self._close_chunk()
        return failed

    def _fill_chunk(
        self,
        file: ChunkedFileWriter,
        records: Sequence[Record],
        start: int,
        failed: list[tuple[int, Exception]],
    ) -> int:
        """Add ``records`` from ``start`` to the open chunk until it holds ``chunk_bytes``; the
        index of the first record left."""
        channels = self._channels
        room = self.chunk_bytes - file.pending_bytes
        ids: list[int] = []
        topics: list[TopicCounters] = []
        for topic, schema, data, *_ in itertools.islice(records, start, None):
            channel = channels.get((topic, schema.name))
            if channel is None:
                before = file.pending_bytes
                channel = self._register(file, topic, schema)
                room -= file.pending_bytes - before
            ids.append(channel[0])
            counters = channel[1]
            counters.messages += 1
            counters.bytes += len(data)
            topics.append(counters)
            room -= len(data) + MESSAGE_RECORD_OVERHEAD
            if room <= 0:
                break
        refused = file.add_many(records, ids, start)
        for index, _ in refused:
            counters = topics[index - start]
            counters.messages -= 1
            counters.bytes -= len(records[index][2])
        failed.extend(refused)
        self.messages += len(ids) - len(refused)
        return start + len(ids)

    def _next_file(self, now: float) -> ChunkedFileWriter:
        """The file to write into at ``now``: the current one finished when due, a new one
        opened; RuntimeError after close."""
        if self._closed:
            raise RuntimeError("writer is closed")
        if self._file is not None:
            self._finish_file()
        return self._open_file(now)

    def tick(self, slack_s: float = 0.0) -> None:
        """Close the open chunk if it is due within ``slack_s`` (the caller's tick interval, so
        no chunk outlives ``chunk_seconds``), and the file if it is due."""
        with self._lock:
            if self._file is None:
                return
            now = time.monotonic() + slack_s
            if now >= self._file_deadline:
                self._finish_file()
            elif self._file.pending_messages and now >= self._chunk_deadline:
                self._close_chunk()

    def flush(self) -> None:
        """Close the open chunk now."""
        with self._lock:
            if self._file is not None:
                self._close_chunk()

    def close(self) -> None:
        """Write the open chunk, summary and indexes, and close the file."""
        with self._lock:
            if self._file is not None:
                self._finish_file()
            self._closed = True

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _register(
        self, file: ChunkedFileWriter, topic: str, schema: SchemaSpec
    ) -> tuple[int, TopicCounters]:
        schema_id = self._schema_ids.get(schema.name)
        if schema_id is None:
            schema_id = file.register_schema(schema.name, schema.encoding, schema.data)
            self._schema_ids[schema.name] = schema_id
        counters = self.topics.get(topic)
        if counters is None:
            counters = self.topics[topic] = TopicCounters()
        channel = (file.register_channel(topic, schema.message_encoding, schema_id), counters)
        self._channels[(topic, schema.name)] = channel
        return channel

    def _open_file(self, now: float) -> ChunkedFileWriter:
        start = datetime.now(UTC)
        name = recording_name(self.prefix, start, self.host)
        path = self.out_dir / name
        suffix = 1
        while path.exists():
            path = self.out_dir / f"{name[:-5]}-{suffix}.mcap"
            suffix += 1
        stream = open(path, "xb")  # noqa: SIM115 - closed in _finish_file
        file = ChunkedFileWriter(stream)
        file.add_metadata(
            "recording", {"host": self.host, "start_utc": start.isoformat(), **self.metadata}
        )
        stream.flush()
        self._stream, self._file = stream, file
        self._schema_ids.clear()
        self._channels.clear()
        self._file_deadline = now + self.rotate_seconds
        self.files.append(FileStats(path))
        log.info("recording_file_opened path=%s", path)
        return file

    def _close_chunk(self) -> None:
        assert self._file is not None and self._stream is not None
        before = self._file.message_count
        self._file.close_chunk()
        if self._file.message_count == before:
            return
        if self.fsync:
            os.fsync(self._stream.fileno())
        stats = self.files[-1]
        stats.messages = self._file.message_count
        stats.chunks = len(self._file.chunk_indexes)
        self.flushed_messages = self.messages
        if self._file.offset >= self.rotate_bytes:
            self._finish_file()

    def _finish_file(self) -> None:
        assert self._file is not None and self._stream is not None
        self._file.finish()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._stream.close()
        stats = self.files[-1]
        stats.messages = self._file.message_count
        stats.chunks = len(self._file.chunk_indexes)
        stats.closed = True
        self._file = self._stream = None
        self.flushed_messages = self.messages
        log.info(
            "recording_file_closed path=%s messages=%d chunks=%d",
            stats.path,
            stats.messages,
            stats.chunks,
        )
