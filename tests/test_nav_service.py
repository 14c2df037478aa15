"""`magstep navigate serve` as a process on loopback zenoh: imu blocks in, poses out."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import free_port, start_magstep, status_answer, status_answers, wait_until
from test_ins import walk_like

from common import bus, messages
from common.ins import kernel as K
from common.ins.filter import Navigator, NavParams
from services.navigation.service import DeviceNavigation

pytestmark = pytest.mark.e2e


def imu_block(t, acc, gyr, start, device="foot1"):
    n = len(t)
    return messages.ImuBlock(
        device=device,
        t_device=np.asarray(t, float),
        counter=np.arange(start, start + n),
        t_host=np.full(n, time.time()),
        acc=np.asarray(acc, float),
        gyr=np.asarray(gyr, float),
    )


def malformed_payloads() -> list[bytes]:
    """Not msgpack; msgpack but not a map; imu fields under the type `pose`; an imu block whose
    acc has two columns."""
    good = msgpack.unpackb(
        messages.encode(imu_block([0.0], [[0.0, 0.0, 9.8]], [[0.0, 0.0, 0.0]], 0, "foot2"))
    )
    narrow = {**good, "acc": [[0.0, 9.8]]}
    pose_typed = {**good, "type": "pose"}
    return [b"\xc1 not msgpack", msgpack.packb([1, 2, 3]), msgpack.packb(pose_typed),
            msgpack.packb(narrow)]  # fmt: skip


class Poses:
    """Pose blocks received by a subscriber, decoded, under a lock."""

    def __init__(self) -> None:
        self.blocks: list[messages.PoseBlock] = []
        self.lock = threading.Lock()

    def on_sample(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.blocks.append(messages.decode(bus.sample_bytes(sample), "pose"))

    def reached(self, t_device: float) -> bool:
        """Whether a pose at device time ``t_device`` or later has arrived."""
        with self.lock:
            return any(p.t_device[-1] >= t_device for p in self.blocks)


@contextlib.contextmanager
def navigation_service(tmp_path) -> Iterator[tuple[str, subprocess.Popen]]:
    """A router and `magstep navigate serve` on a free loopback port; yields the endpoint and the
    navigation process, both SIGTERMed at the end."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_magstep("router", "--listen", endpoint, log_path=tmp_path / "router.log")
    nav = start_magstep("navigate", "serve", "--connect", endpoint, log_path=tmp_path / "nav.log")
    try:
        yield endpoint, nav
    finally:
        for proc in (nav, router):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(10)


@contextlib.contextmanager
def ready_navigation(endpoint: str, **settings) -> Iterator:
    """A NavigationService in this process on ``endpoint``, its kernel ready (its handlers are
    called directly); closed at the end."""
    from services.navigation.service import NavigationService

    service = NavigationService(NavParams(), bus.BusSettings(connect=(endpoint,)), **settings)
    service.service.start()
    try:
        service._become_ready()
        yield service
    finally:
        service.service.close()


def test_service_navigates_published_walk(tmp_path):
    t, acc, gyr = walk_like(n_steps=5)
    received = Poses()
    with navigation_service(tmp_path) as (endpoint, nav):
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            session.declare_subscriber("magstep/dev/*/pose", received.on_sample)
            pub = bus.declare_publisher(session, "magstep/dev/foot1/imu")
            presence = bus.declare_presence(session, "magstep/dev/foot1/imu")
            assert presence is not None
            assert wait_until(lambda: pub.matching_status.matching, 90), (
                tmp_path / "nav.log"
            ).read_text()
            pub.put(b"not msgpack")
            for i in range(0, len(t), 10):
                pub.put(messages.encode(imu_block(t[i : i + 10], acc[i : i + 10],
                                                  gyr[i : i + 10], i)))  # fmt: skip
            # a long silence of the device clock: the filter restarts at a new origin
            later = t[-1] + 10.0 + t[:400]
            pub.put(messages.encode(imu_block(later, acc[:400], gyr[:400], len(t))))

            assert wait_until(lambda: received.reached(later[-40]), 90), (
                tmp_path / "nav.log"
            ).read_text()
        assert nav.poll() is None, "navigation died"
    poses = received.blocks
    all_poses = messages.concatenate(poses)
    before = all_poses.t_device <= t[-1]
    offline = Navigator(NavParams(mag=True))
    expected = {}
    for i in range(0, len(t), 10):
        offline.push_rows(t[i : i + 10], acc[i : i + 10], gyr[i : i + 10])
        row = offline.predict_row()[0]
        expected[round(float(row[K.OUT.t]), 9)] = K.OUT.get(row, "position")
    times = all_poses.t_device[before]
    assert len(times) == len(expected)  # one causal pose per block: each spans 50 ms
    for time_s, position in zip(times, all_poses.position[before], strict=True):
        assert np.allclose(position, expected[round(float(time_s), 9)], atol=1e-9)
    assert set(np.round(t[9::10], 9)) == set(np.round(times, 9))  # the newest sample of each
    rate = np.sum(before) / (times[-1] - times[0])
    assert rate <= 100.0 + 10.0
    assert not any(p.mag_aided for p in poses)
    assert not all_poses.heading_update.any()
    after = all_poses.t_device > t[-1]
    fresh = Navigator(NavParams(mag=True))  # restarted at the origin
    fresh.push_rows(later, acc[:400], gyr[:400])
    assert np.allclose(all_poses.position[after][0], K.OUT.get(fresh.predict_row()[0], "position"))
    log = (tmp_path / "nav.log").read_text()
    assert "filter_restart" in log
    assert "rejected" in log


def test_status_carries_readiness_from_the_first_answer(tmp_path):
    """Status answers only once its details are in: a client polling from the start sees
    ``ready`` in every answer, never a status without it (settling the heap after status was
    declared left a window of tens of milliseconds, more under load, where answers had none)."""
    answers: list[dict] = []
    with navigation_service(tmp_path) as (endpoint, nav):
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:

            def ready() -> bool:
                found = status_answers(session, "magstep/status/navigation/*")
                answers.extend(status.details for status in found)
                return bool(answers) and answers[-1].get("ready") is True

            assert wait_until(ready, 90, 0.01), (tmp_path / "nav.log").read_text()
        assert nav.poll() is None, "navigation died"
    without = [sorted(a) for a in answers if "ready" not in a or "params" not in a]
    assert not without, f"{len(without)} of {len(answers)} answers lacked readiness: {without[:3]}"


def navigation_counters(session: zenoh.Session) -> dict[str, int] | None:
    status = status_answer(session, "magstep/status/navigation/*", 5.0)
    return status.counters if status is not None else None


def test_devices_are_followed_by_their_presence_and_navigated_from_their_first_sample(tmp_path):
    """Navigation subscribes to a device once its presence token shows, so the first samples
    of a device that starts at once are put before that subscription reaches the source; they
    come from the source's backfill, and every sample sent is navigated; so do the first
    corrected fields, from their own source's backfill, and every field sent reaches the
    filters once. A device whose source declares no presence is not followed at all."""
    from services.acquisition.emulator.fleet import FleetWalk, publish_fleet

    fleet = FleetWalk(2, 3.0, 400.0)
    with navigation_service(tmp_path) as (endpoint, nav):
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            assert wait_until(lambda: navigation_counters(session) is not None, 90)
            unseen = bus.declare_publisher(session, "magstep/dev/unseen/imu")
            sent = publish_fleet(session, fleet, "magstep", corrected_mag=True)
            t, acc, gyr = walk_like(1, 400.0)
            for i in range(100):
                unseen.put(messages.encode(imu_block(t[i : i + 1], acc[i : i + 1],
                                                     gyr[i : i + 1], i, "unseen")))  # fmt: skip
            expected = int(np.sum(np.isfinite(sent)))
            fields = int(np.sum(np.isfinite(sent[:, :: fleet.mag_every])))
            taken = ("mag_samples", "mag_kept_for_take_up", "mag_backfilled")

            def settled():
                counters = navigation_counters(session) or {}
                in_filters = sum(counters.get(name, 0) for name in taken)
                return (
                    counters
                    if counters.get("imu_samples") == expected and in_filters == fields
                    else None
                )

            counters = wait_until(settled, 30)
            assert counters, (navigation_counters(session), expected, fields)
        assert nav.poll() is None, "navigation died"
    assert counters["backfilled_samples"] >= 1  # at least the first of each device
    assert counters["mag_backfilled"] >= 1
    assert counters.get("mag_not_navigated", 0) == 0
    assert counters["devices"] == 2
    log = (tmp_path / "nav.log").read_text()
    assert "unseen" not in log
    assert "following devices=2 present=2" in log


def test_service_uses_corrected_magnetometer_when_present(tmp_path):
    from common.sim.scenarios import walk_rectangle
    from common.sim.sensors import ImuModel, MagnetometerModel, simulate

    truth = walk_rectangle(10.0, 5.0, laps=1, rate_hz=100.0)
    data = simulate(truth, ImuModel.mti_g710(), MagnetometerModel(noise_ut=0.3), seed=5)
    received = Poses()
    with navigation_service(tmp_path) as (endpoint, _):
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            session.declare_subscriber("magstep/dev/foot2/pose", received.on_sample)
            imu_pub = bus.declare_publisher(session, "magstep/dev/foot2/imu")
            presence = bus.declare_presence(session, "magstep/dev/foot2/imu")
            assert presence is not None
            mag_pub = bus.declare_publisher(session, "magstep/dev/foot2/mag/corrected")
            assert wait_until(lambda: imu_pub.matching_status.matching, 90)
            assert wait_until(lambda: mag_pub.matching_status.matching, 90)
            for payload in malformed_payloads():
                mag_pub.put(payload)
                imu_pub.put(payload)
            n = len(data.t)
            # blocks of 5 at twice the walk's pace, as a live device sends them: a field that
            # comes after its own imu sample is given to it while it waits for its window
            for i in range(0, n, 5):
                s = slice(i, i + 5)
                count = len(data.t[s])
                mag_pub.put(messages.encode(messages.MagBlock(
                    device="foot2", t_device=data.t[s], counter=np.arange(i, i + count),
                    t_host=np.full(count, time.time()), magnetic_field=data.mag[s], unit="uT",
                    calibration_version=1)))  # fmt: skip
                imu_pub.put(messages.encode(
                    imu_block(data.t[s], data.acc[s], data.gyr[s], i, device="foot2")))  # fmt: skip
                time.sleep(0.5 * count / 100.0)

            assert wait_until(lambda: received.reached(data.t[-60]), 90), (
                tmp_path / "nav.log"
            ).read_text()

            def status():
                return status_answer(session, "magstep/status/navigation/*", 10.0)

            answer = wait_until(status, 30)
            assert answer is not None
    assert answer.counters["rejected"] == 2 * len(malformed_payloads())
    log = (tmp_path / "nav.log").read_text()
    assert "rejected key=magstep/dev/foot2/mag/corrected reason=" in log
    assert "rejected key=magstep/dev/foot2/imu reason=" in log
    device = answer.details["devices"]["foot2"]
    assert device["mag_used"] >= 5 and device["heading_from_mag"] and device["mag_aided"]
    assert answer.counters["poses"] > 100 and answer.counters["devices"] == 1
    merged = messages.concatenate(received.blocks)
    aided = [p.mag_aided for p in received.blocks]
    assert sum(aided) > 0.9 * len(aided)
    assert merged.heading_update.sum() >= 5
    assert np.linalg.norm(merged.position[-1, :2] - truth.position[-1, :2]) < 0.5


@pytest.mark.parametrize(("width", "lists"), [(1, "one"), (3, "one"), (1, "each"), (3, "each")])
def test_payloads_taken_at_once_give_the_poses_of_payloads_given_one_by_one(
    router_endpoint, width, lists
):
    """Payloads of ``width`` samples the imu subscription took off its channel in one batch
    (16 per device) run through the filters in one bank step (read in bulk, several samples
    to a payload as acquisition's ``--block`` sends them), with the same poses (one per 10 ms
    pose interval and one at each stance onset, only after a payload's last sample) as one
    device filter given the payloads one by one; the filter ends where a Navigator fed the
    same samples ends. A device's payloads come as one list per flush (``lists="one"``, as
    the subscription hands them over: the steady path, ``_step_steady``, after the first) or
    as a list each (the general path)."""
    t, acc, gyr = walk_like(4, 400.0)
    poses = Poses()
    steady: list[bool] = []
    one_by_one = DeviceNavigation.alone("r", NavParams())
    batch = 16 * width
    expected = []
    for i in range(0, len(t) - len(t) % batch, width):
        s = slice(i, i + width)
        rows, _ = one_by_one.run(t[s], acc[s], gyr[s], np.arange(i, i + width))
        expected.extend(rows)
    assert len(expected) > len(t) // 4 // width
    with ready_navigation(router_endpoint) as service:
        session = service.service.session
        session.declare_subscriber("magstep/dev/*/pose", poses.on_sample)
        alone = Navigator(NavParams(mag=True))
        step_steady = service._step_steady
        service._step_steady = lambda arrived: steady.append(step_steady(arrived)) or steady[-1]
        for start in range(0, len(t) - batch + 1, batch):
            for dev in ("foot1", "foot2"):
                payloads = [
                    messages.encode(
                        imu_block(t[i : i + width], acc[i : i + width], gyr[i : i + width], i, dev)
                    )  # fmt: skip
                    for i in range(start, start + batch, width)
                ]
                key = f"magstep/dev/{dev}/imu"
                if lists == "one":
                    service.on_imu_payloads(key, payloads)
                else:
                    for payload in payloads:
                        service.on_imu_payloads(key, [payload])
            service.flush_imu()
            alone.push_columns(t[start : start + batch], acc[start : start + batch],
                               gyr[start : start + batch], np.full((batch, 3), np.nan))  # fmt: skip
        counters = service.service.counters()
        batches = len(t) // batch
        assert counters["imu_samples"] == 2 * batches * batch
        assert counters["poses"] == 2 * len(expected)
        assert wait_until(lambda: len(poses.blocks) == 2 * len(expected), 10), len(poses.blocks)
        assert {len(p) for p in poses.blocks} == {1}
        foot1 = [p for p in poses.blocks if p.device == "foot1"]
        np.testing.assert_array_equal(
            [p.t_device[0] for p in foot1], [r[K.OUT.t] for r in expected]
        )
        np.testing.assert_allclose(
            [p.position[0] for p in foot1], [K.OUT.get(r, "position") for r in expected], atol=1e-9
        )
        last = service.devices.find("foot1")[0].navigator.snapshot()
        np.testing.assert_allclose(last["position"], alone.snapshot()["position"], atol=1e-9)
    if lists == "one":
        assert steady == [False] + [True] * (len(steady) - 1)
    else:
        assert not any(steady)


def instance_taking(device: str, keeping: str) -> str:
    """A second instance's name to which placement gives ``device`` from "here", and not
    ``keeping``."""
    from common import placement

    return next(f"there{i}" for i in range(100)
                if placement.owner(device, {"here", f"there{i}"}) == f"there{i}"
                and placement.owner(keeping, {"here", f"there{i}"}) == "here")  # fmt: skip


def test_a_device_given_away_leaves_the_steady_path_at_the_next_flush(router_endpoint):
    """Once another live instance owns a device, the flush after navigates none of its samples:
    the device is given away (its final state sent), its payloads counted as ``imu_not_owned``,
    and the device kept here is still navigated, on the steady path again once the given
    device's samples stop coming."""
    t, acc, gyr = walk_like(1, 400.0)
    with ready_navigation(router_endpoint, instance="here") as service:
        other = instance_taking("foot1", keeping="foot2")
        steady: list[bool] = []
        step_steady = service._step_steady
        service._step_steady = lambda arrived: steady.append(step_steady(arrived)) or steady[-1]

        def flush(start: int, devices: tuple[str, ...] = ("foot1", "foot2")) -> None:
            for dev in devices:
                payloads = [messages.encode(imu_block(t[i : i + 1], acc[i : i + 1],
                                                      gyr[i : i + 1], i, dev))
                            for i in range(start, start + 8)]  # fmt: skip
                service.on_imu_payloads(f"magstep/dev/{dev}/imu", payloads)
            service.flush_imu()

        for start in range(0, 64, 8):
            flush(start)
        assert steady[1:] == [True] * 7
        service.set_instances({"here", other})
        flush(64)
        flush(72, ("foot2",))  # its subscription to foot1 dropped
        counters = service.service.counters()
    assert steady[-2:] == [False, True]
    assert counters["imu_not_owned"] == 8 and counters["devices_given"] == 1
    assert counters["imu_samples"] == 64 * 2 + 16
    assert "foot1" not in service.devices and "foot2" in service.devices


def test_a_device_map_made_while_the_owners_change_is_made_again(router_endpoint):
    """The steady path's map of keys to slots, made by the flush thread while another thread
    changes the owners (here: set_instances once it has asked every owner), is not kept: the next
    flush makes it again from the new owners and navigates nothing of a device given away."""
    t, acc, gyr = walk_like(1, 400.0)
    with ready_navigation(router_endpoint, instance="here") as service:
        other = instance_taking("foot1", keeping="foot2")
        for i in range(64):
            for dev in ("foot1", "foot2"):
                payload = messages.encode(imu_block(t[i : i + 1], acc[i : i + 1],
                                                    gyr[i : i + 1], i, dev))  # fmt: skip
                service.on_imu_payloads(f"magstep/dev/{dev}/imu", [payload])
            service.flush_imu()
        assert set(service._steady_keys()) == {"magstep/dev/foot1/imu", "magstep/dev/foot2/imu"}
        service._devices_changed()
        owner = service.owner
        asked: list[str] = []

        def owners_change_after_the_last(name: str) -> str | None:
            found = owner(name)
            asked.append(name)
            if len(asked) == 2:
                service.set_instances({"here", other})
            return found

        service.owner = owners_change_after_the_last
        made = service._steady_keys()
        service.owner = owner
        assert "magstep/dev/foot1/imu" in made and sorted(asked) == ["foot1", "foot2"]
        assert set(service._steady_keys()) == {"magstep/dev/foot2/imu"}


def test_a_flush_mixing_bad_payloads_and_blocks_rejects_the_bad_and_navigates_the_rest(
    router_endpoint,
):
    """One flush of one-sample payloads of two devices (read in bulk), with malformed payloads
    and two-sample blocks (read one by one) among them, and one-sample corrected fields for one
    device: each malformed one is rejected on its key, every good sample is navigated in order
    and every field paired, and the other device's filter ends where one fed its good samples
    alone ends."""
    t, acc, gyr = walk_like(2, 400.0)
    with ready_navigation(router_endpoint) as service:
        alone = Navigator(NavParams(mag=True))
        bad = malformed_payloads()
        sent = rejected = fields = 0
        i = 0
        while i + 2 <= len(t):
            width = 2 if i % 40 == 0 else 1
            s = slice(i, i + width)
            if i % 4 == 0 and i >= 64:  # once the first flush made the device
                field = messages.MagBlock(
                    device="foot1", t_device=t[i : i + 1], counter=np.array([i]),
                    t_host=np.array([1.7e9]), magnetic_field=np.array([[20.0, 0.0, -40.0]]),
                    unit="uT", calibration_version=1,
                )  # fmt: skip
                service.on_mag_payloads("magstep/dev/foot1/mag/corrected", [messages.encode(field)])
                fields += 1
                if i % 100 == 0:
                    service.on_mag_payloads("magstep/dev/foot1/mag/corrected", [bad[0]])
                    rejected += 1
            for dev in ("foot1", "foot2"):
                block = imu_block(t[s], acc[s], gyr[s], i, dev)
                service.on_imu_payloads(f"magstep/dev/{dev}/imu", [messages.encode(block)])
                if i % 25 == 0:
                    service.on_imu_payloads(f"magstep/dev/{dev}/imu", [bad[i // 25 % len(bad)]])
                    rejected += 1
            sent += width
            alone.push_columns(t[s], acc[s], gyr[s], np.full((width, 3), np.nan))
            i += width
            if i % 64 < width:
                service.flush_imu()
        service.flush_imu()
        counters = service.service.counters()
        assert counters["imu_samples"] == 2 * sent
        assert counters["rejected"] == rejected
        assert counters["mag_samples"] == fields
        assert service.devices.find("foot1")[0].paired == fields
        last = service.devices.find("foot2")[0].navigator.snapshot()
        np.testing.assert_allclose(last["position"], alone.snapshot()["position"], atol=1e-9)


def test_a_device_beyond_the_limit_is_rejected_without_losing_the_others_samples(
    router_endpoint,
):
    """In one flush, the payloads of a device over ``max_devices`` are each rejected on its
    key; those of the devices within the limit that came in the same flush are all navigated
    (a refusal of the table used to end the flush, and the batch with it)."""
    from common.limits import Limits

    t, acc, gyr = walk_like(1, 400.0)
    with ready_navigation(router_endpoint, limits=Limits(max_devices=2)) as service:
        n = 200
        for i in range(n):
            s = slice(i, i + 1)
            for dev in ("foot1", "foot2", "intruder"):
                block = imu_block(t[s], acc[s], gyr[s], i, dev)
                service.on_imu_payloads(f"magstep/dev/{dev}/imu", [messages.encode(block)])
            if i % 50 == 49:
                service.flush_imu()
        counters = service.service.counters()
        assert counters["imu_samples"] == 2 * n
        assert counters["rejected"] == n
        assert sorted(name for name, _ in service.devices.items()) == ["foot1", "foot2"]


def test_fields_that_come_while_a_device_is_taken_up_count_as_if_in_time(router_endpoint):
    """A device this instance owns, present while another instance lives, waits for that
    instance's final state (TAKEOVER_WAIT_S) before it is navigated here. Its corrected fields
    that come meanwhile are kept with its imu samples and handed to the filter before the
    samples of their counters: the filter ends bit for bit as one that had every field in time,
    and the device goes on the steady path once none is held any more."""
    from common import placement
    from common.sim.scenarios import walk_rectangle
    from common.sim.sensors import ImuModel, MagnetometerModel, simulate
    from services.navigation.service import TAKEOVER_WAIT_S

    truth = walk_rectangle(6.0, 3.0, laps=1, rate_hz=400.0)
    data = simulate(truth, ImuModel.mti_g710(), MagnetometerModel(noise_ut=0.3), seed=3)
    fields = np.arange(0, len(data.t), 4)
    every_field = DeviceNavigation.alone("foot1", NavParams())

    def field_block(start: int, stop: int) -> messages.MagBlock:
        counters = fields[(fields >= start) & (fields < stop)]
        return messages.MagBlock(
            device="foot1", t_device=data.t[counters], counter=counters,
            t_host=np.full(len(counters), time.time()), magnetic_field=data.mag[counters],
            unit="uT", calibration_version=1,
        )  # fmt: skip

    with ready_navigation(router_endpoint, instance="here") as service:
        other = next(f"there{i}" for i in range(100)
                     if placement.owner("foot1", {"here", f"there{i}"}) == "here")  # fmt: skip
        service.set_instances({"here", other})
        service.set_present({"foot1"})
        started = time.monotonic()
        for start in range(0, len(data.t), 4):
            stop = min(start + 4, len(data.t))
            block = imu_block(data.t[start:stop], data.acc[start:stop], data.gyr[start:stop],
                              start)  # fmt: skip
            every_field.add_mag(field_block(start, stop))
            every_field.add_imu(block)
            service.on_mag_payloads(
                "magstep/dev/foot1/mag/corrected", [messages.encode(field_block(start, stop))]
            )
            service.on_imu_payloads("magstep/dev/foot1/imu", [messages.encode(block)])
            service.flush_imu()
            if time.monotonic() - started < 2 * TAKEOVER_WAIT_S:
                time.sleep(0.01)
        counters = service.service.counters()
        kept = counters.get("mag_kept_for_take_up", 0)
        navigation, _ = service.devices.find("foot1")
        assert kept > 0, kept
        assert kept + counters["mag_samples"] == len(fields), counters
        assert counters.get("mag_not_navigated", 0) == 0
        assert navigation.paired == every_field.paired == len(fields)
        got, want = navigation.navigator.snapshot(), every_field.navigator.snapshot()
        assert got.keys() == want.keys()
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
        assert navigation.navigator.counters()["mag_used"] >= 5
        assert not navigation.holding
        assert "magstep/dev/foot1/imu" in service._steady_keys()


def test_a_state_with_bad_counters_is_refused_and_a_good_one_kept(router_endpoint):
    """A nav/state from another instance whose counters are not whole counts is refused with
    the reason, and not kept for a hand-over; the same state with good counters is kept."""
    import dataclasses

    t, acc, gyr = walk_like(1, 400.0)
    giver = DeviceNavigation.alone("foot1", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    giver.add_imu(imu_block(t[:2400], acc[:2400], gyr[:2400], 0))
    state = giver.state_message("elsewhere")
    assert state is not None, "the filter did not align"
    key = "magstep/dev/foot1/nav/state"
    with ready_navigation(router_endpoint, instance="here") as service:
        bad = dataclasses.replace(state, counters={**state.counters, "steps": -3})
        with pytest.raises(messages.PayloadError, match="counter 'steps' must be a whole count"):
            service.on_state(key, bad)
        assert "foot1" not in service.states
        service.on_state(key, state)
        assert service.states["foot1"].counters == state.counters


def test_a_device_taken_up_slowly_keeps_every_sample_that_came_after_its_backfill_was_asked():
    """Standby: before the backfill is asked, blocks older than HANDOVER_BUFFER_S are forgotten
    (the range asked starts before the first kept); once asked none is, however long the take
    waits (the backfill ends before the first kept, so a forgotten block would be a gap), up to
    STANDBY_MAX_SAMPLES, beyond which the oldest go and are counted."""
    from services.navigation.service import HANDOVER_BUFFER_S, STANDBY_MAX_SAMPLES, Standby

    def block(counter: int, n: int = 1) -> messages.ImuBlock:
        c = np.arange(counter, counter + n)
        return messages.ImuBlock(
            device="0A000001", t_device=c / 400.0, counter=c, t_host=c / 400.0,
            acc=np.tile([0.0, 0.0, 9.8], (n, 1)), gyr=np.zeros((n, 3)),
        )  # fmt: skip

    standby = Standby()
    assert standby.keep([block(0)], now=0.0) == 0
    assert standby.keep([block(1)], now=HANDOVER_BUFFER_S + 0.5) == 0
    assert [int(b.counter[0]) for b in standby.live_blocks()] == [1]
    standby.asked_at = HANDOVER_BUFFER_S + 0.5
    for k in range(2, 12):
        assert standby.keep([block(k)], now=HANDOVER_BUFFER_S + k) == 0
    assert [int(b.counter[0]) for b in standby.live_blocks()] == list(range(1, 12))
    dropped = standby.keep([block(100, STANDBY_MAX_SAMPLES - 5)], now=60.0)
    assert dropped == 6
    kept = standby.live_blocks()
    assert sum(len(b) for b in kept) <= STANDBY_MAX_SAMPLES
    assert (
        int(kept[0].counter[0]) == 7 and int(kept[-1].counter[-1]) == 100 + STANDBY_MAX_SAMPLES - 6
    )
    assert standby.keep_fields(np.arange(3), np.ones((3, 3)), now=61.0) == 0
    assert (
        standby.keep_fields(
            np.arange(3, STANDBY_MAX_SAMPLES + 3), np.ones((STANDBY_MAX_SAMPLES, 3)), now=62.0
        )
        == 3
    )
    assert standby.kept_fields()[0].tolist() == list(range(3, STANDBY_MAX_SAMPLES + 3))
    standby.gained(70.0, None)
    assert standby.keep([block(5000)], now=80.0) == 0 and len(standby.live_blocks()) == 1


def test_fields_fetched_at_a_take_up_join_those_kept_live_once_each(router_endpoint):
    """The corrected fields a device taken up starts with: those kept live, and of those
    fetched from calibration's backfill only the ones that did not come live and are not before
    the first sample run here; each counter once. A fetched payload that does not decode is
    rejected on the backfill key, the others still used."""
    from services.navigation.service import Standby

    def field_payload(counters) -> bytes:
        c = np.asarray(counters)
        return messages.encode(messages.MagBlock(
            device="foot1", t_device=c / 400.0, counter=c, t_host=c / 400.0,
            magnetic_field=np.column_stack([c, c, c]).astype(float), unit="uT",
            calibration_version=1))  # fmt: skip

    standby = Standby()
    standby.keep_fields(np.array([40, 44]), np.array([[40.0] * 3, [44.0] * 3]), now=0.0)
    standby.field_backfill = [
        field_payload([0, 4, 8]),
        field_payload([12, 16]),
        b"\xc1 not a field",
        field_payload([16, 20, 40]),
    ]
    with ready_navigation(router_endpoint, instance="here") as service:
        counter, values = service._fields_for_take_up("foot1", standby, first_counter=5)
        counters = service.service.counters()
    order = np.argsort(counter)
    assert counter[order].tolist() == [8, 12, 16, 20, 40, 44]
    np.testing.assert_array_equal(values[order][:, 0], [8.0, 12.0, 16.0, 20.0, 40.0, 44.0])
    assert counters["mag_backfilled"] == 4
    assert counters["rejected"] == 1
