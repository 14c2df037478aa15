"""The web service under 10 devices at 400 Hz: CPU, memory over time, bus→page delay.

A separate publisher process synthesises the poses of DEVICES walking circles (one-sample pose
blocks, as navigation would put them without its rate limit: 10 × 400 = 4000 messages/s) with the
host time of each put in ``t_host``. A `magstep web` process serves them to two readers: the page
itself in headless chromium (selenium + chromedriver), which records the age of every new pose
when its frame arrives and when its canvas draws it (``magstepView.latency``), and a WebSocket
client in this process that reads frames as the page does, for every device in every frame: the
age of the newest pose the page shows when it gets it.

Baselines in the same run: a plain zenoh subscriber in a process of its own on the same poses
(the bus alone), and the web process's CPU before any pose arrives (idle). Figures: CPU of the
web process (% of one core) idle and loaded, its resident memory sampled every second (start,
middle, end, peak) against the stated bound, the delay p50/p99 through the page and through the
bus alone.

    .venv/bin/python bench/bench_web.py                  # 60 s of load
    .venv/bin/python bench/bench_web.py --minutes 60     # the hour-long memory run
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import msgpack  # noqa: E402
from bench_record import free_port, rss_mib  # noqa: E402

NAMESPACE = "benchweb"
DEVICES = 10
RATE_HZ = 400.0
SPEED_M_S = 1.4
RADIUS_M = 15.0
RSS_BOUND_MIB = 300.0
"""Stated bound on the web service's resident memory, whatever the run length: interpreter,
zenoh, numpy and aiohttp (about 110 MiB idle), the pose RingChannel (4096 samples), the tracks at
their cap (MAX_TRACK_POINTS × 3 floats × MAX_DEVICES, about 60 MiB as Python tuples at 64
devices, 10 MiB at 10) and allocator slack (measured, not derived)."""


def pose_payload(device: str, k: int, t_host: float, speed_m_s: float) -> bytes:
    """Sample k of a device walking a circle of RADIUS_M, as `common.messages.encode` lays out a
    one-sample pose block."""
    angle = speed_m_s * k / RATE_HZ / RADIUS_M
    heading = angle + math.pi / 2
    return msgpack.packb(
        {
            "v": 1,
            "type": "pose",
            "device": device,
            "t_device": [k / RATE_HZ],
            "t_host": [t_host],
            "position": [[RADIUS_M * math.cos(angle), RADIUS_M * math.sin(angle), 0.0]],
            "velocity": [[-speed_m_s * math.sin(angle), speed_m_s * math.cos(angle), 0.0]],
            "quaternion": [[math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2)]],
            "heading": [heading],
            "position_std": [[0.2, 0.2, 0.05]],
            "velocity_std": [[0.01, 0.01, 0.01]],
            "attitude_std": [[0.001, 0.001, 0.02]],
            "heading_std": [0.02],
            "stance": [k % 400 < 160],
            "heading_update": [k % 400 == 0],
            "mag_aided": True,
            "n": 1,
        },
        use_bin_type=True,
    )


def publish(endpoint: str, seconds: float, speed_m_s: float) -> None:
    """Publisher role: DEVICES × RATE_HZ poses for ``seconds``; prints what it sent."""
    import zenoh

    from common import bus, keys

    conf = bus.make_config(listen=[], connect=[endpoint])
    with zenoh.open(conf) as session:
        names = [f"bench{i:02d}" for i in range(DEVICES)]
        pubs = [session.declare_publisher(keys.pose(NAMESPACE, n)) for n in names]
        start = time.monotonic()
        k = sent = 0
        while time.monotonic() - start < seconds:
            due = start + k / RATE_HZ
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.time()
            for name, pub in zip(names, pubs, strict=True):
                pub.put(pose_payload(name, k, now, speed_m_s))
            sent += DEVICES
            k += 1
        elapsed = time.monotonic() - start
        print(json.dumps({"sent": sent, "seconds": elapsed, "rate": sent / elapsed}), flush=True)


def bus_baseline(endpoint: str, seconds: float) -> None:
    """Baseline role, a process of its own: the delay of every pose to a plain zenoh subscriber;
    prints p50, p99 and the count once no pose came for 3 s (or after ``seconds`` + 30 s)."""
    import zenoh

    from common import bus, keys

    delays: list[float] = []
    conf = bus.make_config(listen=["tcp/127.0.0.1:0"], connect=[endpoint])
    with zenoh.open(conf) as session:
        subscriber = session.declare_subscriber(
            keys.all_devices(NAMESPACE, "pose"), zenoh.handlers.FifoChannel(65536)
        )
        print(json.dumps({"ready": True}), flush=True)
        deadline = time.monotonic() + seconds + 30
        last = time.monotonic()
        while time.monotonic() < deadline and not (delays and time.monotonic() - last > 3.0):
            sample = subscriber.handler.try_recv()
            if sample is None:
                time.sleep(0.0005)
                continue
            last = time.monotonic()
            t_host = msgpack.unpackb(sample.payload.to_bytes())["t_host"][0]
            delays.append(time.time() - t_host)
    print(json.dumps({"p50": percentile(delays, 50), "p99": percentile(delays, 99),
                      "count": len(delays)}), flush=True)  # fmt: skip


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q / 100 * len(ordered)))] if ordered else math.nan


async def page_client(url: str, delays: list[float], stop: threading.Event) -> int:
    """Read frames like the page does; the delay of each device's pose in each frame that brings
    a new one."""
    import aiohttp

    frames = 0
    shown: dict[str, float] = {}
    async with aiohttp.ClientSession() as client, client.ws_connect(url, max_msg_size=0) as ws:
        while not stop.is_set():
            try:
                message = await ws.receive(timeout=1.0)
            except TimeoutError:
                continue
            if message.type != aiohttp.WSMsgType.TEXT:
                break
            now = time.time()
            frame = json.loads(message.data)
            if frame.get("type") != "frame":
                continue
            frames += 1
            for name, device in frame["devices"].items():
                pose = device["pose"]
                if pose is not None and pose["t_host"] != shown.get(name):
                    shown[name] = pose["t_host"]
                    delays.append(now - pose["t_host"])
    return frames


class Browser:
    """Debian's chromium, headless through chromedriver (selenium), showing the page; the page
    itself keeps the age of every new pose when its frame arrived and when the canvas drew it
    (``magstepView.latency``, app.js)."""

    def __init__(self, url: str) -> None:
        from services.web.headless import open_browser

        self.driver = open_browser()
        self.driver.get(url)

    def latency(self) -> dict[str, list[float]]:
        return self.driver.execute_script("return window.magstepView.latency;")

    def close(self) -> None:
        self.driver.quit()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="load time (default 60)")
    parser.add_argument("--minutes", type=float, default=None, help="load time in minutes")
    parser.add_argument("--speed", type=float, default=SPEED_M_S, help="walking speed, m/s")
    parser.add_argument("--no-browser", action="store_true",
                        help="skip the measurement inside headless chromium")  # fmt: skip
    parser.add_argument("--publish", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--bus-baseline", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    seconds = args.minutes * 60 if args.minutes is not None else args.seconds
    if args.publish:
        publish(args.publish, seconds, args.speed)
        return 0
    if args.bus_baseline:
        bus_baseline(args.bus_baseline, seconds)
        return 0

    import zenoh

    from common import bus

    router = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    session = zenoh.open(bus.make_config(mode="router", listen=[router], connect=[]))
    web = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "web", "--namespace", NAMESPACE,
         "--connect", router, "--listen", f"127.0.0.1:{port}"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    stop = threading.Event()
    page_delays: list[float] = []
    result: dict = {}
    try:
        time.sleep(5.0)
        if web.poll() is not None:
            print(f"web did not start: {web.stderr.read()}")
            return 1
        idle_cpu0, idle_t0 = cpu_seconds(web.pid), time.monotonic()
        time.sleep(5.0)
        idle_cpu = (cpu_seconds(web.pid) - idle_cpu0) / (time.monotonic() - idle_t0)

        def client() -> None:
            result["frames"] = asyncio.run(
                page_client(f"ws://127.0.0.1:{port}/ws", page_delays, stop)
            )

        reader = threading.Thread(target=client, daemon=True)
        reader.start()
        browser = None
        if not args.no_browser:
            try:
                browser = Browser(f"http://127.0.0.1:{port}/")
            except Exception as exc:  # no chromium here, or it would not start
                print(f"no browser measurement: {exc}")
        baseline = subprocess.Popen(
            [sys.executable, __file__, "--bus-baseline", router, "--seconds", str(seconds)],
            cwd=ROOT, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        baseline.stdout.readline()
        publisher = subprocess.Popen(
            [sys.executable, __file__, "--publish", router, "--seconds", str(seconds),
             "--speed", str(args.speed)],
            cwd=ROOT, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        rss: list[tuple[float, float]] = []
        start = time.monotonic()
        cpu0 = cpu_seconds(web.pid)
        while publisher.poll() is None:
            time.sleep(1.0)
            rss.append((time.monotonic() - start, rss_mib(web.pid)[0]))
        loaded_cpu = (cpu_seconds(web.pid) - cpu0) / (time.monotonic() - start)
        sent = json.loads(publisher.stdout.read())
        peak = rss_mib(web.pid)[1]
        time.sleep(1.0)
        state = json.loads(_get(f"http://127.0.0.1:{port}/api/state"))
        bus_alone = json.loads(baseline.stdout.readline())
        in_browser = browser.latency() if browser is not None else None
    finally:
        stop.set()
        if browser is not None:
            browser.close()
        web.terminate()
        web.wait(30)
        session.close()
    points = sum(d["total_points"] for d in state["devices"].values())
    print(f"load: {DEVICES} devices × {RATE_HZ:.0f} Hz poses, {sent['rate']:,.0f} poses/s put "
          f"for {sent['seconds']:.0f} s ({sent['sent']:,} poses), at {args.speed} m/s")  # fmt: skip
    print(f"web CPU: idle {100 * idle_cpu:.1f} % of one core (baseline), loaded "
          f"{100 * loaded_cpu:.1f} % ({loaded_cpu / max(idle_cpu, 1e-3):.1f}× idle)")  # fmt: skip
    mid = rss[len(rss) // 2][1] if rss else math.nan
    print(f"web RSS: start {rss[0][1]:.1f} MiB, middle {mid:.1f} MiB, end {rss[-1][1]:.1f} MiB, "
          f"peak {peak:.1f} MiB (bound {RSS_BOUND_MIB:.0f} MiB: "
          f"{'within' if peak <= RSS_BOUND_MIB else 'EXCEEDED'})")  # fmt: skip
    for minute in range(0, int(rss[-1][0]) + 1, 60) if len(rss) > 120 else ():
        sample = min(rss, key=lambda r: abs(r[0] - minute))
        print(f"  RSS at {sample[0]:6.0f} s: {sample[1]:.1f} MiB")
    print(f"track points kept: {points:,} over {len(state['devices'])} devices "
          f"(cap {state_cap()} per device)")  # fmt: skip
    print(f"frames to the page: {result.get('frames', 0):,}")
    p50, p99 = percentile(page_delays, 50), percentile(page_delays, 99)
    b50, b99 = bus_alone["p50"], bus_alone["p99"]
    print(f"delay bus → page: p50 {1e3 * p50:.1f} ms, p99 {1e3 * p99:.1f} ms "
          f"({len(page_delays):,} device-frames)")  # fmt: skip
    print(f"delay bus alone (baseline, zenoh subscriber): p50 {1e3 * b50:.2f} ms, "
          f"p99 {1e3 * b99:.2f} ms ({bus_alone['count']:,} poses)")  # fmt: skip
    for what, ages in (in_browser or {}).items():
        a50, a99 = percentile(ages, 50), percentile(ages, 99)
        print(f"delay bus → chromium, pose {what}: p50 {1e3 * a50:.1f} ms, "
              f"p99 {1e3 * a99:.1f} ms (last {len(ages):,} poses; "
              f"{a50 / b50:.0f}× / {a99 / b99:.0f}× the bus alone)")  # fmt: skip
    print(f"page / bus delay: p50 {p50 / b50:.0f}×, p99 {p99 / b99:.0f}× "
          f"(the page is pushed at most {push_hz():.0f} times a second)")  # fmt: skip
    return 0 if peak <= RSS_BOUND_MIB else 1


def _get(url: str) -> str:
    import urllib.request

    with urllib.request.urlopen(url, timeout=10) as answer:
        return answer.read().decode()


def state_cap() -> int:
    from services.web.state import MAX_TRACK_POINTS

    return MAX_TRACK_POINTS


def push_hz() -> float:
    from services.web.service import PUSH_HZ

    return PUSH_HZ


if __name__ == "__main__":
    sys.exit(main())
