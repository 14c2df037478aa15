"""Sample assembly: unwrapped PacketCounter and SampleTimeFine, lost samples, duplicates, resets."""

from __future__ import annotations

from common.mt.samples import SampleAssembler


def packet(counter: int, fine: int, **extra) -> dict:
    return {"PacketCounter": counter & 0xFFFF, "SampleTimeFine": fine & 0xFFFFFFFF, **extra}


def test_counter_and_fine_time_unwrap_across_wrap_around():
    assembler = SampleAssembler()
    start_counter, start_fine = 65530, 2**32 - 250
    samples = [
        assembler.add(packet(start_counter + k, start_fine + 100 * k), float(k)) for k in range(12)
    ]
    assert [s.counter for s in samples] == [start_counter + k for k in range(12)]
    assert [s.sample_time_fine for s in samples] == [start_fine + 100 * k for k in range(12)]
    assert samples[-1].t_device == (start_fine + 1100) / 10_000
    assert assembler.lost_samples == 0 and assembler.samples == 12


def test_gaps_count_lost_samples_even_longer_than_the_counter_range():
    assembler = SampleAssembler()
    assembler.add(packet(10, 1000), 0.0)
    assembler.add(packet(11, 1100), 0.0)
    after_gap = assembler.add(packet(15, 1500), 0.0)
    assert after_gap.counter == 15 and assembler.lost_samples == 3
    long_gap = 65536 * 2 + 7
    far = assembler.add(packet(15 + long_gap, 1500 + 100 * long_gap), 0.0)
    assert far.counter == 15 + long_gap
    assert assembler.lost_samples == 3 + long_gap - 1


def test_duplicates_are_dropped_and_resets_keep_time_increasing():
    assembler = SampleAssembler()
    first = assembler.add(packet(100, 50_000, Acceleration=(0.0, 0.0, 9.8)), 1.0)
    assert first.acc == (0.0, 0.0, 9.8)
    assert assembler.add(packet(100, 50_000), 1.1) is None
    assert assembler.duplicates == 1
    before = assembler.add(packet(101, 50_100), 1.2)
    restarted = assembler.add(packet(0, 10), 1.3)
    assert assembler.resets == 1
    assert restarted.counter == before.counter + 1
    assert restarted.sample_time_fine > before.sample_time_fine
    nxt = assembler.add(packet(1, 110), 1.4)
    assert nxt.counter == restarted.counter + 1
    assert nxt.sample_time_fine == restarted.sample_time_fine + 100


def test_packets_without_counter_or_time_still_assemble():
    assembler = SampleAssembler()
    a = assembler.add({"Acceleration": (1.0, 2.0, 3.0)}, 0.0)
    b = assembler.add({"Acceleration": (1.0, 2.0, 3.0)}, 0.01)
    assert (a.counter, b.counter) == (0, 1)
    assert assembler.without_counter == 2
