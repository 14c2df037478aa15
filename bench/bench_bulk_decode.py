"""The bulk reader of one-sample payloads against decoding them one at a time, by batch size.

A service decodes what its subscription took off the bus at once: live, that is often a batch of
one. Per batch size, the CPU µs per payload of ``bulk_decode.decode_each`` (imu and mag, the
fleet emulator's payloads) and of ``messages.decode`` with ``limits.check_message`` on the same
payloads (the baseline, in the same run), and their ratio; best of three passes.

    .venv/bin/python bench/bench_bulk_decode.py
    .venv/bin/python bench/bench_bulk_decode.py --sizes 1,4,25,100 --payloads 20000
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common import bulk_decode, messages  # noqa: E402
from common.limits import check_message  # noqa: E402
from services.acquisition.emulator.fleet import FleetWalk  # noqa: E402


def one_by_one(batch: list[bytes], kind: str) -> None:
    for payload in batch:
        check_message(messages.decode(payload, kind))


def us_per_payload(
    read: Callable[[list[bytes], str], object], batches: list[list[bytes]], kind: str
) -> float:
    """CPU µs per payload of ``read`` over every batch, best of three passes."""
    count = sum(len(batch) for batch in batches)
    best = float("inf")
    for _ in range(3):
        started = time.process_time()
        for batch in batches:
            read(batch, kind)
        best = min(best, time.process_time() - started)
    return best / count * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,4,25,100", help="batch sizes")
    parser.add_argument("--payloads", type=int, default=20000, help="payloads per kind")
    args = parser.parse_args()
    fleet = FleetWalk(1, args.payloads / 400.0 + 1.0, 400.0)
    count = min(args.payloads, fleet.samples)
    payloads = {
        "imu": [fleet.imu_payload(0, i, 1.7e9 + i / 400.0) for i in range(count)],
        "mag": [fleet.mag_payload(0, i, 1.7e9 + i / 400.0, True) for i in range(count)],
    }
    for kind, batch in payloads.items():
        bulk_decode.decode_each(batch[:10], kind)
    print(f"bench_bulk_decode: {count} one-sample payloads per kind, CPU µs per payload, best of 3")
    for size in (int(s) for s in args.sizes.split(",")):
        for kind, every in payloads.items():
            batches = [every[i : i + size] for i in range(0, count, size)]
            bulk = us_per_payload(bulk_decode.decode_each, batches, kind)
            alone = us_per_payload(one_by_one, batches, kind)
            print(f"  batches of {size:>4}  {kind}: decode_each {bulk:6.2f} us, messages.decode "
                  f"+ check_message {alone:6.2f} us, ratio {bulk / alone:.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
