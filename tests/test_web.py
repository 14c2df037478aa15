"""`magstep web` without a browser: decimation and bounds of the view, credentials, the replay
of a real MCAP file over a real WebSocket, and every kind of bad input refused with a reason."""

from __future__ import annotations

import asyncio
import json

import msgpack
import numpy as np
import pytest
from conftest import (
    free_port,
    run_magstep,
    start_magstep,
    status_answer,
    stop_process,
    wait_until,
)
from test_foxglove import DEV, NS, T0, walk_poses

from common import keys, messages
from services.recorder import rotation, schemas
from services.web import state
from services.web.auth import Credentials, CredentialsError, credentials_from, read_users
from services.web.replay import ReplayError, ReplayView

TOKEN = "s3cret-token"


def pose(start: int, n: int, **kw) -> messages.PoseBlock:
    return messages.decode(walk_poses(start, n, **kw), "pose")


# decimation and bounds -------------------------------------------------------------------------


def test_a_400_hz_walk_becomes_a_few_points_per_metre_and_the_newest_pose():
    track = state.DeviceTrack(DEV)
    for i in range(0, 4000, 4):  # 10 s at 400 Hz, 1.2 m/s, in blocks of 4
        track.add_pose_block(pose(i, 4, rate_hz=400.0))
    walked = 1.2 * 3999 / 400
    onsets = 4000 // 50
    assert walked / state.TRACK_STEP_M <= len(track.points) <= walked / state.TRACK_STEP_M + onsets
    assert track.poses == 4000
    assert track.pose["x"] == pytest.approx(walked) and track.pose["heading_updates"]
    steps = np.diff([p[0] for p in track.points])
    assert steps.min() > 0 and steps.max() <= state.TRACK_STEP_M + 0.01


def test_a_page_cursor_gets_only_new_points_and_a_reset_once_it_falls_behind(monkeypatch):
    monkeypatch.setattr(state, "MAX_TRACK_POINTS", 50)
    view = state.LiveView()
    view.add_pose(DEV, pose(0, 100))
    cursor: dict[str, int] = {}
    first = view.frame(cursor, None)["devices"][DEV]
    assert first["reset"] is False and len(first["points"]) == cursor[DEV]
    again = view.frame(cursor, None)["devices"][DEV]
    assert again["points"] == [] and not again["reset"]
    view.add_pose(DEV, pose(100, 10))
    new = view.frame(cursor, None)["devices"][DEV]
    assert 1 <= len(new["points"]) <= 10 and not new["reset"]
    view.add_pose(DEV, pose(110, 2000))
    behind = view.frame(cursor, None)["devices"][DEV]
    assert behind["reset"] and len(behind["points"]) == 50 == behind["total_points"]


def test_devices_and_services_are_bounded_and_gone_services_are_marked_then_forgotten(
    monkeypatch,
):
    monkeypatch.setattr(state, "MAX_DEVICES", 3)
    view = state.LiveView()
    for name in ("a", "b", "c", "d", "e"):
        view.add_pose(name, pose(0, 2))
    assert sorted(view.devices) == ["a", "b", "c"] and view.refused_devices == 2
    view.service_alive("navigation", "h-1", 100.0)
    view.service_status(
        {"service": "navigation", "instance": "h-1", "uptime_s": 5.0, "host": "h",
         "counters": {"received": 100, "published": 10}},
        100.0,
    )  # fmt: skip
    view.service_status(
        {"service": "navigation", "instance": "h-1", "uptime_s": 7.0, "host": "h",
         "counters": {"received": 500, "published": 50, "rejected": 2}},
        102.0,
    )  # fmt: skip
    (entry,) = view.service_list()
    assert entry["rates"] == {"received": 200.0, "published": 20.0}
    assert entry["counters"]["rejected"] == 2 and entry["alive"]
    seen = view.services_version
    view.service_gone("navigation", "h-1", 103.0)
    frame = view.frame({}, seen)
    assert frame["services"][0]["alive"] is False and frame["services"][0]["gone_at"] == 103.0
    assert "services" not in view.frame({}, frame["services_version"])
    view.expire(103.0 + state.GONE_KEEP_S + 1)
    assert view.service_list() == []


# credentials -------------------------------------------------------------------------------------


def test_operators_are_the_token_or_a_named_user_of_the_site_dictionary(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("# site\noperator:op-pass\nobserver:obs-pass\n")
    creds = credentials_from(TOKEN, str(users), "operator")
    assert creds.configured
    assert creds.operator(f"Bearer {TOKEN}") == "token"
    assert creds.operator("Bearer operator:op-pass") == "operator"
    for refused in (
        None, "", "Bearer", f"Basic {TOKEN}", "Bearer wrong", "Bearer observer:obs-pass",
        "Bearer operator:wrong", "Bearer :", f"Bearer {TOKEN}x",
    ):  # fmt: skip
        assert creds.operator(refused) is None, refused
    assert not Credentials().configured and Credentials().operator(f"Bearer {TOKEN}") is None


def test_the_token_comes_from_the_environment_and_bad_user_files_are_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("MAGSTEP_WEB_TOKEN", "from-env")
    assert credentials_from(None, None, None).operator("Bearer from-env") == "token"
    bad = tmp_path / "users.txt"
    bad.write_text("operator:ok\njust-a-name\n")
    with pytest.raises(CredentialsError, match="line 2: expected user:password"):
        read_users(bad)
    with pytest.raises(CredentialsError, match="cannot read it"):
        read_users(tmp_path / "missing.txt")


# replay ------------------------------------------------------------------------------------------


def write_walk_recording(folder, blocks: int = 40) -> str:
    """A recording as the recorder writes it: pose blocks (and their Foxglove channels), plus
    mag/corrected naming calibration version 2, and one payload that is not a message."""
    writer = rotation.RecordingWriter(folder)
    key = keys.pose(NS, DEV)
    for i in range(blocks):
        payload = walk_poses(10 * i, 10)
        found = schemas.classify(payload)
        writer.write(key, schemas.schema_for("pose"), payload, found.log_time_ns, 0)
    mag = messages.encode(
        messages.MagBlock(
            device=DEV, t_device=np.array([1.0]), counter=np.array([100]),
            t_host=np.array([T0 + 1.0]), magnetic_field=np.array([[30.0, 0.0, -40.0]]),
            unit="uT", calibration_version=2,
        )
    )  # fmt: skip
    writer.write(keys.mag_corrected(NS, DEV), schemas.schema_for("mag"), mag, int(T0 * 1e9), 0)
    writer.write(key, schemas.schema_for("raw"), b"\xc1 junk", int(T0 * 1e9), 0)
    writer.close()
    return str(writer.files[0].path)


def test_a_replay_seeks_by_host_time(tmp_path):
    replay = ReplayView(write_walk_recording(tmp_path))
    assert replay.skipped == 1
    assert replay.start == pytest.approx(T0) and replay.end == pytest.approx(T0 + 3.99)
    whole = replay.frame_at(replay.end)["devices"][DEV]
    early = replay.frame_at(T0 + 0.5)["devices"][DEV]
    before = replay.frame_at(T0 - 100)["devices"][DEV]
    assert whole["reset"] and early["reset"]
    assert len(early["points"]) < len(whole["points"])
    assert all(p[2] <= T0 + 0.5 for p in early["points"])
    assert early["pose"]["x"] == pytest.approx(1.2 * 0.5)
    assert early["calibration"] is None and whole["calibration"] == {"version": 2}
    assert before["poses"] == 1, "a time before the start shows the first pose"


def test_a_replay_refuses_files_it_cannot_show(tmp_path):
    with pytest.raises(ReplayError, match="no such file"):
        ReplayView(tmp_path / "missing.mcap")
    text = tmp_path / "text.mcap"
    text.write_text("not mcap")
    with pytest.raises(ReplayError, match="not an MCAP file"):
        ReplayView(text)
    writer = rotation.RecordingWriter(tmp_path / "no-poses")
    imu = msgpack.packb({"v": 1, "type": "status"})
    writer.write(f"{NS}/status/x/y", schemas.schema_for("raw"), imu, 1, 1)
    writer.close()
    with pytest.raises(ReplayError, match="no pose messages"):
        ReplayView(writer.files[0].path)


def test_web_refuses_bad_arguments_naming_them(tmp_path):
    text = tmp_path / "text.mcap"
    text.write_text("not mcap")
    users = tmp_path / "users.txt"
    users.write_text("nocolon\n")
    for args, expected in (
        (["--listen", "nowhere"], "expected HOST:PORT"),
        (["--listen", "127.0.0.1:99999"], "expected HOST:PORT"),
        (["--origin", "100,0", "--tiles", "http://t/{z}/{x}/{y}.png"], "out of range"),
        (["--origin", "north"], "expected LAT,LON"),
        (["--origin", "52.1,4.3"], "--origin and --tiles go together"),
        (["--replay", str(tmp_path / "missing.mcap")], "no such file"),
        (["--replay", str(text)], "not an MCAP file"),
        (["--users", str(users)], "line 1: expected user:password"),
    ):
        result = run_magstep("web", *args)
        assert result.returncode == 2, (args, result.stderr)
        assert expected in result.stderr, (args, result.stderr)


# over HTTP and the WebSocket ---------------------------------------------------------------------


def http_server(tmp_path, *args: str):
    port = free_port()
    process = start_magstep(
        "web", "--listen", f"127.0.0.1:{port}", *args, log_path=tmp_path / "web.log"
    )
    base = f"http://127.0.0.1:{port}"
    assert wait_until(lambda: http_ok(base + "/api/state"), 60), (tmp_path / "web.log").read_text()
    return process, base


def http_ok(url: str) -> bool:
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=2) as response:
            return response.status == 200
    except OSError:
        return False


def post(url: str, headers: dict | None = None, body: bytes = b"{}") -> tuple[int, dict]:
    import urllib.error
    import urllib.request

    request = urllib.request.Request(url, data=body, headers=headers or {}, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=60) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


@pytest.mark.e2e
def test_the_replay_page_serves_its_files_and_answers_seeks_on_the_websocket(tmp_path):
    import aiohttp

    process, base = http_server(tmp_path, "--replay", write_walk_recording(tmp_path))

    async def talk() -> list[dict]:
        async with aiohttp.ClientSession() as client:
            for path in ("/", "/static/app.js", "/static/style.css"):
                async with client.get(base + path) as response:
                    assert response.status == 200, path
            async with client.ws_connect(base.replace("http", "ws") + "/ws") as ws:
                got = [await ws.receive_json(timeout=10), await ws.receive_json(timeout=10)]
                await ws.send_json({"type": "seek", "t": T0 + 1.0})
                got.append(await ws.receive_json(timeout=10))
                await ws.send_str("{not json")
                got.append(await ws.receive_json(timeout=10))
                await ws.send_json({"type": "seek"})
                got.append(await ws.receive_json(timeout=10))
                return got

    try:
        hello, whole, seek, garbage, missing = asyncio.run(talk())
        status, answer = post(base + f"/api/calibration/{DEV}/start", {"Authorization": "x"})
    finally:
        stop_process(process)
    assert hello["mode"] == "replay" and hello["operator_actions"] is False
    assert hello["replay"]["start"] == pytest.approx(T0) and hello["map"] is None
    assert seek["replay"]["t"] == pytest.approx(T0 + 1.0)
    assert 0 < len(seek["devices"][DEV]["points"]) < len(whole["devices"][DEV]["points"])
    assert garbage["type"] == "error" and missing["type"] == "error"
    assert status == 405 and "read-only" in answer["error"]


@pytest.mark.e2e
def test_operator_actions_are_refused_without_the_credential_and_bad_requests_say_why(
    tmp_path, router_endpoint
):
    process, base = http_server(tmp_path, "--connect", router_endpoint, "--token", TOKEN)
    url = f"{base}/api/calibration/{DEV}"
    auth = {"Authorization": f"Bearer {TOKEN}"}
    try:
        refused = [
            post(f"{url}/start"),
            post(f"{url}/start", {"Authorization": "Bearer guess"}),
            post(f"{url}/stop", {"Authorization": f"Basic {TOKEN}"}),
        ]
        unknown = post(f"{url}/delete-everything", auth)
        bad_device = post(f"{base}/api/calibration/bad*name/start", auth)
        not_object = post(f"{url}/start", auth, b"[1, 2]")
        not_json = post(f"{url}/start", auth, b"{oops")
        nobody = post(f"{url}/start", auth)
        log = (tmp_path / "web.log").read_text()
    finally:
        stop_process(process)
    for status, answer in refused:
        assert status == 401 and answer["error"] == "operator credential required"
    assert log.count("operator_refused") == 3
    assert unknown[0] == 404 and "one of start, stop, cancel" in unknown[1]["error"]
    assert bad_device[0] == 400 and "wildcard" in bad_device[1]["error"]
    assert not_object[0] == 400 and "JSON object" in not_object[1]["error"]
    assert not_json[0] == 400
    assert nobody[0] == 502 and "no calibration service answered" in nobody[1]["error"]


@pytest.mark.e2e
def test_without_any_credential_the_page_is_read_only(tmp_path, router_endpoint, monkeypatch):
    monkeypatch.delenv("MAGSTEP_WEB_TOKEN", raising=False)
    process, base = http_server(tmp_path, "--connect", router_endpoint)
    try:
        status, answer = post(f"{base}/api/calibration/{DEV}/start", {"Authorization": "Bearer x"})
    finally:
        stop_process(process)
    assert status == 401 and "read-only" in answer["error"]


def service_status(endpoint: str, service: str) -> messages.Status | None:
    """The status of the one instance of ``service`` on the bus, or None."""
    import zenoh

    from common import bus

    conf = bus.make_config(mode="client", listen=[], connect=[endpoint])
    with zenoh.open(conf) as session:
        return status_answer(session, f"{NS}/status/{service}/*", 2.0)


@pytest.mark.e2e
def test_malformed_poses_on_the_bus_are_counted_and_the_good_ones_shown(tmp_path, router_endpoint):
    import zenoh

    from common import bus

    process, base = http_server(tmp_path, "--connect", router_endpoint, "--namespace", NS)
    bad = [b"\xc1 not msgpack", msgpack.packb({"v": 1, "type": "pose", "n": 1}), b""]
    conf = bus.make_config(listen=[], connect=[router_endpoint])
    try:
        assert wait_until(lambda: service_status(router_endpoint, "web"), 30)
        with zenoh.open(conf) as session:
            publisher = session.declare_publisher(keys.pose(NS, DEV))
            wait_until(lambda: publisher.matching_status.matching, 10)
            for payload in bad:
                publisher.put(payload)
            publisher.put(walk_poses(0, 5))

            def shown() -> dict | None:
                import urllib.request

                with urllib.request.urlopen(base + "/api/state", timeout=5) as answer:
                    return json.loads(answer.read())["devices"].get(DEV)

            device = wait_until(shown, 20)
            status = wait_until(
                lambda: (
                    (s := service_status(router_endpoint, "web")) is not None
                    and s.counters.get("poses", 0) >= 5
                    and s
                ),
                20,
            )
    finally:
        stop_process(process)
    assert device and device["poses"] == 5 and device["pose"]["x"] == pytest.approx(1.2 * 0.04)
    assert status.counters["rejected"] == len(bad) and status.counters["poses"] == 5
    assert status.details["devices"] == 1
    assert status.details["declared_keys"] == 1, "the pose key, declared once a pose was read"
    assert (tmp_path / "web.log").read_text().count("rejected key=") == len(bad)


def test_web_and_foxglove_say_so_when_their_port_is_taken(tmp_path, router_endpoint):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        web = run_magstep(
            "web", "--replay", write_walk_recording(tmp_path), "--listen", f"127.0.0.1:{port}"
        )
        fox = run_magstep("foxglove", "--connect", router_endpoint, "--listen", f"127.0.0.1:{port}")
    assert web.returncode == 1 and f"cannot listen on 127.0.0.1:{port}" in web.stderr
    assert fox.returncode == 1 and f"cannot listen on 127.0.0.1:{port}" in fox.stderr


def test_a_status_asked_before_a_session_command_does_not_hide_its_answer(router_endpoint):
    """The poller's status of a device, asked before an operator's stop and answered after
    it, is older than the stop's answer and is not shown over it. A calibration stand-in on the
    real bus answers status 0.6 s late with the state it had when asked, and stop at once."""
    import threading
    import time

    import zenoh

    from common import bus
    from services.web.service import BusSide

    device = "race01"
    state_now = {"state": "collecting", "samples": 10}
    key = keys.calibration_session("magstep", device)
    conf = bus.make_config(mode="client", listen=[], connect=[router_endpoint])
    side = BusSide(bus.BusSettings(connect=(router_endpoint,), listen=()))

    def answer(query: zenoh.Query, late_s: float, value: dict) -> None:
        time.sleep(late_s)
        bus.reply_json(query, value, key)

    def serve(queries) -> None:
        for query in queries:
            action = str(query.selector.parameters.get("action"))
            if action == "stop":
                state_now.update(state="idle", samples=0)
                late_s = 0.0
            else:
                late_s = 0.6
            value = dict(state_now, device=device)
            threading.Thread(target=answer, args=(query, late_s, value), daemon=True).start()

    with zenoh.open(conf) as session:
        queryable = session.declare_queryable(key, zenoh.handlers.FifoChannel(16))
        threading.Thread(target=serve, args=(queryable,), daemon=True).start()
        side.service.start()
        try:
            with side.lock:
                side.view.device(device)
            assert wait_until(
                lambda: session_state(side, device) is not None or side.poll_once(), 20, 0.2
            )
            poll = threading.Thread(target=side.poll_once)
            poll.start()
            time.sleep(0.2)
            stopped = side.run_session_command(device, "stop", {})
            poll.join(10)
            shown = session_state(side, device)
        finally:
            side.close()
            queryable.undeclare()
    assert stopped["state"] == "idle"
    assert shown == "idle", "the status asked before the stop hid the stop's answer"


def session_state(side, device: str) -> str | None:
    with side.lock:
        session = side.view.devices[device].session
    return session["state"] if session else None
