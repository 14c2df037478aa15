"""What the benches of one service as a process against a relay share (bench_calib_service,
bench_nav_service): their command line, the counter of what reaches the bench, and the CPU
split they print."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common import bus  # noqa: E402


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


class ArrivalCounter:
    """Samples of ``key_expr`` arriving at this process (bus.ChannelSubscriber, its own
    thread); the keys in ``declare`` declared on the session first, as the services declare
    theirs (none: a wildcard subscriber that declares nothing)."""

    def __init__(
        self, session: zenoh.Session, key_expr: str, declare: tuple[str, ...] = ()
    ) -> None:
        self.count = 0
        self._declared = [session.declare_keyexpr(key) for key in declare]
        self._sub = bus.ChannelSubscriber(session, key_expr, self._one, capacity=100_000)

    def _one(self, _sample: zenoh.Sample) -> None:
        self.count += 1

    def close(self) -> None:
        self._sub.close(1.0)
