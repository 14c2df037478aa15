"""The recorder's batch path on real zenoh sessions and real MCAP files: a drained batch read in
bulk records, counts and copies exactly what the payloads recorded one at a time do."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import free_port, wait_until

from common import bus, keys, messages
from common.io import mcap_reader
from services.recorder import rotation, schemas
from services.recorder.service import BULK_MIN, Recorder
from services.runtime import Service

NS = "recbatch"
DEV = "d1"
T0 = 1_765_000_000.0
GAP = 7
"""Counters left out of the imu stream once, so that a gap is counted and a range opened."""


@pytest.fixture(autouse=True)
def _keep_log_formatters():
    """A started Service puts its formatter on the root handlers: restore them afterwards."""
    import logging

    saved = [(h, h.formatter) for h in logging.getLogger().handlers]
    yield
    for handler, formatter in saved:
        handler.setFormatter(formatter)


def imu(counter: int, n: int = 1) -> bytes:
    idx = counter + np.arange(n)
    return messages.encode(
        messages.ImuBlock(
            device=DEV,
            t_device=idx * 0.0025,
            counter=idx,
            t_host=T0 + idx / 400.0,
            acc=np.tile([0.1, -0.2, 9.81], (n, 1)) + idx[:, None] * 1e-4,
            gyr=np.tile([0.01, 0.02, -0.03], (n, 1)),
        )
    )


def mag(counter: int) -> bytes:
    return messages.encode(
        messages.MagBlock(
            device=DEV,
            t_device=np.array([counter * 0.0025]),
            counter=np.array([counter]),
            t_host=np.array([T0 + counter / 400.0]),
            magnetic_field=np.array([[0.31, -0.12, 0.93]]),
            unit="normalised",
        )
    )


def imu_map(at: int, **changes: object) -> bytes:
    """A one-sample imu map at counter ``at`` as ``messages.encode`` lays it out, with fields
    changed."""
    body = msgpack.unpackb(imu(at))
    body.update(changes)
    return msgpack.packb(body, use_bin_type=True)


def twice_counter(counter: int) -> bytes:
    """A one-sample imu map whose ``counter`` field appears twice (msgpack keeps the last)."""
    body = msgpack.unpackb(imu(counter))
    packer = msgpack.Packer(use_bin_type=True)
    out = packer.pack_map_header(len(body) + 1)
    for name, value in body.items():
        out += packer.pack(name) + packer.pack(value)
    return out + packer.pack("counter") + packer.pack([counter])


ODD = {
    40: lambda c: (b"\xc1 not msgpack", 0, True),
    90: lambda c: (msgpack.packb({"v": 7, "type": "imu", "n": 1, "counter": [c]}), 0, True),
    130: lambda c: (imu(c, 3), 3, False),
    170: lambda c: (imu_map(c, acc=[[math.nan, 0.0, 9.8]]), 1, False),
    210: lambda c: (imu_map(c, t_host=[-1.0]), 1, False),
    250: lambda c: (imu_map(c, t_host=[int(T0) + 1]), 1, False),
    330: lambda c: (imu_map(c, counter=["x"]), 0, False),
    370: lambda c: (twice_counter(c), 1, False),
    410: lambda c: (imu(c, 1200), 1200, False),
}
"""Per loop step, a payload on the imu key the bulk reader leaves to the general path (but the
two with a negative or an integer host time), how many counters it uses, whether it is raw."""


def traffic() -> tuple[list[tuple[str, bytes]], int]:
    """A device's one-sample imu and mag/raw (on every fourth counter), poses, and on the imu
    key everything the bulk reader leaves to the general path: not msgpack, another schema
    version, blocks of several samples, a NaN, a negative and an integer host time, a counter
    that is not an integer, a field twice, a block over the wire limit; and a key that is no
    device's. Also the number of payloads recorded raw."""
    imu_key, mag_key, pose_key = keys.imu(NS, DEV), keys.mag_raw(NS, DEV), keys.pose(NS, DEV)
    odd = ODD
    sent: list[tuple[str, bytes]] = []
    raw = 0
    counter = 0
    for i in range(600):
        if i == 300:
            counter += GAP
        if i in odd:
            payload, used, is_raw = odd[i](counter)
            raw += is_raw
            sent.append((imu_key, payload))
            counter += used
        sent.append((imu_key, imu(counter)))
        counter += 1
        if i % 4 == 0:
            sent.append((mag_key, mag(4 * (i // 4))))
        if i % 50 == 0:
            sent.append((f"{NS}/other/imu", imu(i)))
            sent.append((pose_key, msgpack.packb({"v": 1, "type": "pose", "n": "two"})))
            raw += 1
    return sent, raw


def host_times(payload: bytes) -> object:
    """The ``t_host`` of a payload that is a msgpack map, else None."""
    try:
        body = msgpack.unpackb(payload)
    except Exception:
        return None
    return body.get("t_host") if isinstance(body, dict) else None


def recorder_in_process(tmp_path, name: str) -> tuple[Recorder, rotation.RecordingWriter]:
    service = Service("recorder", bus.BusSettings(namespace=NS), instance=name)
    writer = rotation.RecordingWriter(tmp_path / name)
    return Recorder(service, writer, f"{NS}/**"), writer


def recorded(folder) -> tuple[list[tuple], dict[str, list[tuple]]]:
    """(the bus payloads in file order with their schema and times, the Foxglove copies per
    topic in file order) of the one file in ``folder``."""
    (path,) = folder.glob("*.mcap")
    reader = mcap_reader.RecordingReader(path)
    payloads: list[tuple] = []
    copies: dict[str, list[tuple]] = {}
    for m in reader.messages():
        if m.message_encoding in ("msgpack", "raw"):
            payloads.append((m.topic, m.schema_name, m.data, m.log_time_ns, m.publish_time_ns))
        else:
            copies.setdefault(m.topic, []).append((m.schema_name, m.data, m.log_time_ns))
    assert reader.result.complete, reader.result.reason
    return payloads, copies


def counts(recorder: Recorder) -> dict[str, object]:
    return {
        "received": recorder.received,
        "written": recorder.written,
        "raw": recorder.raw,
        "lost": recorder.lost_total,
        "recorder_lost": recorder.recorder_lost,
        "per_key": {k: (g.lost, g.jumps) for k, g in recorder.lost_samples.items()},
        "missing": {k: v.ranges() for k, v in recorder.ledgers.items()},
        "decimated": recorder.foxglove.decimated,
        "skipped": recorder.foxglove.skipped,
    }


@pytest.mark.parametrize("size", [1000, 256, BULK_MIN + 1])
def test_a_batch_records_counts_and_copies_what_one_at_a_time_does(tmp_path, size):
    sent, raw = traffic()
    one, one_writer = recorder_in_process(tmp_path, "one")
    for k, (key, payload) in enumerate(sent):
        one.record(key, payload, 5, 1000 + k)
    one_writer.close()
    batch, batch_writer = recorder_in_process(tmp_path, "batch")
    entries = [(key, payload, 1000 + k) for k, (key, payload) in enumerate(sent)]
    for start in range(0, len(entries), size):
        batch.record_many(entries[start : start + size], 5)
    batch_writer.close()

    assert one.read_in_bulk == 0
    device_keys = (keys.imu(NS, DEV), keys.mag_raw(NS, DEV))
    in_bulk = sum(k in device_keys for k, _ in sent) - len(ODD) + 2
    if size >= len(sent):
        assert batch.read_in_bulk == in_bulk, (
            "every plain one-sample imu and mag/raw payload, and of the odd ones those with a "
            "negative or an integer host time (the others are left to the general path)"
        )
    else:
        assert 0 < batch.read_in_bulk <= in_bulk
    assert counts(batch) == counts(one)
    expected = counts(one)
    assert expected["raw"] == raw and expected["recorder_lost"] == 0
    assert expected["written"] == expected["received"] == len(sent)
    assert expected["per_key"][keys.imu(NS, DEV)] == (GAP, 0)
    assert expected["per_key"][keys.mag_raw(NS, DEV)] == (0, 0)
    assert len(expected["missing"][keys.imu(NS, DEV)]) == 1
    assert expected["decimated"] > 0

    payloads, copies = recorded(tmp_path / "batch")
    assert payloads == recorded(tmp_path / "one")[0]
    assert [(topic, data) for topic, _, data, _, _ in payloads] == sent
    (negative,) = [p for p in payloads if host_times(p[2]) == [-1.0]]
    assert negative[3] == 5, "no usable host time: the receive time is the log time"
    assert copies == recorded(tmp_path / "one")[1]
    imu_copies = copies[keys.imu(NS, DEV) + schemas.FOXGLOVE_TOPIC_SUFFIX]
    samples = sum(
        body["n"]
        for k, p in sent
        if k == keys.imu(NS, DEV) and isinstance(body := schemas.classify(p).body, dict)
    )
    assert samples // 5 < len(imu_copies) < samples // 3, "decimated from 400 Hz to 100 Hz"


def test_a_batch_that_cannot_be_written_is_counted_lost_and_not_counted_as_samples(tmp_path):
    recorder, writer = recorder_in_process(tmp_path, "closed")
    writer.close()
    recorder.record_many([(keys.imu(NS, DEV), imu(c), c) for c in (0, 1, 5, *range(6, 30))], 1)
    assert recorder.recorder_lost == 27 and recorder.written == 0 and recorder.received == 27
    assert recorder.lost_total == 0 and not recorder.ledgers
    assert recorder.read_in_bulk == 27


def test_write_many_keeps_order_across_chunks_and_files(tmp_path):
    writer = rotation.RecordingWriter(tmp_path, chunk_bytes=4096, rotate_bytes=20_000)
    schema = schemas.schema_for("imu")
    records = [(keys.imu(NS, f"d{c % 3}"), schema, imu(c), c, c, c) for c in range(2000)]
    assert writer.write_many(records) == []
    writer.close()
    assert len(writer.files) > 2 and all(f.chunks > 1 for f in writer.files[:-1])
    seen = []
    assert sorted(f.path for f in writer.files) == sorted(tmp_path.glob("*.mcap"))
    for stats in writer.files:  # in the order written (names opened in one ms take a suffix)
        reader = mcap_reader.RecordingReader(stats.path)
        seen += [(m.topic, m.data, m.log_time_ns, m.sequence) for m in reader.messages()]
        assert reader.result.complete, reader.result.reason
    assert seen == [(topic, data, log, seq) for topic, _, data, log, _, seq in records]
    assert writer.write_many(records[:3]) and writer.messages == 2000


def test_the_bus_path_reads_batches_in_bulk_and_records_every_payload(tmp_path):
    sent, raw = traffic()
    reference, reference_writer = recorder_in_process(tmp_path, "reference")
    for k, (key, payload) in enumerate(sent):
        reference.record(key, payload, k, k)
    reference_writer.close()

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    writer = rotation.RecordingWriter(tmp_path / "bus")
    with (
        Service(
            "recorder",
            bus.BusSettings(namespace=NS),
            instance="bus",
            config=bus.make_config(listen=[endpoint], connect=[]),
        ) as service,
        zenoh.open(bus.make_config(listen=[], connect=[endpoint])) as source,
    ):
        recorder = Recorder(service, writer, f"{NS}/**")
        recorder.start()
        publishers = {
            key: source.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for key in dict(sent)
        }
        for publisher in publishers.values():
            assert wait_until(lambda p=publisher: p.matching_status.matching, 10)
        for key, payload in sent:
            publishers[key].put(payload)
        assert wait_until(lambda: recorder.written == len(sent), 60), recorder.details()
        details = recorder.details()
        service.stop()
    writer.close()

    assert recorder.read_in_bulk > BULK_MIN, "the writer fell behind: batches were read in bulk"
    assert details["read_in_bulk"] == recorder.read_in_bulk
    assert recorder.recorder_lost == 0 and recorder.raw == raw
    payloads, _ = recorded(tmp_path / "bus")
    assert [(topic, data) for topic, _, data, _, _ in payloads] == sent
    kinds = [name for _, name, _, _, _ in payloads]
    assert kinds == [name for _, name, _, _, _ in recorded(tmp_path / "reference")[0]]
    imu_key = keys.imu(NS, DEV)
    assert recorder.lost_samples[imu_key].lost == reference.lost_samples[imu_key].lost == GAP
    assert recorder.ledgers[imu_key].ranges() == reference.ledgers[imu_key].ranges()
    assert recorder.lost_samples[keys.mag_raw(NS, DEV)].lost == 0
