"""`magstep up`: the whole system from one command, supervised, stopped by one signal."""

import os
import signal

import pytest
from conftest import free_port, services_up, start_magstep, status_entries, wait_until

pytestmark = pytest.mark.e2e

EVERY_SERVICE = {"up", "acquisition", "calibration", "navigation", "recorder"}


def test_up_starts_everything_restarts_a_killed_service_and_stops_on_sigterm(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data = tmp_path / "data"
    up = start_magstep(
        "up", "--listen", endpoint, "--store", str(data / "cal.sqlite"),
        "--record-dir", str(data / "rec"), "--log-dir", str(data / "logs"),
        log_path=tmp_path / "up.log",
    )  # fmt: skip
    try:
        assert wait_until(lambda: EVERY_SERVICE <= services_up(endpoint), 300), (
            f"up: {services_up(endpoint)}\\n{(tmp_path / 'up.log').read_text()[-3000:]}"
        )

        def entry(name):
            return next((e for e in status_entries(endpoint) if e["service"] == name), None)

        assert wait_until(lambda: entry("navigation")["counters"].get("poses", 0) > 50, 120)
        assert wait_until(lambda: entry("recorder")["counters"].get("written", 0) > 50, 60)
        victim = entry("acquisition")["pid"]
        os.kill(victim, signal.SIGKILL)
        back = wait_until(
            lambda: (e := entry("acquisition")) is not None and e["pid"] != victim, 60
        )
        assert back, "up did not restart the killed acquisition"
        assert entry("up")["counters"].get("restarts", 0) == 1
        assert "child_exited child=acquisition" in (tmp_path / "up.log").read_text()
        assert list((data / "rec").glob("*.mcap")), "the recorder wrote no file"
    finally:
        os.killpg(up.pid, signal.SIGTERM)
        code = up.wait(60)
    assert code == 0
    for name in ("acquisition", "calibration", "navigation", "recorder"):
        log = (data / "logs" / f"{name}.log").read_text()
        assert "signal=SIGTERM stopping" in log, name
