"""Subscribing device by device on real loopback sessions: a SubscriberGroup reads many keys on
one thread, imu sources declare their devices' presence tokens, PresentDevices follows them,
and the fleet emulator answers backfill queries as acquisition does."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import wait_until

from common import backfill, bus, keys, messages
from services.acquisition.emulator.fleet import FleetWalk, publish_fleet
from services.membership import PresentDevices
from services.runtime import Service

NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE
"""Backfill replies share one key: the default consolidation would keep only the latest."""


def ask_backfill(session: zenoh.Session, key: str, parameters: str, timeout: float = 5.0) -> list:
    """The replies of the backfill queryable of ``key`` to ``parameters``."""
    selector = f"{backfill.backfill_key(key)}?{parameters}"
    return list(session.get(selector, timeout=timeout, consolidation=NO_CONSOLIDATION))


def imu_replies(replies: list) -> list[messages.ImuBlock]:
    return [messages.decode(r.ok.payload.to_bytes(), "imu") for r in replies if r.ok]


def open_session(endpoint: str) -> zenoh.Session:
    return zenoh.open(bus.make_config(connect=[endpoint]))


class Seen:
    """What a group's handlers and flush saw, and on which threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []
        self.threads: set[str] = set()
        self.flushes = 0
        self.errors: list[tuple[str, str]] = []

    def handler(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if payload == b"raise":
            raise ValueError("a handler that fails")
        with self.lock:
            self.samples.append((str(sample.key_expr), payload))
            self.threads.add(threading.current_thread().name)

    def on_error(self, sample: zenoh.Sample, exc: BaseException) -> None:
        with self.lock:
            self.errors.append((str(sample.key_expr), str(exc)))

    def flush(self) -> None:
        with self.lock:
            self.flushes += 1

    def payloads(self, key: str) -> list[bytes]:
        with self.lock:
            return [p for k, p in self.samples if k == key]


def test_a_group_reads_only_the_keys_it_follows_on_one_thread_and_flushes_after_rounds(
    router_endpoint,
):
    seen = Seen()
    with open_session(router_endpoint) as reader, open_session(router_endpoint) as writer:
        group = bus.SubscriberGroup(reader, seen.flush, name="group-under-test")
        try:
            for dev in ("a", "b"):
                assert group.add(f"t/{dev}", seen.handler, zenoh.handlers.FifoChannel(64),
                                 seen.on_error)  # fmt: skip
            assert not group.add("t/a", seen.handler, zenoh.handlers.FifoChannel(64))
            assert group.keys == {"t/a", "t/b"}
            publishers = {
                dev: writer.declare_publisher(
                    f"t/{dev}", congestion_control=zenoh.CongestionControl.BLOCK
                )
                for dev in ("a", "b", "c")
            }
            assert wait_until(
                lambda: (
                    publishers["a"].matching_status.matching
                    and publishers["b"].matching_status.matching
                ),
                10,
            )
            for i in range(50):
                for dev, publisher in publishers.items():
                    publisher.put(f"{dev}{i}".encode())
            publishers["a"].put(b"raise")
            assert wait_until(lambda: len(seen.payloads("t/b")) == 50 and seen.errors, 10)
            assert seen.payloads("t/a") == [f"a{i}".encode() for i in range(50)]
            assert seen.payloads("t/c") == []
            assert seen.threads == {"group-under-test"}
            assert seen.errors == [("t/a", "a handler that fails")]
            assert 1 <= seen.flushes <= 101
            assert group.discard("t/a") and not group.discard("t/a")
            assert group.keys == {"t/b"}
            for i in range(50, 60):
                for dev in ("a", "b"):
                    publishers[dev].put(f"{dev}{i}".encode())
            assert wait_until(lambda: len(seen.payloads("t/b")) == 60, 10)
            time.sleep(0.2)
            assert len(seen.payloads("t/a")) == 50
        finally:
            group.close()
        assert group.keys == set()
        assert not group.add("t/d", seen.handler, zenoh.handlers.FifoChannel(4))


def test_a_group_takes_a_backlog_in_rounds_of_at_most_max_batch_and_loses_none(router_endpoint):
    """A channel holding more than ``max_batch`` samples is taken over several rounds, each
    sample handled once and in order (the round used to take one sample more than it handled,
    and drop it, whenever a backlog exceeded ``max_batch``)."""
    seen = Seen()
    rounds: list[int] = []
    slow = threading.Event()

    def handler(sample: zenoh.Sample) -> None:
        if not slow.is_set():
            slow.set()
            time.sleep(0.3)  # the channel fills behind the first sample
        seen.handler(sample)

    def flush() -> None:
        rounds.append(len(seen.payloads("t/backlog")))

    with open_session(router_endpoint) as reader, open_session(router_endpoint) as writer:
        group = bus.SubscriberGroup(reader, flush, name="batched", max_batch=3)
        try:
            group.add("t/backlog", handler, zenoh.handlers.FifoChannel(256), seen.on_error)
            publisher = writer.declare_publisher(
                "t/backlog", congestion_control=zenoh.CongestionControl.BLOCK
            )
            assert wait_until(lambda: publisher.matching_status.matching, 10)
            for i in range(40):
                publisher.put(str(i).encode())
            assert wait_until(lambda: len(seen.payloads("t/backlog")) >= 40, 10)
            time.sleep(0.1)
        finally:
            group.close()
    assert seen.payloads("t/backlog") == [str(i).encode() for i in range(40)]
    assert max(b - a for a, b in zip([0, *rounds], rounds, strict=False)) <= 3
    assert len(rounds) >= 14


def test_a_batched_member_takes_each_rounds_samples_of_its_key_in_one_call(router_endpoint):
    """A member added with ``batched`` is handed the samples of its key that waited in a round
    as one list, oldest first, at most ``max_batch`` of them, beside a per-sample member on the
    same thread; when its handler raises, ``on_error`` gets the list's first sample, and the
    rounds after carry on."""
    seen = Seen()
    lists: list[list[bytes]] = []
    held = threading.Event()

    def batch(samples: list[zenoh.Sample]) -> None:
        payloads = [sample.payload.to_bytes() for sample in samples]
        if not held.is_set():
            held.set()
            time.sleep(0.3)  # the channel fills behind the first list
        if b"raise" in payloads:
            raise ValueError("a batch that fails")
        lists.append(payloads)

    with open_session(router_endpoint) as reader, open_session(router_endpoint) as writer:
        group = bus.SubscriberGroup(reader, seen.flush, name="lists", max_batch=5)
        try:
            assert group.add("t/many", batch, zenoh.handlers.FifoChannel(256), seen.on_error,
                             batched=True)  # fmt: skip
            group.add("t/one", seen.handler, zenoh.handlers.FifoChannel(256), seen.on_error)
            publishers = {
                key: writer.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                for key in ("t/many", "t/one")
            }
            assert wait_until(
                lambda: all(p.matching_status.matching for p in publishers.values()), 10
            )
            for i in range(30):
                publishers["t/many"].put(str(i).encode())
                publishers["t/one"].put(str(i).encode())
            assert wait_until(lambda: sum(map(len, lists)) == 30, 10), lists
            publishers["t/many"].put(b"raise")
            assert wait_until(lambda: seen.errors, 10)
            publishers["t/many"].put(b"after")
            assert wait_until(lambda: lists[-1] == [b"after"], 10), lists
        finally:
            group.close()
    taken = [payload for payloads in lists[:-1] for payload in payloads]
    assert taken == [str(i).encode() for i in range(30)]
    assert max(map(len, lists)) == 5 and len(lists) < 30
    assert seen.errors == [("t/many", "a batch that fails")]
    assert seen.payloads("t/one") == [str(i).encode() for i in range(30)]
    assert seen.threads == {"lists"}


def test_a_group_with_a_shortest_round_flushes_no_more_often_and_loses_none(router_endpoint):
    """With ``min_round_s`` a round that took samples is followed by the next no sooner than
    that after its start: a stream of a sample a millisecond is flushed in rounds of many
    samples, no two flushes closer than the shortest round, every sample handled in order."""
    seen = Seen()
    flushed: list[float] = []

    def flush() -> None:
        flushed.append(time.monotonic())

    with open_session(router_endpoint) as reader, open_session(router_endpoint) as writer:
        group = bus.SubscriberGroup(reader, flush, name="paced", min_round_s=0.05)
        try:
            group.add("t/paced", seen.handler, zenoh.handlers.FifoChannel(1024), seen.on_error)
            publisher = writer.declare_publisher(
                "t/paced", congestion_control=zenoh.CongestionControl.BLOCK
            )
            assert wait_until(lambda: publisher.matching_status.matching, 10)
            started = time.monotonic()
            for i in range(300):
                publisher.put(str(i).encode())
                time.sleep(0.001)
            assert wait_until(lambda: len(seen.payloads("t/paced")) == 300, 10)
            elapsed = time.monotonic() - started
        finally:
            group.close()
    assert seen.payloads("t/paced") == [str(i).encode() for i in range(300)]
    gaps = np.diff(flushed)
    assert len(flushed) <= elapsed / 0.05 + 2, (len(flushed), elapsed)
    assert gaps.min() >= 0.05 - 0.002, gaps.min()


def test_a_group_runs_prepare_before_each_round_on_its_own_thread(router_endpoint):
    """``prepare`` may add keys (as navigation does when it gains a device); an idle group
    runs it at once when woken."""
    seen = Seen()
    wanted: list[str] = []
    prepared_on: set[str] = set()
    with open_session(router_endpoint) as reader, open_session(router_endpoint) as writer:
        group: bus.SubscriberGroup | None = None

        def prepare() -> None:
            prepared_on.add(threading.current_thread().name)
            for key in wanted:
                if group is not None and key not in group.keys:
                    group.add(key, seen.handler, zenoh.handlers.FifoChannel(16))

        group = bus.SubscriberGroup(reader, seen.flush, prepare, name="prepared")
        try:
            wanted.append("t/late")
            group.wake()
            assert wait_until(lambda: group.keys == {"t/late"}, 5)
            publisher = writer.declare_publisher("t/late")
            assert wait_until(lambda: publisher.matching_status.matching, 10)
            publisher.put(b"x")
            assert wait_until(lambda: seen.payloads("t/late") == [b"x"], 5)
        finally:
            group.close()
    assert prepared_on == {"prepared"}


def present_devices(session: zenoh.Session, most: int = 8) -> tuple[PresentDevices, list]:
    changes: list[set[str]] = []
    watch = PresentDevices(session, "magstep", changes.append, most)
    watch.start()
    return watch, changes


def test_an_imu_publisher_declares_its_device_present_for_as_long_as_it_lasts(router_endpoint):
    with open_session(router_endpoint) as watcher_session:
        watch, _ = present_devices(watcher_session)
        try:
            service = Service("acquisition", bus.BusSettings(connect=(router_endpoint,)),
                              instance="presence-test")  # fmt: skip
            with service:
                imu = service.publisher(keys.imu("magstep", "dev1"))
                service.publisher(keys.mag_raw("magstep", "dev1"))
                service.publisher(keys.imu("elsewhere", "dev9"))
                assert wait_until(lambda: watch.names == {"dev1"}, 10), watch.names
                service.drop_publisher(imu)
                assert wait_until(lambda: watch.names == set(), 10), watch.names
                service.publisher(keys.imu("magstep", "dev2"))
                assert wait_until(lambda: watch.names == {"dev2"}, 10), watch.names
            assert wait_until(lambda: watch.names == set(), 10), watch.names
        finally:
            watch.close()
        assert bus.declare_presence(watcher_session, keys.mag_raw("magstep", "dev1")) is None


def test_present_devices_keeps_at_most_its_limit_and_counts_the_others(router_endpoint):
    with open_session(router_endpoint) as source, open_session(router_endpoint) as other:
        tokens = [bus.declare_presence(source, keys.imu("magstep", f"d{k}")) for k in range(3)]
        assert all(token is not None for token in tokens)
        time.sleep(0.3)
        watch, changes = present_devices(other, most=2)
        try:
            assert len(watch.names) == 2 and watch.names < {"d0", "d1", "d2"}
            assert watch.ignored >= 1
            gone = sorted(watch.names)[0]
            tokens[int(gone[1:])].undeclare()
            assert wait_until(lambda: gone not in watch.names, 10), watch.names
            assert changes[-1] == watch.names
        finally:
            watch.close()


def test_the_fleet_answers_backfill_with_what_it_sent_as_it_sent_it(router_endpoint):
    fleet = FleetWalk(2, 2.0, 100.0)
    with open_session(router_endpoint) as source, open_session(router_endpoint) as asker:
        watch, _ = present_devices(asker)
        sent: list[np.ndarray] = []
        stop = threading.Event()
        thread = threading.Thread(
            target=lambda: sent.append(publish_fleet(source, fleet, "magstep", stop=stop.is_set))
        )
        thread.start()
        try:
            assert wait_until(lambda: watch.names == set(fleet.names), 10), watch.names
            time.sleep(0.6)
            key = keys.imu("magstep", fleet.names[1])
            blocks = imu_replies(ask_backfill(asker, key, backfill.range_parameters(10, 19)))
            assert [b.counter.tolist() for b in blocks] == [[c] for c in range(10, 20)]
            assert all(b.device == fleet.names[1] for b in blocks)
            np.testing.assert_array_equal(
                np.concatenate([b.t_device for b in blocks]), fleet.data[1].t[10:20]
            )
            beyond = ask_backfill(asker, key, backfill.range_parameters(150, 10_000))
            assert not any(r.ok for r in beyond)  # not sent yet
            errors = {
                (key, "from=3"): "needs from= and to=",
                (key, "from=9;to=2"): "range is empty",
                (keys.imu("magstep", "not-in-fleet"), "from=0;to=5"): "no such device",
            }
            for (asked, parameters), reason in errors.items():
                (reply,) = ask_backfill(asker, asked, parameters)
                assert reply.ok is None and reason in reply.err.payload.to_bytes().decode()
        finally:
            stop.set()
            thread.join(10)
            watch.close()
        assert sent


@pytest.mark.parametrize(("block", "wanted", "ends"), [(4, (5, 9), [7, 11]), (3, (0, 2), [2])])
def test_the_fleet_answers_backfill_in_the_blocks_it_sent(router_endpoint, block, wanted, ends):
    fleet = FleetWalk(1, 1.0, 100.0)
    with open_session(router_endpoint) as source, open_session(router_endpoint) as asker:
        publish_fleet(source, fleet, "magstep", samples=40, block=block)
        # the queryable went with the publisher: a fleet that stopped answers nothing
        key = keys.imu("magstep", fleet.names[0])
        assert not ask_backfill(asker, key, backfill.range_parameters(*wanted), timeout=1)
        thread = threading.Thread(
            target=lambda: publish_fleet(source, fleet, "magstep", samples=40, block=block)
        )
        thread.start()
        try:
            time.sleep(0.3)
            blocks = imu_replies(ask_backfill(asker, key, backfill.range_parameters(*wanted)))
        finally:
            thread.join(10)
        assert [int(b.counter[-1]) for b in blocks] == ends
        assert all(len(b) == block for b in blocks)


def test_a_late_fleet_puts_the_samples_due_as_one_block_and_backfills_it_as_sent(
    router_endpoint,
):
    """A publisher that wakes 60 ms late (at 400 Hz) puts each device's samples due by then
    as one message, as acquisition sends what one serial read gave it, at most CATCH_UP_S of
    them (4 samples, so a pose still comes every 10 ms): every sample arrives once and in
    order, the backlog in blocks, each mag sample still alone; the backfill answers the
    blocks as they were sent."""
    from common.limits import CATCH_UP_S

    fleet = FleetWalk(2, 1.0, 400.0)
    got: dict[str, list[messages.ImuBlock]] = {name: [] for name in fleet.names}
    mags: list[int] = []
    stalls = iter([False] * 10 + [True])

    def stop() -> bool:
        if next(stalls, False):
            time.sleep(0.06)
        return False

    def on_imu(sample: zenoh.Sample) -> None:
        block = messages.decode(sample.payload.to_bytes(), "imu")
        got[block.device].append(block)

    def on_mag(sample: zenoh.Sample) -> None:
        block = messages.decode(sample.payload.to_bytes(), "mag")
        if block.device == fleet.names[0]:
            mags.extend(block.counter.tolist())

    with (
        open_session(router_endpoint) as source,
        open_session(router_endpoint) as reader,
        open_session(router_endpoint) as asker,
    ):
        reader.declare_subscriber("magstep/dev/*/imu", on_imu)
        reader.declare_subscriber("magstep/dev/*/mag/raw", on_mag)
        time.sleep(0.5)
        result: list[np.ndarray] = []
        thread = threading.Thread(
            target=lambda: result.append(publish_fleet(source, fleet, "magstep", stop=stop))
        )
        thread.start()
        try:
            assert wait_until(lambda: sum(map(len, got[fleet.names[1]])) >= 100, 10)
            key = keys.imu("magstep", fleet.names[0])
            replies = imu_replies(ask_backfill(asker, key, backfill.range_parameters(0, 40)))
        finally:
            thread.join(10)
    for name in fleet.names:
        counters = np.concatenate([b.counter for b in got[name]])
        np.testing.assert_array_equal(counters, np.arange(len(counters)))
        assert len(counters) == fleet.samples
        assert max(len(b) for b in got[name]) == int(400.0 * CATCH_UP_S)
        assert sum(len(b) > 1 for b in got[name]) >= 5
    assert mags == list(range(0, fleet.samples, fleet.mag_every))
    sent_blocks = [b for b in got[fleet.names[0]] if b.counter[0] <= 40]
    assert [b.counter.tolist() for b in replies] == [b.counter.tolist() for b in sent_blocks]
    sent = result[0]
    assert np.all(np.isfinite(sent))
    assert len(np.unique(sent[0])) == len(got[fleet.names[0]])
