"""End to end: emulated MTi → acquisition → calibration service, all separate processes.

A session collects the emulated tumbling motion, the fit is gated, stored and served, mag/corrected
carries its version; the calibration service is killed with SIGKILL and restarted and serves the
same fits.
"""

from __future__ import annotations

import json
import os
import signal
import threading

import numpy as np
import pytest
import zenoh
from conftest import (
    calibration_service_answers,
    free_port,
    run_calib,
    served_history,
    start_magstep,
    stop_process,
    wait_until,
)

from common import bus, keys, messages
from services.acquisition.emulator import MotionSettings, SimulatedMotion

pytestmark = pytest.mark.e2e

DEV = "emu"
FIELD_UT = 50.0


def test_emulated_mti_session_store_serve_and_sigkill(tmp_path, router_endpoint):
    truth = SimulatedMotion(MotionSettings(scenario="tumble"), 100)
    hard_iron_normalised = np.asarray(truth.hard_iron_ut) / truth.settings.field_ut
    store = tmp_path / "calibration.sqlite"
    acquire = start_magstep(
        "acquire", "--device", "emulate", "--scenario", "tumble", "--name", DEV,
        "--connect", router_endpoint, "--listen", f"tcp/127.0.0.1:{free_port()}",
        log_path=tmp_path / "acquire.log",
    )  # fmt: skip

    def serve():
        return start_magstep(
            "calib", "serve", "--store", str(store), "--connect", router_endpoint,
            "--listen", f"tcp/127.0.0.1:{free_port()}", log_path=tmp_path / "serve.log",
        )  # fmt: skip

    service = serve()
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[router_endpoint]))
    lock = threading.Lock()
    corrected: list[messages.MagBlock] = []

    def on_corrected(sample: zenoh.Sample) -> None:
        block = messages.decode(bus.sample_bytes(sample), "mag")
        with lock:
            corrected.append(block)

    session.declare_subscriber(keys.mag_corrected("magstep", DEV), on_corrected)
    try:
        assert calibration_service_answers(router_endpoint, DEV, 60), (
            tmp_path / "serve.log"
        ).read_text()
        started = run_calib(router_endpoint, "start", "--dev", DEV, "--field-ut", str(FIELD_UT))
        assert started.returncode == 0, started.stderr

        def enough():
            result = run_calib(router_endpoint, "status", "--dev", DEV, "--json")
            answer = json.loads(result.stdout) if result.returncode == 0 else {}
            return answer.get("samples", 0) >= 2500 and answer.get("coverage", 0) >= 0.6 and answer

        status = wait_until(enough, 120, 1.0)
        assert status, (tmp_path / "acquire.log").read_text()[-2000:]
        assert status["imu_samples"] >= 2500
        stopped = run_calib(router_endpoint, "stop", "--dev", DEV, "--json")
        assert stopped.returncode == 0, stopped.stderr
        result = json.loads(stopped.stdout)["result"]
        assert result["accepted"] and result["version"] == 1
        error_ut = FIELD_UT * np.linalg.norm(np.array(result["hard_iron"]) - hard_iron_normalised)
        print(
            f"emulated MTi: hard-iron error {error_ut:.3f} uT, method {result['method']}, "
            f"coverage {status['coverage']:.2f}"
        )
        assert error_ut < 0.5

        def corrected_version():
            with lock:
                return corrected[-1].calibration_version if corrected else None

        assert wait_until(lambda: corrected_version() == 1, 30)
        with lock:
            block = corrected[-1]
        assert block.unit == "uT"
        np.testing.assert_allclose(
            np.linalg.norm(block.magnetic_field, axis=1), FIELD_UT, rtol=0.03
        )
        served = run_calib(router_endpoint, "get", "--dev", DEV, "--history")
        assert served.returncode == 0, served.stderr
        history = json.loads(served.stdout)
        assert [h["version"] for h in history] == [1]

        os.killpg(service.pid, signal.SIGKILL)
        service.wait(timeout=10)
        service = serve()
        again = served_history(router_endpoint, DEV, 60)
        assert again == history
        with lock:
            count = len(corrected)
        assert wait_until(lambda: len(corrected) > count + 20, 30)
        assert corrected_version() == 1
    finally:
        stop_process(service)
        stop_process(acquire)
        session.close()
