"""CPU per payload of the messages put most often, one core: a lone inertial sample packed by
common.imu_payload (as acquisition and the fleet emulator send it) against the baseline of
messages.encode on its one-sample ImuBlock, in the same run; and a navigation filter state
(nav_state, two a second per device) encoded and decoded. Times are per call in process CPU
time, best of ``--repeats``, so that other load on a shared machine counts less against them.

    .venv/bin/python bench/bench_payloads.py
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from common import messages  # noqa: E402
from common.imu_payload import ImuEncoder  # noqa: E402
from common.ins.filter import NavParams  # noqa: E402
from services.acquisition.emulator.fleet import FleetWalk  # noqa: E402
from services.navigation.service import DeviceNavigation  # noqa: E402


def us_per_call(call: Callable[[], object], calls: int, repeats: int) -> float:
    """The least process CPU time of ``calls`` calls over ``repeats`` rounds, per call (µs)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.process_time()
        for _ in range(calls):
            call()
        best = min(best, time.process_time() - start)
    return 1e6 * best / calls


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    fleet = FleetWalk(1, 5.0, 400.0)
    data = fleet.data[0]
    k = 100
    t, acc, gyr = float(data.t[k]), data.acc[k].tolist(), data.gyr[k].tolist()
    encoder = ImuEncoder(fleet.names[0])
    block = messages.ImuBlock(
        device=fleet.names[0], t_device=np.array([t]), counter=np.array([k]),
        t_host=np.array([1.7e9]), acc=np.array([acc]), gyr=np.array([gyr]),
        status=np.array([3]),
    )  # fmt: skip
    assert encoder.encode(t, k, 1.7e9, acc, gyr, 3) == messages.encode(block)
    packed = us_per_call(lambda: encoder.encode(t, k, 1.7e9, acc, gyr, 3), args.calls, args.repeats)
    general = us_per_call(lambda: messages.encode(block), args.calls, args.repeats)
    print(f"lone imu sample, status word: packed {packed:.2f} us, messages.encode (baseline) "
          f"{general:.2f} us per payload: {general / packed:.1f}x")  # fmt: skip
    navigation = DeviceNavigation.alone(fleet.names[0], NavParams(), max_rate_hz=1e9)
    for index in range(1500):
        navigation.add_imu(messages.decode(fleet.imu_payload(0, index, 0.0), "imu"))
    state = navigation.state_message("bench")
    assert state is not None
    raw = messages.encode(state)
    calls = max(1, args.calls // 10)
    encode_us = us_per_call(lambda: messages.encode(state), calls, args.repeats)
    decode_us = us_per_call(lambda: messages.decode(raw, "nav_state"), calls, args.repeats)
    print(f"nav_state ({len(raw)} bytes): encode {encode_us:.1f} us (it decodes its output to "
          f"check it), decode {decode_us:.1f} us")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
