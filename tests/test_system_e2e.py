"""The whole chain as separate processes: emulated MTi → acquisition → calibration → navigation.

First a calibration session on the emulated MTi's tumbling motion stores and activates a fit; then
the same device walks the paper's 12 m straight line, and a subscriber's poses are compared with
the scenario's truth, sample by sample through the packet counter.
"""

from __future__ import annotations

import json
import math
import subprocess
import threading

import numpy as np
import pytest
import zenoh
from conftest import (
    free_port,
    run_magstep,
    services_up,
    start_magstep,
    stop_process,
    wait_until,
)

from common import bus, keys, messages
from common.sim import scenarios

pytestmark = pytest.mark.e2e

DEV = "walker"
RATE_HZ = 100


def calib(endpoint: str, *args: str) -> subprocess.CompletedProcess:
    return run_magstep("calib", *args, "--connect", endpoint)


def acquire(endpoint: str, scenario: str, log_path) -> subprocess.Popen:
    return start_magstep(
        "acquire", "--device", "emulate", "--scenario", scenario, "--name", DEV,
        "--rate", str(RATE_HZ), "--connect", endpoint,
        "--listen", f"tcp/127.0.0.1:{free_port()}", log_path=log_path,
    )  # fmt: skip


def test_emulated_walk_through_every_service_matches_the_truth(tmp_path, router_endpoint):
    ep = router_endpoint
    listen = ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    calibration = start_magstep(
        "calib", "serve", "--store", str(tmp_path / "cal.sqlite"), "--connect", ep, *listen,
        log_path=tmp_path / "calib.log",
    )  # fmt: skip
    navigation = start_magstep(
        "navigate", "serve", "--connect", ep, "--listen", f"tcp/127.0.0.1:{free_port()}",
        log_path=tmp_path / "nav.log",
    )  # fmt: skip
    device = acquire(ep, "tumble", tmp_path / "acquire-tumble.log")
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[ep]))
    lock = threading.Lock()
    poses: list[messages.PoseBlock] = []
    counters: dict[int, int] = {}

    def on_pose(sample: zenoh.Sample) -> None:
        with lock:
            poses.append(messages.decode(bus.sample_bytes(sample), "pose"))

    def on_imu(sample: zenoh.Sample) -> None:
        block = messages.decode(bus.sample_bytes(sample), "imu")
        with lock:
            for t, c in zip(block.t_device, block.counter, strict=True):
                counters[round(t * 1e4)] = int(c)

    try:
        up = wait_until(
            lambda: {"calibration", "navigation", "acquisition"} <= services_up(ep), 300
        )
        assert up, f"services did not come up: {services_up(ep)}"
        assert wait_until(lambda: calib(ep, "status", "--dev", DEV).returncode == 0, 60, 0.5)
        assert calib(ep, "start", "--dev", DEV, "--field-ut", "50").returncode == 0

        def enough():
            r = calib(ep, "status", "--dev", DEV, "--json")
            answer = json.loads(r.stdout) if r.returncode == 0 else {}
            return answer.get("samples", 0) >= 2000 and answer.get("coverage", 0) >= 0.6

        assert wait_until(enough, 120, 1.0), (tmp_path / "calib.log").read_text()[-2000:]
        stopped = calib(ep, "stop", "--dev", DEV, "--json")
        assert stopped.returncode == 0, stopped.stderr
        assert json.loads(stopped.stdout)["result"]["accepted"]
        stop_process(device)

        session.declare_subscriber(keys.pose("magstep", DEV), on_pose)
        session.declare_subscriber(keys.imu("magstep", DEV), on_imu)
        truth = scenarios.walk_straight(rate_hz=RATE_HZ)
        n = len(truth.t)
        device = acquire(ep, "walk_straight", tmp_path / "acquire-walk.log")

        def pose_counters():
            with lock:
                return [
                    counters[round(t * 1e4)]
                    for p in poses
                    for t in p.t_device
                    if round(t * 1e4) in counters
                ]

        def walked():
            return max(pose_counters(), default=-1) >= n + RATE_HZ

        assert wait_until(walked, 120, 0.5), (tmp_path / "acquire-walk.log").read_text()[-2000:]
        stop_process(device)
        with lock:
            rows = [
                (counters[round(t * 1e4)], p, i)
                for p in poses
                for i, t in enumerate(p.t_device)
                if round(t * 1e4) in counters
            ]
        first = min(c for c, _, _ in rows)
        walk = sorted((c, p, i) for c, p, i in rows if c < n)
        assert first < RATE_HZ, "the filter did not start in the first second of standing still"
        assert walk[-1][0] >= n - 2 * RATE_HZ, f"no pose from the end of the walk: {walk[-1][0]}"
        errors = []
        for c, p, i in walk:
            true_offset = truth.position[c] - truth.position[first]
            errors.append(np.linalg.norm(p.position[i][:2] - true_offset[:2]))
        c, p, i = walk[-1]
        end_error = errors[-1]
        true_end = truth.position[c] - truth.position[first]
        heading_error = math.degrees(
            math.remainder(p.heading[i] - truth.heading_rad[c], 2 * math.pi)
        )
        aided = [q.mag_aided for c, q, _ in walk if c >= first + RATE_HZ]
        updates = sum(int(q.heading_update[j]) for _, q, j in walk)
        print(
            f"12 m walk through the services: end {p.position[i][:2].round(3)} m, truth "
            f"{true_end[:2].round(3)} m, end error {end_error:.3f} m, max error "
            f"{max(errors):.3f} m, heading error {heading_error:.2f} deg, "
            f"{len(walk)} poses, {updates} with a heading update"
        )
        assert np.linalg.norm(true_end[:2]) > 11.0
        assert end_error < 0.25
        assert max(errors) < 0.5
        assert abs(heading_error) < 3.0
        assert aided and all(aided), "poses after the first second did not use the magnetometer"
        assert updates > 0
    finally:
        for process in (device, navigation, calibration):
            stop_process(process)
        session.close()
