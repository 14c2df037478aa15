"""A site on five hosts: Linux network namespaces for the router, the sensor host, the calibration
host, the processing host (navigation and recorder) and a user's host, joined by veth pairs to a
bridge in a sixth namespace, with the shipped scripts and the site's configs from make-site.sh (TLS,
user/password, access control, one identity per service). Every address is private and lives only
inside namespaces this test creates and deletes, on success or failure; the machine's own network
is not touched. Needs root and `ip`; skipped otherwise.

Each host in turn loses its link for PARTITION_S (longer than the 2 s lease): the streams between
the others must keep flowing with no gap over 1 s, `magstep status` must name the cut-off services
and still answer for the rest, and the host must be back within 3 s of its link. The router is
restarted the same way. At the end the recorder's files hold every imu and mag/raw sample."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pytest
from conftest import PROJECT_ROOT, magstep_command, missing_here, wait_until
from deployment import (
    ACL_MATRIX,
    DEVICE,
    SCRIPTS,
    ProcessGroup,
    arrivals,
    longest_gap,
    make_site,
    run_status,
    services_listed,
)

pytestmark = [pytest.mark.e2e, pytest.mark.figures]

SUBNET = "10.213.77"
HOSTS = {"router": 1, "sensor": 2, "calibration": 3, "processing": 4, "user": 5}
PARTITION_S = 4.0
MAX_GAP_S = 1.0
"""No stream between the remaining hosts may stop for longer while one host is cut off. (With
zenoh's two reader threads the router stopped forwarding for as long as the lost host's links
took to close under their 10 s SO_LINGER; `magstep router` runs eight: deploy/README.md.)"""
MAX_RECONNECT_S = 3.0
# Where each stream starts and which hosts it passes through before the router fans it out.
# (mag/corrected flows once a calibration is active; this site has none yet.)
STREAMS = {
    f"magstep/dev/{DEVICE}/imu": {"sensor"},
    f"magstep/dev/{DEVICE}/mag/raw": {"sensor"},
    f"magstep/dev/{DEVICE}/pose": {"sensor", "processing"},
}
# What the user's probe sees first of a host that is back: its stream, or its service's token.
HOST_BACK = {
    "sensor": f"magstep/dev/{DEVICE}/imu",
    "calibration": "put:magstep/alive/calibration/calibration-calibration",
    "processing": f"magstep/dev/{DEVICE}/pose",
    "user": f"magstep/dev/{DEVICE}/imu",
}
HOST_SERVICES = {
    "sensor": {"acquisition"},
    "calibration": {"calibration"},
    "processing": {"navigation", "recorder"},
    "user": set(),
}
PROBES = ("user", "processing")


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


class Lan:
    """Namespaces ``{tag}-{host}`` with ``{SUBNET}.N/24`` on a bridge in ``{tag}-lan``."""

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.created: list[str] = []

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def address(self, host: str) -> str:
        return f"{SUBNET}.{HOSTS[host]}"

    def _must(self, *args: str) -> None:
        out = ip(*args)
        if out.returncode != 0:
            raise RuntimeError(f"ip {' '.join(args)}: {out.stderr.strip()}")

    def build(self) -> None:
        lan = self.ns("lan")
        for host in ["lan", *HOSTS]:
            self._must("netns", "add", self.ns(host))
            self.created.append(self.ns(host))
            self._must("-n", self.ns(host), "link", "set", "lo", "up")
        self._must("-n", lan, "link", "add", "br0", "type", "bridge")
        self._must("-n", lan, "link", "set", "br0", "up")
        for i, host in enumerate(HOSTS):
            # Created inside the lan namespace, one end moved to the host's: never in ours.
            here, there = f"port{i}", "eth0"
            self._must("-n", lan, "link", "add", here, "type", "veth", "peer", "name", there)
            self._must("-n", lan, "link", "set", there, "netns", self.ns(host))
            self._must("-n", lan, "link", "set", here, "master", "br0", "up")
            self._must("-n", self.ns(host), "addr", "add", f"{self.address(host)}/24", "dev", there)
            self._must("-n", self.ns(host), "link", "set", there, "up")

    def link(self, host: str, up: bool) -> None:
        """Cut (or restore) ``host``'s only link to the others."""
        self._must("-n", self.ns(host), "link", "set", "eth0", "up" if up else "down")

    def destroy(self) -> None:
        for name in reversed(self.created):
            ip("netns", "del", name)
        self.created = []


@pytest.fixture
def lan():
    if shutil.which("ip") is None:
        missing_here("the ip command (iproute2) is not installed")
    if os.geteuid() != 0:
        missing_here("network namespaces need root")
    if shutil.which("openssl") is None:
        missing_here("openssl is not installed (make-site.sh needs it)")
    net = Lan(f"ms{os.getpid()}")
    try:
        net.build()
    except RuntimeError as exc:
        net.destroy()
        missing_here(f"network namespaces are not available here: {exc}")
    try:
        yield net
    finally:
        net.destroy()


class Hosts(ProcessGroup):
    """Processes in the namespaces of a Lan."""

    def __init__(self, net: Lan, tmp_path: pathlib.Path) -> None:
        super().__init__(tmp_path, grace_s=20)
        self.net = net

    def prefix(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.net.ns(host)]

    def run(
        self, host: str, label: str, argv: list[str], env: dict[str, str] | None = None
    ) -> tuple[subprocess.Popen, pathlib.Path]:
        """Start ``argv`` on ``host``."""
        return self.start(label, [*self.prefix(host), *argv], env)

    def status(self, host: str, config: pathlib.Path) -> dict[str, str]:
        """``{service/instance: state}`` as `magstep status` lists it from ``host``."""
        out = run_status(config, "--gone", prefix=self.prefix(host))
        if out.returncode != 0:
            return {"error": out.stderr[-2000:]}
        return {f"{e['service']}/{e['instance']}": e["state"] for e in json.loads(out.stdout)}


@pytest.fixture
def hosts(lan, tmp_path):
    running = Hosts(lan, tmp_path)
    try:
        yield running
    finally:
        running.stop()


def start_site(lan: Lan, hosts: Hosts, tmp_path: pathlib.Path) -> tuple[pathlib.Path, dict]:
    """Router, sensor (emulated MTi), calibration and processing hosts as the scripts start them,
    each service under its own identity; the config folder and the scripts' environment."""
    router = lan.address("router")
    zenoh_dir = make_site(tmp_path / "site", router, 7447)
    env = {"ZENOH_CONFIG_DIR": str(zenoh_dir)}
    reader = zenoh_dir / "reader.json5"
    hosts.run("router", "router", ["sh", str(SCRIPTS / "router.sh")], {**env, "INSTANCE": "hub"})
    assert wait_until(lambda: "router" in services_listed(reader, hosts.prefix("user")), 120), (
        hosts.log("router")
    )
    for host, services in (("calibration", "calibration"), ("processing", "navigation recorder")):
        hosts.run(
            host, host, ["sh", str(SCRIPTS / "processing-host.sh"), router, str(tmp_path / host)],
            {**env, "SERVICES": services, "INSTANCE_PREFIX": host},
        )  # fmt: skip
    hosts.run(
        "sensor", "sensor", ["sh", str(SCRIPTS / "sensor-host.sh"), router, "emulate", DEVICE],
        {**env, "INSTANCE": "sensor-acquisition"},
    )  # fmt: skip
    return zenoh_dir, env


def start_probes(hosts: Hosts, zenoh_dir: pathlib.Path, tmp_path: pathlib.Path) -> dict:
    paths = {}
    for host in PROBES:
        paths[host] = tmp_path / f"arrivals-{host}.txt"
        paths[host].write_text("")
        hosts.run(
            host, f"probe-{host}",
            [sys.executable, str(PROJECT_ROOT / "tests" / "deployment.py"), "probe",
             str(zenoh_dir / "reader.json5"), str(paths[host]), *STREAMS],
        )  # fmt: skip
    return paths


def first_arrival_after(path: pathlib.Path, key: str, t: float) -> float | None:
    later = [x for x in arrivals(path).get(key, []) if x > t]
    return min(later) if later else None


def back_after(path: pathlib.Path, key: str, t: float, timeout_s: float = 30) -> float | None:
    """Seconds from ``t`` to the first arrival of ``key`` in a probe's file (None: not within
    ``timeout_s``)."""
    if not wait_until(lambda: first_arrival_after(path, key, t), timeout_s):
        return None
    return first_arrival_after(path, key, t) - t


def test_a_lost_host_or_router_stalls_no_one_and_the_recorder_ends_with_every_sample(
    lan, hosts, tmp_path
):
    zenoh_dir, _ = start_site(lan, hosts, tmp_path)
    reader = zenoh_dir / "reader.json5"
    probes = start_probes(hosts, zenoh_dir, tmp_path)

    def flowing(since: float) -> bool:
        return all(first_arrival_after(probes[p], key, since) for p in PROBES for key in STREAMS)

    up = wait_until(lambda: flowing(time.time() - 1.0), 180)
    assert up, {h: hosts.log(h) for h in ("sensor", "calibration", "processing")} | {
        "status": hosts.status("user", reader)
    }
    time.sleep(2.0)

    figures = []
    for cut in ("processing", "calibration", "user", "sensor"):
        watcher = "processing" if cut == "user" else "user"
        t_down = time.time()
        lan.link(cut, up=False)
        time.sleep(2.5)  # past the 2 s lease: the router has dropped the cut-off host

        def cut_off_named(watcher: str = watcher, cut: str = cut) -> dict | None:
            found = hosts.status(watcher, reader)
            gone = {k.split("/")[0] for k, v in found.items() if v == "unreachable"}
            return found if gone >= HOST_SERVICES[cut] else None

        states = wait_until(cut_off_named, 10.0, 0.5) or hosts.status(watcher, reader)
        time.sleep(max(0.0, t_down + PARTITION_S - time.time()))
        t_up = time.time()
        lan.link(cut, up=True)
        back_s = back_after(probes["user"], HOST_BACK[cut], t_up)
        assert back_s is not None, f"{cut} did not come back"
        t_end = time.time() + 0.5
        time.sleep(0.5)
        for probe_host in PROBES:
            if probe_host == cut:
                continue
            seen = arrivals(probes[probe_host])
            for key, path in STREAMS.items():
                if cut in path:
                    continue
                gap = longest_gap(seen.get(key, []), t_down, t_end)
                figures.append((cut, probe_host, key, gap, t_up - t_down))
                print(f"partition host={cut} probe={probe_host} key={key} longest_gap_s={gap:.3f}")
        print(f"partition host={cut} down_s={t_up - t_down:.1f} back_after_s={back_s:.3f}")
        gone = {k for k, v in states.items() if v == "unreachable"}
        present = {k for k, v in states.items() if v == "up"}
        print(f"partition host={cut} status_unreachable={sorted(gone)} status_up={sorted(present)}")
        assert {k.split("/")[0] for k in gone} >= HOST_SERVICES[cut], (cut, states)
        others = set().union(*(v for h, v in HOST_SERVICES.items() if h != cut)) | {"router"}
        assert {k.split("/")[0] for k in present} >= others - HOST_SERVICES[cut], (cut, states)
        assert back_s <= MAX_RECONNECT_S, (cut, back_s)
        time.sleep(1.5)

    # The router restarts: everyone reconnects on their own.
    router_proc = hosts.procs[0]
    os.killpg(router_proc.pid, signal.SIGTERM)
    router_proc.wait(20)
    t_stop = time.time()
    log = hosts.tmp_path / "router-again.log"
    hosts.run("router", "router-again", ["sh", str(SCRIPTS / "router.sh")],
              {"ZENOH_CONFIG_DIR": str(zenoh_dir), "INSTANCE": "hub"})  # fmt: skip
    assert wait_until(lambda: "routing listen=" in log.read_text(), 60), log.read_text()
    t_listening = time.time()
    stopped_s = t_listening - t_stop
    for key in (f"magstep/dev/{DEVICE}/imu", f"magstep/dev/{DEVICE}/pose"):
        back_s = back_after(probes["user"], key, t_listening)
        print(f"router_restart key={key} stopped_s={stopped_s:.1f} back_after_s={back_s}")
        assert back_s is not None and back_s <= MAX_RECONNECT_S, (key, back_s)

    over = [f for f in figures if f[3] > MAX_GAP_S]
    print(f"partitions: {len(figures) - len(over)} of {len(figures)} stream gaps within the "
          f"{MAX_GAP_S:.0f} s target; over it: {over}")  # fmt: skip
    assert not over, over

    # Every sample in the recorder's files: stop the source, let the recorder fetch, stop it.
    time.sleep(2.0)
    sensor = next(p for p in hosts.procs if "sensor-host.sh" in " ".join(p.args))
    os.killpg(sensor.pid, signal.SIGTERM)
    sensor.wait(20)
    recorder_log = tmp_path / "processing" / "logs" / "recorder.log"
    time.sleep(3.0)
    processing = next(p for p in hosts.procs if str(tmp_path / "processing") in " ".join(p.args))
    os.killpg(processing.pid, signal.SIGTERM)
    processing.wait(30)
    from common.io import mcap_reader

    counters: dict[str, list[int]] = {"imu": [], "mag/raw": []}
    for path in sorted((tmp_path / "processing" / "mcap").glob("*.mcap")):
        found, _ = mcap_reader.read_device_blocks(path, {"imu": "imu", "mag/raw": "mag"})
        for stream in counters:
            counters[stream] += [int(c) for m in found[stream].get(DEVICE, []) for c in m.counter]
    text = recorder_log.read_text()
    print(f"recorder backfill_lines={text.count('backfill key=')} ")
    for stream, values in counters.items():
        unique = sorted(set(values))
        missing = (unique[-1] - unique[0] + 1) - len(unique)
        print(
            f"recorder stream={stream} samples={len(unique)} first={unique[0]} "
            f"last={unique[-1]} missing={missing} duplicates={len(values) - len(unique)}"
        )
        assert missing == 0, (stream, text[-3000:])


def test_the_acl_matrix_and_forged_presence_between_hosts(lan, hosts, tmp_path):
    router = lan.address("router")
    zenoh_dir = make_site(tmp_path / "site", router, 7447)
    env = {"ZENOH_CONFIG_DIR": str(zenoh_dir)}
    hosts.run("router", "router", ["sh", str(SCRIPTS / "router.sh")], env)
    reader = zenoh_dir / "reader.json5"
    assert wait_until(lambda: "router" in services_listed(reader, hosts.prefix("user")), 120)
    out = subprocess.run(
        [*hosts.prefix("user"), sys.executable, "-c",
         "import json, pathlib, sys; sys.path[:0] = ['tests', '.']; import deployment; "
         f"print(json.dumps(deployment.acl_matrix(pathlib.Path({str(zenoh_dir)!r}))))"],
        cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    results = json.loads(out.stdout.splitlines()[-1])
    for r in results:
        print(f"acl identity={r['identity']} action={r['action']} key={r['key']} "
              f"allowed={r['allowed']} seen={r['seen']}")  # fmt: skip
    assert len(results) == len(ACL_MATRIX)
    assert not [r for r in results if r["allowed"] != r["seen"]]

    # A reader on the user host forges a navigation service; an operator's status does not list it.
    hosts.run(
        "user", "forger",
        [sys.executable, "-c",
         "import time, zenoh; s = zenoh.open(zenoh.Config.from_file(" + repr(str(reader)) + ")); "
         "t = s.liveliness().declare_token('magstep/alive/navigation/forged'); "
         "q = s.declare_queryable('magstep/status/navigation/forged', "
         "lambda q: q.reply(q.key_expr, b'forged')); time.sleep(600)"],
    )  # fmt: skip
    hosts.run("processing", "real", magstep_command(
        "navigate", "serve", "--config", str(zenoh_dir / "navigation.json5"),
        "--instance", "real"))  # fmt: skip
    operator = zenoh_dir / "operator.json5"
    assert wait_until(lambda: "navigation/real" in hosts.status("calibration", operator), 60)
    time.sleep(1.0)
    states = hosts.status("calibration", operator)
    print(f"status as operator: {states}")
    assert "navigation/forged" not in states and states["navigation/real"] == "up"
