"""A CPU profile of a running service process from Linux ``perf`` (Debian: linux-perf), for the
benches: on-CPU samples only, so a thread waiting in a channel, a sleep or for the GIL costs
nothing here, unlike a wall-clock stack sampler. Python frames are not resolved (CPython 3.11);
the samples are split by thread group and by what ran: the interpreter, the numba-compiled
code, numpy, zenoh, the kernel, the C library."""

from __future__ import annotations

import re
import shutil
import subprocess
from collections import Counter
from pathlib import Path

from procstat import thread_group

PERF = shutil.which("perf")

WHAT_RAN = (
    ("compiled (numba)", re.compile(r"/tmp/perf-\d+\.map|\[JIT\]")),
    ("interpreter", re.compile(r"libpython")),
    ("numpy", re.compile(r"numpy")),
    ("zenoh", re.compile(r"zenoh")),
    ("kernel", re.compile(r"kernel")),
    ("C library", re.compile(r"libc\.so|libm\.so|ld-linux")),
)
"""What a sample's code is, by the file it is in; anything else is ``other``."""

SAMPLE = re.compile(
    r"^\s*(?P<comm>\S+)\s+(?P<tid>\d+)\s+[0-9a-f]+\s+(?P<sym>.*?)\s+\((?P<dso>[^()]*)\)\s*$"
)


def record(pid: int, seconds: float, out: Path, hz: int = 499) -> subprocess.Popen:
    """Start sampling ``pid``'s threads on CPU at ``hz`` for ``seconds`` into ``out``."""
    if PERF is None:
        raise FileNotFoundError("perf is not installed (Debian: linux-perf)")
    return subprocess.Popen(
        [
            PERF,
            "record",
            "-F",
            str(hz),
            "-o",
            str(out),
            "-p",
            str(pid),
            "--",
            "sleep",
            str(seconds),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def what_ran(dso: str) -> str:
    for name, pattern in WHAT_RAN:
        if pattern.search(dso):
            return name
    return "other"


def summary(path: Path, seconds: float, hz: int = 499) -> dict:
    """The samples of a ``record`` file: per thread group and what ran, in % of a core, and the
    top symbols of the Python threads."""
    text = subprocess.run(
        [PERF, "script", "-i", str(path), "-F", "comm,tid,ip,sym,dso", "-G"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    split: Counter[tuple[str, str]] = Counter()
    symbols: Counter[str] = Counter()
    for line in text.splitlines():
        found = SAMPLE.match(line)
        if found is None:
            continue
        group = thread_group(found["comm"])
        ran = what_ran(found["dso"])
        split[(group, ran)] += 1
        if group == "python":
            symbols[f"{found['sym'][:80]} ({ran})"] += 1
    per_core = 100.0 / (hz * seconds)
    return {
        "split": {key: count * per_core for key, count in split.items()},
        "symbols": {key: count * per_core for key, count in symbols.most_common(12)},
    }


def print_summary(label: str, found: dict) -> None:
    split = found["split"]
    groups = sorted(
        {g for g, _ in split}, key=lambda g: -sum(v for (h, _), v in split.items() if h == g)
    )
    print(f"  {label}: CPU (% of a core) by thread group and what ran")
    for group in groups:
        parts = sorted(((r, v) for (g, r), v in split.items() if g == group), key=lambda x: -x[1])
        total = sum(v for _, v in parts)
        print(
            f"    {group} {total:.1f}%: " + ", ".join(f"{r} {v:.1f}%" for r, v in parts if v >= 0.1)
        )
    print("    its Python threads' top symbols:")
    for name, value in found["symbols"].items():
        print(f"      {value:5.1f}%  {name}")
