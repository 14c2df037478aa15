"""The navigation service as a process navigating N devices (imu at 400 Hz, one sample per
message as acquisition sends by default, and mag/corrected at 100 Hz, so that it is mag-aided):
its CPU per imu sample (per thread group) over a measured window, and the poses that reached a
subscriber.

Baseline in the same run, on the same stream: a relay process that takes every device's imu
and mag/corrected off the bus as navigation does (one subscription per device key, all read by
one thread in rounds of at least 1 ms, ``bus.SubscriberGroup``, the keys declared) and puts a
payload the size of a pose on the device's pose key for every fourth imu message (navigation's
100 poses a second per device), reading nothing: what the bus alone costs navigation. The
ratio navigation / relay per sample is the figure to compare between runs (the machine is
shared). Repeats alternate the two; ``--navigation-args`` passes options to
``magstep navigate serve`` (an A/B of its settings in one run: ``--variant`` adds a third
run with other arguments).

    .venv/bin/python bench/bench_nav_service.py                      # N = 25, two repeats
    .venv/bin/python bench/bench_nav_service.py --devices 50 --repeats 3
"""

from __future__ import annotations

import argparse
import shlex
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
import process_bench  # noqa: E402
import zenoh  # noqa: E402
from bench_pipeline import ROOT, free_port, magstep, statuses, stop, thread_group_cpu_s  # noqa: E402
from process_bench import ArrivalCounter, thread_split  # noqa: E402
from procstat import cpu_s  # noqa: E402

from common import bus, keys, messages  # noqa: E402
from common.ins.filter import NavParams  # noqa: E402
from services.acquisition.emulator.fleet import FleetWalk, device_names, publish_fleet  # noqa: E402
from services.navigation.service import DeviceNavigation  # noqa: E402

RATE_HZ = 400.0
POSE_EVERY = 4
WARMUP_S = 4.0
READY_TIMEOUT_S = 120.0
NS = "magstep"


def pose_size() -> int:
    """The bytes of one pose payload as navigation puts it."""
    fleet = FleetWalk(1, 1.0, RATE_HZ)
    navigation = DeviceNavigation.alone(fleet.names[0], NavParams(), max_rate_hz=1e9)
    row = navigation.add_imu(messages.decode(fleet.imu_payload(0, 0, 0.0), "imu"))
    return len(navigation.pose_payload(row[0]))


def relay_main(endpoint: str, devices: int, size: int) -> int:
    """The baseline: each device's imu and mag/corrected taken off its own subscription, one
    thread reading them in rounds; a ``size``-byte payload put on the device's pose key every
    POSE_EVERY-th imu payload."""
    filler = bytes(size)
    with zenoh.open(bus.make_config(connect=[endpoint])) as session:
        group = bus.SubscriberGroup(session, name="sub-relay", min_round_s=0.001)
        declared = []
        for name in device_names(devices):
            imu_key, mag_key = keys.imu(NS, name), keys.device_key(NS, name, "mag/corrected")
            declared += [session.declare_keyexpr(imu_key), session.declare_keyexpr(mag_key)]
            publisher = bus.declare_publisher(session, keys.device_key(NS, name, "pose"))
            seen = [0]

            def on_imu(samples: list, publisher=publisher, seen=seen) -> None:
                for sample in samples:
                    sample.payload.to_bytes()
                    seen[0] += 1
                    if seen[0] % POSE_EVERY == 0:
                        publisher.put(filler)

            def on_mag(samples: list) -> None:
                for sample in samples:
                    sample.payload.to_bytes()

            group.add(imu_key, on_imu, zenoh.handlers.FifoChannel(4096), batched=True)
            group.add(mag_key, on_mag, zenoh.handlers.FifoChannel(1024), batched=True)
        stopped = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stopped.set())
        stopped.wait()
        group.close(1.0)
    return 0


def measure(session: zenoh.Session, pid: int, n: int, seconds: float) -> dict:
    """Put N devices' walk (imu and mag/corrected) in real time for WARMUP_S + ``seconds`` +
    1 s; the CPU of ``pid`` over the ``seconds`` after the warm-up, per thread group, the imu
    samples put and the poses counted meanwhile."""
    fleet = FleetWalk(n, WARMUP_S + seconds + 1.0, RATE_HZ)
    counter = ArrivalCounter(
        session,
        keys.all_devices(NS, "pose"),
        tuple(keys.device_key(NS, name, "pose") for name in fleet.names),
    )
    sent: list[np.ndarray] = []
    publisher = threading.Thread(
        target=lambda: sent.append(publish_fleet(session, fleet, NS, corrected_mag=True)),
        daemon=True,
    )
    publisher.start()
    time.sleep(WARMUP_S)
    t0, c0, g0, p0 = time.time(), cpu_s(pid), thread_group_cpu_s(pid), counter.count
    time.sleep(seconds)
    t1, c1, g1, p1 = time.time(), cpu_s(pid), thread_group_cpu_s(pid), counter.count
    publisher.join(WARMUP_S + seconds + 60)
    time.sleep(0.5)
    counter.close()
    times = sent[0]
    samples = int(np.count_nonzero((times >= t0) & (times < t1)))
    wall = t1 - t0
    return {
        "cpu": (c1 - c0) / wall,
        "threads": {g: (v - g0.get(g, 0.0)) / wall for g, v in sorted(g1.items())},
        "samples": samples,
        "poses_per_s": (p1 - p0) / wall,
        "us_per_sample": 1e6 * (c1 - c0) / max(samples, 1),
        "behind_s": float(np.nanmax(times - times[0, 0] - np.arange(times.shape[1]) / RATE_HZ)),
    }


def run(kind: str, n: int, seconds: float, folder: Path, extra: list[str], size: int) -> dict:
    """One measured run of navigation (with ``extra`` arguments) or of the relay, on its own
    router."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = magstep("router", "--listen", endpoint, log=folder / f"{kind}-router.log")
    time.sleep(0.5)
    if kind == "relay":
        process = subprocess.Popen(
            [sys.executable, __file__, "--relay", "--endpoint", endpoint,
             "--devices", str(n), "--pose-bytes", str(size)],
            cwd=ROOT, start_new_session=True,
        )  # fmt: skip
    else:
        process = magstep("navigate", "serve", "--connect", endpoint, "--instance", "nav",
                          *extra, log=folder / f"{kind}.log")  # fmt: skip
    try:
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            if kind == "relay":
                time.sleep(1.5)
            else:
                deadline = time.monotonic() + READY_TIMEOUT_S
                while not (
                    (found := statuses(session, {"n": ("navigation", "nav")}))
                    and found["n"].details.get("ready")
                ):
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"navigation not ready; its log in {folder}")
                    time.sleep(0.3)
            return measure(session, process.pid, n, seconds)
    finally:
        stop(process)
        stop(router)


def show(kind: str, n: int, r: dict) -> None:
    print(f"  {kind:<12} {100 * r['cpu']:5.1f}% of a core  {r['us_per_sample']:6.2f} us per imu "
          f"sample ({r['samples']} samples, {r['poses_per_s']:.0f} poses/s of "
          f"{n * RATE_HZ / POSE_EVERY:.0f}; publisher at most {1e3 * r['behind_s']:.1f} ms "
          f"behind)  by thread: {thread_split(r['threads'])}")  # fmt: skip


def main() -> int:
    parser = process_bench.parser(__doc__, 25)
    parser.add_argument("--navigation-args", default="", help="options of navigate serve")
    parser.add_argument("--variant", default=None, help="options of a third, compared run")
    parser.add_argument("--pose-bytes", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.relay:
        return relay_main(args.endpoint, args.devices, args.pose_bytes)
    size = pose_size()
    kinds = {"navigation": shlex.split(args.navigation_args)}
    if args.variant is not None:
        kinds["variant"] = shlex.split(args.variant)
    print(f"navigation as a process, N={args.devices} devices' imu at {RATE_HZ:.0f} Hz (one "
          f"sample per message) and mag/corrected at {RATE_HZ / 4:.0f} Hz, {args.seconds:.0f} s "
          f"windows; baseline: a relay taking the same keys and putting a {size}-byte payload "
          f"per {POSE_EVERY} imu messages")  # fmt: skip
    ratios: dict[str, list[float]] = {kind: [] for kind in kinds}
    with tempfile.TemporaryDirectory(prefix="magstep-bench-nav-service-") as tmp:
        for repeat in range(args.repeats):
            print(f"repeat {repeat + 1}:")
            relay = run("relay", args.devices, args.seconds, Path(tmp), [], size)
            show("relay", args.devices, relay)
            for kind, extra in kinds.items():
                result = run(kind, args.devices, args.seconds, Path(tmp), extra, size)
                show(kind, args.devices, result)
                ratios[kind].append(result["us_per_sample"] / relay["us_per_sample"])
                print(f"  {kind} / relay per sample: {ratios[kind][-1]:.2f}x")
    for kind, values in ratios.items():
        print(f"{kind} / relay per sample, each repeat: " + ", ".join(f"{r:.2f}x" for r in values))
    return 0


if __name__ == "__main__":
    sys.exit(main())
