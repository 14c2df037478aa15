"""What the benches of one service as a process against a relay share (bench_calib_service,
bench_nav_service): their command line and the CPU split they print."""

from __future__ import annotations

import argparse


def parser(doc: str, devices: int) -> argparse.ArgumentParser:
    """The command line: ``--devices``, ``--seconds`` per measured window, ``--repeats``, and
    the hidden options the bench's relay process is started with."""
    arguments = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    arguments.add_argument("--devices", type=int, default=devices)
    arguments.add_argument("--seconds", type=float, default=10.0)
    arguments.add_argument("--repeats", type=int, default=2)
    arguments.add_argument("--relay", action="store_true", help=argparse.SUPPRESS)
    arguments.add_argument("--endpoint", help=argparse.SUPPRESS)
    return arguments


def thread_split(threads: dict[str, float]) -> str:
    """A process's CPU (cores) by thread group, as percentages of a core."""
    return ", ".join(f"{group} {100 * used:.1f}%" for group, used in threads.items())
