"""Speed of the navigation filter: batch samples/s and streaming per-sample latency, against the
plain per-sample NumPy implementation of the same filter (common.ins.reference) in the same run.

Input: the PyShoe VICON walk from ../shared/data/foot when present (repeated to length), else a
synthetic rest/swing signal. Targets: batch >= 200 000 samples/s, streaming median < 20 µs.
"""

from __future__ import annotations

import os
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.ins.filter import Navigator, navigate  # noqa: E402
from common.ins.reference import ReferenceNavigator  # noqa: E402

WALK = ROOT.parent / "shared" / "data" / "foot" / "pyshoe-vicon-2017-11-22-11-22-03.csv"


def load_walk(n_samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    if WALK.is_file():
        data = np.loadtxt(WALK, delimiter=",", skiprows=1)
        source = WALK.name
    else:
        rng = np.random.default_rng(0)
        n = 6000
        t = np.arange(n) / 200.0
        moving = (np.floor(t) % 2 == 1).astype(float)[:, None]
        acc = np.array([0, 0, 9.81]) + moving * 5 * np.sin(2 * np.pi * t)[:, None]
        acc = acc + 0.01 * rng.standard_normal((n, 3))
        gyr = moving * 3 * np.sin(2 * np.pi * t)[:, None] + 0.001 * rng.standard_normal((n, 3))
        data = np.column_stack([t, acc, gyr])
        source = "synthetic"
    reps = int(np.ceil(n_samples / len(data)))
    span = data[-1, 0] - data[0, 0] + np.median(np.diff(data[:, 0]))
    tiled = np.vstack([data + np.r_[k * span, np.zeros(6)] for k in range(reps)])[:n_samples]
    return tiled[:, 0], tiled[:, 1:4].copy(), tiled[:, 4:7].copy(), source


def main() -> None:
    n = 200_000
    t, acc, gyr, source = load_walk(n)
    navigate(t[:2000], acc[:2000], gyr[:2000])  # compile / load cache
    wall, cpu = [], []
    for _ in range(3):
        start, start_cpu = time.perf_counter(), time.process_time()
        navigate(t, acc, gyr)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    batch_rate = n / min(wall)
    batch_cpu_rate = n / min(cpu)

    m = 20_000
    nav = Navigator()
    step_times = np.empty(m)
    start_cpu = time.process_time()
    for k in range(m):
        t0 = time.perf_counter()
        nav.push_rows(t[k], acc[k], gyr[k])
        step_times[k] = time.perf_counter() - t0
    stream_cpu_mean = (time.process_time() - start_cpu) / m
    stream_median = float(np.median(step_times))

    r = 2000
    rate = 1.0 / float(np.median(np.diff(t[:9])))
    ref = ReferenceNavigator(None, rate)
    ref_times = np.empty(r)
    for k in range(r):
        t0 = time.perf_counter()
        ref.step(float(t[k]), acc[k], gyr[k])
        ref_times[k] = time.perf_counter() - t0
    ref_median = float(np.median(ref_times))
    ref_rate = r / float(np.sum(ref_times))

    load = os.getloadavg()[0]
    print(
        f"input: {source}, {n} samples for batch (best of 3); load average {load:.1f} "
        f"on {os.cpu_count()} cores (wall figures suffer when the machine is shared)"
    )
    print(f"{'':34s}{'compiled':>14s}{'numpy ref':>14s}{'ratio':>10s}")
    print(f"{'batch samples/s':34s}{batch_rate:14.0f}{ref_rate:14.0f}{batch_rate / ref_rate:10.1f}")
    print(
        f"{'streaming median step (µs)':34s}{stream_median * 1e6:14.2f}{ref_median * 1e6:14.2f}"
        f"{ref_median / stream_median:10.1f}"
    )
    print(f"{'batch samples/s of CPU time':34s}{batch_cpu_rate:14.0f}")
    print(f"{'streaming p99 step (µs)':34s}{np.percentile(step_times, 99) * 1e6:14.2f}")
    print(f"{'streaming mean CPU per step (µs)':34s}{stream_cpu_mean * 1e6:14.2f}")
    print(f"batch real-time factor at 400 Hz: {batch_rate / 400:.0f}x")

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    print(
        f"targets: batch >= 200000 samples/s: {verdict(batch_rate >= 2e5)} on wall time, "
        f"{verdict(batch_cpu_rate >= 2e5)} on CPU time; "
        f"streaming median < 20 µs: {verdict(stream_median < 20e-6)}"
    )


if __name__ == "__main__":
    from services.navigation.kernel_cache import drop_stale_cache

    drop_stale_cache()
    main()
