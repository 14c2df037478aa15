"""What the tests share: the real recordings, free ports, zenoh endpoints and service processes."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time
from typing import NoReturn

import pytest

PROJECT_ROOT = pathlib.Path(__file__).resolve().parent.parent
SHARED_DATA = PROJECT_ROOT.parent / "shared" / "data"


def missing_here(reason: str) -> NoReturn:
    """Skip for something this machine lacks; under CI=true, where .ci/run provides it, fail."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(reason)
    pytest.skip(reason)


def shared_data_path(rel: str) -> pathlib.Path:
    """Path of a file under ../shared/data; skips when absent, fails when absent under CI=true."""
    path = SHARED_DATA / rel
    if not path.exists():
        missing_here(f"shared recording not found: {path}")
    return path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def router_endpoint():
    """A zenoh router on a free loopback port for the test; yields its endpoint string."""
    import zenoh

    from common import bus

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = bus.make_config(mode="router", listen=[endpoint], connect=[])
    with zenoh.open(conf):
        yield endpoint


def magstep_command(*args: str) -> list[str]:
    """argv that runs `magstep ARGS` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


def start_magstep(*args: str, log_path: pathlib.Path | None = None) -> subprocess.Popen:
    """Start `magstep ARGS` as a separate process; stderr goes to log_path when given."""
    err = open(log_path, "wb") if log_path else subprocess.DEVNULL  # noqa: SIM115
    return subprocess.Popen(
        magstep_command(*args),
        cwd=PROJECT_ROOT,
        stdout=subprocess.DEVNULL,
        stderr=err,
        start_new_session=True,
    )


def run_magstep(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """Run `magstep ARGS` to completion from the project root, capturing text output."""
    return subprocess.run(
        magstep_command(*args),
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def stop_process(process: subprocess.Popen, grace_s: float = 10.0) -> None:
    """SIGTERM a process group started by start_magstep; SIGKILL it after ``grace_s``."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=5)


def wait_until(predicate, timeout_s: float = 20.0, interval_s: float = 0.1):
    """Poll predicate until it returns a truthy value or the timeout passes; returns that value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(interval_s)


def status_entries(endpoint: str) -> list[dict]:
    """What `magstep status --json` lists; empty while the bus is not reachable yet."""
    out = subprocess.run(
        magstep_command("status", "--connect", endpoint, "--json"),
        capture_output=True,
        text=True,
        timeout=30,
    )
    return json.loads(out.stdout) if out.returncode == 0 else []


def status_answers(session, key_expr: str, timeout_s: float = 1.0) -> list:
    """The status (messages.Status) of each service answering ``key_expr`` on a zenoh session."""
    from common import messages

    return [
        messages.decode(reply.ok.payload.to_bytes(), "status")
        for reply in session.get(key_expr, timeout=timeout_s)
        if reply.ok is not None
    ]


def status_answer(session, key_expr: str, timeout_s: float = 1.0):
    """The first status (messages.Status) answering ``key_expr``; None when none answered."""
    answers = status_answers(session, key_expr, timeout_s)
    return answers[0] if answers else None


def services_up(endpoint: str) -> set[str]:
    """Names of the services `magstep status` lists."""
    return {entry["service"] for entry in status_entries(endpoint)}


def run_calib(endpoint: str, *args: str) -> subprocess.CompletedProcess:
    """Run `magstep calib ARGS --connect ENDPOINT` to completion (a client of the service)."""
    return run_magstep("calib", *args, "--connect", endpoint)


def served_history(endpoint: str, device: str, timeout_s: float) -> list[dict] | bool:
    """The fits `magstep calib get --history` prints for a device, once the service answers;
    False when it did not answer within ``timeout_s``."""

    def history() -> list[dict] | bool:
        result = run_calib(endpoint, "get", "--dev", device, "--history")
        return result.returncode == 0 and json.loads(result.stdout)

    return wait_until(history, timeout_s, 0.5)


def calibration_service_answers(endpoint: str, device: str, timeout_s: float) -> bool:
    """True once `magstep calib status` gets an answer from a calibration service."""
    return wait_until(
        lambda: run_calib(endpoint, "status", "--dev", device).returncode == 0, timeout_s, 0.5
    )


class RunningEmulator:
    """An emulated MTi served on a pty at ``link`` by a thread, until :meth:`close`."""

    def __init__(self, link: str, device, faults=None) -> None:
        import threading

        from services.acquisition import emulator

        self.device = device
        self.pty = emulator.PtyLink(device, link, faults)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.pty.run, args=(self.stop.is_set,), daemon=True)
        self.thread.start()
        assert wait_until(lambda: os.path.exists(link), 10), f"no pty appeared at {link}"

    def close(self) -> None:
        """Stop serving; the pty and its link go away."""
        self.stop.set()
        self.thread.join(5)


_FIGURES: list[tuple[str, str]] = []


def pytest_configure(config: pytest.Config) -> None:
    """A kernel cache filled from other sources than these goes before any test runs it."""
    from services.navigation.kernel_cache import drop_stale_cache

    drop_stale_cache()


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Keep what passing tests marked ``figures`` printed (their measured figures)."""
    if report.when == "call" and report.passed and "figures" in report.keywords:
        text = report.capstdout.strip()
        if text:
            _FIGURES.append((report.nodeid, text))


def pytest_terminal_summary(terminalreporter) -> None:
    """Show the figures of the ``figures`` tests after the run, even under -q."""
    if not _FIGURES:
        return
    terminalreporter.section("figures measured by the tests")
    for nodeid, text in _FIGURES:
        terminalreporter.write_line(nodeid)
        for line in text.splitlines():
            terminalreporter.write_line(f"    {line}")
