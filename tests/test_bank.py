"""FilterBank: many devices' filters stepped in one call give what each device's filter gives
alone, message by message."""

from __future__ import annotations

import numpy as np
import pytest
from test_ins import walk_like

from common.ins import kernel as K
from common.ins.bank import (
    EVENT_RESTARTED,
    EVENT_STATE_DUE,
    FIELD_MEMORY,
    SLOT,
    SLOT_INT,
    FilterBank,
    field_release_steps,
)
from common.ins.filter import Navigator, NavParams

RATE_HZ = 400.0


def bank_of(capacity: int, max_rate_hz: float = 100.0) -> FilterBank:
    return FilterBank(
        NavParams(mag=True),
        capacity,
        max_rate_hz=max_rate_hz,
        restart_gap_s=2.0,
        state_period_s=0.5,
        pair_counts=8,
    )


def one(value) -> np.ndarray:
    return np.array([value], dtype=np.int64)


@pytest.fixture(scope="module")
def walks():
    """Three devices' walks, with a magnetometer field for each sample."""
    out = []
    for seed, laps in ((1, 6), (2, 7), (3, 6)):
        t, acc, gyr = walk_like(laps, RATE_HZ, seed=seed)
        field = np.tile([20.0, 0.0, -40.0], (len(t), 1))
        out.append((t, acc, gyr, field))
    n = min(len(w[0]) for w in out)
    return [tuple(column[:n] for column in walk) for walk in out]


def run_alone(walk, stop: int):
    """One bank slot given each sample as a message of its own (its field first when due)."""
    bank = bank_of(1)
    slot = one(bank.take_slot())
    t, acc, gyr, field = walk
    poses = []
    for k in range(stop):
        if k % 4 == 0:
            bank.add_fields(slot, one(k), field[k : k + 1])
        rows, _, _ = bank.step(slot, t[k : k + 1], acc[k : k + 1], gyr[k : k + 1], one(k))
        poses.extend(rows)
    return bank, poses


def test_devices_stepped_together_give_each_device_alone_message_by_message(walks):
    """Three devices, 16 samples of each per step (fields first), in one bank: every pose row
    and the final state of each are those of the device stepped alone sample by sample."""
    bank = bank_of(3)
    slots = [bank.take_slot() for _ in walks]
    n = len(walks[0][0]) - len(walks[0][0]) % 16
    poses = {slot: [] for slot in slots}
    for start in range(0, n, 16):
        batch = range(start, start + 16)
        fields = [(s, k) for s in range(3) for k in batch if k % 4 == 0]
        bank.add_fields(
            np.array([slots[s] for s, _ in fields]),
            np.array([k for _, k in fields]),
            np.array([walks[s][3][k] for s, k in fields]),
        )
        order = [(s, k) for s in range(3) for k in batch]
        rows, pose_slots, restarts = bank.step(
            np.array([slots[s] for s, _ in order]),
            np.array([walks[s][0][k] for s, k in order]),
            np.array([walks[s][1][k] for s, k in order]),
            np.array([walks[s][2][k] for s, k in order]),
            np.array([k for _, k in order]),
        )
        assert restarts == 0
        for row, slot in zip(rows, pose_slots, strict=True):
            poses[int(slot)].append(row)
    for s, slot in enumerate(slots):
        alone, expected = run_alone(walks[s], n)
        assert len(poses[slot]) == len(expected) > n // 4
        np.testing.assert_array_equal(np.array(poses[slot]), np.array(expected))
        np.testing.assert_array_equal(bank.SF[slot], alone.SF[0])
        np.testing.assert_array_equal(bank.P[slot], alone.P[0])
        assert bank.XI[slot, SLOT_INT.paired] == alone.XI[0, SLOT_INT.paired] > n // 5
        assert bank.navigator(slot).counters() == alone.navigator(0).counters()


def test_messages_of_several_samples_in_one_step_pose_as_given_one_by_one(walks):
    """Two devices' messages of 1 to 4 samples, interleaved in one step with ``ends`` marking
    each message's last sample: the poses (only after a message's last sample) and final
    states of each device given its messages one by one."""
    sizes = (1, 3, 2, 4)
    bank = bank_of(2, max_rate_hz=400.0)
    slots = [bank.take_slot(), bank.take_slot()]
    alone = [bank_of(1, max_rate_hz=400.0) for _ in slots]
    for one_bank in alone:
        one_bank.take_slot()
    expected = [[], []]
    order, ends = [], []
    n = 600
    for d, walk in enumerate(walks[:2]):
        t, acc, gyr, _ = walk
        at = k = 0
        while at + sizes[k % 4] <= n:
            s = slice(at, at + sizes[k % 4])
            rows, _, _ = alone[d].step(
                np.zeros(s.stop - s.start, dtype=np.int64), t[s], acc[s], gyr[s],
                np.arange(s.start, s.stop), block=True,
            )  # fmt: skip
            expected[d].extend(rows)
            order.extend((d, i) for i in range(s.start, s.stop))
            ends.extend([False] * (s.stop - s.start - 1) + [True])
            at, k = s.stop, k + 1
    index = np.argsort([i + 0.5 * d for d, i in order], kind="stable")
    picked = [order[j] for j in index]
    rows_t = np.array([walks[d][0][i] for d, i in picked])
    rows_acc = np.array([walks[d][1][i] for d, i in picked])
    rows_gyr = np.array([walks[d][2][i] for d, i in picked])
    rows, pose_slots, _ = bank.step(
        np.array([slots[d] for d, _ in picked], dtype=np.int64), rows_t, rows_acc, rows_gyr,
        np.array([i for _, i in picked], dtype=np.int64), ends=np.array(ends)[index],
    )  # fmt: skip
    for d, slot in enumerate(slots):
        mine = rows[pose_slots == slot]
        assert len(mine) == len(expected[d]) > 10
        np.testing.assert_array_equal(mine, np.array(expected[d]))
        np.testing.assert_array_equal(bank.SF[slot], alone[d].SF[0])


def test_a_message_of_many_samples_gets_one_pose_after_its_last_sample(walks):
    t, acc, gyr, _ = walks[0]
    bank = bank_of(1, max_rate_hz=1e6)
    slot = bank.take_slot()
    rows, pose_slots, _ = bank.step(
        np.full(400, slot), t[:400], acc[:400], gyr[:400], np.arange(400), block=True
    )
    assert len(rows) == 1 and rows[0, K.OUT.t] == t[399] and pose_slots.tolist() == [slot]
    alone = Navigator(NavParams(mag=True))
    alone.push_rows(t[:400], acc[:400], gyr[:400])
    np.testing.assert_array_equal(rows[0, : K.OUT.heading_update], alone.predict_row()[0, :-2])


def test_a_clock_jump_restarts_that_device_only_and_flags_it(walks):
    t, acc, gyr, _ = walks[0]
    bank = bank_of(2)
    a, b = bank.take_slot(), bank.take_slot()
    n = 800
    bank.step(np.full(n, a), t[:n], acc[:n], gyr[:n], np.arange(n))
    bank.step(np.full(n, b), t[:n], acc[:n], gyr[:n], np.arange(n))
    bank.take_events()
    later = t[n : 2 * n] + 10.0
    _, _, restarts = bank.step(
        np.concatenate([np.full(n, a), np.full(n, b)]),
        np.concatenate([later, t[n : 2 * n]]),
        np.concatenate([acc[n : 2 * n]] * 2),
        np.concatenate([gyr[n : 2 * n]] * 2),
        np.concatenate([np.arange(n, 2 * n)] * 2),
    )
    assert restarts == 1
    events = dict(bank.take_events())
    assert events[a] & EVENT_RESTARTED and not events.get(b, 0) & EVENT_RESTARTED
    assert events[b] & EVENT_STATE_DUE
    assert bank.navigator(a).counters()["received"] == n
    assert bank.navigator(b).counters()["received"] == 2 * n
    fresh = bank_of(1)
    slot = fresh.take_slot()
    fresh.step(np.full(n, slot), later, acc[n : 2 * n], gyr[n : 2 * n], np.arange(n, 2 * n))
    np.testing.assert_array_equal(bank.SF[a], fresh.SF[slot])


def test_fields_pair_with_their_counter_or_the_first_sample_after_it_and_are_bounded():
    bank = bank_of(1)
    slot = one(bank.take_slot())
    total = FIELD_MEMORY + 36
    values = np.tile([20.0, 0.0, -40.0], (total, 1))
    bank.add_fields(np.full(total, slot[0]), np.arange(total), values)
    assert len(bank.waiting_fields(0)) == FIELD_MEMORY
    assert bank.waiting_fields(0)[0][0] == 36
    t = np.array([0.0])
    bank.step(slot, t, np.array([[0.0, 0.0, 9.8]]), np.zeros((1, 3)), one(40))
    assert bank.XI[0, SLOT_INT.paired] == 1
    assert [c for c, _ in bank.waiting_fields(0)][:2] == [41, 42]
    bank.step(slot, t + 0.01, np.array([[0.0, 0.0, 9.8]]), np.zeros((1, 3)), one(total + 100))
    assert bank.waiting_fields(0) == []
    assert bank.navigator(0).counters()["mag_invalid"] == 1


def test_slots_are_bounded_and_a_released_slot_starts_afresh(walks):
    t, acc, gyr, _ = walks[0]
    bank = bank_of(2)
    a, b = bank.take_slot(), bank.take_slot()
    with pytest.raises(IndexError, match="all 2 filter slots"):
        bank.take_slot()
    bank.add_fields(one(a), one(5), np.ones((1, 3)))
    bank.step(np.full(100, a), t[:100], acc[:100], gyr[:100], np.arange(100))
    bank.release_slot(a)
    again = bank.take_slot()
    assert again == a and bank.waiting_fields(a) == []
    assert bank.navigator(a).counters()["received"] == 0 and not bank.navigator(a).aligned
    assert b != a
    with pytest.raises(ValueError, match="capacity"):
        bank_of(0)


@pytest.fixture(scope="module")
def magnetic_walk():
    """A simulated rectangle at 400 Hz with its magnetometer, a field every 4th sample (100 Hz)."""
    from common.sim.scenarios import walk_rectangle
    from common.sim.sensors import ImuModel, MagnetometerModel, simulate

    truth = walk_rectangle(10.0, 5.0, laps=2, rate_hz=RATE_HZ)
    data = simulate(truth, ImuModel.mti_g710(), MagnetometerModel(noise_ut=0.3), seed=5)
    return data.t, data.acc, data.gyr, data.mag


def run_fields_late(walk, late_samples: int) -> FilterBank:
    """The walk through a bank sample by sample, each field given ``late_samples`` imu samples
    after its own (0: just before it, as when it comes in time)."""
    t, acc, gyr, mag = walk
    bank = bank_of(1)
    slot = bank.take_slot()
    fields = list(range(0, len(t) - 64, 4))
    given = 0
    for k in range(len(t)):
        while given < len(fields) and fields[given] + late_samples <= k:
            c = fields[given]
            bank.add_fields(one(slot), one(c), mag[c : c + 1])
            given += 1
        bank.step(one(slot), t[k : k + 1], acc[k : k + 1], gyr[k : k + 1], one(k))
    return bank


def test_a_field_late_for_its_sample_counts_as_if_it_had_come_in_time(magnetic_walk):
    """A field that comes after its imu sample, while that sample still waits for its detector
    window, is given to it: the filter ends exactly where the one given every field in time
    does. One that comes later still, after its sample ran in a stance still going on, joins
    that stance's mean field: the heading updates are those of fields in time, give or take a
    stance, where pairing only from the next sample on (within pair_counts) used none."""
    in_time = run_fields_late(magnetic_walk, 0)
    ring_late = run_fields_late(magnetic_walk, 3)
    stance_late = run_fields_late(magnetic_walk, 60)
    counters = in_time.navigator(0).counters()
    assert counters["mag_used"] >= 20 and counters["mag_late"] == 0
    late = ring_late.navigator(0).counters()
    assert late["mag_late"] == in_time.XI[0, SLOT_INT.paired] == ring_late.XI[0, SLOT_INT.paired]
    assert late["mag_late"] > 1000
    assert {k: v for k, v in late.items() if k != "mag_late"} == {
        k: v for k, v in counters.items() if k != "mag_late"
    }
    np.testing.assert_array_equal(ring_late.SF[0], in_time.SF[0])
    later = stance_late.navigator(0).counters()
    assert later["mag_late"] > 1000
    assert abs(later["mag_used"] - counters["mag_used"]) <= 2
    yaw = [
        K.yaw_of_quat(b.SF[0, K.FSTATE.quat : K.FSTATE.quat + 4]) for b in (in_time, stance_late)
    ]
    heading_off = abs(np.angle(np.exp(1j * (yaw[1] - yaw[0]))))
    position = [b.SF[0, K.FSTATE.pos : K.FSTATE.pos + 2] for b in (in_time, stance_late)]
    position_off = np.linalg.norm(position[1] - position[0])
    print(
        f"fields 60 samples late: {later['mag_late']} of {in_time.XI[0, SLOT_INT.paired]} used, "
        f"{later['mag_used']} of {counters['mag_used']} heading updates, end "
        f"{np.degrees(heading_off):.2f} deg and {1e3 * position_off:.0f} mm from in time"
    )
    assert heading_off < np.radians(1.0)
    assert position_off < 0.2


def test_late_fields_count_in_a_stance_taken_over_midway(magnetic_walk):
    """A filter carried on from another's state in the middle of a stance (a hand-over) adds
    the late fields of the samples it ran itself to that stance's mean field: the stance ends
    with a heading update, though every field comes 60 samples late."""
    t, acc, gyr, mag = magnetic_walk
    first = bank_of(1)
    a = first.take_slot()
    k = 0
    onsets = 0
    while onsets < 5 or first.SI[a, K.ISTATE.prev_stance] == 0:
        stance_before = first.SI[a, K.ISTATE.prev_stance]
        first.step(one(a), t[k : k + 1], acc[k : k + 1], gyr[k : k + 1], one(k))
        if stance_before == 0 and first.SI[a, K.ISTATE.prev_stance] == 1:
            onsets += 1
        k += 1
    state = first.navigator(a).snapshot()
    second = bank_of(1)
    b = second.take_slot()
    second.navigator(b).restore(state)
    second.X[b, SLOT.last_t] = state["t_device"]
    assert second.SI[b, K.ISTATE.prev_stance] == 1
    late = 60
    fields = [c for c in range(k, len(t)) if c % 4 == 0]
    given = 0
    while second.SI[b, K.ISTATE.prev_stance] == 1 or second.SI[b, K.ISTATE.processed] < 1:
        while given < len(fields) and fields[given] + late <= k:
            c = fields[given]
            second.add_fields(one(b), one(c), mag[c : c + 1])
            given += 1
        second.step(one(b), t[k : k + 1], acc[k : k + 1], gyr[k : k + 1], one(k))
        k += 1
    counters = second.navigator(b).counters()
    assert counters["mag_late"] >= 10
    assert counters["mag_used"] == 1


def test_held_fields_are_released_just_before_their_samples_a_few_at_a_time():
    """field_release_steps: every field goes in before the first sample at or after its counter
    and not before the step that runs it, no step hands over more than ``per_step`` but one of a
    single sample, and the fields beyond the last sample are left out."""
    counter = np.concatenate([np.arange(0, 200), np.arange(600, 640)])
    fields = np.concatenate([np.arange(-8, 200, 4), [400, 404], np.arange(600, 660, 4)])
    steps = field_release_steps(counter, fields, per_step=8)
    assert steps[-1][0] == len(counter)
    start = given = 0
    for end, fields_end in steps:
        assert end > start and fields_end >= given
        handed = fields[given:fields_end]
        assert len(handed) <= 8 or end - start == 1, (start, end, handed)
        assert np.all(handed <= counter[end - 1])
        assert np.all(fields[fields_end:] > counter[end - 1])
        start, given = end, fields_end
    assert fields[given:].tolist() == [640, 644, 648, 652, 656]
    assert field_release_steps(np.zeros(0, dtype=np.int64), fields) == []
    assert field_release_steps(counter, np.zeros(0, dtype=np.int64)) == [(len(counter), 0)]


@pytest.mark.parametrize("late_samples", [0, 3, 60, 200])
def test_every_field_given_is_used_dropped_or_still_waiting(magnetic_walk, late_samples):
    """The bank accounts for each field it was given: paired (in time or late), counted as
    ``mag_dropped``, or still waiting for its sample; with every field in time none is
    dropped, and fields late for stances that ended are."""
    bank = run_fields_late(magnetic_walk, late_samples)
    last = len(magnetic_walk[0]) - 1
    given = sum(1 for c in range(0, last + 1 - 64, 4) if c + late_samples <= last)
    counters = bank.navigator(0).counters()
    paired = int(bank.XI[0, SLOT_INT.paired])
    waiting = len(bank.waiting_fields(0))
    assert paired + counters["mag_dropped"] + waiting == given, (paired, counters, waiting)
    if late_samples <= 3:
        assert counters["mag_dropped"] == 0
    else:
        assert counters["mag_dropped"] > 100


def test_fields_seconds_ahead_of_their_samples_all_pair(walks):
    """A filter whose imu runs 5 s behind its corrected fields (an instance working through a
    backlog while the fields come on time through calibration): every field waits for its
    sample and pairs with it, none is dropped."""
    t, acc, gyr, _ = walks[0]
    n = int(5.0 * RATE_HZ)
    assert len(t) >= n
    bank = bank_of(1)
    slot = bank.take_slot()
    ahead = np.arange(0, n, 4)
    bank.add_fields(np.full(len(ahead), slot), ahead, np.tile([20.0, 0.0, -40.0], (len(ahead), 1)))
    assert len(bank.waiting_fields(slot)) == len(ahead)
    for start in range(0, n, 16):
        part = slice(start, start + 16)
        bank.step(np.full(16, slot), t[part], acc[part], gyr[part], np.arange(start, start + 16))
    assert bank.navigator(slot).counters()["mag_dropped"] == 0
    assert int(bank.XI[slot, SLOT_INT.paired]) == len(ahead)
    assert bank.waiting_fields(slot) == []


def test_fields_pushed_out_or_repeated_count_as_dropped(walks):
    """More fields than FIELD_MEMORY ahead of the samples: the oldest are pushed out; a
    counter's field given twice pairs once: both counted as dropped, nothing unaccounted."""
    t, acc, gyr, _ = walks[0]
    bank = bank_of(1)
    slot = bank.take_slot()
    ahead = np.arange(0, 4 * (FIELD_MEMORY + 10), 4)
    bank.add_fields(np.full(len(ahead), slot), ahead, np.ones((len(ahead), 3)))
    assert bank.navigator(slot).counters()["mag_dropped"] == 10
    bank.add_fields(np.full(2, slot), np.array([ahead[-1]] * 2), np.ones((2, 3)))
    n = int(ahead[-1]) + 1
    bank.step(np.full(n, slot), t[:n], acc[:n], gyr[:n], np.arange(n))
    counters = bank.navigator(slot).counters()
    paired = int(bank.XI[slot, SLOT_INT.paired])
    assert paired + counters["mag_dropped"] + len(bank.waiting_fields(slot)) == len(ahead) + 2
    assert counters["mag_dropped"] >= 12
