"""deploy/multi-host on one machine: the router host, sensor host and processing host scripts
with the client config pointed at loopback; messages cross from the emulated MTi to a tap that
is a client of the router, and every service shows in `magstep status`."""

from __future__ import annotations

import json
import os
import signal
import subprocess

import pytest
from conftest import free_port, magstep_command, wait_until
from deployment import SCRIPTS, ProcessGroup, json_lines, localise, run_status, services_listed

pytestmark = pytest.mark.e2e


@pytest.fixture
def scripts(tmp_path):
    running = ProcessGroup(tmp_path, grace_s=20)
    yield running
    running.stop()


def test_scripts_refuse_to_run_without_a_router_address():
    for name in ("sensor-host.sh", "processing-host.sh"):
        out = subprocess.run(["sh", str(SCRIPTS / name)], capture_output=True, text=True)
        assert out.returncode == 2 and "usage" in out.stderr, name


def test_a_sensor_host_reaches_a_client_tap_through_the_router_host(tmp_path, scripts):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    client = localise("client.json5", tmp_path, port)
    scripts.start("router", ["sh", str(SCRIPTS / "router.sh"), endpoint])
    assert wait_until(lambda: "router" in services_listed(client), 120), scripts.log("router")
    scripts.start(
        "tap",
        magstep_command("tap", "--config", str(client), "magstep/dev/*/imu", "--count", "3"),
    )
    assert wait_until(lambda: "tap" in services_listed(client), 120), scripts.log("tap")
    scripts.start(
        "sensor",
        ["sh", str(SCRIPTS / "sensor-host.sh"), f"127.0.0.1:{port}", "emulate", "left-foot"],
        env={"ZENOH_CONFIG": str(client)},
    )
    tap = scripts.procs[1]
    tap.wait(60)
    received = json_lines(tmp_path / "tap.out")
    assert len(received) >= 3, scripts.log("sensor") + scripts.log("tap")
    assert {x["key"] for x in received} == {"magstep/dev/left-foot/imu"}
    assert all(x["type"] == "imu" and len(x["counter"]) >= 1 for x in received)
    entries = json.loads(run_status(client).stdout)
    assert {"router", "acquisition"} <= {e["service"] for e in entries}


def test_the_processing_host_runs_its_services_and_stops_them_on_sigterm(tmp_path, scripts):
    port = free_port()
    client = localise("client.json5", tmp_path, port)
    data = tmp_path / "data"
    scripts.start("router", ["sh", str(SCRIPTS / "router.sh"), f"tcp/127.0.0.1:{port}"])
    processing, _ = scripts.start(
        "processing",
        ["sh", str(SCRIPTS / "processing-host.sh"), f"127.0.0.1:{port}", str(data)],
        env={"ZENOH_CONFIG": str(client)},
    )
    scripts.start(
        "sensor",
        ["sh", str(SCRIPTS / "sensor-host.sh"), f"127.0.0.1:{port}", "emulate", "left-foot"],
        env={"ZENOH_CONFIG": str(client)},
    )
    wanted = {"router", "acquisition", "calibration", "navigation", "recorder"}
    everyone = wait_until(lambda: wanted <= services_listed(client), 120)
    assert everyone, f"{services_listed(client)}; " + "".join(
        (data / "logs" / f"{s}.log").read_text() for s in ("calibration", "recorder")
    )

    def counters():
        return {e["service"]: e["counters"] for e in json.loads(run_status(client).stdout)}

    flowing = wait_until(
        lambda: (
            (c := counters()).get("navigation", {}).get("poses", 0) > 0
            and c.get("recorder", {}).get("written", 0) > 0
            and c
        ),
        120,
    )
    assert flowing, counters()

    os.kill(processing.pid, signal.SIGTERM)
    assert processing.wait(30) == 0
    for service in ("calibration", "navigation", "recorder"):
        assert "stopped counters=" in (data / "logs" / f"{service}.log").read_text(), service
    assert list((data / "mcap").glob("*.mcap")), "the recorder wrote no MCAP file"
    left = wait_until(lambda: not ({"calibration", "navigation"} & services_listed(client)), 120)
    assert left, services_listed(client)
