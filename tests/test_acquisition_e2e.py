"""End to end: `magstep emulate` and `magstep acquire` as processes, a zenoh subscriber on loopback.

The service configures the emulated MTi through pyserial on the pty; the subscriber receives the
emulator's samples exactly (float32 values of the simulated motion at each packet counter); after
an unplug the service reconnects by itself, the stream goes on, and the gap is counted.
"""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest
import zenoh
from conftest import free_port, start_magstep, status_answer, stop_process, wait_until

from common import bus, keys, messages
from common.limits import CATCH_UP_S
from services.acquisition.emulator import MotionSettings, SimulatedMotion

pytestmark = pytest.mark.e2e

DEVICE = "077005A1"


class Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.imu: list[messages.ImuBlock] = []
        self.mag: list[messages.MagBlock] = []
        self.imu_payloads: list[bytes] = []

    def on_imu(self, sample: zenoh.Sample) -> None:
        payload = bus.sample_bytes(sample)
        block = messages.decode(payload, "imu")
        with self.lock:
            self.imu.append(block)
            self.imu_payloads.append(payload)

    def on_mag(self, sample: zenoh.Sample) -> None:
        block = messages.decode(bus.sample_bytes(sample), "mag")
        with self.lock:
            self.mag.append(block)

    def counters(self, kind: str = "imu") -> np.ndarray:
        with self.lock:
            blocks = list(self.imu if kind == "imu" else self.mag)
        if not blocks:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate([b.counter for b in blocks])


def query_status(session: zenoh.Session, instance: str) -> messages.Status | None:
    return status_answer(session, keys.status("magstep", "acquisition", instance), 5.0)


def test_emulated_device_to_subscriber_with_unplug(tmp_path, router_endpoint):
    link = tmp_path / "mti"
    path_file = tmp_path / "emulator.path"
    emulate = start_magstep(
        "emulate", "--link", str(link), "--path-file", str(path_file), "--scenario", "tumble",
        "--seed", "3", "--unplug-s", "1.5", log_path=tmp_path / "emulate.log",
    )  # fmt: skip
    acquire = None
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[router_endpoint]))
    try:
        assert wait_until(path_file.exists, 20), (tmp_path / "emulate.log").read_text()
        assert path_file.read_text().strip() == str(link)
        collector = Collector()
        session.declare_subscriber(keys.imu("magstep", DEVICE), collector.on_imu)
        session.declare_subscriber(keys.mag_raw("magstep", DEVICE), collector.on_mag)
        acquire = start_magstep(
            "acquire", "--device", f"serial://{link}", "--connect", router_endpoint,
            "--listen", f"tcp/127.0.0.1:{free_port()}", "--instance", "e2e",
            log_path=tmp_path / "acquire.log",
        )  # fmt: skip
        got = wait_until(lambda: len(collector.counters()) >= 200, 60)
        assert got, (tmp_path / "acquire.log").read_text()

        motion = SimulatedMotion(MotionSettings(scenario="tumble", seed=3), 100)
        with collector.lock:
            imu_blocks = list(collector.imu)
            mag_blocks = list(collector.mag)
        checked = 0
        for block in imu_blocks:
            assert block.device == DEVICE
            for k, counter in enumerate(block.counter):
                expected_acc = np.float32(motion.value("Acceleration", int(counter)))
                expected_gyr = np.float32(motion.value("RateOfTurn", int(counter)))
                assert np.array_equal(block.acc[k], expected_acc.astype(np.float64))
                assert np.array_equal(block.gyr[k], expected_gyr.astype(np.float64))
                checked += 1
        for block in mag_blocks:
            assert block.unit == "normalised"
            for k, counter in enumerate(block.counter):
                expected = np.float32(motion.value("MagneticField", int(counter)))
                assert np.array_equal(block.magnetic_field[k], expected.astype(np.float64))
        assert checked >= 200
        # a lone sample's payload is packed directly: the bytes encode gives for its block
        with collector.lock:
            payloads = list(zip(collector.imu, collector.imu_payloads, strict=True))
        lone = [(block, payload) for block, payload in payloads if len(block) == 1]
        assert len(lone) >= 100
        assert all(messages.encode(block) == payload for block, payload in lone)
        assert all(block.status is not None for block, _ in lone), "StatusWord is in the defaults"
        counters = collector.counters()
        assert np.all(np.diff(counters) >= 1)
        t_device = np.concatenate([b.t_device for b in imu_blocks])
        assert np.all(np.diff(t_device) > 0)

        before = wait_until(lambda: query_status(session, "e2e"), 20)
        assert before is not None and before.details["device_id"] == DEVICE
        lost_before = before.counters.get("lost_samples", 0)
        last_before = int(collector.counters()[-1])
        os.kill(emulate.pid, signal.SIGUSR1)
        resumed = wait_until(lambda: collector.counters()[-1] > last_before + 300, 60)
        assert resumed, (tmp_path / "acquire.log").read_text()
        status = wait_until(lambda: query_status(session, "e2e"), 20)
        assert status is not None
        counters = collector.counters()
        steps = np.diff(counters[counters >= last_before])
        assert np.all(steps >= 1)
        gap = int(np.sum(steps - 1))
        assert gap >= 100
        assert status.counters.get("reconnects", 0) >= 1
        assert status.counters.get("disconnects", 0) == 1, status.counters
        assert status.counters.get("lost_samples", 0) - lost_before == gap
    finally:
        session.close()
        if acquire is not None:
            stop_process(acquire)
        stop_process(emulate)


def test_embedded_emulator_device(tmp_path, router_endpoint):
    """`--device emulate`: the service runs its own emulated MTi on a pty and configures it."""
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[router_endpoint]))
    collector = Collector()
    session.declare_subscriber(keys.imu("magstep", "foot"), collector.on_imu)
    session.declare_subscriber(keys.mag_raw("magstep", "foot"), collector.on_mag)
    acquire = start_magstep(
        "acquire", "--device", "emulate", "--name", "foot", "--inertial-rate", "200", "--deltas",
        "--scenario", "walk_straight", "--connect", router_endpoint,
        "--listen", f"tcp/127.0.0.1:{free_port()}", "--instance", "embedded",
        log_path=tmp_path / "acquire.log",
    )  # fmt: skip
    try:
        assert wait_until(lambda: len(collector.counters()) >= 100, 60), (
            tmp_path / "acquire.log"
        ).read_text()
        assert wait_until(lambda: len(collector.counters("mag")) >= 20, 30)
        imu_counters = collector.counters()
        mag_counters = collector.counters("mag")
        assert np.all(np.diff(imu_counters) == 1)
        assert np.all(np.diff(mag_counters) == 2)
        with collector.lock:
            acc = np.concatenate([b.acc for b in collector.imu])
            delta_q = np.concatenate([b.delta_q for b in collector.imu])
            counters = np.concatenate([b.counter for b in collector.imu])
        motion = SimulatedMotion(MotionSettings(scenario="walk_straight"), 200)
        expected = np.array([np.float32(motion.value("Acceleration", int(c))) for c in counters])
        assert np.array_equal(acc, expected.astype(np.float64))
        expected = np.array([np.float32(motion.value("DeltaQ", int(c))) for c in counters])
        assert np.array_equal(delta_q, expected.astype(np.float64))
        status = wait_until(lambda: query_status(session, "embedded"), 20)
        assert status.details["output"][2].startswith("Acceleration|Float32|ENU@200")
        assert status.details["output"][4].startswith("DeltaV|Float32|ENU@200")
    finally:
        session.close()
        stop_process(acquire)


def test_damaged_line_costs_only_damaged_samples(tmp_path, router_endpoint):
    """`magstep emulate --corrupt --drop-bytes`: the service drops the damaged frames, counts
    them, and every sample it publishes is exact; the gaps are the lost samples in status."""
    link = tmp_path / "mti"
    emulate = start_magstep(
        "emulate", "--link", str(link), "--path-file", str(tmp_path / "path"), "--scenario",
        "calibration", "--corrupt", "0.05", "--drop-bytes", "0.05", "--seed", "9",
        log_path=tmp_path / "emulate.log",
    )  # fmt: skip
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[router_endpoint]))
    collector = Collector()
    session.declare_subscriber(keys.imu("magstep", "noisy"), collector.on_imu)
    acquire = None
    try:
        assert wait_until((tmp_path / "path").exists, 20)
        acquire = start_magstep(
            "acquire", "--device", str(link), "--name", "noisy", "--connect", router_endpoint,
            "--listen", f"tcp/127.0.0.1:{free_port()}", "--instance", "noisy",
            log_path=tmp_path / "acquire.log",
        )  # fmt: skip
        assert wait_until(lambda: len(collector.counters()) >= 300, 60), (
            tmp_path / "acquire.log"
        ).read_text()
        with collector.lock:
            blocks = list(collector.imu)
        counters = np.concatenate([b.counter for b in blocks])
        gyr = np.concatenate([b.gyr for b in blocks])
        motion = SimulatedMotion(MotionSettings(scenario="calibration", seed=9), 100)
        expected = np.array([np.float32(motion.value("RateOfTurn", int(c))) for c in counters])
        assert np.array_equal(gyr, expected.astype(np.float64))
        gap = int(np.sum(np.diff(counters) - 1))
        assert gap > 0
        status = wait_until(lambda: query_status(session, "noisy"), 20)
        assert status.counters["bad_frames"] > 0
        assert status.counters["lost_samples"] >= gap
    finally:
        session.close()
        if acquire is not None:
            stop_process(acquire)
        stop_process(emulate)


def test_backlog_after_a_stall_goes_in_short_blocks(tmp_path, router_endpoint):
    """A service held still (SIGSTOP) finds the stall's backlog in one serial read; it publishes
    it as blocks of at most CATCH_UP_S of device time (4 samples at 400 Hz), every sample once
    and in order, and not as one block with one pose for the whole stall."""
    link = tmp_path / "mti"
    path_file = tmp_path / "emulator.path"
    emulate = start_magstep(
        "emulate", "--link", str(link), "--path-file", str(path_file),
        "--scenario", "walk_straight", log_path=tmp_path / "emulate.log",
    )  # fmt: skip
    acquire = None
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[router_endpoint]))
    try:
        assert wait_until(path_file.exists, 20), (tmp_path / "emulate.log").read_text()
        collector = Collector()
        session.declare_subscriber(keys.imu("magstep", DEVICE), collector.on_imu)
        acquire = start_magstep(
            "acquire", "--device", f"serial://{link}", "--inertial-rate", "400",
            "--connect", router_endpoint, "--listen", f"tcp/127.0.0.1:{free_port()}",
            "--instance", "stall", log_path=tmp_path / "acquire.log",
        )  # fmt: skip
        assert wait_until(lambda: len(collector.counters()) >= 400, 60), (
            tmp_path / "acquire.log"
        ).read_text()
        last_before = int(collector.counters()[-1])
        os.kill(acquire.pid, signal.SIGSTOP)
        try:
            threading.Event().wait(0.5)
        finally:
            os.kill(acquire.pid, signal.SIGCONT)
        assert wait_until(lambda: collector.counters()[-1] > last_before + 800, 30)
        with collector.lock:
            imu_blocks = list(collector.imu)
        counters = np.concatenate([b.counter for b in imu_blocks])
        assert np.all(np.diff(counters) == 1), "a sample lost or repeated across the stall"
        most = int(400 * CATCH_UP_S)
        assert max(len(b.counter) for b in imu_blocks) <= most
        after = [b for b in imu_blocks if b.counter[-1] > last_before]
        t_host = np.concatenate([b.t_host for b in after])
        _, per_read = np.unique(t_host, return_counts=True)
        assert per_read.max() > 10 * most, "the stall left no backlog to split"
    finally:
        session.close()
        if acquire is not None:
            stop_process(acquire)
        stop_process(emulate)
