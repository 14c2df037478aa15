"""MCAP files of bus traffic: a rotating, crash-safe writer, a truncation-tolerant reader, recovery.

Writer: one channel per (key, schema) with the key as topic, zstd-compressed chunks closed when they
hold ``chunk_bytes`` of records or are ``chunk_seconds`` old (so a killed process loses at most
the open chunk), each closed chunk handed to the operating system at once, summary and indexes
written at close. Files rotate by size and by duration; names carry the UTC start time and host.

Reader: file order, from the first byte, without the summary, so it reads a file cut short by a
crash up to its last complete chunk. Recovery rewrites such a file into a complete, indexed one.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.exceptions import McapError
from mcap.reader import breakup_chunk
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from services.recorder.schemas import SchemaSpec

log = logging.getLogger(__name__)

MESSAGE_RECORD_OVERHEAD = 31
"""Bytes of a Message record besides its data: op 1, length 8, channel 2, sequence 4, times 16"""

DEFAULT_CHUNK_BYTES = 1 << 20
DEFAULT_CHUNK_SECONDS = 1.0
DEFAULT_ROTATE_BYTES = 1 << 30
DEFAULT_ROTATE_SECONDS = 3600.0
PROFILE = "magstep"
LIBRARY = "magstep-recorder"
_NEVER = 1 << 62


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
        self._writer: Writer | None = None
        self._schema_ids: dict[SchemaSpec, int] = {}
        self._channel_ids: dict[tuple[str, SchemaSpec], int] = {}
        self._chunk_pending = 0
        self._chunk_opened = 0.0
        self._file_opened = 0.0
        self._closed = False

    @property
    def current_path(self) -> Path | None:
        """The file being written, None before the first message and after close."""
        with self._lock:
            return self.files[-1].path if self._writer is not None else None

    def write(
        self,
        topic: str,
        schema: SchemaSpec,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
        sequence: int = 0,
    ) -> None:
        """Append one message on the channel (topic, schema)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("writer is closed")
            now = time.monotonic()
            if self._writer is not None and now - self._file_opened >= self.rotate_seconds:
                self._finish_file()
            if self._writer is None:
                self._open_file(now)
            writer = self._writer
            assert writer is not None
            channel_id = self._channel_ids.get((topic, schema))
            if channel_id is None:
                channel_id = self._register(writer, topic, schema)
            if self._chunk_pending == 0:
                self._chunk_opened = now
            writer.add_message(channel_id, log_time_ns, data, publish_time_ns, sequence)
            size = len(data)
            self._chunk_pending += size + MESSAGE_RECORD_OVERHEAD
            counters = self.topics.get(topic)
            if counters is None:
                counters = self.topics[topic] = TopicCounters()
            counters.messages += 1
            counters.bytes += size
            self.messages += 1
            self.files[-1].messages += 1
            if (
                self._chunk_pending >= self.chunk_bytes
                or now - self._chunk_opened >= self.chunk_seconds
            ):
                self._close_chunk()

    def tick(self) -> None:
        """Close the open chunk if old enough, and the file if it is; call about every 0.1 s."""
        with self._lock:
            if self._writer is None:
                return
            now = time.monotonic()
            if self._chunk_pending and now - self._chunk_opened >= self.chunk_seconds:
                self._close_chunk()
            if now - self._file_opened >= self.rotate_seconds:
                self._finish_file()

    def flush(self) -> None:
        """Close the open chunk now."""
        with self._lock:
            if self._writer is not None and self._chunk_pending:
                self._close_chunk()

    def close(self) -> None:
        """Write the open chunk, summary and indexes, and close the file."""
        with self._lock:
            if self._writer is not None:
                self._finish_file()
            self._closed = True

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _register(self, writer: Writer, topic: str, schema: SchemaSpec) -> int:
        schema_id = self._schema_ids.get(schema)
        if schema_id is None:
            schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
            self._schema_ids[schema] = schema_id
        channel_id = writer.register_channel(topic, schema.message_encoding, schema_id)
        self._channel_ids[(topic, schema)] = channel_id
        return channel_id

    def _open_file(self, now: float) -> None:
        start = datetime.now(UTC)
        name = recording_name(self.prefix, start, self.host)
        path = self.out_dir / name
        suffix = 1
        while path.exists():
            path = self.out_dir / f"{name[:-5]}-{suffix}.mcap"
            suffix += 1
        stream = open(path, "xb")  # noqa: SIM115 - closed in _finish_file
        writer = Writer(stream, chunk_size=_NEVER, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=LIBRARY)
        info = {"host": self.host, "start_utc": start.isoformat(), **self.metadata}
        writer.add_metadata("recording", info)
        stream.flush()
        self._stream, self._writer = stream, writer
        self._schema_ids.clear()
        self._channel_ids.clear()
        self._chunk_pending = 0
        self._file_opened = now
        self.files.append(FileStats(path))
        log.info("recording_file_opened path=%s", path)

    def _close_chunk(self) -> None:
        assert self._writer is not None and self._stream is not None
        self._writer.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._chunk_pending = 0
        self.flushed_messages = self.messages
        self.files[-1].chunks += 1
        if self._stream.tell() >= self.rotate_bytes:
            self._finish_file()

    def _finish_file(self) -> None:
        assert self._writer is not None and self._stream is not None
        if self._chunk_pending:
            self.files[-1].chunks += 1
        self._writer.finish()
        self._stream.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._stream.close()
        self._writer = self._stream = None
        self._chunk_pending = 0
        self.flushed_messages = self.messages
        stats = self.files[-1]
        stats.closed = True
        log.info(
            "recording_file_closed path=%s messages=%d chunks=%d",
            stats.path,
            stats.messages,
            stats.chunks,
        )


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording, with its channel's topic and schema."""

    topic: str
    schema_name: str
    message_encoding: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int


@dataclass
class ReadResult:
    """How a sequential read ended: ``complete`` when the footer was reached."""

    complete: bool = False
    chunks: int = 0
    messages: int = 0
    stopped_at: int = 0
    reason: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)


class RecordingFormatError(ValueError):
    """A file that is not an MCAP recording at all (bad magic, unreadable header)."""


_MAGIC = b"\x89MCAP0\r\n"
_TRUNCATION_ERRORS = (
    McapError,
    struct.error,
    zstandard.ZstdError,
    ValueError,
    EOFError,
    UnicodeDecodeError,
    KeyError,
)


class RecordingReader:
    """Reads the records of an MCAP file in file order, stopping cleanly where it is cut short.

    ``messages()`` yields every message of every complete chunk (and every message outside chunks);
    afterwards ``result`` says whether the file ended with its footer, or where and why it stopped.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.result = ReadResult()
        with open(self.path, "rb") as f:
            head = f.read(len(_MAGIC))
        if head != _MAGIC:
            raise RecordingFormatError(f"{self.path}: not an MCAP file (magic {head!r})")

    def records(self) -> Iterator[Schema | Channel | Message]:
        """Schemas, channels and messages in file order (chunks opened, their CRCs checked)."""
        result = self.result
        with open(self.path, "rb") as f:
            reader = StreamReader(f, emit_chunks=True)
            records = reader.records
            while True:
                offset = f.tell()
                try:
                    record = next(records)
                    inner = self._open(record) if isinstance(record, Chunk) else [record]
                except StopIteration:
                    result.complete = True
                    return
                except _TRUNCATION_ERRORS as exc:
                    result.stopped_at = offset
                    result.reason = (
                        f"{exc.__class__.__name__}: {exc}" if str(exc) else (exc.__class__.__name__)
                    )
                    return
                if isinstance(record, Chunk):
                    result.chunks += 1
                for item in inner:
                    if isinstance(item, Schema):
                        result.schemas[item.id] = item
                    elif isinstance(item, Channel):
                        result.channels[item.id] = item
                    elif isinstance(item, Message):
                        result.messages += 1
                    elif isinstance(item, Metadata):
                        result.metadata.append((item.name, dict(item.metadata)))
                        continue
                    else:
                        continue
                    yield item

    @staticmethod
    def _open(chunk: Chunk) -> list:
        if chunk.uncompressed_crc == 0:
            raise McapError("chunk without CRC cannot be checked")
        return breakup_chunk(chunk, validate_crc=True)

    def messages(self) -> Iterator[RecordedMessage]:
        """Every readable message, in file order, with its topic and schema."""
        result = self.result
        for record in self.records():
            if not isinstance(record, Message):
                continue
            channel = result.channels.get(record.channel_id)
            if channel is None:
                raise RecordingFormatError(
                    f"{self.path}: message on undeclared channel {record.channel_id}"
                )
            schema = result.schemas.get(channel.schema_id)
            yield RecordedMessage(
                topic=channel.topic,
                schema_name=schema.name if schema is not None else "",
                message_encoding=channel.message_encoding,
                data=record.data,
                log_time_ns=record.log_time,
                publish_time_ns=record.publish_time,
                sequence=record.sequence,
            )


@dataclass(frozen=True)
class Recovery:
    """What a recovery found: the source was already complete, or where it was cut."""

    source: Path
    target: Path
    messages: int
    chunks: int
    complete: bool
    reason: str
    stopped_at: int


def recover(source: str | os.PathLike[str], target: str | os.PathLike[str]) -> Recovery:
    """Rewrite ``source`` (possibly truncated) as a complete, indexed MCAP file at ``target``.

    Every message of every complete, CRC-valid chunk is kept, with its channel, schema, times and
    sequence; the file-level metadata is kept too. ``source`` is left untouched.
    """
    source, target = Path(source), Path(target)
    if source.resolve() == target.resolve():
        raise ValueError("recovery target must differ from the source")
    reader = RecordingReader(source)
    partial = target.with_name(target.name + ".partial")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    written = 0
    with open(partial, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=LIBRARY)
        result = reader.result
        for record in reader.records():
            if isinstance(record, Schema):
                schema_ids[record.id] = writer.register_schema(
                    record.name, record.encoding, record.data
                )
            elif isinstance(record, Channel):
                channel_ids[record.id] = writer.register_channel(
                    record.topic,
                    record.message_encoding,
                    schema_ids.get(record.schema_id, 0),
                    dict(record.metadata),
                )
            elif isinstance(record, Message):
                channel_id = channel_ids.get(record.channel_id)
                if channel_id is None:
                    continue
                writer.add_message(
                    channel_id, record.log_time, record.data, record.publish_time, record.sequence
                )
                written += 1
        for name, values in result.metadata:
            writer.add_metadata(name, values)
        writer.add_metadata(
            "recovery",
            {
                "source": source.name,
                "source_complete": str(result.complete).lower(),
                "source_stopped_at": str(result.stopped_at),
                "reason": result.reason,
            },
        )
        writer.finish()
    os.replace(partial, target)
    log.info(
        "recovered source=%s target=%s messages=%d chunks=%d complete=%s reason=%s",
        source,
        target,
        written,
        result.chunks,
        result.complete,
        result.reason or "-",
    )
    return Recovery(
        source, target, written, result.chunks, result.complete, result.reason, result.stopped_at
    )
