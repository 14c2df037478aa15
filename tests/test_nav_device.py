"""DeviceNavigation: causal poses, magnetometer pairing without waiting, restarts on gaps, and
the filter state another instance carries on from."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common import messages, placement
from common.ins import kernel as K
from common.ins.filter import Navigator, NavParams, carried_counters, navigate
from common.sim.scenarios import walk_rectangle
from common.sim.sensors import ImuModel, MagnetometerModel, simulate
from services.navigation.service import MAG_PAIR_COUNTS, DeviceNavigation

RATE_HZ = 100.0


def imu_block(start: int, n: int, t0: float = 0.0) -> messages.ImuBlock:
    counter = np.arange(start, start + n, dtype=np.int64)
    t = t0 + counter / RATE_HZ
    acc = np.tile([0.0, 0.0, 9.81], (n, 1))
    return messages.ImuBlock("d", t, counter, t, acc, np.zeros((n, 3)))


def mag_block(counters: list[int]) -> messages.MagBlock:
    c = np.asarray(counters, dtype=np.int64)
    t = c / RATE_HZ
    return messages.MagBlock("d", t, c, t, np.tile([0.2, 0.0, -0.4], (len(c), 1)), "uT")


@pytest.fixture(scope="module")
def walk():
    truth = walk_rectangle(6.0, 3.0, laps=1, rate_hz=400.0)
    return simulate(truth, ImuModel.mti_g710(), MagnetometerModel(noise_ut=0.3), seed=3)


def block_of(data, start: int, stop: int) -> messages.ImuBlock:
    counter = np.arange(start, stop, dtype=np.int64)
    t = data.t[start:stop]
    return messages.ImuBlock("d", t, counter, t, data.acc[start:stop], data.gyr[start:stop])


def test_causal_pose_is_the_newest_sample_and_close_to_the_filtered_track(walk):
    device = DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    refined = navigate(walk.t, walk.acc, walk.gyr)
    errors = []
    for k in range(len(walk.t)):
        row = device.add_imu(block_of(walk, k, k + 1))
        assert row is not None and row[0, K.OUT.t] == walk.t[k]
        i = np.searchsorted(refined.t, walk.t[k])
        errors.append(
            np.linalg.norm(row[0, K.OUT.position : K.OUT.position + 3] - refined.position[i])
        )
    assert np.percentile(errors, 99) < 0.05 and max(errors) < 0.2, (max(errors), np.median(errors))


def test_rate_limit_publishes_one_pose_per_interval():
    device = DeviceNavigation.alone("d", NavParams(), max_rate_hz=25.0, restart_gap_s=2.0)
    poses = [device.add_imu(imu_block(k, 1)) for k in range(200)]
    published = [p for p in poses if p is not None]
    assert 45 <= len(published) <= 52


def test_mag_pairs_with_the_sample_at_or_after_its_counter_and_never_holds_one_back():
    device = DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    device.add_mag(mag_block([0]))
    assert device.add_imu(imu_block(0, 1)) is not None
    assert device.paired == 1 and not device.mags
    device.add_imu(imu_block(1, 3))  # no field for 1..3: they run at once, unpaired
    assert device.paired == 1 and device.navigator.counters()["received"] == 4
    device.add_mag(mag_block([4, 5]))  # 5 waits for its own sample; 4 pairs with 4
    device.add_imu(imu_block(4, 1))
    assert device.paired == 2 and [c for c, _ in device.mags] == [5]
    late = 6 + MAG_PAIR_COUNTS + 1
    device.add_mag(mag_block([6]))
    device.add_imu(imu_block(5, 1))
    device.add_imu(imu_block(late, 1))  # the field of 6 is too old for this sample
    assert device.paired == 3 and not device.mags


def test_a_gap_inside_one_block_restarts_the_filter_and_keeps_every_sample():
    device = DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    first, second = imu_block(0, 200), imu_block(200, 200, t0=10.0)
    row = device.add_imu(messages.concatenate([first, second]))
    assert device.restarts == 1
    alone = Navigator(NavParams(mag=True))
    alone.push_rows(second.t_device, second.acc, second.gyr)
    assert np.array_equal(row, alone.predict_row())
    assert device.navigator.counters()["received"] == 200


def test_state_message_round_trips_and_another_filter_carries_on_exactly(walk):
    whole = DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    half = len(walk.t) // 2
    whole.add_imu(block_of(walk, 0, half))
    state = whole.state_message("nav-a")
    assert state is not None
    wire = messages.decode(messages.encode(state), "nav_state")
    assert wire.instance == "nav-a" and wire.covariance.shape == (15, 15)
    later = block_of(walk, half, len(walk.t))
    later = messages.take(later, later.t_device > wire.t_device)
    taken = DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    taken.restore(wire)
    end_taken = taken.add_imu(later)
    rest = block_of(walk, half, len(walk.t))
    end_whole = whole.add_imu(rest)
    gap = np.linalg.norm(
        end_taken[0, K.OUT.position : K.OUT.position + 3]
        - end_whole[0, K.OUT.position : K.OUT.position + 3]
    )
    assert gap < 0.05, gap


def test_the_counters_go_on_from_the_state_as_in_the_filter_that_never_stopped(walk):
    """A filter restored from a state counts on from that state's counters: at the end of the
    walk its steps and samples received are those of the uninterrupted filter, its zero-velocity
    updates all but the few its emptied detector window misses."""
    whole = DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    half = len(walk.t) // 2
    whole.add_imu(block_of(walk, 0, half))
    wire = messages.decode(messages.encode(whole.state_message("nav-a")), "nav_state")
    counters = whole.navigator.counters()
    assert wire.counters["steps"] > 0
    assert wire.counters == {k: v for k, v in counters.items() if k != "processed"}
    later = block_of(walk, half, len(walk.t))
    taken = DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    taken.restore(wire)
    taken.add_imu(messages.take(later, later.t_device > wire.t_device))
    whole.add_imu(later)
    counted = ("steps", "received", "gaps", "mag_used")
    taken_counts, whole_counts = taken.navigator.counters(), whole.navigator.counters()
    assert {k: taken_counts[k] for k in counted} == {k: whole_counts[k] for k in counted}
    # the restored detector's window starts empty: a few updates at the restore are not made
    missed = whole_counts["zupt_updates"] - taken_counts["zupt_updates"]
    assert 0 <= missed < 40 and taken_counts["zupt_updates"] > 1000
    # a state from an instance that sends no counters (an older one) restores with none
    older = dataclasses.replace(wire, counters=None)
    fresh = DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    fresh.restore(older)
    assert fresh.navigator.counters()["steps"] == 0


@pytest.mark.parametrize(
    "counters, reason",
    [
        ([1, 2], "map of name to count"),
        ({"steps": -1}, "whole count"),
        ({"steps": 1.5}, "whole count"),
        ({"steps": True}, "whole count"),
        ({"steps": 1 << 60}, "whole count"),
    ],
)
def test_a_state_with_bad_counters_is_refused_naming_them(counters, reason):
    with pytest.raises(ValueError, match=reason):
        carried_counters(counters)


def test_counters_a_newer_filter_sends_are_left_out():
    assert carried_counters({"steps": 3, "from_the_future": 9}) == {"steps": 3}


def test_nav_state_refuses_a_malformed_payload():
    device = DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)
    device.add_imu(imu_block(0, 300))
    state = device.state_message("nav-a")
    raw = messages.encode(state)
    import msgpack

    broken = msgpack.unpackb(raw)
    broken["covariance"] = [[0.0] * 15] * 14
    with pytest.raises(messages.PayloadError, match="covariance"):
        messages.decode(msgpack.packb(broken), "nav_state")
    broken = msgpack.unpackb(raw)
    broken["position"] = [float("nan"), 0.0, 0.0]
    with pytest.raises(messages.PayloadError, match="position"):
        messages.decode(msgpack.packb(broken), "nav_state")


def test_owners_agree_and_only_a_leaving_instances_devices_move():
    devices = [f"foot{i:02d}" for i in range(50)]
    three = placement.assignment(devices, ["nav-a", "nav-b", "nav-c"])
    assert three == placement.assignment(devices, ["nav-c", "nav-a", "nav-b"])
    counts = {name: list(three.values()).count(name) for name in ("nav-a", "nav-b", "nav-c")}
    assert min(counts.values()) >= 8, counts
    two = placement.assignment(devices, ["nav-a", "nav-c"])
    moved = [d for d in devices if two[d] != three[d]]
    assert moved and all(three[d] == "nav-b" for d in moved)
    assert placement.owner("foot01", []) is None


def fed_with_fields(device: DeviceNavigation, data, start: int, stop: int) -> None:
    """Samples [start, stop) of a walk in blocks of 4, each block's corrected fields (every 4th
    counter) given just before it."""
    for i in range(start, stop, 4):
        j = min(i + 4, stop)
        counters = np.array([c for c in range(i, j) if c % 4 == 0], dtype=np.int64)
        if len(counters):
            device.add_mag(messages.MagBlock("d", data.t[counters], counters, data.t[counters],
                                             data.mag[counters], "uT"))  # fmt: skip
        device.add_imu(block_of(data, i, j), poses=False)


def test_a_hand_over_late_in_a_stance_carries_the_stance_field_so_far(walk):
    """The state sent at a hand-over late in a stance holds the body-frame fields that stance
    summed so far (with their count and the stance's first counter); the instance that takes
    the device on ends that stance with the heading update the uninterrupted filter makes, not
    with the few fields it saw itself (fewer than mag_min_samples)."""

    def alone() -> DeviceNavigation:
        return DeviceNavigation.alone("d", NavParams(), max_rate_hz=1e6, restart_gap_s=2.0)

    n = len(walk.t)
    probe, late_in_stance = alone(), None
    for i in range(0, n, 4):
        fed_with_fields(probe, walk, i, min(i + 4, n))
        snap = probe.navigator.snapshot()
        if snap and snap["stance"] and (snap["stance_field_count"] or 0) >= 10:
            late_in_stance = min(i + 4, n)
        elif late_in_stance is not None and snap and not snap["stance"]:
            break
    assert late_in_stance is not None, "no stance with ten fields in the walk"
    giver = alone()
    fed_with_fields(giver, walk, 0, late_in_stance)
    state = messages.decode(messages.encode(giver.state_message("a")), "nav_state")
    assert state.stance and state.stance_field_count >= 10
    assert state.stance_counter0 is not None and state.stance_counter0 < late_in_stance
    taker = alone()
    taker.restore(state)
    first = int(np.searchsorted(walk.t, state.t_device, side="right"))
    assert 0 < late_in_stance - first < 4 * NavParams().mag_min_samples
    fed_with_fields(taker, walk, first, n)
    fed_with_fields(giver, walk, late_in_stance, n)
    # the taker counts on from the giver's counters: its heading updates are the giver's
    assert taker.navigator.counters()["mag_used"] == giver.navigator.counters()["mag_used"] > 0
    yaw = [K.yaw_of_quat(d.navigator.snapshot()["quaternion"]) for d in (giver, taker)]
    assert abs(np.degrees(np.angle(np.exp(1j * (yaw[1] - yaw[0]))))) < 0.5
    end = [d.navigator.snapshot()["position"] for d in (giver, taker)]
    assert np.linalg.norm(end[1] - end[0]) < 0.05
