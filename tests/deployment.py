"""The deploy/ files on this machine: zenoh configs localised to loopback ports, `magstep status`
with a config, and groups of processes (services, taps, deploy scripts) stopped at a test's end."""

from __future__ import annotations

import itertools
import json
import os
import pathlib
import signal
import subprocess
from collections.abc import Sequence

from conftest import PROJECT_ROOT, magstep_command

ZENOH_DIR = PROJECT_ROOT / "deploy" / "zenoh"
SCRIPTS = PROJECT_ROOT / "deploy" / "multi-host"

_copies = itertools.count()

# What a deployment edits, and what a test on this machine puts instead.
PLACEHOLDERS = {
    "router.site.example:7447": "127.0.0.1:{port}",
    "0.0.0.0:7447": "127.0.0.1:{port}",
    "127.0.0.1:7447": "127.0.0.1:{port}",
    "tcp/0.0.0.0:0": "tcp/127.0.0.1:0",
}


def localise(
    name: str,
    out_dir: pathlib.Path,
    port: int,
    certs: pathlib.Path | None = None,
    users: pathlib.Path | None = None,
    replace: dict[str, str] | None = None,
) -> pathlib.Path:
    """A copy of deploy/zenoh/NAME with the router on 127.0.0.1:PORT and the given cert and user
    files; fails if anything that points off this machine or into /etc is left."""
    text = (ZENOH_DIR / name).read_text()
    for placeholder, local in PLACEHOLDERS.items():
        text = text.replace(placeholder, local.format(port=port))
    if certs is not None:
        text = text.replace("/etc/magstep/certs", str(certs))
    if users is not None:
        text = text.replace("/etc/magstep/users.txt", str(users))
    for old, new in (replace or {}).items():
        assert old in text, f"{name} no longer contains {old!r}"
        text = text.replace(old, new)
    body = "\n".join(line.split("//")[0] for line in text.splitlines())
    for left in ("router.site.example", "0.0.0.0", "/etc/magstep"):
        assert left not in body, f"{name}: {left} left after localising"
    out = out_dir / f"{pathlib.Path(name).stem}-{port}-{next(_copies)}.json5"
    out.write_text(text)
    return out


def run_status(
    config: pathlib.Path, *extra: str, prefix: Sequence[str] = ()
) -> subprocess.CompletedProcess:
    """`magstep status --config CONFIG --json EXTRA` under ``prefix`` (e.g. `ip netns exec NS`)."""
    return subprocess.run(
        [*prefix, *magstep_command("status", "--config", str(config), "--json", *extra)],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def services_listed(config: pathlib.Path, prefix: Sequence[str] = ()) -> set[str]:
    """Names of the services `magstep status` lists with CONFIG; empty when it cannot connect."""
    out = run_status(config, prefix=prefix)
    return {e["service"] for e in json.loads(out.stdout)} if out.returncode == 0 else set()


def json_lines(path: pathlib.Path) -> list[dict]:
    """The JSON objects a tap wrote, one a line."""
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


class ProcessGroup:
    """Processes started by a test, each in its own process group with its stdout in LABEL.out and
    stderr in LABEL.log under ``tmp_path``; :meth:`stop` ends them, the last started first."""

    def __init__(self, tmp_path: pathlib.Path, grace_s: float) -> None:
        self.tmp_path = tmp_path
        self.grace_s = grace_s
        self.procs: list[subprocess.Popen] = []

    def start(
        self, label: str, argv: list[str], env: dict[str, str] | None = None
    ) -> tuple[subprocess.Popen, pathlib.Path]:
        """Start ``argv`` with MAGSTEP set to this checkout's command; returns it and its stdout."""
        out = self.tmp_path / f"{label}.out"
        with open(out, "wb") as stdout, open(self.tmp_path / f"{label}.log", "wb") as stderr:
            proc = subprocess.Popen(
                argv,
                cwd=PROJECT_ROOT,
                stdout=stdout,
                stderr=stderr,
                env={**os.environ, "MAGSTEP": " ".join(magstep_command()), **(env or {})},
                start_new_session=True,
            )
        self.procs.append(proc)
        return proc, out

    def magstep(self, label: str, *args: str) -> subprocess.Popen:
        """Start `magstep ARGS`."""
        return self.start(label, magstep_command(*args))[0]

    def log(self, label: str) -> str:
        """What LABEL wrote on stderr so far."""
        path = self.tmp_path / f"{label}.log"
        return path.read_text() if path.exists() else ""

    def stop(self) -> None:
        """SIGTERM each process group still running; SIGKILL it after ``grace_s``."""
        for proc in reversed(self.procs):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(self.grace_s)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(10)
