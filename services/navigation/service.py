"""`magstep navigate serve`: one navigation filter per device, from `imu` and `mag/corrected`.

Several instances share the devices. Each declares its liveliness token
``{ns}/alive/navigation/{instance}`` and watches the others'; every instance computes the same
owner for each device from the live set (rendezvous hashing, common.placement) and navigates only
the devices it owns. It learns of the devices from their imu presence tokens (bus.declare_presence)
and subscribes to the ``imu`` and ``mag/corrected`` of the devices it owns, one key each, all read
by one thread (bus.SubscriberGroup): it takes no other device's samples off the bus. It keeps the
latest filter state of every device (``{ns}/dev/{dev}/nav/state``, sent by the owner every
STATE_PERIOD_S of device time and when it gives a device away). When a device comes to it (its
owner went away, or it joined), it restores the filter from that state (waiting up to
TAKEOVER_WAIT_S for the final state of an owner that is still alive), fetches the samples after
it from the source's backfill queryable (``{key}/backfill``; common.backfill) and runs them with
those that came live meanwhile, so the track carries on where it was. A device never navigated
before starts from the origin, with the last NEW_DEVICE_BACKFILL_S of its samples fetched the same
way, so that none is lost while its subscription reaches the source.

Poses are causal: at most MAX_POSE_RATE_HZ (and at each completed stance onset and heading
update), the pose of the newest sample goes out at once, the filter's state carried through the
samples still waiting for their stance window (common.ins.causal); the stance-corrected state
is what the next pose starts from. A corrected magnetometer sample is paired with the first imu
sample at or after its packet counter (within MAG_PAIR_COUNTS), so the magnetometer never holds
a sample back; one that comes after that sample still counts, given to it while it waits for its
detector window or to the mean field of the stance it ran in (common.ins.kernel
.place_late_field). A jump of the device clock by more than RESTART_GAP_S (or backwards)
restarts that device's filter. The filters of all the devices an instance navigates live in one
common.ins.bank.FilterBank, which runs a flush's samples of every device in one compiled call.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from common import backfill, bulk_decode, bus, keys, messages, placement
from common.bus import BusSettings, SubscriberGroup
from common.ins.bank import (
    EVENT_RESTARTED,
    EVENT_STATE_DUE,
    FIELD_MEMORY,
    SLOT,
    SLOT_INT,
    FilterBank,
    field_release_steps,
)
from common.ins.filter import Navigator, NavParams, carried_counters
from common.ins.kernel import N_OUT
from common.ins.pose_row import PoseEncoder
from common.limits import DEFAULT_LIMITS, Limits, check_message
from services.devices import DeviceTable
from services.membership import LiveInstances, PresentDevices
from services.navigation.kernel_cache import warm_up
from services.runtime import Publisher, Service

MAX_POSE_RATE_HZ = 100.0
RESTART_GAP_S = 2.0
MAG_PAIR_COUNTS = 8
MAG_ACTIVE_S = 2.0
READY_BUFFER_SAMPLES = 120_000
STATE_PERIOD_S = 0.5
HANDOVER_BUFFER_S = 4.0
STANDBY_MAX_SAMPLES = 4096
"""imu samples (and as many corrected fields) a device being taken up keeps once its backfill
is asked: all of them are needed, the backfill ending before the first, however long the take
waits (about 10 s at 400 Hz; a one-sample block takes about 0.9 KB). Beyond, the oldest are
dropped and counted (``dropped_while_taking_up``)."""
TAKEOVER_WAIT_S = 0.5
BACKFILL_TIMEOUT_S = 1.0
NEW_DEVICE_BACKFILL_S = 1.0
BACKFILL_MARGIN_COUNTS = 8
ROUND_S = 0.001
"""The shortest round of the devices' subscription thread that took samples (SubscriberGroup
``min_round_s``): a flush has a cost of its own, several samples' worth (`bench_pipeline.py
--handlers-only`, one device against 25), so a flush a millisecond carries what every device
sent in that time instead of the one or two samples that came during the last flush."""
IMU_CHANNEL_SAMPLES = 1024
MAG_RING_SAMPLES = 1024
"""Corrected-field payloads waiting per device for the subscription thread, the newest kept
(a ring never holds calibration back): about 10 s at 100 Hz, as the filter bank's FIELD_MEMORY,
so that a thread whose rounds take seconds while it works through a backlog loses none."""
SERVICE = "navigation"
OWNER_CACHE_PER_DEVICE = 4
"""Owners are remembered for at most this many names per device the service may hold, so a
flood of made-up device names cannot grow the cache."""


def filter_bank(
    params: NavParams,
    capacity: int,
    max_rate_hz: float = MAX_POSE_RATE_HZ,
    restart_gap_s: float = RESTART_GAP_S,
) -> FilterBank:
    """The filters of up to ``capacity`` devices, magnetometer-aided, with this service's pose
    rate, restart gap, state period and pairing window (common.ins.bank)."""
    return FilterBank(
        params.with_(mag=True),
        capacity,
        max_rate_hz=max_rate_hz,
        restart_gap_s=restart_gap_s,
        state_period_s=STATE_PERIOD_S,
        pair_counts=MAG_PAIR_COUNTS,
    )


class DeviceNavigation:
    """The filter of one device in a slot of a FilterBank (its magnetometer pairing, pose rate
    limit and restarts: common.ins.bank), with its pose encoder and its fields' arrival."""

    def __init__(self, device: str, bank: FilterBank) -> None:
        self.device = device
        self.bank = bank
        self.slot = bank.take_slot()
        self.navigator = bank.navigator(self.slot)
        self.last_mag_host = -np.inf
        self.pose_encoder = PoseEncoder(device)
        self._held: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def alone(
        cls,
        device: str,
        params: NavParams,
        max_rate_hz: float = MAX_POSE_RATE_HZ,
        restart_gap_s: float = RESTART_GAP_S,
    ) -> DeviceNavigation:
        """A device with a bank of its own."""
        return cls(device, filter_bank(params, 1, max_rate_hz, restart_gap_s))

    def release(self) -> None:
        """Give the slot back to the bank."""
        self.bank.release_slot(self.slot)

    @property
    def paired(self) -> int:
        """Samples given a corrected field."""
        return int(self.bank.XI[self.slot, SLOT_INT.paired])

    @property
    def restarts(self) -> int:
        return int(self.bank.XI[self.slot, SLOT_INT.restarts])

    @property
    def mags(self) -> list[tuple[int, np.ndarray]]:
        """The corrected fields waiting for their imu sample, oldest first: (counter, field)."""
        return self.bank.waiting_fields(self.slot)

    def mag_aided(self, now: float | None = None) -> bool:
        """Whether mag/corrected came for this device within the last MAG_ACTIVE_S (host clock,
        ``now`` from time.monotonic)."""
        return (time.monotonic() if now is None else now) - self.last_mag_host < MAG_ACTIVE_S

    def add_mag(self, block: messages.MagBlock) -> None:
        """Keep the corrected field of each sample with its packet counter (the newest
        FIELD_MEMORY), for the imu sample of that counter or the first one after it."""
        self.last_mag_host = time.monotonic()
        self._add_fields(
            np.ascontiguousarray(block.counter, dtype=np.int64),
            np.ascontiguousarray(block.magnetic_field, dtype=np.float64),
        )

    def hold_fields(self, counter: np.ndarray, values: np.ndarray) -> None:
        """Corrected fields (counters (m,), fields (m, 3)) that came before this device was
        taken up: ``run`` hands each to the bank just before the samples of its counter, as if
        it had come then (bank.field_release_steps), so the bank's FIELD_MEMORY never has to
        hold them all at once."""
        if len(counter) == 0:
            return
        order = np.argsort(counter, kind="stable")
        self._held = (
            np.ascontiguousarray(counter[order], dtype=np.int64),
            np.ascontiguousarray(values[order], dtype=np.float64),
        )

    @property
    def holding(self) -> bool:
        """Whether fields held at the take-up still wait for their samples (``run`` only)."""
        return self._held is not None

    def add_imu(self, block: messages.ImuBlock, poses: bool = True) -> np.ndarray | None:
        """``run`` of a block's columns; the causal pose row due (1, N_OUT), else None."""
        rows, _ = self.run(block.t_device, block.acc, block.gyr, block.counter, poses)
        return rows if len(rows) else None

    def run(
        self,
        t: np.ndarray,
        acc: np.ndarray,
        gyr: np.ndarray,
        counter: np.ndarray,
        poses: bool = True,
    ) -> tuple[np.ndarray, int]:
        """Run the samples of one message (device time t (n,) s, acc (n, 3) m/s², gyr (n, 3)
        rad/s, packet counters (n,)) through the filter; the causal pose row due after them
        (at most one; none unless ``poses``) and the number of restarts. Fields held at the
        take-up (``hold_fields``) go in before their samples; once those left fit the bank's
        memory (half of it) they go in at once and nothing is held any more."""
        t = np.ascontiguousarray(t, dtype=np.float64)
        acc = np.ascontiguousarray(acc, dtype=np.float64)
        gyr = np.ascontiguousarray(gyr, dtype=np.float64)
        counter = np.ascontiguousarray(counter, dtype=np.int64)
        if self._held is None:
            return self._step(t, acc, gyr, counter, poses)
        held_counter, held_values = self._held
        rows, restarts = np.zeros((0, N_OUT)), 0
        start = given = 0
        for end, fields_end in field_release_steps(counter, held_counter):
            self._add_fields(held_counter[given:fields_end], held_values[given:fields_end])
            part = slice(start, end)
            rows, step_restarts = self._step(
                t[part], acc[part], gyr[part], counter[part], poses and end == len(t)
            )
            restarts += step_restarts
            start, given = end, fields_end
        if len(held_counter) - given <= FIELD_MEMORY // 2:
            self._add_fields(held_counter[given:], held_values[given:])
            self._held = None
        else:
            self._held = (held_counter[given:], held_values[given:])
        return rows, restarts

    def _step(
        self, t: np.ndarray, acc: np.ndarray, gyr: np.ndarray, counter: np.ndarray, poses: bool
    ) -> tuple[np.ndarray, int]:
        rows, _, restarts = self.bank.step(
            np.full(len(t), self.slot, dtype=np.int64), t, acc, gyr, counter, poses, block=True
        )
        return rows, restarts

    def _add_fields(self, counter: np.ndarray, values: np.ndarray) -> None:
        if len(counter):
            self.bank.add_fields(np.full(len(counter), self.slot, dtype=np.int64), counter, values)

    def state_message(self, instance: str, given_to: str | None = None) -> messages.NavState | None:
        """The filter state at its last completed sample (the final one, when ``given_to`` names
        the instance the device goes to), None before it is aligned."""
        with self.bank.lock:
            snapshot = self.navigator.snapshot()
            if snapshot is None:
                return None
            x = self.bank.X[self.slot]
            x[SLOT.state_t] = self.navigator.last_time
            posed = float(x[SLOT.published_t])
        return messages.NavState(
            device=self.device,
            instance=instance,
            last_pose_t=posed if math.isfinite(posed) else None,
            given_to=given_to,
            **snapshot,
        )

    def restore(self, state: messages.NavState) -> None:
        """Carry on from another instance's state (the samples after it come next); no pose is
        published up to the newest one that instance published (``last_pose_t``)."""
        with self.bank.lock:
            fields = {name: getattr(state, name) for name in _SNAPSHOT_FIELDS}
            self.navigator.restore(fields)
            x = self.bank.X[self.slot]
            x[SLOT.last_t] = x[SLOT.state_t] = state.t_device
            if state.last_pose_t is not None:
                x[SLOT.posed_until] = x[SLOT.published_t] = state.last_pose_t

    def pose_payload(
        self, row: np.ndarray, t_host: float | None = None, now: float | None = None
    ) -> bytes:
        """The pose payload of one kernel output row (N_OUT,), stamped ``t_host`` (s, Unix;
        now when None), mag-aided as of ``now`` (``mag_aided``)."""
        return self.pose_encoder.encode(
            row, time.time() if t_host is None else t_host, self.mag_aided(now)
        )

    def details(self) -> dict:
        """Status of this device's filter: mag aiding, restarts, alignment, counters, info."""
        with self.bank.lock:
            return {
                "mag_aided": self.mag_aided(),
                "mag_paired": self.paired,
                "restarts": self.restarts,
                "aligned": self.navigator.aligned,
                **self.navigator.counters(),
                **self.navigator.info(),
            }


_SNAPSHOT_FIELDS = tuple(
    spec.name
    for spec in messages.FIELDS["nav_state"]
    if spec.name not in ("device", "instance", "last_pose_t", "given_to")
)


ImuItem = messages.ImuBlock | int
"""What waits to be navigated: a decoded block, or the row of one sample in the flush's bulk
decode (common.bulk_decode; a payload's rows wait together, in order)."""


def _blocks_of_items(
    columns: bulk_decode.Columns | None, items: list[ImuItem]
) -> list[messages.ImuBlock]:
    """The messages of a device's ``items`` in order: each decoded block, and each payload's
    rows of the bulk decode ``columns`` as its block."""
    out: list[messages.ImuBlock] = []
    ends = columns.ends if columns is not None else None
    start = -1
    for item in items:
        if type(item) is not int:
            out.append(item)
            continue
        if start < 0:
            start = item
        if ends[item]:
            out.append(columns.block(start, item + 1))
            start = -1
    return out


def _decoded_blocks(
    payloads: list[bytes], kind: str, limits: Limits
) -> tuple[list[Any], list[Exception]]:
    """The blocks of ``kind`` in ``payloads`` that decode and keep the limits, and why the
    others did not."""
    blocks, refused = [], []
    for payload in payloads:
        try:
            block = messages.decode(payload, kind)
            check_message(block, limits)
        except (messages.PayloadError, ValueError) as exc:
            refused.append(exc)
            continue
        if len(block):
            blocks.append(block)
    return blocks, refused


def _forget_before(kept: deque, cutoff: float, samples: int) -> int:
    """Drop the entries of ``kept`` (arrival time first, oldest first, then what has a length)
    that came before ``cutoff``: the samples left of the ``samples`` they held."""
    while kept and kept[0][0] < cutoff:
        samples -= len(kept.popleft()[1])
    return samples


def _bound_samples(kept: deque, samples: int, most: int) -> tuple[int, int]:
    """Drop the oldest entries of ``kept`` (arrival time first, then what has a length) while
    more than ``most`` of the ``samples`` they hold are kept, the newest always: the samples
    kept and those dropped."""
    dropped = 0
    while samples > most and len(kept) > 1:
        gone = len(kept.popleft()[1])
        samples -= gone
        dropped += gone
    return samples, dropped


def _in_time_order(blocks: list[messages.ImuBlock]) -> list[messages.ImuBlock]:
    return sorted(blocks, key=lambda block: float(block.t_device[0]))


def _between(
    block: messages.ImuBlock, after: float, before: float = math.inf
) -> messages.ImuBlock | None:
    """The samples of ``block`` with device times after ``after`` and before ``before`` (s),
    None when there is none."""
    inside = (block.t_device > after) & (block.t_device < before)
    if inside.all():
        return block
    return messages.take(block, inside) if inside.any() else None


class Standby:
    """A device this instance is taking up: its imu blocks and corrected fields that came live
    since (until its backfill is asked the last HANDOVER_BUFFER_S of them, host clock; after,
    all, up to STANDBY_MAX_SAMPLES), when it was given this instance and by whom, and the
    payloads fetched from the source's backfill (None until the fetch is done), with the
    corrected fields fetched from calibration's backfill for the same counters."""

    def __init__(self) -> None:
        self.blocks: deque[tuple[float, messages.ImuBlock]] = deque()
        self.fields: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self.gained_at: float | None = None
        self.previous_owner: str | None = None
        self.asked_at: float | None = None
        self.asked: tuple[int, int] | None = None
        self.backfill: list[bytes] | None = None
        self.field_backfill: list[bytes] = []
        self._samples = 0
        self._field_samples = 0

    def keep(self, blocks: list[messages.ImuBlock], now: float) -> int:
        """Keep ``blocks``, which came at ``now`` (host clock, s): before the backfill is
        asked, forget the kept ones older than HANDOVER_BUFFER_S (the range asked starts before
        the first kept); after, forget none but the oldest beyond STANDBY_MAX_SAMPLES. The
        number of samples dropped after the ask (lost to the filter)."""
        self.blocks.extend((now, block) for block in blocks)
        self._samples += sum(len(block) for block in blocks)
        if self.asked_at is None:
            self._samples = _forget_before(self.blocks, now - HANDOVER_BUFFER_S, self._samples)
            return 0
        self._samples, dropped = _bound_samples(self.blocks, self._samples, STANDBY_MAX_SAMPLES)
        return dropped

    def keep_fields(self, counter: np.ndarray, values: np.ndarray, now: float) -> int:
        """Keep corrected fields (counters (m,), fields (m, 3)) that came at ``now``, as
        ``keep`` keeps blocks; the number dropped after the ask."""
        self.fields.append((now, counter, values))
        self._field_samples += len(counter)
        if self.asked_at is None:
            self._field_samples = _forget_before(
                self.fields, now - HANDOVER_BUFFER_S, self._field_samples
            )
            return 0
        self._field_samples, dropped = _bound_samples(
            self.fields, self._field_samples, STANDBY_MAX_SAMPLES
        )
        return dropped

    def kept_fields(self) -> tuple[np.ndarray, np.ndarray]:
        """The fields kept: counters (m,) int64 and fields (m, 3), in arrival order."""
        if not self.fields:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        return (
            np.concatenate([counter for _, counter, _ in self.fields]).astype(np.int64),
            np.concatenate([values for _, _, values in self.fields]),
        )

    def live_blocks(self) -> list[messages.ImuBlock]:
        """The blocks kept, in device-time order of their first samples."""
        return _in_time_order([block for _, block in self.blocks])

    def gained(self, now: float, previous_owner: str | None) -> None:
        """Given this instance at ``now`` by ``previous_owner`` (None: by no live instance)."""
        self.blocks.clear()
        self.fields.clear()
        self._samples = self._field_samples = 0
        self.gained_at = now
        self.previous_owner = previous_owner
        self.asked_at = None
        self.backfill = None
        self.field_backfill = []


class NavigationService:
    """The process: membership, subscriptions, one DeviceNavigation per owned device.

    Devices are bounded (``limits.max_devices``) and forgotten after ``limits.device_idle_s``
    without samples. Samples that arrive while the kernel compiles are kept (up to
    READY_BUFFER_SAMPLES, counted as ``buffered_before_ready``; beyond it the oldest are counted
    as ``dropped_before_ready``) and navigated as soon as it is ready.
    """

    def __init__(
        self,
        params: NavParams,
        bus: BusSettings | None = None,
        *,
        instance: str | None = None,
        max_rate_hz: float = MAX_POSE_RATE_HZ,
        restart_gap_s: float = RESTART_GAP_S,
        limits: Limits = DEFAULT_LIMITS,
    ) -> None:
        self.service = Service(SERVICE, bus, instance=instance, limits=limits)
        self.instance = self.service.instance
        self.params = params
        self.max_rate_hz = max_rate_hz
        self.restart_gap_s = restart_gap_s
        self.devices: DeviceTable[tuple[DeviceNavigation, Publisher]] = DeviceTable(
            limits.max_devices, limits.device_idle_s
        )
        self.standby: DeviceTable[Standby] = DeviceTable(limits.max_devices, limits.device_idle_s)
        self.states: dict[str, messages.NavState] = {}
        self.instances: set[str] = {self.instance}
        self._owners: dict[str, str | None] = {}
        self._membership = threading.Lock()
        self._state_publishers: dict[str, Publisher] = {}
        self.ready = threading.Event()
        self._early: deque[tuple[Callable, str, messages.Message]] = deque()
        self._early_samples = 0
        self._ingest = threading.Lock()
        self._pending: dict[str, list[ImuItem]] = {}
        self._arrived: list[tuple[str, list[bytes]]] = []
        self._arrived_mag: list[tuple[str, list[bytes]]] = []
        self._columns: bulk_decode.Columns | None = None
        self._key_devices: dict[str, str] = {}
        self.present: set[str] = set()
        self._followed: set[str] = set()
        self._group: SubscriberGroup | None = None
        self._presence: PresentDevices | None = None
        self._reconcile_due = False
        self.bank = filter_bank(params, limits.max_devices, max_rate_hz, restart_gap_s)
        self._by_slot: dict[int, tuple[DeviceNavigation, Publisher]] = {}
        self._device_changes = itertools.count()
        self._devices_version = next(self._device_changes)
        self._steady: tuple[int, dict[str, tuple[str, int]]] | None = None
        self._flushing = threading.Lock()

    # membership ---------------------------------------------------------------------------
    def owner(self, device: str) -> str | None:
        """The live instance that navigates ``device``."""
        owner = self._owners.get(device)
        if owner is None:
            with self._membership:
                owner = placement.owner(device, self.instances)
                if len(self._owners) < OWNER_CACHE_PER_DEVICE * self.service.limits.max_devices:
                    self._owners[device] = owner
        return owner

    def set_instances(self, instances: set[str]) -> None:
        """A new live set: recompute the owners; devices that come to this instance wait (at
        most TAKEOVER_WAIT_S) for their previous owner's final state when it is still alive."""
        now = time.monotonic()
        with self._membership:
            old, old_instances = self._owners, self.instances
            self.instances = set(instances) | {self.instance}
            self._owners = {}
            known = set(old) | set(self.present) | {name for name, _ in self.standby.items()}
            for device in known:
                before = old.get(device) or placement.owner(device, old_instances)
                after = self._owners[device] = placement.owner(device, self.instances)
                if after == self.instance and before != self.instance:
                    standby, _ = self.standby.get(device, Standby)
                    standby.gained(now, before if before in self.instances else None)
        self._devices_changed()
        self.service.log.info("instances=%s", ",".join(sorted(self.instances)))
        self._reconcile()

    def set_present(self, devices: set[str]) -> None:
        """The devices whose imu has a source now (membership.PresentDevices). A device new to
        this instance that it owns waits (at most TAKEOVER_WAIT_S) for a final state from the
        instance that would own it without this one, which may be navigating it."""
        now = time.monotonic()
        with self._membership:
            others = self.instances - {self.instance}
            for device in set(devices) - self.present:
                if device in self.devices or device in self.standby:
                    continue
                if others and placement.owner(device, self.instances) == self.instance:
                    standby, _ = self.standby.get(device, Standby)
                    standby.gained(now, placement.owner(device, others))
            self.present = set(devices)
        self._reconcile()

    def _reconcile(self) -> None:
        """Ask the subscription thread to follow the devices owned now (``_follow_owned``)."""
        self._reconcile_due = True
        if self._group is not None:
            self._group.wake()

    def _follow_owned(self) -> None:
        """On the subscription thread, before a round: subscribe to the imu and mag/corrected of
        each present device this instance owns, and drop those of the others (giving away, with
        a final state, those navigated here). A device navigated here stays followed while it
        is owned, present or not, until it expires."""
        if not self._reconcile_due or self._group is None:
            return
        self._reconcile_due = False
        group = self._group
        with self._flushing:
            navigated = {name for name, _ in self.devices.items()}
            owned = {d for d in self.present | navigated if self.owner(d) == self.instance}
            for dev in sorted(self._followed - owned):
                for key, *_ in self._device_streams(dev):
                    group.discard(key)
                self._followed.discard(dev)
                self.standby.pop(dev)
            for dev in sorted(navigated - owned):
                self._give(dev)
            for dev in sorted(owned - self._followed):
                for key, handler, kind, capacity, newest in self._device_streams(dev):
                    self.service.follow(
                        group,
                        key,
                        handler,
                        kind=kind,
                        capacity=capacity,
                        newest=newest,
                        batched=True,
                    )
                self._followed.add(dev)
            self.service.log.info(
                "following devices=%d present=%d", len(self._followed), len(self.present)
            )

    def _device_streams(self, dev: str) -> tuple[tuple[str, Callable, str, int, bool], ...]:
        """The keys followed for a device this instance owns, each as (key, handler, kind,
        channel capacity, whether only the newest are kept): its imu, every sample kept, and
        its corrected field in a ring."""
        ns = self.service.namespace
        return (
            (keys.imu(ns, dev), self.on_imu_payloads, "imu", IMU_CHANNEL_SAMPLES, False),
            (keys.mag_corrected(ns, dev), self.on_mag_payloads, "mag", MAG_RING_SAMPLES, True),
        )

    # devices ------------------------------------------------------------------------------
    def _take(self, dev: str, standby: Standby | None) -> list[messages.ImuBlock]:
        """Start navigating ``dev``: from the latest state another instance published (from the
        origin when there is none), then the samples fetched from the source's backfill after
        it; the blocks that came live meanwhile are returned, left out where they are not
        after what was run, to be navigated (with their poses) as if they came now."""
        ns = self.service.namespace

        def make() -> tuple[DeviceNavigation, Publisher]:
            navigation = DeviceNavigation(dev, self.bank)
            entry = navigation, self.service.publisher(keys.pose(ns, dev))
            self._by_slot[navigation.slot] = entry
            self._devices_changed()
            return entry

        (navigation, _), new = self.devices.get(dev, make)
        live = standby.live_blocks() if standby else []
        if not new:
            return live
        self.service.count("devices")
        state = self.states.get(dev)
        if state is not None:
            navigation.restore(state)
        fetched, refused = _decoded_blocks(
            (standby.backfill or []) if standby else [], "imu", self.service.limits
        )
        for exc in refused:
            self.service.reject(backfill.backfill_key(keys.imu(ns, dev)), exc)
        after = state.t_device if state is not None else -np.inf
        until = float(live[0].t_device[0]) if live else math.inf
        runs = []
        for block in _in_time_order(fetched):
            kept = _between(block, after, until)
            if kept is not None:
                runs.append(kept)
                after = float(kept.t_device[-1])
        live = [b for b in (_between(block, after) for block in live) if b is not None]
        first = runs[0] if runs else live[0] if live else None
        if standby is not None:
            navigation.hold_fields(
                *self._fields_for_take_up(dev, standby, first.counter[0] if first else None)
            )
        backfilled = 0
        for kept in runs:
            navigation.add_imu(kept, poses=False)
            backfilled += len(kept)
        self.service.count("imu_samples", backfilled)
        if state is not None:
            self.service.count("handovers")
        self.service.count("backfilled_samples", backfilled)
        self.service.count("handover_replayed_samples", sum(len(block) for block in live))
        self.service.log.info(
            "device=%s taken state_from=%s state_t=%s asked=%s backfilled=%d live=%d "
            "first_live_counter=%s",
            dev,
            state.instance if state else None,
            f"{state.t_device:.3f}" if state else None,
            standby.asked if standby else None,
            backfilled,
            sum(len(block) for block in live),
            int(live[0].counter[0]) if live else None,
        )
        return live

    def _fields_for_take_up(
        self, dev: str, standby: Standby, first_counter: int | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The corrected fields a device taken up starts with: those kept live while it was
        taken up, and those fetched from calibration's backfill that did not come live (put
        before this instance's subscription reached calibration), from the counter of the first
        sample this instance runs (``first_counter``; all when None), each counter once;
        counted as ``mag_backfilled``. Counters (m,), fields (m, 3)."""
        counter, values = standby.kept_fields()
        key = keys.mag_corrected(self.service.namespace, dev)
        blocks, refused = _decoded_blocks(standby.field_backfill, "mag", self.service.limits)
        for exc in refused:
            self.service.reject(backfill.backfill_key(key), exc)
        if not blocks:
            return counter, values
        fetched = np.concatenate([block.counter for block in blocks]).astype(np.int64)
        fields = np.concatenate([block.magnetic_field for block in blocks]).astype(np.float64)
        wanted = ~np.isin(fetched, counter)
        if first_counter is not None:
            wanted &= fetched >= first_counter
        fetched, once = np.unique(fetched[wanted], return_index=True)
        self.service.count("mag_backfilled", len(fetched))
        return (
            np.concatenate([counter, fetched]),
            np.concatenate([values, fields[wanted][once]]),
        )

    def _backfill_range(self, dev: str, standby: Standby) -> tuple[int, int] | None | bool:
        """The counters to fetch before the first live sample of ``dev``: from the device time
        of its last state (else NEW_DEVICE_BACKFILL_S back, and at most ``restart_gap_s``),
        converted to counters at the rate the live samples show, with a margin
        (BACKFILL_MARGIN_COUNTS); None when there is nothing to fetch, False while too few
        samples came to tell the rate."""
        times: list[float] = []
        counters: list[int] = []
        for block in standby.live_blocks():
            times.extend(block.t_device.tolist())
            counters.extend(block.counter.tolist())
        if len(times) < 2 or times[-1] <= times[0] or counters[-1] <= counters[0]:
            return False
        counts_per_s = (counters[-1] - counters[0]) / (times[-1] - times[0])
        state = self.states.get(dev)
        gap_s = times[0] - state.t_device if state is not None else NEW_DEVICE_BACKFILL_S
        gap_s = min(gap_s, self.restart_gap_s)
        if gap_s <= 0 or counters[0] <= 0:
            return None
        span = math.ceil(gap_s * counts_per_s) + BACKFILL_MARGIN_COUNTS
        return max(0, counters[0] - span), counters[0] - 1

    def _ask_backfill(self, dev: str, standby: Standby) -> None:
        """Fetch what ``_backfill_range`` says on a thread of its own; the payloads land in
        ``standby.backfill`` (an empty list when nothing is fetched or the source has none),
        and the corrected fields from the same counter up to the last live sample kept in
        ``standby.field_backfill`` (asked at the same time, before ``backfill`` is set)."""
        wanted = self._backfill_range(dev, standby)
        if wanted is False:
            if standby.blocks and time.monotonic() - standby.blocks[0][0] < TAKEOVER_WAIT_S:
                return
            wanted = None
        standby.asked_at = time.monotonic()
        standby.asked = wanted
        if wanted is None or self.service.session is None:
            standby.backfill = []
            return
        ns = self.service.namespace
        last_live = max(int(block.counter[-1]) for block in standby.live_blocks())
        imu = backfill.selector(keys.imu(ns, dev), *wanted)
        fields = backfill.selector(keys.mag_corrected(ns, dev), wanted[0], last_live)
        session = self.service.session

        def fetch() -> None:
            fetched = self._fetch_backfill(session, (fields, imu), dev)
            standby.field_backfill = fetched[0]
            standby.backfill = fetched[1]

        threading.Thread(target=fetch, name=f"backfill:{dev}", daemon=True).start()

    def _fetch_backfill(
        self, session: zenoh.Session, selectors: tuple[str, ...], dev: str
    ) -> list[list[bytes]]:
        """The payloads each backfill query returns (those of every source that answers), the
        queries all sent before any reply is read; a refused reply counted as
        ``backfill_refused``, a failed query logged and its payloads so far kept."""
        asked = []
        for selector in selectors:
            try:
                replies = session.get(
                    selector,
                    timeout=BACKFILL_TIMEOUT_S,
                    consolidation=zenoh.ConsolidationMode.NONE,
                )
            except Exception as exc:
                self.service.log.warning("backfill_failed device=%s selector=%s error=%r",
                                         dev, selector, exc)  # fmt: skip
                replies = ()
            asked.append((selector, replies))
        fetched: list[list[bytes]] = []
        for selector, replies in asked:
            payloads: list[bytes] = []
            try:
                for reply in replies:
                    if reply.ok is not None:
                        payloads.append(bus.sample_bytes(reply.ok))
                    else:
                        self.service.count("backfill_refused")
            except Exception as exc:
                self.service.log.warning("backfill_failed device=%s selector=%s error=%r",
                                         dev, selector, exc)  # fmt: skip
            fetched.append(payloads)
        return fetched

    def _give(self, dev: str) -> None:
        """Stop navigating ``dev`` (another instance owns it now), sending its final state,
        which names the new owner; its samples not navigated yet are left to the new owner
        (which fetches them from the source)."""
        self._pending.pop(dev, None)
        entry = self.devices.pop(dev)
        if entry is None:
            return
        navigation, publisher = entry
        self.service.count("devices_given")
        given_to = self.owner(dev)
        self._publish_state(navigation, given_to)
        self._forget(navigation)
        self.service.drop_publisher(publisher)
        self.service.log.info("device=%s given to=%s", dev, given_to)

    def _forget(self, navigation: DeviceNavigation) -> None:
        """Free the filter slot of a device no longer navigated here."""
        self._by_slot.pop(navigation.slot, None)
        self._devices_changed()
        navigation.release()

    def _publish_state(self, navigation: DeviceNavigation, given_to: str | None = None) -> None:
        state = navigation.state_message(self.instance, given_to)
        if state is None:
            return
        publisher = self._state_publishers.get(navigation.device)
        if publisher is None:
            key = keys.nav_state(self.service.namespace, navigation.device)
            publisher = self._state_publishers[navigation.device] = self.service.publisher(key)
        publisher.put(state)
        self.states[navigation.device] = state

    def _ready_to_take(self, standby: Standby, dev: str) -> bool:
        """Whether a device given to this instance may be taken now: at once when its previous
        owner is gone, else once that owner's final state naming this instance came or
        TAKEOVER_WAIT_S passed."""
        if standby.gained_at is None or standby.previous_owner not in self.instances:
            return True
        state = self.states.get(dev)
        if state is not None and state.instance == standby.previous_owner:
            if state.given_to == self.instance:
                return True
        return time.monotonic() - standby.gained_at >= TAKEOVER_WAIT_S

    def expire_devices(self) -> None:
        """Forget idle devices: their filters, pose publishers and kept payloads."""
        with self._flushing:
            expired = self.devices.expire()
            for _, (navigation, _) in expired:
                self._forget(navigation)
        for name, (_, publisher) in expired:
            self.service.drop_publisher(publisher)
            state_publisher = self._state_publishers.pop(name, None)
            if state_publisher is not None:
                self.service.drop_publisher(state_publisher)
            self.service.count("devices_expired")
            self.service.log.info("device=%s expired idle_s=%.0f", name, self.devices.idle_s)
            with self._membership:
                self._owners.pop(name, None)
            self._reconcile()
        for name, _ in self.standby.expire():
            self.states.pop(name, None)
            with self._membership:
                self._owners.pop(name, None)

    # ingest -------------------------------------------------------------------------------
    def _admit(self, handler: Callable, key: str, block: messages.Message) -> None:
        """Run ``handler`` now when ready, else keep the block for when the kernel is."""
        with self._ingest:
            if not self.ready.is_set():
                self._early.append((handler, key, block))
                self._early_samples += len(block)
                self.service.count("buffered_before_ready", len(block))
                while self._early_samples > READY_BUFFER_SAMPLES:
                    _, _, oldest = self._early.popleft()
                    self._early_samples -= len(oldest)
                    self.service.count("dropped_before_ready", len(oldest))
                return
        handler(key, block)

    def _become_ready(self) -> None:
        """Compile the kernel (or load its cache), then navigate what came meanwhile, in order."""
        started = time.monotonic()
        warm_up(lambda text: self.service.log.warning("%s; samples are kept meanwhile", text))
        warm = Navigator(self.params)
        warm.push_rows(0.0, [0.0, 0.0, 9.8], [0.0, 0.0, 0.0])
        warm.predict_row()
        warm.finish_rows()
        with self._ingest, self._flushing:
            early, self._early = self._early, deque()
            self._early_samples = 0
            for handler, key, block in early:
                try:
                    handler(key, block)
                except (messages.PayloadError, ValueError) as exc:
                    self.service.reject(key, exc)
            self._navigate_pending()
            self.ready.set()
        self.service.settle_heap()
        self.service.log.info(
            "ready kernel_s=%.1f navigated_early_blocks=%d", time.monotonic() - started, len(early)
        )

    def _device_name(self, key: str) -> str:
        parsed = keys.parse_device_key(self.service.namespace, key)
        if parsed is None:
            raise ValueError(f"not a device key: {key}")
        return parsed[0]

    def on_imu_payloads(self, key: str, payloads: list[bytes]) -> None:
        """The imu payloads of one key that came together, oldest first, each within the size
        limit (as ``Service.follow(batched=True)`` hands them over): kept for the next flush
        when the kernel is ready; before, each decoded, checked and kept in arrival order to be
        routed when it is, one that fails rejected on its key."""
        if self.ready.is_set():
            self._arrived.append((key, payloads))
            return
        for payload in payloads:
            try:
                block = messages.decode(payload, "imu")
                check_message(block, self.service.limits)
                self._admit(lambda k, b, p=payload: self._route_imu(k, p, b), key, block)
            except Exception as exc:
                self.service.reject(key, exc)

    def _navigates(self, dev: str, payloads: list[bytes]) -> bool:
        """Whether ``payloads`` of ``dev`` are to be navigated now. A device owned elsewhere
        (its subscription not dropped yet) is given away if it was navigated here, and its
        payloads counted as ``imu_not_owned``. The payloads of a device being taken up are
        kept until its backfill is fetched, then navigated with it (``_take``)."""
        if self.owner(dev) != self.instance:
            if dev in self.devices:
                self._give(dev)
            self.service.count("imu_not_owned", len(payloads))
            return False
        if dev in self.devices:
            return True
        self.devices.admit(dev)
        now = time.monotonic()
        standby, _ = self.standby.get(dev, Standby)
        blocks, refused = _decoded_blocks(payloads, "imu", self.service.limits)
        for exc in refused:
            self.service.reject(keys.imu(self.service.namespace, dev), exc)
        dropped = standby.keep(blocks, now)
        if dropped:
            self.service.count("dropped_while_taking_up", dropped)
        if standby.backfill is None:
            if standby.asked_at is None and self._ready_to_take(standby, dev):
                self._ask_backfill(dev, standby)
            if standby.backfill is None:
                return False
        self._pending.setdefault(dev, []).extend(self._take(dev, self.standby.pop(dev)))
        return False

    def _route_imu(self, key: str, payload: bytes, block: messages.ImuBlock) -> None:
        """A decoded block, queued for its device when this instance navigates it."""
        dev = self._device_name(key)
        if self._navigates(dev, [payload]):
            self._pending.setdefault(dev, []).append(block)

    def _key_device(self, key: str, payloads: int = 1) -> str | None:
        """The device of a key (remembered for the keys of up to OWNER_CACHE_PER_DEVICE times
        ``max_devices`` devices); None, with its ``payloads`` rejected, for a key of no
        device."""
        names = self._key_devices
        dev = names.get(key)
        if dev is None:
            try:
                dev = self._device_name(key)
            except ValueError as exc:
                self.service.reject(key, exc, payloads)
                return None
            if len(names) < OWNER_CACHE_PER_DEVICE * self.service.limits.max_devices:
                names[key] = dev
        return dev

    def _decode_by_device(
        self, by_device: dict[str, tuple[str, list[bytes]]]
    ) -> tuple[bulk_decode.Columns, dict[str, list[ImuItem]]]:
        """The imu payloads of each device (its key and payloads), in one bulk pass in device
        order (common.bulk_decode.decode_each): per device, the rows of each payload read there
        and the decoded block of any other one; one that fails is rejected on its key."""
        entries = [payload for _, payloads in by_device.values() for payload in payloads]
        columns, results = bulk_decode.decode_each(entries, "imu", self.service.limits)
        items: dict[str, list[ImuItem]] = {}
        index = 0
        if columns.all_accepted:
            starts = columns.starts
            for dev, (_, payloads) in by_device.items():
                stop = index + len(payloads)
                items[dev] = list(range(int(starts[index]), int(starts[stop])))
                index = stop
            return columns, items
        for dev, (key, payloads) in by_device.items():
            mine = items[dev] = []
            for result in results[index : index + len(payloads)]:
                if isinstance(result, messages.PayloadError):
                    self.service.reject(key, result)
                elif type(result) is range:
                    mine.extend(result)
                else:
                    mine.append(result)
            index += len(payloads)
        return columns, items

    def _route_arrived(self) -> None:
        """Route the imu payloads that came since the last flush, grouped by device in arrival
        order: those of devices navigated here decoded together (``_decode_by_device``) and
        queued per device; those of a device beyond ``limits.max_devices`` rejected on their
        keys."""
        arrived, self._arrived = self._arrived, []
        if self._step_steady(arrived):
            return
        by_device: dict[str, tuple[str, list[bytes]]] = {}
        for key, payloads in arrived:
            dev = self._key_device(key, len(payloads))
            if dev is None:
                continue
            entry = by_device.get(dev)
            if entry is None:
                by_device[dev] = (key, payloads)
            else:
                by_device[dev] = (key, entry[1] + payloads)
        navigated: dict[str, tuple[str, list[bytes]]] = {}
        for dev, (key, payloads) in by_device.items():
            try:
                if self._navigates(dev, payloads):
                    navigated[dev] = (key, payloads)
            except messages.PayloadError as exc:
                self.service.reject(key, exc, len(payloads))
        if navigated:
            self._columns, items = self._decode_by_device(navigated)
            for dev, mine in items.items():
                self._pending.setdefault(dev, []).extend(mine)

    def _devices_changed(self) -> None:
        """Mark the devices navigated here or their owners as changed (any thread)."""
        self._devices_version = next(self._device_changes)

    def _steady_keys(self) -> dict[str, tuple[str, int]]:
        """The imu key of each device navigated here whose owner is this instance, with its
        name and filter slot; made again after any change of the devices or the owners. A map
        made while another thread changed them is kept under the version it was made from, so
        the next flush makes it again."""
        version = self._devices_version
        cached = self._steady
        if cached is not None and cached[0] == version:
            return cached[1]
        ns = self.service.namespace
        steady = {
            keys.imu(ns, name): (name, navigation.slot)
            for name, (navigation, _) in self.devices.items()
            if self.owner(name) == self.instance and not navigation.holding
        }
        self._steady = (version, steady)
        return steady

    def _step_steady(self, arrived: list[tuple[str, list[bytes]]]) -> bool:
        """Navigate a flush of the usual kind in one pass: each key that of a device in
        ``_steady_keys`` and there once, nothing else waiting, and every payload read in bulk
        (common.bulk_decode.decode_columns); the same rows, slots and poses as the general
        path. False, with nothing done, for any other flush, which ``_route_arrived`` routes."""
        if self._pending or not arrived:
            return False
        steady = self._steady_keys()
        names: list[str] = []
        slots: list[int] = []
        counts: list[int] = []
        payloads: list[bytes] = []
        for key, mine in arrived:
            entry = steady.get(key)
            if entry is None:
                return False
            names.append(entry[0])
            slots.append(entry[1])
            counts.append(len(mine))
            payloads += mine
        if len(set(names)) != len(names):
            return False
        columns = bulk_decode.decode_columns(
            payloads, "imu", self.service.limits.max_block.get("imu", 1)
        )
        if not columns.all_accepted:
            return False
        self.devices.heard(names)
        payload_slots = np.repeat(np.array(slots, dtype=np.int64), counts)
        self._step_rows(columns, None, np.repeat(payload_slots, np.diff(columns.starts)))
        return True

    def _pair_arrived_mag(self) -> None:
        """Hand the corrected fields that came since the last flush to their devices' filters:
        read in one bulk pass (common.bulk_decode.decode_each), the samples read there in one
        bank call; one that fails is rejected on its key."""
        arrived, self._arrived_mag = self._arrived_mag, []
        if not arrived:
            return
        columns, results = bulk_decode.decode_each(
            [payload for _, payloads in arrived for payload in payloads], "mag", self.service.limits
        )
        rows: list[int] = []
        slots: list[int] = []
        now = time.monotonic()
        index = 0
        for key, payloads in arrived:
            mine, index = results[index : index + len(payloads)], index + len(payloads)
            dev = self._key_device(key, len(payloads))
            entry = self.devices.find(dev) if dev is not None else None
            standby = self.standby.find(dev) if entry is None and dev is not None else None
            for result in mine:
                if isinstance(result, messages.PayloadError):
                    self.service.reject(key, result)
                elif entry is None:
                    if standby is not None:
                        self._keep_for_take_up(standby, columns, result, now)
                    else:
                        self.service.count("mag_not_navigated", len(result))
                    continue
                elif type(result) is range:
                    entry[0].last_mag_host = now
                    rows.extend(result)
                    slots.extend([entry[0].slot] * len(result))
                else:
                    entry[0].add_mag(result)
                    self.service.count("mag_samples", len(result))
        if rows:
            index = np.array(rows, dtype=np.int64)
            self.bank.add_fields(
                np.array(slots, dtype=np.int64),
                columns.column("counter")[index],
                columns.contiguous("magnetic_field")[index],
            )
            self.service.count("mag_samples", len(rows))

    def _keep_for_take_up(
        self,
        standby: Standby,
        columns: bulk_decode.Columns | None,
        result: range | messages.MagBlock,
        now: float,
    ) -> None:
        """Keep the fields of one payload (rows of the bulk read, or a decoded block) of a
        device being taken up, for its filter once it is (``_take``)."""
        if type(result) is range:
            assert columns is not None
            index = np.arange(result.start, result.stop, dtype=np.int64)
            counter = columns.column("counter")[index]
            values = columns.contiguous("magnetic_field")[index]
        else:
            counter, values = result.counter, result.magnetic_field
        dropped = standby.keep_fields(
            np.asarray(counter), np.asarray(values, dtype=np.float64), now
        )
        if dropped:
            self.service.count("mag_dropped_while_taking_up", dropped)
        self.service.count("mag_kept_for_take_up", len(counter))

    def flush_imu(self) -> None:
        """Navigate the payloads that came since the last flush (what the imu subscription took
        off its channels in a round): the corrected fields that came meanwhile first, then every
        device's samples in one step of the filter bank, with the poses and states due. The
        fields are taken here, on the thread that pairs them, rather than by a thread of their
        own contending for the GIL while a pose is put."""
        with self._flushing:
            self._pair_arrived_mag()
            self._route_arrived()
            self._navigate_pending()

    def _navigate_pending(self) -> None:
        """Navigate what waits: the rows of the flush's bulk decode of every device in one
        filter-bank step, a device's decoded blocks (the few not read in bulk, and those of a
        device taken up) in one step of their own (``_navigate_blocks``), or one by one while
        fields held at its take-up wait for them."""
        pending, self._pending = self._pending, {}
        columns, self._columns = self._columns, None
        rows: list[int] = []
        slots: list[int] = []
        for dev, items in pending.items():
            navigation = self._entry(dev)[0]
            if (
                columns is not None
                and not navigation.holding
                and all(type(item) is int for item in items)
            ):
                rows.extend(items)
                slots.extend([navigation.slot] * len(items))
                continue
            blocks = _blocks_of_items(columns, items)
            if (
                len(blocks) > 1
                and not navigation.holding
                and self._navigate_blocks(navigation, blocks)
            ):
                continue
            for block in blocks:
                try:
                    self._navigate(dev, block.t_device, block.acc, block.gyr, block.counter)
                except (messages.PayloadError, ValueError) as exc:
                    self.service.reject(keys.imu(self.service.namespace, dev), exc)
        if rows:
            self._step_rows(columns, rows, np.array(slots, dtype=np.int64))

    def _navigate_blocks(
        self, navigation: DeviceNavigation, blocks: list[messages.ImuBlock]
    ) -> bool:
        """One device's messages ``blocks`` (in order) in one filter-bank step, a pose due only
        after a message's last sample: what giving them one by one gives (FilterBank.step
        ``ends``), in one compiled call instead of one per message (a device taken up under
        load brings hundreds). False, with nothing run, when their columns do not join."""
        try:
            t = np.concatenate([block.t_device for block in blocks]).astype(np.float64)
            acc = np.ascontiguousarray(np.concatenate([block.acc for block in blocks]), float)
            gyr = np.ascontiguousarray(np.concatenate([block.gyr for block in blocks]), float)
            counter = np.concatenate([block.counter for block in blocks]).astype(np.int64)
        except (TypeError, ValueError):
            return False
        if acc.shape != (len(t), 3) or gyr.shape != (len(t), 3) or len(counter) != len(t):
            return False
        ends = np.zeros(len(t), dtype=np.bool_)
        ends[np.cumsum([len(block) for block in blocks]) - 1] = True
        poses, pose_slots, restarts = self.bank.step(
            np.full(len(t), navigation.slot, dtype=np.int64), t, acc, gyr, counter, ends=ends
        )
        self.service.count("imu_samples", len(t))
        self._published(poses, pose_slots, restarts)
        return True

    def _step_rows(
        self, columns: bulk_decode.Columns, rows: list[int] | None, slots: np.ndarray
    ) -> None:
        """Step the bank over ``rows`` of the bulk decode ``columns`` (every row when None; a
        device's in order), each for the filter in ``slots`` (int64), a pose due only after a
        payload's last sample; publish the poses and states due."""
        samples = [columns.contiguous(name) for name in ("t_device", "acc", "gyr", "counter")]
        ends = columns.ends
        if rows is not None:
            index = np.array(rows, dtype=np.int64)
            if not (len(index) == len(samples[0]) and bool(np.all(np.diff(index) == 1))):
                samples = [column[index] for column in samples]
                ends = ends[index]
        t, acc, gyr, counter = samples
        poses, pose_slots, restarts = self.bank.step(
            slots, t, acc, gyr, counter.astype(np.int64, copy=False), ends=ends
        )
        self.service.count("imu_samples", len(t))
        self._published(poses, pose_slots, restarts)

    def _entry(self, dev: str) -> tuple[DeviceNavigation, Publisher]:
        """The filter and pose publisher of ``dev``, taken up (``_take``) when it has none."""
        entry = self.devices.find(dev)
        if entry is None:
            self._take(dev, self.standby.pop(dev))
            entry = self.devices.find(dev)
        return entry

    def _published(self, poses: np.ndarray, pose_slots: np.ndarray, restarts: int) -> None:
        """Put the pose rows due (their filters' slots ``pose_slots``), then count the restarts
        and publish the states due (the bank's events)."""
        if len(poses):
            t_host, now = time.time(), time.monotonic()
            by_slot = self._by_slot
            for row, slot in zip(poses, pose_slots.tolist(), strict=True):
                device, publisher = by_slot[slot]
                publisher.put(device.pose_payload(row, t_host, now))
            self.service.count("poses", len(poses))
        if restarts:
            self.service.count("filter_restarts", restarts)
        for slot, events in self.bank.take_events():
            entry = self._by_slot.get(slot)
            if entry is None:
                continue
            if events & EVENT_RESTARTED:
                self.service.log.warning("device=%s filter_restart gap", entry[0].device)
            if events & EVENT_STATE_DUE:
                self._publish_state(entry[0])

    def on_imu(self, key: str, block: messages.ImuBlock) -> None:
        """Run the block through its device's filter; publish the pose and state that are due."""
        self._navigate(self._device_name(key), block.t_device, block.acc, block.gyr, block.counter)

    def _navigate(
        self, dev: str, t: np.ndarray, acc: np.ndarray, gyr: np.ndarray, counter: np.ndarray
    ) -> None:
        device, _ = self._entry(dev)
        holding = device.holding
        rows, restarts = device.run(t, acc, gyr, counter)
        if holding and not device.holding:
            self._devices_changed()
        self.service.count("imu_samples", len(t))
        self._published(rows, np.full(len(rows), device.slot, dtype=np.int64), restarts)

    def on_mag_payloads(self, key: str, payloads: list[bytes]) -> None:
        """The corrected magnetometer payloads of one key that came together, oldest first,
        each within the size limit: kept for pairing at the next flush when this instance
        navigates their device, else dropped undecoded; before the kernel is ready, each
        decoded and kept in arrival order, one that fails rejected on its key."""
        if self.ready.is_set():
            dev = self._key_device(key, len(payloads))
            if dev is not None and self.owner(dev) == self.instance:
                self._arrived_mag.append((key, payloads))
            elif dev is not None:
                self.service.count("mag_not_owned", len(payloads))
            return
        for payload in payloads:
            try:
                block = messages.decode(payload, "mag")
                check_message(block, self.service.limits)
                self._admit(self.on_mag, key, block)
            except Exception as exc:
                self.service.reject(key, exc)

    def on_mag(self, key: str, block: messages.MagBlock) -> None:
        """Hand the corrected samples to their device's filter, or keep them for it while the
        device is being taken up (samples kept before the kernel was ready come this way)."""
        dev = self._device_name(key)
        entry = self.devices.find(dev)
        if entry is None:
            standby = self.standby.find(dev)
            if standby is not None:
                self._keep_for_take_up(standby, None, block, time.monotonic())
            else:
                self.service.count("mag_not_navigated", len(block))
            return
        entry[0].add_mag(block)
        self.service.count("mag_samples", len(block))

    def on_state(self, key: str, state: messages.NavState) -> None:
        """Keep the latest filter state of every device, for a hand-over."""
        if state.device != self._device_name(key):
            raise messages.PayloadError(f"state of {state.device!r} on {key}")
        if state.instance == self.instance:
            return
        try:
            carried_counters(state.counters)
        except ValueError as exc:
            raise messages.PayloadError(f"state of {state.device}: {exc}") from None
        if state.device in self.states or len(self.states) < self.service.limits.max_devices:
            self.states[state.device] = state

    def details(self) -> dict[str, Any]:
        """Readiness, the live instances, and each owned device's filter status."""
        return {
            "ready": self.ready.is_set(),
            "params": dataclasses.asdict(self.params),
            "instances": sorted(self.instances),
            "standby_devices": len(self.standby),
            "present_devices": len(self.present),
            "present_ignored": self._presence.ignored if self._presence is not None else 0,
            "followed_devices": len(self._followed),
            "devices": {name: d.details() for name, (d, _) in self.devices.items()},
        }

    def run(self) -> int:
        """Subscribe, watch the other instances, and serve until SIGINT or SIGTERM. Alone, the
        instance takes the devices at once and compiles the kernel meanwhile (their samples are
        kept); when others navigate, it loads the kernel first and only then follows devices and
        declares itself, so no device moves to it before it can navigate it."""
        ns = self.service.namespace
        self.service.add_details(self.details)
        self.service.start(announce=False)
        try:
            self.service.add_periodic(self.expire_devices)
            assert self.service.session is not None
            # remote only: this session puts no state but this instance's own (on_state drops them)
            self.service.subscribe(
                keys.all_devices(ns, "nav/state"), self.on_state, kind="nav_state",
                remote_only=True,
            )  # fmt: skip
            watcher = LiveInstances(
                self.service.session, ns, SERVICE, self.instance, self.set_instances
            )
            watcher.start()
            if self.instances - {self.instance}:
                self._become_ready()
            self._group = self.service.subscriber_group(
                flush=self.flush_imu,
                prepare=self._follow_owned,
                name="sub:devices",
                min_round_s=ROUND_S,
            )
            present = self._presence = PresentDevices(
                self.service.session, ns, self.set_present, self.service.limits.max_devices
            )
            present.start()
            self.service.announce()
            if not self.ready.is_set():
                threading.Thread(
                    target=self._become_ready, name="kernel-ready", daemon=True
                ).start()
            self.service.wait()
            present.close()
            watcher.close()
        finally:
            self.service.close()
        return 0
