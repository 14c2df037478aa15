"""`magstep status` names the services it saw that are gone (from the router's presence watch),
with a real router and services as separate processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess

import pytest
import zenoh
from conftest import free_port, magstep_command, status_answers, wait_until
from deployment import ProcessGroup

from common import bus

pytestmark = pytest.mark.e2e


@pytest.fixture
def processes(tmp_path):
    procs = ProcessGroup(tmp_path, grace_s=10)
    yield procs
    procs.stop()


def test_status_names_a_killed_service_unreachable_and_keeps_listing_the_others(
    tmp_path, processes
):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    processes.magstep("router", "router", "--listen", endpoint, "--instance", "hub")
    assert wait_until(lambda: "routing listen=" in processes.log("router"), 60)
    tap = processes.magstep(
        "tap", "tap", "magstep/dev/*/imu", "--connect", endpoint, "--instance", "tap-host-b"
    )
    processes.magstep(
        "tap2", "tap", "magstep/dev/*/pose", "--connect", endpoint, "--instance", "tap-host-c"
    )

    def status() -> tuple[dict[str, str], str]:
        out = subprocess.run(
            magstep_command("status", "--connect", endpoint, "--json", "--gone"),
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        if out.returncode:
            return {}, out.stderr
        return {e["instance"]: e["state"] for e in json.loads(out.stdout)}, out.stderr

    assert wait_until(lambda: status()[0].get("tap-host-b") == "up", 60), processes.log("tap")
    os.kill(tap.pid, signal.SIGKILL)
    tap.wait(10)
    assert wait_until(lambda: status()[0].get("tap-host-b") == "unreachable", 60), status()
    states, stderr = status()
    assert states["hub"] == "up" and states["tap-host-c"] == "up"
    assert "unreachable: tap/tap-host-b@" in stderr
    plain = subprocess.run(
        magstep_command("status", "--connect", endpoint, "--json"),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert "tap-host-b" not in {e["instance"] for e in json.loads(plain.stdout)}
    table = subprocess.run(
        magstep_command("status", "--connect", endpoint),
        capture_output=True, text=True, timeout=60,
    ).stdout  # fmt: skip
    assert any("tap-host-b" in line and "unreachable" in line for line in table.splitlines())


def test_router_status_lists_the_gone_from_its_first_answer(tmp_path, processes):
    """The router's status carries its presence watch (``gone``) in every answer, polled every
    10 ms from its start: the watch is made before status is declared, where it used to be
    added to a service already answering."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    answers: list[dict] = []
    processes.magstep("router", "router", "--listen", endpoint, "--instance", "hub")
    with zenoh.open(bus.make_config(connect=[endpoint])) as session:

        def answered() -> bool:
            answers.extend(s.details for s in status_answers(session, "magstep/status/router/hub"))
            return len(answers) >= 20

        assert wait_until(answered, 60, 0.01), processes.log("router")
    without = [sorted(a) for a in answers if "gone" not in a]
    assert not without, f"{len(without)} of {len(answers)} answers lacked 'gone': {without[:3]}"
