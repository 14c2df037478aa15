"""Foxglove: the conversion, a recording's Foxglove channels read back with the `mcap` reader and
decoded by their declared encodings, and the live server to a WebSocket client."""

from __future__ import annotations

import asyncio
import json
import math
import struct
import threading

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import (
    free_port,
    start_magstep,
    status_answer,
    status_answers,
    stop_process,
    wait_until,
)
from mcap.reader import make_reader

from common import bus, keys, messages
from common.foxglove import SCHEMAS, TOPIC_SUFFIX, FoxgloveConverter

NS = "foxtest"
DEV = "fx1"
T0 = 1_765_000_000.0


def walk_poses(start: int, n: int, rate_hz: float = 100.0, speed_m_s: float = 1.2) -> bytes:
    """n poses of a walk east at speed_m_s, heading 30°, from sample ``start``; stance on every
    50th sample, a heading update on every 100th."""
    k = start + np.arange(n)
    t = k / rate_hz
    yaw = math.radians(30.0)
    quaternion = np.tile([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], (n, 1))
    return messages.encode(
        messages.PoseBlock(
            device=DEV,
            t_device=t,
            t_host=T0 + t,
            position=np.column_stack([speed_m_s * t, 0.5 * np.ones(n), np.zeros(n)]),
            velocity=np.tile([speed_m_s, 0.0, 0.0], (n, 1)),
            quaternion=quaternion,
            heading=np.full(n, yaw),
            position_std=np.full((n, 3), 0.3),
            velocity_std=np.full((n, 3), 0.01),
            attitude_std=np.full((n, 3), 0.002),
            heading_std=np.full(n, math.radians(2.0)),
            stance=k % 50 == 0,
            heading_update=k % 100 == 0,
            mag_aided=True,
        )
    )


def sensor_blocks(start: int, n: int) -> dict[str, bytes]:
    """imu, mag/raw and mag/corrected blocks of n samples from counter ``start``."""
    k = start + np.arange(n)
    t = k / 100.0
    head = {"device": DEV, "t_device": t, "counter": k, "t_host": T0 + t}
    raw = np.column_stack([0.3 + 0.01 * np.sin(t), -0.1 * np.ones(n), 0.9 * np.ones(n)])
    return {
        "imu": messages.encode(
            messages.ImuBlock(
                **head, acc=np.tile([0.0, 0.0, 9.81], (n, 1)), gyr=np.tile([0.0, 0.0, 0.1], (n, 1))
            )
        ),
        "mag/raw": messages.encode(
            messages.MagBlock(**head, magnetic_field=raw, unit="normalised")
        ),
        "mag/corrected": messages.encode(
            messages.MagBlock(
                **head,
                magnetic_field=np.tile([30.0, 0.0, -40.0], (n, 1)),
                unit="uT",
                calibration_version=3,
            )
        ),
    }


def calibration_record() -> bytes:
    return messages.encode(
        messages.CalibrationRecord(
            device=DEV,
            version=3,
            created=T0,
            hard_iron=[0.1, -0.2, 0.05],
            soft_iron=[[1.0, 0.0, 0.0], [0.0, 1.1, 0.0], [0.0, 0.0, 0.9]],
            field=50.0,
            unit="uT",
            method="ml",
            quality={"magnitude_spread_percent": 1.25, "coverage": 0.8, "nan_example": math.nan},
            source="session",
            active=True,
        )
    )


def check_json_schema(value, schema: dict, path: str = "$") -> None:
    """Assert ``value`` follows the subset of JSON schema the channels use (type, properties,
    items); every property a message carries must be declared."""
    kinds = schema.get("type")
    if kinds is not None:
        allowed = kinds if isinstance(kinds, list) else [kinds]
        python = {
            "object": dict,
            "array": list,
            "string": str,
            "boolean": bool,
            "integer": int,
            "number": (int, float),
            "null": type(None),
        }
        ok = any(
            isinstance(value, python[k]) and not (k in ("integer", "number") and value is True)
            for k in allowed
        )
        assert ok, f"{path}: {value!r} is not {allowed}"
    if isinstance(value, dict) and "properties" in schema:
        extra = set(value) - set(schema["properties"])
        assert not extra, f"{path}: undeclared fields {extra}"
        for name, item in value.items():
            check_json_schema(item, schema["properties"][name], f"{path}.{name}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            check_json_schema(item, schema["items"], f"{path}[{i}]")


# conversion ------------------------------------------------------------------------------------


def test_pose_becomes_pose_in_frame_transform_state_and_a_joined_track():
    converter = FoxgloveConverter()
    key = keys.pose(NS, DEV)
    first = converter.convert(key, msgpack.unpackb(walk_poses(0, 3)))
    second = converter.convert(key, msgpack.unpackb(walk_poses(3, 2)))
    topics = [m.topic for m in first]
    assert topics.count(key + TOPIC_SUFFIX) == 3
    assert topics.count(key + TOPIC_SUFFIX + "/tf") == 3
    assert topics.count(key + TOPIC_SUFFIX + "/state") == 3
    assert topics.count(key + TOPIC_SUFFIX + "/track") == 1
    pose = json.loads(first[0].data)
    half = math.radians(15.0)
    assert pose["pose"]["orientation"] == pytest.approx(
        {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}
    )
    assert pose["frame_id"] == "enu" and pose["timestamp"] == {"sec": int(T0), "nsec": 0}
    assert first[0].log_time_ns == int(T0) * 10**9
    state = json.loads(next(m.data for m in first if m.topic.endswith("/state")))
    assert state["heading_deg"] == pytest.approx(30.0) and state["stance"] == 1
    assert state["heading_update"] == 1 and state["position_std_m"] == pytest.approx(0.3 * 2**0.5)
    tracks = [json.loads(m.data) for m in first + second if m.topic.endswith("/track")]
    (a,), (b,) = (t["entities"] for t in tracks)
    assert a["id"] != b["id"] and len(a["lines"][0]["points"]) == 3
    assert b["lines"][0]["points"][0] == a["lines"][0]["points"][-1], "segments must join"
    assert len(b["lines"][0]["points"]) == 3


def test_sensor_samples_carry_their_norms_and_the_calibration_its_spread():
    converter = FoxgloveConverter()
    blocks = sensor_blocks(10, 4)
    imu = converter.convert(keys.imu(NS, DEV), msgpack.unpackb(blocks["imu"]))
    corrected = converter.convert(
        keys.mag_corrected(NS, DEV), msgpack.unpackb(blocks["mag/corrected"])
    )
    assert len(imu) == 4 and len(corrected) == 4
    sample = json.loads(imu[0].data)
    assert sample["counter"] == 10 and sample["acc_norm_m_s2"] == pytest.approx(9.81)
    mag = json.loads(corrected[-1].data)
    assert mag["norm"] == pytest.approx(50.0) and mag["calibration_version"] == 3
    (cal,) = converter.convert(keys.calibration(NS, DEV), msgpack.unpackb(calibration_record()))
    fit = json.loads(cal.data)
    assert fit["spread_percent"] == 1.25 and fit["quality"]["nan_example"] is None
    assert cal.topic == keys.calibration(NS, DEV) + TOPIC_SUFFIX


def test_sensor_copies_are_decimated_by_host_time_and_restart_when_time_goes_back():
    converter = FoxgloveConverter(sensor_max_rate_hz=100.0)
    key = keys.imu(NS, DEV)
    body = msgpack.unpackb(sensor_blocks(0, 40)["imu"])
    body["t_host"] = [T0 + k / 400 for k in range(40)]
    kept = [json.loads(m.data)["counter"] for m in converter.convert(key, body)]
    assert kept == list(range(0, 40, 4)) and converter.decimated == 30
    again = [json.loads(m.data)["counter"] for m in converter.convert(key, body)]
    assert again == kept, "a replay from the start (time going back) is converted again"
    other = converter.convert(
        keys.mag_raw(NS, DEV), msgpack.unpackb(sensor_blocks(0, 3)["mag/raw"])
    )
    assert len(other) == 3, "each key has its own rate"
    poses = converter.convert(keys.pose(NS, DEV), msgpack.unpackb(walk_poses(0, 8, rate_hz=400.0)))
    assert len(poses) == 8 * 3 + 1, "poses are never decimated"


def test_bad_samples_are_left_out_and_counted_never_raised():
    converter = FoxgloveConverter()
    body = msgpack.unpackb(sensor_blocks(0, 3)["imu"])
    body["acc"][1] = ["x", 0, 0]
    body["gyr"][2] = [math.nan, 0.0, 0.0]
    out = converter.convert(keys.imu(NS, DEV), body)
    assert len(out) == 1 and converter.skipped == 2
    assert converter.convert(keys.imu(NS, DEV), {"type": "imu", "n": "many"}) == []
    assert converter.convert(keys.pose(NS, DEV), {"type": "pose", "n": 2}) == []
    assert converter.convert(keys.calibration(NS, DEV), {"type": "calibration"}) == []
    assert converter.skipped == 2 + 1 + 2 + 1
    assert converter.convert("x", {"type": "status"}) == []


@pytest.mark.parametrize("bad", [math.inf, -math.inf, -1.0, math.nan, 1e300, 2.0e10])
def test_a_host_time_that_is_no_time_since_the_epoch_leaves_its_sample_out(bad):
    """Foxglove times and MCAP log times are unsigned 64-bit ns: a sample whose host time is
    infinite, NaN, before the epoch or past 2**64 ns is left out and counted (it raised, or gave
    a log time the file could not take); its neighbours keep theirs."""
    converter = FoxgloveConverter()
    body = msgpack.unpackb(sensor_blocks(0, 3)["imu"])
    good = list(body["t_host"])
    body["t_host"][0] = bad
    out = converter.convert(keys.imu(NS, DEV), body)
    assert converter.skipped == 1
    assert [m.log_time_ns for m in out] == [round(t * 1e9) for t in good[1:]]
    poses = msgpack.unpackb(walk_poses(0, 3, rate_hz=400.0))
    good = list(poses["t_host"][:-1])
    poses["t_host"][-1] = bad
    out = converter.convert(keys.pose(NS, DEV), poses)
    assert converter.skipped == 1 + 2, "the last pose and the track stamped with its time"
    assert sorted({m.log_time_ns for m in out}) == [round(t * 1e9) for t in good]
    assert not any(m.topic.endswith("/track") for m in out)


# recording ------------------------------------------------------------------------------------


@pytest.mark.e2e
def test_a_recordings_foxglove_channels_decode_by_their_declared_encodings(
    tmp_path, router_endpoint
):
    recorder = start_magstep(
        "record", "--out", str(tmp_path / "rec"), "--namespace", NS,
        "--connect", router_endpoint, "--instance", "foxrec", log_path=tmp_path / "rec.log",
    )  # fmt: skip
    conf = bus.make_config(connect=[router_endpoint], listen=["tcp/127.0.0.1:0"])
    try:
        with zenoh.open(conf) as session:
            assert wait_until(
                lambda: any(
                    r.ok is not None
                    for r in session.get(keys.status(NS, "recorder", "foxrec"), timeout=1.0)
                ),
                60,
            ), (tmp_path / "rec.log").read_text()
            publishers = {
                stream: session.declare_publisher(
                    keys.device_key(NS, DEV, stream),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                for stream in ("imu", "mag/raw", "mag/corrected", "pose", "calibration")
            }
            assert wait_until(
                lambda: all(p.matching_status.matching for p in publishers.values()), 30, 0.05
            ), "the recorder's subscription did not reach the publishers"
            for i in range(20):
                for stream, payload in sensor_blocks(5 * i, 5).items():
                    publishers[stream].put(payload)
                publishers["pose"].put(walk_poses(5 * i, 5))
            publishers["calibration"].put(calibration_record())
            publishers["imu"].put(b"\xc1 not msgpack")
            sent = 20 * 4 + 2

            def written() -> bool:
                status = status_answer(session, keys.status(NS, "recorder", "foxrec"), 1.0)
                return status is not None and status.counters.get("written", 0) >= sent

            assert wait_until(written, 30), (tmp_path / "rec.log").read_text()
    finally:
        stop_process(recorder)
    (path,) = (tmp_path / "rec").glob("*.mcap")
    seen: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "msgpack" or channel.message_encoding == "raw":
                continue
            assert channel.message_encoding == "json", channel
            assert schema.encoding == "jsonschema" and schema.name in SCHEMAS
            body = json.loads(message.data)
            check_json_schema(body, json.loads(schema.data), channel.topic)
            stamp = body.get("timestamp") or body["entities"][0]["timestamp"]
            assert message.log_time == stamp["sec"] * 10**9 + stamp["nsec"]
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    base = f"{NS}/dev/{DEV}"
    assert seen == {
        f"{base}/imu/foxglove": 100,
        f"{base}/mag/raw/foxglove": 100,
        f"{base}/mag/corrected/foxglove": 100,
        f"{base}/pose/foxglove": 100,
        f"{base}/pose/foxglove/tf": 100,
        f"{base}/pose/foxglove/state": 100,
        f"{base}/pose/foxglove/track": 20,
        f"{base}/calibration/foxglove": 1,
    }


# live server -----------------------------------------------------------------------------------


@pytest.mark.e2e
def test_the_live_server_sends_poses_to_a_websocket_client(tmp_path, router_endpoint):
    import websockets

    port = free_port()
    server = start_magstep(
        "foxglove", "--namespace", NS, "--connect", router_endpoint,
        "--listen", f"127.0.0.1:{port}", log_path=tmp_path / "foxglove.log",
    )  # fmt: skip
    stop = threading.Event()
    conf = bus.make_config(connect=[router_endpoint], listen=["tcp/127.0.0.1:0"])
    session = zenoh.open(conf)

    def publish() -> None:
        pub = session.declare_publisher(keys.pose(NS, DEV))
        # Sent before the server's subscription reaches this session, a payload goes nowhere.
        wait_until(lambda: pub.matching_status.matching or stop.is_set(), 30, 0.05)
        for payload in MALFORMED:
            pub.put(payload)
        imu = session.declare_publisher(keys.imu(NS, DEV))
        imu.put(sensor_blocks(0, 5)["imu"])
        imu.put(sensor_blocks(4, 1)["imu"])  # decimated away: nothing sent, nothing wrong
        i = 0
        while not stop.wait(0.05):
            pub.put(walk_poses(i, 2))
            i += 2

    async def receive_poses() -> list[dict]:
        uri = f"ws://127.0.0.1:{port}/"
        async with websockets.connect(uri, subprotocols=["foxglove.sdk.v1"]) as ws:
            pose_topic = keys.pose(NS, DEV) + TOPIC_SUFFIX
            channel_id = None
            poses = []
            while len(poses) < 5:
                frame = await asyncio.wait_for(ws.recv(), 30)
                if isinstance(frame, str):
                    op = json.loads(frame)
                    for channel in op.get("channels", []) if op["op"] == "advertise" else []:
                        if channel["topic"] == pose_topic:
                            assert channel["schemaName"] == "foxglove.PoseInFrame"
                            assert channel["encoding"] == "json"
                            channel_id = channel["id"]
                            request = {"id": 7, "channelId": channel_id}
                            await ws.send(
                                json.dumps({"op": "subscribe", "subscriptions": [request]})
                            )
                    continue
                opcode, subscription, log_time = struct.unpack_from("<BIQ", frame)
                if opcode == 1 and subscription == 7:
                    poses.append({"log_time": log_time, **json.loads(frame[13:])})
            return poses

    publisher = threading.Thread(target=publish, daemon=True)
    try:
        assert wait_until(lambda: _port_open(port), 60), (tmp_path / "foxglove.log").read_text()
        publisher.start()
        poses = asyncio.run(receive_poses())

        def counted():
            for answer in status_answers(session, f"{NS}/status/foxglove/*", 5.0):
                if answer.counters.get("rejected", 0) >= len(MALFORMED):
                    return answer
            return None

        status = wait_until(counted, 20, 0.5)
    finally:
        stop.set()
        publisher.join(5)
        session.close()
        stop_process(server)
    for pose in poses:
        assert pose["frame_id"] == "enu"
        assert pose["pose"]["position"]["y"] == 0.5
        assert pose["log_time"] == pose["timestamp"]["sec"] * 10**9 + pose["timestamp"]["nsec"]
    xs = [p["pose"]["position"]["x"] for p in poses]
    assert xs == sorted(xs) and xs[-1] > xs[0]
    assert status is not None, "the malformed payloads were not counted as rejected"
    assert status.counters["rejected"] == len(MALFORMED)
    assert status.details["channels"] == 5, "pose, tf, state, track and imu"
    assert status.details["declared_keys"] == 2, "the pose and imu keys forwarded"


MALFORMED = [
    b"\xc1 not msgpack",
    msgpack.packb([1, 2]),
    msgpack.packb({"v": 1, "type": "pose", "n": 1, "t_host": ["late"]}),
]


def _port_open(port: int) -> bool:
    import socket

    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def test_foxglove_refuses_a_bad_listen_address():
    from conftest import run_magstep

    result = run_magstep("foxglove", "--listen", "nowhere")
    assert result.returncode == 2 and "expected HOST:PORT" in result.stderr


def _message_paths(node) -> list[str]:
    if isinstance(node, dict):
        found = [node["value"]] if isinstance(node.get("value"), str) else []
        return found + [p for v in node.values() for p in _message_paths(v)]
    if isinstance(node, list):
        return [p for v in node for p in _message_paths(v)]
    return []


def test_the_shipped_layout_is_the_generated_one_and_names_only_channels_that_exist():
    import pathlib

    from services.foxglove import cli

    shipped = pathlib.Path(cli.__file__).with_name("layout.json")
    assert shipped.read_text() == cli.layout_text("magstep", "077005A1")
    layout = json.loads(cli.layout_text(NS, DEV))
    converter = FoxgloveConverter()
    produced: dict[str, dict] = {}
    for stream, payload in [*sensor_blocks(0, 2).items(), ("pose", walk_poses(0, 2))]:
        for message in converter.convert(
            keys.device_key(NS, DEV, stream), msgpack.unpackb(payload)
        ):
            produced[message.topic] = json.loads(message.data)
    paths = _message_paths(layout)
    assert len(paths) == 5
    for path in paths:
        topic, field = path[1:].split('".')
        assert topic in produced, path
        assert isinstance(produced[topic][field], (int, float)), path
    three_d = layout["content"]["items"][0]["content"]["config"]["topics"]
    assert set(three_d) <= set(produced)
