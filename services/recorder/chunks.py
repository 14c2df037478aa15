"""An MCAP file written chunk by chunk: zstd-compressed chunks, message indexes, summary, footer.

Each closed chunk is handed to the operating system at once, so a killed writer loses at most the
open chunk; the summary and indexes are written at close (MCAP specification: records, chunk
index, statistics, summary offsets).
"""

from __future__ import annotations

import logging
import struct
import zlib
from collections.abc import Sequence
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from common.io.mcap_reader import MCAP_MAGIC

log = logging.getLogger("magstep.recorder")

MESSAGE_RECORD_OVERHEAD = 31
"""Bytes of a Message record besides its data: op 1, length 8, channel 2, sequence 4, times 16"""

PROFILE = "magstep"
LIBRARY = "magstep-recorder"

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
        self._write(MCAP_MAGIC + _record_bytes(Header(profile=profile, library=library)))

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
        """Append one Message record to the open chunk (``add_many`` of one record); one whose
        fields do not fit a Message record raises."""
        failed = self.add_many(
            [(None, None, data, log_time, publish_time, sequence)], [channel_id], 0
        )
        if failed:
            raise failed[0][1]

    def add_many(
        self, records: Sequence[tuple], channel_ids: Sequence[int], start: int
    ) -> list[tuple[int, Exception]]:
        """Append one Message record per ``records[start + k]`` on ``channel_ids[k]`` (records
        as ``RecordingWriter.write_many`` takes them: data, log time, publish time and sequence
        at positions 2 to 5); those whose fields do not fit a Message record are left out and
        returned, by index, with their error."""
        failed: list[tuple[int, Exception]] = []
        parts, index, counts = self._parts, self._index, self.channel_counts
        pack, opcode, fixed = _MESSAGE_HEAD.pack, Opcode.MESSAGE, _MESSAGE_FIXED
        size = self._size
        first, last = self._chunk_start, self._chunk_end
        if self._chunk_messages == 0 and channel_ids:
            first, last = 1 << 64, -1
        added = 0
        for at, channel_id in enumerate(channel_ids, start):
            _, _, data, log_time, publish_time, sequence = records[at]
            try:
                head = pack(opcode, fixed + len(data), channel_id, sequence, log_time, publish_time)
            except Exception as exc:  # struct.error: a time or sequence out of range
                failed.append((at, exc))
                continue
            parts.append(head)
            parts.append(data)
            entries = index.get(channel_id)
            if entries is None:
                entries = index[channel_id] = []
            entries.append(log_time)
            entries.append(size)
            size += len(head) + len(data)
            counts[channel_id] += 1
            if log_time < first:
                first = log_time
            if log_time > last:
                last = log_time
            added += 1
        if added:
            self._size = size
            self._chunk_start, self._chunk_end = first, last
            self._chunk_messages += added
        return failed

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
        self._write(bytes(summary) + _record_bytes(footer) + MCAP_MAGIC)
        self.stream.flush()
