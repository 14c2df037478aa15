"""Services as separate processes on loopback zenoh: status, SIGKILL, malformed payloads."""

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import (
    free_port,
    magstep_command,
    start_magstep,
    status_entries,
    stop_process,
    wait_until,
)

from common import bus, messages

pytestmark = pytest.mark.e2e


def start_tap(endpoint, key, tmp_path):
    """`magstep tap KEY` as a process, its JSON lines going to tmp_path/tap.out."""
    out = open(tmp_path / "tap.out", "wb")  # noqa: SIM115
    tap = subprocess.Popen(
        magstep_command("tap", "--connect", endpoint, key),
        stdout=out,
        stderr=open(tmp_path / "tap.log", "wb"),  # noqa: SIM115
        start_new_session=True,
    )
    return tap, out


def tap_lines(tmp_path):
    return [json.loads(x) for x in (tmp_path / "tap.out").read_text().splitlines()]


def by_service(entries):
    return {e["service"]: e for e in entries}


def imu(n, start):
    return messages.ImuBlock(
        device="dev1",
        t_device=np.arange(start, start + n) * 0.01,
        counter=np.arange(start, start + n),
        t_host=np.full(n, time.time()),
        acc=np.tile([0.0, 0.0, 9.81], (n, 1)),
        gyr=np.zeros((n, 3)),
    )


def test_services_meet_show_in_status_survive_bad_payloads_and_vanish_when_killed(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_magstep("router", "--listen", endpoint, log_path=tmp_path / "router.log")
    tap, tap_out = start_tap(endpoint, "magstep/dev/**", tmp_path)
    try:
        both = wait_until(
            lambda: {"router", "tap"} <= set(by_service(status_entries(endpoint))), 30
        )
        assert both, "router and tap did not both appear in magstep status"

        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            pub = bus.declare_publisher(session, "magstep/dev/dev1/imu")
            wait_until(lambda: pub.matching_status.matching, 10)
            pub.put(messages.encode(imu(5, 0)))
            for bad in (b"\x00\x01garbage", b"", b"\x81\xa1v\x63", b"\x93\x01\x02\x03"):
                pub.put(bad)
            pub.put(messages.encode(imu(3, 5)))

            def counters():
                return by_service(status_entries(endpoint))["tap"]["counters"]

            seen = wait_until(lambda: counters().get("rejected", 0) >= 4 and counters(), 20)
            assert seen, f"tap did not count the rejected payloads: {counters()}"
            assert seen["rejected"] == 4
            assert seen["printed"] == 2
            assert tap.poll() is None, "tap died on a malformed payload"

        assert [x["counter"] for x in tap_lines(tmp_path)] == [[0, 1, 2, 3, 4], [5, 6, 7]]
        assert "rejected key=magstep/dev/dev1/imu" in (tmp_path / "tap.log").read_text()

        t0 = time.monotonic()
        os.killpg(tap.pid, signal.SIGKILL)
        tap.wait(10)
        gone = wait_until(lambda: "tap" not in by_service(status_entries(endpoint)), 10)
        assert gone, "a SIGKILLed service still shows in magstep status"
        assert "router" in by_service(status_entries(endpoint))
        print(f"killed service left status after {time.monotonic() - t0:.2f} s")
    finally:
        for proc in (tap, router):
            stop_process(proc)
        tap_out.close()


def test_acquisition_feeds_another_service_and_a_killed_one_leaves_status(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_magstep("router", "--listen", endpoint, log_path=tmp_path / "router.log")
    tap, tap_out = start_tap(endpoint, "magstep/dev/emu/imu", tmp_path)
    acquisition = start_magstep(
        "acquire", "--device", "emulate", "--name", "emu", "--connect", endpoint,
        log_path=tmp_path / "acquire.log",
    )  # fmt: skip
    try:
        assert wait_until(
            lambda: {"router", "tap", "acquisition"} <= set(by_service(status_entries(endpoint))),
            60,
        ), "the three services did not appear in magstep status"

        def printed():
            return by_service(status_entries(endpoint))["tap"]["counters"].get("printed", 0)

        assert wait_until(lambda: printed() >= 100, 60), "no imu from acquisition reached tap"
        published = by_service(status_entries(endpoint))["acquisition"]["counters"]["published"]
        assert published >= 100
        os.killpg(acquisition.pid, signal.SIGKILL)
        acquisition.wait(10)
        gone = wait_until(lambda: "acquisition" not in by_service(status_entries(endpoint)), 10)
        assert gone, "a SIGKILLed acquisition still shows in magstep status"
        assert {"router", "tap"} <= set(by_service(status_entries(endpoint)))
        tap_out.flush()
        counters = [c for x in tap_lines(tmp_path) for c in x["counter"]]
        assert len(counters) >= 100
        assert counters == sorted(counters) and len(set(counters)) == len(counters)
    finally:
        for proc in (acquisition, tap, router):
            stop_process(proc)
        tap_out.close()


def test_sigterm_stops_a_service_cleanly(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    router = start_magstep("router", "--listen", endpoint, log_path=log)
    try:
        assert wait_until(lambda: "router" in by_service(status_entries(endpoint)), 30)
        os.killpg(router.pid, signal.SIGTERM)
        assert router.wait(10) == 0
    finally:
        stop_process(router)
    text = log.read_text()
    assert "signal=SIGTERM stopping" in text
    assert "service=router" in text and "stopped counters=" in text


def test_status_says_when_the_bus_is_unreachable_or_empty():
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def status():
        command = magstep_command("status", "--connect", endpoint)
        return subprocess.run(command, capture_output=True, text=True, timeout=30)

    out = status()
    assert out.returncode == 1
    assert "cannot reach the bus" in out.stderr and endpoint in out.stderr
    with zenoh.open(bus.make_config(mode="router", listen=[endpoint], connect=[])):
        out = status()
    assert out.returncode == 0
    assert "no magstep service is up" in out.stdout


def test_a_service_without_its_router_says_so_without_a_traceback():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = subprocess.run(
        magstep_command("tap", "--mode", "client", "--connect", endpoint, "--duration", "1"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 1
    assert "cannot open the zenoh session" in out.stderr and endpoint in out.stderr
    assert "Traceback" not in out.stderr


def test_bad_names_and_modes_are_refused_with_a_clear_message():
    out = subprocess.run(
        magstep_command("status", "--namespace", "a/b"), capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2
    assert "namespace 'a/b' contains a slash" in out.stderr
    assert "Traceback" not in out.stderr


def test_a_subscription_takes_what_queued_in_batches_and_flushes_after_each():
    """A handler that falls behind finds the samples queued meanwhile in one batch; flush runs
    once after each batch, and every sample is handled once, in order."""
    port = free_port()
    conf = bus.make_config(listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    handled: list[int] = []
    batches: list[int] = []
    held = threading.Event()

    def handler(sample):
        handled.append(int(sample.payload.to_bytes()))
        if len(handled) == 1:
            held.wait(5.0)

    def flush():
        batches.append(len(handled) - sum(batches))

    with zenoh.open(conf) as session:
        sub = bus.ChannelSubscriber(session, "t/batch", handler, flush=flush, max_batch=50)
        publisher = session.declare_publisher(
            "t/batch", congestion_control=zenoh.CongestionControl.BLOCK
        )
        for i in range(200):
            publisher.put(str(i).encode())
            if i == 0:
                assert wait_until(lambda: handled == [0], 5)
        held.set()
        assert wait_until(lambda: len(handled) == 200 and sum(batches) == 200, 10), batches
        sub.close()
    assert handled == list(range(200))
    assert batches[0] == 50 and max(batches) == 50 and len(batches) < 200


def test_a_remote_only_subscription_skips_its_own_sessions_puts():
    """Navigation takes the other instances' filter states, never its own: a ``remote_only``
    subscription gets what another session puts and none of what its own session puts on the
    same keys, while a plain one on that session gets both."""
    port = free_port()
    own_conf = bus.make_config(listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    other_conf = bus.make_config(listen=[], connect=[f"tcp/127.0.0.1:{port}"])
    remote: list[bytes] = []
    every: list[bytes] = []
    with zenoh.open(own_conf) as own, zenoh.open(other_conf) as other:
        only = bus.ChannelSubscriber(
            own, "t/*/state", lambda s: remote.append(s.payload.to_bytes()), remote_only=True
        )
        plain = bus.ChannelSubscriber(
            own, "t/*/state", lambda s: every.append(s.payload.to_bytes())
        )
        mine = bus.declare_publisher(own, "t/a/state")
        theirs = bus.declare_publisher(other, "t/b/state")
        assert wait_until(lambda: theirs.matching_status.matching, 10)
        for i in range(20):
            mine.put(b"own %d" % i)
            theirs.put(b"other %d" % i)
        assert wait_until(lambda: len(every) == 40 and len(remote) == 20, 10), (every, remote)
        time.sleep(0.2)
        only.close()
        plain.close()
    assert remote == [b"other %d" % i for i in range(20)]
    assert sorted(every) == sorted([b"own %d" % i for i in range(20)] + remote)


def test_a_burst_of_signals_stops_a_service_once(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_magstep("router", "--listen", endpoint, log_path=tmp_path / "router.log")
    log = tmp_path / "calibration.log"
    service = start_magstep(
        "calib", "serve", "--store", str(tmp_path / "cal.sqlite"), "--connect", endpoint,
        log_path=log,
    )  # fmt: skip
    try:
        assert wait_until(lambda: "calibration" in by_service(status_entries(endpoint)), 60)
        for _ in range(50):
            os.kill(service.pid, signal.SIGTERM)
            os.kill(service.pid, signal.SIGINT)
        assert service.wait(30) == 0
    finally:
        stop_process(service)
        stop_process(router)
    text = log.read_text()
    assert text.count("stopping") == 1, text[-2000:]
    assert "stopped counters=" in text


def send_to_thread(pid: int, tid: int, signum: int) -> None:
    """tgkill(2): a signal to one thread of a process, as the kernel may pick any of them."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    syscall_tgkill = {"x86_64": 234, "aarch64": 131}[os.uname().machine]
    if libc.syscall(syscall_tgkill, pid, tid, signum) != 0:
        raise OSError(ctypes.get_errno(), "tgkill")


@pytest.mark.parametrize("service_name", ["router", "calibration"])
def test_a_signal_landing_on_a_zenoh_thread_stops_a_waiting_service(tmp_path, service_name):
    """SIGTERM handed to one of zenoh's threads, not the main one: the main thread, waiting for
    the stop, still runs the handler (it blocked for ever before and the service never
    stopped)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / f"{service_name}.log"
    router = start_magstep("router", "--listen", endpoint, log_path=tmp_path / "router.log")
    if service_name == "router":
        log = tmp_path / "router.log"
    service = router
    if service_name == "calibration":
        service = start_magstep(
            "calib", "serve", "--store", str(tmp_path / "cal.sqlite"), "--connect", endpoint,
            log_path=log,
        )  # fmt: skip
    try:
        assert wait_until(lambda: service_name in by_service(status_entries(endpoint)), 60)
        tasks = Path(f"/proc/{service.pid}/task")
        others = [int(t.name) for t in tasks.iterdir() if int(t.name) != service.pid]
        named = {tid: (tasks / str(tid) / "comm").read_text().strip() for tid in others}
        zenoh_threads = [tid for tid, name in named.items() if name.startswith(("rx-", "net-"))]
        assert zenoh_threads, named
        time.sleep(0.5)
        send_to_thread(service.pid, zenoh_threads[0], signal.SIGTERM)
        assert service.wait(10) == 0
    finally:
        stop_process(service)
        stop_process(router)
    assert "signal=SIGTERM stopping" in log.read_text()


def test_a_wildcard_subscription_declares_the_keys_it_sees_up_to_its_bound():
    """Each key a wildcard subscription of a service receives is declared on the service's
    session (Session.declare_keyexpr), at most DECLARED_KEYS_PER_DEVICE per limits.max_devices
    device; the samples of keys beyond the bound, and of an exact subscription, still come."""
    from common.limits import Limits
    from services.runtime import DECLARED_KEYS_PER_DEVICE, Service

    port = free_port()
    router_conf = bus.make_config(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    conf = bus.make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    got: list[str] = []
    most = DECLARED_KEYS_PER_DEVICE
    names = [f"t/d{i}/x" for i in range(most + 3)]
    with (
        zenoh.open(router_conf),
        Service("calibration", config=conf, instance="k", limits=Limits(max_devices=1)) as service,
    ):
        service.subscribe("t/*/x", lambda key, raw: got.append(key), kind=None)
        service.subscribe("t/exact", lambda key, raw: got.append(key), kind=None)
        with zenoh.open(conf) as source:
            time.sleep(0.5)
            publishers = [
                source.declare_publisher(name, congestion_control=zenoh.CongestionControl.BLOCK)
                for name in [*names, "t/exact"]
            ]
            for _ in range(3):
                for publisher in publishers:
                    publisher.put(b"1")
            assert wait_until(lambda: len(got) == 3 * len(publishers), 10), len(got)
        declared = service.declared_keys
    assert len(declared) == most and declared <= set(names)
    assert sorted(set(got)) == sorted([*names, "t/exact"])


def test_a_wildcard_subscription_declares_no_key_of_a_refused_sample():
    """A sample refused before its handler takes it (here by ``admit``) is counted as rejected,
    and its key is not declared: a flood of refused keys takes none of the bound."""
    from services.runtime import Service

    port = free_port()
    router_conf = bus.make_config(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    conf = bus.make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    got: list[str] = []

    def admit(key: str) -> None:
        if "/bad/" in key:
            raise messages.PayloadError("refused for the test")

    with (
        zenoh.open(router_conf),
        Service("calibration", config=conf, instance="r") as service,
    ):
        service.subscribe("t/*/y", lambda key, raw: got.append(key), kind=None, admit=admit)
        with zenoh.open(conf) as source:
            time.sleep(0.5)
            for name in ("t/bad/y", "t/good/y"):
                source.declare_publisher(
                    name, congestion_control=zenoh.CongestionControl.BLOCK
                ).put(b"1")
            assert wait_until(lambda: got == ["t/good/y"], 10), got
            assert wait_until(lambda: service.counters().get("rejected") == 1, 10)
        assert service.declared_keys == {"t/good/y"}


def test_a_batched_follow_hands_over_lists_and_rejects_only_the_oversized_payloads():
    """``Service.follow(batched=True)`` hands its handler ``(key, payloads)`` for what came on
    the key in a round; every payload is counted as received, one larger than its kind may be
    is rejected on its key (check_size) and the others of its round still come, in order."""
    from common.limits import Limits
    from services.runtime import Service

    port = free_port()
    router_conf = bus.make_config(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    conf = bus.make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    limits = Limits()
    oversized = b"x" * (limits.payload_limit("mag") + 1)
    got: list[tuple[str, list[bytes]]] = []
    with (
        zenoh.open(router_conf),
        Service("navigation", config=conf, instance="b", limits=limits) as service,
    ):
        group = service.subscriber_group(name="batched-follow")
        assert service.follow(group, "t/dev/mag", lambda k, p: got.append((k, p)), kind="mag",
                              batched=True)  # fmt: skip
        assert not service.follow(group, "t/dev/mag", lambda k, p: None, batched=True)
        with zenoh.open(conf) as source:
            publisher = source.declare_publisher(
                "t/dev/mag", congestion_control=zenoh.CongestionControl.BLOCK
            )
            assert wait_until(lambda: publisher.matching_status.matching, 10)
            sent = [b"a", b"b", oversized, b"c", *[str(i).encode() for i in range(100)]]
            for payload in sent:
                publisher.put(payload)
            assert wait_until(lambda: sum(len(p) for _, p in got) == len(sent) - 1, 10), got
            assert wait_until(lambda: service.counters().get("received") == len(sent), 10)
        counters = service.counters()
    assert {key for key, _ in got} == {"t/dev/mag"}
    assert [payload for _, payloads in got for payload in payloads] == [
        p for p in sent if p != oversized
    ]
    assert counters["rejected"] == 1
    assert service.rejections.totals() == {"payload_too_large": 1}
