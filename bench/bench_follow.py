"""What a followed key costs the thread that reads it: a sample at a time or a round's list.

Navigation reads the imu of every device it owns on one thread (bus.SubscriberGroup, one key
per device, ``Service.follow``). Per number of devices N, a publisher process sends N devices'
imu at 400 Hz (and their mag/raw, as acquisition does) on a loopback router; this process
follows the N imu keys on one group and keeps each payload for the group's flush, as
navigation's handlers do:

- ``per sample``: each sample through the per-sample wrapper (``Service.follow``), its size
  checked by the handler, kept as (key, payload);
- ``batched``: each key's samples of a round as one list (``Service.follow(batched=True)``),
  kept as (key, payloads).

It prints the group thread's CPU µs per sample (its own thread time, idle rounds included),
the two alternated in the same run, and their ratio.

    .venv/bin/python bench/bench_follow.py
    .venv/bin/python bench/bench_follow.py --counts 10,50 --seconds 5 --runs 2
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402
from bench_pipeline import free_port  # noqa: E402

from common import bus, keys  # noqa: E402
from common.limits import check_size  # noqa: E402
from services.acquisition.emulator.fleet import device_names  # noqa: E402
from services.runtime import Service  # noqa: E402

WARMUP_S = 1.5
MODES = ("per sample", "batched")


class Reader:
    """What the group's handlers kept since the last flush, and the group thread's CPU time
    (``time.thread_time``, taken in the flush) over the samples flushed after the warm-up."""

    def __init__(self) -> None:
        self.arrived: list = []
        self.samples = 0
        self.start: tuple[float, int] | None = None
        self.last: tuple[float, int] | None = None
        self.measuring = False

    def one(self, key: str, payload: bytes) -> None:
        check_size("imu", len(payload))
        self.arrived.append((key, payload))

    def many(self, key: str, payloads: list[bytes]) -> None:
        self.arrived.append((key, payloads))
        self.samples += len(payloads) - 1

    def flush(self) -> None:
        self.samples += len(self.arrived)
        self.arrived = []
        if self.measuring:
            now = (time.thread_time(), self.samples)
            if self.start is None:
                self.start = now
            self.last = now

    def us_per_sample(self) -> float:
        if self.start is None or self.last is None or self.last[1] <= self.start[1]:
            return float("nan")
        return 1e6 * (self.last[0] - self.start[0]) / (self.last[1] - self.start[1])


def run(endpoint: str, n: int, seconds: float, mode: str, folder: Path) -> tuple[float, int]:
    """CPU µs per sample of the group thread following N imu keys in ``mode``, and the samples
    it measured over."""
    reader = Reader()
    conf = bus.make_config(connect=[endpoint])
    with Service("navigation", config=conf, instance=f"follow-{n}") as service:
        group = service.subscriber_group(flush=reader.flush, name="sub:devices")
        for name in device_names(n):
            key = keys.imu("magstep", name)
            if mode == "batched":
                service.follow(group, key, reader.many, kind="imu", batched=True)
            else:
                service.follow(group, key, reader.one)
        publisher = subprocess.Popen(
            [sys.executable, str(ROOT / "bench" / "bench_pipeline.py"), "--publish",
             "--endpoint", endpoint, "--n", str(n), "--seconds", str(seconds + WARMUP_S),
             "--rate", "400", "--sent", str(folder / f"sent-{n}.npy")],
            cwd=ROOT, start_new_session=True,
        )  # fmt: skip
        try:
            time.sleep(0.5 + WARMUP_S)
            reader.measuring = True
            time.sleep(seconds)
            reader.measuring = False
        finally:
            publisher.wait(seconds + 120)
    measured = (
        0 if reader.start is None or reader.last is None else reader.last[1] - reader.start[1]
    )
    return reader.us_per_sample(), measured


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", default="10,50", help="numbers of devices")
    parser.add_argument("--seconds", type=float, default=5.0, help="measured window per run")
    parser.add_argument("--runs", type=int, default=2, help="runs of each mode, alternated")
    args = parser.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(bus.make_config(mode="router", listen=[endpoint], connect=[]))
    print(f"bench_follow: the group thread's CPU µs per imu sample, {args.runs} runs of each "
          f"mode alternated, {args.seconds:.0f} s each")  # fmt: skip
    try:
        with tempfile.TemporaryDirectory(prefix="magstep-bench-follow-") as folder:
            for n in (int(c) for c in args.counts.split(",")):
                figures: dict[str, list[float]] = {mode: [] for mode in MODES}
                for _ in range(args.runs):
                    for mode in MODES:
                        us, samples = run(endpoint, n, args.seconds, mode, Path(folder))
                        figures[mode].append(us)
                        print(f"  N={n:3d} {mode:10s} {us:7.2f} us/sample over {samples} samples",
                              flush=True)  # fmt: skip
                per_sample, batched = (min(figures[mode]) for mode in MODES)
                print(f"N={n:3d}: per sample {per_sample:.2f} us, batched {batched:.2f} us "
                      f"(best of {args.runs}), ratio {batched / per_sample:.2f}")  # fmt: skip
    finally:
        router.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
