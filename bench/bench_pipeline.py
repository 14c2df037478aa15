"""Many pedestrians through the whole pipeline: N devices at 400 Hz (mag/raw at 100 Hz), with K
navigation instances, calibration (an active fit per device, so navigation is mag-aided) and the
recorder, each a process on a loopback router.

Per (N, K) it prints the pose latency (p50/p99, from the publisher's put of a sample to the
arrival of its pose at a subscriber in this process, which declares the pose keys as the
services' own subscribers do theirs; and the part until navigation put it, its t_host), the
samples lost anywhere (navigation, calibration, the corrected fields between calibration and
navigation, recorder), how far the publisher fell behind its real-time schedule
(back-pressure; a late publisher puts the samples due by then as one message, as acquisition
does with what one serial read returns, and the imu samples per message say how often), and the
CPU of every process over the measured window. Baselines in the same run: a process that only
receives the same imu stream (the floor of taking it off the bus in Python, its keys declared;
measured alone before the services start, so that it takes no CPU from them) and the
filter kernel alone on the same samples; and the wall time of a put beside a busy Python thread
under CPython's 5 ms switch interval and the services' 1 ms (the wait for the GIL after a put).
Then the largest N that holds (p99 <= 10 ms, nothing lost, publisher never 50 ms behind) per K;
a failover run (``--failover-devices``, two instances, the busier one SIGKILLed halfway through the
window: the hand-over time of its devices, the longest step in device time between their poses,
and the fastest foot speed between poses before and after, which a reset to the origin would make
absurd); and the top entries of a profile of one navigation instance. The machine is shared: the
figures move with its load; compare the ratios.

    .venv/bin/python bench/bench_pipeline.py                      # N = 1, 10, 25, 50; K = 1, 2
    .venv/bin/python bench/bench_pipeline.py --counts 50 --instances 2 --seconds 20
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cpu_profile  # noqa: E402
import zenoh  # noqa: E402
from procstat import cpu_s, thread_cpu_s, thread_group  # noqa: E402

from common import bus, keys, messages  # noqa: E402
from common.calibration import Calibration  # noqa: E402
from common.calibration.field import given_field  # noqa: E402
from common.ins.filter import Navigator, NavParams  # noqa: E402
from services.acquisition.emulator.fleet import FleetWalk, device_names, publish_fleet  # noqa: E402
from services.calibration.store import CalibrationStore  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
P99_LIMIT_MS = 10.0
SUBSCRIBER_LABEL = "pose subscriber (this bench)"
BEHIND_LIMIT_S = 0.05
WARMUP_S = 2.0
TAKE_UP_S = 5.0
"""The most the services may take, after the publisher's first put, to publish a pose of every
device (a new device is taken up with its last second fetched from the backfill): the walk
lasts that much longer, and the measured window starts WARMUP_S after the last device's first
pose."""
FLOOR_S = 5.0
FLOOR_LABEL = "bus floor (imu only, measured alone)"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def thread_group_cpu_s(pid: int) -> dict[str, float]:
    """User + system CPU seconds of a process so far by thread group (procstat.thread_group);
    threads that ended are not counted."""
    groups: dict[str, float] = {}
    for name, spent in thread_cpu_s(pid).items():
        group = thread_group(name)
        groups[group] = groups.get(group, 0.0) + spent
    return groups


def procs_pids(procs: dict[str, subprocess.Popen]) -> list[tuple[str, int]]:
    """The services' labels and process ids."""
    return [(label, process.pid) for label, process in procs.items()]


def magstep(*args: str, log: Path, prefix: tuple[str, ...] = ()) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, *prefix, "-m", "services.cli", "--log-file", str(log), *args],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(5)


def statuses(
    session: zenoh.Session, names: dict[str, tuple[str, str]]
) -> dict[str, messages.Status]:
    """The status of each process by its label (service, instance)."""
    found = {}
    for label, (service, instance) in names.items():
        for reply in session.get(f"magstep/status/{service}/{instance}", timeout=3.0):
            if reply.ok is not None:
                found[label] = messages.decode(reply.ok.payload.to_bytes(), "status")
    return found


def store_with_fits(path: Path, devices: int) -> None:
    """An active fit per device: the publisher's raw field is the µT field / 50."""
    with CalibrationStore(path) as store:
        for name in device_names(devices):
            fit = Calibration(np.zeros(3), 50.0 * np.eye(3), given_field(50.0), "paper")
            store.add(name, fit, "bench")


PUBLISHER_LINGER_S = 3.0


def started_file(sent: str | Path) -> Path:
    """The file the publisher writes just before its first put (beside its --sent file)."""
    return Path(f"{sent}.started")


def wait_started(sent: str | Path, process: subprocess.Popen, timeout_s: float = 120.0) -> None:
    """Wait for the publisher's first put (its start-up, the walks' simulation included, takes
    seconds on a slow machine); RuntimeError when it exits or does not start."""
    deadline = time.monotonic() + timeout_s
    while not started_file(sent).exists():
        if process.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError("the publisher did not start")
        time.sleep(0.05)


def publisher_main(args: argparse.Namespace) -> int:
    """The publisher process: the fleet in real time; writes the send times to --sent (and
    ``started_file`` before its first put). The session stays open PUBLISHER_LINGER_S after the
    last put: a put returns once its message is queued, and closing the session drops what an
    overloaded consumer has not taken yet."""
    fleet = FleetWalk(args.n, args.seconds + WARMUP_S + TAKE_UP_S + 1.0, args.rate)
    with zenoh.open(bus.make_config(connect=[args.endpoint])) as session:
        time.sleep(0.5)
        started_file(args.sent).touch()
        sent = publish_fleet(session, fleet, "magstep", block=args.block)
        np.save(args.sent, sent)
        time.sleep(PUBLISHER_LINGER_S)
    return 0


def floor_main(args: argparse.Namespace) -> int:
    """The floor: take every imu payload off the bus (FifoChannel, own thread), nothing else;
    the --n devices' imu keys declared on the session, as the services do theirs."""
    with zenoh.open(bus.make_config(connect=[args.endpoint])) as session:
        _declared = [session.declare_keyexpr(keys.imu("magstep", d)) for d in device_names(args.n)]
        sub = bus.ChannelSubscriber(session, "magstep/dev/*/imu", lambda s: s.payload.to_bytes())
        signal.signal(signal.SIGTERM, lambda *_: sub.close(0.1))
        sub._thread.join()
    return 0


class StackSampler:
    """A sampling profiler of every thread of this process: every ``interval_s`` it notes the
    innermost Python frame of each thread (self) and every function on its stack (total).
    A thread waiting in C (a channel's recv) shows as the line that waits."""

    def __init__(self, interval_s: float = 0.002) -> None:
        self.interval_s = interval_s
        self.own: dict[str, int] = {}
        self.total: dict[str, int] = {}
        self.samples = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = threading.get_ident()
        while not self._stop.wait(self.interval_s):
            for ident, frame in sys._current_frames().items():
                if ident == me:
                    continue
                self.samples += 1
                code = frame.f_code
                top = f"{Path(code.co_filename).name}:{frame.f_lineno}({code.co_name})"
                self.own[top] = self.own.get(top, 0) + 1
                seen = set()
                while frame is not None:
                    name = f"{Path(frame.f_code.co_filename).name}({frame.f_code.co_name})"
                    if name not in seen:
                        seen.add(name)
                        self.total[name] = self.total.get(name, 0) + 1
                    frame = frame.f_back

    def __enter__(self) -> StackSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def save(self, path: str) -> None:
        import json

        Path(path).write_text(json.dumps({"own": self.own, "total": self.total}))


def navigate_profiled_main(args: argparse.Namespace) -> int:
    """A navigation instance in this process under the StackSampler; writes --out at exit."""
    from services.navigation.service import NavigationService

    service = NavigationService(
        NavParams(), bus.BusSettings(connect=(args.endpoint,)), instance=args.instance
    )
    with StackSampler() as sampler:
        service.run()
    sampler.save(args.out)
    return 0


def put_probe_main(args: argparse.Namespace) -> int:
    """The put's wait for the GIL: one thread puts small payloads (BLOCK, to a subscriber of the
    same session) every 0.5 ms while another Python thread decodes without pause; prints the
    wall time of the puts (p50, p99, max in µs) under the switch interval --put-probe (s)."""
    import msgpack

    sys.setswitchinterval(args.put_probe)
    payload = msgpack.packb({"a": list(range(20))})
    stop_busy = threading.Event()

    def busy() -> None:
        while not stop_busy.is_set():
            msgpack.unpackb(payload)

    walls = []
    with zenoh.open(bus.make_config(listen=["tcp/127.0.0.1:0"], connect=[])) as session:
        session.declare_subscriber("probe/put", zenoh.handlers.FifoChannel(100_000))
        publisher = session.declare_publisher(
            "probe/put", congestion_control=zenoh.CongestionControl.BLOCK
        )
        threading.Thread(target=busy, daemon=True).start()
        for _ in range(3000):
            started = time.perf_counter()
            publisher.put(payload)
            walls.append(time.perf_counter() - started)
            time.sleep(0.0005)
        stop_busy.set()
    p50, p99, most = np.percentile(walls, [50, 99, 100]) * 1e6
    print(f"{p50:.0f} {p99:.0f} {most:.0f}")
    return 0


def put_probe() -> None:
    """The put's wall time beside a busy Python thread, CPython's 5 ms switch interval against
    the services' runtime.SWITCH_INTERVAL_S, each in a fresh process, alternated twice."""
    from services.runtime import SWITCH_INTERVAL_S

    for interval in (0.005, SWITCH_INTERVAL_S) * 2:
        out = subprocess.run(
            [sys.executable, __file__, "--put-probe", str(interval)],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        p50, p99, most = out.stdout.split()
        print(f"a put beside a busy Python thread, switch interval {interval * 1e3:.1f} ms: wall "
              f"p50 {p50} us  p99 {p99} us  max {most} us")  # fmt: skip


def _profiled(
    feed: Callable[[range], None], count: int, samples_per_step: int, title: str, entries: int
) -> float:
    """CPU µs per sample of ``feed`` over the first half of ``count`` steps (no profiler), then
    the cProfile top entries of the second half, printed under ``title``."""
    import cProfile
    import pstats

    half = count // 2
    started = time.process_time()
    feed(range(half))
    spent = time.process_time() - started
    profiler = cProfile.Profile()
    profiler.enable()
    feed(range(half, count))
    profiler.disable()
    stats = pstats.Stats(profiler)
    total = stats.total_tt
    print(f"{title}, {count - half} steps under cProfile: own time of the top functions (of "
          f"{total:.2f} s):")  # fmt: skip
    rows = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:entries]
    for (file, line, name), (_, calls, tottime, cumtime, _) in rows:
        print(f"  {100 * tottime / total:5.1f}%  cum {100 * cumtime / total:5.1f}%  "
              f"calls {calls:>8}  {Path(file).name}:{line}({name})")  # fmt: skip
    return spent / (half * samples_per_step) * 1e6


def handler_profile(n: int, seconds: float, rate: float, entries: int) -> float:
    """The navigation service's own code per sample, without the bus's threads: its imu and mag
    handlers called in this process on N devices' payloads (poses put on a real session).
    Prints the cProfile top entries; returns the CPU µs per imu sample."""
    from services.navigation.service import NavigationService

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fleet = FleetWalk(n, seconds, rate)
    router = zenoh.open(bus.make_config(mode="router", listen=[endpoint], connect=[]))
    service = NavigationService(NavParams(), bus.BusSettings(connect=(endpoint,)), instance="p")
    service.service.start()
    try:
        service._become_ready()
        imu_keys = [keys.imu("magstep", name) for name in fleet.names]
        mag_keys = [keys.mag_corrected("magstep", name) for name in fleet.names]
        count = min(fleet.samples, int(seconds * rate))
        payloads = [[fleet.imu_payload(d, i, 0.0) for d in range(n)] for i in range(count)]
        mags = [[fleet.mag_payload(d, i, 0.0, True) for d in range(n)] if i % 4 == 0 else None
                for i in range(count)]  # fmt: skip

        def feed(samples: range) -> None:
            for i in samples:
                if mags[i] is not None:
                    for d in range(n):
                        service.on_mag_payloads(mag_keys[d], [mags[i][d]])
                for d in range(n):
                    service.on_imu_payloads(imu_keys[d], [payloads[i][d]])
                service.flush_imu()

        return _profiled(feed, count, n, f"navigation handlers in-process, N={n}", entries)
    finally:
        service.service.close()
        router.close()


def calibration_handler_profile(n: int, seconds: float, rate: float, entries: int) -> float:
    """The calibration service's own code per magnetometer sample, without the bus's threads:
    its mag/raw handler and flush called in this process on N devices' payloads, one per device
    per flush, each corrected by an active fit and put on a real session. Prints the cProfile
    top entries; returns the CPU µs per sample."""
    from services.calibration.service import CalibrationService

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fleet = FleetWalk(n, seconds, rate)
    router = zenoh.open(bus.make_config(mode="router", listen=[endpoint], connect=[]))
    with tempfile.TemporaryDirectory(prefix="magstep-bench-calib-") as folder:
        store = Path(folder) / "calibration.sqlite"
        store_with_fits(store, n)
        service = CalibrationService(str(store), bus.BusSettings(connect=(endpoint,)), instance="p")
        service.service.start()
        try:
            mag_keys = [keys.device_key("magstep", name, "mag/raw") for name in fleet.names]
            indices = range(0, min(fleet.samples, int(seconds * rate)), fleet.mag_every)
            mags = [[fleet.mag_payload(d, i, 0.0, False) for d in range(n)] for i in indices]

            def feed(steps: range) -> None:
                for i in steps:
                    for d in range(n):
                        service.on_mag_payload(mag_keys[d], mags[i][d])
                    service.flush_mag()

            return _profiled(feed, len(mags), n, f"calibration handlers in-process, N={n}", entries)
        finally:
            service.service.close()
            router.close()


def kernel_us_per_sample(fleet: FleetWalk) -> float:
    """CPU µs per sample of the filter alone (push one sample, causal pose) on the fleet's walk."""
    data = fleet.data[0]
    navigator = Navigator(NavParams(mag=True))
    n = min(len(data.t), 4000)
    mag = np.full((1, 3), np.nan)
    columns = [(data.t[i : i + 1].copy(), data.acc[i : i + 1].copy(), data.gyr[i : i + 1].copy())
               for i in range(n)]  # fmt: skip
    navigator.push_columns(*columns[0], mag)
    navigator.predict_row()
    started = time.process_time()
    for t, acc, gyr in columns[1:]:
        navigator.push_columns(t, acc, gyr, mag)
        navigator.predict_row()
    return (time.process_time() - started) / (n - 1) * 1e6


def settled_statuses(session: zenoh.Session, names: dict, quiet_s: float = 1.5) -> dict:
    """The services' statuses once every one answered and their counts stopped moving for
    ``quiet_s`` (a consumer behind the publisher works through its backlog first, and a busy one
    may not answer in time; at most 60 s)."""
    deadline = time.monotonic() + 60.0
    found = statuses(session, names)
    while time.monotonic() < deadline:
        time.sleep(quiet_s)
        again = statuses(session, names)
        counts = {k: s.counters for k, s in again.items()}
        if len(again) == len(names) and counts == {k: s.counters for k, s in found.items()}:
            return again
        found = again
    return found


def sends_between(sent: np.ndarray, start: float, end: float) -> tuple[int, int]:
    """The imu and mag/raw messages the publisher put between Unix times ``start`` and ``end``
    (``sent``: the send time of each device's imu samples, the same for the samples of one
    message, which start where it changes; a mag sample every fourth)."""
    within = (sent >= start) & (sent <= end)
    starts_message = np.ones(sent.shape, dtype=bool)
    starts_message[:, 1:] = sent[:, 1:] != sent[:, :-1]
    imu = int(np.sum(within & starts_message))
    mag = int(np.sum(within[:, ::4]))
    return imu, mag


def bus_floor(
    endpoint: str, n: int, rate: float, seconds: float, folder: Path, block: int = 1
) -> tuple[float, float]:
    """CPU (cores) of a process that only takes the fleet's imu off the bus, measured over
    ``seconds`` with nothing else subscribed, before the services start (so that it takes no
    CPU from them); and the imu messages per second it took meanwhile."""
    floor = subprocess.Popen(
        [sys.executable, __file__, "--floor", "--endpoint", endpoint, "--n", str(n)], cwd=ROOT,
        start_new_session=True,
    )  # fmt: skip
    try:
        time.sleep(1.0)
        publisher = subprocess.Popen(
            [sys.executable, __file__, "--publish", "--endpoint", endpoint, "--n", str(n),
             "--seconds", str(seconds), "--rate", str(rate), "--block", str(block),
             "--sent", str(folder / "floor-sent.npy")],
            cwd=ROOT, start_new_session=True,
        )  # fmt: skip
        wait_started(folder / "floor-sent.npy", publisher)
        time.sleep(WARMUP_S)
        before, start = cpu_s(floor.pid), time.time()
        time.sleep(seconds)
        used, end = (cpu_s(floor.pid) - before) / seconds, time.time()
        publisher.wait(seconds + 120)
    finally:
        stop(floor)
    imu, _ = sends_between(np.load(folder / "floor-sent.npy"), start, end)
    return used, imu / (end - start)


def run_config(
    n: int,
    k: int,
    seconds: float,
    rate: float,
    folder: Path,
    profile: bool,
    recorder: bool,
    fits: bool = True,
    block: int = 1,
    cpu_profiled: tuple[str, ...] = (),
    kill_after_s: float | None = None,
) -> dict:
    """One (N, K) run; its figures; with ``cpu_profiled`` (labels of processes), a CPU
    profile of each over the window (bench/cpu_profile.py, Linux perf); with ``kill_after_s``,
    the navigation instance with the most devices is SIGKILLed that long into the window and
    ``result["failover"]`` says how its devices moved (``failover_figures``)."""
    folder.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    store = folder / "calibration.sqlite"
    if fits:
        store_with_fits(store, n)
    connect = ("--connect", endpoint)
    procs: dict[str, subprocess.Popen] = {}
    names: dict[str, tuple[str, str]] = {}
    procs["router"] = magstep("router", "--listen", endpoint, log=folder / "router.log")
    time.sleep(0.5)
    try:
        floor_cpu, floor_rate = bus_floor(endpoint, n, rate, min(seconds, FLOOR_S), folder, block)
    except BaseException:
        stop(procs["router"])
        raise
    procs["calibration"] = magstep("calib", "serve", "--store", str(store), *connect,
                                   "--instance", "cal", log=folder / "calibration.log")  # fmt: skip
    names["calibration"] = ("calibration", "cal")
    for i in range(k):
        label = f"navigation-{i + 1}"
        if profile:
            procs[label] = subprocess.Popen(
                [sys.executable, __file__, "--navigate-profiled", "--endpoint", endpoint,
                 "--instance", f"nav{i + 1}", "--out", str(folder / f"{label}.profile.json")],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True,
            )  # fmt: skip
        else:
            procs[label] = magstep("navigate", "serve", *connect, "--instance", f"nav{i + 1}",
                                   log=folder / f"{label}.log")  # fmt: skip
        names[label] = ("navigation", f"nav{i + 1}")
    if recorder:
        procs["recorder"] = magstep("record", "--out", str(folder / "rec"), *connect,
                                    "--instance", "rec", log=folder / "recorder.log")  # fmt: skip
        names["recorder"] = ("recorder", "rec")
    arrivals: list[tuple[float, bytes]] = []
    posed: set[str] = set()

    def on_pose(sample: zenoh.Sample) -> None:
        arrivals.append((time.time(), sample.payload.to_bytes()))
        posed.add(str(sample.key_expr))

    result: dict = {"n": n, "k": k}
    try:
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            session.declare_subscriber("magstep/dev/*/pose", on_pose)
            _pose_keys = [session.declare_keyexpr(keys.pose("magstep", d)) for d in device_names(n)]
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                found = statuses(session, names)
                navs = [s for label, s in found.items() if label.startswith("navigation")]
                if len(found) == len(names) and all(
                    s.details.get("ready") and len(s.details.get("instances", [])) == k
                    for s in navs
                ):
                    break
                time.sleep(0.3)
            else:
                raise RuntimeError(f"services not ready; logs in {folder}")
            sent_file = folder / "sent.npy"
            publisher = subprocess.Popen(
                [sys.executable, __file__, "--publish", "--endpoint", endpoint, "--n", str(n),
                 "--seconds", str(seconds), "--rate", str(rate), "--block", str(block),
                 "--sent", str(sent_file)],
                cwd=ROOT, start_new_session=True,
            )  # fmt: skip
            started = time.monotonic()
            wait_started(sent_file, publisher)
            first_put = time.monotonic()
            while len(posed) < n and time.monotonic() - first_put < TAKE_UP_S:
                time.sleep(0.05)
            result["take_up_s"] = time.monotonic() - first_put
            result["all_posed"] = len(posed) >= n
            time.sleep(WARMUP_S)
            pids = {
                **{label: p.pid for label, p in procs.items()},
                "publisher": publisher.pid,
                SUBSCRIBER_LABEL: os.getpid(),
            }
            before = {label: cpu_s(pid) for label, pid in pids.items()}
            threads_before = {label: thread_group_cpu_s(pid) for label, pid in procs_pids(procs)}
            window_start = time.time()
            recorders = {
                label: cpu_profile.record(pids[label], seconds, folder / f"{label}.perf")
                for label in cpu_profiled
            }
            killed: dict[str, float] = {}
            if kill_after_s is None:
                time.sleep(seconds)
            else:
                time.sleep(kill_after_s)
                victim, moved = busiest_navigation(statuses(session, names))
                killed[victim] = cpu_s(pids[victim])
                threads_before.pop(victim)
                os.killpg(procs[victim].pid, signal.SIGKILL)
                killed_at = time.time()
                procs[victim].wait(10)
                pids.pop(victim)
                names.pop(victim)
                dead = procs.pop(victim)
                time.sleep(seconds - kill_after_s)
            after = {label: cpu_s(pid) for label, pid in pids.items()}
            threads_after = {label: thread_group_cpu_s(pid) for label, pid in procs_pids(procs)}
            window_end = time.time()
            for recorder in recorders.values():
                recorder.wait(30)
            result["cpu_profiles"] = {
                label: cpu_profile.summary(folder / f"{label}.perf", seconds) for label in recorders
            }
            publisher.wait(seconds + 120)
            settle_started = time.monotonic()
            final = settled_statuses(session, names)
            result["settle_s"] = time.monotonic() - settle_started
            result["wall_s"] = time.monotonic() - started
    finally:
        for label in reversed(list(procs)):
            stop(procs[label])
        if kill_after_s is not None and "dead" in locals():
            stop(dead)
    sent = np.load(folder / "sent.npy")
    after.update(killed)
    result["cpu"] = {label: (after[label] - before[label]) / seconds for label in after}
    result["cpu"][FLOOR_LABEL] = floor_cpu
    imu_msgs, mag_msgs = sends_between(sent, window_start, window_end)
    window_samples = int(np.sum((sent >= window_start) & (sent <= window_end)))
    result["walk_ended_in_window"] = bool(np.nanmax(sent) < window_end)
    result["samples_per_imu_message"] = window_samples / max(imu_msgs, 1)
    result["budget"] = bus_budget(
        n, rate, block,
        publisher_us=1e6 * result["cpu"]["publisher"] * seconds / max(imu_msgs + mag_msgs, 1),
        receiver_us=1e6 * floor_cpu / max(floor_rate, 1e-9),
    )  # fmt: skip
    result["threads"] = {
        label: {
            group: (spent - threads_before[label].get(group, 0.0)) / seconds
            for group, spent in sorted(groups.items())
        }
        for label, groups in threads_after.items()
    }
    count = int(np.sum(np.isfinite(sent[0])))
    index = np.arange(sent.shape[1])
    schedule = sent[0, 0] + index / rate
    behind = np.nanmax(sent[:, :count] - schedule[:count])
    result["behind_s"] = float(behind)
    imu_sent = int(np.sum(np.isfinite(sent)))
    mag_sent = int(np.sum(np.isfinite(sent[:, ::4])))
    slot = {name: i for i, name in enumerate(device_names(n))}
    latencies = []
    put_latencies = []
    for arrived, payload in arrivals:
        if not window_start <= arrived <= window_end:
            continue
        pose = messages.decode(payload, "pose")
        i = int(round(float(pose.t_device[-1]) * rate))
        if 0 <= i < sent.shape[1]:
            latencies.append(arrived - sent[slot[pose.device], i])
            put_latencies.append(float(pose.t_host[-1]) - sent[slot[pose.device], i])
    latencies = np.array(latencies) * 1e3
    put_latencies = np.array(put_latencies) * 1e3
    navs = [s for label, s in final.items() if label.startswith("navigation")]

    def devices_total(counter: str) -> int:
        return sum(
            sum(d.get(counter, 0) for d in s.details.get("devices", {}).values()) for s in navs
        )

    navigated = sum(s.counters.get("imu_samples", 0) for s in navs)
    fields_taken = sum(
        s.counters.get(name, 0)
        for s in navs
        for name in ("mag_samples", "mag_kept_for_take_up", "mag_not_navigated", "mag_not_owned")
    )
    cal = final.get("calibration")
    unmatched = cal.counters.get("unmatched", 0) if cal else 0
    # a field put with no subscriber (before navigation followed its device, or between two
    # owners) is taken by no one live; a take-up may fetch it from calibration's backfill.
    # The fields fetched can also hold some the previous owner took live, so at most the
    # unmatched count as recovered. A field calibration counted as unmatched (its matching
    # status not yet updated) may also have come live, which makes "mag/corrected" negative;
    # the filter pairs a counter once, so a field given twice does no harm.
    recovered = min(unmatched, sum(s.counters.get("mag_backfilled", 0) for s in navs))
    rec = final.get("recorder")
    lost = {
        "navigation": imu_sent - navigated,
        "calibration": mag_sent
        - (
            cal.counters.get("corrected_samples", 0) + cal.counters.get("raw_without_fit", 0)
            if cal
            else 0
        ),
        **(
            {"mag/corrected": cal.counters.get("corrected_samples", 0) - fields_taken - recovered}
            if cal
            else {}
        ),
        **({"recorder": rec.counters.get("recorder_lost", 0)} if rec else {}),
        "rejected": sum(s.counters.get("rejected", 0) for s in final.values()),
    }
    result.update(
        latency_ms=(np.percentile(latencies, 50), np.percentile(latencies, 99))
        if len(latencies)
        else (np.nan, np.nan),
        put_latency_ms=(np.percentile(put_latencies, 50), np.percentile(put_latencies, 99))
        if len(put_latencies)
        else (np.nan, np.nan),
        poses=len(latencies),
        lost=lost,
        mag_paired=devices_total("mag_paired"),
        mag_late=devices_total("mag_late"),
        mag_dropped=devices_total("mag_dropped"),
        heading_updates=devices_total("mag_used"),
        steps=devices_total("steps"),
        heading_refused=devices_total("mag_rejected_heading"),
        imu_sent=imu_sent,
        navigation_dropped={
            name: sum(s.counters.get(name, 0) for s in navs)
            for name in ("dropped_while_taking_up", "dropped_before_ready")
        },
        calibration_unmatched=unmatched,
        fields_recovered=recovered,
        folder=folder,
    )
    if killed:
        lost.pop("navigation")  # the killed instance's counts went with it
        lost.pop("mag/corrected", None)
        survivor = next(s for label, s in final.items() if label.startswith("navigation"))
        result["failover"] = failover_figures(arrivals, moved, killed_at, survivor)
        result["failover"]["victim"] = next(iter(killed))
    result["holds"] = bool(
        not killed
        and len(latencies)
        and result["latency_ms"][1] <= P99_LIMIT_MS
        and all(v == 0 or (k == "mag/corrected" and v < 0) for k, v in lost.items())
        and behind < BEHIND_LIMIT_S
        and result["all_posed"]
    )
    return result


def busiest_navigation(found: dict[str, messages.Status]) -> tuple[str, set[str]]:
    """The label of the navigation instance that navigates the most devices, and its devices."""
    owned = {
        label: set(status.details.get("devices", {}))
        for label, status in found.items()
        if label.startswith("navigation")
    }
    victim = max(owned, key=lambda label: len(owned[label]))
    return victim, owned[victim]


def failover_figures(
    arrivals: list[tuple[float, bytes]], moved: set[str], killed_at: float, survivor
) -> dict:
    """How the devices of a killed instance moved: per device, the longest time between poses
    arriving from 1 s before the kill to 3 s after it (the hand-over), the longest stretch of
    device time between consecutive poses from then on (the new owner runs the samples fetched
    from the backfill without poses, so what the old owner had not posed before it died has
    none), and the fastest foot speed between consecutive poses before and after the kill (a
    filter reset to the origin would show as a jump); the survivor's hand-over counters."""
    poses: dict[str, list[tuple[float, float, np.ndarray]]] = {d: [] for d in moved}
    for arrived, payload in arrivals:
        pose = messages.decode(payload, "pose")
        if pose.device in poses:
            poses[pose.device].append(
                (arrived, float(pose.t_device[-1]), pose.position[-1, :2].copy())
            )
    gaps, device_gaps, speed_before, speed_after = [], [], [], []
    for rows in poses.values():
        rows.sort(key=lambda row: row[0])
        arrived = np.array([row[0] for row in rows])
        t_device = np.array([row[1] for row in rows])
        position = np.array([row[2] for row in rows])
        around = (arrived > killed_at - 1.0) & (arrived < killed_at + 3.0)
        gaps.append(float(np.max(np.diff(arrived[around]))) if np.sum(around) > 1 else np.inf)
        order = np.argsort(t_device)
        later = order[arrived[order] > killed_at - 1.0]
        device_gaps.append(float(np.max(np.diff(t_device[later]))) if len(later) > 1 else np.inf)
        speed = np.linalg.norm(np.diff(position[order], axis=0), axis=1) / np.maximum(
            np.diff(t_device[order]), 1e-3
        )
        was_before = arrived[order][1:] < killed_at
        speed_before.append(float(np.max(speed[was_before], initial=0.0)))
        speed_after.append(float(np.max(speed[~was_before], initial=0.0)))
    return {
        "moved": len(moved),
        "gap_s": (float(np.median(gaps)), float(np.max(gaps))) if gaps else (np.nan, np.nan),
        "device_gap_s": float(np.max(device_gaps, initial=0.0)),
        "speed_m_s": (max(speed_before, default=0.0), max(speed_after, default=0.0)),
        "handovers": survivor.counters.get("handovers", 0),
        "backfilled": survivor.counters.get("backfilled_samples", 0),
    }


def bus_budget(n: int, rate: float, block: int, publisher_us: float, receiver_us: float) -> dict:
    """What the bus alone takes at the full rate (n devices' imu at ``rate`` Hz in blocks of
    ``block``, mag/raw at a quarter of it): the publisher's puts at ``publisher_us`` CPU µs
    per message (measured in the run) and the taking of every imu message off the bus once at
    ``receiver_us`` (the floor), since each navigation instance subscribes only to the devices
    it owns; what is left of the machine for the services' own work, in all and per imu
    sample. Cores, not %."""
    imu_rate, mag_rate = n * rate / block, n * rate / 4
    publisher = publisher_us * 1e-6 * (imu_rate + mag_rate)
    receivers = receiver_us * 1e-6 * imu_rate
    left = (os.cpu_count() or 1) - publisher - receivers
    return {
        "publisher_us": publisher_us,
        "receiver_us": receiver_us,
        "publisher": publisher,
        "receivers": receivers,
        "left": left,
        "left_us_per_sample": 1e6 * left / (n * rate),
    }


def verdict(r: dict) -> str:
    if "failover" in r:
        return "(failover run: not judged)"
    return "holds" if r["holds"] else "DOES NOT HOLD"


def print_result(r: dict) -> None:
    p50, p99 = r["latency_ms"]
    lost = " ".join(f"{k}={v}" for k, v in r["lost"].items())
    dropped = ", ".join(f"{k} {v}" for k, v in r["navigation_dropped"].items() if v)
    lost += f" (navigation counted: {dropped})" if dropped else ""
    unmatched = r.get("calibration_unmatched", 0)
    if unmatched:
        lost += (
            f" (calibration put {unmatched} corrected fields with no subscriber, "
            f"{r['fields_recovered']} of them fetched by navigation from its backfill)"
        )
    if r["lost"].get("mag/corrected", 0) < 0:
        lost += (
            " (mag/corrected below 0: fields counted as put with no subscriber came live too "
            "and were fetched as well; not counted as a loss)"
        )
    posed = (
        f"every device posed {r['take_up_s']:.1f} s after the first put"
        if r["all_posed"]
        else f"NOT every device posed within {TAKE_UP_S:.0f} s of the first put"
    )
    print(f"N={r['n']:>3} K={r['k']}  pose latency p50 {p50:6.2f} ms  p99 {p99:7.2f} ms  "
          f"poses {r['poses']:>6}  publisher behind {r['behind_s'] * 1e3:8.1f} ms  "
          f"{verdict(r)}")  # fmt: skip
    put50, put99 = r["put_latency_ms"]
    print(f"          of which until navigation put the pose (its t_host stamp) p50 "
          f"{put50:.2f} ms  p99 {put99:.2f} ms; the rest is the bus and this subscriber's "
          f"own process")  # fmt: skip
    print(f"          lost: {lost} (counts settled {r['settle_s']:.1f} s after the publisher); "
          f"mag samples paired {r['mag_paired']} of {r['imu_sent'] // 4} sent "
          f"({r['mag_late']} after their imu sample; {r['mag_dropped']} dropped: late for a "
          f"stance that had ended, or too old for any sample); heading updates from the "
          f"magnetometer {r['heading_updates']} in {r['steps']} steps ({r['heading_refused']} "
          f"refused by the heading gate); imu samples per "
          f"message {r['samples_per_imu_message']:.2f}; {posed}")  # fmt: skip
    if r["walk_ended_in_window"]:
        print("          the walk ended inside the measured window: the figures cover less")
    cpu = "  ".join(f"{label} {100 * v:5.1f}%" for label, v in r["cpu"].items())
    print(f"          CPU (% of a core): {cpu}")
    for label, groups in r["threads"].items():
        if label != "router":
            split = ", ".join(f"{group} {100 * v:.1f}%" for group, v in groups.items())
            print(f"            {label} by thread: {split}")
    navs = [v for label, v in r["cpu"].items() if label.startswith("navigation")]
    floor = r["cpu"][FLOOR_LABEL]
    rate = r["imu_sent"] / max(r["wall_s"], 1e-9)
    per_device = sum(navs) / r["n"] * 100
    print(f"          navigation {per_device:.2f}% of a core per device; all instances "
          f"{sum(navs) / max(floor, 1e-9):.1f}x the bus floor of one receiver "
          f"(~{rate:.0f} imu msg/s)")  # fmt: skip
    cal = r["cpu"]["calibration"]
    print(f"          calibration {100 * cal / r['n']:.2f}% of a core per device (correcting)")
    b = r["budget"]
    print(f"          the bus alone at the full rate: the publisher {100 * b['publisher']:.0f}% "
          f"({b['publisher_us']:.1f} us per message) + every imu message taken off once (the "
          f"{r['k']} instance(s) split the devices) {100 * b['receivers']:.0f}% "
          f"({b['receiver_us']:.1f} us each); left of the machine for "
          f"the services' own work {100 * b['left']:.0f}% = {b['left_us_per_sample']:.1f} us CPU "
          "per imu sample")  # fmt: skip


def print_failover(r: dict, kill_after_s: float) -> None:
    f = r["failover"]
    print(f"failover run: N={r['n']} K={r['k']}, {f['victim']} SIGKILLed {kill_after_s:.1f} s "
          f"into the window with {f['moved']} devices")  # fmt: skip
    print(f"          hand-over: longest time between a moved device's poses around the kill "
          f"{f['gap_s'][0]:.2f} s (median over the moved devices), {f['gap_s'][1]:.2f} s (worst); "
          f"longest stretch of device time without a pose {1e3 * f['device_gap_s']:.0f} ms; "
          f"the survivor counted {f['handovers']} hand-overs and {f['backfilled']} samples "
          "fetched from the backfill")  # fmt: skip
    print(
        f"          no jump: fastest foot between consecutive poses of the moved devices "
        f"{f['speed_m_s'][0]:.1f} m/s before the kill, {f['speed_m_s'][1]:.1f} m/s after"
    )


def profile_top(folder: Path, entries: int) -> None:
    import json

    found = sorted(folder.glob("navigation-*.profile.json"))
    if not found:
        print("no profile written")
        return
    profile = json.loads(found[0].read_text())
    idle = ("bus.py", "threading.py", "runtime.py:251(wait)", "selectors.py")
    own = {k: v for k, v in profile["own"].items() if not k.startswith(idle)}
    busy = sum(own.values())
    print(
        f"profile of one navigation instance: stack samples of its busy threads ({busy} samples; "
        "a thread waiting for its channel, the ticker and the main thread's wait left out):"
    )
    print("  own (the innermost frame):")
    for name, count in sorted(own.items(), key=lambda kv: kv[1], reverse=True)[:entries]:
        print(f"    {100 * count / busy:5.1f}%  {name}")
    print("  total (anywhere on the stack):")
    total = {k: v for k, v in profile["total"].items() if not k.startswith(("threading.py",))}
    for name, count in sorted(total.items(), key=lambda kv: kv[1], reverse=True)[:entries]:
        print(f"    {100 * count / busy:5.1f}%  {name}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", default="1,10,25,50", help="numbers of devices")
    parser.add_argument("--instances", default="1,2", help="numbers of navigation instances")
    parser.add_argument("--seconds", type=float, default=8.0, help="measured window per run")
    parser.add_argument("--rate", type=float, default=400.0, help="imu rate per device, Hz")
    parser.add_argument(
        "--block", type=int, default=1,
        help="imu samples per message (acquisition's --block; default 1, as it sends)",
    )  # fmt: skip
    parser.add_argument("--profile-devices", type=int, default=25, help="0: no profile run")
    parser.add_argument(
        "--cpu-profile-devices", type=int, default=50,
        help="N of a run with one instance whose navigation and calibration are CPU-profiled "
        "by Linux perf (bench/cpu_profile.py; skipped without perf); 0: none",
    )  # fmt: skip
    parser.add_argument("--handlers-only", action="store_true", help="only the in-process profile")
    parser.add_argument(
        "--recorder", action="store_true",
        help="run the recorder too (every stream; its publishers wait for it: BLOCK)",
    )  # fmt: skip
    parser.add_argument(
        "--failover-devices", type=int, default=25,
        help="N of a run with two instances, the one with the most devices SIGKILLed halfway "
        "through the window (the hand-over under load); 0: none",
    )  # fmt: skip
    parser.add_argument("--publish", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--put-probe", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--floor", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--navigate-profiled", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--instance", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--sent", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        return publisher_main(args)
    if args.floor:
        return floor_main(args)
    if args.navigate_profiled:
        return navigate_profiled_main(args)
    if args.put_probe is not None:
        return put_probe_main(args)
    counts = [int(x) for x in args.counts.split(",")]
    instances = [int(x) for x in args.instances.split(",")]
    if not args.recorder:
        print(
            "the recorder is not in these runs (--recorder adds it; bench/bench_record.py "
            "measures it alone)"
        )
    print(f"bench_pipeline: {os.cpu_count()} CPUs, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())} (a shared machine: figures move with "
          "its load)")  # fmt: skip
    put_probe()
    kernel = kernel_us_per_sample(FleetWalk(1, 12.0, args.rate))
    print(f"baseline: the filter kernel alone, one sample pushed and its causal pose: {kernel:.1f} "
          f"us CPU per sample = {kernel * args.rate / 1e4:.2f}% of a core per {args.rate:.0f} Hz "
          "device")  # fmt: skip
    if args.profile_devices:
        handler_us = handler_profile(args.profile_devices, 4.0, args.rate, 16)
        print(f"navigation handlers in-process (no profiler): {handler_us:.1f} us CPU per imu "
              f"sample, {handler_us * args.rate / 1e4:.2f}% of a core per device; the kernel "
              f"alone {kernel:.1f} us ({handler_us / kernel:.1f}x)")  # fmt: skip
        mag_us = calibration_handler_profile(args.profile_devices, 16.0, args.rate, 12)
        mag_rate = args.rate / FleetWalk.mag_every
        print(f"calibration handlers in-process (no profiler): {mag_us:.1f} us CPU per "
              f"magnetometer sample corrected, {mag_us * mag_rate / 1e4:.2f}% of a core per "
              f"device at {mag_rate:.0f} Hz")  # fmt: skip
    if args.handlers_only:
        return 0
    results = []
    if args.block > 1:
        print(f"imu in blocks of {args.block} samples, each put when its last sample is due "
              f"(its first waits {1e3 * (args.block - 1) / args.rate:.1f} ms more)")  # fmt: skip
    print(
        "a publisher that wakes late puts each device's samples due by then as one message, "
        "as acquisition sends what one serial read gave it"
    )
    with tempfile.TemporaryDirectory(prefix="magstep-bench-pipeline-") as tmp:
        for k in instances:
            for n in counts:
                result = run_config(
                    n, k, args.seconds, args.rate, Path(tmp) / f"n{n}k{k}", False, args.recorder,
                    block=args.block,
                )  # fmt: skip
                print_result(result)
                results.append(result)
                sys.stdout.flush()
        for k in instances:
            held = [r["n"] for r in results if r["k"] == k and r["holds"]]
            print(f"largest N that holds with K={k}: {max(held) if held else 'none'}")
        if args.failover_devices:
            result = run_config(
                args.failover_devices, 2, args.seconds, args.rate, Path(tmp) / "failover", False,
                args.recorder, block=args.block, kill_after_s=args.seconds / 2,
            )  # fmt: skip
            print_failover(result, args.seconds / 2)
            print_result(result)
            sys.stdout.flush()
        idle = run_config(10, 1, args.seconds, args.rate, Path(tmp) / "idle", False, False, False)
        print(
            f"calibration idle (no session, no fit), N=10: "
            f"{100 * idle['cpu']['calibration'] / 10:.2f}% of a core per device "
            f"(bus floor of one imu receiver {100 * idle['cpu'][FLOOR_LABEL]:.1f}%)"
        )
        if args.profile_devices:
            folder = Path(tmp) / "profile"
            result = run_config(
                args.profile_devices, 1, args.seconds, args.rate, folder, True, args.recorder,
                block=args.block,
            )  # fmt: skip
            print(f"profile run: N={args.profile_devices} K=1, one instance under a stack sampler")
            print_result(result)
            profile_top(folder, 14)
        if args.cpu_profile_devices and cpu_profile.PERF is None:
            print("no CPU profile run: perf is not installed (Debian: apt-get install linux-perf)")
        elif args.cpu_profile_devices:
            n = args.cpu_profile_devices
            result = run_config(
                n, 1, args.seconds, args.rate, Path(tmp) / "cpu", False, args.recorder,
                block=args.block, cpu_profiled=("navigation-1", "calibration"),
            )  # fmt: skip
            print(f"CPU profile run: N={n} K=1, navigation and calibration sampled on CPU by perf")
            print_result(result)
            for label, found in result["cpu_profiles"].items():
                cpu_profile.print_summary(label, found)
    return 0


if __name__ == "__main__":
    from services.navigation.kernel_cache import drop_stale_cache

    drop_stale_cache()
    raise SystemExit(main())
