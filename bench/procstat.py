"""CPU time of a running process and of its threads, from /proc (Linux), for the benches."""

from __future__ import annotations

import os
from pathlib import Path

CLOCK_HZ = os.sysconf("SC_CLK_TCK")

THREAD_GROUPS = (("rx", "zenoh rx"), ("tx", "zenoh tx"), ("net", "zenoh other"),
                 ("acc", "zenoh other"), ("app", "zenoh other"))  # fmt: skip
"""zenoh's runtime threads by the start of their name; every other thread (named after the
interpreter) runs Python."""


def thread_group(name: str) -> str:
    """The group of a thread named ``name`` (THREAD_GROUPS, else python)."""
    return next((g for prefix, g in THREAD_GROUPS if name.startswith(prefix + "-")), "python")


def _stat_cpu_s(stat: str) -> float:
    """User + system CPU seconds from the text of a /proc ``stat`` file."""
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_HZ


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    return _stat_cpu_s(Path(f"/proc/{pid}/stat").read_text())


def thread_cpu_s(pid: int) -> dict[str, float]:
    """User + system CPU seconds of a process's threads so far, summed per thread name;
    threads that ended are not counted."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            spent = _stat_cpu_s((task / "stat").read_text())
        except OSError:
            continue
        out[name] = out.get(name, 0.0) + spent
    return out


def tcp_segments_sent() -> int:
    """TCP segments sent so far in this network namespace (``OutSegs`` of /proc/net/snmp):
    every connection's, loopback ones included, data and acknowledgements."""
    lines = [line.split() for line in Path("/proc/net/snmp").read_text().splitlines()]
    names, values = (line for line in lines if line[0] == "Tcp:")
    return int(values[names.index("OutSegs")])
