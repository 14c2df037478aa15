"""The pure parts of recovering lost samples (common/backfill.py) and of telling why a session
would not open (common/bus.py), and the acquisition's backfill queryable answering a real query."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh
from conftest import free_port, wait_until

from common import backfill, bus, messages
from services.runtime import Service


@pytest.fixture(autouse=True)
def _keep_log_formatters():
    """A started Service puts its formatter on the root handlers: restore them afterwards."""
    import logging

    handlers = list(logging.getLogger().handlers)
    saved = [(h, h.formatter) for h in handlers]
    yield
    for handler, formatter in saved:
        handler.setFormatter(formatter)


def test_ring_keeps_the_newest_samples_within_its_capacity():
    ring = backfill.CounterRing(capacity_samples=10)
    for first in range(0, 20, 2):
        ring.add([first, first + 1], f"{first}".encode())
    assert len(ring) == 10
    assert ring.span() == (10, 19)
    assert ring.evicted_samples == 10
    assert ring.between(13, 15) == [b"12", b"14"]
    assert ring.between(0, 9) == []


def test_ring_forgets_the_old_run_when_the_counter_goes_back():
    ring = backfill.CounterRing(capacity_samples=100)
    ring.add(np.arange(50, 60), b"old")
    ring.add([3], b"new")
    assert ring.span() == (3, 3)
    assert ring.between(0, 100) == [b"new"]


def test_ring_refuses_a_capacity_below_one():
    with pytest.raises(ValueError, match="at least 1"):
        backfill.CounterRing(0)


def test_ledger_opens_ranges_for_gaps_and_fill_closes_them():
    ledger = backfill.GapLedger()
    assert ledger.observe([1, 2, 3]) == []
    assert ledger.observe([7, 8]) == [(4, 6)]
    assert ledger.observe([8, 12]) == [(9, 11)]
    assert ledger.missing == 6
    assert ledger.fill([5, 5, 10, 40]) == 2
    assert ledger.ranges() == [(4, 4), (6, 6), (9, 9), (11, 11)]
    assert ledger.fill([4, 6, 9, 11]) == 4
    assert ledger.missing == 0 and ledger.filled == 6 and ledger.opened == 6


def test_ledger_takes_counter_arrays_as_it_takes_lists():
    """An array that goes on by the learnt stride only moves the last counter; any other array
    opens the ranges its list would."""
    arrays, lists = backfill.GapLedger(), backfill.GapLedger()
    for block in ([0, 4, 8], [12, 16], [20, 24, 28], [40, 44], [36], [48]):
        assert arrays.observe(np.array(block)) == lists.observe(block)
        assert (arrays.last, arrays.stride.value) == (lists.last, lists.stride.value)
        assert arrays.ranges() == lists.ranges() and arrays.opened == lists.opened
    assert arrays.ranges() == [(37, 47)] and arrays.forgotten == 2


def test_ledger_of_a_stream_on_every_fourth_counter_opens_ranges_for_its_own_samples_only():
    ledger = backfill.GapLedger()
    assert ledger.observe([0]) == []
    assert ledger.observe([4]) == [(1, 3)]
    assert ledger.observe([8]) == []
    assert ledger.stride.value == 4 and ledger.missing == 0 and ledger.opened == 0
    assert ledger.observe([20, 24]) == [(12, 16)]
    assert ledger.missing == 2 and ledger.opened == 2
    assert ledger.fill([13, 14, 16]) == 1
    assert ledger.ranges() == [(12, 12)]
    assert ledger.fill([12]) == 1 and ledger.missing == 0
    ledger.observe([2, 3])
    assert ledger.stride.value == 1


def test_ledger_asks_each_range_at_most_max_attempts_times():
    ledger = backfill.GapLedger()
    ledger.observe([1, 5])
    assert ledger.due(2) == [(2, 4)]
    assert ledger.due(2) == [(2, 4)]
    assert ledger.due(2) == []
    assert ledger.ranges() == [(2, 4)]


def test_ledger_forgets_open_ranges_when_the_device_restarts():
    ledger = backfill.GapLedger()
    ledger.observe([10, 20])
    ledger.observe([0, 1])
    assert ledger.missing == 0 and ledger.forgotten == 9


@pytest.mark.parametrize(
    ("parameters", "reason"),
    [({}, "missing"), ({"from": "1"}, "missing"), ({"from": "a", "to": "2"}, "integers"),
     ({"from": "5", "to": "2"}, "empty")],
)  # fmt: skip
def test_a_bad_backfill_range_is_refused_saying_why(parameters, reason):
    with pytest.raises(ValueError, match=reason):
        backfill.parse_range(parameters)


def test_backfill_keys_round_trip():
    key = "magstep/dev/left/mag/raw"
    assert backfill.stream_of_backfill(backfill.backfill_key(key)) == key
    assert backfill.stream_of_backfill(key) is None
    assert backfill.is_recoverable(key) and not backfill.is_recoverable("magstep/dev/left/pose")


@pytest.mark.parametrize(
    ("probe", "kind"),
    [(("refused", None, False, "acquisition"), bus.ROUTER_UNREACHABLE),
     ((None, "certificate verify failed", False, None), bus.TLS_FAILED),
     ((None, None, True, "acquisition"), bus.TLS_FAILED),
     ((None, None, False, None), bus.AUTH_REFUSED),
     ((None, None, False, "reader"), bus.AUTH_REFUSED)],
)  # fmt: skip
def test_open_failures_are_classified_from_what_the_probe_found(probe, kind):
    found, advice = bus.classify_open_failure(*probe)
    assert found == kind and advice


@pytest.mark.parametrize(
    ("connect", "listen", "local"),
    [(["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:0"], True),
     (["tls/localhost:7447"], [], True),
     (["tcp/[::1]:7447"], [], True),
     (["tcp/10.0.0.5:7447"], ["tcp/127.0.0.1:0"], False),
     (["tls/router.site.example:7447"], [], False)],
)  # fmt: skip
def test_publishers_block_only_when_every_endpoint_is_on_loopback(connect, listen, local):
    conf = bus.make_config(mode="client" if not listen else "peer", listen=listen, connect=connect)
    assert bus.is_loopback_only(conf) is local
    expected = zenoh.CongestionControl.BLOCK if local else zenoh.CongestionControl.DROP
    assert bus.congestion_for("magstep/dev/a/imu", bus.is_loopback_only(conf)) == expected
    assert bus.congestion_for("magstep/status/x/y", local) == zenoh.CongestionControl.DROP


def test_a_closed_port_is_told_as_router_unreachable():
    conf = bus.make_config(mode="client", connect=[f"tcp/127.0.0.1:{free_port()}"])
    with pytest.raises(bus.BusUnavailable) as caught:
        bus.open_session(conf)
    assert caught.value.kind == bus.ROUTER_UNREACHABLE
    assert "router unreachable" in str(caught.value)


def imu(counters: list[int]) -> messages.ImuBlock:
    n = len(counters)
    return messages.ImuBlock(
        device="d1", t_device=np.asarray(counters, float) / 100, counter=np.asarray(counters),
        t_host=np.full(n, time.time()), acc=np.zeros((n, 3)), gyr=np.zeros((n, 3)),
    )  # fmt: skip


def test_a_service_publisher_answers_backfill_queries_from_its_ring_and_counts_unmatched_puts():
    port = free_port()
    router_conf = bus.make_config(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    conf = bus.make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    with zenoh.open(router_conf), Service("acquisition", config=conf, instance="t") as service:
        pub = service.publisher("magstep/dev/d1/imu", ring_samples=50)
        for c in range(100):
            pub.put(imu([c]))
        assert service.counters()["unmatched"] == 100
        with zenoh.open(conf) as asker:
            replies = list(
                asker.get(
                    "magstep/dev/d1/imu/backfill?from=60;to=64",
                    timeout=5.0,
                    consolidation=zenoh.ConsolidationMode.NONE,
                )
            )
            got = [
                int(messages.decode(bus.sample_bytes(r.ok), "imu").counter[0])
                for r in replies
                if r.ok is not None
            ]
            assert got == [60, 61, 62, 63, 64]
            old = [r for r in asker.get("magstep/dev/d1/imu/backfill?from=0;to=10", timeout=5.0)]
            assert not [r for r in old if r.ok is not None]
            bad = list(asker.get("magstep/dev/d1/imu/backfill?from=x;to=1", timeout=5.0))
            assert bad and bad[0].err is not None
            assert b"integers" in bad[0].err.payload.to_bytes()
            sub = asker.declare_subscriber("magstep/dev/*/imu")
            assert wait_until(lambda: pub.matching, 10)
            pub.put(imu([100]))
            sub.undeclare()
        assert service.counters()["unmatched"] == 100
        assert service.counters()["published"] == 101


def loopback_router_and_client() -> tuple[zenoh.Config, zenoh.Config]:
    """A router on a free loopback port and a client config that connects to it."""
    port = free_port()
    router_conf = bus.make_config(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    return router_conf, bus.make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"])


def small_chunk_writer(folder):
    """A recording writer whose chunks close every 0.5 s and that never rotates."""
    from services.recorder import rotation

    return rotation.RecordingWriter(
        folder, chunk_bytes=1 << 16, chunk_seconds=0.5, rotate_bytes=1 << 30,
        rotate_seconds=3600, metadata={},
    )  # fmt: skip


def test_the_recorder_fetches_what_a_link_dropped_and_ends_with_every_sample(tmp_path):
    from common.io import mcap_reader
    from services.recorder.service import Recorder

    router_conf, conf = loopback_router_and_client()
    writer = small_chunk_writer(tmp_path)
    with (
        zenoh.open(router_conf),
        Service("acquisition", config=conf, instance="a") as source,
        Service("recorder", config=conf, instance="r") as service,
    ):
        recorder = Recorder(service, writer, "magstep/dev/**")
        recorder.start()
        pub = source.publisher("magstep/dev/d1/imu")
        assert wait_until(lambda: pub.matching, 10)
        for c in range(0, 10):
            pub.put(imu([c]))
        for c in range(10, 40):  # kept by the source, lost on the way
            pub.ring.add([c], messages.encode(imu([c])))
        for c in range(40, 50):
            pub.put(imu([c]))
        assert wait_until(lambda: recorder.written == 50, 20), recorder.details()
        assert recorder.backfilled == 30
        assert recorder.lost_total == 0 and not recorder.details()["missing"]
        assert service.declared_keys == {"magstep/dev/d1/imu"}, "the key recorded is declared"
        service.stop()
    writer.close()
    found, skipped = mcap_reader.read_device_blocks(next(tmp_path.glob("*.mcap")), {"imu": "imu"})
    counters = sorted(int(c) for m in found["imu"]["d1"] for c in m.counter)
    assert counters == list(range(50)) and skipped == 0


def test_the_recorder_gives_up_on_a_range_nobody_holds_and_counts_it_lost(tmp_path, monkeypatch):
    from services.recorder import service as recorder_service

    monkeypatch.setattr(recorder_service, "BACKFILL_PERIOD_S", 0.1)
    monkeypatch.setattr(recorder_service, "BACKFILL_ATTEMPTS", 3)
    router_conf, conf = loopback_router_and_client()
    writer = small_chunk_writer(tmp_path)
    with (
        zenoh.open(router_conf),
        zenoh.open(conf) as source,
        Service("recorder", config=conf, instance="r") as service,
    ):
        recorder = recorder_service.Recorder(service, writer, "magstep/dev/**")
        recorder.start()
        pub = source.declare_publisher("magstep/dev/d1/mag/raw")
        assert wait_until(lambda: pub.matching_status.matching, 10)
        for c in (1, 2, 9):
            pub.put(messages.encode(imu([c])))
        assert wait_until(lambda: recorder.written == 3, 10)
        ledger = recorder.ledgers["magstep/dev/d1/mag/raw"]
        time.sleep(1.0)  # 10 filler periods: the 3 attempts are used up
        assert ledger.ranges() == [(3, 8)] and recorder.lost_total == 6
        assert ledger.due(3) == []
        service.stop()
    writer.close()
