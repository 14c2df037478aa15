"""The recorder's MCAP layer on real files: channels, schemas, times, chunks, rotation, recovery."""

from __future__ import annotations

import json
import re
import shutil
import struct

import msgpack
import numpy as np
import pytest
import zstandard
from conftest import wait_until
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, Message, MessageIndex
from mcap.stream_reader import StreamReader, breakup_chunk

from common import messages
from common.io import mcap_reader
from services.recorder import recovery, rotation, schemas
from services.recorder.chunks import MESSAGE_RECORD_OVERHEAD

IMU_KEY = "magstep/dev/d1/imu"
MAG_KEY = "magstep/dev/d1/mag/raw"
T0 = 1_765_000_000.0


def imu_payload(counter: int, n: int = 1) -> bytes:
    t = T0 + (counter + np.arange(n)) * 0.01
    return messages.encode(
        messages.ImuBlock(
            device="d1",
            t_device=(counter + np.arange(n)) * 0.01,
            counter=counter + np.arange(n),
            t_host=t,
            acc=np.tile([0.1, 0.2, 9.81], (n, 1)),
            gyr=np.tile([0.01, -0.02, 0.03], (n, 1)),
        )
    )


def mag_payload(counter: int) -> bytes:
    return messages.encode(
        messages.MagBlock(
            device="d1",
            t_device=np.array([counter * 0.01]),
            counter=np.array([counter]),
            t_host=np.array([T0 + counter * 0.01]),
            magnetic_field=np.array([[0.3, -0.1, 0.9]]),
            unit="normalised",
        )
    )


def write_classified(writer: rotation.RecordingWriter, key: str, payload: bytes, now_ns: int):
    found = schemas.classify(payload)
    log_time = found.log_time_ns if found.log_time_ns is not None else now_ns
    writer.write(key, schemas.schema_for(found.kind), payload, log_time, now_ns)


def test_channels_schemas_times_and_summary(tmp_path):
    writer = rotation.RecordingWriter(tmp_path, host="hostA")
    sent = []
    for i in range(50):
        for key, payload in ((IMU_KEY, imu_payload(i)), (MAG_KEY, mag_payload(i))):
            write_classified(writer, key, payload, now_ns=10**18 + i)
            sent.append((key, payload))
    write_classified(writer, IMU_KEY, b"\xc1 not msgpack", now_ns=10**18 + 99)
    sent.append((IMU_KEY, b"\xc1 not msgpack"))
    path = writer.current_path
    writer.close()

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.message_count == len(sent)
        assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
        topics = {
            (c.topic, c.message_encoding, summary.schemas[c.schema_id].name)
            for c in summary.channels.values()
        }
        assert topics == {
            (IMU_KEY, "msgpack", "magstep.imu"),
            (MAG_KEY, "msgpack", "magstep.mag"),
            (IMU_KEY, "raw", "magstep.raw"),
        }
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["title"] == schema.name
        got = [
            (ch.topic, msg.data, msg.log_time, msg.publish_time)
            for _, ch, msg in reader.iter_messages(log_time_order=False)
        ]
    assert [(k, d) for k, d, _, _ in got] == sent
    imu_times = [lt for k, d, lt, _ in got if k == IMU_KEY and d[:1] != b"\xc1"]
    assert imu_times == [int(round((T0 + i * 0.01) * 1e9)) for i in range(50)]
    raw = [(lt, pt) for k, d, lt, pt in got if d[:1] == b"\xc1"]
    assert raw == [(10**18 + 99, 10**18 + 99)]
    assert re.fullmatch(r"magstep_\d{8}T\d{6}\.\d{3}Z_hostA\.mcap", path.name)
    assert writer.topics[IMU_KEY].messages == 51
    assert writer.topics[MAG_KEY].bytes == sum(len(p) for k, p in sent if k == MAG_KEY)


def test_size_bound_closes_chunks_that_a_reader_sees_before_close(tmp_path):
    payload = imu_payload(0)
    record = len(payload) + MESSAGE_RECORD_OVERHEAD
    writer = rotation.RecordingWriter(tmp_path, chunk_bytes=4096, chunk_seconds=3600)
    total = 10 * (4096 // record) + 3
    for i in range(total):
        writer.write(IMU_KEY, schemas.schema_for("imu"), payload, i, i)
    reader = mcap_reader.RecordingReader(writer.current_path)
    seen = [m.log_time_ns for m in reader.messages()]
    assert not reader.result.complete
    assert seen == list(range(len(seen)))
    assert total - 4096 // record <= len(seen) < total
    assert len(seen) == writer.flushed_messages
    writer.close()
    path = writer.files[0].path
    reader = mcap_reader.RecordingReader(path)
    assert len(list(reader.messages())) == total
    assert reader.result.complete
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) == reader.result.chunks
    assert all(4096 <= c.uncompressed_size < 4096 + record for c in chunks[:-1])
    assert chunks[-1].uncompressed_size < 4096


def test_age_bound_closes_an_idle_chunk_on_tick(tmp_path):
    writer = rotation.RecordingWriter(tmp_path, chunk_bytes=1 << 30, chunk_seconds=0.05)
    writer.write(IMU_KEY, schemas.schema_for("imu"), imu_payload(7), 1, 1)
    path = writer.current_path

    def on_disk() -> int:
        writer.tick()
        return len(list(mcap_reader.RecordingReader(path).messages()))

    assert wait_until(on_disk, timeout_s=10.0, interval_s=0.02) == 1
    writer.close()


def test_rotation_by_size_gives_complete_files_holding_everything(tmp_path):
    payload = imu_payload(0, n=20)
    writer = rotation.RecordingWriter(tmp_path, chunk_bytes=2048, rotate_bytes=8192)
    for i in range(300):
        writer.write(IMU_KEY, schemas.schema_for("imu"), payload, i, i)
    writer.close()
    assert len(writer.files) > 3
    names = [f.path.name for f in writer.files]
    assert len(set(names)) == len(names)
    log_times = []
    for stats in writer.files:
        reader = mcap_reader.RecordingReader(stats.path)
        log_times += [m.log_time_ns for m in reader.messages()]
        assert reader.result.complete
        assert stats.path.stat().st_size < 8192 + 2048 + 4096
    assert log_times == list(range(300))


def test_rotation_by_duration(tmp_path):
    writer = rotation.RecordingWriter(tmp_path, rotate_seconds=0.05)
    writer.write(IMU_KEY, schemas.schema_for("imu"), imu_payload(0), 0, 0)

    def rotated() -> bool:
        writer.tick()
        return writer.current_path is None

    assert wait_until(rotated, timeout_s=10.0, interval_s=0.02)
    writer.write(IMU_KEY, schemas.schema_for("imu"), imu_payload(1), 1, 1)
    writer.close()
    assert len(writer.files) == 2
    assert [len(list(mcap_reader.RecordingReader(f.path).messages())) for f in writer.files] == [
        1,
        1,
    ]


def _chunk_ends(path) -> list[tuple[int, int, int]]:
    """(end offset of each chunk record, messages in it and all chunks before, chunk data's
    middle offset), in file order."""
    ends = []
    total = 0
    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True).records
        while True:
            start = f.tell()
            record = next(records, None)
            if record is None:
                break
            if isinstance(record, Chunk):
                total += sum(isinstance(r, Message) for r in breakup_chunk(record))
                ends.append((f.tell(), total, f.tell() - len(record.data) // 2))
                assert start < ends[-1][2]
    return ends


@pytest.mark.parametrize("cut", ["header", "mid_chunk", "chunk_boundary", "summary", "none"])
def test_recover_keeps_every_message_of_complete_chunks(tmp_path, cut):
    payload = imu_payload(0)
    writer = rotation.RecordingWriter(tmp_path / "rec", chunk_bytes=3000, chunk_seconds=3600)
    for i in range(400):
        writer.write(IMU_KEY, schemas.schema_for("imu"), payload, i, 10 + i)
        writer.write(MAG_KEY, schemas.schema_for("raw"), b"\x00\x01" * (i % 7), i, 10 + i)
    writer.close()
    full = writer.files[0].path
    ends = _chunk_ends(full)
    assert len(ends) > 10
    size = full.stat().st_size
    cut_at, expected = {
        "header": (40, 0),
        "mid_chunk": (ends[5][0] + 100, ends[5][1]),
        "chunk_boundary": (ends[7][0], ends[7][1]),
        "summary": (size - 60, 800),
        "none": (size, 800),
    }[cut]
    damaged = tmp_path / "damaged.mcap"
    with open(full, "rb") as src, open(damaged, "wb") as dst:
        dst.write(src.read(cut_at))
    target = tmp_path / "recovered.mcap"
    report = recovery.recover(damaged, target)
    assert report.messages == expected
    assert report.complete == (cut == "none")
    with open(target, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == expected
        got = [
            (ch.topic, m.log_time, m.publish_time, m.data)
            for _, ch, m in reader.iter_messages(log_time_order=False)
        ]
    original = [
        (m.topic, m.log_time_ns, m.publish_time_ns, m.data)
        for m in mcap_reader.RecordingReader(full).messages()
    ]
    assert got == original[:expected]
    assert damaged.stat().st_size == cut_at


def test_recover_refuses_a_file_that_is_not_mcap(tmp_path):
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"PK\x03\x04 definitely a zip")
    with pytest.raises(mcap_reader.RecordingFormatError, match="not an MCAP file"):
        recovery.recover(bogus, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


def test_recover_stops_at_a_corrupted_chunk(tmp_path):
    writer = rotation.RecordingWriter(tmp_path / "rec", chunk_bytes=2000, chunk_seconds=3600)
    for i in range(200):
        writer.write(IMU_KEY, schemas.schema_for("imu"), imu_payload(i), i, i)
    writer.close()
    full = writer.files[0].path
    ends = _chunk_ends(full)
    data = bytearray(full.read_bytes())
    data[ends[4][2]] ^= 0xFF
    damaged = tmp_path / "flipped.mcap"
    damaged.write_bytes(bytes(data))
    report = recovery.recover(damaged, tmp_path / "out.mcap")
    assert report.messages == ends[3][1]
    assert not report.complete and report.reason


def test_recover_target_must_differ(tmp_path):
    writer = rotation.RecordingWriter(tmp_path)
    writer.write(IMU_KEY, schemas.schema_for("imu"), imu_payload(0), 0, 0)
    writer.close()
    path = writer.files[0].path
    copy = tmp_path / "copy.mcap"
    shutil.copy(path, copy)
    with pytest.raises(ValueError, match="differ"):
        recovery.recover(copy, copy)


def test_classify_records_what_it_cannot_use_as_raw():
    assert schemas.classify(imu_payload(3)).kind == "imu"
    assert schemas.classify(imu_payload(3)).log_time_ns == int(round((T0 + 0.03) * 1e9))
    bad = [
        b"",
        b"\xc1",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"v": 99, "type": "imu", "n": 1}),
        msgpack.packb({"v": 1, "type": "bogus"}),
        msgpack.packb({"v": 1, "type": ["imu"], "n": 1}),
        msgpack.packb({"v": 1, "type": {"imu": 1}, "n": 1}),
        msgpack.packb({"v": 1, "type": "imu", "n": 0}),
        msgpack.packb({"v": 1, "type": "imu", "n": True}),
    ]
    assert [schemas.classify(b).kind for b in bad] == ["raw"] * len(bad)
    no_time = msgpack.packb({"v": 1, "type": "imu", "n": 1, "t_host": ["x"]})
    assert schemas.classify(no_time) == schemas.Classified("imu", msgpack.unpackb(no_time), None)


def test_counter_gaps():
    gaps = schemas.CounterGaps()
    assert gaps.update([1, 2, 3]) == 0
    assert gaps.update([6, 7, 9]) == 3
    assert gaps.update([0, 1]) == 0
    assert gaps.update("garbage") == 0
    assert gaps.lost == 3


def test_counter_gaps_of_a_stream_on_every_fourth_counter():
    gaps = schemas.CounterGaps()
    assert gaps.update([100]) == 0
    assert gaps.update([104]) == 3
    assert gaps.update([108, 112]) == -3
    assert gaps.lost == 0 and gaps.stride.value == 4
    assert gaps.update([124]) == 2
    assert gaps.update([0, 1]) == 0
    assert gaps.update([3]) == 1
    assert gaps.lost == 3


def test_files_pass_the_mcap_readers_crc_checks_and_message_indexes_point_at_messages(tmp_path):
    writer = rotation.RecordingWriter(tmp_path, chunk_bytes=2500)
    for i in range(120):
        write_classified(writer, IMU_KEY, imu_payload(i), now_ns=i)
        write_classified(writer, MAG_KEY, mag_payload(i), now_ns=i)
    writer.close()
    path = writer.files[0].path
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert sum(1 for _ in reader.iter_messages()) == 240
    with open(path, "rb") as f:
        records = list(StreamReader(f, emit_chunks=True, validate_crcs=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    indexes = [r for r in records if isinstance(r, MessageIndex)]
    assert len(chunks) > 5 and len(indexes) == 2 * len(chunks)
    checked = 0
    for chunk, pair in zip(chunks, zip(indexes[::2], indexes[1::2], strict=True), strict=True):
        body = zstandard.ZstdDecompressor().decompress(chunk.data, chunk.uncompressed_size)
        for index in pair:
            for log_time, offset in index.records:
                opcode, _, channel_id, _, message_log_time = struct.unpack_from(
                    "<BQHIQ", body, offset
                )
                assert (opcode, message_log_time) == (Opcode.MESSAGE, log_time)
                checked += 1
    assert checked == 240
