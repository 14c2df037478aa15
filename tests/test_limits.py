"""common.limits: what a block may hold, for every block kind, and the rejection log."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from common import messages
from common.limits import DEFAULT_LIMITS, LimitExceeded, check_message, check_size
from services.runtime import RejectionLog


def blocks(n: int, t: np.ndarray | None = None) -> list[messages.Message]:
    t = np.arange(n) * 0.01 if t is None else t
    counter = np.arange(n)
    z3 = np.zeros((n, 3))
    return [
        messages.ImuBlock("d", t, counter, t, np.tile([0.0, 0.0, 9.8], (n, 1)), z3),
        messages.MagBlock("d", t, counter, t, np.tile([0.2, 0.0, -0.4], (n, 1)), "normalised"),
        messages.PoseBlock("d", t, t, z3, z3, np.tile([1.0, 0, 0, 0], (n, 1)), np.zeros(n), z3,
                           z3, z3, np.zeros(n), np.zeros(n, bool), np.zeros(n, bool), True),
    ]  # fmt: skip


def test_every_kind_of_block_within_the_limits_passes():
    for block in blocks(DEFAULT_LIMITS.max_block["imu"]):
        check_message(block)


@pytest.mark.parametrize("index", [0, 1, 2])
def test_too_many_samples_or_time_going_back_is_refused(index):
    with pytest.raises(LimitExceeded) as big:
        check_message(blocks(DEFAULT_LIMITS.max_block["imu"] + 1)[index])
    assert big.value.reason == "block_too_large"
    with pytest.raises(LimitExceeded) as back:
        check_message(blocks(3, np.array([0.0, 0.02, 0.01]))[index])
    assert back.value.reason == "time_backwards"


def test_values_beyond_a_sensors_range_and_oversized_payloads_are_refused():
    imu = blocks(2)[0]
    imu.acc[1, 0] = 1e308
    with pytest.raises(LimitExceeded, match="out_of_range: acc"):
        check_message(imu)
    one = messages.decode(messages.encode(messages.take(imu, slice(1, 2))), "imu")
    with pytest.raises(LimitExceeded, match=r"out_of_range: acc beyond ±2000 \(largest 1e\+308\)"):
        check_message(one)
    one.acc[0, 0] = 1999.0
    check_message(one)
    with pytest.raises(LimitExceeded, match="payload_too_large"):
        check_size("imu", DEFAULT_LIMITS.max_payload_bytes["imu"] + 1)
    check_size("imu", DEFAULT_LIMITS.max_payload_bytes["imu"])


def test_rejection_log_says_the_first_then_sums_up(caplog):
    log = logging.getLogger("test.rejections")
    rejections = RejectionLog(log, interval_s=3600.0)
    with caplog.at_level(logging.WARNING, logger="test.rejections"):
        for _ in range(1000):
            rejections.record("ns/dev/a/imu", "malformed", "not msgpack")
        rejections.record("ns/dev/b/imu", "malformed", "not msgpack")
        assert len(caplog.records) == 2
        rejections.flush(force=True)
    assert len(caplog.records) == 3
    assert "count=999" in caplog.records[-1].getMessage()
    assert rejections.totals() == {"malformed": 1001}
