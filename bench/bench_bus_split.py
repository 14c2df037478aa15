"""What the bus alone costs when the same devices' imu is split over K receiving processes, as K
navigation instances split the fleet: N devices at 400 Hz, one sample per message, put in real
time by this process (the fleet emulator, as bench_pipeline's publisher puts them); K receivers,
each a process that takes only its devices' imu (one subscription per device key, the keys
declared, all read by one thread in rounds of at least 1 ms, ``bus.SubscriberGroup``, as
navigation reads them) and does nothing with it. The devices go to the receivers by rendezvous
hashing (common.placement), as navigation's do.

Printed per K: the receivers' CPU in all and per imu message, split by thread group (zenoh's
receive threads, the Python thread, zenoh's others), the publisher's CPU per message, and the
TCP segments sent per message (all of the machine's, acknowledgements included: zenoh puts
the messages that queue for one link while its sender is busy into one segment). The
receivers do no work of their own, so what K = 2 costs beyond K = 1 is the bus's: per message
taken off a link and per process. Repeats alternate K.

With ``--publishers P`` the devices are put by P processes of their own instead (device k by
process k mod P; each puts its devices' imu alone, one packed sample per message and device at
every tick, no mag/raw), nearer a fleet of separate acquisitions, whose messages to a receiver
share fewer segments; the publishers' CPU per message is then theirs summed. Messages are
counted as put (the fleet emulator puts a device's late samples as one message; the samples
per message are printed).

    .venv/bin/python bench/bench_bus_split.py                      # N = 50, K = 1, 2, two repeats
    .venv/bin/python bench/bench_bus_split.py --devices 25 --instances 1,2,3 --repeats 3
    .venv/bin/python bench/bench_bus_split.py --publishers 10       # ten publishing processes
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402
from bench_pipeline import (  # noqa: E402
    ROOT,
    free_port,
    magstep,
    sends_between,
    started_file,
    stop,
    thread_group_cpu_s,
    wait_started,
)
from process_bench import thread_split  # noqa: E402
from procstat import cpu_s, tcp_segments_sent  # noqa: E402

from common import bus, keys, placement  # noqa: E402
from common.imu_payload import ImuEncoder  # noqa: E402
from services.acquisition.emulator.fleet import FleetWalk, device_names, publish_fleet  # noqa: E402

RATE_HZ = 400.0
WARMUP_S = 3.0
NS = "magstep"
CONNECT_S = 1.5


def instance_names(k: int) -> list[str]:
    return [f"rx-{i + 1}" for i in range(k)]


def receiver_main(endpoint: str, devices: int, k: int, instance: str) -> int:
    """A receiver: the imu of the devices ``instance`` owns among ``k``, taken and dropped."""
    owners = placement.assignment(device_names(devices), instance_names(k))
    mine = [keys.imu(NS, d) for d, owner in owners.items() if owner == instance]
    with zenoh.open(bus.make_config(connect=[endpoint])) as session:
        declared = [session.declare_keyexpr(key) for key in mine]
        group = bus.SubscriberGroup(session, name="sub-split", min_round_s=0.001)

        def take(samples: list) -> None:
            for sample in samples:
                sample.payload.to_bytes()

        for key in mine:
            group.add(key, take, zenoh.handlers.FifoChannel(4096), batched=True)
        stopped = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stopped.set())
        stopped.wait()
        group.close(1.0)
        del declared
    return 0


def publisher_main(
    endpoint: str, devices: int, publishers: int, part: int, seconds: float, sent: Path
) -> int:
    """One of ``publishers`` processes: the imu of devices ``part``, ``part`` + P, ... put in
    real time for ``seconds``, one packed sample per message and device at every tick (each
    tick's sample put even when late); ``started_file(sent)`` made before the first put, and
    the put time of each sample saved to ``sent``, (devices, samples)."""
    names = device_names(devices)[part::publishers]
    encoders = [ImuEncoder(name) for name in names]
    acc, gyr = (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)
    count = int(seconds * RATE_HZ)
    times = np.full((len(names), count), np.nan)
    with zenoh.open(bus.make_config(connect=[endpoint])) as session:
        puts = [bus.declare_publisher(session, keys.imu(NS, name)) for name in names]
        time.sleep(CONNECT_S)
        started_file(sent).touch()
        start = time.monotonic()
        for index in range(count):
            delay = start + index / RATE_HZ - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for device, (encoder, publisher) in enumerate(zip(encoders, puts, strict=True)):
                now = time.time()
                publisher.put(encoder.encode(index / RATE_HZ, index, now, acc, gyr))
                times[device, index] = now
        np.save(sent, times)
        time.sleep(1.0)
    return 0


def start_publisher(
    endpoint: str, n: int, p: int, part: int, seconds: float, sent: Path
) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, __file__, "--publish-part", str(part), "--publishers", str(p),
         "--endpoint", endpoint, "--devices", str(n), "--seconds", str(seconds),
         "--sent", str(sent)],
        cwd=ROOT, start_new_session=True,
    )  # fmt: skip


def start_receiver(endpoint: str, n: int, k: int, name: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, __file__, "--receiver", name, "--endpoint", endpoint,
         "--devices", str(n), "--instances", str(k)],
        cwd=ROOT, start_new_session=True,
    )  # fmt: skip


def publisher_cpu_s(pids: list[int]) -> float:
    """CPU seconds of this process (its fleet thread, when it publishes) and of ``pids``."""
    return time.process_time() + sum(cpu_s(pid) for pid in pids)


def run(n: int, k: int, seconds: float, folder: Path, publishers: int = 0) -> dict:
    """One measured window of N devices split over ``k`` receivers, on its own router; the
    fleet put by this process (``publishers`` 0) or by that many processes, the window opened
    WARMUP_S after every publisher's first put."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    length = WARMUP_S + seconds + 1.0
    parts = [folder / f"sent-{k}-{part}.npy" for part in range(publishers)]
    started: list[subprocess.Popen] = []
    putting: list[subprocess.Popen] = []
    sent: list[np.ndarray] = []
    fleet_thread: threading.Thread | None = None
    try:
        started.append(magstep("router", "--listen", endpoint, log=folder / f"router-{k}.log"))
        time.sleep(0.5)
        receivers = []
        for name in instance_names(k):
            receivers.append(start_receiver(endpoint, n, k, name))
            started.append(receivers[-1])
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            time.sleep(CONNECT_S)
            if publishers:
                for part, path in enumerate(parts):
                    putting.append(start_publisher(endpoint, n, publishers, part, length, path))
                    started.append(putting[-1])
                for process, part in zip(putting, parts, strict=True):
                    wait_started(part, process)
            else:
                fleet = FleetWalk(n, length, RATE_HZ)
                fleet_thread = threading.Thread(
                    target=lambda: sent.append(publish_fleet(session, fleet, NS)), daemon=True
                )
                fleet_thread.start()
            time.sleep(WARMUP_S)
            pids, publisher_pids = [p.pid for p in receivers], [p.pid for p in putting]
            t0, me0, s0 = time.time(), publisher_cpu_s(publisher_pids), tcp_segments_sent()
            c0 = [cpu_s(pid) for pid in pids]
            g0 = [thread_group_cpu_s(pid) for pid in pids]
            time.sleep(seconds)
            t1, me1, s1 = time.time(), publisher_cpu_s(publisher_pids), tcp_segments_sent()
            c1 = [cpu_s(pid) for pid in pids]
            g1 = [thread_group_cpu_s(pid) for pid in pids]
            for process in putting:
                process.wait(length + 60)
            if fleet_thread is not None:
                fleet_thread.join(length + 60)
    finally:
        for process in reversed(started):
            stop(process)
    if publishers:
        times = np.concatenate([np.load(part) for part in parts])
    elif sent:
        times = sent[0]
    else:
        raise RuntimeError("the fleet emulator put nothing (its thread failed)")
    messages, mag = sends_between(times, t0, t1)
    mag = mag if not publishers else 0
    samples = int(np.count_nonzero((times >= t0) & (times < t1)))
    wall = t1 - t0
    groups: dict[str, float] = {}
    for before, after in zip(g0, g1, strict=True):
        for group, spent in after.items():
            groups[group] = groups.get(group, 0.0) + (spent - before.get(group, 0.0)) / wall
    used = [(b - a) / wall for a, b in zip(c0, c1, strict=True)]
    return {
        "cpu": sum(used),
        "each": used,
        "threads": dict(sorted(groups.items())),
        "messages": messages,
        "samples_per_message": samples / max(messages, 1),
        "us_per_message": 1e6 * sum(used) * wall / max(messages, 1),
        "publisher_us": 1e6 * (me1 - me0) / max(messages + mag, 1),
        "segments_per_message": (s1 - s0) / max(messages, 1),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--devices", type=int, default=50)
    parser.add_argument("--instances", default="1,2", help="numbers of receivers, alternated")
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument(
        "--publishers", type=int, default=0,
        help="processes that put the fleet (0: the fleet emulator in this process)",
    )  # fmt: skip
    parser.add_argument("--receiver", help=argparse.SUPPRESS)
    parser.add_argument("--publish-part", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--sent", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.receiver:
        return receiver_main(args.endpoint, args.devices, int(args.instances), args.receiver)
    if args.publish_part is not None:
        return publisher_main(args.endpoint, args.devices, args.publishers, args.publish_part,
                              args.seconds, Path(args.sent))  # fmt: skip
    counts = [int(x) for x in args.instances.split(",")]
    source = f"{args.publishers} processes" if args.publishers else "the fleet emulator"
    print(f"the bus alone: N={args.devices} devices' imu at {RATE_HZ:.0f} Hz, one sample per "
          f"message, split over K receiving processes that only take it; {args.seconds:.0f} s "
          f"windows, K alternated; put by {source}")  # fmt: skip
    per_message: dict[int, list[float]] = {k: [] for k in counts}
    with tempfile.TemporaryDirectory(prefix="magstep-bench-bus-split-") as tmp:
        for repeat in range(args.repeats):
            for k in counts:
                r = run(args.devices, k, args.seconds, Path(tmp), args.publishers)
                per_message[k].append(r["us_per_message"])
                each = ", ".join(f"{100 * c:.1f}%" for c in r["each"])
                print(f"  repeat {repeat + 1} K={k}: receivers {100 * r['cpu']:5.1f}% of a core "
                      f"({each}) = {r['us_per_message']:5.2f} us per imu message "
                      f"({r['messages']} messages, {r['samples_per_message']:.2f} samples each); "
                      f"by thread: {thread_split(r['threads'])}; "
                      f"the publisher {r['publisher_us']:5.2f} us CPU per message put; "
                      f"{r['segments_per_message']:.2f} TCP segments per imu message")  # fmt: skip
    base = counts[0]
    for k in counts[1:]:
        ratios = ", ".join(
            f"{b / a:.2f}x" for a, b in zip(per_message[base], per_message[k], strict=True)
        )
        print(f"receivers' CPU per imu message, K={k} against K={base}, each repeat: {ratios}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
