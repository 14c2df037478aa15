"""The deploy/zenoh configs, for real: each loads, `magstep` runs with it, TLS, mutual TLS,
user/password and access control admit and refuse what they should, with routers and services as
separate processes on loopback ports."""

from __future__ import annotations

import json
import pathlib
import shutil
import subprocess
import time

import numpy as np
import pytest
import zenoh
from conftest import PROJECT_ROOT, free_port, magstep_command, wait_until
from deployment import (
    ZENOH_DIR,
    ProcessGroup,
    json_lines,
    localise,
    run_status,
    services_listed,
)

from common import bus, messages

pytestmark = pytest.mark.e2e

MAKE_CERTS = PROJECT_ROOT / "deploy" / "certs" / "make-certs.sh"
CONFIGS = sorted(p.name for p in ZENOH_DIR.glob("*.json5"))
TLS_CONFIGS = [n for n in CONFIGS if "tls" in n]
PLAIN_CONFIGS = ["peer-loopback.json5", "router.json5", "client.json5", "peer-lan.json5"]
NEEDS_OPENSSL = pytest.mark.skipif(
    shutil.which("openssl") is None,
    reason="openssl is not installed (apt-get install openssl): make-certs.sh needs it",
)


@pytest.fixture
def processes(tmp_path):
    procs = ProcessGroup(tmp_path, grace_s=10)
    yield procs
    procs.stop()


def imu_block(device: str, counters: list[int]) -> messages.ImuBlock:
    n = len(counters)
    return messages.ImuBlock(
        device=device,
        t_device=np.asarray(counters, dtype=float) * 0.01,
        counter=np.asarray(counters),
        t_host=np.full(n, time.time()),
        acc=np.tile([0.0, 0.0, 9.81], (n, 1)),
        gyr=np.zeros((n, 3)),
    )


def make_certs(out: pathlib.Path) -> pathlib.Path:
    subprocess.run(["sh", str(MAKE_CERTS), str(out)], check=True, capture_output=True, timeout=60)
    return out


# --- every file ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", CONFIGS)
def test_every_config_loads_with_zenoh_and_keeps_multicast_scouting_off(name):
    conf = zenoh.Config.from_file(str(ZENOH_DIR / name))
    mode = json.loads(conf.get_json("mode"))
    assert mode == name.split("-")[0].removesuffix(".json5")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    endpoints = json.loads(
        conf.get_json("connect/endpoints" if mode == "client" else "listen/endpoints")
    )
    assert endpoints, f"{name} names no endpoint"
    assert (ZENOH_DIR / name).read_text().lstrip().startswith("//"), (
        f"{name} says nothing of its use"
    )


def test_the_expected_set_of_configs_exists():
    expected = {
        "peer-loopback.json5", "router.json5", "client.json5", "peer-lan.json5",
        "router-tls.json5", "client-tls.json5", "router-mtls.json5", "client-mtls.json5",
        "router-usrpwd.json5", "client-usrpwd.json5", "router-acl.json5",
    }  # fmt: skip
    assert expected <= set(CONFIGS)
    assert (ZENOH_DIR / "users.txt.example").exists()


@pytest.mark.parametrize(
    "text",
    [
        '{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:1"] ',
        '{ mode: "client", bogus: 1 }',
    ],
    ids=["not-json5", "unknown-key"],
)
def test_a_broken_config_is_refused_by_magstep_with_a_message_naming_it(text, tmp_path):
    broken = tmp_path / "broken.json5"
    broken.write_text(text)
    out = run_status(broken)
    assert out.returncode != 0
    assert "broken.json5" in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_a_missing_config_is_refused_by_magstep_with_a_message_naming_it(tmp_path):
    out = run_status(tmp_path / "absent.json5")
    assert out.returncode != 0
    assert "absent.json5" in out.stderr and "Traceback" not in out.stderr, out.stderr


@pytest.mark.parametrize("name", PLAIN_CONFIGS)
def test_magstep_status_runs_with_each_plain_config_and_sees_the_router(name, tmp_path, processes):
    port = free_port()
    processes.magstep("router", "router", "--listen", f"tcp/127.0.0.1:{port}")
    config = localise(name, tmp_path, port)
    if name.startswith("router"):
        # A second router that reaches the first one: status runs as that router.
        other = free_port()
        config.write_text(
            config.read_text()
            .replace(f"127.0.0.1:{port}", f"127.0.0.1:{other}")
            .replace(
                "connect: { endpoints: [] }", f'connect: {{ endpoints: ["tcp/127.0.0.1:{port}"] }}'
            )
        )
    listed = wait_until(lambda: "router" in services_listed(config), 120)
    assert listed, f"magstep status --config {name} did not see the router: {run_status(config)}"


def test_magstep_router_listens_where_the_router_config_says(tmp_path, processes):
    port = free_port()
    config = localise("router.json5", tmp_path, port)
    processes.magstep("router", "router", "--config", str(config))
    client = localise("client.json5", tmp_path, port)
    assert wait_until(lambda: "router" in services_listed(client), 120), processes.log("router")


# --- TLS ------------------------------------------------------------------------------------------


@NEEDS_OPENSSL
def test_make_certs_writes_a_ca_router_and_client_that_verify(tmp_path):
    certs = make_certs(tmp_path / "certs")
    for f in (
        "ca.pem",
        "ca-key.pem",
        "router.pem",
        "router-key.pem",
        "client.pem",
        "client-key.pem",
    ):
        assert (certs / f).stat().st_size > 0
    assert (certs / "router-key.pem").stat().st_mode & 0o077 == 0
    out = subprocess.run(
        ["openssl", "verify", "-CAfile", str(certs / "ca.pem"), str(certs / "router.pem"),
         str(certs / "client.pem")],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert out.stdout.count(": OK") == 2
    text = subprocess.run(
        ["openssl", "x509", "-in", str(certs / "router.pem"), "-noout", "-text"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert "IP Address:127.0.0.1" in text and "DNS:router.site.example" in text


def test_make_certs_without_a_folder_says_how_to_call_it():
    out = subprocess.run(["sh", str(MAKE_CERTS)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "usage" in out.stderr


@NEEDS_OPENSSL
@pytest.mark.parametrize("variant", ["tls", "mtls"])
def test_tls_router_and_a_service_meet_and_a_client_without_the_ca_is_refused(
    variant, tmp_path, processes
):
    certs = make_certs(tmp_path / "certs")
    stranger = make_certs(tmp_path / "stranger")
    port = free_port()
    router = localise(f"router-{variant}.json5", tmp_path, port, certs=certs)
    client = localise(f"client-{variant}.json5", tmp_path, port, certs=certs)
    processes.magstep("router", "router", "--config", str(router))
    # A client-mode service exits when no router answers: start it once the router is up.
    up = wait_until(lambda: "router" in services_listed(client), 120)
    assert up, f"no TLS router: {run_status(client)} {processes.log('router')}"
    processes.start("tap", magstep_command("tap", "--config", str(client), "magstep/dev/**"))
    both = wait_until(lambda: {"router", "tap"} <= services_listed(client), 120)
    assert both, f"router and tap not both listed: {run_status(client)} {processes.log('router')}"

    ca_line = f'root_ca_certificate: "{certs}/ca.pem",'
    refused = {
        "no CA": localise(f"client-{variant}.json5", tmp_path, port, certs=certs,
                          replace={ca_line: ""}),
        "another CA": localise(f"client-{variant}.json5", tmp_path, port, certs=certs,
                               replace={f"{certs}/ca.pem": f"{stranger}/ca.pem"}),
        "plain TCP": localise("client.json5", tmp_path, port),
    }  # fmt: skip
    if variant == "mtls":
        refused["no client certificate"] = localise(
            "client-mtls.json5", tmp_path, port, certs=certs,
            replace={f'connect_certificate: "{certs}/client.pem",': "",
                     f'connect_private_key: "{certs}/client-key.pem",': ""},
        )  # fmt: skip
        refused["a client certificate of another CA"] = localise(
            "client-mtls.json5", tmp_path, port, certs=certs,
            replace={f"{certs}/client.pem": f"{stranger}/client.pem",
                     f"{certs}/client-key.pem": f"{stranger}/client-key.pem"},
        )  # fmt: skip
    assert_refused(refused)
    assert "router" in services_listed(client), "the router went down after refusing clients"


# --- user/password --------------------------------------------------------------------------------


def users_file(tmp_path: pathlib.Path) -> pathlib.Path:
    users = tmp_path / "users.txt"
    shutil.copy(ZENOH_DIR / "users.txt.example", users)
    return users


def client_as(tmp_path, port, user, password) -> pathlib.Path:
    return localise(
        "client-usrpwd.json5", tmp_path, port,
        replace={'user: "observer"': f"user: {json.dumps(user)}",
                 'password: "change-me-observer"': f"password: {json.dumps(password)}"},
    )  # fmt: skip


def start_password_router(
    name: str, tmp_path: pathlib.Path, processes: ProcessGroup
) -> tuple[int, pathlib.Path]:
    """Start `magstep router` with deploy/zenoh/NAME and the example users on a free port, and wait
    until the observer lists it; returns the port and the observer's client config."""
    users = users_file(tmp_path)
    port = free_port()
    processes.magstep(
        "router", "router", "--config", str(localise(name, tmp_path, port, users=users))
    )
    observer = client_as(tmp_path, port, "observer", "change-me-observer")
    assert wait_until(lambda: "router" in services_listed(observer), 120), processes.log("router")
    return port, observer


def assert_refused(refused: dict[str, pathlib.Path]) -> None:
    """`magstep status` with each config (by why it must fail) cannot reach the bus."""
    for why, config in refused.items():
        out = run_status(config)
        assert out.returncode != 0, f"{why}: status connected: {out.stdout}"
        assert "cannot reach the bus" in out.stderr, f"{why}: {out.stderr}"


def test_usrpwd_router_admits_the_right_password_only(tmp_path, processes):
    port, good = start_password_router("router-usrpwd.json5", tmp_path, processes)
    refused = {
        "wrong password": client_as(tmp_path, port, "observer", "not-the-password"),
        "unknown user": client_as(tmp_path, port, "intruder", "change-me-observer"),
        "no credentials": localise("client.json5", tmp_path, port),
    }
    assert_refused(refused)
    assert "router" in services_listed(good)


# --- access control -------------------------------------------------------------------------------


def session_as(tmp_path, port, user) -> zenoh.Session:
    return zenoh.open(
        zenoh.Config.from_file(str(client_as(tmp_path, port, user, f"change-me-{user}")))
    )


def test_acl_lets_each_service_put_its_own_streams_only(tmp_path, processes):
    port, observer = start_password_router("router-acl.json5", tmp_path, processes)
    tap, tap_out = processes.start(
        "tap", magstep_command("tap", "--config", str(observer), "magstep/dev/**")
    )
    both = wait_until(lambda: {"router", "tap"} <= services_listed(observer), 120)
    assert both, f"under the ACL, status does not list router and tap: {run_status(observer)}"

    with (
        session_as(tmp_path, port, "acquisition") as acquisition,
        session_as(tmp_path, port, "calibration") as calibration,
    ):
        acq_pose = bus.declare_publisher(acquisition, "magstep/dev/d1/pose")
        acq_imu = bus.declare_publisher(acquisition, "magstep/dev/d1/imu")
        cal_imu = bus.declare_publisher(calibration, "magstep/dev/d1/imu")
        cal_corrected = bus.declare_publisher(calibration, "magstep/dev/d1/mag/corrected")
        for pub in (acq_pose, acq_imu, cal_imu, cal_corrected):
            assert wait_until(lambda p=pub: p.matching_status.matching, 120), pub.key_expr
        # The denied put goes first on the same session and priority: had it passed the router,
        # it would reach the tap before the allowed one that follows it.
        acq_pose.put(b"not a pose at all")
        acq_imu.put(messages.encode(imu_block("d1", [1, 2, 3])))
        cal_imu.put(messages.encode(imu_block("d1", [666])))
        cal_corrected.put(messages.encode(imu_block("d1", [7, 8])))
        arrived = wait_until(lambda: len(json_lines(tap_out)) >= 2, 120)
        assert arrived, f"allowed puts did not arrive: {json_lines(tap_out)} {processes.log('tap')}"
        lines = json_lines(tap_out)
        assert sorted((x["key"], x["counter"]) for x in lines) == [
            ("magstep/dev/d1/imu", [1, 2, 3]),
            ("magstep/dev/d1/mag/corrected", [7, 8]),
        ]

        def tap_counters():
            return {e["service"]: e for e in json.loads(run_status(observer).stdout)}["tap"][
                "counters"
            ]

        # The denied pose would have been counted as rejected (it is not msgpack) had it arrived.
        assert tap_counters().get("rejected", 0) == 0
        assert tap.poll() is None


def test_acl_keeps_observers_from_publishing_and_everyone_inside_the_namespace(tmp_path, processes):
    port, _ = start_password_router("router-acl.json5", tmp_path, processes)
    inside: list[bytes] = []
    outside: list[bytes] = []
    everything: list[bytes] = []
    with (
        session_as(tmp_path, port, "observer") as reader,
        session_as(tmp_path, port, "acquisition") as acquisition,
        session_as(tmp_path, port, "recorder") as recorder,
    ):
        reader.declare_subscriber("magstep/**", lambda s: inside.append(s.payload.to_bytes()))
        reader.declare_subscriber("elsewhere/**", lambda s: outside.append(s.payload.to_bytes()))
        reader.declare_subscriber("**", lambda s: everything.append(s.payload.to_bytes()))
        reader.declare_queryable(
            "magstep/status/reader/r1", lambda q: q.reply(q.key_expr, b"reader here")
        )
        own = bus.declare_publisher(acquisition, "magstep/dev/d1/mag/raw")
        foreign = bus.declare_publisher(recorder, "magstep/dev/d1/mag/raw")
        for pub in (own, foreign):
            assert wait_until(lambda p=pub: p.matching_status.matching, 120), pub.key_expr
        acquisition.put("elsewhere/dev/d1/imu", b"outside the namespace")
        own.put(b"raw from acquisition")
        foreign.put(b"raw from the recorder")
        # A query from the recorder's session follows its put through the router to the reader:
        # once answered, a put that had been let through would already have been delivered.
        replies = [r.ok.payload.to_bytes() for r in recorder.get("magstep/status/reader/r1",
                                                                 timeout=10) if r.ok]  # fmt: skip
        assert replies == [b"reader here"], "the ACL refused a status query it should allow"
        assert wait_until(lambda: b"raw from acquisition" in inside, 120)
    assert inside == [b"raw from acquisition"], "the recorder (no put right) got its put through"
    assert outside == [], "a put outside the namespace was delivered"
    assert everything == [b"raw from acquisition"], "a subscription to ** saw more than it may"


def test_acl_lets_everyone_read_fits_and_only_the_operator_control_sessions(tmp_path, processes):
    port, _ = start_password_router("router-acl.json5", tmp_path, processes)
    fits = "magstep/dev/d1/calibration"
    control = "magstep/dev/d1/calibration/session"
    with (
        session_as(tmp_path, port, "calibration") as calibration,
        session_as(tmp_path, port, "operator") as operator,
        session_as(tmp_path, port, "observer") as observer,
    ):
        calibration.declare_queryable(fits, lambda q: q.reply(q.key_expr, b"fit v1"))
        calibration.declare_queryable(control, lambda q: q.reply(q.key_expr, b"session started"))

        def answers(session, selector):
            return [r.ok.payload.to_bytes() for r in session.get(selector, timeout=10) if r.ok]

        assert wait_until(lambda: answers(observer, fits) == [b"fit v1"], 120)
        assert answers(operator, control) == [b"session started"]
        # The observer's control query goes first on its session; once the fit query behind it
        # is answered, an answer to the control query would already be there.
        refused = observer.get(control, timeout=10)
        assert [r.ok.payload.to_bytes() for r in observer.get(fits, timeout=10) if r.ok] == [
            b"fit v1"
        ]
        late = [r.ok.payload.to_bytes() for r in refused if r.ok]
        assert late == [], "an observer started a calibration session"
