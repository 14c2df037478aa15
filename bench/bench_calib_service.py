"""The calibration service as a process correcting N devices' magnetometers (mag/raw at 100 Hz,
every device's sample put each tick, as the fleet emulator does; an active fit per device), with
no session open: its CPU (per thread group and per corrected field) over a measured window and
the corrected fields that reached a subscriber.

Baseline in the same run, on the same stream: a relay process that takes every mag/raw payload
off the bus (FifoChannel, its own thread, as the service does) and puts it unchanged on the
device's mag/corrected key, reading nothing: what the bus alone costs for one field in and one
out. The ratio calibration / relay is the figure to compare between runs (the machine is
shared). The relay declares each key it sees on its session, as the services do; the same relay
with its keys not declared shows what a wildcard subscriber that declares nothing pays. Repeats
alternate the three.

    .venv/bin/python bench/bench_calib_service.py                 # N = 50, two repeats
    .venv/bin/python bench/bench_calib_service.py --devices 25 --repeats 3
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import process_bench  # noqa: E402
import zenoh  # noqa: E402
from bench_pipeline import (  # noqa: E402
    ROOT,
    free_port,
    magstep,
    statuses,
    stop,
    store_with_fits,
    thread_group_cpu_s,
)
from process_bench import ArrivalCounter, thread_split  # noqa: E402
from procstat import cpu_s  # noqa: E402

from common import bus, keys  # noqa: E402
from services.acquisition.emulator.fleet import FleetWalk  # noqa: E402

MAG_RATE_HZ = 100.0
UNDECLARED = "relay, keys not declared"
WARMUP_S = 3.0
READY_TIMEOUT_S = 90.0


def relay_main(endpoint: str, declare: bool = True) -> int:
    """The baseline: every mag/raw payload put again, unchanged, on its device's mag/corrected;
    each key seen declared on the session, as a service does (Service.declare_key), so that
    zenoh routes its samples without matching each against the wildcard (unless not
    ``declare``: what a wildcard subscriber that declares nothing pays)."""
    with zenoh.open(bus.make_config(connect=[endpoint])) as session:
        publishers: dict[str, zenoh.Publisher] = {}
        declared: list[zenoh.KeyExpr] = []

        def relay(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            publisher = publishers.get(key)
            if publisher is None:
                if declare:
                    declared.append(session.declare_keyexpr(key))
                corrected = key.removesuffix("/mag/raw") + "/mag/corrected"
                publisher = publishers[key] = bus.declare_publisher(session, corrected)
            publisher.put(sample.payload.to_bytes())

        sub = bus.ChannelSubscriber(session, "magstep/dev/*/mag/raw", relay)
        signal.signal(signal.SIGTERM, lambda *_: sub.close(0.1))
        sub._thread.join()
    return 0


def measure(
    session: zenoh.Session, pid: int, fleet: FleetWalk, seconds: float, counter: ArrivalCounter
) -> dict:
    """Put the fleet's mag/raw in real time for WARMUP_S + ``seconds`` + 1 s; the CPU of
    ``pid`` over the ``seconds`` after the warm-up, per thread group, and the fields counted."""
    publishers = [
        bus.declare_publisher(session, keys.device_key("magstep", name, "mag/raw"))
        for name in fleet.names
    ]
    every = fleet.mag_every
    ticks = int((WARMUP_S + seconds + 1.0) * MAG_RATE_HZ)
    devices = range(fleet.devices)
    payloads = [
        [fleet.mag_payload(d, (t * every) % fleet.samples, 0.0, False) for d in devices]
        for t in range(ticks)
    ]
    time.sleep(0.5)
    start = time.monotonic()
    window_from, window_to = int(WARMUP_S * MAG_RATE_HZ), int((WARMUP_S + seconds) * MAG_RATE_HZ)
    marks: dict[str, tuple] = {}
    for t, tick in enumerate(payloads):
        delay = start + t / MAG_RATE_HZ - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        for publisher, payload in zip(publishers, tick, strict=True):
            publisher.put(payload)
        if t in (window_from, window_to):
            marks["from" if t == window_from else "to"] = (
                time.monotonic(), cpu_s(pid), thread_group_cpu_s(pid), counter.count,
            )  # fmt: skip
    time.sleep(1.0)
    for publisher in publishers:
        publisher.undeclare()
    (t0, c0, g0, n0), (t1, c1, g1, n1) = marks["from"], marks["to"]
    wall = t1 - t0
    return {
        "cpu": (c1 - c0) / wall,
        "threads": {g: (v - g0.get(g, 0.0)) / wall for g, v in sorted(g1.items())},
        "fields_per_s": (n1 - n0) / wall,
        "us_per_field": 1e6 * (c1 - c0) / max(n1 - n0, 1),
    }


def run(kind: str, n: int, seconds: float, folder: Path) -> dict:
    """One measured run of ``kind`` (calibration, relay, or the relay with its keys not
    declared) on its own router."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = magstep("router", "--listen", endpoint, log=folder / f"{kind}-router.log")
    time.sleep(0.5)
    if kind == "calibration":
        store = folder / "calibration.sqlite"
        if not store.exists():
            store_with_fits(store, n)
        process = magstep("calib", "serve", "--store", str(store), "--connect", endpoint,
                          "--instance", "cal", log=folder / "calibration.log")  # fmt: skip
    else:
        process = subprocess.Popen(
            [sys.executable, __file__, "--relay", "--endpoint", endpoint,
             *(["--undeclared"] if kind == UNDECLARED else [])], cwd=ROOT,
            start_new_session=True,
        )  # fmt: skip
    try:
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            counter = ArrivalCounter(session, "magstep/dev/*/mag/corrected")
            if kind == "calibration":
                deadline = time.monotonic() + READY_TIMEOUT_S
                while not statuses(session, {"c": ("calibration", "cal")}):
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"calibration not up; its log in {folder}")
                    time.sleep(0.3)
            else:
                time.sleep(1.0)
            fleet = FleetWalk(n, 30.0, 4 * MAG_RATE_HZ)
            result = measure(session, process.pid, fleet, seconds, counter)
            counter.close()
            return result
    finally:
        stop(process)
        stop(router)


def show(kind: str, n: int, r: dict) -> None:
    print(f"  {kind:<24} {100 * r['cpu']:5.1f}% of a core  {r['us_per_field']:6.1f} us per "
          f"field ({r['fields_per_s']:.0f} fields/s of {n * MAG_RATE_HZ:.0f} put)  by thread: "
          f"{thread_split(r['threads'])}")  # fmt: skip


def main() -> int:
    parser = process_bench.parser(__doc__, 50)
    parser.add_argument("--undeclared", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.relay:
        return relay_main(args.endpoint, declare=not args.undeclared)
    print(f"calibration as a process, N={args.devices} devices' mag/raw at {MAG_RATE_HZ:.0f} "
          f"Hz, {args.seconds:.0f} s windows; baseline: a relay putting each payload back "
          f"unread")  # fmt: skip
    ratios = []
    with tempfile.TemporaryDirectory(prefix="magstep-bench-calib-service-") as tmp:
        for repeat in range(args.repeats):
            print(f"repeat {repeat + 1}:")
            relay = run("relay", args.devices, args.seconds, Path(tmp))
            show("relay", args.devices, relay)
            calibration = run("calibration", args.devices, args.seconds, Path(tmp))
            show("calibration", args.devices, calibration)
            ratios.append(calibration["us_per_field"] / relay["us_per_field"])
            print(f"  calibration / relay per field: {ratios[-1]:.2f}x")
            undeclared = run(UNDECLARED, args.devices, args.seconds, Path(tmp))
            show(UNDECLARED, args.devices, undeclared)
            extra = undeclared["us_per_field"] - relay["us_per_field"]
            print(f"  keys not declared: {extra:+.1f} us per field against the relay")
    print("calibration / relay per field, each repeat: " + ", ".join(f"{r:.2f}x" for r in ratios))
    return 0


if __name__ == "__main__":
    sys.exit(main())
