"""Replay onto a real zenoh bus (filters, namespace, timing) and CSV export of real files."""

from __future__ import annotations

import csv
import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import free_port, magstep_command, wait_until

from common import bus, messages
from common.foxglove import FoxgloveConverter
from services.recorder import export, replay, rotation, schemas
from services.recorder.service import Recorder

T0 = 1_765_000_000.0


def imu(start: int, n: int, with_delta: bool = False) -> messages.ImuBlock:
    idx = np.arange(start, start + n)
    return messages.ImuBlock(
        device="d1",
        t_device=idx * 0.01,
        counter=idx,
        t_host=T0 + idx * 0.01,
        acc=np.stack([idx * 1.0, idx * 2.0, idx * 3.0], axis=1),
        gyr=np.tile([0.5, -0.5, 0.25], (n, 1)),
        delta_v=np.full((n, 3), 0.01) if with_delta else None,
        delta_q=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) if with_delta else None,
        status=np.full(n, 3) if with_delta else None,
    )


def calibration() -> messages.CalibrationRecord:
    return messages.CalibrationRecord(
        device="d1",
        version=3,
        created=T0,
        hard_iron=[0.1, 0.2, 0.3],
        soft_iron=[[1.0, 0.1, 0.0], [0.1, 1.0, 0.0], [0.0, 0.0, 1.0]],
        field=49.5,
        unit="uT",
        method="li-griffiths k=4",
        quality={"rms": 0.01},
        source="session",
        active=True,
    )


def write_recording(path_dir, items):
    """items: (topic, payload, publish_ns); log time as the recorder would choose it."""
    writer = rotation.RecordingWriter(path_dir)
    converter = FoxgloveConverter()
    for topic, payload, publish_ns in items:
        found = schemas.classify(payload)
        log_ns = found.log_time_ns if found.log_time_ns is not None else publish_ns
        writer.write(topic, schemas.schema_for(found.kind), payload, log_ns, publish_ns)
        for shown in converter.convert(topic, found.body) if found.body is not None else ():
            writer.write(shown.topic, shown.schema, shown.data, shown.log_time_ns, publish_ns)
    writer.close()
    return writer.files[0].path


def test_due_offsets_follow_the_rate():
    assert replay.due_offset_s(1_500_000_000, 1_000_000_000, 1.0) == pytest.approx(0.5)
    assert replay.due_offset_s(1_500_000_000, 1_000_000_000, 10.0) == pytest.approx(0.05)
    assert replay.due_offset_s(900_000_000, 1_000_000_000, 1.0) == 0.0
    assert replay.parse_rate("max") is None
    assert replay.parse_rate("4") == 4.0
    for bad in ("0", "-1", "fast", "inf", "nan"):
        with pytest.raises(ValueError, match="positive number or 'max'"):
            replay.parse_rate(bad)


def test_retarget_replaces_the_namespace_only():
    assert replay.retarget("magstep/dev/d1/imu", "lab2") == "lab2/dev/d1/imu"
    assert replay.retarget("magstep/dev/d1/imu", None) == "magstep/dev/d1/imu"


def test_replay_filters_keys_moves_namespace_and_keeps_bytes(tmp_path):
    pose = messages.PoseBlock(
        device="d1",
        t_device=np.array([0.0]),
        t_host=np.array([T0]),
        position=np.zeros((1, 3)),
        velocity=np.zeros((1, 3)),
        quaternion=np.array([[1.0, 0.0, 0.0, 0.0]]),
        heading=np.zeros(1),
        position_std=np.ones((1, 3)),
        velocity_std=np.ones((1, 3)),
        attitude_std=np.ones((1, 3)),
        heading_std=np.ones(1),
        stance=np.array([True]),
        heading_update=np.array([False]),
        mag_aided=False,
    )
    items = []
    for i in range(40):
        items.append(("magstep/dev/d1/imu", messages.encode(imu(i, 1)), 10**18 + i * 1000))
        if i % 10 == 0:
            items.append(("magstep/dev/d1/pose", messages.encode(pose), 10**18 + i * 1000 + 1))
            items.append(("magstep/dev/d1/imu", b"\x00raw\xff", 10**18 + i * 1000 + 2))
    path = write_recording(tmp_path, items)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sub_conf = bus.make_config(listen=[endpoint], connect=[])
    pub_conf = bus.make_config(listen=[], connect=[endpoint])
    with zenoh.open(sub_conf) as sub_session, zenoh.open(pub_conf) as pub_session:
        received = []
        done = threading.Event()

        def on_sample(sample):
            received.append((str(sample.key_expr), sample.payload.to_bytes()))
            if len(received) == 44:
                done.set()

        sub = sub_session.declare_subscriber("lab2/**", on_sample)
        result = replay.replay(
            pub_session, path, rate=None, key_expr="magstep/dev/*/imu", namespace="lab2"
        )
        assert wait_until(done.is_set, timeout_s=30)
        sub.undeclare()
    expected = [("lab2/dev/d1/imu", p) for t, p, _ in items if t.endswith("/imu")]
    assert received == expected
    assert result.sent == 44 and result.per_key == {"lab2/dev/d1/imu": 44} and result.complete


def test_replay_paced_at_twice_real_time_sends_everything_in_order(tmp_path):
    items = [
        ("magstep/dev/d1/imu", messages.encode(imu(i, 1)), 10**18 + i * 10_000_000)
        for i in range(10)
    ]
    path = write_recording(tmp_path, items)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        zenoh.open(bus.make_config(listen=[endpoint], connect=[])) as sub_session,
        zenoh.open(bus.make_config(listen=[], connect=[endpoint])) as pub_session,
    ):
        received = []
        sub = sub_session.declare_subscriber(
            "magstep/**", lambda s: received.append(s.payload.to_bytes())
        )
        result = replay.replay(pub_session, path, rate=2.0)
        assert wait_until(lambda: len(received) == 10, timeout_s=30)
        sub.undeclare()
    assert received == [p for _, p, _ in items] and result.sent == 10


def test_a_replay_declares_its_devices_and_answers_backfill_as_it_goes(tmp_path):
    """While a replay runs, its imu key carries the device's presence token and its backfill
    queryable answers with the payloads replayed so far, byte for byte (one that does not decode
    is replayed but never answered); both go when the replay ends."""
    from common import backfill

    items = [("magstep/dev/d1/imu", messages.encode(imu(i, 2)), 10**18 + i * 10_000_000)
             for i in range(0, 100, 2)]  # fmt: skip
    items.insert(5, ("magstep/dev/d1/imu", b"\x00raw\xff", 10**18 + 45_000_000))
    path = write_recording(tmp_path, items)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    selector = f"{backfill.backfill_key('magstep/dev/d1/imu')}?{backfill.range_parameters(3, 6)}"
    none = zenoh.ConsolidationMode.NONE
    with (
        zenoh.open(bus.make_config(listen=[endpoint], connect=[])) as asker,
        zenoh.open(bus.make_config(listen=[], connect=[endpoint])) as source,
    ):
        asker.declare_subscriber("magstep/**", lambda s: None)
        done = threading.Event()
        thread = threading.Thread(
            target=lambda: (replay.replay(source, path, rate=1.0), done.set())
        )
        thread.start()
        try:
            time.sleep(0.4)
            present = [str(r.ok.key_expr) for r in asker.liveliness().get("magstep/**", timeout=2)
                       if r.ok is not None]  # fmt: skip
            replies = list(asker.get(selector, timeout=5, consolidation=none))
        finally:
            thread.join(30)
        assert done.is_set()
        after = list(asker.get(selector, timeout=1, consolidation=none))
        gone = list(asker.liveliness().get("magstep/**", timeout=1))
    assert present == ["magstep/dev/d1/imu"]
    assert [r.ok.payload.to_bytes() for r in replies] == [items[1][1], items[2][1], items[3][1]]
    assert not after and not [r for r in gone if r.ok is not None]


def test_replay_of_a_truncated_file_sends_its_complete_chunks(tmp_path):
    writer = rotation.RecordingWriter(tmp_path / "rec", chunk_bytes=1000)
    payloads = [messages.encode(imu(i, 1)) for i in range(100)]
    for i, p in enumerate(payloads):
        writer.write("magstep/dev/d1/imu", schemas.schema_for("imu"), p, i, i)
    cut = writer.current_path.read_bytes()
    writer.close()
    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(cut[: len(cut) - 10])
    reader, selected = replay.bus_messages(truncated)
    got = [m.data for m in selected]
    assert got and got == payloads[: len(got)]
    assert not reader.result.complete


def test_export_of_a_truncated_file_writes_the_rows_of_its_complete_chunks(tmp_path):
    writer = rotation.RecordingWriter(tmp_path / "rec", chunk_bytes=1000)
    for i in range(100):
        writer.write(
            "magstep/dev/d1/imu", schemas.schema_for("imu"), messages.encode(imu(i, 1)), i, i
        )
    whole = writer.current_path.read_bytes()
    writer.close()
    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(whole[: len(whole) // 2])
    result = export.export_csv(truncated, tmp_path / "csv", progress=False)
    assert not result.complete
    (rows,) = result.files.values()
    assert 0 < rows < 100 and rows == result.messages
    with open(tmp_path / "csv" / "magstep.dev.d1.imu.csv") as f:
        assert [int(r["counter"]) for r in csv.DictReader(f)] == list(range(rows))


def test_export_writes_one_csv_per_key_with_expanded_columns(tmp_path):
    status = messages.Status(
        service="calibration",
        instance="a",
        host="h",
        pid=1,
        started=T0,
        uptime_s=2.0,
        counters={"received": 3},
    )
    items = [
        ("magstep/dev/d1/imu", messages.encode(imu(0, 3)), 11),
        ("magstep/dev/d1/imu", messages.encode(imu(3, 2, with_delta=True)), 12),
        ("magstep/dev/d1/imu", b"\x00garbage", 13),
        ("magstep/dev/d1/calibration", messages.encode(calibration()), 14),
        ("magstep/dev/d1/imu", messages.encode(status), 15),
    ]
    path = write_recording(tmp_path / "rec", items)
    out = tmp_path / "csv"
    result = export.export_csv(path, out, progress=False)
    assert {p.name: n for p, n in result.files.items()} == {
        "magstep.dev.d1.imu.csv": 5,
        "magstep.dev.d1.imu.raw.csv": 1,
        "magstep.dev.d1.imu.status.csv": 1,
        "magstep.dev.d1.calibration.csv": 1,
    }
    with open(out / "magstep.dev.d1.imu.csv") as f:
        table = list(csv.DictReader(f))
    assert list(table[0])[:9] == [
        "log_time_ns",
        "publish_time_ns",
        "device",
        "t_device",
        "counter",
        "t_host",
        "acc_x",
        "acc_y",
        "acc_z",
    ]
    assert "delta_q_3" in table[0] and "gyr_z" in table[0]
    assert [int(r["counter"]) for r in table] == [0, 1, 2, 3, 4]
    assert [float(r["acc_z"]) for r in table] == [0.0, 3.0, 6.0, 9.0, 12.0]
    assert [r["delta_q_0"] for r in table] == ["", "", "", "1.0", "1.0"]
    assert {r["log_time_ns"] for r in table[:3]} == {str(int(round(T0 * 1e9)))}
    assert {r["publish_time_ns"] for r in table[3:]} == {"12"}
    with open(out / "magstep.dev.d1.imu.raw.csv") as f:
        (raw,) = list(csv.DictReader(f))
    assert bytes.fromhex(raw["payload_hex"]) == b"\x00garbage" and raw["reason"]
    with open(out / "magstep.dev.d1.calibration.csv") as f:
        (cal,) = list(csv.DictReader(f))
    assert float(cal["soft_iron_0_1"]) == 0.1 and float(cal["hard_iron_z"]) == 0.3
    assert cal["quality"] == '{"rms": 0.01}' and cal["active"] == "1"


def test_export_command_prints_the_files(tmp_path):
    import subprocess

    path = write_recording(
        tmp_path / "rec", [("magstep/dev/d1/imu", messages.encode(imu(0, 4)), 1)]
    )
    result = subprocess.run(
        magstep_command("export", str(path), "--csv", str(tmp_path / "o")),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert "magstep.dev.d1.imu.csv: 4 rows" in result.stdout


def test_recorder_counts_what_it_could_not_write_and_keeps_going(tmp_path):
    from services.runtime import Service

    service = Service("recorder", bus.BusSettings(namespace="t"), instance="x")
    writer = rotation.RecordingWriter(tmp_path)
    recorder = Recorder(service, writer, "t/**")
    recorder.record("t/dev/d1/imu", messages.encode(imu(0, 1)), 1, 1)
    writer.close()
    recorder.record("t/dev/d1/imu", messages.encode(imu(1, 1)), 2, 2)
    recorder.record("t/dev/d1/imu", b"\xc1", 3, 3)
    assert recorder.recorder_lost == 2
    recorder.publish_counters()
    assert service.counters() == {"received": 3, "written": 1, "recorder_lost": 2}
    assert recorder.details()["recorder_lost"] == 2
