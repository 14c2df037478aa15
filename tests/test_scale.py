"""`magstep up --devices N --navigators K --emulate-faults SPEC` as a process: N emulated MTis on
pseudo-terminals, each walking its own scenario, navigated by exactly one of K instances; the
fault injection reaches the emulators. And the flags refuse what they cannot use."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zenoh
from conftest import free_port, run_magstep, start_magstep, status_entries, stop_process, wait_until

from common import bus, messages

pytestmark = pytest.mark.e2e

DEVICES = 3
NAMES = {"077005A1", "077005A2", "077005A3"}


def test_up_runs_n_emulated_devices_shared_by_two_navigators_with_faults(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = start_magstep(
        "up", "--listen", endpoint, "--devices", str(DEVICES), "--navigators", "2",
        "--emulate-faults", "corrupt=0.01,seed=4", "--no-record",
        "--log-dir", str(tmp_path / "logs"), "--store", str(tmp_path / "c.sqlite"),
        log_path=tmp_path / "up.log",
    )  # fmt: skip
    poses: dict[str, list[messages.PoseBlock]] = {}
    lock = threading.Lock()

    def on_pose(sample: zenoh.Sample) -> None:
        pose = messages.decode(sample.payload.to_bytes(), "pose")
        with lock:
            poses.setdefault(pose.device, []).append(pose)

    try:
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            session.declare_subscriber("magstep/dev/*/pose", on_pose)

            def settled():
                entries = status_entries(endpoint)
                navs = [e for e in entries if e["service"] == "navigation"]
                owned = [set(e["details"].get("devices", {})) for e in navs]
                acquisition = [e for e in entries if e["service"] == "acquisition"]
                with lock:
                    flowing = set(poses) == NAMES and all(
                        len(p) > 50 and np.linalg.norm(p[-1].position[-1][:2]) > 0.3
                        for p in poses.values()
                    )
                if len(navs) == 2 and acquisition and flowing and set().union(*owned) == NAMES:
                    return navs, acquisition[0], owned
                return None

            found = wait_until(settled, 150, 1.0)
            assert found, (tmp_path / "logs" / "navigation-1.log").read_text()[-3000:]
            navs, acquisition, owned = found
    finally:
        stop_process(up, 20)
    assert not owned[0] & owned[1], owned
    assert all(len(nav["details"]["instances"]) == 2 for nav in navs)
    assert set(acquisition["details"]["devices"]) == NAMES
    assert acquisition["counters"].get("bad_frames", 0) > 0  # corrupt=0.01 reached the emulators
    ends = {name: blocks[-1].position[-1] for name, blocks in poses.items()}
    assert len({tuple(round(v, 3) for v in end) for end in ends.values()}) == DEVICES  # own walks


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--devices", "0"), "--devices must be 1 to"),
        (("--devices", "two"), "--devices must be a whole number"),
        (("--navigators", "0"), "--navigators must be 1 to"),
        (("--emulate-faults", "drop=2"), "a probability is at most 1"),
        (("--emulate-faults", "wobble=1"), "NAME one of drop, corrupt"),
        (("--emulate-faults", "pause_s=x"), "'x' is not a number"),
    ],
)
def test_up_refuses_bad_scale_flags_naming_why(args, message):
    result = run_magstep("up", *args, timeout_s=60)
    assert result.returncode == 2 and message in result.stderr, result.stderr


def test_acquire_refuses_many_devices_that_are_not_emulated():
    result = run_magstep("acquire", "--device", "serial:///dev/null", "--devices", "3")
    assert result.returncode == 2 and "needs --device emulate" in result.stderr, result.stderr


def test_the_fleet_puts_imu_in_blocks_as_acquisition_does_with_its_block_option():
    from services.acquisition.emulator.fleet import FleetWalk

    fleet = FleetWalk(1, 2.0, 400.0)
    block = messages.decode(fleet.imu_payload(0, 5, 1.7e9, samples=3), "imu")
    assert block.counter.tolist() == [3, 4, 5] and block.t_host.tolist() == [1.7e9] * 3
    assert block.t_device.tolist() == fleet.data[0].t[3:6].tolist()
    assert block.acc.tolist() == fleet.data[0].acc[3:6].tolist()
    one = messages.decode(fleet.imu_payload(0, 5, 1.7e9), "imu")
    assert one.counter.tolist() == [5]
