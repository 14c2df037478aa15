"""common.bulk_decode against messages.decode: on real MTi captures, on hostile payloads, and
on every truncation and random corruption of real payloads."""

from __future__ import annotations

import math
import pathlib

import msgpack
import numpy as np
import pytest
from conftest import shared_data_path

from common import bulk_decode, messages
from common.limits import DEFAULT_LIMITS, check_message
from services.acquisition.replay import MTLogReplay
from services.acquisition.service import blocks

CAPTURES = ("xsens/mtig710-float32-imu/output.bin", "xsens/mtig710-float32-mag/output.bin")


def one_sample_payloads(capture: str) -> dict[str, list[bytes]]:
    """What acquisition publishes for each sample of a real capture, one sample per message."""
    samples = [s for batch in MTLogReplay(str(shared_data_path(capture))).batches() for s in batch]
    out: dict[str, list[bytes]] = {"imu": [], "mag": []}
    for sample in samples:
        for block in blocks("foot", [sample]):
            if block is not None:
                out[block.KIND].append(messages.encode(block))
    return out


def assert_same_block(got: messages.Message, want: messages.Message) -> None:
    for spec in messages.FIELDS[want.KIND]:
        a, b = getattr(got, spec.name), getattr(want, spec.name)
        if isinstance(b, np.ndarray):
            assert isinstance(a, np.ndarray) and a.dtype == b.dtype, spec.name
            np.testing.assert_array_equal(a, b, err_msg=spec.name)
            assert a.flags.c_contiguous
        else:
            assert a == b, spec.name


@pytest.mark.data
@pytest.mark.parametrize("capture", CAPTURES)
def test_real_one_sample_payloads_decode_as_decode_does(capture):
    by_kind = one_sample_payloads(capture)
    assert by_kind["imu" if capture == CAPTURES[0] else "mag"]
    for kind, payloads in by_kind.items():
        if not payloads:
            continue
        columns = bulk_decode.decode_columns(payloads, kind)
        assert columns.accepted.all()
        decoded = [messages.decode(p, kind) for p in payloads]
        for row, want in enumerate(decoded):
            assert_same_block(columns.block(row, row + 1), want)
        assert_same_block(columns.block(0, len(payloads)), messages.concatenate(decoded))
    if by_kind["imu"]:
        imu = bulk_decode.decode_columns(by_kind["imu"], "imu")
        assert imu.has("delta_q").all() and imu.has("status").all()
        assert imu.value("device", 0) == "foot"


def corrected_mag(**changes) -> bytes:
    obj = {
        "v": 1, "type": "mag", "device": "d2", "n": 1, "t_device": [12.5], "counter": [7],
        "t_host": [1.7e9], "magnetic_field": [[20.0, -3.5, 41.0]], "unit": "uT",
        "calibration_version": 3,
    }  # fmt: skip
    obj.update(changes)
    return msgpack.packb(obj)


def test_a_corrected_mag_sample_keeps_its_unit_and_calibration_version():
    columns = bulk_decode.decode_columns([corrected_mag(), corrected_mag(counter=[8])], "mag")
    assert columns.accepted.tolist() == [True, True]
    block = columns.block(0, 2)
    assert_same_block(
        block,
        messages.concatenate([messages.decode(corrected_mag(), "mag"),
                              messages.decode(corrected_mag(counter=[8]), "mag")]),
    )  # fmt: skip
    assert block.unit == "uT" and block.calibration_version == 3


def imu_sample(**changes) -> dict:
    obj = {
        "v": 1, "type": "imu", "device": "d1", "n": 1, "t_device": [0.5], "counter": [65530],
        "t_host": [1.7e9], "acc": [[0.1, -0.2, 9.8]], "gyr": [[0.01, 0.0, -0.3]],
    }  # fmt: skip
    obj.update(changes)
    return obj


def packed(obj: dict, tail: bytes = b"") -> bytes:
    return msgpack.packb(obj) + tail


REFUSED = {
    "missing acc": packed({k: v for k, v in imu_sample().items() if k != "acc"}),
    "acc of two": packed(imu_sample(acc=[[1.0, 2.0]])),
    "acc not nested": packed(imu_sample(acc=[1.0, 2.0, 3.0])),
    "acc of strings": packed(imu_sample(acc=[["a", "b", "c"]])),
    "NaN gyr": packed(imu_sample(gyr=[[math.nan, 0.0, 0.0]])),
    "inf time": packed(imu_sample(t_device=[math.inf])),
    "fractional counter": packed(imu_sample(counter=[0.5])),
    "boolean counter": packed(imu_sample(counter=[True])),
    "nested counter": packed(imu_sample(counter=[[1]])),
    "device not a string": packed(imu_sample(device=5)),
    "n of 2": packed(imu_sample(n=2)),
    "n absent": packed({k: v for k, v in imu_sample().items() if k != "n"}),
    "schema version 2": packed(imu_sample(v=2)),
    "type mag": packed(imu_sample(type="mag")),
    "nil acc": packed(imu_sample(acc=None)),
    "acc beyond range": packed(imu_sample(acc=[[1e308, 0.0, 0.0]])),
    "gyr beyond range": packed(imu_sample(gyr=[[0.0, -250.0, 0.0]])),
    "trailing byte": packed(imu_sample(), b"\x00"),
    "not a map": msgpack.packb([1, 2, 3]),
    "empty": b"",
    "reserved byte": b"\xc1\x00",
    "duplicate key": msgpack.packb(imu_sample())[:-1]
    + b"\xa3acc"
    + msgpack.packb([[1.0, 2.0, 3.0]]),
}
"""Payloads bulk decoding leaves to the general path: each refused there, or (the last one,
and multi-sample or non-ASCII ones below) read there by its own rules."""

GENERAL_PATH_READS = {
    "two samples": messages.encode(
        messages.ImuBlock(
            device="d1",
            t_device=np.array([0.0, 0.01]),
            counter=np.array([1, 2]),
            t_host=np.array([1.0, 1.0]),
            acc=np.zeros((2, 3)),
            gyr=np.zeros((2, 3)),
        )
    ),  # fmt: skip
    "non-ASCII device": packed(imu_sample(device="pied-gauche-é")),
    "unknown key holding a map": packed(imu_sample(extra={"a": 1})),
    "huge unsigned counter": packed(imu_sample(counter=[2**63 + 5])),
}


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_a_payload_decode_refuses_is_not_accepted_and_spoils_no_neighbour(name):
    good = packed(imu_sample())
    columns = bulk_decode.decode_columns([good, REFUSED[name], good], "imu")
    assert columns.accepted.tolist() == [True, False, True]
    assert_same_block(columns.block(2, 3), messages.decode(good, "imu"))
    if name != "duplicate key":
        with pytest.raises(messages.PayloadError):
            check_message(messages.decode(REFUSED[name], "imu"))


@pytest.mark.parametrize("name", sorted(GENERAL_PATH_READS))
def test_payloads_outside_the_bulk_form_are_left_to_the_general_path(name):
    columns = bulk_decode.decode_columns([GENERAL_PATH_READS[name]], "imu")
    assert not columns.accepted.any()
    if name != "huge unsigned counter":
        messages.decode(GENERAL_PATH_READS[name], "imu")


def test_other_number_encodings_and_unknown_keys_are_read():
    raw = imu_sample(acc=[[1, -2, 9]], counter=[2**40], t_device=[3], extra=[1, "x", None])
    single = msgpack.packb(raw, use_single_float=True)
    columns = bulk_decode.decode_columns([packed(raw), single], "imu")
    assert columns.accepted.tolist() == [True, True]
    assert_same_block(columns.block(0, 1), messages.decode(packed(raw), "imu"))
    assert_same_block(columns.block(1, 2), messages.decode(single, "imu"))
    assert columns.column("counter")[0] == 2**40


def test_mixed_optional_columns_are_not_joined_and_unknown_kinds_refused():
    with_status = packed(imu_sample(status=[3]))
    columns = bulk_decode.decode_columns([packed(imu_sample()), with_status], "imu")
    assert columns.has("status").tolist() == [False, True]
    with pytest.raises(ValueError, match="some of the samples only"):
        columns.block(0, 2)
    assert columns.block(1, 2).status.tolist() == [3]
    with pytest.raises(ValueError, match="not read in bulk"):
        bulk_decode.decode_columns([with_status], "pose")
    assert len(bulk_decode.decode_columns([], "imu").accepted) == 0


def general_result(payload: bytes) -> messages.Message | None:
    try:
        block = messages.decode(payload, "imu")
        check_message(block)
    except messages.PayloadError:
        return None
    return block


def mutations(real: list[bytes], cut: int, seed: int) -> tuple[list[bytes], int]:
    """Every truncation of the first ``cut`` payloads, then 3000 copies of random ones with 1
    to 3 bytes changed; and how many truncations lead the list."""
    rng = np.random.default_rng(seed)
    mutated = [p[:end] for p in real[:cut] for end in range(len(p))]
    truncations = len(mutated)
    for _ in range(3000):
        payload = bytearray(real[rng.integers(len(real))])
        for _ in range(rng.integers(1, 4)):
            payload[rng.integers(len(payload))] = rng.integers(256)
        mutated.append(bytes(payload))
    return mutated, truncations


def test_blocks_per_key_join_runs_and_keep_refusals_and_order():
    """Per key in arrival order: consecutive samples joined, a refused payload splitting the
    run, a multi-sample payload decoded alone, samples whose join check_message refuses (a
    counter going back) kept one block each."""
    a, b = "ns/dev/a/mag/raw", "ns/dev/b/mag/raw"
    entries = [
        (a, corrected_mag(counter=[1])), (b, corrected_mag(counter=[5])),
        (a, corrected_mag(counter=[2])), (a, b"\xc1"),
        (a, corrected_mag(counter=[3])), (b, corrected_mag(counter=[4])),
        (a, corrected_mag(n=2, counter=[4, 5], t_device=[1.0, 1.1], t_host=[1.0, 1.0],
                          magnetic_field=[[1.0, 2.0, 3.0]] * 2)),
    ]  # fmt: skip
    blocks, refused = bulk_decode.decode_blocks(entries, "mag")
    assert [(key, block.counter.tolist()) for key, block in blocks] == [
        (a, [1, 2]), (a, [3]), (a, [4, 5]), (b, [5]), (b, [4]),
    ]  # fmt: skip
    assert [key for key, _ in refused] == [a]
    assert isinstance(refused[0][1], messages.PayloadError)


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_one_payload_alone_reads_as_in_a_batch_and_all_accepted_says_so(name):
    """A batch of one (the live case) takes the same path as a batch: the same values, field
    pattern and refusal, its columns C-contiguous, and ``all_accepted`` true only when every
    payload was read."""
    good = packed(imu_sample(delta_q=[[1.0, 0.0, 0.0, 0.0]]))
    batch = bulk_decode.decode_columns([good, REFUSED[name], good], "imu")
    alone = bulk_decode.decode_columns([good], "imu")
    assert alone.all_accepted and not batch.all_accepted
    assert alone.patterns.tolist() == [batch.patterns[0]]
    assert_same_block(alone.block(0, 1), batch.block(2, 3))
    for column in ("t_device", "acc", "gyr", "counter", "delta_q"):
        made = alone.contiguous(column)
        assert made.flags.c_contiguous
        np.testing.assert_array_equal(made, batch.column(column)[:1])
    refused = bulk_decode.decode_columns([REFUSED[name]], "imu")
    assert not refused.all_accepted and refused.accepted.tolist() == [False]
    none = bulk_decode.decode_columns([], "imu")
    assert none.all_accepted and len(none.accepted) == 0


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_a_string_field_of_every_row_is_each_rows_value_and_empty_where_refused(name):
    """``texts`` gives per row what ``value`` gives for an accepted one, an empty string for a
    refused one (whose row holds nothing), and refuses a field that is not a string."""
    good = packed(imu_sample(delta_q=[[1.0, 0.0, 0.0, 0.0]]))
    other = msgpack.packb({**msgpack.unpackb(good), "device": "other"})
    batch = bulk_decode.decode_columns([good, REFUSED[name], other], "imu")
    assert batch.accepted.tolist() == [True, False, True]
    texts = batch.texts("device")
    assert texts == [batch.value("device", 0), "", "other"]
    assert texts[0] == msgpack.unpackb(good)["device"] != "other"
    with pytest.raises(KeyError):
        batch.texts("counter")


def block_payloads(capture: str, sizes: tuple[int, ...]) -> list[bytes]:
    """A real capture's imu samples as acquisition's ``--block`` sends them, in blocks of the
    sizes given in turn."""
    samples = [s for batch in MTLogReplay(str(shared_data_path(capture))).batches() for s in batch]
    imu = [b for s in samples for b in blocks("foot", [s]) if b is not None and b.KIND == "imu"]
    out, at, k = [], 0, 0
    while at + sizes[k % len(sizes)] <= len(imu):
        size = sizes[k % len(sizes)]
        out.append(messages.encode(messages.concatenate(imu[at : at + size])))
        at, k = at + size, k + 1
    return out


@pytest.mark.data
def test_real_multi_sample_payloads_read_a_row_per_sample_as_decode_does():
    """Blocks of 1 to 5 samples: each payload's rows are its samples, its block is what
    messages.decode gives, the payload's device is on each of its rows, and ``ends`` marks
    each payload's last sample. Without ``max_samples`` they stay on the general path."""
    payloads = block_payloads(CAPTURES[0], (2, 1, 5, 3))[:200]
    columns = bulk_decode.decode_columns(
        payloads, "imu", max_samples=DEFAULT_LIMITS.max_block["imu"]
    )
    assert columns.all_accepted and columns.accepted.all()
    sizes = [len(messages.decode(p, "imu")) for p in payloads]
    assert np.diff(columns.starts).tolist() == sizes
    for index, payload in enumerate(payloads):
        rows = columns.rows(index)
        assert_same_block(columns.block(rows.start, rows.stop), messages.decode(payload, "imu"))
        assert columns.value("device", rows.stop - 1) == "foot"
    assert np.flatnonzero(columns.ends).tolist() == (columns.starts[1:] - 1).tolist()
    _, results = bulk_decode.decode_each(payloads, "imu")
    assert results == [columns.rows(i) for i in range(len(payloads))]
    one_each = bulk_decode.decode_columns(payloads, "imu")
    assert one_each.accepted.tolist() == [size == 1 for size in sizes]


def two_samples(**changes) -> bytes:
    obj = imu_sample(
        n=2, t_device=[0.5, 0.5025], counter=[7, 8], t_host=[1.7e9, 1.7e9],
        acc=[[0.1, -0.2, 9.8], [0.2, -0.1, 9.7]], gyr=[[0.01, 0.0, -0.3], [0.0, 0.02, -0.3]],
    )  # fmt: skip
    obj.update(changes)
    return packed(obj)


MULTI_REFUSED = {
    "device time going back": two_samples(t_device=[0.5, 0.49]),
    "counter repeated": two_samples(counter=[7, 7]),
    "counter going back": two_samples(counter=[8, 7]),
    "n of 3 over 2 rows": two_samples(n=3),
    "columns of different lengths": two_samples(gyr=[[0.0, 0.0, 0.0]]),
    "more samples than the limit": messages.encode(
        messages.ImuBlock(
            device="d1",
            t_device=np.arange(DEFAULT_LIMITS.max_block["imu"] + 1) * 0.0025,
            counter=np.arange(DEFAULT_LIMITS.max_block["imu"] + 1),
            t_host=np.full(DEFAULT_LIMITS.max_block["imu"] + 1, 1.7e9),
            acc=np.zeros((DEFAULT_LIMITS.max_block["imu"] + 1, 3)),
            gyr=np.zeros((DEFAULT_LIMITS.max_block["imu"] + 1, 3)),
        )
    ),  # fmt: skip
}
"""Multi-sample payloads the general path refuses (``limits.check_message`` or decoding)."""


@pytest.mark.parametrize("name", sorted(MULTI_REFUSED))
def test_a_multi_sample_payload_the_general_path_refuses_is_not_read_in_bulk(name):
    """Refused in bulk, it takes one row, and its neighbours keep theirs."""
    good = two_samples()
    most = DEFAULT_LIMITS.max_block["imu"]
    columns = bulk_decode.decode_columns([good, MULTI_REFUSED[name], good], "imu", most)
    assert columns.accepted.tolist() == [True, False, True]
    assert columns.starts.tolist() == [0, 2, 3, 5]
    assert_same_block(columns.block(3, 5), messages.decode(good, "imu"))
    assert general_result(MULTI_REFUSED[name]) is None
    _, results = bulk_decode.decode_each([good, MULTI_REFUSED[name]], "imu")
    assert results[0] == range(0, 2) and isinstance(results[1], messages.PayloadError)


@pytest.mark.data
@pytest.mark.parametrize("sizes", [(1,), (3, 2)], ids=["one-sample", "multi-sample"])
def test_every_truncation_and_random_corruption_of_real_payloads(sizes):
    """Whatever bulk decoding accepts (of one-sample payloads, or of blocks of several samples
    when asked), the general path accepts with the same values; every cut short payload is
    refused."""
    real = block_payloads(CAPTURES[0], sizes)[:20]
    mutated, truncations = mutations(real, 3, seed=7 + len(sizes))
    most = 1 if sizes == (1,) else DEFAULT_LIMITS.max_block["imu"]
    columns = bulk_decode.decode_columns(mutated, "imu", most)
    assert not columns.accepted[:truncations].any()
    accepted = columns.accepted.tolist()
    assert 0 < sum(accepted) < len(mutated)
    for index, payload in enumerate(mutated):
        want = general_result(payload)
        if accepted[index]:
            assert want is not None, payload
            rows = columns.rows(index)
            assert_same_block(columns.block(rows.start, rows.stop), want)


def test_load_leaves_the_bulk_reader_compiled():
    """bulk_decode.load, in a fresh interpreter: the reader's numba function has a compiled
    signature afterwards and none before (what a service calls before its first payload, so
    that none waits for the compile or the cache)."""
    import subprocess
    import sys

    script = (
        "from common import bulk_decode; before = len(bulk_decode._parse.signatures); "
        "bulk_decode.load(); print(before, len(bulk_decode._parse.signatures))"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
        cwd=pathlib.Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    before, after = (int(v) for v in done.stdout.split())
    assert before == 0 and after >= 1
