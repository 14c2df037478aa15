"""Speed of the live navigation path: one device's samples as the service gets them (blocks of
one imu sample, a corrected mag sample every fourth) through DeviceNavigation, against the
filter alone (Navigator.push_rows, one sample per call) in the same run.

Prints µs per sample for both and their ratio (the cost of pairing, pending queue and pose
selection on top of the kernel). Then a take-up's replay: TAKE_UP_MESSAGES one-sample messages
of one device given one by one (DeviceNavigation.run each, as navigation once replayed them)
against one filter-bank step with the messages' ends (as it replays them now), with whether the
two gave the same poses. Input: a PyShoe VICON walk when ../shared is present, else a
synthetic rest/swing signal.
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_ins import load_walk  # noqa: E402

from common import messages  # noqa: E402
from common.ins.filter import Navigator, NavParams  # noqa: E402
from services.navigation.service import DeviceNavigation  # noqa: E402

SAMPLES = 20_000


def blocks(t: np.ndarray, acc: np.ndarray, gyr: np.ndarray):
    """Per-sample imu blocks and, every fourth sample, a mag block of the same counter."""
    field = np.array([0.2, 0.0, -0.45])
    for k in range(len(t)):
        tk = t[k : k + 1]
        counter = np.array([k], dtype=np.int64)
        imu = messages.ImuBlock("d", tk, counter, tk, acc[k : k + 1], gyr[k : k + 1])
        mag = messages.MagBlock("d", tk, counter, tk, field[None, :], "uT") if k % 4 == 0 else None
        yield imu, mag


def run_device(t, acc, gyr) -> float:
    device = DeviceNavigation.alone("d", NavParams(mag=True), 100.0, 2.0)
    prepared = list(blocks(t, acc, gyr))
    start = time.process_time()
    for imu, mag in prepared:
        if mag is not None:
            device.add_mag(mag)
        row = device.add_imu(imu)
        if row is not None:
            device.pose_payload(row[0])
    return (time.process_time() - start) / len(t) * 1e6


def run_kernel(t, acc, gyr) -> float:
    navigator = Navigator(NavParams(mag=True))
    start = time.process_time()
    for k in range(len(t)):
        navigator.push_rows(t[k], acc[k], gyr[k])
    return (time.process_time() - start) / len(t) * 1e6


TAKE_UP_MESSAGES = 400


def run_replay(t, acc, gyr, joined: bool) -> tuple[float, np.ndarray]:
    """CPU µs per sample of replaying one-sample messages (after an aligned start of the walk),
    and the poses they gave."""
    device = DeviceNavigation.alone("d", NavParams(mag=False), 100.0, 2.0)
    device.run(t[:800], acc[:800], gyr[:800], np.arange(800, dtype=np.int64), poses=False)
    part = slice(800, 800 + TAKE_UP_MESSAGES)
    tr, ar, gr = t[part], acc[part], gyr[part]
    counter = np.arange(800, 800 + len(tr), dtype=np.int64)
    rows = []
    start = time.process_time()
    if joined:
        slots = np.full(len(tr), device.slot, dtype=np.int64)
        poses, _, _ = device.bank.step(slots, tr, ar, gr, counter, ends=np.ones(len(tr), bool))
        rows.append(poses)
    else:
        for k in range(len(tr)):
            poses, _ = device.run(tr[k : k + 1], ar[k : k + 1], gr[k : k + 1], counter[k : k + 1])
            rows.append(poses)
    cost = (time.process_time() - start) / len(tr) * 1e6
    device.release()
    return cost, np.concatenate(rows)


def main() -> int:
    t, acc, gyr, source = load_walk(SAMPLES)
    run_kernel(t[:500], acc[:500], gyr[:500])
    run_device(t[:500], acc[:500], gyr[:500])
    kernel = min(run_kernel(t, acc, gyr) for _ in range(5))
    device = min(run_device(t, acc, gyr) for _ in range(5))
    print(f"live navigation path, {len(t)} samples of {source}, best of 5, CPU time")
    print(f"  filter alone (push_rows per sample)      {kernel:8.2f} us/sample")
    print(f"  DeviceNavigation (pairing, poses)        {device:8.2f} us/sample")
    print(f"  ratio                                    {device / kernel:8.2f} x")
    one_by_one = min(run_replay(t, acc, gyr, joined=False)[0] for _ in range(5))
    joined = min(run_replay(t, acc, gyr, joined=True)[0] for _ in range(5))
    same = np.array_equal(
        run_replay(t, acc, gyr, joined=False)[1], run_replay(t, acc, gyr, joined=True)[1]
    )
    print(f"take-up replay, {TAKE_UP_MESSAGES} one-sample messages of one device, best of 5")
    print(f"  one by one (DeviceNavigation.run each)   {one_by_one:8.2f} us/sample")
    print(f"  one bank step with message ends          {joined:8.2f} us/sample")
    print(f"  ratio                                    {one_by_one / joined:8.2f} x")
    print(f"  same poses: {'yes' if same else 'NO'}")
    return 0


if __name__ == "__main__":
    from services.navigation.kernel_cache import drop_stale_cache

    drop_stale_cache()
    sys.exit(main())
