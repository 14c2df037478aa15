"""Hostile values through the adapters: payloads that pass `messages.decode` (or reach an adapter
without it) with times no stamp can hold, maps of any shape, bytes where text was expected. Each
adapter leaves the bad sample out and counts it (or shows the value as null / "n/a"), never
raises out of a handler, and loses nothing else."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import free_port, stop_process, wait_until
from rosbags.typesys import Stores, get_typestore

from common import bus, keys, messages
from common.bus import BusSettings
from common.ros2 import messages as ros
from common.strict_json import MAX_JSON_DEPTH, TOO_DEEP
from services.ros2.service import Ros2Adapter

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
NS, DEV = "magstep", "077005A1"
T0 = 1.7e9


def pose_block(t_host: list[float]) -> messages.PoseBlock:
    n = len(t_host)
    return messages.PoseBlock(
        device=DEV, t_device=np.arange(n) * 0.01, t_host=np.array(t_host),
        position=np.column_stack([np.arange(n) * 0.1, np.zeros(n), np.zeros(n)]),
        velocity=np.zeros((n, 3)), quaternion=np.tile([1.0, 0, 0, 0], (n, 1)),
        heading=np.zeros(n), position_std=np.zeros((n, 3)), velocity_std=np.zeros((n, 3)),
        attitude_std=np.zeros((n, 3)), heading_std=np.zeros(n),
        stance=np.zeros(n, dtype=bool), heading_update=np.zeros(n, dtype=bool), mag_aided=True,
    )  # fmt: skip


def in_process(router_endpoint: str) -> BusSettings:
    return BusSettings(
        mode="peer", listen=(f"tcp/127.0.0.1:{free_port()}",), connect=(router_endpoint,)
    )


@pytest.mark.parametrize(
    "t_s", [-1.0, -1e-9, 2.0**31, 1e300, float("inf"), float("-inf"), float("nan")]
)
def test_a_time_no_ros_stamp_holds_is_refused_before_anything_is_written(t_s):
    with pytest.raises(ValueError, match="builtin_interfaces/Time"):
        ros.stamp(t_s)
    with pytest.raises(ValueError, match="builtin_interfaces/Time"):
        ros.pose_stamped(t_s, np.zeros(3), np.array([1.0, 0, 0, 0]))


def test_the_last_times_a_ros_stamp_holds_are_written():
    assert ros.stamp(0.0) == (0, 0)
    assert ros.stamp(2.0**31 - 0.25) == (2**31 - 1, 750_000_000)
    last = TYPESTORE.deserialize_cdr(
        ros.imu(2.0**31 - 0.5, np.zeros(3), np.zeros(3), "x"), ros.TYPES["imu"]
    )
    assert (last.header.stamp.sec, last.header.stamp.nanosec) == (2**31 - 1, 500_000_000)


@pytest.mark.e2e
def test_the_ros2_adapter_leaves_out_only_the_samples_whose_time_no_stamp_holds(router_endpoint):
    adapter = Ros2Adapter(in_process(router_endpoint), instance="hostile")
    runner = threading.Thread(target=adapter.run, daemon=True)
    runner.start()
    got: dict[str, list[bytes]] = {"pose": [], "imu": [], "path": []}
    lock = threading.Lock()

    def keep(sample: zenoh.Sample) -> None:
        stream = str(sample.key_expr).rsplit("/", 1)[-1]
        with lock:
            got.setdefault(stream, []).append(sample.payload.to_bytes())

    try:
        assert wait_until(lambda: adapter.service.session is not None, 20)
        conf = bus.make_config(mode="peer", listen=[], connect=[router_endpoint])
        with zenoh.open(conf) as session:
            session.declare_subscriber("ros/magstep/**", keep)
            pose_pub = bus.declare_publisher(session, keys.device_key(NS, DEV, "pose"))
            imu_pub = bus.declare_publisher(session, keys.device_key(NS, DEV, "imu"))
            assert wait_until(
                lambda: pose_pub.matching_status.matching and imu_pub.matching_status.matching, 30
            )
            time.sleep(0.5)
            times = [T0, 1e12, -5.0, T0 + 0.01, 2.0**31, T0 + 0.02]
            pose_pub.put(messages.encode(pose_block(times)))
            n = len(times)
            imu_pub.put(
                messages.encode(
                    messages.ImuBlock(DEV, np.arange(n) * 0.01, np.arange(n), np.array(times),
                                      np.tile([0.0, 0.0, 9.8], (n, 1)), np.zeros((n, 3)))
                )
            )  # fmt: skip
            assert wait_until(
                lambda: len(got["pose"]) == 3 and len(got["imu"]) == 3 and got["path"], 20
            ), adapter.service.counters()
            time.sleep(0.3)
    finally:
        adapter.service.stop()
        runner.join(10)
    counters = adapter.service.counters()
    assert counters.get("skipped") == 6 and not counters.get("rejected"), counters
    assert counters["poses"] == 3 and counters["imu_samples"] == 3
    assert adapter.service.rejections.totals().get("time_out_of_range") == 6
    stamps = [TYPESTORE.deserialize_cdr(p, ros.TYPES["pose"]).header.stamp.sec for p in got["pose"]]
    assert stamps == [int(T0)] * 3
    xs = [TYPESTORE.deserialize_cdr(p, ros.TYPES["pose"]).pose.position.x for p in got["pose"]]
    assert xs == pytest.approx([0.0, 0.3, 0.5])
    track = TYPESTORE.deserialize_cdr(got["path"][-1], ros.TYPES["path"])
    assert [p.pose.position.x for p in track.poses] == pytest.approx([0.0, 0.3, 0.5])


def strict_loads(text: str):
    """json.loads as a browser's JSON.parse: NaN and Infinity refused."""

    def refuse(constant: str):
        raise ValueError(f"{constant} is not JSON")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.e2e
def test_the_page_shows_hostile_values_as_null_and_keeps_polling_everyone(
    tmp_path, router_endpoint
):
    import aiohttp
    from test_web import http_server

    process, base = http_server(tmp_path, "--connect", router_endpoint, "--namespace", NS)
    listed = "LISTED1"
    overflowing = pose_block([T0])
    overflowing.velocity[:] = 1.5e308
    overflowing.position_std[:] = 1.5e308
    evil = messages.Status(
        service="calibration", instance="evil", host="h\u00e9te", pid=1, started=T0,
        uptime_s=1.0, counters={"received": 2**63}, details={
            "active_versions": 7, "sessions": [listed, 5, {"x": 1}, "", "DEEP1", "DEEP2"]},
    )  # fmt: skip
    good = messages.Status(
        service="navigation", instance="good", host="h", pid=2, started=T0, uptime_s=2.0,
        counters={"received": 42, "published": 41},
    )  # fmt: skip
    session_answers = {
        DEV: b'{"active_version": [1], "state": NaN}', listed: b"[1, 2]",
        "DEEP1": b'{"a":' * 600 + b"1" + b"}" * 600, "DEEP2": b"[" * 5000 + b"]" * 5000,
    }  # fmt: skip

    def answer(status: messages.Status):
        def reply(query: zenoh.Query) -> None:
            with query:
                query.reply(query.key_expr, messages.encode(status))

        return reply

    def session_reply(device: str):
        def reply(query: zenoh.Query) -> None:
            with query:
                query.reply(query.key_expr, session_answers[device])

        return reply

    conf = bus.make_config(mode="peer", listen=[], connect=[router_endpoint])

    async def page() -> list[dict]:
        async with aiohttp.ClientSession() as client:
            async with client.ws_connect(base.replace("http", "ws") + "/ws") as ws:
                return [strict_loads(await ws.receive_str(timeout=10)) for _ in range(2)]

    def state() -> dict:
        import urllib.request

        with urllib.request.urlopen(base + "/api/state", timeout=5) as response:
            return strict_loads(response.read().decode())

    try:
        with zenoh.open(conf) as session:
            entities = [
                session.liveliness().declare_token(keys.alive(NS, s.service, s.instance))
                for s in (evil, good)
            ]
            entities += [
                session.declare_queryable(keys.status(NS, s.service, s.instance), answer(s))
                for s in (evil, good)
            ]
            entities += [
                session.declare_queryable(keys.calibration_session(NS, d), session_reply(d))
                for d in session_answers
            ]
            publisher = session.declare_publisher(keys.pose(NS, DEV))
            assert wait_until(lambda: publisher.matching_status.matching, 20)
            publisher.put(messages.encode(overflowing))

            def polled() -> dict | None:
                shown = state()
                services = {(s["service"], s["instance"]): s for s in shown.get("services", [])}
                nav = services.get(("navigation", "good"))
                ready = nav and nav["counters"]["received"] == 42 and DEV in shown["devices"]
                polled = {listed, "DEEP1", "DEEP2"} <= set(shown["devices"])
                return shown if ready and polled and shown["devices"]["DEEP1"]["session"] else None

            shown = wait_until(polled, 30)
            frames = asyncio.run(page())
    finally:
        stop_process(process)
    log_text = (tmp_path / "web.log").read_text()
    assert shown, log_text
    pose = shown["devices"][DEV]["pose"]
    assert pose["speed"] is None and pose["position_std"] is None and pose["x"] == 0.0
    assert shown["devices"][DEV]["session"] == {"active_version": [1], "state": None}
    assert shown["devices"][listed]["session"] is None
    deep = shown["devices"]["DEEP1"]["session"]
    for _ in range(MAX_JSON_DEPTH):
        deep = deep["a"]
    assert deep == TOO_DEEP and shown["devices"]["DEEP2"]["session"] is None
    assert set(shown["devices"]) == {DEV, listed, "DEEP1", "DEEP2"}
    assert frames[0]["type"] == "hello" and frames[1]["devices"][DEV]["pose"]["speed"] is None
    assert f"rejected device={listed} reason=session answer is not a map" in log_text
    assert "poll_failed" not in log_text and "Traceback" not in log_text


def serve_statuses(session: zenoh.Session, statuses: list[messages.Status]) -> list:
    """Liveliness tokens and status queryables of made-up services answering ``statuses``."""

    def answer(status: messages.Status):
        def reply(query: zenoh.Query) -> None:
            with query:
                query.reply(query.key_expr, messages.encode(status))

        return reply

    entities = [
        session.liveliness().declare_token(keys.alive(NS, s.service, s.instance)) for s in statuses
    ]
    return entities + [
        session.declare_queryable(keys.status(NS, s.service, s.instance), answer(s))
        for s in statuses
    ]


def nested(depth: int) -> dict:
    """Maps nested ``depth`` deep: {"a": {"a": ... {}}}."""
    value: dict = {}
    for _ in range(depth):
        value = {"a": value}
    return value


def hostile_status(service: str, instance: str, details: dict) -> messages.Status:
    return messages.Status(
        service=service, instance=instance, host="h\u00f4te-" + "x" * 300, pid=2**31,
        started=T0, uptime_s=1e300, counters={"received": 2**63, "rejected": -2**63},
        details=details,
    )  # fmt: skip


@pytest.mark.e2e
def test_magstep_status_prints_hostile_counters_and_details_instead_of_failing(router_endpoint):
    from conftest import run_magstep

    statuses = [
        hostile_status("router", "evil", {"gone": 5, "alerts": "not a list"}),
        hostile_status(
            "router", "odd",
            {"gone": [{"service": "ghost", "instance": "g1", "gone_s": "soon"}, "x", 7]},
        ),
        hostile_status(
            "calibration", "cal",
            {"sessions": 5, "calibration_stale": [1, b"\x00\xff"], "ratio": float("nan"),
             "blob": b"\x00\xff", "nested": {"deep": {"inf": float("inf")}},
             "deep": nested(900)},
        ),
        messages.Status(service="navigation", instance="good", host="h", pid=1, started=T0,
                        uptime_s=61.0, counters={"imu_samples": 7, "poses": 5}),
    ]  # fmt: skip
    conf = bus.make_config(mode="peer", listen=[], connect=[router_endpoint])
    args = ("status", "--connect", router_endpoint, "--timeout", "3")
    with zenoh.open(conf) as session:
        entities = serve_statuses(session, statuses)
        time.sleep(0.5)
        table = run_magstep(*args)
        listed = run_magstep(*args, "--json", "--gone")
        for entity in entities:
            entity.undeclare()
    assert table.returncode == 0 and listed.returncode == 0, table.stderr + listed.stderr
    rows = {tuple(line.split()[:2]): line for line in table.stdout.splitlines()[1:]}
    assert "imu_samples=7 poses=5" in rows[("navigation", "good")]
    assert rows[("router", "evil")].split()[3:5] == ["up", "n/a"]
    assert rows[("navigation", "good")].split()[3:5] == ["up", "1m01s"]
    assert "rejected=-9223372036854775808" in rows[("router", "evil")]
    assert "CALIBRATION-STALE=1,b'\\x00\\xff'" in rows[("calibration", "cal")]
    assert "sessions=" not in rows[("calibration", "cal")]
    assert rows[("ghost", "g1")].split()[3] == "unreachable"
    assert "ALERT" not in table.stdout
    entries = {(e["service"], e["instance"]): e for e in strict_loads(listed.stdout)}
    assert set(entries) == {("router", "evil"), ("router", "odd"), ("calibration", "cal"),
                            ("navigation", "good"), ("ghost", "g1")}  # fmt: skip
    details = entries[("calibration", "cal")]["details"]
    assert details["ratio"] is None and details["blob"] == "00ff"
    assert details["nested"] == {"deep": {"inf": None}}
    assert json.dumps(details["deep"]).count("{") == MAX_JSON_DEPTH - 3
    assert TOO_DEEP in json.dumps(details["deep"])
    assert entries[("router", "evil")]["counters"]["received"] == 2**63


def test_export_writes_hostile_maps_as_json_and_huge_counters_as_raw_rows(tmp_path):
    import csv

    import msgpack
    from test_replay_export import imu, write_recording

    from services.recorder import export

    details = {"blob": b"\x00\xff", "ratio": float("nan"), "when": msgpack.Timestamp(1, 0),
               "nested": {b"raw-key": [float("inf"), 2**63]},
               "name": "f\u00fc\u00df" * 1000, "deep": nested(900)}  # fmt: skip
    status = hostile_status("calibration", "a", details)
    huge = msgpack.unpackb(messages.encode(imu(0, 2)))
    huge["counter"] = [2**63, 2**64 - 1]
    items = [
        ("magstep/dev/d1/imu", messages.encode(imu(0, 3)), 11),
        ("magstep/dev/d1/imu", msgpack.packb(huge), 12),
        ("magstep/dev/d1/imu", messages.encode(imu(3, 2)), 13),
        ("magstep/status/calibration/a", messages.encode(status), 14),
    ]
    out = tmp_path / "csv"
    result = export.export_csv(write_recording(tmp_path / "rec", items), out, progress=False)
    assert {p.name: n for p, n in result.files.items()} == {
        "magstep.dev.d1.imu.csv": 5,
        "magstep.dev.d1.imu.raw.csv": 1,
        "magstep.status.calibration.a.csv": 1,
    }
    with open(out / "magstep.dev.d1.imu.csv", encoding="utf-8") as f:
        assert [int(r["counter"]) for r in csv.DictReader(f)] == [0, 1, 2, 3, 4]
    with open(out / "magstep.dev.d1.imu.raw.csv", encoding="utf-8") as f:
        (raw,) = list(csv.DictReader(f))
    assert msgpack.unpackb(bytes.fromhex(raw["payload_hex"]))["counter"][0] == 2**63
    assert "beyond 64 bits" in raw["reason"]
    with open(out / "magstep.status.calibration.a.csv", encoding="utf-8") as f:
        (row,) = list(csv.DictReader(f))
    shown = strict_loads(row["details"])
    assert shown["blob"] == "00ff" and shown["ratio"] is None and shown["name"] == details["name"]
    assert shown["when"].startswith("Timestamp(") and shown["nested"] == {
        "b'raw-key'": [None, 2**63]
    }
    assert strict_loads(row["counters"]) == {"received": 2**63, "rejected": -(2**63)}
    assert json.dumps(shown["deep"]).count("{") == MAX_JSON_DEPTH - 1
    assert float(row["uptime_s"]) == 1e300


@pytest.mark.e2e
def test_the_foxglove_bridge_leaves_out_what_no_log_time_holds_and_fetches_one_fit_at_a_time(
    tmp_path, router_endpoint
):
    import foxglove
    import msgpack
    from mcap.reader import make_reader
    from test_foxglove import calibration_record

    from common.foxglove import TOPIC_SUFFIX
    from services.foxglove.service import FoxgloveBridge
    from services.runtime import Service

    def pose_at(t_host: float, x: float) -> bytes:
        block = pose_block([t_host])
        block.position[0, 0] = x
        return messages.encode(block)

    def corrected(k: int, version: int) -> bytes:
        return messages.encode(
            messages.MagBlock(DEV, np.array([k * 0.01]), np.array([k]), np.array([T0 + k * 0.01]),
                              np.array([[30.0, 0.0, -40.0]]), "uT", version)
        )  # fmt: skip

    service = Service("foxglove", in_process(router_endpoint), instance="hostile")
    context = foxglove.Context()
    path = tmp_path / "live.mcap"
    conf = bus.make_config(mode="peer", listen=[], connect=[router_endpoint])
    with zenoh.open(conf) as other, service:
        held = other.declare_queryable(
            keys.calibration(NS, DEV), zenoh.handlers.FifoChannel(1024)
        )  # never answered: each fetch waits for its timeout
        writer = foxglove.open_mcap(path, context=context)
        bridge = FoxgloveBridge(service, context)
        for t_host, x in ((T0, 0.0), (1e11, 1.0), (1e300, 2.0), (T0 + 1.0, 3.0)):
            bridge.forward(keys.pose(NS, DEV), pose_at(t_host, x))
        threads_before = threading.active_count()
        for k in range(100):
            bridge.forward(keys.device_key(NS, DEV, "mag/corrected"), corrected(k, 1 + k % 2))
        bridge.forward(keys.device_key(NS, DEV, "mag/corrected"), corrected(100, True))
        deep = msgpack.unpackb(calibration_record())
        deep["quality"] = nested(600)
        bridge.forward(keys.calibration(NS, DEV), msgpack.packb(deep))
        bridge.forward(keys.calibration(NS, DEV), calibration_record())
        threads = threading.active_count() - threads_before
        asked = wait_until(lambda: held.handler.try_recv(), 10)
        writer.close()
        counters = service.counters()
        reasons = service.rejections.totals()
    assert threads <= 1, f"{threads} fetch threads for one device"
    assert asked is not None and "version=" in str(asked.selector)
    # the converter leaves out the two poses whose host time no log time holds (1e11, 1e300 s)
    assert counters["rejected"] == 3 and "skipped" not in counters, counters
    assert reasons["nested_too_deep"] == 1
    with open(path, "rb") as f:
        logged = [(c.topic, m) for _, c, m in make_reader(f).iter_messages()]
    poses = [
        (m.log_time, json.loads(m.data)["pose"]["position"]["x"])
        for topic, m in logged
        if topic == keys.pose(NS, DEV) + TOPIC_SUFFIX
    ]
    calibrations = sum(topic == keys.calibration(NS, DEV) + TOPIC_SUFFIX for topic, _ in logged)
    assert poses == [(int(T0 * 1e9), 0.0), (int((T0 + 1.0) * 1e9), 3.0)]
    assert calibrations == 1


@pytest.mark.e2e
def test_session_parameters_that_would_change_the_query_are_refused_naming_them(
    tmp_path, router_endpoint
):
    from test_web import TOKEN, http_server, post

    process, base = http_server(tmp_path, "--connect", router_endpoint, "--token", TOKEN)
    url = f"{base}/api/calibration/{DEV}/start"
    auth = {"Authorization": f"Bearer {TOKEN}"}
    bodies = {
        "method": b'{"method": "ellipsoid;action=cancel"}',
        "field_ut": b'{"field_ut": NaN}',
        "lat": b'{"lat": [48.1], "lon": 11.5}',
        "alt_m": b'{"alt_m": true}',
        "lon": b'{"lat": 1, "lon": "' + b"9" * 65 + b'"}',
    }
    try:
        refused = {name: post(url, auth, body) for name, body in bodies.items()}
        plain = post(url, auth, b'{"method": "ellipsoid", "field_ut": 48.5, "lat": ""}')
    finally:
        stop_process(process)
    for name, (status, answer) in refused.items():
        assert status == 400 and answer["error"].startswith(name), (name, answer)
    assert plain[0] == 502 and "no calibration service answered" in plain[1]["error"]


def test_export_writes_non_ascii_device_names_as_utf8_whatever_the_locale(tmp_path):
    import csv
    import dataclasses
    import os
    import subprocess

    from conftest import magstep_command
    from test_replay_export import imu, write_recording

    name = "f\u00fc\u00df-\u65e5\u672c"
    block = dataclasses.replace(imu(0, 2), device=name)
    path = write_recording(tmp_path / "rec", [("magstep/dev/d1/imu", messages.encode(block), 1)])
    env = {**os.environ, "LC_ALL": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0"}
    result = subprocess.run(
        magstep_command("export", str(path), "--csv", str(tmp_path / "o")),
        capture_output=True, text=True, timeout=60, env=env,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    with open(tmp_path / "o" / "magstep.dev.d1.imu.csv", encoding="utf-8") as f:
        assert [r["device"] for r in csv.DictReader(f)] == [name, name]


@pytest.mark.e2e
def test_magstep_status_prints_a_host_name_its_terminal_cannot_show_escaped(router_endpoint):
    import os
    import subprocess

    from conftest import magstep_command

    status = hostile_status("navigation", "n1", {})
    conf = bus.make_config(mode="peer", listen=[], connect=[router_endpoint])
    env = {**os.environ, "LC_ALL": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0"}
    with zenoh.open(conf) as session:
        entities = serve_statuses(session, [status])
        time.sleep(0.5)
        result = subprocess.run(
            magstep_command("status", "--connect", router_endpoint, "--timeout", "3"),
            capture_output=True, text=True, timeout=60, env=env,
        )  # fmt: skip
        for entity in entities:
            entity.undeclare()
    assert result.returncode == 0, result.stderr
    assert "h\\xf4te-xxx" in result.stdout
