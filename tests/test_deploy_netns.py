"""Three hosts on one machine: Linux network namespaces for the router, sensor and processing
hosts, joined by veth pairs to a bridge in a fourth namespace. Every address is private and lives
only inside namespaces this test creates and deletes; the machine's own network is not touched.
Needs root and `ip`; skipped otherwise."""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess

import pytest
from conftest import magstep_command, wait_until
from deployment import SCRIPTS, ZENOH_DIR, ProcessGroup, json_lines, services_listed

pytestmark = pytest.mark.e2e

SUBNET = "10.213.77"
HOSTS = {"router": 1, "sensor": 2, "processing": 3}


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
            here, there = f"port{i}", f"eth{i}"
            self._must("-n", lan, "link", "add", here, "type", "veth", "peer", "name", there)
            self._must("-n", lan, "link", "set", there, "netns", self.ns(host))
            self._must("-n", lan, "link", "set", here, "master", "br0", "up")
            self._must("-n", self.ns(host), "addr", "add", f"{self.address(host)}/24", "dev", there)
            self._must("-n", self.ns(host), "link", "set", there, "up")

    def destroy(self) -> None:
        for name in reversed(self.created):
            ip("netns", "del", name)


@pytest.fixture
def lan():
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    net = Lan(f"ms{os.getpid()}")
    try:
        net.build()
    except RuntimeError as exc:
        net.destroy()
        pytest.skip(f"network namespaces are not available here: {exc}")
    yield net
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

    def status(self, host: str, config: pathlib.Path) -> set[str]:
        """The services `magstep status` lists from ``host``."""
        return services_listed(config, prefix=self.prefix(host))


@pytest.fixture
def hosts(lan, tmp_path):
    running = Hosts(lan, tmp_path)
    yield running
    running.stop()


def test_router_sensor_and_processing_hosts_in_separate_network_namespaces(lan, hosts, tmp_path):
    router_address = lan.address("router")
    # client.json5 as a deployment edits it: the router host's address in place of the
    # placeholder, the port as shipped.
    client = tmp_path / "client.json5"
    text = (ZENOH_DIR / "client.json5").read_text()
    assert "router.site.example" in text
    client.write_text(text.replace("router.site.example", router_address))

    hosts.run("router", "router", ["sh", str(SCRIPTS / "router.sh")])
    assert wait_until(lambda: "router" in hosts.status("sensor", client), 120), hosts.log("router")

    tap, tap_out = hosts.run(
        "processing", "tap",
        magstep_command("tap", "--config", str(client), "magstep/dev/*/mag/raw", "--count", "3"),
    )  # fmt: skip
    assert wait_until(lambda: "tap" in hosts.status("processing", client), 120), hosts.log("tap")
    hosts.run(
        "sensor", "sensor",
        ["sh", str(SCRIPTS / "sensor-host.sh"), router_address, "emulate", "left-foot"],
        env={"ZENOH_CONFIG": str(client)},
    )  # fmt: skip
    tap.wait(120)
    received = json_lines(tap_out)
    assert len(received) >= 3, hosts.log("sensor") + hosts.log("tap")
    assert {x["key"] for x in received} == {"magstep/dev/left-foot/mag/raw"}
    assert {"router", "acquisition"} <= hosts.status("processing", client)
