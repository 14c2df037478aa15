"""How acquisition cuts what one serial read returned into the blocks it publishes."""

from __future__ import annotations

import pytest

from common.limits import CATCH_UP_S, DEFAULT_LIMITS
from common.mt.samples import Sample
from services.acquisition.service import backlog_blocks


def stream(count: int, rate_hz: float, first: int = 0) -> list[Sample]:
    return [
        Sample(counter=k, sample_time_fine=k * 10, t_device=k / rate_hz, t_host=0.0)
        for k in range(first, first + count)
    ]


def counters(chunks: list[list[Sample]]) -> list[int]:
    return [s.counter for chunk in chunks for s in chunk]


@pytest.mark.parametrize(("rate_hz", "most"), [(400.0, 4), (100.0, 1), (1000.0, 10)])
def test_a_backlog_goes_as_blocks_of_catch_up_s(rate_hz, most):
    samples = stream(401, rate_hz, first=7)
    chunks = backlog_blocks(samples)
    assert counters(chunks) == [s.counter for s in samples]
    assert [len(c) for c in chunks[:-1]] == [most] * (len(chunks) - 1)
    assert 1 <= len(chunks[-1]) <= most
    assert all(c[-1].t_device - c[0].t_device < CATCH_UP_S for c in chunks)


def test_a_read_within_catch_up_s_stays_one_block():
    samples = stream(3, 400.0)
    assert backlog_blocks(samples) == [samples]
    assert backlog_blocks([]) == []


def test_a_larger_block_setting_is_kept():
    samples = stream(100, 400.0)
    chunks = backlog_blocks(samples, block=32)
    assert [len(c) for c in chunks] == [32, 32, 32, 4]
    assert counters(chunks) == list(range(100))


def test_no_block_is_larger_than_a_service_accepts():
    most = DEFAULT_LIMITS.max_block["imu"]
    samples = stream(most + 5, 400.0)
    chunks = backlog_blocks(samples, block=10 * most)
    assert [len(c) for c in chunks] == [most, 5]


def test_samples_at_one_device_time_stay_together_up_to_block():
    samples = [Sample(counter=k, sample_time_fine=0, t_device=1.0, t_host=0.0) for k in range(9)]
    assert backlog_blocks(samples) == [samples]
