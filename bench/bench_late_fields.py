"""Heading updates when the corrected magnetometer comes late: what navigation's filters use.

The fleet's walks (services/acquisition/emulator/fleet.py: rectangles at 400 Hz, a field every
4th sample) go through navigation's filter bank sample by sample, each field given to the bank
a random number of imu samples after its own one, uniform in [0, L] (as a lagging calibration
hands it over). Per L it prints the heading updates from the magnetometer against the stances
ended, the fields used and those used after their sample; L = 0 (every field in time) is the
baseline of the same run.

    .venv/bin/python bench/bench_late_fields.py
    .venv/bin/python bench/bench_late_fields.py --devices 10 --seconds 15 --lateness 0,8,30,80
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.ins.bank import SLOT_INT  # noqa: E402
from common.ins.filter import NavParams  # noqa: E402
from services.acquisition.emulator.fleet import FleetWalk  # noqa: E402
from services.navigation.kernel_cache import warm_up  # noqa: E402
from services.navigation.service import filter_bank  # noqa: E402


def run_device(fleet: FleetWalk, device: int, lateness: int) -> dict[str, int]:
    """One walk of the fleet with its fields ``lateness`` samples late at most (seed: the
    device); the filter's counters."""
    data = fleet.data[device]
    bank = filter_bank(NavParams(mag=True), 1)
    slot = bank.take_slot()
    one = np.array([slot], dtype=np.int64)
    fields = np.arange(0, fleet.samples, fleet.mag_every)
    rng = np.random.default_rng(device)
    due = fields + rng.integers(0, lateness + 1, len(fields))
    order = fields[np.argsort(due, kind="stable")]
    due = np.sort(due, kind="stable")
    given = 0
    for k in range(fleet.samples):
        while given < len(order) and due[given] <= k:
            c = order[given]
            bank.add_fields(one, np.array([c], dtype=np.int64), data.mag[c : c + 1])
            given += 1
        rows = slice(k, k + 1)
        bank.step(one, data.t[rows], data.acc[rows], data.gyr[rows], np.array([k]))
    counters = bank.navigator(slot).counters()
    counters["paired"] = int(bank.XI[slot, SLOT_INT.paired])
    return counters


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--devices", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--lateness", default="0,8,30,80,160", help="L values, imu samples")
    args = parser.parse_args()
    warm_up()
    fleet = FleetWalk(args.devices, args.seconds, 400.0)
    values = [int(v) for v in args.lateness.split(",")]
    baseline = None
    for lateness in values:
        runs = [run_device(fleet, d, lateness) for d in range(args.devices)]
        total = {name: sum(r.get(name, 0) for r in runs) for name in runs[0]}
        baseline = baseline or max(total["mag_used"], 1)
        used, late = total["mag_used"], total.get("mag_late", 0)
        refused = ", ".join(
            f"{total[f'mag_rejected_{gate}']} {gate}"
            for gate in ("magnitude", "inclination", "heading")
        )
        print(
            f"lateness up to {lateness:>3} samples ({1e3 * lateness / fleet.rate_hz:5.1f} ms): "
            f"heading updates {used:>4} in {total['steps']} steps "
            f"({used / baseline:.2f} of L = {values[0]}); "
            f"fields used {total['paired']}, {late} after their sample; refused by the gates: "
            f"{refused}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
