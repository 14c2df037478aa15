"""Recorder throughput with zero loss, and its memory over a run.

A separate publishing process puts imu-sized messages (one-sample imu blocks, about 140 bytes) as
fast as the bus takes them (congestion control BLOCK), with a packet counter that increases by one.
A `magstep record` process writes them to MCAP. At the end the recorder is stopped, its files are
read back, and the bench checks that every message is there, in order, with no counter gap.

Figures: messages/s written end to end; the recorder's resident memory (RSS) sampled every 0.5 s,
at the start, middle and end, and its peak; the same messages classified and written to MCAP in
this process with no bus (baseline, the best of three passes), and the ratio; the CPU time of the
recorder's and the publisher's threads. The memory bound is stated and checked.

    .venv/bin/python bench/bench_record.py              # about 30 s of publishing
    .venv/bin/python bench/bench_record.py --minutes 10 # the flat-memory run
    .venv/bin/python bench/bench_record.py --recorder-root ../other-checkout  # another build
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import msgpack  # noqa: E402
from procstat import thread_cpu_s  # noqa: E402

if TYPE_CHECKING:
    import zenoh

NAMESPACE = "benchrec"
KEY = f"{NAMESPACE}/dev/bench/imu"
RSS_BOUND_MIB = 320.0
"""Stated bound on the recorder's resident memory, whatever the run length: interpreter, zenoh,
numpy and numba (for the bulk reader of ``common.bulk_decode``), the bounded sample queue (1024
samples, each of which may hold a zenoh receive buffer of up to 64 KiB alive: 64 MiB), the drained
batch, the open chunk (1 MiB) and its compressed copy, zenoh's own link buffers and allocator slack
(measured, not derived)."""


def imu_payload(counter: int, t: float) -> bytes:
    """One-sample imu block as ``common.messages.encode`` lays it out (same fields and types)."""
    return msgpack.packb(
        {
            "v": 1,
            "type": "imu",
            "device": "bench",
            "t_device": [counter * 0.0025],
            "counter": [counter],
            "t_host": [t],
            "acc": [[0.123456789, -0.23456789, 9.80665]],
            "gyr": [[0.0123456789, -0.0234567, 0.0345678]],
            "n": 1,
        },
        use_bin_type=True,
    )


def publish(endpoint: str, seconds: float) -> None:
    """Publisher role: put messages for ``seconds`` after a subscriber matches; print the count."""
    import zenoh

    from common import bus

    conf = bus.make_config(listen=[], connect=[endpoint])
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 60
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                print(json.dumps({"error": "no subscriber"}), flush=True)
                return
            time.sleep(0.01)
        start = time.monotonic()
        end = start + seconds
        counter = 0
        now = time.time()
        while True:
            put = pub.put
            for _ in range(1000):
                put(imu_payload(counter, now))
                counter += 1
            now = time.time()
            if time.monotonic() >= end:
                break
        elapsed = time.monotonic() - start
        print(json.dumps({"sent": counter, "seconds": elapsed, "start": start}), flush=True)
        time.sleep(1.0)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def rss_mib(pid: int) -> tuple[float, float]:
    """(current, peak) resident set size of a process in MiB, from /proc."""
    values = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            name, _, rest = line.partition(":")
            if name in ("VmRSS", "VmHWM"):
                values[name] = int(rest.split()[0]) / 1024
    return values.get("VmRSS", 0.0), values.get("VmHWM", 0.0)


def cpu_between(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    """CPU seconds per thread name spent between two ``thread_cpu_s`` readings."""
    return {name: after[name] - before.get(name, 0.0) for name in after}


def recorder_status(session: zenoh.Session, instance: str) -> tuple[int, dict] | None:
    """Messages the recorder INSTANCE says it has written and its status details, or None when
    it does not answer."""
    from common import bus, keys, messages

    for reply in session.get(keys.status(NAMESPACE, "recorder", instance), timeout=2.0):
        if reply.ok is not None:
            status = messages.decode(bus.sample_bytes(reply.ok), "status")
            return status.counters.get("written", 0), status.details or {}
    return None


BASELINE_REPEATS = 3
"""The baseline is the best of this many passes, so that a moment of other load on a shared
machine does not lower the bar."""


def baseline(count: int) -> float:
    """Messages/s classified and written to MCAP in this process, no bus."""
    from services.recorder import rotation, schemas

    payloads = [imu_payload(i, time.time()) for i in range(count)]
    with tempfile.TemporaryDirectory() as tmp:
        writer = rotation.RecordingWriter(tmp)
        start = time.perf_counter()
        for i, payload in enumerate(payloads):
            found = schemas.classify(payload)
            writer.write(KEY, schemas.schema_for(found.kind), payload, found.log_time_ns or i, i)
        writer.close()
        return count / (time.perf_counter() - start)


def recorder_work_us(count: int, batch: int = 256) -> float:
    """CPU time (us) per message of this checkout's recorder (``Recorder.record_many``: classify,
    counters, Foxglove decimation, MCAP write) on the same messages in batches, no bus."""
    from common import bus
    from services.recorder import rotation
    from services.recorder.service import Recorder
    from services.runtime import Service

    now = time.time()
    entries = [(KEY, imu_payload(i, now), i) for i in range(count)]
    with tempfile.TemporaryDirectory() as tmp:
        writer = rotation.RecordingWriter(tmp)
        service = Service("recorder", bus.BusSettings(namespace=NAMESPACE), instance="inproc")
        recorder = Recorder(service, writer, f"{NAMESPACE}/**")
        recorder.record_many(entries[:batch], now)
        start = time.process_time()
        for first in range(batch, count, batch):
            recorder.record_many(entries[first : first + batch], now)
        spent = time.process_time() - start
        writer.close()
    return spent / (count - batch) * 1e6


def check_files(folder: Path, expected: int) -> tuple[int, int, int]:
    """(messages, counter gaps, out-of-order) over every file of a run, in name order."""
    from common.io import mcap_reader

    messages_seen = gaps = disorder = 0
    last = -1
    for path in sorted(folder.glob("*.mcap")):
        reader = mcap_reader.RecordingReader(path)
        for message in reader.messages():
            if message.message_encoding != "msgpack":  # the Foxglove copies
                continue
            counter = msgpack.unpackb(message.data)["counter"][0]
            if counter > last + 1:
                gaps += counter - last - 1
            elif counter <= last:
                disorder += 1
            last = counter
            messages_seen += 1
        if not reader.result.complete:
            print(f"warning: {path} is not complete: {reader.result.reason}")
    return messages_seen, gaps + max(0, expected - 1 - last), disorder


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="publishing time (default 30)")
    parser.add_argument("--minutes", type=float, default=None, help="publishing time in minutes")
    parser.add_argument("--baseline-messages", type=int, default=200_000)
    parser.add_argument(
        "--recorder-root",
        type=Path,
        default=ROOT,
        help="run the recorder from this checkout (another build, to compare in the same run)",
    )
    parser.add_argument(
        "--queue", type=int, default=None, help="the recorder's --queue (default its own)"
    )
    parser.add_argument("--publish", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    seconds = args.minutes * 60 if args.minutes is not None else args.seconds
    if args.publish:
        publish(args.publish, seconds)
        return 0

    import zenoh

    from common import bus

    rates = [baseline(args.baseline_messages) for _ in range(BASELINE_REPEATS)]
    base = max(rates)
    print(
        f"baseline (no bus, classify + MCAP write in one process): {base:,.0f} msg/s "
        f"(best of {', '.join(f'{r:,.0f}' for r in rates)})"
    )

    work = min(recorder_work_us(args.baseline_messages // 2) for _ in range(BASELINE_REPEATS))
    print(
        f"recorder work in process (this checkout, batches of 256, no bus): {work:.2f} us CPU "
        "per message (best of 3)"
    )

    hub = f"tcp/127.0.0.1:{free_port()}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    instance = "bench"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rec"
        session = zenoh.open(bus.make_config(listen=[hub], connect=[]))
        recorder = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "record",
                "--out",
                str(out),
                "--namespace",
                NAMESPACE,
                "--connect",
                hub,
                "--listen",
                endpoint,
                "--instance",
                instance,
                *(["--queue", str(args.queue)] if args.queue else []),
            ],
            cwd=args.recorder_root,
            stderr=open(Path(tmp) / "recorder.log", "wb"),
        )
        publisher = subprocess.Popen(
            [sys.executable, __file__, "--publish", endpoint, "--seconds", str(seconds)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        samples: list[tuple[float, float]] = []
        started = time.monotonic()
        cpu_start = {"recorder": thread_cpu_s(recorder.pid), "publisher": {}}
        try:
            while publisher.poll() is None:
                if not cpu_start["publisher"]:
                    cpu_start["publisher"] = thread_cpu_s(publisher.pid)
                cpu_publisher = thread_cpu_s(publisher.pid)
                samples.append((time.monotonic() - started, rss_mib(recorder.pid)[0]))
                time.sleep(0.5)
            report = json.loads(publisher.stdout.read().splitlines()[0])
            if "error" in report:
                print(f"publisher: {report['error']}")
                return 1
            sent = report["sent"]
            deadline = time.monotonic() + 120
            while (status := recorder_status(session, instance) or (0, {}))[0] < sent:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.05)
            drained = time.monotonic()
            peak = rss_mib(recorder.pid)[1]
            cpu = {
                "recorder": cpu_between(cpu_start["recorder"], thread_cpu_s(recorder.pid)),
                "publisher": cpu_between(cpu_start["publisher"], cpu_publisher),
            }
        finally:
            recorder.send_signal(signal.SIGTERM)
            recorder.wait(timeout=60)
            session.close()
        elapsed = report["seconds"]
        seen, gaps, disorder = check_files(out, sent)
        files = len(list(out.glob("*.mcap")))
        size = sum(p.stat().st_size for p in out.glob("*.mcap"))
        log_text = (Path(tmp) / "recorder.log").read_text()
    lost = sent - seen
    rate = seen / (drained - report["start"])
    steady = [rss for t, rss in samples if t > 3.0] or [rss for _, rss in samples]
    print(
        f"published {sent:,} messages in {elapsed:.1f} s from a separate process (BLOCK), "
        f"all written {drained - report['start']:.1f} s after the first"
    )
    print(
        f"recorded  {seen:,} messages in {files} file(s), {size / 2**20:.1f} MiB; "
        f"lost {lost}, counter gaps {gaps}, out of order {disorder}"
    )
    print(
        f"throughput with zero loss: {rate:,.0f} msg/s (target >= 50,000)"
        if lost == 0 and gaps == 0
        else f"throughput: {rate:,.0f} msg/s WITH LOSS"
    )
    print(f"ratio to baseline: {rate / base:.2f}")
    details = status[1]
    if details.get("batches"):
        print(
            f"recorder batches: {details['batches']:,}, {seen / details['batches']:.1f} messages "
            f"per batch; {details.get('read_in_bulk', 0):,} payloads read in bulk"
        )
    span = drained - report["start"]
    for role, threads in cpu.items():
        busiest = sorted(threads.items(), key=lambda item: -item[1])[:4]
        print(
            f"{role} CPU over the run: {sum(threads.values()) / span * 100:.0f} % of a core "
            f"({sum(threads.values()) / seen * 1e6:.1f} us per message); busiest threads "
            + ", ".join(f"{name} {t / span * 100:.0f} %" for name, t in busiest)
        )
    if samples:
        tenth = max(1, len(samples) // 10)
        trace = ", ".join(f"{t:.0f}s {rss:.0f}" for t, rss in samples[::tenth])
        print(f"recorder RSS MiB over the run: {trace}")
    if steady:
        third = max(1, len(steady) // 3)
        print(
            f"recorder RSS MiB: first third max {max(steady[:third]):.1f}, last third max "
            f"{max(steady[-third:]):.1f}, peak (VmHWM) {peak:.1f}; bound {RSS_BOUND_MIB:.0f} "
            f"-> {'within' if peak <= RSS_BOUND_MIB else 'EXCEEDED'}"
        )
    if "recorder_lost" in log_text or "write_failed" in log_text:
        print("recorder reported losses: see its log")
    return 0 if lost == 0 and gaps == 0 and disorder == 0 and peak <= RSS_BOUND_MIB else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
