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
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import breakup_chunk
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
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


def host_name() -> str:
    """This machine's name, reduced to characters safe in a file name."""
    return re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname()) or "host"


def recording_name(prefix: str, start: datetime, host: str) -> str:
    """``{prefix}_{YYYYmmddTHHMMSS.mmmZ}_{host}.mcap`` for a recording started at ``start``."""
    stamp = start.astimezone(UTC).strftime("%Y%m%dT%H%M%S") + f".{start.microsecond // 1000:03d}Z"
    return f"{prefix}_{stamp}_{host}.mcap"


_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
"""Message record up to its data: opcode, length, channel id, sequence, log and publish time."""
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_FOOTER_HEAD = struct.Struct("<BQQQ")


def _record_bytes(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def _message_index_bytes(channel_id: int, flat: list[int]) -> bytes:
    """A MessageIndex record from alternating (log time, offset in chunk) values."""
    entries = struct.pack(f"<{len(flat)}Q", *flat)
    head = struct.pack(
        "<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(entries), channel_id, len(entries)
    )
    return head + entries


class ChunkedFileWriter:
    """An MCAP file written chunk by chunk (MCAP specification, records and summary section).

    Messages are appended to the open chunk as packed Message records; ``close_chunk`` compresses
    it with zstd, writes the Chunk record with its CRC, one MessageIndex per channel, and hands the
    bytes to the operating system. Schemas and channels are written inside the chunk that first
    uses them, so a reader from the start of a truncated file knows every channel it meets.
    ``finish`` writes DataEnd, the summary (schemas, channels, statistics, chunk and metadata
    indexes, summary offsets), the Footer and the closing magic.
    """

    def __init__(self, stream: BinaryIO, profile: str = PROFILE, library: str = LIBRARY) -> None:
        self.stream = stream
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.channel_counts: dict[int, int] = {}
        self.message_count = 0
        self.metadata_count = 0
        self.start_time = 0
        self.end_time = 0
        self._compressor = zstandard.ZstdCompressor(level=3)
        self._parts: list[bytes] = []
        self._size = 0
        self._index: dict[int, list[int]] = {}
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0
        self._offset = 0
        self._write(_MAGIC + _record_bytes(Header(profile=profile, library=library)))

    @property
    def pending_bytes(self) -> int:
        """Uncompressed bytes of the open chunk."""
        return self._size

    @property
    def pending_messages(self) -> int:
        """Messages in the open chunk."""
        return self._chunk_messages

    @property
    def offset(self) -> int:
        """Bytes written to the file so far."""
        return self._offset

    def _write(self, data: bytes) -> None:
        self.stream.write(data)
        self._offset += len(data)

    def _append(self, data: bytes) -> None:
        self._parts.append(data)
        self._size += len(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A new schema id; the record goes into the open chunk."""
        schema = Schema(id=len(self.schemas) + 1, name=name, encoding=encoding, data=data)
        self.schemas[schema.id] = schema
        self._append(_record_bytes(schema))
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """A new channel id; the record goes into the open chunk."""
        channel = Channel(
            id=len(self.channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata={},
        )
        self.channels[channel.id] = channel
        self.channel_counts[channel.id] = 0
        self._append(_record_bytes(channel))
        return channel.id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        """Append one Message record to the open chunk."""
        offset = self._size
        head = _MESSAGE_HEAD.pack(
            Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, publish_time
        )
        self._parts.append(head)
        self._parts.append(data)
        self._size = offset + len(head) + len(data)
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index.append(log_time)
        index.append(offset)
        self.channel_counts[channel_id] += 1
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A Metadata record in the data section (outside chunks), indexed in the summary."""
        data = _record_bytes(Metadata(name=name, metadata=values))
        self.metadata_indexes.append(
            MetadataIndex(offset=self._offset, length=len(data), name=name)
        )
        self.metadata_count += 1
        self._write(data)

    def close_chunk(self) -> None:
        """Compress and write the open chunk and its message indexes (no-op when empty)."""
        if not self._parts:
            return
        if self._chunk_messages == 0:
            return
        body = b"".join(self._parts)
        compressed = self._compressor.compress(body)
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=self._chunk_start,
            message_end_time=self._chunk_end,
            uncompressed_crc=zlib.crc32(body),
            uncompressed_size=len(body),
        )
        chunk_bytes = _record_bytes(chunk)
        chunk_offset = self._offset
        index_offsets: dict[int, int] = {}
        index_parts = []
        at = chunk_offset + len(chunk_bytes)
        for channel_id, entries in self._index.items():
            data = _message_index_bytes(channel_id, entries)
            index_offsets[channel_id] = at
            at += len(data)
            index_parts.append(data)
        index_bytes = b"".join(index_parts)
        self._write(chunk_bytes + index_bytes)
        self.chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start,
                message_end_time=self._chunk_end,
                chunk_start_offset=chunk_offset,
                chunk_length=len(chunk_bytes),
                message_index_offsets=index_offsets,
                message_index_length=len(index_bytes),
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=len(body),
            )
        )
        if self.message_count == 0:
            self.start_time, self.end_time = self._chunk_start, self._chunk_end
        else:
            self.start_time = min(self.start_time, self._chunk_start)
            self.end_time = max(self.end_time, self._chunk_end)
        self.message_count += self._chunk_messages
        self._parts, self._size, self._index, self._chunk_messages = [], 0, {}, 0
        self.stream.flush()

    def finish(self) -> None:
        """Close the open chunk, write DataEnd, the summary section, Footer and magic."""
        self.close_chunk()
        self._parts, self._size = [], 0
        self._write(_record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._offset
        groups: list[tuple[int, list[McapRecord]]] = [
            (Opcode.SCHEMA, list(self.schemas.values())),
            (Opcode.CHANNEL, list(self.channels.values())),
            (
                Opcode.STATISTICS,
                [
                    Statistics(
                        message_count=self.message_count,
                        schema_count=len(self.schemas),
                        channel_count=len(self.channels),
                        attachment_count=0,
                        metadata_count=self.metadata_count,
                        chunk_count=len(self.chunk_indexes),
                        message_start_time=self.start_time,
                        message_end_time=self.end_time,
                        channel_message_counts=dict(self.channel_counts),
                    )
                ],
            ),
            (Opcode.CHUNK_INDEX, list(self.chunk_indexes)),
            (Opcode.METADATA_INDEX, list(self.metadata_indexes)),
        ]
        summary = bytearray()
        offsets = []
        for opcode, records in groups:
            if not records:
                continue
            group = b"".join(_record_bytes(r) for r in records)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + len(summary),
                    group_length=len(group),
                )
            )
            summary += group
        summary_offset_start = summary_start + len(summary)
        summary += b"".join(_record_bytes(o) for o in offsets)
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            _FOOTER_HEAD.pack(Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc
        )
        footer = Footer(
            summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc
        )
        self._write(bytes(summary) + _record_bytes(footer) + _MAGIC)
        self.stream.flush()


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
        """Append one message on the channel (topic, schema)."""
        with self._lock:
            now = time.monotonic()
            file = self._file
            if file is None or now >= self._file_deadline:
                if self._closed:
                    raise RuntimeError("writer is closed")
                if file is not None:
                    self._finish_file()
                file = self._open_file(now)
            channel = self._channels.get((topic, schema.name))
            if channel is None:
                channel = self._register(file, topic, schema)
            if file.pending_messages == 0:
                self._chunk_deadline = now + self.chunk_seconds
            file.add_message(channel[0], log_time_ns, data, publish_time_ns, sequence)
            counters = channel[1]
            counters.messages += 1
            counters.bytes += len(data)
            self.messages += 1
            if file.pending_bytes >= self.chunk_bytes or now >= self._chunk_deadline:
                self._close_chunk()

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


def read_device_blocks(
    path: str | os.PathLike[str], kinds: dict[str, str]
) -> tuple[dict[str, dict[str, list[Any]]], int]:
    """Decoded messages of device streams in a recording, for offline tools.

    ``kinds`` maps a stream (``imu``, ``mag/raw``, ...) to its message KIND. Returns
    ``{stream: {device: [message, ...]}}`` in file order (devices in the order first seen) and the
    number of payloads on those streams that do not decode (recorded raw): skipped, not fatal.
    A file cut short gives the messages of its complete chunks; both are logged as warnings.
    """
    from common import messages

    found: dict[str, dict[str, list[Any]]] = {stream: {} for stream in kinds}
    skipped = 0
    reader = RecordingReader(path)
    for record in reader.messages():
        parts = record.topic.split("/", 3)
        if len(parts) < 4 or parts[1] != "dev" or parts[3] not in kinds:
            continue
        try:
            message = messages.decode(record.data, kinds[parts[3]])
        except messages.PayloadError:
            skipped += 1
            continue
        found[parts[3]].setdefault(parts[2], []).append(message)
    result = reader.result
    if not result.complete:
        log.warning(
            "recording_truncated path=%s stopped_at=%d reason=%s messages_read=%d",
            path,
            result.stopped_at,
            result.reason,
            result.messages,
        )
    if skipped:
        log.warning("payloads_skipped path=%s undecodable=%d", path, skipped)
    return found, skipped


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
