"""The calibration service end to end over real zenoh on loopback, with a real SQLite store.

The test process publishes simulated `mag/raw` and `imu` blocks; sessions are driven with the
`magstep calib` commands as separate processes; the service is killed with SIGKILL and restarted.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import (
    calibration_service_answers,
    free_port,
    run_calib,
    served_history,
    start_magstep,
    status_answer,
    stop_process,
    wait_until,
)

from common import bulk_decode, bus, keys, messages
from common.calibration import synthetic as syn
from services.calibration.client import QueryFailed, session_query
from services.status import collect_status

pytestmark = pytest.mark.e2e

DEV = "simdev"
BLOCK = 50
HANDOVER_LIMIT_S = 2.0


class Feeder:
    """Publishes one of several sample sets, in blocks, until stopped; switchable."""

    def __init__(
        self, session: zenoh.Session, sets: dict[str, syn.SyntheticSet], device: str = DEV
    ) -> None:
        self.device = device
        self.mag_pub = bus.declare_publisher(session, keys.mag_raw("magstep", device))
        self.imu_pub = bus.declare_publisher(session, keys.imu("magstep", device))
        self.sets = sets
        self.current = next(iter(sets))
        self.counter = 0
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        index = 0
        while not self.stopped.is_set():
            data = self.sets[self.current]
            rows = np.arange(index, index + BLOCK) % len(data.mag)
            counters = np.arange(self.counter, self.counter + BLOCK, dtype=np.int64)
            t = counters * 0.01
            now = np.full(BLOCK, time.time())
            self.imu_pub.put(
                messages.encode(
                    messages.ImuBlock(
                        self.device, t, counters, now, data.acc[rows], np.zeros((BLOCK, 3))
                    )
                )
            )
            self.mag_pub.put(
                messages.encode(
                    messages.MagBlock(self.device, t, counters, now, data.mag[rows], "uT")
                )
            )
            self.counter += BLOCK
            index += BLOCK
            time.sleep(0.01)


class Corrected:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.blocks: list[messages.MagBlock] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        block = messages.decode(bus.sample_bytes(sample), "mag")
        with self.lock:
            self.blocks.append(block)

    def latest_version(self):
        with self.lock:
            return self.blocks[-1].calibration_version if self.blocks else None

    def last(self) -> messages.MagBlock:
        with self.lock:
            return self.blocks[-1]


def status(endpoint: str, device: str = DEV) -> dict:
    result = run_calib(endpoint, "status", "--dev", device, "--json")
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def collect(endpoint: str, samples: int, device: str = DEV) -> dict:
    def collecting() -> dict | bool:
        answer = status(endpoint, device)
        return answer["state"] == "collecting" and answer["samples"] >= samples and answer

    answer = wait_until(collecting, 60, 0.5)
    assert answer, status(endpoint, device)
    return answer


def test_sessions_store_serve_apply_and_survive_sigkill(tmp_path, router_endpoint):
    rng = np.random.default_rng(31)
    b, f = syn.random_distortion(rng)
    sets = {
        "full": syn.synthetic_set(syn.full_rotations(rng, 3000), rng, b, f),
        "planar": syn.synthetic_set(syn.planar_rotations(rng, 3000), rng, b, f),
    }
    store = tmp_path / "calibration.sqlite"

    def serve():
        return start_magstep(
            "calib", "serve", "--store", str(store), "--connect", router_endpoint,
            "--listen", f"tcp/127.0.0.1:{free_port()}", "--instance", "e2e",
            log_path=tmp_path / "serve.log",
        )  # fmt: skip

    service = serve()
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[router_endpoint]))
    feeder = Feeder(session, sets)
    corrected = Corrected()
    session.declare_subscriber(keys.mag_corrected("magstep", DEV), corrected)
    try:
        # the service answers, with no fit yet
        assert calibration_service_answers(router_endpoint, DEV, 30), (
            tmp_path / "serve.log"
        ).read_text()
        none = run_calib(router_endpoint, "get", "--dev", DEV)
        assert none.returncode != 0 and "no active calibration" in none.stderr
        feeder.thread.start()
        assert status(router_endpoint)["imu_followed"] is False

        # session 1: full rotation, accepted
        started = run_calib(router_endpoint, "start", "--dev", DEV, "--field-ut", "50")
        assert started.returncode == 0, started.stderr
        assert "collecting" in started.stdout
        first = collect(router_endpoint, 3000)
        bar = run_calib(router_endpoint, "status", "--dev", DEV)
        assert "towards a fit [" in bar.stdout and "█" in bar.stdout
        assert "the gate needs 10 %" in bar.stdout and "enough:" in bar.stdout
        assert first["coverage"] > 0.9 and first["imu_samples"] >= 3000
        assert first["imu_followed"] is True
        stopped = run_calib(router_endpoint, "stop", "--dev", DEV)
        assert stopped.returncode == 0, stopped.stderr
        assert status(router_endpoint)["imu_followed"] is False
        assert "version 1" in stopped.stdout
        assert wait_until(lambda: corrected.latest_version() == 1, 30)
        block = corrected.last()
        assert block.unit == "uT"
        np.testing.assert_allclose(np.linalg.norm(block.magnetic_field, axis=1), 50.0, atol=1.5)
        active = json.loads(run_calib(router_endpoint, "get", "--dev", DEV, "--json").stdout)
        assert active["version"] == 1 and active["active"]
        assert np.linalg.norm(np.array(active["hard_iron"]) - b) < 0.1

        # session 2: rotation about one axis only, refused; version 1 stays active
        feeder.current = "planar"
        time.sleep(0.5)
        run_calib(router_endpoint, "start", "--dev", DEV, "--field-ut", "50")
        collect(router_endpoint, 1000)
        refused = run_calib(router_endpoint, "stop", "--dev", DEV)
        assert refused.returncode == 12
        assert "one axis" in refused.stderr and "unchanged" in refused.stderr
        assert (
            json.loads(run_calib(router_endpoint, "get", "--dev", DEV, "--json").stdout)["version"]
            == 1
        )

        # session 3: accepted again; mag/corrected switches to version 2 without a restart
        feeder.current = "full"
        time.sleep(0.5)
        run_calib(router_endpoint, "start", "--dev", DEV, "--field-ut", "50", "--method", "ml")
        collect(router_endpoint, 3000)
        assert run_calib(router_endpoint, "stop", "--dev", DEV).returncode == 0
        assert wait_until(lambda: corrected.latest_version() == 2, 30)
        history = json.loads(run_calib(router_endpoint, "get", "--dev", DEV, "--history").stdout)
        assert [h["version"] for h in history] == [2, 1]
        assert [h["active"] for h in history] == [True, False]
        one = json.loads(run_calib(router_endpoint, "get", "--dev", DEV, "--version", "1").stdout)
        assert one["version"] == 1 and not one["active"]
        missing = run_calib(router_endpoint, "get", "--dev", DEV, "--version", "9")
        assert missing.returncode != 0 and "no calibration version 9" in missing.stderr

        # SIGKILL and restart: the same fits are served, corrected output resumes with version 2
        os.killpg(service.pid, signal.SIGKILL)
        service.wait(timeout=10)
        service = serve()
        again = served_history(router_endpoint, DEV, 30)
        assert again == history
        count = len(corrected.blocks)
        assert wait_until(lambda: len(corrected.blocks) > count + 5, 30)
        assert corrected.latest_version() == 2

        # export over the bus, import into another device with activation
        out = tmp_path / "fits.json"
        exported = run_calib(router_endpoint, "export", "--dev", DEV, "--out", str(out))
        assert exported.returncode == 0, exported.stderr
        assert [e["version"] for e in json.loads(out.read_text())] == [1, 2]
        imported = run_calib(router_endpoint, "import", str(out), "--dev", "other", "--activate")
        assert imported.returncode == 0, imported.stderr
        assert "[1, 2]" in imported.stdout
        other = json.loads(run_calib(router_endpoint, "get", "--dev", "other", "--json").stdout)
        assert other["version"] == 2 and other["hard_iron"] == history[0]["hard_iron"]
    finally:
        feeder.stopped.set()
        stop_process(service)
        session.close()


def test_bad_session_requests(tmp_path, router_endpoint):
    service = start_magstep(
        "calib", "serve", "--store", str(tmp_path / "c.sqlite"), "--connect", router_endpoint,
        "--listen", f"tcp/127.0.0.1:{free_port()}", "--instance", "bad",
        log_path=tmp_path / "serve.log",
    )  # fmt: skip
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[router_endpoint]))
    try:
        assert calibration_service_answers(router_endpoint, DEV, 30), (
            tmp_path / "serve.log"
        ).read_text()
        no_session = run_calib(router_endpoint, "stop", "--dev", DEV)
        assert no_session.returncode != 0 and "start one first" in no_session.stderr
        bad_name = run_calib(router_endpoint, "get", "--dev", "a*b")
        assert bad_name.returncode != 0 and "wildcard" in bad_name.stderr
        session_key = keys.calibration_session("magstep", DEV)
        for params, message in [
            ("action=start;lat=10", "lat and lon go together"),
            ("action=start;field_ut=abc", "field_ut must be a number, got 'abc'"),
            ("action=start;lat=1;lon=2;date=May", "date must be YYYY-MM-DD, got 'May'"),
            ("action=fly", "unknown action 'fly'"),
        ]:
            replies = list(session.get(f"{session_key}?{params}", timeout=10.0))
            errors = [r.err.payload.to_bytes().decode() for r in replies if r.err is not None]
            assert errors and message in errors[0], (params, errors)
        assert (
            json.loads(run_calib(router_endpoint, "status", "--dev", DEV, "--json").stdout)["state"]
            == "idle"
        )
        bad_file = tmp_path / "bad.json"
        bad_file.write_text('[{"hard_iron": [1]}]')
        refused = run_calib(router_endpoint, "import", str(bad_file), "--dev", DEV)
        assert refused.returncode != 0 and "entry 0" in refused.stderr
        # malformed payloads on the data keys are counted and skipped; imu payloads are only
        # read while a session collects, so the one sent here (idle) is not even decoded
        raw = bus.declare_publisher(session, keys.mag_raw("magstep", DEV))
        raw.put(b"\x00not msgpack")
        raw.put(messages.encode(messages.Status("x", "y", "h", 1, 0.0, 0.0, {})))
        bus.declare_publisher(session, keys.imu("magstep", DEV)).put(b"\xc1")
        raw.put(b"\xc1")

        def rejected():
            status = status_answer(session, keys.status("magstep", "calibration", "bad"), 5.0)
            return status is not None and status.counters.get("rejected", 0) >= 3

        assert wait_until(rejected, 30, 0.5)
        assert run_calib(router_endpoint, "status", "--dev", DEV).returncode == 0  # still serving
    finally:
        stop_process(service)
        session.close()


def test_the_fits_in_force_are_put_on_the_bus_and_recorded(tmp_path, router_endpoint):
    """A fit that becomes active is put on {ns}/dev/{dev}/calibration; a recorder started after
    that asks for the version mag/corrected names; both end as Foxglove JSON in the recording."""
    from mcap.reader import make_reader

    from common.calibration import calibrate, given_field
    from services.calibration.store import CalibrationStore

    rng = np.random.default_rng(7)
    b, f = syn.random_distortion(rng)
    data = syn.synthetic_set(syn.full_rotations(rng, 2000), rng, b, f)
    store = tmp_path / "calibration.sqlite"
    with CalibrationStore(store) as fits:
        fits.add(DEV, calibrate(data.mag, field=given_field(50.0)), "test")
        fits.add(DEV, calibrate(data.mag[::2], field=given_field(50.0)), "test", activate=False)
        fits.activate(DEV, 1)
    service = start_magstep(
        "calib", "serve", "--store", str(store), "--connect", router_endpoint,
        "--listen", f"tcp/127.0.0.1:{free_port()}", "--instance", "announce",
        log_path=tmp_path / "serve.log",
    )  # fmt: skip
    recorder = None
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[router_endpoint]))
    put: list[messages.CalibrationRecord] = []
    session.declare_subscriber(
        keys.calibration("magstep", DEV),
        lambda s: put.append(messages.decode(bus.sample_bytes(s), "calibration")),
    )
    corrected = Corrected()
    session.declare_subscriber(keys.mag_corrected("magstep", DEV), corrected)
    feeder = Feeder(session, {"full": data})
    try:
        assert calibration_service_answers(router_endpoint, DEV, 30), (
            tmp_path / "serve.log"
        ).read_text()
        feeder.thread.start()
        assert wait_until(lambda: corrected.latest_version() == 1, 30)
        assert wait_until(lambda: [r.version for r in put] == [1], 10), put
        assert put[0].active and put[0].device == DEV

        recorder = start_magstep(
            "record", "--out", str(tmp_path / "rec"), "--connect", router_endpoint,
            "--instance", "announce", log_path=tmp_path / "rec.log",
        )  # fmt: skip
        log = tmp_path / "rec.log"
        assert wait_until(lambda: "calibration_recorded" in log.read_text(), 60), log.read_text()

        with CalibrationStore(store) as fits:
            fits.activate(DEV, 2)
        assert wait_until(lambda: corrected.latest_version() == 2, 30)
        assert wait_until(lambda: [r.version for r in put] == [1, 2], 10), put
        time.sleep(1.0)
        assert [r.version for r in put] == [1, 2], "each version is put once"
    finally:
        feeder.stopped.set()
        if recorder is not None:
            stop_process(recorder)
        stop_process(service)
        session.close()
    (path,) = (tmp_path / "rec").glob("*.mcap")
    recorded, shown = [], []
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic == keys.calibration("magstep", DEV):
                recorded.append(messages.decode(message.data, "calibration").version)
            elif channel.topic == keys.calibration("magstep", DEV) + "/foxglove":
                shown.append(json.loads(message.data))
    assert recorded == [1, 2]
    assert [s["version"] for s in shown] == [1, 2]
    assert all(s["device"] == DEV for s in shown)


def test_two_instances_share_the_devices_and_a_session_survives_its_instance(
    tmp_path, router_endpoint
):
    """Two calibration instances over one store: each device is corrected by one of them (no
    counter corrected twice); a session goes on in the other instance when its own is killed."""
    from common import placement
    from common.calibration import calibrate, given_field
    from services.calibration.store import CalibrationStore

    names = ("cal-a", "cal-b")
    devices = [f"shared{i}" for i in range(12)]
    owners = placement.assignment(devices, names)
    mine = {name: [d for d in devices if owners[d] == name][:2] for name in names}
    assert all(len(v) == 2 for v in mine.values()), owners
    chosen = mine["cal-a"] + mine["cal-b"]
    rng = np.random.default_rng(5)
    b, f = syn.random_distortion(rng)
    data = syn.synthetic_set(syn.full_rotations(rng, 3000), rng, b, f)
    store = tmp_path / "shared.sqlite"
    with CalibrationStore(store) as fits:
        for device in chosen:
            fits.add(device, calibrate(data.mag, field=given_field(50.0)), "test")

    def serve(name: str):
        return start_magstep(
            "calib", "serve", "--store", str(store), "--connect", router_endpoint,
            "--listen", f"tcp/127.0.0.1:{free_port()}", "--instance", name,
            log_path=tmp_path / f"{name}.log",
        )  # fmt: skip

    services = {name: serve(name) for name in names}
    session = zenoh.open(bus.make_config(mode="peer", listen=[], connect=[router_endpoint]))
    corrected: dict[str, list[np.ndarray]] = {d: [] for d in chosen}
    arrived: dict[str, list[float]] = {d: [] for d in chosen}
    lock = threading.Lock()

    def on_corrected(sample: zenoh.Sample) -> None:
        block = messages.decode(bus.sample_bytes(sample), "mag")
        with lock:
            corrected[block.device].append(np.asarray(block.counter))
            arrived[block.device].append(time.monotonic())

    session.declare_subscriber("magstep/dev/*/mag/corrected", on_corrected)
    feeders = [Feeder(session, {"full": data}, device) for device in chosen]

    def counters(device: str) -> np.ndarray:
        with lock:
            blocks = list(corrected[device])
        return np.concatenate(blocks) if blocks else np.zeros(0, dtype=np.int64)

    def both_live() -> bool:
        """Both instances answer status, and each lists both as live."""
        answered = {
            entry["instance"]
            for entry in collect_status(session, "magstep", timeout_s=2.0)
            if entry["service"] == "calibration"
            and entry["details"].get("instances") == sorted(names)
        }
        return answered == set(names)

    try:
        assert wait_until(both_live, 60, 0.5), [
            (tmp_path / f"{n}.log").read_text()[-2000:] for n in names
        ]
        for feeder in feeders:
            feeder.thread.start()
        assert wait_until(lambda: all(len(counters(d)) > 500 for d in chosen), 30)
        for device in chosen:
            seen = counters(device)
            assert len(np.unique(seen)) == len(seen), f"{device}: counters corrected twice"

        target = mine["cal-a"][0]
        assert (
            run_calib(router_endpoint, "start", "--dev", target, "--field-ut", "50").returncode == 0
        )
        before = collect(router_endpoint, 1500, target)["samples"]

        def saved(reader: CalibrationStore) -> bool:
            """Whether cal-a wrote some of the session's samples to the store (about once a
            second): what a SIGKILL leaves to resume from."""
            stored = reader.session(target)
            return stored is not None and any(kind == "mag" for kind, *_ in stored.blocks)

        with CalibrationStore(store) as reader:
            assert wait_until(lambda: saved(reader), 10, 0.05)
        os.killpg(services["cal-a"].pid, signal.SIGKILL)
        killed = time.monotonic()
        services["cal-a"].wait(timeout=10)
        killed_at = len(counters(mine["cal-a"][1]))
        session_back_s = session_taken_up_s(session, target, killed)
        corrected_gap_s = longest_corrected_gap_s(arrived, lock, mine["cal-a"][1], killed)
        print(f"\ncalibration hand-over after SIGKILL: the session collecting again in the "
              f"survivor after {session_back_s:.2f} s; the killed instance's other device's "
              f"longest gap between corrected blocks {corrected_gap_s:.2f} s")  # fmt: skip
        assert session_back_s <= HANDOVER_LIMIT_S and corrected_gap_s <= HANDOVER_LIMIT_S

        # cal-b takes the session up from the store and goes on collecting it
        after = collect(router_endpoint, before + 500, target)
        assert after["samples"] >= before
        log_b = (tmp_path / "cal-b.log").read_text()
        assert f"session_resumed device={target}" in log_b, log_b[-3000:]
        stopped = run_calib(router_endpoint, "stop", "--dev", target)
        assert stopped.returncode == 0, stopped.stderr
        assert "version 2" in stopped.stdout
        # and corrects the killed instance's other device from now on, each counter once
        assert wait_until(lambda: len(counters(mine["cal-a"][1])) > killed_at + 200, 30)
        for device in chosen:
            seen = counters(device)
            assert len(np.unique(seen)) == len(seen), f"{device}: counters corrected twice"
    finally:
        for feeder in feeders:
            feeder.stopped.set()
        for process in services.values():
            stop_process(process)
        session.close()


def session_taken_up_s(session: zenoh.Session, device: str, since: float) -> float:
    """Seconds from ``since`` until a calibration instance answers that it collects the
    device's session resumed from the store (asked every 20 ms, for at most 30 s)."""
    deadline = since + 30.0
    while time.monotonic() < deadline:
        try:
            answer = session_query(bus.BusSettings(), device, "status", session=session)
        except QueryFailed:
            answer = {}
        if answer.get("state") == "collecting" and answer.get("resumed_samples"):
            return time.monotonic() - since
        time.sleep(0.02)
    raise AssertionError(f"{device}: no instance took the session up within 30 s")


def longest_corrected_gap_s(arrived, lock, device: str, event: float) -> float:
    """The longest time between consecutive corrected blocks of ``device`` from 1 s before
    ``event`` to 1 s after the first that came after it (waiting at most 30 s for that)."""

    def times() -> np.ndarray:
        with lock:
            return np.array(arrived[device])

    assert wait_until(lambda: np.any(times() > event), 30, 0.02), f"{device}: not corrected again"
    first_after = times()[times() > event][0]
    time.sleep(max(0.0, first_after + 1.0 - time.monotonic()))
    around = times()
    around = around[(around > event - 1.0) & (around < first_after + 1.0)]
    return float(np.max(np.diff(around)))


def test_the_recent_raw_readings_are_the_newest_in_order():
    from services.calibration.service import RECENT_RAW, DeviceState

    state = DeviceState()
    assert state.recent_raw.shape == (0, 3)
    readings = np.arange(3 * (RECENT_RAW + 100), dtype=float).reshape(-1, 3)
    state.keep_raw(readings[:3])
    np.testing.assert_array_equal(state.recent_raw, readings[:3])
    for i, row in enumerate(readings[3:]):
        if i % 2:
            state.keep_raw(row[None, :])
        else:
            state.keep_one(row.tolist())
    np.testing.assert_array_equal(state.recent_raw, readings[-RECENT_RAW:])
    state.keep_raw(readings)
    np.testing.assert_array_equal(state.recent_raw, readings[-RECENT_RAW:])


def test_one_reading_corrected_in_floats_is_the_fit_applied():
    """The per-sample path (Calibration.apply_one, floats) gives what ``apply`` gives on
    arrays, to rounding, for a fit with hard iron, scale and cross terms."""
    from common.calibration import Calibration
    from common.calibration.field import given_field

    rng = np.random.default_rng(3)
    soft = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    cal = Calibration(np.array([0.3, -0.2, 0.05]), soft, given_field(50.0), "test")
    readings = rng.uniform(-2.0, 2.0, (200, 3))
    want = cal.apply(readings)
    got = np.array([cal.apply_one(*row) for row in readings.tolist()])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert all(type(v) is float for v in cal.apply_one(1.0, 2.0, 3.0))


def test_one_sample_corrected_payloads_are_the_fit_applied_and_backfilled(
    tmp_path, router_endpoint
):
    """Raw samples that come one per message and one per batch are corrected and packed one by
    one (the packed path), the last ten of one batch as one block; each corrected sample is the
    active fit applied to its raw field, and the stream's backfill queryable answers with the
    same payloads."""
    from common.calibration import Calibration
    from common.calibration.field import given_field
    from services.calibration.service import CalibrationService
    from services.calibration.store import CalibrationStore

    rng = np.random.default_rng(8)
    hard_iron, soft_iron = rng.normal(0, 0.2, 3), np.eye(3) * 48.0 + rng.normal(0, 1.0, (3, 3))
    store = tmp_path / "calibration.sqlite"
    with CalibrationStore(store) as fits:
        fits.add(DEV, Calibration(hard_iron, soft_iron, given_field(50.0), "paper"), "test")
    raw = rng.normal(0, 1.0, (40, 3))
    counters = 1_000 + 4 * np.arange(len(raw))
    service = CalibrationService(str(store), bus.BusSettings(connect=(router_endpoint,)))
    service.service.start()
    received: list[bytes] = []
    try:
        with zenoh.open(bus.make_config(connect=[router_endpoint])) as session:
            session.declare_subscriber(
                keys.mag_corrected("magstep", DEV),
                lambda sample: received.append(bus.sample_bytes(sample)),
            )
            time.sleep(0.5)
            key = keys.mag_raw("magstep", DEV)
            for k, (field, counter) in enumerate(zip(raw, counters, strict=True)):
                block = messages.MagBlock(
                    device=DEV, t_device=np.array([counter * 0.0025]),
                    counter=np.array([counter]), t_host=np.array([1.7e9 + k]),
                    magnetic_field=field[None, :], unit="normalised",
                )  # fmt: skip
                service.on_mag_payload(key, messages.encode(block))
                if k < 30:
                    service.flush_mag()
            service.flush_mag()
            assert wait_until(lambda: len(received) == 31, 10), len(received)
            replies = session.get(
                f"{keys.mag_corrected('magstep', DEV)}/backfill?from={counters[0]};"
                f"to={counters[-1]}",
                timeout=5.0,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            backfilled = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
    finally:
        service.service.close()
    blocks = [messages.decode(payload, "mag") for payload in received]
    assert [len(b) for b in blocks] == [1] * 30 + [10]
    assert np.concatenate([b.counter for b in blocks]).tolist() == counters.tolist()
    assert all(b.unit == "uT" and b.calibration_version == 1 for b in blocks)
    expected = (raw - hard_iron) @ soft_iron.T
    np.testing.assert_allclose(np.vstack([b.magnetic_field for b in blocks]), expected)
    assert backfilled == received


def test_lone_samples_follow_a_new_fit_a_session_and_a_renamed_device(tmp_path, router_endpoint):
    """A key's lone samples, corrected without their lookups once the first has been, follow
    what changes under them: a fit promoted meanwhile corrects the next sample (its version
    on it), a session started meanwhile collects the next samples, and a payload naming
    another device than before is packed under its own name."""
    from common.calibration import Calibration
    from common.calibration.field import given_field
    from services.calibration.service import CalibrationService
    from services.calibration.store import CalibrationStore

    rng = np.random.default_rng(21)

    def fit() -> Calibration:
        return Calibration(
            rng.normal(0, 0.2, 3), np.eye(3) * 48.0 + rng.normal(0, 1.0, (3, 3)),
            given_field(50.0), "paper",
        )  # fmt: skip

    first, second = fit(), fit()
    second.quality["magnitude_spread_percent"] = 0.5
    store = tmp_path / "calibration.sqlite"
    with CalibrationStore(store) as fits:
        fits.add(DEV, first, "test")
    raw = rng.normal(0, 1.0, (12, 3))
    service = CalibrationService(str(store), bus.BusSettings(connect=(router_endpoint,)))
    service.service.start()
    received: list[messages.MagBlock] = []
    key = keys.mag_raw("magstep", DEV)

    def put(k: int, named: str = DEV) -> None:
        block = messages.MagBlock(
            device=named, t_device=np.array([k * 0.01]), counter=np.array([4 * k]),
            t_host=np.array([1.7e9 + k]), magnetic_field=raw[k][None, :], unit="normalised",
        )  # fmt: skip
        service.on_mag_payload(key, messages.encode(block))
        service.flush_mag()

    try:
        with zenoh.open(bus.make_config(connect=[router_endpoint])) as session:
            session.declare_subscriber(
                keys.mag_corrected("magstep", DEV),
                lambda sample: received.append(messages.decode(bus.sample_bytes(sample), "mag")),
            )
            time.sleep(0.5)
            for k in range(4):
                put(k)
            service.promote(DEV, second, "test")
            for k in range(4, 7):
                put(k)
            service._session_start(DEV, {"action": "start"}, None)
            for k in range(7, 10):
                put(k)
            collected = service.sessions[DEV].count
            service._session_cancel(DEV, {}, None)
            for k in range(10, 12):
                put(k, named="other" if k == 11 else DEV)
            assert wait_until(lambda: len(received) == 12, 10), len(received)
    finally:
        service.service.close()
    assert [int(b.counter[0]) for b in received] == [4 * k for k in range(12)]
    versions = [b.calibration_version for b in received]
    assert versions == [1] * 4 + [2] * 8
    expected = np.vstack([first.apply(raw[:4]), second.apply(raw[4:])])
    np.testing.assert_allclose(np.vstack([b.magnetic_field for b in received]), expected)
    assert collected == 3, "the samples that came during the session are in it"
    assert [b.device for b in received[-2:]] == [DEV, "other"]


def test_a_flush_mixing_lone_samples_backlogs_and_refusals_loses_nothing(tmp_path, router_endpoint):
    """One flush holding a lone sample of one device (packed straight from the bulk read), two
    of another (joined into one block), one the bulk reader leaves to the general path (an
    unknown key holding a map), one corrupt payload and a lone sample of a device without a
    fit: every good sample corrected once by its fit, the corrupt one rejected on its key, the
    unfitted one counted."""
    from common.calibration import Calibration
    from common.calibration.field import given_field
    from services.calibration.service import CalibrationService
    from services.calibration.store import CalibrationStore

    rng = np.random.default_rng(11)
    fitted = ("lone", "pair", "wide")
    fits_by_device = {}
    store = tmp_path / "calibration.sqlite"
    with CalibrationStore(store) as fits:
        for device in fitted:
            fit = Calibration(
                rng.normal(0, 0.2, 3), np.eye(3) * 48.0 + rng.normal(0, 1.0, (3, 3)),
                given_field(50.0), "paper",
            )  # fmt: skip
            fits.add(device, fit, "test")
            fits_by_device[device] = fit

    def raw_payload(device: str, counter: int, field: np.ndarray) -> bytes:
        return messages.encode(
            messages.MagBlock(
                device=device,
                t_device=np.array([counter * 0.0025]),
                counter=np.array([counter]),
                t_host=np.array([1.7e9 + counter]),
                magnetic_field=field[None, :],
                unit="normalised",
            )  # fmt: skip
        )

    fields = {d: rng.normal(0, 1.0, (2, 3)) for d in (*fitted, "bare")}
    wide = msgpack.unpackb(raw_payload("wide", 8, fields["wide"][0]))
    wide_payload = msgpack.packb({**wide, "extra": {"a": 1}})
    assert not bulk_decode.decode_columns([wide_payload], "mag").all_accepted
    flush = [
        ("pair", raw_payload("pair", 4, fields["pair"][0])),
        ("lone", raw_payload("lone", 4, fields["lone"][0])),
        ("wide", wide_payload),
        ("pair", raw_payload("pair", 8, fields["pair"][1])),
        ("bare", raw_payload("bare", 4, fields["bare"][0])),
        ("junk", b"\xc1 not msgpack"),
    ]
    service = CalibrationService(str(store), bus.BusSettings(connect=(router_endpoint,)))
    service.service.start()
    received: dict[str, list[messages.MagBlock]] = {d: [] for d in fitted}
    try:
        with zenoh.open(bus.make_config(connect=[router_endpoint])) as session:

            def on_corrected(sample: zenoh.Sample) -> None:
                block = messages.decode(bus.sample_bytes(sample), "mag")
                received[block.device].append(block)

            session.declare_subscriber("magstep/dev/*/mag/corrected", on_corrected)
            time.sleep(0.5)
            for device, payload in flush:
                service.on_mag_payload(keys.mag_raw("magstep", device), payload)
            service.flush_mag()
            assert wait_until(lambda: sum(map(len, received.values())) == 3, 10), received
            counters = service.service.counters()
    finally:
        service.service.close()
    assert [len(b) for b in received["pair"]] == [2], "a device's backlog goes as one block"
    assert [len(b) for b in received["lone"]] == [1] and [len(b) for b in received["wide"]] == [1]
    wide_raw = np.asarray(messages.decode(wide_payload, "mag").magnetic_field)
    expected = {"lone": fields["lone"][:1], "pair": fields["pair"], "wide": wide_raw}
    for device, raw in expected.items():
        (block,) = received[device]
        fit = fits_by_device[device]
        np.testing.assert_allclose(block.magnetic_field, fit.apply(raw))
        assert block.unit == "uT" and block.calibration_version == 1
    assert received["pair"][0].counter.tolist() == [4, 8]
    assert counters["corrected_samples"] == 4
    assert counters["raw_without_fit"] == 1
    assert counters["rejected"] == 1


def test_a_session_ended_while_the_store_is_searched_for_sessions_to_adopt_stays_ended(
    tmp_path, router_endpoint
):
    """Sessions started and then stopped or cancelled, again and again, while another thread
    takes up the store's sessions as the periodic task does: no ended session is taken up
    again, and none is left in the store or the service."""
    from services.calibration.service import CalibrationService

    service = CalibrationService(
        str(tmp_path / "calibration.sqlite"), bus.BusSettings(connect=(router_endpoint,))
    )
    service.service.start()
    searching = threading.Event()
    done = threading.Event()

    def adopt_again_and_again() -> None:
        while not done.is_set():
            service.adopt_sessions()
            searching.set()

    adopter = threading.Thread(target=adopt_again_and_again, daemon=True)
    adopter.start()
    try:
        assert searching.wait(10)
        for round_ in range(300):
            service._session_start(DEV, {}, None)
            if round_ % 2:
                answer = service._session_cancel(DEV, {}, None)
            else:
                answer = service._session_stop(DEV, {}, None)
                assert answer["result"]["accepted"] is False
            assert answer["state"] == "idle", (round_, answer)
        done.set()
        adopter.join(10)
        resumed = service.service.counters().get("sessions_resumed", 0)
        assert resumed == 0, f"{resumed} ended sessions were taken up again"
        assert service.sessions == {}
        assert service.store.session_devices() == []
    finally:
        done.set()
        service.service.close()
