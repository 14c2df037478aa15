"""The recorder and replay as separate processes on loopback zenoh, against real MCAP files."""

from __future__ import annotations

import json
import os
import signal
import subprocess

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import free_port, magstep_command, start_magstep, status_answer, wait_until
from mcap.reader import make_reader

from common import bus, keys, messages
from common.io import mcap_reader
from services.recorder import rotation, schemas

pytestmark = pytest.mark.e2e

NS = "rectest"
DEV = "d1"
T0 = 1_765_000_000.0


def imu_block(start: int, n: int) -> bytes:
    idx = np.arange(start, start + n)
    return messages.encode(
        messages.ImuBlock(
            device=DEV,
            t_device=idx * 0.01,
            counter=idx,
            t_host=T0 + idx * 0.01,
            acc=np.tile([0.1, -0.2, 9.81], (n, 1)) + idx[:, None] * 1e-3,
            gyr=np.tile([0.01, 0.02, -0.03], (n, 1)),
        )
    )


def mag_block(counter: int) -> bytes:
    return messages.encode(
        messages.MagBlock(
            device=DEV,
            t_device=np.array([counter * 0.01]),
            counter=np.array([counter]),
            t_host=np.array([T0 + counter * 0.01]),
            magnetic_field=np.array([[0.31, -0.12, 0.93]]),
            unit="normalised",
        )
    )


def pose_block(i: int, n: int = 2) -> bytes:
    return messages.encode(
        messages.PoseBlock(
            device=DEV,
            t_device=(i + np.arange(n)) * 0.01,
            t_host=T0 + (i + np.arange(n)) * 0.01,
            position=np.tile([1.0 * i, 2.0, 0.0], (n, 1)),
            velocity=np.zeros((n, 3)),
            quaternion=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
            heading=np.zeros(n),
            position_std=np.full((n, 3), 0.1),
            velocity_std=np.full((n, 3), 0.01),
            attitude_std=np.full((n, 3), 0.001),
            heading_std=np.full(n, 0.05),
            stance=np.array([True, False][:n]),
            heading_update=np.zeros(n, dtype=bool),
            mag_aided=True,
        )
    )


MALFORMED = [
    b"\xc1 not msgpack at all",
    b"",
    msgpack.packb([1, 2, 3]),
    msgpack.packb({"v": 7, "type": "imu", "n": 1}),
    msgpack.packb({"v": 1, "type": "imu", "n": -3, "t_host": [1.0]}),
]


def traffic() -> list[tuple[str, bytes]]:
    """A session's worth of messages: imu with a 5-sample counter gap, mag on every fourth
    counter (a magnetometer at a quarter of the packet rate: no loss), poses, bad payloads."""
    imu_key, mag_key, pose_key = keys.imu(NS, DEV), keys.mag_raw(NS, DEV), keys.pose(NS, DEV)
    sent = []
    counter = 0
    for i in range(120):
        if i == 60:
            counter += 5
        sent.append((imu_key, imu_block(counter, 1 + i % 3)))
        counter += 1 + i % 3
        sent.append((mag_key, mag_block(4 * i)))
        if i % 10 == 0:
            sent.append((pose_key, pose_block(i)))
        if i % 25 == 7:
            sent.append((imu_key, MALFORMED[(i // 25) % len(MALFORMED)]))
    return sent


def bus_config(endpoint: str) -> zenoh.Config:
    return bus.make_config(connect=[endpoint], listen=["tcp/127.0.0.1:0"])


def recorder_status(session: zenoh.Session, instance: str) -> messages.Status | None:
    return status_answer(session, keys.status(NS, "recorder", instance), 2.0)


def start_recorder(tmp_path, endpoint: str, name: str, *extra: str) -> subprocess.Popen:
    return start_magstep(
        "record",
        "--out",
        str(tmp_path / name),
        "--namespace",
        NS,
        "--connect",
        endpoint,
        "--instance",
        name,
        *extra,
        log_path=tmp_path / f"{name}.log",
    )


def wait_written(session: zenoh.Session, instance: str, count: int) -> messages.Status:
    status = wait_until(
        lambda: (
            (s := recorder_status(session, instance)) is not None
            and s.counters.get("written", 0) >= count
            and s
        ),
        timeout_s=60,
    )
    assert status, f"recorder {instance} did not write {count} messages"
    return status


def stop(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGTERM)
    return proc.wait(timeout=30)


def bus_payloads(path) -> list[tuple[str, bytes]]:
    reader = mcap_reader.RecordingReader(path)
    out = [(m.topic, m.data) for m in reader.messages() if m.message_encoding in ("msgpack", "raw")]
    assert reader.result.complete, f"{path} is not a complete recording: {reader.result.reason}"
    return out


def only_file(folder) -> os.PathLike:
    files = sorted(folder.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


@pytest.fixture
def router(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_magstep(
        "router", "--listen", endpoint, "--namespace", NS, log_path=tmp_path / "router.log"
    )
    try:
        yield endpoint
    finally:
        proc.kill()
        proc.wait(timeout=10)


def wait_matching(publisher: zenoh.Publisher) -> None:
    assert wait_until(lambda: publisher.matching_status.matching, timeout_s=30), "no subscriber"


def test_record_replay_record_gives_identical_payloads_in_order(tmp_path, router):
    sent = traffic()
    first = start_recorder(tmp_path, router, "first")
    procs = [first]
    try:
        with zenoh.open(bus_config(router)) as session:
            assert wait_until(lambda: recorder_status(session, "first"), 30)
            publishers = {}
            for key, _ in sent:
                if key not in publishers:
                    publishers[key] = session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.BLOCK
                    )
                    wait_matching(publishers[key])
            for key, payload in sent:
                publishers[key].put(payload)
            status = wait_written(session, "first", len(sent))
            assert status.counters.get("recorder_lost", 0) == 0
            assert status.counters["raw"] == sum(p in MALFORMED for _, p in sent)
            assert status.counters["lost_samples"] == 5
            details = status.details
            imu_key = keys.imu(NS, DEV)
            assert details["keys"][imu_key]["lost_samples"] == 5
            assert details["keys"][keys.mag_raw(NS, DEV)]["lost_samples"] == 0
            assert keys.mag_raw(NS, DEV) not in details["missing"]
            assert details["keys"][imu_key]["messages"] == sum(k == imu_key for k, _ in sent)
            assert details["keys"][imu_key]["bytes"] == sum(len(p) for k, p in sent if k == imu_key)
            assert details["current_file"].endswith(".mcap")
            assert first.poll() is None, "recorder died"
            assert stop(first) == 0

            recorded = only_file(tmp_path / "first")
            assert bus_payloads(recorded) == sent
            kept_raw = [
                (m.topic, m.data)
                for m in mcap_reader.RecordingReader(recorded).messages()
                if m.schema_name == "magstep.raw"
            ]
            assert kept_raw == [(k, p) for k, p in sent if p in MALFORMED]

            second = start_recorder(tmp_path, router, "second")
            procs.append(second)
            assert wait_until(lambda: recorder_status(session, "second"), 30)
            replay = subprocess.run(
                magstep_command("replay", str(recorded), "--rate", "max", "--connect", router),
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert replay.returncode == 0, replay.stderr
            assert f"replayed {len(sent)} messages on 3 keys" in replay.stdout
            wait_written(session, "second", len(sent))
            assert stop(second) == 0
        assert bus_payloads(only_file(tmp_path / "second")) == sent
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)

    with open(recorded, "rb") as f:
        summary = make_reader(f).get_summary()
    pose_topic = keys.pose(NS, DEV) + schemas.FOXGLOVE_TOPIC_SUFFIX
    foxglove = [c for c in summary.channels.values() if c.topic == pose_topic]
    assert len(foxglove) == 1 and foxglove[0].message_encoding == "json"
    assert summary.schemas[foxglove[0].schema_id].name == "foxglove.PoseInFrame"
    assert summary.statistics.channel_message_counts[foxglove[0].id] == 2 * sum(
        k == keys.pose(NS, DEV) for k, _ in sent
    )
    with open(recorded, "rb") as f:
        poses = [
            json.loads(m.data)
            for _, c, m in make_reader(f).iter_messages(topics=[pose_topic], log_time_order=False)
        ]
    assert poses[1]["pose"]["position"] == {"x": 0.0, "y": 2.0, "z": 0.0}
    assert poses[2]["pose"]["position"]["x"] == 10.0


def test_sigkill_then_recover_keeps_everything_in_closed_chunks(tmp_path, router):
    recorder = start_recorder(
        tmp_path, router, "killed", "--chunk-seconds", "0.3", "--keys", f"{NS}/dev/*/imu"
    )
    try:
        with zenoh.open(bus_config(router)) as session:
            assert wait_until(lambda: recorder_status(session, "killed"), 30)
            key = keys.imu(NS, DEV)
            pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            wait_matching(pub)
            other = session.declare_publisher(keys.mag_raw(NS, DEV))
            other.put(mag_block(0))
            sent = [imu_block(i, 1) for i in range(3000)]
            for payload in sent[:2000]:
                pub.put(payload)
            closed = wait_until(
                lambda: (
                    (s := recorder_status(session, "killed")) is not None
                    and s.details["messages_in_closed_chunks"] >= 2 * 2000  # and their Foxglove
                    and s
                ),
                timeout_s=60,
            )
            assert closed, "the first 2000 messages never reached a closed chunk"
            path = closed.details["current_file"]
            for payload in sent[2000:]:
                pub.put(payload)
            os.killpg(recorder.pid, signal.SIGKILL)
            recorder.wait(timeout=10)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait(timeout=10)

    truncated = mcap_reader.RecordingReader(path)
    kept = [m.data for m in truncated.messages() if m.message_encoding == "msgpack"]
    channels = truncated.result.channels.values()
    assert {c.topic for c in channels if c.message_encoding == "msgpack"} == {keys.imu(NS, DEV)}
    assert not truncated.result.complete
    out = tmp_path / "recovered.mcap"
    result = subprocess.run(
        magstep_command("record", "recover", path, "--output", str(out)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        everything = list(reader.iter_messages(log_time_order=False))
    recovered = [m.data for _, c, m in everything if c.message_encoding == "msgpack"]
    assert summary is not None and summary.chunk_indexes
    assert summary.statistics.message_count == len(everything)
    assert len(recovered) >= 2000
    assert recovered == sent[: len(recovered)]
    assert recovered == kept


def test_record_refuses_bad_arguments(tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    for args, expected in (
        (["record"], "--out DIR is required"),
        (["record", "--out", str(a_file)], f"--out {a_file}: cannot make the folder"),
        (["record", "--out", str(a_file / "sub")], f"--out {a_file / 'sub'}: cannot make the"),
        (["record", "--out", str(tmp_path), "--namespace", "bad/ns"], "slash"),
        (
            ["record", "--out", str(tmp_path), "--keys", "a//b"],
            "magstep record: --keys 'a//b' is not a key expression: Invalid Key Expr",
        ),
        (["record", "--out", str(tmp_path), "--chunk-bytes", "0"], "must be positive, got 0"),
        (["record", "--out", str(tmp_path), "--rotate-seconds", "-1"], "must be positive, got -1"),
        (["replay", str(tmp_path / "x.mcap"), "--rate", "fast"], "positive number or 'max'"),
        (["record", "recover", str(tmp_path / "missing.mcap")], "no such file"),
        (["replay", str(tmp_path / "missing.mcap")], "no such file"),
        (["export", str(tmp_path / "missing.mcap"), "--csv", str(tmp_path)], "no such file"),
    ):
        result = subprocess.run(magstep_command(*args), capture_output=True, text=True, timeout=60)
        assert result.returncode == 2, (args, result.stderr)
        assert expected in result.stderr, (args, result.stderr)
    with rotation.RecordingWriter(tmp_path / "rec") as writer:
        writer.write(keys.imu(NS, DEV), schemas.schema_for("imu"), imu_block(0, 1), 1, 1)
        recording = writer.current_path
    result = subprocess.run(
        magstep_command("replay", str(recording), "--keys", "a//b"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2, result.stderr
    assert "magstep replay: --keys 'a//b' is not a key expression" in result.stderr, result.stderr
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello")
    for args in (
        ["record", "recover", str(not_mcap)],
        ["replay", str(not_mcap)],
        ["export", str(not_mcap), "--csv", str(tmp_path / "csv")],
    ):
        result = subprocess.run(magstep_command(*args), capture_output=True, text=True, timeout=60)
        assert result.returncode == 2, (args, result.stderr)
        assert "not an MCAP file" in result.stderr, (args, result.stderr)
