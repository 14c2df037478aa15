"""The navigation filters of many devices in one set of arrays, stepped in one compiled call.

A FilterBank holds, for each of ``capacity`` slots, one device's kernel state
(common.ins.kernel: float and integer state, covariance, work matrices, sample ring), the
corrected magnetometer fields waiting for their imu sample, and what a live service keeps per
device: the device time of its last sample (a jump restarts the filter), of its last causal
pose and of its last published state, and its stance and heading-update flags. ``step`` runs a
flush's samples of any number of devices, rows of one device in order, and returns the causal
poses due; its result is that of giving each device its messages one by one.

Per sample (``step_rows``): a device-time jump over ``restart_gap_s`` (or back over 1 s) first
completes and resets the filter; the sample takes the newest waiting field whose packet counter
lies within ``pair_counts`` at or before its own (each field used once); a field that came after
its own sample still goes to it while it waits for its detector window, or to the mean field
of the stance it ran in while that stance goes on (common.ins.kernel.place_late_field);
it is pushed through the kernel; a pose (common.ins.causal) is due when ``min_interval_s`` of
device time passed since the last one, or a stance began or a heading update came since, and
never at or before ``posed_until``. A slot whose filter is aligned and whose state is
``state_period_s`` old is flagged for its state to be published.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numba import njit

from common.ins import causal
from common.ins import kernel as K
from common.ins.filter import RING_LENGTH, Navigator, NavParams
from common.ins.layout import layout

Array = np.ndarray

SLOT = layout(
    "Slot",
    (
        ("last_t", 1),  # device time of the last sample given, s
        ("published_t", 1),  # device time of the last causal pose, s
        ("posed_until", 1),  # no pose at or before this device time (a hand-over), s
        ("state_t", 1),  # device time of the last state taken, s
    ),
)
SLOT_INT = layout(
    "SlotInt",
    (
        ("restarts", 1),
        ("paired", 1),  # samples given a magnetometer field
        ("stance", 1),  # stance of the last completed sample
        ("onset", 1),  # a stance began since the last pose
        ("heading_update", 1),  # a heading update came since the last pose
        ("field_head", 1),  # the oldest waiting field, in the slot's field ring
        ("field_count", 1),  # fields waiting
    ),
)
SETTING = layout(
    "Setting",
    (("min_interval_s", 1), ("restart_gap_s", 1), ("state_period_s", 1), ("pair_counts", 1)),
)
EVENT_STATE_DUE = 1
EVENT_RESTARTED = 2
FIELD_MEMORY = 1024
"""Corrected fields kept per device while they wait for their imu sample (the newest): about
10 s of a 100 Hz magnetometer, so that a filter whose imu runs seconds behind its corrected
fields (a navigation instance working through a backlog; the fields come through calibration on
their own path) still pairs each one when its sample comes. 32 KiB per slot."""


def field_release_steps(
    counter: np.ndarray, field_counter: np.ndarray, per_step: int = FIELD_MEMORY // 2
) -> list[tuple[int, int]]:
    """How to run imu samples of packet counters ``counter`` (n,) with fields held back for them
    (``field_counter`` (m,), ascending) so that each field is handed to the bank just before the
    first sample at or after its counter, at most ``per_step`` at a time (a step of one sample
    may hand over more): the steps as (samples end, fields end) — step i runs samples
    ``[end of i-1, samples end)`` after adding fields ``[end of i-1, fields end)``. Fields beyond
    the last sample are left out (fields end of the last step < m)."""
    n = len(counter)
    due = np.maximum.accumulate(np.searchsorted(field_counter, counter, side="right")) if n else []
    steps: list[tuple[int, int]] = []
    start = given = 0
    while start < n:
        end = int(np.searchsorted(due, given + per_step, side="right"))
        end = min(max(end, start + 1), n)
        given = int(due[end - 1])
        steps.append((end, given))
        start = end
    return steps


@njit(cache=True, error_model="numpy")
def add_fields(
    XI: Array, SI: Array, field_counter: Array, field: Array, slots: Array, counter: Array,
    values: Array,
) -> None:  # fmt: skip
    """Keep field ``values[k]`` (3,) of packet counter ``counter[k]`` for slot ``slots[k]``,
    dropping the slot's oldest (counted as ``mag_dropped``) when FIELD_MEMORY wait."""
    memory = field_counter.shape[1]
    for k in range(slots.shape[0]):
        s = slots[k]
        head = XI[s, SLOT_INT.field_head]
        count = XI[s, SLOT_INT.field_count]
        if count == memory:
            head = (head + 1) % memory
            count -= 1
            SI[s, K.ISTATE.mag_dropped] += 1
        j = (head + count) % memory
        field_counter[s, j] = counter[k]
        for i in range(3):
            field[s, j, i] = values[k, i]
        XI[s, SLOT_INT.field_head] = head
        XI[s, SLOT_INT.field_count] = count + 1


@njit(cache=True, error_model="numpy")
def _pair(XI, field_counter, field, s, c, pair_counts, mag1, sf, si, ring):
    """The field for a sample of counter ``c`` of slot ``s`` into mag1[0] (NaN when none); a
    waiting field whose own sample was pushed already goes where K.place_late_field puts it.
    A field used nowhere (too old for this sample, or one found earlier for it) counts as
    ``mag_dropped``."""
    memory = field_counter.shape[1]
    head = XI[s, SLOT_INT.field_head]
    count = XI[s, SLOT_INT.field_count]
    found = -1
    while count > 0 and field_counter[s, head] <= c:
        fc = field_counter[s, head]
        late = K.place_late_field(sf, si, ring, fc, field[s, head], pair_counts) if fc < c else -1
        if late == 1:
            XI[s, SLOT_INT.paired] += 1
        elif late == -1 and c - fc <= pair_counts:
            if found >= 0:
                si[K.ISTATE.mag_dropped] += 1
            found = head
        else:
            si[K.ISTATE.mag_dropped] += 1
        head = (head + 1) % memory
        count -= 1
    XI[s, SLOT_INT.field_head] = head
    XI[s, SLOT_INT.field_count] = count
    if found >= 0:
        for i in range(3):
            mag1[0, i] = field[s, found, i]
        XI[s, SLOT_INT.paired] += 1
    else:
        for i in range(3):
            mag1[0, i] = np.nan


@njit(cache=True, error_model="numpy")
def step_rows(
    prm: Array, SF: Array, SI: Array, P: Array, M: Array, RING: Array,
    X: Array, XI: Array, field_counter: Array, field: Array, events: Array, setting: Array,
    slots: Array, t: Array, acc: Array, gyr: Array, counter: Array, poses: bool, ends: Array,
    work: Array, mag1: Array, predict_work: Array, predicted: Array,
    pose_rows: Array, pose_slots: Array,
) -> tuple[int, int]:  # fmt: skip
    """Run sample k of t (n,) s, acc (n, 3) m/s², gyr (n, 3) rad/s, counter (n,) through the
    filter of slot ``slots[k]``, for every k in order; the causal poses due (when ``poses``)
    go to ``pose_rows`` (at least n rows) with their slots in ``pose_slots``, and ``events``
    gets the slots' EVENT_ bits. ``ends[k]`` says whether sample k is the last of its message:
    a pose can be due only after a message's last sample. Returns the number of poses and of
    restarts."""
    n_poses = 0
    restarts = 0
    min_interval = setting[SETTING.min_interval_s]
    restart_gap = setting[SETTING.restart_gap_s]
    state_period = setting[SETTING.state_period_s]
    pair_counts = int(setting[SETTING.pair_counts])
    for k in range(t.shape[0]):
        s = slots[k]
        sf, si, Ps, Ms, ring = SF[s], SI[s], P[s], M[s], RING[s]
        tk = t[k]
        last = X[s, SLOT.last_t]
        if last != -math.inf and (tk - last > restart_gap or tk - last < -1.0):
            K.flush(prm, sf, si, Ps, Ms, ring, work)
            K.reset(prm, sf, si, Ps)
            XI[s, SLOT_INT.restarts] += 1
            X[s, SLOT.published_t] = -math.inf
            X[s, SLOT.state_t] = -math.inf
            events[s] |= EVENT_RESTARTED
            restarts += 1
        _pair(XI, field_counter, field, s, counter[k], pair_counts, mag1, sf, si, ring)
        rows = K.push_sample(
            prm, sf, si, Ps, Ms, ring, t, acc, gyr, k, mag1, 0, work, 0, float(counter[k])
        )
        for r in range(rows):
            stance = work[r, K.OUT.stance] > 0.5
            if stance and XI[s, SLOT_INT.stance] == 0:
                XI[s, SLOT_INT.onset] = 1
            XI[s, SLOT_INT.stance] = 1 if stance else 0
            if work[r, K.OUT.heading_update] > 0.5:
                XI[s, SLOT_INT.heading_update] = 1
        X[s, SLOT.last_t] = tk
        if poses and ends[k] and not tk <= X[s, SLOT.posed_until]:
            due = tk - X[s, SLOT.published_t] >= min_interval - 1e-9
            flagged = XI[s, SLOT_INT.onset] == 1 or XI[s, SLOT_INT.heading_update] == 1
            if (due or flagged) and causal.predict(prm, sf, si, Ps, ring, predict_work, predicted):
                for i in range(K.N_OUT):
                    pose_rows[n_poses, i] = predicted[0, i]
                pose_rows[n_poses, K.OUT.heading_update] = float(XI[s, SLOT_INT.heading_update])
                pose_slots[n_poses] = s
                n_poses += 1
                XI[s, SLOT_INT.onset] = 0
                XI[s, SLOT_INT.heading_update] = 0
                X[s, SLOT.published_t] = tk
        aligned = si[K.ISTATE.phase] == 2
        if aligned and sf[K.FSTATE.last_t] - X[s, SLOT.state_t] >= state_period:
            events[s] |= EVENT_STATE_DUE
    return n_poses, restarts


class FilterBank:
    """``capacity`` device filters with the same parameters (``params``), taken and released by
    slot; ``step`` runs samples of any of them in one call. ``lock`` guards the arrays."""

    def __init__(
        self,
        params: NavParams,
        capacity: int,
        *,
        max_rate_hz: float,
        restart_gap_s: float,
        state_period_s: float,
        pair_counts: int,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, not {capacity}")
        self.params = params
        self.capacity = capacity
        self.prm = params.to_array()
        self.SF = np.zeros((capacity, K.N_FSTATE))
        self.SI = np.zeros((capacity, K.N_ISTATE), dtype=np.int64)
        self.P = np.zeros((capacity, 15, 15))
        self.M = np.zeros((capacity, K.N_WORK, 15, 15))
        self.RING = np.zeros((capacity, RING_LENGTH, K.N_RING))
        self.X = np.zeros((capacity, SLOT.size))
        self.XI = np.zeros((capacity, SLOT_INT.size), dtype=np.int64)
        self.field_counter = np.zeros((capacity, FIELD_MEMORY), dtype=np.int64)
        self.field = np.zeros((capacity, FIELD_MEMORY, 3))
        self.events = np.zeros(capacity, dtype=np.int64)
        self.setting = np.zeros(SETTING.size)
        self.setting[SETTING.min_interval_s] = 1.0 / max_rate_hz if max_rate_hz > 0 else 0.0
        self.setting[SETTING.restart_gap_s] = restart_gap_s
        self.setting[SETTING.state_period_s] = state_period_s
        self.setting[SETTING.pair_counts] = pair_counts
        self._work = np.zeros((1 + RING_LENGTH, K.N_OUT))
        self._mag1 = np.full((1, 3), np.nan)
        self._predict_work = np.zeros(K.N_FSTATE + 32)
        self._predicted = np.zeros((1, K.N_OUT))
        self._free = list(range(capacity - 1, -1, -1))
        self.lock = threading.RLock()

    def take_slot(self) -> int:
        """A free slot, its filter reset (the next sample starts an alignment); IndexError
        when every slot is taken."""
        with self.lock:
            if not self._free:
                raise IndexError(f"all {self.capacity} filter slots are taken")
            slot = self._free.pop()
            self.X[slot] = -math.inf
            self.XI[slot] = 0
            self.events[slot] = 0
            K.reset(self.prm, self.SF[slot], self.SI[slot], self.P[slot])
            return slot

    def release_slot(self, slot: int) -> None:
        """Give ``slot`` back."""
        with self.lock:
            if slot not in self._free:
                self._free.append(slot)

    def navigator(self, slot: int) -> Navigator:
        """The Navigator over ``slot``'s kernel state (views of the bank's arrays)."""
        return Navigator(
            self.params,
            state=(self.SF[slot], self.SI[slot], self.P[slot], self.M[slot], self.RING[slot]),
        )

    def add_fields(self, slots: np.ndarray, counter: np.ndarray, values: np.ndarray) -> None:
        """Corrected fields (n, 3) of packet counters (n,) for slots (n,) (int64 arrays)."""
        with self.lock:
            add_fields(self.XI, self.SI, self.field_counter, self.field, slots, counter, values)

    def step(
        self,
        slots: np.ndarray,
        t: np.ndarray,
        acc: np.ndarray,
        gyr: np.ndarray,
        counter: np.ndarray,
        poses: bool = True,
        block: bool = False,
        ends: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """``step_rows`` over int64 slots (n,) and float64 C-contiguous t (n,), acc and gyr
        (n, 3), int64 counters (n,): the pose rows due (m, N_OUT), their slots (m,), and the
        number of restarts. Each sample is a message of its own, or (``block``) all are one,
        or ``ends`` (bool (n,)) marks the last sample of each message. The slots' events
        accumulate in ``events`` until taken."""
        n = t.shape[0]
        if ends is None:
            ends = np.ones(n, dtype=np.bool_)
            if block and n:
                ends[:-1] = False
        pose_rows = np.empty((n, K.N_OUT))
        pose_slots = np.empty(n, dtype=np.int64)
        with self.lock:
            count, restarts = step_rows(
                self.prm, self.SF, self.SI, self.P, self.M, self.RING,
                self.X, self.XI, self.field_counter, self.field, self.events, self.setting,
                slots, t, acc, gyr, counter, poses, ends,
                self._work, self._mag1, self._predict_work, self._predicted,
                pose_rows, pose_slots,
            )  # fmt: skip
        return pose_rows[:count], pose_slots[:count], restarts

    def take_events(self) -> list[tuple[int, int]]:
        """The slots with events since the last call, with their EVENT_ bits; cleared."""
        with self.lock:
            flagged = np.flatnonzero(self.events)
            out = list(zip(flagged.tolist(), self.events[flagged].tolist(), strict=True))
            self.events[flagged] = 0
        return out

    def waiting_fields(self, slot: int) -> list[tuple[int, np.ndarray]]:
        """The fields of ``slot`` waiting for their sample, oldest first: (counter, field)."""
        with self.lock:
            head = int(self.XI[slot, SLOT_INT.field_head])
            count = int(self.XI[slot, SLOT_INT.field_count])
            order = [(head + i) % FIELD_MEMORY for i in range(count)]
            return [(int(self.field_counter[slot, j]), self.field[slot, j].copy()) for j in order]
